"""Numba kernels of the measurement (private: use :mod:`tofcell.app.vision.measure`).

The stage calls them through the typed wrappers at the end."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from tofcell.app.vision.config import TopFaceConfig


@njit(cache=True, nogil=True)
def _hist_quantile(x, q, lo, hi, width):
    """q-quantile (linear within a bin) of the values of ``x`` in [lo, hi), bins of ``width``.

    Returns NaN when no value falls in the range.
    """
    inv = 1.0 / width
    n = max(1, int((hi - lo) * inv) + 1)
    hist = np.zeros(n, dtype=np.int32)
    total = 0
    for i in range(x.shape[0]):
        v = x[i]
        if lo <= v < hi:
            k = int((v - lo) * inv)
            hist[k if k < n else n - 1] += 1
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


@njit(cache=True, nogil=True)
def _min_max(x):
    """(min, max) of a non-empty array without NaN, in one pass."""
    lo = x[0]
    hi = x[0]
    for i in range(1, x.shape[0]):
        v = x[i]
        lo = min(lo, v)
        hi = max(hi, v)
    return lo, hi


@njit(cache=True, nogil=True)
def _top_face_level(h, band_sigmas, min_band, fallback_sigma):
    """(level, sigma, half band) of the top face among point heights ``h`` (metres).

    For :func:`tofcell.app.vision.measure.measure_points`: the upper half of the
    points (above half the 99th percentile) gives a first level; points within
    ``band_sigmas`` robust sigmas (at least ``min_band``) of it are the top face,
    whose median is the level. Quantiles come from histograms (0.5 mm bins for the
    first level, 0.05 mm for the noise, 0.02 mm for the final level): O(n), no sort.
    """
    lo, hi = _min_max(h)
    hi += 1e-9
    h99 = _hist_quantile(h, 0.99, lo, hi, 0.0005)
    level = _hist_quantile(h, 0.5, 0.5 * h99, hi, 0.0005)
    if not np.isfinite(level):
        level = h99
    dev = np.abs(h - level)
    mad = _hist_quantile(dev, 0.5, 0.0, 0.010, 0.00005)
    sigma = 1.4826 * mad if np.isfinite(mad) else fallback_sigma
    band = max(band_sigmas * sigma, min_band)
    fine = _hist_quantile(h, 0.5, level - band, level + band, 0.00002)
    if np.isfinite(fine):
        level = fine
    return level, sigma, band


@njit(cache=True, nogil=True)
def pixel_mask(u, v):
    """(mask, u0, v0): the pixel set (u, v), n >= 1, as a 0/1 image with a one-pixel
    border, pixel (u, v) at ``mask[v - v0 + 1, u - u0 + 1]``."""
    u0 = u.min()
    v0 = v.min()
    mask = np.zeros((v.max() - v0 + 3, u.max() - u0 + 3), dtype=np.uint8)
    for i in range(u.shape[0]):
        mask[v[i] - v0 + 1, u[i] - u0 + 1] = 1
    return mask, u0, v0


@njit(cache=True, nogil=True)
def _outline(u, v):
    """Which pixels (u, v) of a set lie on its outline (a 4-neighbour is missing)."""
    n = u.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return out
    mask, u0, v0 = pixel_mask(u, v)
    for i in range(n):
        r = v[i] - v0 + 1
        c = u[i] - u0 + 1
        if mask[r - 1, c] == 0 or mask[r + 1, c] == 0 or mask[r, c - 1] == 0 or mask[r, c + 1] == 0:
            out[i] = True
    return out


@njit(cache=True, nogil=True)
def _extents(x, y, c, s, q, bin_m):
    """(a0, a1, b0, b1): the q and 1-q quantiles of the points (x, y) along the axes
    a = (c, s) and b = (-s, c), from histograms of ``bin_m`` bins (linear within a bin)."""
    n = x.shape[0]
    a = np.empty(n)
    b = np.empty(n)
    for i in range(n):
        a[i] = x[i] * c + y[i] * s
        b[i] = -x[i] * s + y[i] * c
    a0, a1 = _hist_quantile_pair(a, q, bin_m)
    b0, b1 = _hist_quantile_pair(b, q, bin_m)
    return a0, a1, b0, b1


@njit(cache=True, nogil=True)
def _hist_quantile_pair(x, q, width):
    """The q and 1-q quantiles of ``x`` from one histogram (linear within a bin)."""
    lo, hi = _min_max(x)
    inv = 1.0 / width
    n = max(1, int((hi - lo) * inv) + 1)
    hist = np.zeros(n, dtype=np.int32)
    for i in range(x.shape[0]):
        k = int((x[i] - lo) * inv)
        hist[k if k < n else n - 1] += 1
    total = x.shape[0]
    out = np.empty(2)
    for t in range(2):
        target = (q if t == 0 else 1.0 - q) * total
        acc = 0.0
        out[t] = lo + n * width
        for k in range(n):
            c = hist[k]
            if acc + c >= target and c > 0:
                out[t] = lo + (k + (target - acc) / c) * width
                break
            acc += c
    return out[0], out[1]


@njit(cache=True, nogil=True)
def _quantile(x, q, bin_m):
    """The q-quantile of ``x`` from a histogram of ``bin_m`` bins (linear within a bin)."""
    lo, hi = _min_max(x)
    return _hist_quantile(x, q, lo, hi + 1e-9, bin_m)


@njit(cache=True, nogil=True)
def _top_face_sums(h, coef, level, band):
    """(members, number, sum of ``coef``) of the points within ``band`` of ``level``."""
    n = h.shape[0]
    top = np.zeros(n, dtype=np.bool_)
    k = 0
    s = 0.0
    for i in range(n):
        if abs(h[i] - level) < band:
            top[i] = True
            k += 1
            s += coef[i]
    return top, k, s


@njit(cache=True, nogil=True)
def _height_moments(h):
    """(sum of max(h, 0), sum of max(h, 0)^2) of cell heights (NaN counts as 0)."""
    s1 = 0.0
    s2 = 0.0
    for i in range(h.shape[0]):
        v = h[i]
        if v > 0.0:
            s1 += v
            s2 += v * v
    return s1, s2


@njit(cache=True, nogil=True)
def _pixel_noise(h, u, v):
    """The noise (robust standard deviation, m) of single pixels of a face from the
    height differences of its 4-neighbour pixel pairs (independent noise: a difference
    has sqrt(2) sigma; a smooth face adds only its slope over one pixel), NaN with
    fewer than 10 pairs."""
    n = h.shape[0]
    if n == 0:
        return np.nan
    u0 = u.min()
    v0 = v.min()
    w = u.max() - u0 + 2
    hgt = v.max() - v0 + 2
    img = np.full((hgt, w), np.nan)
    for i in range(n):
        img[v[i] - v0, u[i] - u0] = h[i]
    d = np.empty(2 * n)
    k = 0
    for i in range(n):
        r = v[i] - v0
        c = u[i] - u0
        a = img[r, c]
        b = img[r, c + 1]
        if np.isfinite(b):
            d[k] = abs(a - b)
            k += 1
        b = img[r + 1, c]
        if np.isfinite(b):
            d[k] = abs(a - b)
            k += 1
    if k < 10:
        return np.nan
    dd = d[:k]
    _, hi = _min_max(dd)
    med = _hist_quantile(dd, 0.5, 0.0, hi + 1e-9, 0.00002)
    return 1.4826 * med / np.sqrt(2.0)


@njit(cache=True, nogil=True)
def _top_face_points(x, y, h, coef, u, v, level, band):
    """The top face's points (within ``band`` of ``level``): their x, y, h, the sum of
    their ``coef``, which of them lie on the top face's outline in the image (a
    4-neighbour pixel is not on the top face) and the noise of its single pixels
    (:func:`_pixel_noise`)."""
    n = h.shape[0]
    top, k, s = _top_face_sums(h, coef, level, band)
    tx = np.empty(k)
    ty = np.empty(k)
    th = np.empty(k)
    tu = np.empty(k, dtype=np.int64)
    tv = np.empty(k, dtype=np.int64)
    j = 0
    for i in range(n):
        if top[i]:
            tx[j] = x[i]
            ty[j] = y[i]
            th[j] = h[i]
            tu[j] = u[i]
            tv[j] = v[i]
            j += 1
    edge = _outline(tu, tv)
    return tx, ty, th, s, edge, _pixel_noise(th, tu, tv)


@njit(cache=True, nogil=True)
def _spread_within(h, level, half):
    """The spread (robust standard deviation, m) about ``level`` of the heights ``h``
    within ``half`` of it, NaN when none is."""
    dev = np.abs(h - level)
    mad = _hist_quantile(dev, 0.5, 0.0, half, 0.00002)
    return 1.4826 * mad


@njit(cache=True, nogil=True)
def _share_within(x, y, c, s, ca, cb, half_a, half_b):
    """Share of the points (x, y) within the rectangle of centre (ca, cb) and half
    sides ``half_a``, ``half_b`` along the axes a = (c, s) and b = (-s, c)."""
    n = x.shape[0]
    k = 0
    for i in range(n):
        a = x[i] * c + y[i] * s - ca
        b = -x[i] * s + y[i] * c - cb
        if abs(a) <= half_a and abs(b) <= half_b:
            k += 1
    return k / max(n, 1)


@njit(cache=True, nogil=True)
def _parabola_moments(x, y, h, c, s, ca, cb):
    """Sums for the least-squares parabolas of h along the axes a = (c, s) and b =
    (-s, c) about (ca, cb): out[k] = (sum u^0..u^4, sum h u^0..u^2, max |u|) for k = 0
    (a) and 1 (b). Heights are taken about their first value (conditioning)."""
    out = np.zeros((2, 9))
    n = x.shape[0]
    h0 = h[0] if n else 0.0
    for i in range(n):
        a = x[i] * c + y[i] * s - ca
        b = -x[i] * s + y[i] * c - cb
        z = h[i] - h0
        for k in range(2):
            u = a if k == 0 else b
            u2 = u * u
            out[k, 0] += 1.0
            out[k, 1] += u
            out[k, 2] += u2
            out[k, 3] += u2 * u
            out[k, 4] += u2 * u2
            out[k, 5] += z
            out[k, 6] += z * u
            out[k, 7] += z * u2
            if abs(u) > out[k, 8]:
                out[k, 8] = abs(u)
    return out


# -- typed wrappers ------------------------------------------------------------------------

_F = NDArray[np.float64]
_I = NDArray[np.int64]


def top_face_level(h: _F, config: TopFaceConfig) -> tuple[float, float, float]:
    """(level, sigma, half band) of the top face among point heights ``h`` (see
    :func:`_top_face_level`)."""
    level, sigma, band = _top_face_level(
        h, config.band_sigmas, config.min_band_m, config.fallback_sigma_m
    )
    return level, sigma, band


def top_face_sums(
    h: _F, coef: _F, level: float, band: float
) -> tuple[NDArray[np.bool_], int, float]:
    """(members, number, sum of ``coef``) of the points within ``band`` of ``level``."""
    top, k, s = _top_face_sums(h, coef, level, band)
    return top, k, s


def top_face_points(
    x: _F, y: _F, h: _F, coef: _F, u: _I, v: _I, level: float, band: float
) -> tuple[_F, _F, _F, float, NDArray[np.bool_], float]:
    """The top face's x, y, h, the sum of its ``coef``, its outline in the image and the
    noise of its single pixels (m, NaN when too few neighbouring pairs)."""
    tx, ty, th, s, edge, noise = _top_face_points(x, y, h, coef, u, v, level, band)
    return tx, ty, th, s, edge, float(noise)


def spread_within(h: _F, level: float, half: float) -> float:
    """The robust standard deviation about ``level`` of the heights within ``half`` of
    it (NaN when none is)."""
    return float(_spread_within(h, level, half))


def share_within(
    x: _F, y: _F, c: float, s: float, centre: tuple[float, float], half_a: float, half_b: float
) -> float:
    """Share of the points within the rectangle of ``centre`` (x, y) and half sides
    ``half_a`` along (c, s), ``half_b`` along (-s, c)."""
    ca = centre[0] * c + centre[1] * s
    cb = -centre[0] * s + centre[1] * c
    return float(_share_within(x, y, c, s, ca, cb, half_a, half_b))


def extents(
    x: _F, y: _F, c: float, s: float, q: float, bin_m: float
) -> tuple[float, float, float, float]:
    """(a0, a1, b0, b1): the q and 1-q quantiles of the points along (c, s) and (-s, c)."""
    a0, a1, b0, b1 = _extents(x, y, c, s, q, bin_m)
    return a0, a1, b0, b1


def quantile(x: _F, q: float, bin_m: float) -> float:
    """The q-quantile of ``x`` from a histogram of ``bin_m`` bins."""
    return float(_quantile(x, q, bin_m))


def height_moments(h: _F) -> tuple[float, float]:
    """(sum of max(h, 0), sum of max(h, 0)^2) of cell heights (NaN counts as 0)."""
    s1, s2 = _height_moments(h)
    return s1, s2


def parabola_moments(
    x: _F, y: _F, h: _F, c: float, s: float, centre: tuple[float, float]
) -> NDArray[np.float64]:
    """(2, 9) sums of :func:`_parabola_moments` about ``centre`` in the axis frame."""
    return np.asarray(_parabola_moments(x, y, h, c, s, centre[0], centre[1]))
