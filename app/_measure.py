"""Numba kernels of the measurement (private: use :mod:`app.measure`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _hist_quantile(x, q, lo, hi, width):
    """q-quantile (linear within a bin) of the values of ``x`` in [lo, hi), bins of ``width``.

    Returns NaN when no value falls in the range.
    """
    n = max(1, int((hi - lo) / width) + 1)
    hist = np.zeros(n, dtype=np.int64)
    total = 0
    for i in range(x.shape[0]):
        v = x[i]
        if lo <= v < hi:
            k = min(int((v - lo) / width), n - 1)
            hist[k] += 1
            total += 1
    if total == 0:
        return np.nan
    target = q * total
    acc = 0.0
    for k in range(n):
        c = hist[k]
        if acc + c >= target and c > 0:
            return lo + (k + (target - acc) / c) * width
        acc += c
    return hi


@njit(cache=True)
def top_face_level(h):
    """(level, sigma, half band) of the top face among point heights ``h`` (metres).

    As :func:`app.measure.top_face`: the upper half of the points (above half the
    99th percentile) gives a first level; points within 3 robust sigmas (at least
    3 mm) of it are the top face, whose median is the level. Quantiles come from
    histograms (0.5 mm bins for the first level, 0.05 mm for the noise, 0.02 mm for
    the final level): O(n), no sort.
    """
    lo = h.min()
    hi = h.max() + 1e-9
    h99 = _hist_quantile(h, 0.99, lo, hi, 0.0005)
    level = _hist_quantile(h, 0.5, 0.5 * h99, hi, 0.0005)
    if not np.isfinite(level):
        level = h99
    dev = np.abs(h - level)
    mad = _hist_quantile(dev, 0.5, 0.0, 0.010, 0.00005)
    sigma = 1.4826 * mad if np.isfinite(mad) else 0.003
    band = max(3.0 * sigma, 0.003)
    fine = _hist_quantile(h, 0.5, level - band, level + band, 0.00002)
    if np.isfinite(fine):
        level = fine
    return level, sigma, band


@njit(cache=True)
def outline(u, v):
    """Which pixels (u, v) of a set lie on its outline (a 4-neighbour is missing)."""
    n = u.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return out
    u0 = u.min()
    v0 = v.min()
    w = u.max() - u0 + 3
    hgt = v.max() - v0 + 3
    mask = np.zeros((hgt, w), dtype=np.uint8)
    for i in range(n):
        mask[v[i] - v0 + 1, u[i] - u0 + 1] = 1
    for i in range(n):
        r = v[i] - v0 + 1
        c = u[i] - u0 + 1
        if mask[r - 1, c] == 0 or mask[r + 1, c] == 0 or mask[r, c - 1] == 0 or mask[r, c + 1] == 0:
            out[i] = True
    return out
