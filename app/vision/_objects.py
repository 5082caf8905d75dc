"""Numba kernels of the measurement orchestration (private: use
:mod:`tofcell.app.vision.objects`). Each kernel is called through its typed wrapper."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import NDArray

from tofcell.app.vision._measure import pixel_mask
from tofcell.app.vision.measure import ObjectPoints

if TYPE_CHECKING:
    from tofcell.app.vision.grid import Foreground


@njit(cache=True, nogil=True)
def _bucket_foreground(cell_of_pixel, fg_pix, n_fg, labels_flat, n):
    """Indices into the foreground list grouped by the label (1..n) of their cell,
    and the bounds: label k's are ``order[bounds[k - 1]:bounds[k]]`` (counting sort)."""
    counts = np.zeros(n + 1, dtype=np.int64)
    for k in range(n_fg):
        counts[labels_flat[cell_of_pixel[fg_pix[k]]]] += 1
    bounds = np.zeros(n + 1, dtype=np.int64)
    for k in range(1, n + 1):
        bounds[k] = bounds[k - 1] + counts[k]
    order = np.empty(bounds[n], dtype=np.int64)
    fill = bounds.copy()
    for k in range(n_fg):
        lab = labels_flat[cell_of_pixel[fg_pix[k]]]
        if lab > 0:
            order[fill[lab - 1]] = k
            fill[lab - 1] += 1
    return order, bounds


@njit(cache=True, nogil=True)
def _gather(sel, fg_pix, fg_pts, coef_all, W):
    """An object's points from the foreground list: rows ``sel`` of it as contiguous
    x, y, h, area coefficient, u, v."""
    n = sel.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    h = np.empty(n)
    coef = np.empty(n)
    u = np.empty(n, dtype=np.int64)
    v = np.empty(n, dtype=np.int64)
    for i in range(n):
        k = sel[i]
        p = fg_pix[k]
        x[i] = fg_pts[k, 0]
        y[i] = fg_pts[k, 1]
        h[i] = fg_pts[k, 2]
        coef[i] = coef_all[p]
        v[i] = p // W
        u[i] = p - v[i] * W
    return x, y, h, coef, u, v


# -- typed wrappers ------------------------------------------------------------------------


def bucket_foreground(
    fg: Foreground, labels: NDArray[np.int32], n: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Rows of the foreground grouped by the label (1..n) of their cell: label k's are
    ``order[bounds[k - 1]:bounds[k]]``."""
    order, bounds = _bucket_foreground(
        fg.cell_of_pixel, fg.pixel, fg.pixel.shape[0], labels.ravel(), n
    )
    return order, bounds


def gather(
    fg: Foreground, rows: NDArray[np.int64], area_coef: NDArray[np.float64], width: int
) -> ObjectPoints:
    """The foreground's rows ``rows`` as an object's points (``area_coef`` (H*W,) per
    pixel, ``width`` the image's)."""
    x, y, h, coef, u, v = _gather(rows, fg.pixel, fg.points, area_coef, width)
    return ObjectPoints(x, y, h, coef, u, v)


@njit(cache=True, nogil=True)
def _unseen_border_share(u, v, depth_flat, W, H):
    """Share of the 4-neighbours outside the pixel set (u, v) that have no valid depth."""
    n = u.shape[0]
    if n == 0:
        return 0.0
    mask, u0, v0 = pixel_mask(u, v)
    hgt, w = mask.shape
    outside = 0
    unseen = 0
    for r in range(hgt):
        for c in range(w):
            if mask[r, c] != 0:
                continue
            if not (
                (r > 0 and mask[r - 1, c] != 0)
                or (r < hgt - 1 and mask[r + 1, c] != 0)
                or (c > 0 and mask[r, c - 1] != 0)
                or (c < w - 1 and mask[r, c + 1] != 0)
            ):
                continue
            uu = c - 1 + u0
            vv = r - 1 + v0
            if uu < 0 or uu >= W or vv < 0 or vv >= H:
                continue
            outside += 1
            d = depth_flat[vv * W + uu]
            if not (d > 0.0):  # NaN or 0: the camera saw nothing there
                unseen += 1
    return unseen / outside if outside > 0 else 0.0


def unseen_border_share(
    u: NDArray[np.int64], v: NDArray[np.int64], depth_flat: NDArray[np.float32], W: int, H: int
) -> float:
    """Share of the pixels just outside an object's pixels ``(u, v)`` (4-neighbours,
    inside the image) where the frame has no valid depth: where the camera does not see,
    the object may go on (a dark surface far out, where the amplitude is too low)."""
    return float(_unseen_border_share(u, v, depth_flat, W, H))
