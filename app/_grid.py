"""Numba kernels of the per-frame pipeline (private: use :mod:`app.pipeline`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def project_to_grid(
    depth,
    ray_belt,
    t_belt,
    belt_cells,
    x0,
    y0,
    inv_cell,
    sum_h,
    count,
    surface,
    cell_of_pixel,
    points,
    amplitude,
    sum_r,
):
    """Depth (H, W) -> belt-frame points and a height grid, in one pass.

    ``ray_belt[v, u]`` is the pixel's ray (x/z, y/z, 1) rotated into the belt frame,
    so the point is ``depth * ray_belt + t_belt``. Pixels with a valid depth (> 0)
    whose point falls in a grid cell on the belt (``belt_cells``: the paper's
    convex-hull test, done in belt coordinates) add their height above the surface
    model (``point.z - surface[i, j]``) to ``sum_h[i, j]`` and one to ``count``;
    ``cell_of_pixel`` gets the flat cell index (or -1) and ``points`` the point
    (x, y, height above the surface); ``sum_r`` accumulates the reflectance proxy
    ``amplitude * depth**2`` (NaN amplitudes add nothing). Returns the pixels used.
    """
    H, W = depth.shape
    nx, ny = sum_h.shape
    n = 0
    for v in range(H):
        for u in range(W):
            cell_of_pixel[v, u] = -1
            d = depth[v, u]
            if not d > 0.0:  # NaN and zero are invalid
                continue
            x = d * ray_belt[v, u, 0] + t_belt[0]
            y = d * ray_belt[v, u, 1] + t_belt[1]
            z = d * ray_belt[v, u, 2] + t_belt[2]
            fi = (x - x0) * inv_cell
            fj = (y - y0) * inv_cell
            if fi < 0.0 or fj < 0.0:
                continue
            i = int(fi)
            j = int(fj)
            if i >= nx or j >= ny or not belt_cells[i, j]:
                continue
            h = z - surface[i, j]
            sum_h[i, j] += h
            count[i, j] += 1
            a = amplitude[v, u]
            if a == a:
                sum_r[i, j] += a * d * d
            cell_of_pixel[v, u] = i * ny + j
            points[v, u, 0] = x
            points[v, u, 1] = y
            points[v, u, 2] = h
            n += 1
    return n


@njit(cache=True)
def bin_voxels(points, used, x0, y0, inv, low, nz, counts):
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


@njit(cache=True)
def label6(full, labels):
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


@njit(cache=True)
def touch_counts(parts, cell_of_pixel, depth, step, counts):
    """counts[a, b] += 1 for every pair of 4-neighbour pixels of parts a != b (cells'
    labels in ``parts``, flat cell index per pixel in ``cell_of_pixel``) whose depths
    differ by less than ``step``."""
    H, W = depth.shape
    flat = parts.ravel()
    for v in range(H):
        for u in range(W):
            c = cell_of_pixel[v, u]
            if c < 0:
                continue
            a = flat[c]
            if a == 0:
                continue
            for q in range(2):
                vv = v + q
                uu = u + 1 - q
                if vv >= H or uu >= W:
                    continue
                c2 = cell_of_pixel[vv, uu]
                if c2 < 0:
                    continue
                b = flat[c2]
                if b == 0 or b == a or not abs(depth[v, u] - depth[vv, uu]) < step:
                    continue
                if a < b:
                    counts[a, b] += 1
                else:
                    counts[b, a] += 1


@njit(cache=True)
def bucket_pixels(cell_of_pixel, labels_flat, n):
    """Flat pixel indices grouped by the label (1..n) of their cell, and the bounds:
    the pixels of label k are ``pix[bounds[k - 1]:bounds[k]]`` (counting sort)."""
    cop = cell_of_pixel.ravel()
    counts = np.zeros(n + 1, dtype=np.int64)
    for p in range(cop.shape[0]):
        c = cop[p]
        if c >= 0:
            counts[labels_flat[c]] += 1
    bounds = np.zeros(n + 1, dtype=np.int64)
    for k in range(1, n + 1):
        bounds[k] = bounds[k - 1] + counts[k]
    pix = np.empty(bounds[n], dtype=np.int64)
    fill = bounds.copy()
    for p in range(cop.shape[0]):
        c = cop[p]
        if c >= 0:
            k = labels_flat[c]
            if k > 0:
                pix[fill[k - 1]] = p
                fill[k - 1] += 1
    return pix, bounds
