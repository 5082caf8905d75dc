"""Tool classes from shape features: n one-vs-rest SVMs with a Gaussian (RBF) kernel.

The decision rule of the conveyor paper: exactly one SVM positive -> that class;
none or several -> unknown (class id 0). Then, not in the paper, the **dimension
check**: the object's length, width and height must match those of one of the
tracks the class was taught with (each within ``DIMS_TOLERANCE``: 15 mm + 5 %),
else it is unknown. The SVMs see shape; the check keeps a shape the model never
learnt, of other size, from being reported as the nearest taught class (a pipe as
a U-channel, a bowl as a helmet), which the SVMs alone do (``docs/classification.md``).

Training (scikit-learn ``SVC``) scales the features to zero mean and unit variance
and chooses ``C`` and ``gamma`` by cross-validation over groups (the frames of one
track never sit on both sides of a fold), scored by the decision itself. A trained
model is held as plain arrays (support vectors, dual coefficients, intercepts,
scaler, dimension examples): the decision function is evaluated here, and
:mod:`models.store` saves and loads the arrays without any code execution on load.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.models.errors import ModelError

#: class id of "none of the trained classes"
UNKNOWN_ID = 0
#: class id of what the cuboid test calls a box (not a trained class)
BOX_ID = 1
#: first class id of the trained classes (in sorted name order)
FIRST_TOOL_ID = 2

#: dimension check: (absolute m, relative) tolerance per axis, see the module docstring
DIMS_TOLERANCE = (0.015, 0.05)

C_GRID = (1.0, 10.0, 100.0, 1000.0)
GAMMA_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)


@dataclass(frozen=True)
class Decision:
    """What the classifier says of one feature vector (or an average of several)."""

    class_id: int  # UNKNOWN_ID, or FIRST_TOOL_ID + index of the class
    class_name: str  # "unknown" or the class name
    #: 0..1: for a class, sigmoid(2 f_win) * (1 - sigmoid(2 f_next)), f the SVM outputs;
    #: for unknown, 1 - sigmoid(2 f_max)
    confidence: float


@dataclass
class BinarySvm:
    """One RBF SVM as arrays: f(x) = sum_i dual_i exp(-gamma |sv_i - x|^2) + intercept."""

    support_vectors: NDArray[np.float64]  # (m, d), in scaled feature units
    dual_coef: NDArray[np.float64]  # (m,)
    intercept: float
    gamma: float

    def decision(self, xs: NDArray[np.float64]) -> NDArray[np.float64]:
        """f for each row of ``xs`` (n, d), already scaled."""
        sv = self.support_vectors
        d2 = np.sum(xs * xs, axis=1)[:, None] + np.sum(sv * sv, axis=1)[None, :] - 2.0 * xs @ sv.T
        k = np.exp(-self.gamma * np.maximum(d2, 0.0))
        return np.asarray(k @ self.dual_coef + self.intercept, dtype=np.float64)


@dataclass
class ToolClassifier:
    """n one-vs-rest SVMs over scaled features, class names in sorted order."""

    class_names: list[str]
    mean: NDArray[np.float64]  # (d,) feature scaling
    scale: NDArray[np.float64]  # (d,)
    svms: list[BinarySvm]
    #: cross-validation figures and chosen hyper-parameters (for the metadata)
    info: dict[str, Any] = field(default_factory=dict)
    #: per class the (length, width, height) in m of the tracks it was taught with,
    #: (m_k, 3); empty: no dimension check (the paper's rule alone)
    examples_dims: list[NDArray[np.float64]] = field(default_factory=list)
    dims_tolerance: tuple[float, float] = DIMS_TOLERANCE

    def __post_init__(self) -> None:
        if len(self.svms) != len(self.class_names):
            raise ModelError(f"{len(self.class_names)} class names but {len(self.svms)} SVMs")
        if sorted(self.class_names) != self.class_names or len(set(self.class_names)) != len(
            self.class_names
        ):
            raise ModelError(f"class names must be sorted and unique: {self.class_names}")

    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    def class_id(self, name: str) -> int:
        return FIRST_TOOL_ID + self.class_names.index(name)

    def decision_values(self, features: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, n_classes) SVM outputs for feature rows (n, d) (or one row (d,))."""
        x = np.atleast_2d(np.asarray(features, dtype=np.float64))
        if x.shape[1] != self.n_features:
            raise ValueError(f"features: need {self.n_features} per row, got {x.shape[1]}")
        xs = (x - self.mean) / self.scale
        return np.stack([s.decision(xs) for s in self.svms], axis=1)

    def decide(
        self, features: NDArray[np.float64], dims_m: NDArray[np.float64] | None = None
    ) -> list[Decision]:
        """The paper's rule for each feature row, then the dimension check for rows
        with ``dims_m`` (n, 3) or (3,): length, width, height in m."""
        f = self.decision_values(features)
        d = None if dims_m is None else np.atleast_2d(np.asarray(dims_m, dtype=np.float64))
        if d is not None and d.shape != (f.shape[0], 3):
            raise ValueError(f"dims_m: need ({f.shape[0]}, 3), got {d.shape}")
        return [self._rule(row, None if d is None else d[i]) for i, row in enumerate(f)]

    def dims_match(self, k: int, dims_m: NDArray[np.float64]) -> bool:
        """Whether ``dims_m`` matches a taught example of class index ``k`` (True when
        the model has no examples: no check)."""
        if not self.examples_dims:
            return True
        ex = self.examples_dims[k]
        tol = self.dims_tolerance[0] + self.dims_tolerance[1] * ex
        return bool(np.any(np.all(np.abs(ex - dims_m) <= tol, axis=1)))

    def _rule(self, f: NDArray[np.float64], dims_m: NDArray[np.float64] | None) -> Decision:
        pos = np.flatnonzero(f > 0)
        order = np.argsort(-f)
        if pos.size == 1 and (dims_m is None or self.dims_match(int(pos[0]), dims_m)):
            i = int(pos[0])
            nxt = float(f[order[1]]) if f.size > 1 else -10.0
            conf = _sigmoid(2 * float(f[i])) * (1.0 - _sigmoid(2 * nxt))
            return Decision(FIRST_TOOL_ID + i, self.class_names[i], conf)
        return Decision(UNKNOWN_ID, "unknown", 1.0 - _sigmoid(2 * float(f[order[0]])))

    def predict_ids(
        self, features: NDArray[np.float64], dims_m: NDArray[np.float64] | None = None
    ) -> NDArray[np.int64]:
        return np.array([d.class_id for d in self.decide(features, dims_m)], dtype=np.int64)


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(min(x, 50.0), -50.0)))


def train(
    features: NDArray[np.float64],
    labels: list[str],
    groups: NDArray[np.int64],
    dims_m: NDArray[np.float64] | None = None,
    seed: int = 0,
    folds: int = 5,
    c_grid: tuple[float, ...] = C_GRID,
    gamma_grid: tuple[float, ...] = GAMMA_GRID,
    on_step: Callable[[int, int], None] | None = None,
) -> ToolClassifier:
    """Train the one-vs-rest SVMs on feature rows with their class names.

    ``groups`` (one id per row, e.g. the track) keep related rows in one fold.
    ``dims_m`` (n, 3), each row's length, width, height, turns on the dimension check:
    a class's examples are the median dimensions of its groups. ``C`` and ``gamma``
    (shared by the n SVMs) are chosen by ``folds``-fold grouped cross-validation on
    the decision's success rate (the check included, with the examples of the
    training folds); ties go to the smaller C, then the smaller gamma. Deterministic
    for a seed. ``on_step(done, total)`` is called after each grid point (progress).
    """
    from sklearn.model_selection import StratifiedGroupKFold
    from sklearn.svm import SVC

    x = np.asarray(features, dtype=np.float64)
    names = sorted(set(labels))
    if len(names) < 2:
        raise ValueError(f"training needs at least two classes, got {names}")
    if x.ndim != 2 or x.shape[0] != len(labels) or x.shape[0] != len(groups):
        raise ValueError(
            f"features {x.shape}, {len(labels)} labels and {len(groups)} groups do not match"
        )
    if not np.all(np.isfinite(x)):
        raise ValueError("features: not all finite")
    y = np.array([names.index(s) for s in labels])
    if dims_m is not None and np.shape(dims_m) != (x.shape[0], 3):
        raise ValueError(f"dims_m: need ({x.shape[0]}, 3), got {np.shape(dims_m)}")
    dims = None if dims_m is None else np.asarray(dims_m, dtype=np.float64)

    def examples(rows: NDArray[np.int64]) -> list[NDArray[np.float64]]:
        if dims is None:
            return []
        out = []
        for k in range(len(names)):
            sel = rows[y[rows] == k]
            gs = np.unique(groups[sel])
            ex = [np.median(dims[sel[groups[sel] == gg]], axis=0) for gg in gs]
            out.append(np.array(ex).reshape(-1, 3))
        return out

    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    xs = (x - mean) / scale

    def fit(
        xtr: NDArray[np.float64], ytr: NDArray[np.int64], c: float, g: float
    ) -> list[BinarySvm]:
        out = []
        for k in range(len(names)):
            pos = ytr == k
            if pos.all() or not pos.any():  # (a fold without this class: constant answer)
                none = np.zeros((0, xtr.shape[1]))
                out.append(BinarySvm(none, np.zeros(0), 1.0 if pos.all() else -1.0, float(g)))
                continue
            svc = SVC(kernel="rbf", C=c, gamma=g)
            svc.fit(xtr, (ytr == k).astype(int))
            out.append(
                BinarySvm(
                    np.array(svc.support_vectors_, dtype=np.float64),
                    np.array(svc.dual_coef_[0], dtype=np.float64),
                    float(svc.intercept_[0]),
                    float(g),
                )
            )
        return out

    n_groups = len(set(groups.tolist()))
    k_folds = max(2, min(folds, n_groups, int(np.bincount(y).min())))
    cv = StratifiedGroupKFold(n_splits=k_folds, shuffle=True, random_state=seed)
    splits = list(cv.split(xs, y, groups))
    scores: dict[str, float] = {}
    best: tuple[float, float, float] | None = None
    for c in c_grid:
        for g in gamma_grid:
            ok = 0
            for tr, te in splits:
                svms = fit(xs[tr], y[tr], c, g)
                ex = examples(tr)
                clf = ToolClassifier(
                    names, np.zeros(x.shape[1]), np.ones(x.shape[1]), svms, examples_dims=ex
                )
                got = clf.predict_ids(xs[te], None if dims is None else dims[te])
                ok += int(np.sum(got == FIRST_TOOL_ID + y[te]))
            rate = ok / x.shape[0]
            scores[f"C={c:g},gamma={g:g}"] = rate
            if on_step is not None:
                on_step(len(scores), len(c_grid) * len(gamma_grid))
            if best is None or rate > best[0] + 1e-12:
                best = (rate, c, g)
    assert best is not None
    rate, c, g = best
    clf = ToolClassifier(
        names, mean, scale, fit(xs, y, c, g), examples_dims=examples(np.arange(x.shape[0]))
    )
    train_rate = float(np.mean(clf.predict_ids(x, dims) == FIRST_TOOL_ID + y))
    clf.info = {
        "C": c,
        "gamma": g,
        "cv_folds": k_folds,
        "cv_success": rate,
        "cv_grid": scores,
        "train_success": train_rate,
        "n_samples": int(x.shape[0]),
        "n_groups": n_groups,
        "seed": seed,
    }
    return clf
