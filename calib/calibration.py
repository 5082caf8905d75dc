"""Belt calibration from frames of the empty belt, and its versioned JSON file.

Belt frame: x downstream along the belt (the direction whose image points toward
``downstream``, default ``+u`` = image right), y across the belt (z x x, to the
left looking downstream), z up from the belt plane toward the camera. The origin
is on the belt centreline (midway between the fitted belt edges), at the point
closest to the foot of the camera (the camera centre projected onto the plane).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.calib.edges import (
    LINE_WIDTH_PX,
    EdgeReference,
    EdgeSampler,
    compare_edges,
    lines_direction,
    reference_from,
    sample_positions,
)
from tofcell.calib.errors import BeltNotEmpty, CalibrationError
from tofcell.calib.plane import Plane, ransac_plane
from tofcell.calib.region import (
    BeltEdges,
    fit_edges,
    hull_polygon,
    largest_component,
    mbr,
    polygon_mask,
)
from tofcell.calib.static_scene import StaticScene, static_scene
from tofcell.calib.surface import SurfaceModel, fit_surface
from tofcell.hw.errors import ConfigError
from tofcell.hw.files import read_text
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics, depth_to_points, undistort_normalized
from tofcell.hw.settings import SHARE, Between, Checked, Ge, Gt, Range

FORMAT = "tofcell.calibration"
#: the file's version: 2 added ``drift_reference`` (the belt edges the drift check
#: compares); a version 1 file still loads (its drift check derives what it can)
VERSION = 2
#: the versions this code reads
READS_VERSIONS = (1, 2)
SOFTWARE_VERSION = "0.1.0"
#: the highest degree of the belt surface polynomial: 6 (28 coefficients) is far more
#: than a belt's sag and the multipath bias need
MAX_SURFACE_DEGREE = 6
_log = logging.getLogger(__name__)
_DOWNSTREAM = {"+u": (1.0, 0.0), "-u": (-1.0, 0.0), "+v": (0.0, 1.0), "-v": (0.0, -1.0)}


@dataclass(frozen=True)
class CalibrationParams(Checked):
    """Settings of :func:`calibrate` (lengths in metres), its refusal limits included."""

    #: RANSAC: a point within this distance of a plane hypothesis supports it
    ransac_threshold_m: Annotated[float, Gt(0.0)] = 0.005
    #: ... or within this many standard errors of its mean depth, when more (the noise
    #: measured from the frames per block, see ``noise_block_px``: a noisier or higher
    #: camera's belt is no less flat)
    ransac_sigmas: Annotated[float, Gt(0.0)] = 4.0
    #: RANSAC: plane hypotheses tried
    ransac_iterations: Annotated[int, Ge(1)] = 300
    #: seed of the random choices (the same frames give the same calibration)
    seed: Annotated[int, Ge(0)] = 0
    #: refused when less than this share of the pixels is valid in the mean depth
    min_valid_share: Annotated[float, SHARE] = 0.30
    #: a pixel enters the temporal average if valid in at least this share of frames
    min_pixel_valid_share: Annotated[float, SHARE] = 0.5
    #: refused when the plane is tilted more than this from the optical axis
    max_tilt_deg: Annotated[float, Range(0.0, 90.0, lo_open=True, hi_open=True)] = 45.0
    #: refused when less than this share of the belt region's valid pixels fits the plane
    min_inlier_share: Annotated[float, SHARE] = 0.95
    #: a frame with ``object_min_pixels`` belt pixels whose window mean (see
    #: ``object_window_px``) lies this far above the plane, and more than
    #: ``object_height_sigmas`` of the noise measured there, in patches of at least
    #: ``object_patch_px`` square, has objects on it (refused); the floor of the test,
    #: for a camera with little noise (sag, multipath and wiggling stay below it)
    object_height_m: Annotated[float, Gt(0.0)] = 0.004
    #: the objects-on-belt test scales with the camera's noise: a window mean is high
    #: when more than this many standard deviations (dimensionless) of the window means'
    #: noise above the plane (measured from the frames themselves, see ``noise_block_px``)
    object_height_sigmas: Annotated[float, Gt(0.0)] = 5.0
    #: heights are averaged over windows of this many pixels square before the test (the
    #: noise of the mean of n x n pixels is about 1/n of a pixel's, a flat object's
    #: height stays): an object is at least this wide to be seen
    object_window_px: Annotated[int, Ge(1)] = 7
    #: the noise is measured in blocks of this many pixels square (it grows with the
    #: range and toward the image corners): the robust spread of the window means'
    #: frame-to-frame differences there (a still object cancels, one moving along
    #: raises it little)
    noise_block_px: Annotated[int, Ge(2)] = 32
    #: see ``object_height_m``
    object_min_pixels: Annotated[int, Ge(1)] = 40
    #: objects are patches of high pixels at least this wide (an opening of this size
    #: removes scattered noise)
    object_patch_px: Annotated[int, Ge(1)] = 3
    #: degree of the polynomial surface model of the belt's residual height (0: flat)
    surface_degree: Annotated[int, Between(0, MAX_SURFACE_DEGREE)] = 3
    #: the image direction that points downstream: "+u", "-u", "+v" or "-v"
    downstream: Literal["+u", "-u", "+v", "-v"] = "+u"
    #: belt region shrunk by this many pixels for the object check (mixed pixels at rails)
    edge_margin_px: Annotated[int, Ge(0)] = 6
    #: refused when a region of interest holds fewer valid pixels
    min_roi_pixels: Annotated[int, Ge(3)] = 1000
    #: refused when the belt region holds fewer pixels
    min_region_pixels: Annotated[int, Ge(3)] = 1000
    #: the drift check finds the belt edges again on this many lines of pixels across
    #: the belt (image columns or rows, every pixel of each), spread along it
    drift_edge_lines: Annotated[int, Ge(8)] = 40
    #: ... where a pixel within this height of the free belt's plane is belt, or within
    #: ``drift_edge_band_sigmas`` of one frame's noise measured on the belt, if more
    drift_edge_band_m: Annotated[float, Gt(0.0)] = 0.010
    #: see ``drift_edge_band_m`` (dimensionless)
    drift_edge_band_sigmas: Annotated[float, Gt(0.0)] = 4.0


@dataclass(frozen=True)
class BeltCalibration:
    """Everything the pipeline needs to measure in the belt frame."""

    camera: Intrinsics
    plane: Plane
    T_belt_from_camera: NDArray[np.float64]
    pixel_polygon: NDArray[np.float64]  # (K, 2) u, v
    belt_polygon_m: NDArray[np.float64]  # (K, 2) x, y
    belt_mbr: dict[str, Any]
    belt_width_m: float
    surface: SurfaceModel
    quality: dict[str, float]
    source: dict[str, Any] = field(default_factory=dict)
    #: what each pixel saw of the empty cell (None: a calibration file from before it
    #: was kept; then nothing beside the belt polygon is watched)
    static: StaticScene | None = None
    #: the belt edges as the drift check sees them in the calibration's frames (None: a
    #: version 1 file; the drift check then derives them from the static scene)
    edges: EdgeReference | None = None

    # -- geometry ------------------------------------------------------------------------
    def to_belt(self, points_cam: NDArray[np.float64]) -> NDArray[np.float64]:
        """Camera-frame points (..., 3) to the belt frame."""
        R = self.T_belt_from_camera[:3, :3]
        return np.asarray(points_cam @ R.T + self.T_belt_from_camera[:3, 3])

    def region_mask(self, margin_px: int = 0) -> NDArray[np.bool_]:
        """Pixels (H, W) inside the belt region, optionally shrunk by ``margin_px``."""
        m = polygon_mask(self.pixel_polygon, self.camera.shape)
        if margin_px > 0:
            k = 2 * margin_px + 1
            m = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        return m

    def height_above_belt(self, depth_m: NDArray[np.float32]) -> NDArray[np.float64]:
        """Height (m) of every pixel's point above the modelled belt surface (NaN invalid)."""
        p = self.to_belt(depth_to_points(depth_m, self.camera.normalized_rays()))
        return np.asarray(p[..., 2] - self.surface(p[..., 0], p[..., 1]))

    # -- file ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "software_version": SOFTWARE_VERSION,
            "frame_convention": (
                "belt frame: x downstream, y across (left looking downstream), z up from the "
                "belt plane; origin on the belt centreline closest to the camera's foot point; "
                "metres"
            ),
            "camera": self.camera.to_dict(),
            "plane": {"normal_cam": self.plane.normal.tolist(), "distance_m": self.plane.offset},
            "T_belt_from_camera": self.T_belt_from_camera.tolist(),
            "belt_region": {
                "pixel_polygon": self.pixel_polygon.tolist(),
                "belt_polygon_m": self.belt_polygon_m.tolist(),
                "mbr": self.belt_mbr,
                "width_m": self.belt_width_m,
            },
            "surface_model": self.surface.to_dict(),
            "quality": self.quality,
            "source": self.source,
            **({"static_scene": self.static.to_dict()} if self.static is not None else {}),
            **({"drift_reference": self.edges.to_dict()} if self.edges is not None else {}),
        }

    def to_json_bytes(self) -> bytes:
        """The calibration file's bytes: :meth:`to_dict` as indented JSON, UTF-8, one
        final newline (what :meth:`save` writes, and what a teaching session keeps)."""
        return (json.dumps(self.to_dict(), indent=2) + "\n").encode()

    def save(
        self,
        path: str | os.PathLike[str],
        also: tuple[tuple[str | os.PathLike[str], bytes], ...] = (),
    ) -> None:
        """Write the calibration file through :mod:`tofcell.hw.files`: an existing file
        is replaced only by the complete new one (a full disk leaves it as it was).
        ``also``: further outputs (path, bytes; the report image) written with it, none
        put in place before all are written."""
        from tofcell.hw.files import write_all

        write_all([(path, self.to_json_bytes()), *also])


def load_calibration(path: str | os.PathLike[str]) -> BeltCalibration:
    """Read and check a calibration file; every error names the file and field."""
    p = Path(path)
    try:
        d = json.loads(read_text(p, "the calibration"))
    except ConfigError as e:  # cannot be read, too large or not text: a calibration's fault
        raise CalibrationError(str(e)) from None
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    return from_dict(d, str(p))


def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise CalibrationError(f"{where}: missing field {key!r}")
    return d[key]


def _array(value: Any, shape: tuple[int | None, ...], where: str) -> NDArray[np.float64]:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: expected numbers") from None
    if a.ndim != len(shape) or any(
        s is not None and s != n for s, n in zip(shape, a.shape, strict=True)
    ):
        raise CalibrationError(f"{where}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibrationError(f"{where}: values must be finite")
    return a


def from_dict(d: Any, where: str) -> BeltCalibration:
    if _get(d, "format", where) != FORMAT:
        raise CalibrationError(f"{where}: field 'format' is {d['format']!r}, not {FORMAT!r}")
    version = _get(d, "version", where)
    if version not in READS_VERSIONS:
        raise CalibrationError(
            f"{where}: version {version!r} is not supported (this reads "
            f"{', '.join(map(str, READS_VERSIONS))})"
        )
    try:
        camera = Intrinsics.from_dict(_get(d, "camera", where), f"{where}: camera")
    except ConfigError as e:
        raise CalibrationError(str(e)) from None
    plane_d = _get(d, "plane", where)
    normal = _array(
        _get(plane_d, "normal_cam", f"{where}: plane"), (3,), f"{where}: plane.normal_cam"
    )
    if abs(np.linalg.norm(normal) - 1.0) > 1e-6:
        raise CalibrationError(f"{where}: plane.normal_cam is not a unit vector")
    distance = float(
        _array(_get(plane_d, "distance_m", f"{where}: plane"), (), f"{where}: plane.distance_m")
    )
    if not distance > 0:
        raise CalibrationError(f"{where}: plane.distance_m must be > 0")
    T = _array(_get(d, "T_belt_from_camera", where), (4, 4), f"{where}: T_belt_from_camera")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise CalibrationError(f"{where}: T_belt_from_camera is not a rigid transform")
    region = _get(d, "belt_region", where)
    pix = _array(
        _get(region, "pixel_polygon", f"{where}: belt_region"),
        (None, 2),
        f"{where}: belt_region.pixel_polygon",
    )
    poly = _array(
        _get(region, "belt_polygon_m", f"{where}: belt_region"),
        (None, 2),
        f"{where}: belt_region.belt_polygon_m",
    )
    if len(pix) < 3 or len(poly) < 3:
        raise CalibrationError(f"{where}: belt_region polygons need at least 3 vertices")
    surface = SurfaceModel.from_dict(_get(d, "surface_model", where), f"{where}: surface_model")
    quality = _get(d, "quality", where)
    if not isinstance(quality, dict):
        raise CalibrationError(f"{where}: quality must be an object")
    return BeltCalibration(
        camera=camera,
        plane=Plane(normal, distance),
        T_belt_from_camera=T,
        pixel_polygon=pix,
        belt_polygon_m=poly,
        belt_mbr=_get(region, "mbr", f"{where}: belt_region"),
        belt_width_m=float(_get(region, "width_m", f"{where}: belt_region")),
        surface=surface,
        quality=quality,
        source=d.get("source", {}),
        static=_static_of(d, camera, where),
        edges=(
            EdgeReference.from_dict(d["drift_reference"], f"{where}: drift_reference", camera.shape)
            if version >= 2 and d.get("drift_reference") is not None
            else None
        ),
    )


def _static_of(d: dict[str, Any], camera: Intrinsics, where: str) -> StaticScene | None:
    if "static_scene" not in d:
        return None
    st = StaticScene.from_dict(d["static_scene"], f"{where}: static_scene")
    if st.shape != camera.shape:
        raise CalibrationError(
            f"{where}: static_scene is {st.shape[1]}x{st.shape[0]}, the camera "
            f"{camera.width}x{camera.height}"
        )
    return st


# ----------------------------------------------------------------------------------------


def average_depth(frames: list[Frame], min_pixel_valid_share: float) -> NDArray[np.float32]:
    """Per-pixel temporal mean of the depth (NaN where valid in too few frames)."""
    stack = np.stack([f.depth_m for f in frames])
    valid = np.isfinite(stack)
    count = valid.sum(axis=0)
    total = np.where(valid, stack, 0.0).sum(axis=0, dtype=np.float64)
    mean = np.where(
        count >= max(1, math.ceil(min_pixel_valid_share * len(frames))),
        total / np.maximum(count, 1),
        np.nan,
    )
    return mean.astype(np.float32)


@dataclass(frozen=True, eq=False)
class _DepthAverage:
    """Step 1: the temporal mean depth of the frames and its validity."""

    depth_m: NDArray[np.float32]
    valid: NDArray[np.bool_]
    valid_share: float
    #: (H, W) noise (1 sigma, m) of one frame's depth, measured per block (NaN: one frame)
    noise_m: NDArray[np.float64]
    #: (H, W) standard error of each pixel's mean depth (m; NaN: not measured)
    sigma_mean_m: NDArray[np.float64]
    #: what each pixel saw of the empty cell
    static: StaticScene


@dataclass(frozen=True, eq=False)
class _PlaneFit:
    """Step 2: the belt plane and the points it was fitted to."""

    #: (H, W, 3) camera-frame points of the mean depth
    points: NDArray[np.float64]
    #: (H, W) the pixels the plane was fitted to (valid, inside the region of interest)
    candidates: NDArray[np.bool_]
    plane: Plane
    #: over the candidates: within the RANSAC threshold of the plane
    inliers: NDArray[np.bool_]
    tilt_deg: float


@dataclass(frozen=True, eq=False)
class _BeltRegion:
    """Step 3: the belt in the image."""

    #: (H, W) the largest connected set of plane inliers
    region: NDArray[np.bool_]
    #: (K, 2) its convex hull, u, v
    polygon: NDArray[np.float64]
    #: (H, W) pixels inside the hull (and the region of interest)
    hull_mask: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class _BeltFrame:
    """Step 5: the belt frame."""

    T_belt_from_camera: NDArray[np.float64]
    edges: BeltEdges


def calibrate(
    frames: list[Frame],
    roi_uv: NDArray[np.float64] | None = None,
    params: CalibrationParams | None = None,
    source: dict[str, Any] | None = None,
) -> BeltCalibration:
    """Calibrate the belt from frames of the empty belt.

    Steps: (1) temporal mean depth per pixel (:func:`_average`); (2) RANSAC + PCA
    plane on the points (inside ``roi_uv`` if given: the paper's manual selection,
    :func:`_fit_plane`); (3) belt region = largest connected set of plane inliers,
    its convex hull in the image (:func:`_belt_region`); (4) refuse frames with
    objects on the belt, too few valid pixels or a tilt beyond limits
    (:func:`_check_empty`); (5) belt axis from straight-line fits to both belt edges,
    origin on the centreline (:func:`_belt_frame`); (6) polynomial surface model of
    the residual heights and (7) quality figures (:func:`_surface_and_quality`).

    Raises:
        CalibrationError: with the reason, when the frames are not an empty belt.
    """
    p = params or CalibrationParams()
    if p.downstream not in _DOWNSTREAM:
        raise ConfigError(f"downstream {p.downstream!r}: use one of {sorted(_DOWNSTREAM)}")
    cam = _one_camera(frames)
    avg = _average(frames, p)
    rays = cam.normalized_rays()
    fit = _fit_plane(avg, cam, rays, roi_uv, p)
    belt = _belt_region(fit, cam, roi_uv, p)
    inlier_share = _check_empty(frames, avg, fit, belt, rays, p)
    frame = _belt_frame(fit, belt, cam, p)
    cal = _surface_and_quality(frames, cam, avg, fit, belt, frame, inlier_share, roi_uv, source, p)
    return replace(cal, edges=_edge_reference(frames, cal, p))


def _one_camera(frames: list[Frame]) -> Intrinsics:
    """The intrinsics of the frames, refused when they differ or there are no frames."""
    if not frames:
        raise CalibrationError("no frames to calibrate from")
    cam = frames[0].intrinsics
    for f in frames:
        if f.intrinsics != cam:
            raise CalibrationError(
                f"frame {f.counter}: intrinsics differ from frame "
                f"{frames[0].counter}; calibrate one camera setting at a time"
            )
    return cam


def _average(frames: list[Frame], p: CalibrationParams) -> _DepthAverage:
    """Step 1; refused with too few valid pixels."""
    depth = average_depth(frames, p.min_pixel_valid_share)
    valid = np.isfinite(depth)
    valid_share = float(valid.mean())
    if valid_share < p.min_valid_share:
        raise CalibrationError(
            f"too few valid pixels: {valid_share:.0%} < {p.min_valid_share:.0%} "
            "(lens covered, camera too far, or the belt too dark)"
        )
    stack = np.stack([f.depth_m for f in frames]).astype(np.float32)
    if len(frames) >= 2:
        count = np.isfinite(stack).sum(axis=0)
        noise = block_noise(stack, p.noise_block_px)
        sigma = noise / np.sqrt(np.maximum(count, 1))
    else:
        noise = sigma = np.full(depth.shape, np.nan)
    static = static_scene(stack, noise, depth, p.min_pixel_valid_share)
    return _DepthAverage(depth, valid, valid_share, noise, sigma, static)


def _fit_plane(
    avg: _DepthAverage,
    cam: Intrinsics,
    rays: NDArray[np.float64],
    roi_uv: NDArray[np.float64] | None,
    p: CalibrationParams,
) -> _PlaneFit:
    """Step 2; refused when the region of interest holds too few pixels, no plane is
    found or it is tilted beyond ``max_tilt_deg`` from the optical axis."""
    points = depth_to_points(avg.depth_m, rays)
    cand = avg.valid.copy()
    if roi_uv is not None:
        cand &= polygon_mask(roi_uv, cam.shape)
        if np.count_nonzero(cand) < p.min_roi_pixels:
            raise CalibrationError(
                f"the region of interest holds only {np.count_nonzero(cand)} "
                f"valid pixels (need {p.min_roi_pixels})"
            )
    rng = np.random.default_rng(p.seed)
    try:
        se = np.nan_to_num(avg.sigma_mean_m[cand], nan=0.0)
        thr = np.maximum(p.ransac_threshold_m, p.ransac_sigmas * se)
        plane, inl = ransac_plane(points[cand], thr, p.ransac_iterations, rng)
    except CalibrationError as e:
        raise CalibrationError(f"no belt plane found: {e}") from None
    tilt = math.degrees(math.acos(min(1.0, max(-1.0, -float(plane.normal[2])))))
    if tilt > p.max_tilt_deg:
        raise CalibrationError(
            f"the plane found is tilted {tilt:.1f} deg from the optical axis "
            f"(limit {p.max_tilt_deg:.0f}): is the camera looking at the belt?"
        )
    return _PlaneFit(points, cand, plane, inl, tilt)


def _belt_region(
    fit: _PlaneFit, cam: Intrinsics, roi_uv: NDArray[np.float64] | None, p: CalibrationParams
) -> _BeltRegion:
    """Step 3; refused when the region is smaller than ``min_region_pixels``."""
    inlier_img = np.zeros(cam.shape, dtype=bool)
    inlier_img[fit.candidates] = fit.inliers
    region = largest_component(inlier_img)
    if np.count_nonzero(region) < p.min_region_pixels:
        raise CalibrationError(f"the belt region is smaller than {p.min_region_pixels} pixels")
    polygon = hull_polygon(region)
    hull_mask = polygon_mask(polygon, cam.shape)
    if roi_uv is not None:
        hull_mask &= polygon_mask(roi_uv, cam.shape)
    return _BeltRegion(region, polygon, hull_mask)


def window_means(
    heights_m: NDArray[np.float64], mask: NDArray[np.bool_], window_px: int
) -> NDArray[np.float32]:
    """Mean height (m) over the ``window_px`` square around each pixel of ``mask``.

    Only valid (finite) pixels of ``mask`` enter a mean; a pixel whose window holds
    fewer than half its pixels valid, or that is outside ``mask``, is NaN.
    ``heights_m``: (H, W); returns (H, W) float32.
    """
    ok = mask & np.isfinite(heights_m)
    k = (window_px, window_px)
    num = cv2.boxFilter(
        np.where(ok, heights_m, 0.0), cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT
    )
    den = cv2.boxFilter(
        ok.astype(np.float64), cv2.CV_64F, k, normalize=False, borderType=cv2.BORDER_CONSTANT
    )
    enough = mask & (den >= 0.5 * window_px * window_px)
    return np.where(enough, num / np.maximum(den, 1.0), np.nan).astype(np.float32)


def block_noise(stack_m: NDArray[np.float32], block_px: int) -> NDArray[np.float64]:
    """Noise (1 sigma, m) of each pixel of a stack of frames, measured per block.

    ``stack_m``: (N, H, W), NaN where not measured, N >= 2. In each ``block_px``
    square block: 1.4826 * median |s[i+1] - s[i]| / sqrt(2) over the block's pixels and
    all consecutive frame pairs (the frame-to-frame difference of independent noise
    has sqrt(2) times its sigma; a still object cancels, and the median is little moved
    by the strips where a moving object's edges change the height between two frames:
    where they are a fifth of a block's differences, it reads about a fifth high). A
    block with fewer than ``block_px`` differences gets the median over all blocks.
    Returns (H, W); NaN when there is no difference at all.
    """
    n, h, w = stack_m.shape
    diff = np.abs(np.diff(stack_m, axis=0))
    hb, wb = -(-h // block_px), -(-w // block_px)
    padded = np.full((n - 1, hb * block_px, wb * block_px), np.nan, np.float32)
    padded[:, :h, :w] = diff
    blocks = (
        padded.reshape(n - 1, hb, block_px, wb, block_px)
        .transpose(1, 3, 0, 2, 4)
        .reshape(hb, wb, -1)
    )
    count = np.isfinite(blocks).sum(axis=2)
    enough = count >= block_px
    if not np.any(enough):
        return np.full((h, w), np.nan)
    med = np.full((hb, wb), np.nan)
    med[enough] = np.nanmedian(blocks[enough], axis=1)
    med[~enough] = np.median(med[enough])
    sigma = 1.4826 * med / math.sqrt(2.0)
    return np.asarray(np.repeat(np.repeat(sigma, block_px, 0), block_px, 1)[:h, :w], np.float64)


def _check_empty(
    frames: list[Frame],
    avg: _DepthAverage,
    fit: _PlaneFit,
    belt: _BeltRegion,
    rays: NDArray[np.float64],
    p: CalibrationParams,
) -> float:
    """Step 4: refuse frames with objects on the belt or a belt region that does not
    fit the plane; returns the share of the region's valid pixels that fit it.

    Objects, frame by frame: the height above the plane, averaged over windows of
    ``object_window_px`` (:func:`window_means`), is compared with the larger of
    ``object_height_m`` and ``object_height_sigmas`` times the noise of those means,
    measured per block from the frames themselves (:func:`block_noise`); patches of
    high pixels that survive an opening of ``object_patch_px`` are objects.
    """
    check = belt.hull_mask.copy()
    if p.edge_margin_px > 0:
        k = 2 * p.edge_margin_px + 1
        check = cv2.erode(check.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    means = np.empty((len(frames), *check.shape), np.float32)
    for i, f in enumerate(frames):
        with np.errstate(invalid="ignore"):
            heights = fit.plane.signed_distance(depth_to_points(f.depth_m, rays))
        means[i] = window_means(heights, check, p.object_window_px)
    if len(frames) >= 2:
        noise = block_noise(means, p.noise_block_px)
    else:
        noise = np.full(check.shape, np.nan)
        _log.warning("one frame: the noise is not measured, objects are tested against the floor")
    limit = np.maximum(p.object_height_m, p.object_height_sigmas * np.nan_to_num(noise, nan=0.0))
    lim = limit[check] if np.any(check) else np.array([p.object_height_m])
    lim_lo, lim_hi = float(lim.min()) * 1000, float(lim.max()) * 1000
    sig = noise[check]
    sig_lo, sig_hi = (
        (float(np.nanmin(sig)) * 1000, float(np.nanmax(sig)) * 1000)
        if np.any(np.isfinite(sig))
        else (math.nan, math.nan)
    )
    _log.info(
        "belt noise in %d px means %.2f-%.2f mm (1 sigma); objects are higher than %.1f-%.1f mm",
        p.object_window_px,
        sig_lo,
        sig_hi,
        lim_lo,
        lim_hi,
    )
    busy = []
    kernel = np.ones((p.object_patch_px, p.object_patch_px), np.uint8)
    for i, f in enumerate(frames):
        with np.errstate(invalid="ignore"):
            high = means[i] > limit
        # an object is a patch of high pixels; noise is scattered: an opening keeps patches
        patch = cv2.morphologyEx(high.astype(np.uint8), cv2.MORPH_OPEN, kernel)
        n_high = int(np.count_nonzero(patch))
        if n_high >= p.object_min_pixels:
            busy.append((f.counter, n_high))
    if busy:
        listed = ", ".join(f"{c} ({n} px)" for c, n in busy[:5])
        more = f" and {len(busy) - 5} more" if len(busy) > 5 else ""
        above = f"{lim_hi:.0f} mm" if lim_hi - lim_lo < 0.5 else f"{lim_lo:.0f}-{lim_hi:.0f} mm"
        raise BeltNotEmpty(
            f"objects on the belt: {len(busy)} of {len(frames)} frames have pixels more than "
            f"{above} above the belt plane (the larger of {p.object_height_m * 1000:.0f} mm and "
            f"{p.object_height_sigmas:g} sigma of the noise measured, {sig_lo:.1f}-{sig_hi:.1f} "
            f"mm, in means of {p.object_window_px} px square) (frame: pixels {listed}{more}); "
            "calibrate on an empty belt"
        )
    in_hull = belt.hull_mask & avg.valid
    inlier_share = np.count_nonzero(belt.region & in_hull) / max(1, int(np.count_nonzero(in_hull)))
    if inlier_share < p.min_inlier_share:
        raise CalibrationError(
            f"only {inlier_share:.1%} of the belt region fits the plane "
            f"(need {p.min_inlier_share:.0%}): belt not flat, or objects on it"
        )
    return inlier_share


def _belt_frame(
    fit: _PlaneFit, belt: _BeltRegion, cam: Intrinsics, p: CalibrationParams
) -> _BeltFrame:
    """Step 5: x along the belt edges toward ``downstream``, z the plane's normal,
    origin on the centreline closest to the camera's foot point."""
    plane = fit.plane
    n = plane.normal
    foot = -plane.offset * n
    du, dv = _DOWNSTREAM[p.downstream]
    cu, cv_ = cam.cx, cam.cy
    ends = np.array([[cu, cv_], [cu + 20 * du, cv_ + 20 * dv]])
    xy = undistort_normalized(
        (ends[:, 0] - cam.cx) / cam.fx, (ends[:, 1] - cam.cy) / cam.fy, cam.distortion
    )
    ray_pts = np.concatenate([xy, np.ones((2, 1))], axis=1)
    hits = ray_pts * (plane.offset / -(ray_pts @ n))[:, None]  # ray-plane intersections
    e1 = hits[1] - hits[0]
    e1 -= (e1 @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    q = fit.points[belt.region] - foot
    a, b = q @ e1, q @ e2
    try:
        edges = fit_edges(a, b)
    except CalibrationError as e:
        raise CalibrationError(f"belt edges not found: {e}") from None
    theta = math.atan(edges.slope)
    x_axis = math.cos(theta) * e1 + math.sin(theta) * e2
    y_axis = np.cross(n, x_axis)
    c_mid = 0.5 * (edges.b_left + edges.b_right)
    m = edges.slope
    a0, b0 = -m * c_mid / (1 + m * m), c_mid / (1 + m * m)
    origin = foot + a0 * e1 + b0 * e2
    R = np.stack([x_axis, y_axis, n])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ origin
    return _BeltFrame(T, edges)


def _surface_and_quality(
    frames: list[Frame],
    cam: Intrinsics,
    avg: _DepthAverage,
    fit: _PlaneFit,
    belt: _BeltRegion,
    frame: _BeltFrame,
    inlier_share: float,
    roi_uv: NDArray[np.float64] | None,
    source: dict[str, Any] | None,
    p: CalibrationParams,
) -> BeltCalibration:
    """Steps 6-7: the belt polygon and rectangle in the belt frame, the surface model
    of the residual heights, the quality figures; the calibration."""
    T, edges = frame.T_belt_from_camera, frame.edges
    R = T[:3, :3]
    belt_pts = fit.points[belt.region] @ R.T + T[:3, 3]
    _check_width(belt_pts, edges.width_m, belt, p)
    hull_xy = cv2.convexHull(belt_pts[:, :2].astype(np.float32)).reshape(-1, 2).astype(np.float64)
    rect = mbr(belt_pts[:, :2])
    sx = max(0.5 * max(rect["size_m"]), 1e-3)
    sy = max(0.5 * edges.width_m, 1e-3)
    surface = fit_surface(belt_pts[:, 0], belt_pts[:, 1], belt_pts[:, 2], p.surface_degree, sx, sy)
    plane_rms = float(np.sqrt(np.mean(belt_pts[:, 2] ** 2)))
    resid = belt_pts[:, 2] - surface(belt_pts[:, 0], belt_pts[:, 1])
    quality = {
        "plane_rms_mm": plane_rms * 1000,
        "surface_rms_mm": float(np.sqrt(np.mean(resid**2))) * 1000,
        "inlier_share": float(inlier_share),
        "tilt_deg": fit.tilt_deg,
        "belt_width_m": edges.width_m,
        "valid_share": avg.valid_share,
        "n_frames": float(len(frames)),
        "n_points": float(belt_pts.shape[0]),
    }
    src = dict(source or {})
    src["frames"] = [int(frames[0].counter), int(frames[-1].counter)]
    if roi_uv is not None:
        src["roi"] = np.asarray(roi_uv).tolist()
    return BeltCalibration(
        cam,
        fit.plane,
        T,
        belt.polygon,
        hull_xy,
        rect,
        edges.width_m,
        surface,
        quality,
        src,
        avg.static,
    )


def _check_width(
    belt_pts: NDArray[np.float64], width_m: float, belt: _BeltRegion, p: CalibrationParams
) -> None:
    """Refuse a belt width that the region cannot hold: a belt runs along its longer
    extent, so the width between the fitted edges is at most the region's extent along
    the belt (x). When it is more, the edges were fitted across the belt, where the
    image's borders, not the belt's edges, bound it: ``downstream`` names an image
    direction across the belt. The message names the region's long image axis."""
    along_m = float(np.ptp(belt_pts[:, 0]))
    if width_m <= along_m:
        return
    v, u = np.nonzero(belt.region)
    q = np.stack([u, v], axis=1).astype(np.float64)
    q -= q.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    axis = "u" if abs(vecs[0, 1]) >= abs(vecs[1, 1]) else "v"  # the largest eigenvector
    raise CalibrationError(
        f"belt width {width_m * 1000:.1f} mm measured between the fitted edges, but the "
        f"belt region extends only {along_m * 1000:.1f} mm along the belt (downstream "
        f"{p.downstream}): a belt runs along its longer extent, which here is the image's "
        f"{axis} axis; is --downstream right (+{axis} or -{axis})?"
    )


def _edge_reference(
    frames: list[Frame], cal: BeltCalibration, p: CalibrationParams
) -> EdgeReference:
    """Step 8: the belt edges as the drift check finds them (:mod:`tofcell.calib.edges`)
    in every calibration frame, their median and spread. The band of belt heights is
    the larger of ``drift_edge_band_m`` and ``drift_edge_band_sigmas`` times the median
    noise of one frame measured over the belt region."""
    along = lines_direction(cal.camera, cal.T_belt_from_camera)
    pos = sample_positions(cal.pixel_polygon, along, p.drift_edge_lines)
    noise = np.nan
    if cal.static is not None:
        n = cal.static.noise_m[cal.region_mask()]
        n = n[np.isfinite(n) & (n > 0)]
        noise = float(np.median(n)) if n.size else np.nan
    noise = noise / math.sqrt(LINE_WIDTH_PX)  # a line's pixel averages that many
    band = max(p.drift_edge_band_m, p.drift_edge_band_sigmas * float(np.nan_to_num(noise)))
    edges = EdgeSampler(cal.camera, cal.T_belt_from_camera, cal.surface, along, pos, band)
    belt = BeltSampler(cal, _DRIFT.margin_px, _DRIFT.stride_px, with_edges=False)
    if cal.static is not None:
        # a guide lower than twice the band reads as belt on its top: the band is
        # then half its height over the belt (the mean depth shows it), but at least
        # 2.5 sigmas of a line's noise (a pixel of the belt read above is passed over)
        mean = np.where(cal.static.mean_m > 0, cal.static.mean_m, np.nan).astype(np.float32)
        step = edges.step_beyond_m(mean, _free_belt(belt(mean), _DRIFT)[0])
        if math.isfinite(step) and 0 < step < 2 * band:
            floor = 2.5 * float(np.nan_to_num(noise))
            band = max(0.5 * step, floor, 0.002)
            edges = EdgeSampler(cal.camera, cal.T_belt_from_camera, cal.surface, along, pos, band)
    fits = [edges(f.depth_m, _free_belt(belt(f.depth_m), _DRIFT)[0]) for f in frames]
    return reference_from(fits, along, pos, band, len(frames))


@dataclass(frozen=True)
class DriftParams(Checked):
    """Settings of :func:`check_drift`: when has the camera moved?"""

    #: the camera has moved when the free belt lies further than this from the model
    offset_limit_mm: Annotated[float, Gt(0.0)] = 3.0
    #: ... or is tilted more than this against it
    tilt_limit_deg: Annotated[float, Gt(0.0)] = 0.3
    #: ... or its edges are seen shifted across the belt by more than this, or more
    #: than ``edge_sigmas`` times the spread the calibration measured, if more
    lateral_limit_mm: Annotated[float, Gt(0.0)] = 4.0
    #: ... or turned about the belt's normal by more than this (or ``edge_sigmas``
    #: times the spread measured, if more)
    yaw_limit_deg: Annotated[float, Gt(0.0)] = 0.3
    #: see ``lateral_limit_mm`` (dimensionless)
    edge_sigmas: Annotated[float, Gt(0.0)] = 6.0
    #: the offset and tilt limits are at least this many standard errors of the
    #: frame's plane fit (its block jackknife: objects passing, a noisy sensor) (dimensionless)
    fit_sigmas: Annotated[float, Gt(0.0)] = 4.0
    #: belt pixels are those within this height of the modelled surface (objects are higher)
    search_m: Annotated[float, Gt(0.0)] = 0.03
    #: when fewer are, the belt is looked for up to this far from the surface (the
    #: most common height there) to give a larger move its size
    far_search_m: Annotated[float, Gt(0.0)] = 0.20
    #: the belt region shrunk by this many pixels (mixed pixels at the rails)
    margin_px: Annotated[int, Ge(0)] = 6
    #: the plane is fitted to the belt away from objects: pixels higher than this (or
    #: 4 sigmas of the noise the calibration measured there, if more) are an object's
    object_min_m: Annotated[float, Gt(0.0)] = 0.010
    #: ... and the belt within this of them is left out (the belt beside an object
    #: reads long by multipath; a flat object's edge reads as belt) (0: not left out)
    object_margin_m: Annotated[float, Ge(0.0)] = 0.05
    #: fewer belt pixels than this give no figures (NaN)
    min_pixels: Annotated[int, Ge(3)] = 100
    #: every this many-th pixel of the belt region, across and down, is checked (2: a
    #: quarter of them; the plane fit needs thousands, not all: a live run checks once
    #: a second and must not hold the frame loop for frames)
    stride_px: Annotated[int, Ge(1)] = 2
    #: ... and the camera has moved when less than this share of the belt region lies
    #: near the calibrated surface (dimensionless, 0..1: a belt seen far away from where
    #: the calibration puts it gives no belt pixels at all)
    min_belt_share: Annotated[float, SHARE] = 0.2


_DRIFT = DriftParams()
#: what the check cannot see along the belt (the calibration keeps no reference there)
ALONG_NOT_OBSERVABLE = (
    "along the belt: not observable (a uniform belt between straight guides looks the "
    "same from anywhere along it; the calibration keeps no reference with structure along it)"
)


class DriftLimits(NamedTuple):
    """The limits a :class:`DriftReport` is held to (see :meth:`DriftReport.limits`)."""

    lateral_mm: float
    yaw_deg: float
    tilt_deg: float
    offset_mm: float


@dataclass(frozen=True)
class DriftReport:
    """How far the belt seen in one frame is from the calibration.

    Sizes are those of the camera's move as the belt shows it: ``offset_mm`` the belt's
    height above the model (a camera moved up by 5 mm sees it at -5 mm), ``tilt_deg``
    the free belt's tilt, ``lateral_mm`` the camera's move across the belt (+y, to the
    left looking downstream) and ``yaw_deg`` its turn about the belt's normal
    (counter-clockwise seen from above), both from the belt edges (NaN: no edge seen
    both now and in the calibration); ``along_mm`` is NaN: not observable.
    """

    offset_mm: float  # median height of belt pixels above the surface model
    tilt_deg: float  # tilt of the plane fitted to them in the belt frame
    belt_share: float  # share of belt-region pixels that look like belt
    lateral_mm: float = math.nan
    yaw_deg: float = math.nan
    #: the spread of the edge fit the calibration measured (NaN: not measured)
    lateral_sigma_mm: float = math.nan
    yaw_sigma_deg: float = math.nan
    #: belt edges compared (0, 1 or 2)
    edges_compared: int = 0
    along_mm: float = math.nan
    #: what this check could not compare, if anything besides the move along the belt
    note: str = ""
    #: the standard errors of this frame's plane fit (block jackknife; NaN: not measured)
    tilt_sigma_deg: float = math.nan
    offset_sigma_mm: float = math.nan

    def limits(self, params: DriftParams = _DRIFT) -> DriftLimits:
        """The limits of each component: the floors of ``params`` or, if more,
        ``edge_sigmas`` times the edges' spread the calibration measured (lateral,
        yaw) and ``fit_sigmas`` times this frame's plane fit error (tilt, offset)."""
        lat, yaw = params.lateral_limit_mm, params.yaw_limit_deg
        tilt, off = params.tilt_limit_deg, params.offset_limit_mm
        if math.isfinite(self.lateral_sigma_mm):
            lat = max(lat, params.edge_sigmas * self.lateral_sigma_mm)
        if math.isfinite(self.yaw_sigma_deg):
            yaw = max(yaw, params.edge_sigmas * self.yaw_sigma_deg)
        if math.isfinite(self.tilt_sigma_deg):
            tilt = max(tilt, params.fit_sigmas * self.tilt_sigma_deg)
        if math.isfinite(self.offset_sigma_mm):
            off = max(off, params.fit_sigmas * self.offset_sigma_mm)
        return DriftLimits(lat, yaw, tilt, off)

    def beyond(self, params: DriftParams = _DRIFT) -> list[str]:
        """The components beyond their limits, each with its size and limit."""
        lat_lim, yaw_lim, tilt_lim, off_lim = self.limits(params)
        out = []
        if self.belt_share < params.min_belt_share:
            out.append(
                f"only {100 * self.belt_share:.0f}% of the belt region near the calibrated "
                f"surface (limit {100 * params.min_belt_share:.0f}%)"
            )
        if abs(self.offset_mm) > off_lim:
            out.append(f"height offset {self.offset_mm:+.1f} mm (limit {off_lim:.1f})")
        if self.tilt_deg > tilt_lim:
            out.append(f"tilt {self.tilt_deg:.2f} deg (limit {tilt_lim:.2f})")
        if abs(self.lateral_mm) > lat_lim:
            out.append(f"across the belt {self.lateral_mm:+.1f} mm (limit {lat_lim:.1f})")
        if abs(self.yaw_deg) > yaw_lim:
            out.append(f"yaw {self.yaw_deg:+.2f} deg (limit {yaw_lim:.2f})")
        return out

    def moved(self, params: DriftParams = _DRIFT) -> bool:
        """Has the camera moved, by ``params``' limits? (Too little belt where the
        calibration puts it counts as moved: the offset is then unknown.)"""
        return bool(self.beyond(params))

    def describe(self) -> str:
        """Every component with its size: ``height +0.1 mm, tilt 0.02 deg, across
        +0.3 mm, yaw -0.01 deg, along: not observable``."""

        def f(x: float, fmt: str) -> str:
            return "not seen" if math.isnan(x) else format(x, fmt)

        text = (
            f"height {f(self.offset_mm, '+.1f')} mm, tilt {f(self.tilt_deg, '.2f')} deg, "
            f"across {f(self.lateral_mm, '+.1f')} mm, yaw {f(self.yaw_deg, '+.2f')} deg, "
            "along: not observable"
        )
        return f"{text} ({self.note})" if self.note else text


@dataclass(frozen=True)
class BeltSample:
    """The belt region's pixels of one frame (every ``stride_px``-th), in the belt frame."""

    #: belt-frame x, y (m) and height above the modelled surface (m; NaN invalid)
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    h_m: NDArray[np.float64]
    #: the frame's depth and the sampler's edge lines (the drift check's lateral and
    #: yaw; None: a sampler without them)
    depth_m: NDArray[np.float32] | None = None
    edges: _Edges | None = None
    #: the pixels near an object, given their heights above the belt's plane, the
    #: object height and the margin (m) (:meth:`BeltSampler.near_objects`; None: not
    #: looked for); the plane is fitted again without them
    near_objects: Callable[[NDArray[np.float64], float, float], NDArray[np.bool_]] | None = None


@dataclass(frozen=True, eq=False)
class _Edges:
    """The edge lines of a calibration and their reference (None: none, ``note`` why)."""

    sampler: EdgeSampler | None
    reference: EdgeReference | None
    note: str


def _edges_of(cal: BeltCalibration) -> _Edges:
    """The calibration's edge reference; a version 1 file's is derived from its static
    scene's mean depth (no spread measured: the fixed limits apply), said once."""
    ref = cal.edges
    note = ""
    if ref is None:
        if cal.static is None:
            note = "no belt edges in the calibration file: across and yaw not checked"
            _log.warning(
                "the calibration keeps neither the belt edges nor the static scene (a file "
                "from before them): the drift check sees height and tilt only; recalibrate"
            )
            return _Edges(None, None, note)
        along = lines_direction(cal.camera, cal.T_belt_from_camera)
        pos = sample_positions(cal.pixel_polygon, along, CalibrationParams().drift_edge_lines)
        band = CalibrationParams().drift_edge_band_m
        es = EdgeSampler(cal.camera, cal.T_belt_from_camera, cal.surface, along, pos, band)
        mean = np.nan_to_num(cal.static.mean_m, nan=0.0).astype(np.float32)
        mean = np.where(mean > 0, mean, np.nan).astype(np.float32)
        sample = BeltSampler(cal, _DRIFT.margin_px, _DRIFT.stride_px, with_edges=False)(mean)
        ref = reference_from([es(mean, _free_belt(sample, _DRIFT)[0])], along, pos, band, 0)
        note = "edges from the mean depth of a version 1 file: fixed limits"
        _log.warning(
            "calibration file version 1: the drift check takes the belt edges from its "
            "static scene's mean depth (their noise was not measured: fixed limits); "
            "recalibrate to keep them"
        )
        return _Edges(es, ref, note)
    T, along, pos = cal.T_belt_from_camera, ref.lines_along, ref.positions_px
    return _Edges(EdgeSampler(cal.camera, T, cal.surface, along, pos, ref.band_m), ref, note)


class BeltSampler:
    """Takes the belt region's pixels (shrunk by ``margin_px``, every ``stride_px``-th
    across and down) of a frame into the belt frame; the pixels and their rays are
    found once, so that a check of every frame or every second costs only the
    pixels it looks at. ``with_edges``: also the drift check's edge lines
    (:mod:`tofcell.calib.edges`)."""

    def __init__(
        self, cal: BeltCalibration, margin_px: int, stride_px: int = 1, with_edges: bool = True
    ) -> None:
        if stride_px < 1:
            raise ConfigError(f"stride_px {stride_px}: need >= 1")
        self.cal = cal
        region = cal.region_mask(margin_px)
        every = np.zeros_like(region)
        every[::stride_px, ::stride_px] = True
        self._pixels = np.flatnonzero(region & every)
        self._rays = cal.camera.normalized_rays().reshape(-1, 2)[self._pixels]
        self._edges = _edges_of(cal) if with_edges else None
        # the sampled pixels on their own grid (every stride_px-th), for the objects'
        # surroundings (:meth:`near_objects`): the noise there and a cell's size
        h, w = region.shape
        self._grid_rc = (self._pixels // w // stride_px, self._pixels % w // stride_px)
        self._grid_shape = ((h - 1) // stride_px + 1, (w - 1) // stride_px + 1)
        self._noise_m = np.zeros(self._pixels.size)
        depth = 1.0
        if cal.static is not None:
            n = cal.static.noise_m.reshape(-1)[self._pixels].astype(np.float64)
            self._noise_m = np.nan_to_num(n, nan=0.0)
            m = cal.static.mean_m.reshape(-1)[self._pixels]
            m = m[np.isfinite(m) & (m > 0)]
            depth = float(np.median(m)) if m.size else 1.0
        self._cell_m = depth / cal.camera.fx * stride_px

    @property
    def n_pixels(self) -> int:
        return int(self._pixels.size)

    def __call__(self, depth_m: NDArray[np.float32]) -> BeltSample:
        cal = self.cal
        if depth_m.shape != cal.camera.shape:
            raise ValueError(
                f"depth {depth_m.shape}: the calibration's camera is {cal.camera.shape}"
            )
        d = depth_m.reshape(-1)[self._pixels].astype(np.float64)
        cam = np.stack([self._rays[:, 0] * d, self._rays[:, 1] * d, d], axis=1)
        p = cal.to_belt(cam)
        h = p[:, 2] - cal.surface(p[:, 0], p[:, 1])
        return BeltSample(p[:, 0], p[:, 1], h, depth_m, self._edges, self.near_objects)

    def near_objects(
        self, h: NDArray[np.float64], object_min_m: float, margin_m: float
    ) -> NDArray[np.bool_]:
        """The sampled pixels within ``margin_m`` of an object's: a pixel higher above
        the belt's plane (``h``) than ``object_min_m`` or 4 sigmas of the noise the
        calibration measured there (the belt beside an object reads long by
        multipath; a flat object's edge reads as belt)."""
        with np.errstate(invalid="ignore"):
            obj = h > np.maximum(object_min_m, 4 * self._noise_m)
        r = math.ceil(margin_m / self._cell_m) if margin_m > 0 else 0
        if r == 0 or not obj.any():
            return obj
        grid = np.zeros(self._grid_shape, dtype=np.uint8)
        grid[self._grid_rc] = obj
        k = 2 * r + 1
        near = cv2.dilate(grid, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        return near[self._grid_rc].astype(bool)


def _free_belt(
    sample: BeltSample, params: DriftParams
) -> tuple[tuple[float, float, float], float, float, float, float, float]:
    """The plane ``h = a x + b y + c`` of the free belt's heights above the model:
    ``((a, b, c), offset_m, tilt_deg, share, sigma_tilt_deg, sigma_offset_m)`` (the
    last two: :func:`_jackknife`; NaN offset and tilt, a zero plane, when
    too few belt pixels are found). Belt pixels are those within ``search_m`` of the
    surface; when fewer than ``min_belt_share`` of the region are, those within
    ``search_m`` of the most common height within ``far_search_m`` (2 mm bins); the
    window is moved to the median of the pixels in it while that lies more than a
    quarter of ``search_m`` from its centre (at most 3 times). The fit is least
    squares, trimmed three times to the pixels within 3 robust sigmas
    (:func:`_trimmed_plane`), then again without the pixels near an object above
    that plane (``object_min_m``, ``object_margin_m``), when enough belt is left."""
    h = sample.h_m
    with np.errstate(invalid="ignore"):
        ok = np.abs(h) < params.search_m
    n_ok = int(np.count_nonzero(ok))
    share = float(n_ok) / max(1, h.size)
    if share < params.min_belt_share or n_ok < params.min_pixels:
        with np.errstate(invalid="ignore"):
            far = h[np.abs(h) < params.far_search_m]
        if far.size >= params.min_pixels:
            nb = max(1, round(2 * params.far_search_m / 0.002))
            hist, bins = np.histogram(far, nb, (-params.far_search_m, params.far_search_m))
            k = int(np.argmax(hist))
            with np.errstate(invalid="ignore"):
                ok = np.abs(h - 0.5 * (bins[k] + bins[k + 1])) < params.search_m
    if np.count_nonzero(ok) < params.min_pixels:
        return (0.0, 0.0, 0.0), math.nan, math.nan, share, math.nan, math.nan
    centre = 0.0
    for _ in range(3):  # a belt further than half the window: the window cuts it,
        # centre it on the belt seen (a camera moved up 30 mm sees it at -30 mm)
        med = float(np.median(h[ok]))
        if abs(med - centre) < 0.25 * params.search_m:
            break
        centre = med
        with np.errstate(invalid="ignore"):
            new = np.abs(h - centre) < params.search_m
        if np.count_nonzero(new) < params.min_pixels:
            break
        ok = new
    coef, A, hk = _trimmed_plane(sample, ok, params)
    if sample.near_objects is not None:
        # again on the belt away from objects (higher than the plane), if enough is
        with np.errstate(invalid="ignore"):
            above = h - (coef[0] * sample.x_m + coef[1] * sample.y_m + coef[2])
            near = sample.near_objects(above, params.object_min_m, params.object_margin_m)
        away = ok & ~near
        n_away = np.count_nonzero(away)
        if n_away < np.count_nonzero(ok) and n_away >= max(
            params.min_pixels, 0.25 * np.count_nonzero(ok)
        ):
            coef, A, hk = _trimmed_plane(sample, away, params)
    tilt = math.degrees(math.atan(math.hypot(coef[0], coef[1])))
    plane = (float(coef[0]), float(coef[1]), float(coef[2]))
    s_tilt, s_off = _jackknife(A, hk)
    return plane, float(np.median(hk)), tilt, share, s_tilt, s_off


def _trimmed_plane(
    sample: BeltSample, ok: NDArray[np.bool_], params: DriftParams
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Least squares plane of the ``ok`` pixels' heights, trimmed three times to those
    within 3 robust sigmas; returns its coefficients and the rows and heights kept."""
    h = sample.h_m
    A = np.stack([sample.x_m[ok], sample.y_m[ok], np.ones(np.count_nonzero(ok))], axis=1)
    hk = h[ok]
    use = np.ones(hk.shape, dtype=bool)
    coef: NDArray[np.float64] = np.zeros(3)
    for _ in range(3):  # trimmed: the belt read long beside objects (multipath), the
        # low parts of their sides, mixed pixels at their edges do not tilt the fit
        Au = A[use]  # least squares by the normal equations (3 x 3: well posed here) ...
        try:
            coef = np.linalg.solve(Au.T @ Au, Au.T @ hk[use])
        except np.linalg.LinAlgError:  # ... unless the pixels lie on a line
            coef = np.asarray(np.linalg.lstsq(Au, hk[use], rcond=None)[0], dtype=np.float64)
        r = hk - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(r[use])))
        keep = np.abs(r) < max(3.0 * sigma, 1e-4)
        if np.count_nonzero(keep) < params.min_pixels:
            break
        use = keep
    return coef, A[use], hk[use]


#: the block jackknife of the plane fit: blocks along and across the belt
_JACK_ALONG, _JACK_ACROSS = 4, 3


def _jackknife(A: NDArray[np.float64], h: NDArray[np.float64]) -> tuple[float, float]:
    """The standard errors of the plane fit's tilt (deg) and height (m, the plane at
    the pixels' centroid) by a block jackknife: the pixels cut into
    ``_JACK_ALONG`` x ``_JACK_ACROSS`` blocks at the quantiles of x and y, the plane
    fitted again without each block (the normal equations less the block's share),
    ``var = (G - 1) / G * sum((theta_i - mean)^2)`` over the G fits; the tilt's
    error is that of the slope vector ``(a, b)``, ``sqrt(var_a + var_b)``. Unlike
    the error from the residuals, it grows with what is not noise but lies in one
    place: a flat object read as belt, the belt beside an object read long
    (multipath), a patch the surface model does not fit. NaN when too few pixels."""
    x, y = A[:, 0], A[:, 1]
    if h.size < 10 * _JACK_ALONG * _JACK_ACROSS:
        return math.nan, math.nan
    bx = np.searchsorted(np.quantile(x, np.linspace(0, 1, _JACK_ALONG + 1)[1:-1]), x)
    by = np.searchsorted(np.quantile(y, np.linspace(0, 1, _JACK_ACROSS + 1)[1:-1]), y)
    block = bx * _JACK_ACROSS + by
    G = _JACK_ALONG * _JACK_ACROSS
    S = np.zeros((G, 3, 3))
    t = np.zeros((G, 3))
    order = np.argsort(block, kind="stable")
    bounds = np.searchsorted(block[order], np.arange(G + 1))
    for g in range(G):
        rows = order[bounds[g] : bounds[g + 1]]
        S[g] = A[rows].T @ A[rows]
        t[g] = A[rows].T @ h[rows]
    S_all, t_all = S.sum(axis=0), t.sum(axis=0)
    try:
        coefs = np.linalg.solve(S_all[None] - S, (t_all[None] - t)[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return math.nan, math.nan
    xm, ym = float(x.mean()), float(y.mean())
    level = coefs[:, 0] * xm + coefs[:, 1] * ym + coefs[:, 2]
    k = (G - 1) / G
    var_ab = k * float(np.sum((coefs[:, :2] - coefs[:, :2].mean(axis=0)) ** 2))
    var_c = k * float(np.sum((level - level.mean()) ** 2))
    return math.degrees(math.atan(math.sqrt(var_ab))), math.sqrt(var_c)


def check_drift(
    frame: Frame,
    cal: BeltCalibration,
    params: DriftParams = _DRIFT,
    sample: BeltSample | None = None,
) -> DriftReport:
    """Compare the free belt in ``frame`` with the calibration (has the camera moved?).

    Height and tilt: belt pixels are those of the belt region shrunk by
    ``params.margin_px`` (every ``params.stride_px``-th) within ``params.search_m`` of
    the modelled surface (objects are higher; see :func:`_free_belt` for a belt
    further away); a plane ``z = a x + b y + c`` is fitted to their heights by least
    squares, trimmed three times to the pixels within 3 robust sigmas of the last fit,
    and fitted again away from objects; its standard errors by a block jackknife
    (:func:`_jackknife`) raise the tilt and height limits above their floors (see
    :meth:`DriftReport.limits`). Across and yaw: the belt edges found again on the
    calibration's lines across the belt, as points within its band of that plane
    (:mod:`tofcell.calib.edges`), against the calibration's edges; when the two sides
    disagree by more than a move may make them, not compared (an object along one).
    Along the belt: not observable. ``sample``: the frame's pixels taken already by a
    :class:`BeltSampler` with these ``margin_px`` and ``stride_px`` (the frame loop
    keeps one).
    """
    if sample is None:
        sample = BeltSampler(cal, params.margin_px, params.stride_px)(frame.depth_m)
    plane, offset_m, tilt, share, s_tilt, s_off = _free_belt(sample, params)
    edges = sample.edges
    lateral = yaw = s_lat = s_yaw = math.nan
    n_sides, note = 0, ""
    if edges is not None:
        note = edges.note
        if edges.sampler is not None and edges.reference is not None and math.isfinite(offset_m):
            depth = sample.depth_m if sample.depth_m is not None else frame.depth_m
            d = compare_edges(edges.sampler(depth, plane), edges.reference)
            lateral, yaw = d.lateral_m * 1000, d.yaw_deg
            s_lat, s_yaw, n_sides = d.sigma_lateral_m * 1000, d.sigma_yaw_deg, d.sides
            if n_sides == 0 and not note:
                note = "no belt edge seen both now and in the calibration"
            # the sides may differ by as much as one side may move unseen
            lim = DriftReport(
                0.0,
                0.0,
                1.0,
                lateral_sigma_mm=d.sigma_disagree_m * 1000,
                yaw_sigma_deg=d.sigma_disagree_deg,
            ).limits(params)
            if d.disagree_m * 1000 > lim.lateral_mm or d.disagree_deg > lim.yaw_deg:
                # a camera's move shifts and turns both edges alike: an object along one
                note = (
                    f"the two belt edges disagree by {d.disagree_m * 1000:.1f} mm and "
                    f"{d.disagree_deg:.2f} deg (an object along one?): across and yaw not compared"
                )
                lateral = yaw = math.nan
                n_sides = 0
    return DriftReport(
        offset_m * 1000,
        tilt,
        share,
        lateral,
        yaw,
        s_lat,
        s_yaw,
        n_sides,
        math.nan,
        note,
        s_tilt,
        s_off * 1000,
    )
