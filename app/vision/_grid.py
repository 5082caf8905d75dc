"""Numba kernels of the grid stage (private: use :mod:`tofcell.app.vision.grid`).

Each kernel is called through the typed wrapper below it."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit
from numpy.typing import NDArray

if TYPE_CHECKING:
    from tofcell.app.vision.grid import GridWorkspace
    from tofcell.app.vision.scene import Scene


@njit(cache=True, nogil=True)
def _off_belt(depth, d_lo, d_hi, out):
    """Indices of the pixels whose depth is not within [d_lo, d_hi] (not the belt,
    invalid ones included) into ``out``; returns their number (branch-free)."""
    n = 0
    for p in range(depth.shape[0]):
        d = depth[p]
        out[n] = p
        n += not (d >= d_lo[p] and d <= d_hi[p])
    return n


@njit(cache=True, nogil=True)
def _project_foreground(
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


# -- typed wrappers ------------------------------------------------------------------------


def off_belt(
    depth: NDArray[np.float32],
    d_lo: NDArray[np.float32],
    d_hi: NDArray[np.float32],
    out: NDArray[np.int32],
) -> int:
    """Indices of the pixels (flat) whose depth is not the belt, into ``out``; their number."""
    return int(_off_belt(depth, d_lo, d_hi, out))


def project_foreground(
    scene: Scene,
    depth: NDArray[np.float32],
    amplitude: NDArray[np.float32],
    off: NDArray[np.int32],
    n_off: int,
    out: GridWorkspace,
) -> int:
    """Project the pixels ``off[:n_off]`` of a frame (flat ``depth`` and ``amplitude``)
    into ``out``, which holds the all-belt state on entry; returns the foreground count
    (see :func:`_project_foreground`)."""
    return int(
        _project_foreground(
            off,
            n_off,
            depth,
            amplitude,
            scene.ray_flat,
            scene.t_belt,
            scene.static_cell,
            scene.belt_cells.ravel(),
            scene.x0_m,
            scene.y0_m,
            1.0 / scene.cell_m,
            scene.nx,
            scene.ny,
            scene.surface_m.ravel(),
            out.sum_h,
            out.count,
            out.sum_r,
            out.n_r,
            out.cell_of_pixel,
            out.fg_pix,
            out.fg_pts,
        )
    )
