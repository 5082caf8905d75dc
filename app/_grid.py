"""Numba kernels of the per-frame pipeline (private: use :mod:`app.pipeline`)."""

from __future__ import annotations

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
):
    """Depth (H, W) -> belt-frame points and a height grid, in one pass.

    ``ray_belt[v, u]`` is the pixel's ray (x/z, y/z, 1) rotated into the belt frame,
    so the point is ``depth * ray_belt + t_belt``. Pixels with a valid depth (> 0)
    whose point falls in a grid cell on the belt (``belt_cells``: the paper's
    convex-hull test, done in belt coordinates) add their height above the surface
    model (``point.z - surface[i, j]``) to ``sum_h[i, j]`` and one to ``count``;
    ``cell_of_pixel`` gets the flat cell index (or -1) and ``points`` the point
    (x, y, height above the surface). Returns the number of pixels used.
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
            cell_of_pixel[v, u] = i * ny + j
            points[v, u, 0] = x
            points[v, u, 1] = y
            points[v, u, 2] = h
            n += 1
    return n
