"""Stages 1-2: frame subtraction, projection of the foreground, the height grid.

Frame subtraction against the known scene (the Teizer paper): a pixel whose depth
lies within ``fg_margin_m`` (in height) of the calibrated belt surface along its
ray is the belt, counted in its cell at belt level with height 0; every other pixel
becomes a point ``depth * ray_belt + t`` (rays precomputed in the belt frame, see
:mod:`tofcell.app.vision.scene`). Points outside the belt cells are dropped (the
paper's convex-hull test, done in belt coordinates as a cell mask, so tall objects
near the rails, which the camera sees outside the belt's image, keep their tops).
The height grid (2-D occupancy grid) is the mean height above the belt surface
model per cell, with the point count (numba, one pass over the pixels; the later
stages only visit the foreground points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision import _grid
from tofcell.app.vision.scene import Scene
from tofcell.hw.frame import Frame


@dataclass(frozen=True, eq=False)
class HeightGrid:
    """Mean height above the belt surface per cell (NaN where no point fell)."""

    height_m: NDArray[np.float64]  # (nx, ny)
    count: NDArray[np.int32]
    x0_m: float
    y0_m: float
    cell_m: float

    def centres(self, flat_index: NDArray[np.int64]) -> NDArray[np.float64]:
        """Belt-frame (x, y) centres (M, 2) of the cells with flat indices (M,)."""
        ny = self.height_m.shape[1]
        i, j = np.divmod(flat_index, ny)
        return np.stack(
            [self.x0_m + (i + 0.5) * self.cell_m, self.y0_m + (j + 0.5) * self.cell_m], axis=1
        )


@dataclass(frozen=True, eq=False)
class Foreground:
    """One frame's foreground: the pixels that are not the belt and fell in a belt cell.

    Flat pixel index ``v * W + u``, flat cell index ``i * ny + j`` (see
    :class:`~tofcell.app.vision.scene.Scene`).
    """

    #: (N,) flat pixel index of each foreground point
    pixel: NDArray[np.int32]
    #: (N, 3) belt-frame x, y and height above the belt surface model of each point
    points: NDArray[np.float64]
    #: (H*W,) flat cell of every pixel (the belt cell of a belt pixel, the cell of a
    #: foreground point, -1 for pixels in no belt cell)
    cell_of_pixel: NDArray[np.int32]
    #: (H*W,) the frame's depth, flat
    depth_m: NDArray[np.float32]
    #: (nx, ny) sum of amplitude * depth^2 of the foreground points with an amplitude
    sum_reflectance: NDArray[np.float64]
    #: (nx, ny) number of those points
    n_reflectance: NDArray[np.int32]
    #: the frame had an amplitude image
    has_amplitude: bool


class GridWorkspace:
    """Buffers of :func:`project` reused from frame to frame (one frame's worth of
    allocation and page faults saved). The :class:`Foreground` of a call made with a
    workspace holds views of it: valid until the next call with the same workspace."""

    def __init__(self, scene: Scene) -> None:
        H, W = scene.shape
        cells = scene.n_cells
        self.sum_h = np.zeros(cells)
        self.sum_r = np.zeros(cells)
        self.n_r = np.zeros(cells, dtype=np.int32)
        self.count = np.zeros(cells, dtype=np.int32)
        self.off = np.empty(H * W, dtype=np.int32)
        self.cell_of_pixel = np.empty(H * W, dtype=np.int32)
        self.fg_pix = np.empty(H * W, dtype=np.int32)
        self.fg_pts = np.empty((H * W, 3))
        self._no_amplitude: NDArray[np.float32] | None = None
        self._shape = (H, W, cells)

    @property
    def no_amplitude(self) -> NDArray[np.float32]:
        """(H*W,) NaN: the amplitude of a frame without one."""
        if self._no_amplitude is None:
            self._no_amplitude = np.full(self.off.shape, np.nan, dtype=np.float32)
        return self._no_amplitude

    def reset(self, scene: Scene) -> None:
        """The all-belt state of ``scene`` (what :func:`project` starts from)."""
        H, W = scene.shape
        if self._shape != (H, W, scene.n_cells):
            raise ValueError(f"workspace of {self._shape} used with a scene of {(H, W)}")
        self.sum_h.fill(0.0)
        self.sum_r.fill(0.0)
        self.n_r.fill(0)
        np.copyto(self.count, scene.static_count)
        np.copyto(self.cell_of_pixel, scene.static_cell)


def project(
    frame: Frame, scene: Scene, workspace: GridWorkspace | None = None
) -> tuple[HeightGrid, Foreground]:
    """Stages 1-2 for one frame: the height grid and the foreground.

    ``frame.depth_m`` must have the scene's shape. Without ``workspace`` every array
    is new; with one, the foreground's arrays are views of it (see
    :class:`GridWorkspace`) and the height grid is a copy.
    """
    if frame.depth_m.shape != scene.shape:
        raise ValueError(f"frame of {frame.depth_m.shape}, scene of {scene.shape}")
    ws = GridWorkspace(scene) if workspace is None else workspace
    ws.reset(scene)
    depth = np.ascontiguousarray(frame.depth_m.reshape(-1), dtype=np.float32)
    amp = ws.no_amplitude if frame.amplitude is None else frame.amplitude.reshape(-1)
    n_off = _grid.off_belt(depth, scene.d_lo, scene.d_hi, ws.off)
    n_fg = _grid.project_foreground(scene, depth, amp, ws.off, n_off, ws)
    count = ws.count.reshape(scene.nx, scene.ny).copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.where(count > 0, ws.sum_h.reshape(count.shape) / count, np.nan)
    grid = HeightGrid(h, count, scene.x0_m, scene.y0_m, scene.cell_m)
    fg = Foreground(
        pixel=ws.fg_pix[:n_fg],
        points=ws.fg_pts[:n_fg],
        cell_of_pixel=ws.cell_of_pixel,
        depth_m=depth,
        sum_reflectance=ws.sum_r.reshape(scene.nx, scene.ny),
        n_reflectance=ws.n_r.reshape(scene.nx, scene.ny),
        has_amplitude=frame.amplitude is not None,
    )
    return grid, fg


def reflectance_grid(fg: Foreground) -> NDArray[np.float64] | None:
    """Mean amplitude x depth^2 per cell (the reflectivity up to the illumination
    falloff) over the foreground points; None without amplitude."""
    if not fg.has_amplitude:
        return None
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(fg.n_reflectance > 0, fg.sum_reflectance / fg.n_reflectance, np.nan)
