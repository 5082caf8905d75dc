"""The per-frame pipeline: Frame -> belt-frame points -> height grid -> object mask ->
objects -> measurements. Each stage is one public function; :class:`Pipeline`
holds what is computed once from the calibration and runs them in order.

Steps (the conveyor paper, with the changes noted):

1. Points: ``depth * ray_belt + t`` per pixel, rays precomputed in the belt frame;
   points outside the belt polygon are dropped (the paper's convex-hull test, done
   in belt coordinates as a cell mask, so tall objects near the rails, which the
   camera sees outside the belt's image, keep their tops).
2. Height grid (2-D occupancy grid): mean height above the belt surface model per
   cell, with the point count (numba, one pass with step 1).
3. Object mask: hysteresis on the height (cells above ``high_m``, grown through
   cells above ``low_m``: thin and low parts stay attached), empty cells (occlusion
   shadows) bridged by a closing, majority filter, holes filled.
4. Objects: connected components (OpenCV, 8-connected), the area filter (the
   paper's ``bwareaopen``), then touching boxes split on height steps: a component
   holding two or more flat plateaus (each at least ``plateau_min_width_m`` wide,
   ``plateau_min_area_m2`` large and ``plateau_min_height_m`` high) separated by
   steps of more than ``step_m`` is cut between them. Thin walls, low bases and
   curved tops are never plateaus, so a U-channel or a rod on washers stays whole.
5. Measurements: :func:`app.measure.measure_object` on each object's points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from app import _grid
from app.measure import ObjectMeasurement, measure_object
from app.voxels import VoxelConfig, voxel_objects
from calib.calibration import BeltCalibration
from hw.errors import ConfigError
from hw.frame import Frame

log = logging.getLogger("tofcell.pipeline")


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

    def __init__(self, cal: BeltCalibration, config: PipelineConfig | None = None) -> None:
        self.cal = cal
        self.config = c = config or PipelineConfig()
        if c.mode not in ("grid2d", "voxel3d"):
            raise ConfigError(f"pipeline mode {c.mode!r}: use 'grid2d' or 'voxel3d'")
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
        self._sum = np.zeros((self.nx, self.ny))
        self._sum_r = np.zeros((self.nx, self.ny))
        self._no_amplitude = np.full((H, W), np.nan, dtype=np.float32)
        self._count = np.zeros((self.nx, self.ny), dtype=np.int32)
        self._cell_of_pixel = np.empty((H, W), dtype=np.int64)
        self._points = np.zeros((H, W, 3))
        self._H, self._W = H, W
        #: objects that could not be measured (degenerate shapes), since construction
        self.measure_errors = 0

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
        """Stages 1-2: belt-frame points and the height grid."""
        self._sum.fill(0.0)
        self._sum_r.fill(0.0)
        self._count.fill(0)
        _grid.project_to_grid(
            frame.depth_m,
            self.ray_belt,
            self.t_belt,
            self.belt_cells,
            self.x0,
            self.y0,
            1.0 / self.config.cell_m,
            self._sum,
            self._count,
            self.surface,
            self._cell_of_pixel,
            self._points,
            frame.amplitude if frame.amplitude is not None else self._no_amplitude,
            self._sum_r,
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            h = np.where(self._count > 0, self._sum / self._count, np.nan)
        return HeightGrid(h, self._count.copy(), self.x0, self.y0, self.config.cell_m)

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
        if not np.any(self._count):
            out.reason = "no_valid_pixels"
            return
        if self.config.mode == "voxel3d":
            used = np.flatnonzero(self._cell_of_pixel.ravel() >= 0)
            c = self.config.cell_m
            out.objects = voxel_objects(
                self._points.reshape(-1, 3),
                used,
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
            (self._cell_of_pixel, frame.depth_m, cfg.join_step_m, cfg.join_min_pairs),
        )
        labels, n = split_on_steps(labels, n, grid.height_m, cfg, self.reflectance_grid(frame))
        if n == 0:
            return
        out.objects = self.measure(grid, labels, n)

    def reflectance_grid(self, frame: Frame) -> NDArray[np.float64] | None:
        """Mean amplitude x depth^2 per cell (the reflectivity up to the illumination
        falloff), accumulated by the grid pass of ``frame``; None without amplitude."""
        if frame.amplitude is None:
            return None
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self._count > 0, self._sum_r / self._count, np.nan)

    def measure(
        self, grid: HeightGrid, labels: NDArray[np.int32], n: int
    ) -> list[ObjectMeasurement]:
        """Stage 5 for every labelled object."""
        pix, bounds = _grid.bucket_pixels(self._cell_of_pixel, labels.ravel(), n)
        pts_all = self._points.reshape(-1, 3)
        coef_all = self.area_coef.ravel()
        # a bounding box per label (one pass), then work on the crops
        ii, jj = np.nonzero(labels)
        ll = labels[ii, jj]
        lo_i = np.full(n + 1, labels.shape[0])
        lo_j = np.full(n + 1, labels.shape[1])
        hi_i = np.zeros(n + 1, dtype=np.int64)
        hi_j = np.zeros(n + 1, dtype=np.int64)
        np.minimum.at(lo_i, ll, ii)
        np.minimum.at(lo_j, ll, jj)
        np.maximum.at(hi_i, ll, ii)
        np.maximum.at(hi_j, ll, jj)
        nx, ny = labels.shape
        result = []
        for k in range(1, n + 1):
            p = pix[bounds[k - 1] : bounds[k]]
            if p.size < 10:
                continue
            i0, i1 = max(lo_i[k] - 1, 0), min(hi_i[k] + 2, nx)
            j0, j1 = max(lo_j[k] - 1, 0), min(hi_j[k] + 2, ny)
            mask = (labels[i0:i1, j0:j1] == k).astype(np.uint8)
            seen = grid.count[i0:i1, j0:j1] > 0
            ci, cj = np.nonzero(mask.astype(bool) & seen)  # not the shadow cells
            cells = (ci + i0) * ny + (cj + j0)
            grown = cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)
            at_grid_edge = lo_i[k] == 0 or lo_j[k] == 0 or hi_i[k] == nx - 1 or hi_j[k] == ny - 1
            u, v = p % self._W, p // self._W
            at_image_edge = bool(
                np.any((u < 1) | (u >= self._W - 1) | (v < 1) | (v >= self._H - 1))
            )
            off_view = bool(np.any(grown & ~self.in_view[i0:i1, j0:j1]))
            truncated = off_view or bool(at_grid_edge) or at_image_edge
            if cells.size < 3:
                continue
            try:
                m = measure_object(
                    pts_all[p],
                    coef_all[p],
                    self.camera_height_m,
                    grid.centres(cells),
                    grid.height_m.ravel()[cells],
                    grid.cell_m,
                    truncated,
                    np.stack([u, v], axis=1),
                )
            except Exception:
                self.measure_errors += 1
                log.debug("object %d of a frame could not be measured", k, exc_info=True)
                continue
            result.append(m)
        return result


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
    h = np.nan_to_num(height_m, nan=0.0)
    weak = (h > config.low_m).astype(np.uint8)
    strong = h > config.high_m
    n, lab = cv2.connectedComponents(weak, connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[np.unique(lab[strong])] = True
    keep[0] = False
    mask = keep[lab].astype(np.uint8)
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
    join: tuple[NDArray[np.int64], NDArray[np.float32], float, int] | None = None,
) -> tuple[NDArray[np.int32], int]:
    """Stage 4: 8-connected components of at least ``min_area_m2``; labels 1..n.

    ``join`` = (cell_of_pixel, depth_m, step_m, min_pairs) first joins parts that touch
    in the image (:func:`join_touching_in_image`). With ``seen`` (cells that got
    points), only those count toward the area.
    """
    n, lab = cv2.connectedComponents(mask, connectivity=8)
    if join is not None:
        lab, m = join_touching_in_image(np.asarray(lab, dtype=np.int32), n - 1, *join)
        n = m + 1
    weights = None if seen is None else seen.ravel().astype(np.float64)
    area = np.bincount(lab.ravel(), weights=weights, minlength=n)
    min_cells = int(np.ceil(min_area_m2 / (cell_m * cell_m)))
    keep = np.zeros(n, dtype=np.int32)
    k = 0
    for i in range(1, n):
        if area[i] >= min_cells:
            k += 1
            keep[i] = k
    return keep[lab], k


def join_touching_in_image(
    parts: NDArray[np.int32],
    n: int,
    cell_of_pixel: NDArray[np.int64],
    depth_m: NDArray[np.float32],
    step_m: float,
    min_pairs: int,
) -> tuple[NDArray[np.int32], int]:
    """Join grid parts whose pixels are 4-neighbours in the image across a small depth step.

    A tall part (a U-channel's wall, an angle's upright leg) hides the belt behind it,
    so on the grid it is cut off from the low part it stands on by the empty cells of
    its shadow; in the image the two touch, pixel next to pixel, with a depth step of
    their height difference: the 3-D connection the grid does not show. Parts touching
    along at least ``min_pairs`` pixel pairs with a step below ``step_m`` become one.
    Returns labels 1..n' (0 = no object).
    """
    if n < 2:
        return parts, n
    counts = np.zeros((n + 1, n + 1), dtype=np.int32)
    _grid.touch_counts(np.ascontiguousarray(parts), cell_of_pixel, depth_m, step_m, counts)
    if not counts.any():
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

    In each component, cells with a 4-neighbour more than ``step_m`` higher or lower
    are step cells; the rest fall into connected pieces. A piece is a plateau when it
    is wide, large, high and flat enough (see :class:`PipelineConfig`). With two or
    more plateaus, every cell of the component goes to the plateau whose level is
    nearest its own height among the plateaus within 3 cells, else to the nearest
    plateau. A component with one plateau large enough for two boxes is cut where
    the amplitude shows a seam (:func:`split_on_seam`), given ``reflectance``, the grid
    of mean reflectance per cell. Returns new labels 1..n'.
    """
    c = config.cell_m
    h = np.nan_to_num(height_m, nan=0.0)
    out = np.zeros_like(labels)
    k = 0
    for lab in range(1, n + 1):
        ii, jj = np.nonzero(labels == lab)
        if ii.size == 0:
            continue
        i0, i1, j0, j1 = ii.min(), ii.max() + 1, jj.min(), jj.max() + 1
        comp = labels[i0:i1, j0:j1] == lab
        hc = h[i0:i1, j0:j1]
        big = ii.size * c * c >= 2 * config.plateau_min_area_m2
        pieces = _plateaus(comp, hc, config) if big else []
        by_seam = False
        if (
            len(pieces) == 1
            and reflectance is not None
            and pieces[0].sum() * c * c >= 2 * config.plateau_min_area_m2
        ):
            halves = split_on_seam(pieces[0], reflectance[i0:i1, j0:j1], config)
            if halves:
                pieces, by_seam = halves, True
        if len(pieces) < 2:
            k += 1
            out[ii, jj] = k
            continue
        levels = np.array([float(np.median(hc[p])) for p in pieces])
        dists = np.stack(
            [cv2.distanceTransform((~p).astype(np.uint8), cv2.DIST_L2, 3) for p in pieces]
        )
        err = np.abs(hc[None] - levels[:, None, None])
        score = np.where(dists <= 3.0, err, np.inf) if not by_seam else np.full(err.shape, np.inf)
        choice = np.where(
            np.isfinite(score.min(axis=0)), score.argmin(axis=0), dists.argmin(axis=0)
        )
        view = out[i0:i1, j0:j1]
        for j in range(len(pieces)):
            view[comp & (choice == j)] = k + 1 + j
        k += len(pieces)
    return out, k


def split_on_seam(
    plateau: NDArray[np.bool_], reflectance: NDArray[np.float64], config: PipelineConfig
) -> list[NDArray[np.bool_]]:
    """Two boxes of one height side by side, told apart by the amplitude.

    The plateau's cells are split at the reflectance threshold that best separates
    two classes (Otsu); it is a seam when the classes differ by ``seam_contrast``
    (ratio of medians) and each is one connected, rectangular (fill >= 0.85), wide
    and large enough piece. Returns the two pieces, or [] where the sensor shows no
    seam (boxes of about the same reflectivity are not told apart).
    """
    ok = plateau & np.isfinite(reflectance)
    vals = np.sort(reflectance[ok])
    if vals.size < 20:
        return []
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
    return out


def _plateaus(
    comp: NDArray[np.bool_], h: NDArray[np.float64], config: PipelineConfig
) -> list[NDArray[np.bool_]]:
    """The flat, wide, high pieces of a component between its height steps."""
    c = config.cell_m
    pad = np.pad(np.where(comp, h, np.nan), 1, constant_values=np.nan)
    centre = pad[1:-1, 1:-1]
    step = np.zeros(h.shape, dtype=bool)
    for nb in (pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]):
        step |= np.abs(nb - centre) > config.step_m  # NaN compares False
    rest = (comp & ~step).astype(np.uint8)
    m, lab, stats, _ = cv2.connectedComponentsWithStats(rest, connectivity=4)
    out = []
    for i in range(1, m):
        if stats[i, cv2.CC_STAT_AREA] * c * c < config.plateau_min_area_m2:
            continue
        piece = lab == i
        vals = h[piece]
        if np.median(vals) < config.plateau_min_height_m or vals.std() > config.plateau_flat_m:
            continue
        (_, _), (w1, w2), _ = cv2.minAreaRect(np.argwhere(piece).astype(np.float32))
        if min(w1, w2) * c < config.plateau_min_width_m:
            continue
        out.append(piece)
    return out
