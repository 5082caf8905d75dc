"""Numba kernels of the 3-D occupancy grid mode (private: use
:mod:`tofcell.app.vision.voxels`). Each kernel is called through its typed wrapper."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, nogil=True)
def _bin_voxels(points, used, x0, y0, inv, low, nz, counts):
    """Count the points (rows ``used`` of (N, 3) x, y, height) above ``low`` per voxel."""
    nx, ny, _ = counts.shape
    for p in range(used.shape[0]):
        q = used[p]
        x = points[q, 0]
        y = points[q, 1]
        h = points[q, 2]
        if h <= low:
            continue
        i = int((x - x0) * inv)
        j = int((y - y0) * inv)
        k = int(h * inv)
        if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
            counts[i, j, k] += 1


@njit(cache=True, nogil=True)
def _label6(full, labels):
    """6-connected labelling of a 3-D boolean grid by breadth-first search; returns n."""
    nx, ny, nz = full.shape
    queue = np.empty((nx * ny * nz, 3), dtype=np.int32)
    n = 0
    for i0 in range(nx):
        for j0 in range(ny):
            for k0 in range(nz):
                if not full[i0, j0, k0] or labels[i0, j0, k0] != 0:
                    continue
                n += 1
                labels[i0, j0, k0] = n
                head = 0
                tail = 1
                queue[0, 0] = i0
                queue[0, 1] = j0
                queue[0, 2] = k0
                while head < tail:
                    i = queue[head, 0]
                    j = queue[head, 1]
                    k = queue[head, 2]
                    head += 1
                    for d in range(6):
                        a = i + (d == 0) - (d == 1)
                        b = j + (d == 2) - (d == 3)
                        c = k + (d == 4) - (d == 5)
                        inside = 0 <= a < nx and 0 <= b < ny and 0 <= c < nz
                        if inside and full[a, b, c] and labels[a, b, c] == 0:
                            labels[a, b, c] = n
                            queue[tail, 0] = a
                            queue[tail, 1] = b
                            queue[tail, 2] = c
                            tail += 1
    return n


# -- typed wrappers ------------------------------------------------------------------------


def bin_voxels(
    points: NDArray[np.float64],
    used: NDArray[np.int64],
    x0_m: float,
    y0_m: float,
    voxel_m: float,
    low_m: float,
    shape: tuple[int, int, int],
) -> NDArray[np.int32]:
    """Points per voxel (nx, ny, nz) of the rows ``used`` of (N, 3) x, y, height that
    lie above ``low_m``, voxels of ``voxel_m`` from (``x0_m``, ``y0_m``, 0)."""
    counts = np.zeros(shape, dtype=np.int32)
    _bin_voxels(points, used, x0_m, y0_m, 1.0 / voxel_m, low_m, shape[2], counts)
    return counts


def label6(full: NDArray[np.bool_]) -> tuple[NDArray[np.int32], int]:
    """6-connected labels 1..n of a 3-D boolean grid, and n."""
    labels = np.zeros(full.shape, dtype=np.int32)
    n = _label6(full, labels)
    return labels, int(n)
