"""Numba kernels of the segmentation stage (private: use
:mod:`tofcell.app.vision.segment`). Each kernel is called through its typed wrapper."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import NDArray

if TYPE_CHECKING:
    from tofcell.app.vision.grid import Foreground
    from tofcell.app.vision.scene import Scene


@njit(cache=True, nogil=True)
def _keep_strong(labels, n, h, high, out):
    """out = 1 where the cell's component (``labels`` 1..n-1, 0 = none) holds a cell
    with ``h`` above ``high`` (NaN is not above), else 0."""
    nx, ny = labels.shape
    strong = np.zeros(n, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            if h[i, j] > high:
                strong[labels[i, j]] = True
    strong[0] = False
    for i in range(nx):
        for j in range(ny):
            out[i, j] = 1 if strong[labels[i, j]] else 0


@njit(cache=True, nogil=True)
def _touch_counts(
    parts_flat, border_flat, cell_of_pixel, depth, d_lo, d_hi, fg_pix, n_fg, W, step, counts
):
    """counts[a, b] += 1 for every pair of 4-neighbour pixels in cells of parts a != b
    (labels ``parts_flat`` per cell) whose depths differ by less than ``step``, at
    least one of them foreground (``fg_pix[:n_fg]``; pairs of two belt pixels are
    next to each other on the grid already). Each pair is counted once. Only pixels
    in ``border_flat`` cells (a part's cells within 2 cells of no part) are visited:
    a pixel deeper inside has neighbours of its own part only."""
    H = depth.shape[0] // W
    for k in range(n_fg):
        p = fg_pix[k]
        cp = cell_of_pixel[p]
        if not border_flat[cp]:
            continue
        a = parts_flat[cp]
        if a == 0:
            continue
        v = p // W
        u = p - v * W
        for q in range(4):
            if q == 0:
                if u + 1 >= W:
                    continue
                r = p + 1
            elif q == 1:
                if v + 1 >= H:
                    continue
                r = p + W
            elif q == 2:
                if u == 0:
                    continue
                r = p - 1
            else:
                if v == 0:
                    continue
                r = p - W
            c2 = cell_of_pixel[r]
            if c2 < 0:
                continue
            b = parts_flat[c2]
            if b == 0 or b == a:
                continue
            dr = depth[r]
            if q >= 2 and not (dr >= d_lo[r] and dr <= d_hi[r]):
                continue  # a foreground neighbour behind: counted from its side
            if not abs(depth[p] - dr) < step:
                continue
            if a < b:
                counts[a, b] += 1
            else:
                counts[b, a] += 1


@njit(cache=True, nogil=True)
def _label_bounds(labels, out):
    """out[k] = (i0, i1, j0, j1), the bounding window (exclusive ends) of label k > 0;
    rows of absent labels stay as they are."""
    nx, ny = labels.shape
    n = out.shape[0]
    seen = np.zeros(n, dtype=np.bool_)
    for i in range(nx):
        for j in range(ny):
            k = labels[i, j]
            if k <= 0 or k >= n:
                continue
            if not seen[k]:
                seen[k] = True
                out[k, 0] = i
                out[k, 1] = i + 1
                out[k, 2] = j
                out[k, 3] = j + 1
            else:
                if i < out[k, 0]:
                    out[k, 0] = i
                if i + 1 > out[k, 1]:
                    out[k, 1] = i + 1
                if j < out[k, 2]:
                    out[k, 2] = j
                if j + 1 > out[k, 3]:
                    out[k, 3] = j + 1


# -- typed wrappers ------------------------------------------------------------------------


def keep_strong(
    labels: NDArray[np.int32], n: int, height_m: NDArray[np.float64], high_m: float
) -> NDArray[np.uint8]:
    """1 where the cell's component (``labels`` 1..n-1 of ``n`` labels, 0 = none) holds
    a cell above ``high_m`` (NaN is not above), else 0."""
    out = np.empty(height_m.shape, dtype=np.uint8)
    _keep_strong(labels, n, height_m, high_m, out)
    return out


def touch_counts(
    parts: NDArray[np.int32],
    border: NDArray[np.bool_],
    n: int,
    fg: Foreground,
    scene: Scene,
    step_m: float,
) -> NDArray[np.int32]:
    """(n+1, n+1) counts of :func:`_touch_counts` for parts 1..n of the grid."""
    counts = np.zeros((n + 1, n + 1), dtype=np.int32)
    _touch_counts(
        np.ascontiguousarray(parts, dtype=np.int32).ravel(),
        border.ravel(),
        fg.cell_of_pixel,
        fg.depth_m,
        scene.d_lo,
        scene.d_hi,
        fg.pixel,
        fg.pixel.shape[0],
        scene.shape[1],
        step_m,
        counts,
    )
    return counts


def label_bounds(labels: NDArray[np.int32], n: int) -> NDArray[np.int64]:
    """(n + 1, 4) bounding windows i0, i1, j0, j1 (exclusive ends) of labels 1..n."""
    out = np.zeros((n + 1, 4), dtype=np.int64)
    _label_bounds(np.ascontiguousarray(labels, dtype=np.int32), out)
    return out
