"""Numba kernels of the per-frame pipeline (private: use :mod:`app.pipeline`)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def off_belt(depth, d_lo, d_hi, out):
    """Indices of the pixels whose depth is not within [d_lo, d_hi] (not the belt,
    invalid ones included) into ``out``; returns their number (branch-free)."""
    n = 0
    for p in range(depth.shape[0]):
        d = depth[p]
        out[n] = p
        n += not (d >= d_lo[p] and d <= d_hi[p])
    return n


@njit(cache=True)
def project_foreground(
    off,
    n_off,
    depth,
    amplitude,
    ray,
    t_belt,
    static_cell,
    belt_flat,
    x0,
    y0,
    inv_cell,
    nx,
    ny,
    surface_flat,
    sum_h,
    count,
    sum_r,
    n_r,
    cell_of_pixel,
    fg_pix,
    fg_pts,
):
    """The height grid from one frame: projects the pixels that are not the belt.

    All arrays flat (one entry per pixel or per cell; ``ray`` is (H*W, 3), the pixel's
    ray in the belt frame, so a point is ``depth * ray + t_belt``). On entry ``count``
    holds every cell's pixels at belt level and ``cell_of_pixel`` the cell of every
    pixel at belt level (``static_cell``, -1 off the belt cells): the belt as seen
    when the frame is all belt. Each pixel ``off[:n_off]`` (not within the foreground
    margin of the belt, see :func:`off_belt`) leaves its belt-level cell; if its depth
    is valid (> 0) its point, if it falls in a belt cell (``belt_flat``), adds its
    height above the surface model to ``sum_h``, one to ``count``, its reflectance
    proxy ``amplitude * depth**2`` to ``sum_r`` (and one to ``n_r``) where the
    amplitude is not NaN, and is appended to ``fg_pix`` (pixel index) and ``fg_pts``
    (x, y, height). Returns the foreground count.
    """
    tx = t_belt[0]
    ty = t_belt[1]
    tz = t_belt[2]
    n_fg = 0
    for k in range(n_off):
        p = off[k]
        c0 = static_cell[p]
        if c0 >= 0:
            count[c0] -= 1
        c = -1
        d = depth[p]
        if d > 0.0:  # NaN and zero are invalid
            x = d * ray[p, 0] + tx
            y = d * ray[p, 1] + ty
            fi = (x - x0) * inv_cell
            fj = (y - y0) * inv_cell
            if fi >= 0.0 and fj >= 0.0 and fi < nx and fj < ny:
                cc = int(fi) * ny + int(fj)
                if belt_flat[cc]:
                    h = d * ray[p, 2] + tz - surface_flat[cc]
                    sum_h[cc] += h
                    count[cc] += 1
                    a = amplitude[p]
                    if a == a:
                        sum_r[cc] += a * d * d
                        n_r[cc] += 1
                    fg_pix[n_fg] = p
                    fg_pts[n_fg, 0] = x
                    fg_pts[n_fg, 1] = y
                    fg_pts[n_fg, 2] = h
                    n_fg += 1
                    c = cc
        cell_of_pixel[p] = c
    return n_fg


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
def touch_counts(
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


@njit(cache=True)
def bucket_foreground(cell_of_pixel, fg_pix, n_fg, labels_flat, n):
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


@njit(cache=True)
def step_cells(labels, h, step, out):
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


@njit(cache=True)
def label_bounds(labels, out):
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


@njit(cache=True)
def piece_moments(pieces, labels, h, m):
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


@njit(cache=True)
def keep_strong(labels, n, h, high, out):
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
