"""Numba kernels of the splitting stage (private: use :mod:`tofcell.app.vision.split`).
Each kernel is called through its typed wrapper."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def _step_cells(labels, h, step, out):
    """out[i, j] = a 4-neighbour with the same (non-zero) label differs in ``h`` by
    more than ``step``."""
    nx, ny = labels.shape
    for i in range(nx):
        for j in range(ny):
            lab = labels[i, j]
            if lab == 0:
                continue
            v = h[i, j]
            up = i > 0 and labels[i - 1, j] == lab and abs(h[i - 1, j] - v) > step
            down = i + 1 < nx and labels[i + 1, j] == lab and abs(h[i + 1, j] - v) > step
            left = j > 0 and labels[i, j - 1] == lab and abs(h[i, j - 1] - v) > step
            right = j + 1 < ny and labels[i, j + 1] == lab and abs(h[i, j + 1] - v) > step
            out[i, j] = up or down or left or right


@njit(cache=True, nogil=True)
def _piece_moments(pieces, labels, h, m):
    """Per piece label 0..m-1 of ``pieces``: cell count, sum and sum of squares of
    ``h``, and the ``labels`` value of its cells (the component holding it)."""
    area = np.zeros(m)
    s1 = np.zeros(m)
    s2 = np.zeros(m)
    comp = np.zeros(m, dtype=np.int32)
    nx, ny = pieces.shape
    for i in range(nx):
        for j in range(ny):
            p = pieces[i, j]
            if p == 0:
                continue
            v = h[i, j]
            area[p] += 1.0
            s1[p] += v
            s2[p] += v * v
            comp[p] = labels[i, j]
    return area, s1, s2, comp


# -- typed wrappers ------------------------------------------------------------------------


def step_cells(
    labels: NDArray[np.int32], h: NDArray[np.float64], step_m: float
) -> NDArray[np.bool_]:
    """Cells with a 4-neighbour of the same (non-zero) label more than ``step_m`` higher
    or lower."""
    out = np.zeros(labels.shape, dtype=np.bool_)
    _step_cells(labels, np.ascontiguousarray(h), step_m, out)
    return out


def piece_moments(
    pieces: NDArray[np.int32], labels: NDArray[np.int32], h: NDArray[np.float64], m: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int32]]:
    """Per piece 0..m-1: cell count, sum and sum of squares of ``h``, its component."""
    area, s1, s2, comp = _piece_moments(pieces, labels, h, m)
    return area, s1, s2, comp
