"""Calibrated scores: Platt scaling of an SVM output into a probability.

For one one-vs-rest SVM with output f, ``p = 1 / (1 + exp(-(a f + b)))`` is the
probability that the object is of the SVM's class. ``a`` and ``b`` are fitted (Platt
1999) on outputs the SVM gave to tracks it was *not* trained on (the held-out folds
of the grouped cross-validation), by maximum likelihood against Platt's smoothed
targets ``(n+ + 1) / (n+ + 2)`` and ``1 / (n- + 2)`` (so a perfectly separated fold
does not give an infinite slope). Two numbers per class: the model stores them as an
array and evaluates them itself (no pickle, deterministic).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def platt_fit(f: NDArray[np.float64], y: NDArray[np.bool_]) -> tuple[float, float]:
    """(a, b) of the Platt map from held-out outputs ``f`` and labels ``y``, by Newton's
    method with backtracking on the smoothed-target log loss. With one label only (every
    held-out decision right, say) a constant: a = 0 and the smoothed target's
    probability, (n + 1) / (n + 2) or 1 / (n + 2); with none, (0, 0) (one half)."""
    f = np.asarray(f, dtype=np.float64)
    y = np.asarray(y, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 and n_neg == 0:
        return 0.0, 0.0
    if n_neg == 0:
        return 0.0, float(np.log(n_pos + 1.0))  # logit((n + 1) / (n + 2))
    if n_pos == 0:
        return 0.0, float(-np.log(n_neg + 1.0))
    t = np.where(y, (n_pos + 1.0) / (n_pos + 2.0), 1.0 / (n_neg + 2.0))

    def loss(a: float, b: float) -> float:
        z = a * f + b
        # log(1 + exp(-z)) and log(1 + exp(z)), stable
        return float(np.sum(t * np.logaddexp(0.0, -z) + (1 - t) * np.logaddexp(0.0, z)))

    a, b = 1.0, float(np.log((n_pos + 1.0) / (n_neg + 1.0)))
    cur = loss(a, b)
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(a * f + b)))
        g = np.array([np.sum((p - t) * f), np.sum(p - t)])
        w = p * (1 - p)
        h = np.array([[np.sum(w * f * f), np.sum(w * f)], [np.sum(w * f), np.sum(w)]])
        h += 1e-12 * np.eye(2)
        step = np.linalg.solve(h, g)
        s = 1.0
        while s > 1e-8:
            na, nb = a - s * step[0], b - s * step[1]
            new = loss(na, nb)
            if new <= cur:
                break
            s *= 0.5
        else:
            break
        if cur - new < 1e-10 * max(1.0, abs(cur)):
            a, b, cur = na, nb, new
            break
        a, b, cur = na, nb, new
    return float(a), float(b)


def platt_apply(ab: NDArray[np.float64], f: NDArray[np.float64]) -> NDArray[np.float64]:
    """Probabilities (n, k) from outputs ``f`` (n, k) and maps ``ab`` (k, 2)."""
    z = f * ab[:, 0] + ab[:, 1]
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * z)), dtype=np.float64)


def reliability(
    conf: NDArray[np.float64], right: NDArray[np.bool_], edges: tuple[float, ...]
) -> list[dict[str, float | None]]:
    """Per bin [edges[i], edges[i + 1]) (the last closed): decisions, mean predicted
    probability, observed share right (None for an empty bin: JSON has no NaN)."""
    out = []
    conf = np.asarray(conf, dtype=np.float64)
    right = np.asarray(right, dtype=bool)
    for i in range(len(edges) - 1):
        lo, hi = edges[i], edges[i + 1]
        sel = (conf >= lo) & ((conf < hi) if i < len(edges) - 2 else (conf <= hi))
        n = int(sel.sum())
        out.append(
            {
                "lo": lo,
                "hi": hi,
                "n": n,
                "predicted": float(conf[sel].mean()) if n else None,
                "observed": float(right[sel].mean()) if n else None,
            }
        )
    return out
