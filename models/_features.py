"""Numba kernels of the shape features (private: use :mod:`models.laplacian`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def voxel_centroids(q, weight, voxel):
    """Weighted centroids (M, 3) and total weights (M,) of the points ``q`` (N, 3)
    with weights ``weight`` (N,) per occupied voxel ``round(q / voxel)``, in
    lexicographic order of the voxels, via an open-addressing hash table (O(N))."""
    n = q.shape[0]
    size = 1
    while size < 2 * n:
        size *= 2
    mask = size - 1
    keys = np.empty((size, 3), dtype=np.int64)
    used = np.zeros(size, dtype=np.bool_)
    sums = np.zeros((size, 3))
    counts = np.zeros(size)
    inv = 1.0 / voxel
    m = 0
    for i in range(n):
        a = np.int64(np.round(q[i, 0] * inv))
        b = np.int64(np.round(q[i, 1] * inv))
        c = np.int64(np.round(q[i, 2] * inv))
        hsh = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
        s = hsh & mask
        while used[s] and not (keys[s, 0] == a and keys[s, 1] == b and keys[s, 2] == c):
            s = (s + 1) & mask
        if not used[s]:
            used[s] = True
            keys[s, 0] = a
            keys[s, 1] = b
            keys[s, 2] = c
            m += 1
        w = weight[i]
        sums[s, 0] += w * q[i, 0]
        sums[s, 1] += w * q[i, 1]
        sums[s, 2] += w * q[i, 2]
        counts[s] += w
    out_keys = np.empty((m, 3), dtype=np.int64)
    out = np.empty((m, 3))
    out_w = np.empty(m)
    k = 0
    for s in range(size):
        if used[s]:
            out_keys[k] = keys[s]
            out[k, 0] = sums[s, 0] / counts[s]
            out[k, 1] = sums[s, 1] / counts[s]
            out[k, 2] = sums[s, 2] / counts[s]
            out_w[k] = counts[s]
            k += 1
    # lexicographic order of the keys (insertion order depends on the point order)
    b = 4194304  # 2^22: |key| < 2^21 (voxels of 1 mm over 2 km)
    order = np.argsort((out_keys[:, 0] * b + out_keys[:, 1]) * b + out_keys[:, 2])
    return out[order], out_w[order]
