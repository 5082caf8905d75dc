"""The per-frame pipeline: Frame -> belt-frame points -> height grid -> object mask ->
objects -> measurements. Each stage is one public function; :class:`Pipeline`
holds what is computed once from the calibration and runs them in order.

Steps (the conveyor paper, with the changes noted):

1. Points: frame subtraction against the known scene (the Teizer paper): a pixel
   whose depth lies within ``fg_margin_m`` (in height) of the calibrated belt
   surface along its ray is the belt, counted in its cell at belt level with height
   0; every other pixel becomes a point ``depth * ray_belt + t`` (rays precomputed in
   the belt frame). Points outside the belt polygon are dropped (the paper's
   convex-hull test, done in belt coordinates as a cell mask, so tall objects near
   the rails, which the camera sees outside the belt's image, keep their tops).
2. Height grid (2-D occupancy grid): mean height above the belt surface model per
   cell, with the point count (numba, one pass over the pixels; the later passes
   only visit the foreground points).
3. Object mask: hysteresis on the height (cells above ``high_m``, grown through
   cells above ``low_m``: thin and low parts stay attached), empty cells (occlusion
   shadows) bridged by a closing, majority filter, holes filled.
4. Objects: connected components (OpenCV, 8-connected), the area filter (the
   paper's ``bwareaopen``), then touching boxes split on height steps: a component
   holding two or more flat plateaus (each at least ``plateau_min_width_m`` wide,
   ``plateau_min_area_m2`` large and ``plateau_min_height_m`` high) separated by
   steps of more than ``step_m`` is cut between them. Thin walls, low bases and
   curved tops are never plateaus, so a U-channel or a rod on washers stays whole.
5. Measurements: :func:`app.measure.measure_points` on each object's points.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app import _grid, _measure
from tofcell.app.measure import ObjectMeasurement, measure_points
from tofcell.app.voxels import VoxelConfig, voxel_objects
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.errors import ConfigError
from tofcell.hw.frame import Frame
from tofcell.models.laplacian import FeatureParams, feature_vector

log = logging.getLogger("tofcell.pipeline")

#: an object with a pixel this close to the image border is truncated
EDGE_PX = 3


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the per-frame pipeline (metres)."""

    cell_m: float = 0.005
    high_m: float = 0.005
    low_m: float = 0.003
    #: parts whose pixels touch in the image with a depth step below this are one object
    #: (a wall and the base it stands on, across the wall's occlusion shadow) ...
    join_step_m: float = 0.08
    #: ... where they touch along at least this many pixel pairs
    join_min_pairs: int = 3
    majority: bool = True
    min_area_m2: float = 0.0008
    #: the belt polygon shrunk by this much (mixed pixels at the rails)
    belt_margin_m: float = 0.005
    #: a pixel within this height of the belt surface (along its ray) is the belt,
    #: height 0, not projected: symmetric, so the belt's noise averages out as before
    fg_margin_m: float = 0.003
    #: touching objects: split at height steps larger than this between plateaus ...
    step_m: float = 0.008
    #: ... of at least this width, area and height, and flat within plateau_flat_m (std)
    plateau_min_width_m: float = 0.04
    plateau_min_area_m2: float = 0.004
    plateau_min_height_m: float = 0.02
    plateau_flat_m: float = 0.004
    #: equal-height touching boxes: split where the reflectance of one plateau falls
    #: into two rectangles differing by this ratio (see split_on_seam)
    seam_contrast: float = 1.3
    #: "grid2d": the conveyor paper's height grid (boxes, tools); "voxel3d": Teizer's
    #: 3-D occupancy grid (irregular objects, obstacles), see app.voxels
    mode: str = "grid2d"
    voxel: VoxelConfig = field(default_factory=VoxelConfig)


@dataclass
class HeightGrid:
    """Mean height above the belt surface per cell (NaN where no point fell)."""

    height_m: NDArray[np.float64]  # (nx, ny)
    count: NDArray[np.int32]
    x0_m: float
    y0_m: float
    cell_m: float

    def centres(self, flat_index: NDArray[np.int64]) -> NDArray[np.float64]:
        ny = self.height_m.shape[1]
        i, j = np.divmod(flat_index, ny)
        return np.stack(
            [self.x0_m + (i + 0.5) * self.cell_m, self.y0_m + (j + 0.5) * self.cell_m], axis=1
        )


@dataclass
class FrameObjects:
    """What the pipeline found in one frame."""

    counter: int
    device_ns: int
    objects: list[ObjectMeasurement] = field(default_factory=list)
    #: why the frame gave no objects, if it was unusable ("" when fine)
    reason: str = ""


class Pipeline:
    """Per-frame pipeline for one calibration. Not thread-safe (reuses buffers)."""

    def __init__(
        self,
        cal: BeltCalibration,
        config: PipelineConfig | None = None,
        features: FeatureParams | None = None,
    ) -> None:
        """``features``: compute the classifier's shape features (see
        :func:`models.laplacian.feature_vector`) of every whole object."""
        self.cal = cal
        self.features = features
        self.config = c = config or PipelineConfig()
        if c.mode not in ("grid2d", "voxel3d"):
            raise ConfigError(f"pipeline mode {c.mode!r}: use 'grid2d' or 'voxel3d'")
        if c.mode == "voxel3d" and c.voxel.low_m < c.fg_margin_m:
            raise ConfigError(
                f"voxel.low_m {c.voxel.low_m} is below fg_margin_m {c.fg_margin_m}: the points "
                "between are taken as the belt and never reach the voxels"
            )
        cam = cal.camera
        H, W = cam.shape
        R = cal.T_belt_from_camera[:3, :3]
        rays = cam.normalized_rays()
        ray3 = np.concatenate([rays, np.ones((H, W, 1))], axis=2)
        self.ray_belt = np.ascontiguousarray(ray3 @ R.T)
        self.t_belt = np.ascontiguousarray(cal.T_belt_from_camera[:3, 3])
        poly = cal.belt_polygon_m
        x0, y0 = poly.min(axis=0)
        x1, y1 = poly.max(axis=0)
        self.x0, self.y0 = float(x0), float(y0)
        self.nx = int(np.ceil((x1 - x0) / c.cell_m))
        self.ny = int(np.ceil((y1 - y0) / c.cell_m))
        xc = self.x0 + (np.arange(self.nx) + 0.5) * c.cell_m
        yc = self.y0 + (np.arange(self.ny) + 0.5) * c.cell_m
        XC, YC = np.meshgrid(xc, yc, indexing="ij")
        self.surface = np.ascontiguousarray(cal.surface(XC, YC))
        self.belt_cells = _inside_polygon(poly, XC, YC, c.belt_margin_m)
        self.in_view = self.belt_cells & self._cells_in_view(XC, YC)
        # footprint area of each pixel on a plane parallel to the belt: D^2 * coef
        n = cal.plane.normal
        jac = _pixel_jacobian(rays)
        self.area_coef = jac / np.abs(ray3 @ n) ** 3
        self.camera_height_m = float(cal.plane.offset)
        self._ray = np.ascontiguousarray(self.ray_belt.reshape(-1, 3), dtype=np.float32)
        self._static_cell, self._d_lo, self._d_hi = belt_depth_bounds(
            self._ray, self.t_belt, poly, self.belt_cells, self.surface, self.x0, self.y0, c
        )
        self._belt_flat = np.ascontiguousarray(self.belt_cells.ravel())
        self._surface_flat = np.ascontiguousarray(self.surface.ravel())
        cells = self.nx * self.ny
        self._sum = np.zeros(cells)
        self._sum_r = np.zeros(cells)
        self._n_r = np.zeros(cells, dtype=np.int32)
        self._count = np.zeros(cells, dtype=np.int32)
        on = self._static_cell[self._static_cell >= 0]
        self._static_count = np.bincount(on, minlength=cells).astype(np.int32)
        self._off = np.empty(H * W, dtype=np.int32)
        self._no_amplitude = np.full(H * W, np.nan, dtype=np.float32)
        self._cell_of_pixel = np.empty(H * W, dtype=np.int32)
        self._fg_pix = np.empty(H * W, dtype=np.int32)
        self._fg_pts = np.empty((H * W, 3))
        self._n_fg = 0
        self._depth = np.empty(H * W, dtype=np.float32)  # the frame's, flat
        self._H, self._W = H, W
        #: objects that could not be measured (degenerate shapes), since construction
        self.measure_errors = 0
        #: objects too small for shape features, since construction
        self.feature_errors = 0

    def warm_up(self) -> FrameObjects:
        """Run every stage once on a synthetic frame (the empty belt with a 100 mm box
        under the camera) so that no numba kernel compiles or loads on a live frame."""
        cam = self.cal.camera
        rays = cam.normalized_rays()
        ray3 = np.concatenate([rays, np.ones((*cam.shape, 1))], axis=2)
        denom = -(ray3 @ self.cal.plane.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(denom > 1e-6, self.cal.plane.offset / denom, np.nan)
        H, W = cam.shape
        box = (slice(H // 3, 2 * H // 3), slice(W // 3, 2 * W // 3))
        depth[box] *= (self.cal.plane.offset - 0.1) / self.cal.plane.offset
        depth32 = depth.astype(np.float32)
        amp = np.full(cam.shape, 500.0, np.float32)
        return self.process(Frame(depth32, amp, 0, 0, 0, cam))

    def _cells_in_view(self, XC: NDArray[np.float64], YC: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Cells whose belt-level centre the camera sees (inside the image, 2 px in)."""
        T_cb = np.linalg.inv(self.cal.T_belt_from_camera)
        pts = np.stack([XC.ravel(), YC.ravel(), np.zeros(XC.size)], axis=1)
        cam = pts @ T_cb[:3, :3].T + T_cb[:3, 3]
        uv = self.cal.camera.project(cam)
        H, W = self.cal.camera.shape
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (cam[:, 2] > 0) & (u >= 2) & (u < W - 2) & (v >= 2) & (v < H - 2)
        return ok.reshape(XC.shape)

    # -- stages ------------------------------------------------------------------------
    def height_grid(self, frame: Frame) -> HeightGrid:
        """Stages 1-2: the foreground points and the height grid."""
        self._sum.fill(0.0)
        self._sum_r.fill(0.0)
        self._n_r.fill(0)
        np.copyto(self._count, self._static_count)
        np.copyto(self._cell_of_pixel, self._static_cell)
        self._depth = np.ascontiguousarray(frame.depth_m.reshape(-1), dtype=np.float32)
        amp = self._no_amplitude if frame.amplitude is None else frame.amplitude.reshape(-1)
        n_off = _grid.off_belt(self._depth, self._d_lo, self._d_hi, self._off)
        self._n_fg = _grid.project_foreground(
            self._off,
            n_off,
            self._depth,
            amp,
            self._ray,
            self.t_belt,
            self._static_cell,
            self._belt_flat,
            self.x0,
            self.y0,
            1.0 / self.config.cell_m,
            self.nx,
            self.ny,
            self._surface_flat,
            self._sum,
            self._count,
            self._sum_r,
            self._n_r,
            self._cell_of_pixel,
            self._fg_pix,
            self._fg_pts,
        )
        count = self._count.reshape(self.nx, self.ny).copy()
        with np.errstate(invalid="ignore", divide="ignore"):
            h = np.where(count > 0, self._sum.reshape(count.shape) / count, np.nan)
        return HeightGrid(h, count, self.x0, self.y0, self.config.cell_m)

    def foreground(self) -> tuple[NDArray[np.int32], NDArray[np.float64]]:
        """The last frame's foreground: flat pixel indices (N,) and points (N, 3) as
        belt-frame x, y and height above the belt surface (views of reused buffers)."""
        n = self._n_fg
        return self._fg_pix[:n], self._fg_pts[:n]

    def touch_counts(self, parts: NDArray[np.int32], n: int) -> NDArray[np.int32]:
        """(n+1, n+1) upper-triangular counts of 4-neighbour pixel pairs of the last frame
        between grid parts ``parts`` (labels 1..n per cell) across a depth step below
        ``join_step_m`` (see :func:`join_touching_in_image`)."""
        counts = np.zeros((n + 1, n + 1), dtype=np.int32)
        inside = (parts > 0).astype(np.uint8)
        border = (inside > 0) & (cv2.erode(inside, np.ones((5, 5), np.uint8)) == 0)
        _grid.touch_counts(
            np.ascontiguousarray(parts, dtype=np.int32).ravel(),
            border.ravel(),
            self._cell_of_pixel,
            self._depth,
            self._d_lo,
            self._d_hi,
            self._fg_pix,
            self._n_fg,
            self._W,
            self.config.join_step_m,
            counts,
        )
        return counts

    def process(self, frame: Frame) -> FrameObjects:
        """All stages; an unusable frame gives no objects and the reason, never an
        exception (a fault inside a stage is logged and counted as ``pipeline_error``)."""
        out = FrameObjects(frame.counter, frame.device_ns)
        if frame.depth_m.shape != self.cal.camera.shape:
            out.reason = "wrong_shape"
            return out
        try:
            self._stages(frame, out)
        except Exception:
            log.exception("frame %d could not be processed", frame.counter)
            out.objects, out.reason = [], "pipeline_error"
        return out

    def _stages(self, frame: Frame, out: FrameObjects) -> None:
        grid = self.height_grid(frame)
        if not np.any(grid.count):
            out.reason = "no_valid_pixels"
            return
        if self.config.mode == "voxel3d":
            _, pts = self.foreground()
            c = self.config.cell_m
            out.objects = voxel_objects(
                pts,
                np.arange(pts.shape[0]),
                self.x0,
                self.y0,
                (self.nx * c, self.ny * c),
                self.config.voxel,
                self.in_view,
                c,
            )
            return
        cfg = self.config
        labels, n = label_objects(
            object_mask(grid.height_m, cfg),
            cfg.min_area_m2,
            cfg.cell_m,
            grid.count > 0,
            self.touch_counts,
            cfg.join_min_pairs,
        )
        labels, n = split_on_steps(labels, n, grid.height_m, cfg, self.reflectance_grid(frame))
        if n == 0:
            return
        out.objects = self.measure(grid, labels, n)

    def reflectance_grid(self, frame: Frame) -> NDArray[np.float64] | None:
        """Mean amplitude x depth^2 per cell (the reflectivity up to the illumination
        falloff) over the foreground points of ``frame`` (its last grid pass); None
        without amplitude."""
        if frame.amplitude is None:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.where(self._n_r > 0, self._sum_r / self._n_r, np.nan)
        return r.reshape(self.nx, self.ny)

    def measure(
        self, grid: HeightGrid, labels: NDArray[np.int32], n: int
    ) -> list[ObjectMeasurement]:
        """Stage 5 for every labelled object, on its foreground points."""
        fg_pix, fg_pts = self.foreground()
        order, bounds = _grid.bucket_foreground(
            self._cell_of_pixel, fg_pix, fg_pix.shape[0], labels.ravel(), n
        )
        coef_all = self.area_coef.ravel()
        bounds_ij = _label_bounds(labels, n)  # a window per label, then work on the crops
        nx, ny = labels.shape
        result = []
        for k in range(1, n + 1):
            sel = order[bounds[k - 1] : bounds[k]]
            if sel.size < 10:
                continue
            lo_i, hi_i, lo_j, hi_j = bounds_ij[k].tolist()
            i0, i1 = max(lo_i - 1, 0), min(hi_i + 1, nx)
            j0, j1 = max(lo_j - 1, 0), min(hi_j + 1, ny)
            mask = (labels[i0:i1, j0:j1] == k).astype(np.uint8)
            seen = grid.count[i0:i1, j0:j1] > 0
            ci, cj = np.nonzero(mask.astype(bool) & seen)  # not the shadow cells
            if ci.size < 3:
                continue
            cells = (ci + i0) * ny + (cj + j0)
            grown = cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)
            at_grid_edge = lo_i == 0 or lo_j == 0 or hi_i == nx or hi_j == ny
            x, y, h, coef, u, v = _measure.gather(sel, fg_pix, fg_pts, coef_all, self._W)
            # within EDGE_PX of the image border: the last pixels before it are often
            # mixed or invalid, so a cut object need not reach the border itself
            e, W, H = EDGE_PX, self._W, self._H
            at_image_edge = bool(u.min() < e or u.max() >= W - e or v.min() < e or v.max() >= H - e)
            off_view = bool(np.any(grown & ~self.in_view[i0:i1, j0:j1]))
            truncated = off_view or bool(at_grid_edge) or at_image_edge
            try:
                m = measure_points(
                    x,
                    y,
                    h,
                    coef,
                    u,
                    v,
                    self.camera_height_m,
                    grid.centres(cells),
                    grid.height_m.ravel()[cells],
                    grid.cell_m,
                    truncated,
                )
            except Exception:
                self.measure_errors += 1
                log.debug("object %d of a frame could not be measured", k, exc_info=True)
                continue
            if self.features is not None and not m.truncated:
                m = self._with_features(m, x, y, h)
            result.append(m)
        return result

    def _with_features(
        self,
        m: ObjectMeasurement,
        x: NDArray[np.float64],
        y: NDArray[np.float64],
        h: NDArray[np.float64],
    ) -> ObjectMeasurement:
        assert self.features is not None
        try:
            f = feature_vector(np.stack([x, y, h], axis=1), m, self.features)
        except ValueError:  # too few points for the graph: no features, still an object
            self.feature_errors += 1
            return m
        return dataclasses.replace(m, features=f)


def belt_depth_bounds(
    ray: NDArray[np.float32],
    t_belt: NDArray[np.float64],
    poly: NDArray[np.float64],
    belt_cells: NDArray[np.bool_],
    surface: NDArray[np.float64],
    x0: float,
    y0: float,
    config: PipelineConfig,
) -> tuple[NDArray[np.int32], NDArray[np.float32], NDArray[np.float32]]:
    """The known scene per pixel, for frame subtraction: (static_cell, d_lo, d_hi).

    ``static_cell``: the flat grid cell where the pixel's ray meets the belt surface
    model, -1 where that is not a belt cell. A depth in ``[d_lo, d_hi]`` is within
    ``fg_margin_m`` (in height) of the surface there: the belt, not projected. For a
    pixel off the belt cells ``d_hi`` is infinite and ``d_lo`` the depth where its ray
    leaves the column above the belt polygon (widened by what a cell holds beyond its
    centre), 0 when it never enters it: a point beyond cannot fall in a belt cell.
    ``ray`` is (H*W, 3) in the belt frame, ``t_belt`` the camera centre there.
    """
    c = config.cell_m
    nx, ny = belt_cells.shape
    r = ray.astype(np.float64)
    tx, ty, tz = (float(v) for v in t_belt)
    rz = r[:, 2]
    down = rz < -1e-9
    safe_rz = np.where(down, rz, -1.0)

    def cell_at(level: NDArray[np.float64]) -> NDArray[np.int64]:
        d = (level - tz) / safe_rz
        i = np.floor((d * r[:, 0] + tx - x0) / c)
        j = np.floor((d * r[:, 1] + ty - y0) / c)
        ok = down & (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = np.where(ok, i * ny + j, 0).astype(np.int64)
        ok &= belt_cells.ravel()[flat]
        return np.where(ok, flat, -1)

    cell = cell_at(np.zeros(rz.shape))
    s = np.where(cell >= 0, surface.ravel()[np.maximum(cell, 0)], 0.0)
    cell = cell_at(s)  # once more at the surface model's level there
    on_belt = cell >= 0
    s = np.where(on_belt, surface.ravel()[np.maximum(cell, 0)], 0.0)
    m = config.fg_margin_m
    d_lo_belt = (s + m - tz) / safe_rz
    d_hi_belt = (s - m - tz) / safe_rz
    # off the belt cells: the depth interval inside the widened polygon's column
    lo = np.zeros(rz.shape)
    hi = np.full(rz.shape, np.inf)
    pts = np.asarray(poly, dtype=np.float64)
    if _signed_area(pts) < 0:
        pts = pts[::-1]
    widen = c / np.sqrt(2.0) - config.belt_margin_m + 1e-4
    for k in range(len(pts)):
        p, q = pts[k], pts[(k + 1) % len(pts)]
        e = q - p
        nrm = np.array([e[1], -e[0]]) / np.hypot(*e)  # outward for counter-clockwise
        rhs = widen + nrm @ (p - np.array([tx, ty]))  # nrm . (t + d r) - nrm . p <= widen
        slope = r[:, 0] * nrm[0] + r[:, 1] * nrm[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / slope
        hi = np.where(slope > 1e-12, np.minimum(hi, bound), hi)
        lo = np.where(slope < -1e-12, np.maximum(lo, bound), lo)
        never = (np.abs(slope) <= 1e-12) & (rhs < 0)
        hi = np.where(never, -1.0, hi)
    d_lo_off = np.where(lo <= hi, np.maximum(hi, 0.0), 0.0)
    d_lo = np.where(on_belt, d_lo_belt, d_lo_off).astype(np.float32)
    d_hi = np.where(on_belt, d_hi_belt, np.inf).astype(np.float32)
    return cell.astype(np.int32), d_lo, d_hi


def _signed_area(pts: NDArray[np.float64]) -> float:
    x, y = pts[:, 0], pts[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _inside_polygon(
    poly: NDArray[np.float64], X: NDArray[np.float64], Y: NDArray[np.float64], margin_m: float
) -> NDArray[np.bool_]:
    """Points (X, Y) inside a convex polygon by more than ``margin_m``."""
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    d = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in pts])
    return (d > margin_m).reshape(X.shape)


def _pixel_jacobian(rays: NDArray[np.float64]) -> NDArray[np.float64]:
    """|det d(x/z, y/z) / d(u, v)| per pixel, from the ray grid (central differences)."""
    dx_du = np.gradient(rays[..., 0], axis=1)
    dx_dv = np.gradient(rays[..., 0], axis=0)
    dy_du = np.gradient(rays[..., 1], axis=1)
    dy_dv = np.gradient(rays[..., 1], axis=0)
    return np.abs(dx_du * dy_dv - dx_dv * dy_du)


def object_mask(height_m: NDArray[np.float64], config: PipelineConfig) -> NDArray[np.uint8]:
    """Stage 3: cells that belong to objects (uint8 0/1, same shape as the grid).

    Hysteresis: components of cells above ``low_m`` that hold a cell above
    ``high_m``; then a 3x3 majority filter (a cell is set when 5 of the 9 are) and
    hole filling.
    """
    h = np.ascontiguousarray(height_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        weak = (h > config.low_m).astype(np.uint8)  # NaN (no points) is not
    n, lab = cv2.connectedComponents(weak, connectivity=8)
    mask = np.empty(h.shape, dtype=np.uint8)
    _grid.keep_strong(lab, n, h, config.high_m, mask)
    if config.majority:
        votes = cv2.boxFilter(
            mask, cv2.CV_16U, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT
        )
        mask = (votes >= 5).astype(np.uint8)
    return fill_holes(mask)


def fill_holes(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Set the cells of a 0/1 mask that no path of unset cells connects to the border."""
    padded = np.pad(mask, 1)
    flood = padded.copy()
    ff = np.zeros((padded.shape[0] + 2, padded.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 1)
    holes = flood[1:-1, 1:-1] == 0
    out = mask.copy()
    out[holes] = 1
    return out


def label_objects(
    mask: NDArray[np.uint8],
    min_area_m2: float,
    cell_m: float,
    seen: NDArray[np.bool_] | None = None,
    touch: Callable[[NDArray[np.int32], int], NDArray[np.int32]] | None = None,
    min_pairs: int = 3,
) -> tuple[NDArray[np.int32], int]:
    """Stage 4: 8-connected components of at least ``min_area_m2``; labels 1..n.

    ``touch(parts, n)`` (e.g. :meth:`Pipeline.touch_counts`) first joins parts that
    touch in the image along at least ``min_pairs`` pixel pairs
    (:func:`join_touching_in_image`). With ``seen`` (cells that got points), only
    those count toward the area.
    """
    n, lab = cv2.connectedComponents(mask, connectivity=8)
    if touch is not None and n > 2:
        parts = np.asarray(lab, dtype=np.int32)
        lab, m = join_touching_in_image(parts, n - 1, touch(parts, n - 1), min_pairs)
        n = m + 1
    weights = None if seen is None else seen.ravel().astype(np.float64)
    area = np.bincount(lab.ravel(), weights=weights, minlength=n)
    min_cells = int(np.ceil(min_area_m2 / (cell_m * cell_m)))
    keep = np.zeros(n, dtype=np.int32)
    big = np.flatnonzero(area[1:] >= min_cells) + 1
    keep[big] = np.arange(1, big.size + 1, dtype=np.int32)
    return keep[lab], int(big.size)


def join_touching_in_image(
    parts: NDArray[np.int32], n: int, counts: NDArray[np.int32], min_pairs: int
) -> tuple[NDArray[np.int32], int]:
    """Join grid parts whose pixels are 4-neighbours in the image across a small depth step.

    A tall part (a U-channel's wall, an angle's upright leg) hides the belt behind it,
    so on the grid it is cut off from the low part it stands on by the empty cells of
    its shadow; in the image the two touch, pixel next to pixel, with a depth step of
    their height difference: the 3-D connection the grid does not show. ``counts[a, b]``
    (a < b) holds the pixel pairs of parts a and b with a step below the join step
    (:meth:`Pipeline.touch_counts`); parts touching along at least ``min_pairs`` become
    one. Returns labels 1..n' (0 = no object).
    """
    if n < 2 or not counts.any():
        return parts, n
    parent = list(range(n + 1))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a_, b_ in np.argwhere(counts >= min_pairs).tolist():
        ra, rb = root(a_), root(b_)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(n + 1)])
    _, new = np.unique(roots, return_inverse=True)  # root 0 (no object) stays 0
    return new[parts].astype(np.int32), int(new.max())


def split_on_steps(
    labels: NDArray[np.int32],
    n: int,
    height_m: NDArray[np.float64],
    config: PipelineConfig,
    reflectance: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.int32], int]:
    """Cut components that hold several plateaus apart at the height steps between them.

    In each component, cells with a 4-neighbour of the same component more than
    ``step_m`` higher or lower are step cells; the rest fall into connected pieces. A
    piece is a plateau when it is wide, large, high and flat enough (see
    :class:`PipelineConfig`; level and flatness are the piece's mean and standard
    deviation). With two or more plateaus, every cell of the component goes to the
    plateau whose level is nearest its own height among the plateaus within 3 cells,
    else to the nearest plateau. A component with one plateau large enough for two
    boxes is cut where the amplitude shows a seam (:func:`split_on_seam`), given
    ``reflectance``, the grid of mean reflectance per cell. Returns new labels 1..n'.
    """
    c = config.cell_m
    h = np.nan_to_num(height_m, nan=0.0)
    plateaus = _plateaus(labels, n, h, config)
    remap = np.zeros(n + 1, dtype=np.int32)
    cuts: list[tuple[int, int, tuple[slice, slice], list[NDArray[np.bool_]], bool]] = []
    k = 0
    for lab in range(1, n + 1):
        pieces = plateaus.get(lab, [])
        by_seam = False
        window = pieces[0][0] if pieces else (slice(0, 0), slice(0, 0))
        masks = [m for _, m in pieces]
        if (
            len(masks) == 1
            and reflectance is not None
            and masks[0].sum() * c * c >= 2 * (config.plateau_min_area_m2)
        ):
            halves = split_on_seam(masks[0], reflectance[window], config)
            if halves:
                masks, by_seam = halves, True
        if len(masks) < 2:
            k += 1
            remap[lab] = k
            continue
        cuts.append((lab, k, window, masks, by_seam))
        k += len(masks)
    out = remap[labels]
    for lab, k0, window, masks, by_seam in cuts:
        comp = labels[window] == lab
        hc = h[window]
        levels = np.array([float(np.median(hc[p])) for p in masks])
        dists = np.stack(
            [cv2.distanceTransform((~p).astype(np.uint8), cv2.DIST_L2, 3) for p in masks]
        )
        err = np.abs(hc[None] - levels[:, None, None])
        score = np.where(dists <= 3.0, err, np.inf) if not by_seam else np.full(err.shape, np.inf)
        choice = np.where(
            np.isfinite(score.min(axis=0)), score.argmin(axis=0), dists.argmin(axis=0)
        )
        view = out[window]
        for j in range(len(masks)):
            view[comp & (choice == j)] = k0 + 1 + j
    return out, k


def split_on_seam(
    plateau: NDArray[np.bool_], reflectance: NDArray[np.float64], config: PipelineConfig
) -> list[NDArray[np.bool_]]:
    """Two boxes of one height side by side, told apart by the amplitude.

    The plateau's cells are split at the reflectance threshold that best separates
    two classes (Otsu); it is a seam when the classes differ by ``seam_contrast``
    (ratio of medians), each is one connected, rectangular (fill >= 0.85), wide
    and large enough piece, and the contrast is a step at the boundary between
    them: the cells within 3 cells of it differ by ``seam_contrast`` too (a smooth
    change of amplitude along a long object, from the illumination falling off
    towards the image corners, is not a seam). Returns the two pieces, or [] where
    the sensor shows no seam (boxes of about the same reflectivity are not told
    apart).
    """
    ok = plateau & np.isfinite(reflectance)
    vals = reflectance[ok]
    if vals.size < 20 or vals.max() < config.seam_contrast * vals.min():
        return []  # (the medians of two classes lie between the extremes)
    vals = np.sort(vals)
    # Otsu on the sorted values: the split i maximising i (n - i) (mean_hi - mean_lo)^2
    n = vals.size
    csum = np.cumsum(vals)
    i = np.arange(1, n)
    m_lo = csum[:-1] / i
    m_hi = (csum[-1] - csum[:-1]) / (n - i)
    thr = float(vals[int(np.argmax(i * (n - i) * (m_hi - m_lo) ** 2))])
    lo_m = ok & (reflectance <= thr)
    hi_m = ok & (reflectance > thr)
    if np.median(reflectance[hi_m]) < config.seam_contrast * np.median(reflectance[lo_m]):
        return []
    out = []
    c = config.cell_m
    for g in (lo_m, hi_m):
        m, lab, stats, _ = cv2.connectedComponentsWithStats(g.astype(np.uint8), connectivity=4)
        if m < 2:
            return []
        big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        piece = lab == big
        area = int(stats[big, cv2.CC_STAT_AREA])
        if area < 0.9 * g.sum() or area * c * c < config.plateau_min_area_m2:
            return []
        (_, _), (w1, w2), _ = cv2.minAreaRect(np.argwhere(piece).astype(np.float32))
        if min(w1, w2) * c < config.plateau_min_width_m or area < 0.85 * (w1 + 1) * (w2 + 1):
            return []
        out.append(piece)
    near = np.ones((7, 7), np.uint8)
    lo_band = out[0] & cv2.dilate(out[1].astype(np.uint8), near).astype(bool)
    hi_band = out[1] & cv2.dilate(out[0].astype(np.uint8), near).astype(bool)
    if np.median(reflectance[hi_band]) < config.seam_contrast * np.median(reflectance[lo_band]):
        return []
    return out


def _plateaus(
    labels: NDArray[np.int32], n: int, h: NDArray[np.float64], config: PipelineConfig
) -> dict[int, list[tuple[tuple[slice, slice], NDArray[np.bool_]]]]:
    """The flat, wide, high pieces between the height steps of every component, by
    component: (the component's bounding window, the piece's mask in that window)."""
    c = config.cell_m
    step = np.zeros(labels.shape, dtype=np.bool_)
    lab = np.ascontiguousarray(labels, dtype=np.int32)
    _grid.step_cells(lab, np.ascontiguousarray(h), config.step_m, step)
    rest = ((lab > 0) & ~step).astype(np.uint8)
    m, plab = cv2.connectedComponents(rest, connectivity=4)
    if m < 2:
        return {}
    area, s1, s2, comp_of = _grid.piece_moments(plab, lab, h, m)
    area[0] = 1.0  # (the background, never a plateau)
    mean = s1 / area
    std = np.sqrt(np.maximum(s2 / area - mean * mean, 0.0))
    ok = (
        (area * c * c >= config.plateau_min_area_m2)
        & (mean >= config.plateau_min_height_m)
        & (std <= config.plateau_flat_m)
    )
    ok[0] = False
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return {}
    bounds = _label_bounds(lab, n)
    out: dict[int, list[tuple[tuple[slice, slice], NDArray[np.bool_]]]] = {}
    for p in cand.tolist():
        comp = int(comp_of[p])
        i0, i1, j0, j1 = bounds[comp]
        window = (slice(i0, i1), slice(j0, j1))
        piece = plab[window] == p
        (_, _), (w1, w2), _ = cv2.minAreaRect(np.argwhere(piece).astype(np.float32))
        if min(w1, w2) * c < config.plateau_min_width_m:
            continue
        out.setdefault(comp, []).append((window, piece))
    return out


def _label_bounds(labels: NDArray[np.int32], n: int) -> NDArray[np.int64]:
    """(n + 1, 4) bounding windows i0, i1, j0, j1 (exclusive ends) of labels 1..n."""
    out = np.zeros((n + 1, 4), dtype=np.int64)
    _grid.label_bounds(np.ascontiguousarray(labels, dtype=np.int32), out)
    return out
