"""Measurements of one object from its belt-frame points (numpy and numba kernels).

Height is the top face above the belt surface model, never a bounding box of the
points. A box's footprint comes from its top face (:func:`_box_rectangle`):
orientation from the minimum bounding rectangle of the top face's outline; its
points taken back along their rays to the top plane (depth noise moves a point
along its ray, which a tilted camera's rays turn into a horizontal spread); each
extent from inner quantiles, as the length of a uniform strip; the side face's rows
that fall within the top face's noise band below an edge the camera looks across
removed by their expected reach (:func:`side_extension`); half a pixel added at the
other edges, whose mixed pixels fall below the band. The cuboid test itself (is this a
box?) uses the rectangle of the earlier rule: extents from outer quantiles and the
edge bias corrected with the top-face area (the sum of the pixels' footprints on the
top plane): the same correction ``delta`` is added to both sides so that ``(L +
delta) (W + delta)`` equals that area; and rectangularity, which that rectangle cannot
give (it is filled by construction): the convex hull of the top face's outline over
the hull's minimum-area rectangle (:func:`hull_fill`; a round top fills pi / 4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision import _measure
from tofcell.app.vision.config import CuboidConfig, MeasureConfig

_MEASURE = MeasureConfig()
_CUBOID = CuboidConfig()


@dataclass(frozen=True)
class ObjectMeasurement:
    """One object in one frame (belt frame, metres, degrees)."""

    length_m: float  # longer side of the footprint
    width_m: float
    height_m: float  # top face above the belt surface (robust maximum for non-boxes)
    yaw_deg: float  # of the length axis from belt x, in (-90, 90]
    centre_m: tuple[float, float]  # footprint rectangle centre (x, y)
    cog_m: tuple[float, float, float]  # centre of gravity of the height grid volume
    volume_box_m3: float  # L * W * H
    volume_grid_m3: float  # integral of the height grid over the object's cells
    top_area_m2: float
    n_points: int
    n_cells: int
    quality: float  # 0..1: flat top, rectangular, well sampled
    is_box: bool
    truncated: bool
    hull_m: NDArray[np.float64] = field(repr=False, compare=False)  # (K, 2) footprint hull
    #: shape features for the tool classifier (models.laplacian), when the pipeline
    #: computes them: whole objects
    features: NDArray[np.float64] | None = field(default=None, repr=False, compare=False)
    #: the cuboid test's rectangularity (:func:`hull_fill` of the top face's outline;
    #: NaN: the test stopped before it, e.g. a top that is not flat)
    top_fill: float = field(default=math.nan, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {
            "length_mm": self.length_m * 1000,
            "width_mm": self.width_m * 1000,
            "height_mm": self.height_m * 1000,
            "yaw_deg": self.yaw_deg,
            "x_mm": self.centre_m[0] * 1000,
            "y_mm": self.centre_m[1] * 1000,
            "volume_l": self.volume_box_m3 * 1000 if self.is_box else self.volume_grid_m3 * 1000,
            "quality": self.quality,
            "kind": "box" if self.is_box else "object",
            "truncated": self.truncated,
        }


def yaw_of(angle_rad: float) -> float:
    """Direction angle to (-90, 90] degrees."""
    d = math.degrees(angle_rad)
    while d > 90.0:
        d -= 180.0
    while d <= -90.0:
        d += 180.0
    return d


def rectangle(
    xy: NDArray[np.float64],
    area_m2: float | None,
    outline: NDArray[np.float64] | None = None,
    config: MeasureConfig = _MEASURE,
) -> tuple[float, float, float, tuple[float, float]]:
    """Length, width, yaw (deg) and centre of the rectangle that the points sample.

    ``outline`` (a subset of the points holding their convex hull, e.g. the boundary
    pixels) makes the orientation search cheaper; it does not change the result.
    Extents are taken between the ``extent_quantile`` and 1 - ``extent_quantile``
    quantiles of ``config``.
    """
    x, y = np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1])
    hull_src = xy if outline is None or len(outline) < 3 else outline
    return _rectangle(x, y, area_m2, hull_src, config)


def _outer_rectangle(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    hull_src: NDArray[np.float64],
    config: MeasureConfig,
) -> tuple[float, float, float, float, float]:
    """The rectangle the points fill, no edge correction: its two extents, the angle
    (rad) of the first, and its centre in that axis frame. Orientation from the
    minimum-area rectangle of ``hull_src``, extents between the ``extent_quantile``
    and 1 - ``extent_quantile`` quantiles along its axes (as a uniform strip's)."""
    (_, _), (_, _), ang = cv2.minAreaRect(hull_src.astype(np.float32))
    theta = math.radians(ang)
    c, s = math.cos(theta), math.sin(theta)
    q = config.extent_quantile
    a0, a1, b0, b1 = _measure.extents(x, y, c, s, q, config.extent_bin_m)
    la, lb = (a1 - a0) / (1 - 2 * q), (b1 - b0) / (1 - 2 * q)
    return la, lb, theta, 0.5 * (a0 + a1), 0.5 * (b0 + b1)


def _rectangle(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    area_m2: float | None,
    hull_src: NDArray[np.float64],
    config: MeasureConfig,
) -> tuple[float, float, float, tuple[float, float]]:
    return _area_corrected(*_outer_rectangle(x, y, hull_src, config), area_m2)


def hull_fill(xy: NDArray[np.float64]) -> float:
    """Rectangularity of a face from its points (or its outline's): the area of their
    convex hull over that of its minimum-area rectangle. A rectangle gives 1, whatever
    holes its noisy pixels leave inside and however many rows of a side face continue
    it beyond an edge; a disc or an ellipse pi / 4, rounded corners of radius r lose
    (4 - pi) r^2, any convex outline at least 1/2."""
    if xy.shape[0] < 3:
        return math.nan
    hull = cv2.convexHull(xy.astype(np.float32))
    area = float(cv2.contourArea(hull))
    (_, _), (w, h), _ = cv2.minAreaRect(hull)
    return area / max(float(w) * float(h), 1e-12)


def convex_drop(
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    h: NDArray[np.float64],
    theta: float,
    centre_ab: tuple[float, float],
) -> float:
    """How far a face falls from its middle to its edges (m; <= 0 for a flat or a
    sagging face), the larger of its two axes: along each axis of the rectangle (angle
    ``theta``, centre ``centre_ab`` in that axis frame) the least-squares parabola
    ``h = c0 + c1 u + c2 u^2`` of the points, and ``-c2 (half extent)^2`` with the
    half extent the largest |u|. A cylinder of radius r seen from above falls by
    about the height band it shows; the noise of single points averages out."""
    if x.shape[0] < 10:
        return 0.0
    m = _measure.parabola_moments(x, y, h, math.cos(theta), math.sin(theta), centre_ab)
    out = -math.inf
    for k in range(2):
        s0, s1, s2, s3, s4, z0, z1, z2, half = m[k]
        a = np.array([[s0, s1, s2], [s1, s2, s3], [s2, s3, s4]])
        try:
            coef = np.linalg.solve(a, np.array([z0, z1, z2]))
        except np.linalg.LinAlgError:  # all points on a line across this axis
            continue
        out = max(out, -float(coef[2]) * half * half)
    return out if math.isfinite(out) else 0.0


def _area_corrected(
    la: float, lb: float, theta: float, ca: float, cb: float, area_m2: float | None
) -> tuple[float, float, float, tuple[float, float]]:
    """Length, width, yaw (deg) and centre of an outer rectangle (as
    :func:`_outer_rectangle` gives it) with the edge bias corrected by ``area_m2``:
    the same ``d`` added to both sides so that their product is the area."""
    c, s = math.cos(theta), math.sin(theta)
    if area_m2 is not None and area_m2 > 0:
        # (la + d)(lb + d) = area  ->  the edge correction d
        p = la + lb
        disc = p * p - 4 * (la * lb - area_m2)
        d = 0.5 * (-p + math.sqrt(disc)) if disc >= 0 else 0.0
        la, lb = la + d, lb + d
    centre = (ca * c - cb * s, ca * s + cb * c)
    if la >= lb:
        return la, lb, yaw_of(theta), centre
    return lb, la, yaw_of(theta + math.pi / 2), centre


def side_extension(band_sigmas: float) -> float:
    """How far the points of a side face seen below an edge reach beyond it among the
    points taken as top face (those within ``band_sigmas`` of the level), in the mean,
    in units of noise x the rays' run across the edge per unit of drop.

    A side-face point ``d`` below the level, seen along a ray that runs ``t`` across
    the edge per unit of drop, meets the top plane ``d t`` beyond the edge; its
    measured height (``level - d`` plus Gaussian noise of sigma ``s``) lies within the
    band with probability ``Phi(b - d/s) - Phi(-b - d/s)``, a point of the top face
    with ``Phi(b) - Phi(-b)``. The extra length, in units of ``s t``, is the integral
    of the first over ``d/s`` from 0 on, over the second: ``int_-b^b Q(u) du / (Phi(b)
    - Phi(-b))`` with ``Q = 1 - Phi`` and ``int Q = u Q(u) - phi(u)``; about ``b`` for
    a band of several sigmas (the side face's points less than the band below the
    level), so it hardly depends on the noise.
    """
    b = band_sigmas

    def big_q(u: float) -> float:
        return 0.5 * math.erfc(u / math.sqrt(2.0))

    def prim(u: float) -> float:  # int Q
        return u * big_q(u) - math.exp(-0.5 * u * u) / math.sqrt(2.0 * math.pi)

    return (prim(b) - prim(-b)) / max(big_q(-b) - big_q(b), 1e-12)


def _box_rectangle(
    top_x: NDArray[np.float64],
    top_y: NDArray[np.float64],
    top_h: NDArray[np.float64],
    level: float,
    band: float,
    noise_m: float,
    outline: NDArray[np.float64],
    camera_xy_m: tuple[float, float],
    camera_height_m: float,
    pitch_m: float,
    config: MeasureConfig,
) -> tuple[float, float, float, tuple[float, float]]:
    """Length, width, yaw (deg) and centre of a box's top face (points within ``band``
    of ``level``), unbiased under depth noise.

    (1) Orientation from the outline (minimum-area rectangle). (2) Depth noise moves a
    point along its pixel's ray, and a tilted camera's rays run across the belt: each
    top-face point is taken back along its ray (from the camera centre) to the top
    plane, where it lies where its pixel's noise-free ray meets it. (3) Each extent
    from the inner quantiles, ``(a_(1-q) - a_q) / (1 - 2 q)`` with ``q =
    box_extent_quantile``: the length of a uniform strip of the same density, which
    the edges' sampling does not bias. (4) Below an edge the camera looks across (its
    foot point beyond it), the side face's points within the band continue the top
    face beyond the edge, on average by :func:`side_extension` x noise x the rays' run
    per drop there: that edge is moved in by as much. Any other edge is moved out by
    half the footprint of a pixel across it (``pitch_m`` on the top plane, the pixel
    grid taken as aligned with the belt): a pixel the edge crosses mixes in the belt,
    falls below the band, and only the pixels wholly on the top face are counted.
    """
    (_, _), (_, _), ang = cv2.minAreaRect(outline.astype(np.float32))
    theta = math.radians(ang)
    c, s = math.cos(theta), math.sin(theta)
    q = config.box_extent_quantile
    if top_x.shape[0] < 4:
        return _rectangle(top_x, top_y, None, outline, config)
    drop = camera_height_m - level
    f = drop / np.maximum(camera_height_m - top_h, 1e-6)
    cx, cy = camera_xy_m
    px = np.ascontiguousarray(cx + (top_x - cx) * f)
    py = np.ascontiguousarray(cy + (top_y - cy) * f)
    a0, a1, b0, b1 = _measure.extents(px, py, c, s, q, config.extent_bin_m)
    la, lb = (a1 - a0) / (1 - 2 * q), (b1 - b0) / (1 - 2 * q)
    ca, cb = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    ext = side_extension(band / noise_m) * noise_m / max(drop, 1e-6)
    cam_a, cam_b = cx * c + cy * s, -cx * s + cy * c
    lo_a, hi_a = ca - 0.5 * la, ca + 0.5 * la
    lo_b, hi_b = cb - 0.5 * lb, cb + 0.5 * lb
    # an edge the camera looks across: moved in by the side face's reach; any other
    # edge: out by half a pixel's footprint across it
    half_px = 0.5 * pitch_m * (abs(c) + abs(s))
    hi_a += -ext * (cam_a - hi_a) if cam_a > hi_a else half_px
    lo_a -= -ext * (lo_a - cam_a) if cam_a < lo_a else half_px
    hi_b += -ext * (cam_b - hi_b) if cam_b > hi_b else half_px
    lo_b -= -ext * (lo_b - cam_b) if cam_b < lo_b else half_px
    la, lb = hi_a - lo_a, hi_b - lo_b
    ca, cb = 0.5 * (lo_a + hi_a), 0.5 * (lo_b + hi_b)
    centre = (ca * c - cb * s, ca * s + cb * c)
    if la >= lb:
        return la, lb, yaw_of(theta), centre
    return lb, la, yaw_of(theta + math.pi / 2), centre


@dataclass(frozen=True, eq=False)
class ObjectPoints:
    """One object's foreground points as contiguous columns (belt frame, metres)."""

    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    #: height above the belt surface model
    h_m: NDArray[np.float64]
    #: footprint of each pixel on a plane parallel to the belt at unit distance from
    #: the camera (m^2 per m^2 of distance)
    area_coef: NDArray[np.float64]
    #: image column and row of each point, or None (then the top face's orientation
    #: is searched over all its points: same result, slower)
    u: NDArray[np.int64] | None = None
    v: NDArray[np.int64] | None = None


@dataclass(frozen=True, eq=False)
class ObjectCells:
    """One object's height-grid cells that got points."""

    #: (M, 2) belt-frame centres
    xy_m: NDArray[np.float64]
    #: (M,) mean heights above the belt surface
    h_m: NDArray[np.float64]
    cell_m: float


def measure_object(
    points: NDArray[np.float64],
    point_area_coef: NDArray[np.float64],
    camera_height_m: float,
    cell_xy: NDArray[np.float64],
    cell_h: NDArray[np.float64],
    cell_m: float,
    truncated: bool,
    pixel_uv: NDArray[np.int64] | None = None,
    config: MeasureConfig = _MEASURE,
    cuboid: CuboidConfig = _CUBOID,
    camera_xy_m: tuple[float, float] | None = None,
) -> ObjectMeasurement:
    """Measure one object.

    Args:
        points: (N, 3) belt-frame x, y and height above the belt surface (m).
        point_area_coef: (N,) footprint area of each pixel on a plane parallel to the
            belt at unit distance from the camera (m^2 per m^2 of distance).
        camera_height_m: camera centre above the belt plane.
        cell_xy, cell_h: centres (M, 2) and mean heights (M,) of the object's grid cells.
        cell_m: grid cell size.
        truncated: the object reaches beyond what the camera sees of the belt.
        pixel_uv: (N, 2) image column and row of each point; without it the top
            face's orientation is searched over all its points (same result, slower).
        config, cuboid: the measurement's settings and the cuboid test's.
        camera_xy_m: the camera centre's belt-frame x and y; with it (and
            ``pixel_uv``) a box's footprint is corrected for the spread of depth
            noise along the rays and for its side faces (see :func:`_box_rectangle`).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points: need (N, 3) with N > 0, got {pts.shape}")
    coef = np.ascontiguousarray(point_area_coef, dtype=np.float64)
    if coef.shape != (pts.shape[0],):
        raise ValueError(f"point_area_coef: need ({pts.shape[0]},), got {coef.shape}")
    col = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
    u, v = (None, None) if pixel_uv is None else (col(pixel_uv[:, 0]), col(pixel_uv[:, 1]))
    return measure_points(
        ObjectPoints(
            np.ascontiguousarray(pts[:, 0]),
            np.ascontiguousarray(pts[:, 1]),
            np.ascontiguousarray(pts[:, 2]),
            coef,
            u,
            v,
        ),
        ObjectCells(cell_xy, cell_h, cell_m),
        camera_height_m,
        truncated,
        config,
        cuboid,
        camera_xy_m,
    )


def measure_points(
    points: ObjectPoints,
    cells: ObjectCells,
    camera_height_m: float,
    truncated: bool,
    config: MeasureConfig = _MEASURE,
    cuboid: CuboidConfig = _CUBOID,
    camera_xy_m: tuple[float, float] | None = None,
) -> ObjectMeasurement:
    """:func:`measure_object` on the points as contiguous columns, as the pipeline
    holds them.

    Steps: (1) the top face's level, noise and band (:func:`_measure.top_face_level`);
    (2) its points, their footprint area on the top plane, their outline in the
    image and the noise of its single pixels (from neighbouring pixels' differences),
    which then sets the band (``band_sigmas`` of it) and the points are taken again;
    (3) the cuboid test, its cheap parts first: enough top-face points, a flat top
    (its spread about the level within what its pixels' noise explains, or
    ``max_top_sigma_m``) above the belt, then rectangularity (the top face's outline,
    taken back along the rays to the top plane, must fill its minimum rectangle:
    :func:`hull_fill`) and not curved (:func:`convex_drop` of the top's points as
    measured within ``max_top_sigma_m`` or two pixel sigmas), then the rectangle of the top face
    (orientation from the outline, extents from quantiles, edge bias corrected with
    the area), which must cover the object's cells less a
    ring of part-covered edge cells, hold a large share of all points within it and
    that ring (the top and the side faces a tilted camera sees), and be wide enough;
    (4) a box is measured on its top face (its footprint by :func:`_box_rectangle`
    when ``camera_xy_m``, the camera centre's belt-frame x and y, is given, else by
    the test's rectangle); any other object on its cells, with a robust maximum of
    the heights;
    (5) grid volume, centre of gravity and footprint hull from the cells.
    """
    x, y, h, coef, u, v = points.x_m, points.y_m, points.h_m, points.area_coef, points.u, points.v
    cell_xy, cell_h, cell_m = cells.xy_m, cells.h_m, cells.cell_m
    level, sigma, band = _measure.top_face_level(h, config.top_face)
    if u is None or v is None:
        top, n_top, coef_sum = _measure.top_face_sums(h, coef, level, band)
        top_x, top_y = np.ascontiguousarray(x[top]), np.ascontiguousarray(y[top])
        top_h = np.ascontiguousarray(h[top])
        edge = np.ones(n_top, dtype=np.bool_)
        pixel_noise = math.nan
    else:
        top_x, top_y, top_h, coef_sum, edge, pixel_noise = _measure.top_face_points(
            x, y, h, coef, u, v, level, band
        )
        if math.isfinite(pixel_noise):
            # the band from the noise of the top face's pixels: the spread of all the
            # points about the level mixes in the side faces below it (too wide a band)
            # and is measured within 10 mm (too narrow a band on a noisy face, which
            # then loses its noisiest pixels, and area)
            band = max(config.top_face.band_sigmas * pixel_noise, config.top_face.min_band_m)
            top_x, top_y, top_h, coef_sum, edge, _ = _measure.top_face_points(
                x, y, h, coef, u, v, level, band
            )
    n_top = top_x.shape[0]
    area = float(coef_sum) * (camera_height_m - level) ** 2
    cells_area = cell_xy.shape[0] * cell_m * cell_m
    is_box = False
    fill = math.nan
    k = cuboid
    # flat: the top face spreads about its level less than max_top_sigma_m (a carton's
    # sag), or, within band_sigmas of its pixels' noise, no more than a flat face with
    # that noise does (a curved top spreads over the whole band)
    flat = sigma < k.max_top_sigma_m
    if not flat and math.isfinite(pixel_noise) and pixel_noise > 0:
        spread = _measure.spread_within(h, level, config.top_face.band_sigmas * pixel_noise)
        flat = spread < k.max_top_noise_ratio * pixel_noise
    # the cheap parts of the cuboid test first: the rectangle only for candidates
    if n_top >= k.min_top_points and flat and level > k.min_level_m:
        outline = np.stack([top_x[edge], top_y[edge]], axis=1)
        if outline.shape[0] < 3:
            outline = np.stack([top_x, top_y], axis=1)
        # rectangularity (:func:`hull_fill`, of the top face's outline): a round top
        # (a drum, a disc) fills pi / 4 of its rectangle; the rest of the test on the
        # rectangle whose sides the area sets (whose fill is 1 by construction: before
        # issue 21 the fill was taken of it, and an upright drum was a box); a box's
        # footprint below
        outer = _outer_rectangle(top_x, top_y, outline, config)
        fx, fy = top_x, top_y
        if camera_xy_m is not None:
            # each point taken back along its ray to the top plane: depth noise moves
            # a point along its ray, which a tilted camera's rays turn into a
            # horizontal spread that would widen the hull and its rectangle
            f = (camera_height_m - level) / np.maximum(camera_height_m - top_h, 1e-6)
            fx = np.ascontiguousarray(camera_xy_m[0] + (top_x - camera_xy_m[0]) * f)
            fy = np.ascontiguousarray(camera_xy_m[1] + (top_y - camera_xy_m[1]) * f)
        fill = hull_fill(
            np.stack([fx[edge], fy[edge]], axis=1)
            if edge.sum() >= 3
            else np.stack([fx, fy], axis=1)
        )
        L, W, yaw, centre = _area_corrected(*outer, area)
        # a curved top (a lying pipe, a drum on its side) is flat within its band in a
        # noisy cell: it falls away from its crest to both edges, a carton's top does
        # not (sag and warp within max_top_sigma_m). On the points where they were
        # measured, not taken back along their rays: the top rows of the side face a
        # tilted camera sees lie within the band of a dark, noisy top; measured, they
        # stand at the top's edge (a vertical face), taken back to the top plane they
        # spread beyond it as a ramp falling 21-29 mm, which was a curved top
        # (development cell 30, benchmarks/narrow_boxes.py)
        drop = convex_drop(top_x, top_y, top_h, outer[2], (outer[3], outer[4]))
        curved = drop > max(
            k.max_top_sigma_m, 2.0 * pixel_noise if math.isfinite(pixel_noise) else 0.0
        )
        # the top face is the whole footprint: the object's cells hold it and a ring
        # of part-covered edge cells (mixed pixels, the majority filter) about one
        # cell wide, whatever the cell size
        ring_m = cell_m * k.ring_cells
        cover = area / max(cells_area - 2.0 * (L + W) * ring_m, 1e-12)
        # the points a cuboid shows: its top face and, from a tilted camera, its side
        # faces, which lie under the top face's outline (within the ring)
        t = math.radians(yaw)
        under = _measure.share_within(
            x, y, math.cos(t), math.sin(t), centre, 0.5 * L + ring_m, 0.5 * W + ring_m
        )
        is_box = bool(
            not curved
            and fill > k.min_fill
            and cover > k.min_cover
            and under > k.min_top_share
            and k.min_width_m <= W
        )
    if is_box:
        if camera_xy_m is not None and math.isfinite(pixel_noise) and pixel_noise > 0:
            L, W, yaw, centre = _box_rectangle(
                top_x,
                top_y,
                top_h,
                level,
                band,
                pixel_noise,
                outline,
                camera_xy_m,
                camera_height_m,
                math.sqrt(float(np.median(coef))) * (camera_height_m - level),
                config,
            )
        height = level
        quality = (
            _clip01(fill)
            * _clip01(1.0 - sigma / config.quality_sigma_m)
            * _clip01(n_top / config.quality_points)
        )
    else:
        L, W, yaw, centre = rectangle(cell_xy, cells_area, config=config)
        height = _measure.quantile(h, config.height_quantile, config.extent_bin_m)
        quality = _clip01(cells_area / max(L * W, 1e-12)) * _clip01(h.size / config.quality_points)
    ch = np.ascontiguousarray(cell_h, dtype=np.float64)
    wsum, w2sum = _measure.height_moments(ch)
    vol = wsum * cell_m * cell_m
    if wsum > 0:
        cog_xy = np.maximum(np.nan_to_num(ch), 0.0) @ cell_xy / wsum
        cog_z = 0.5 * w2sum / wsum
    else:
        cog_xy, cog_z = cell_xy.mean(axis=0), 0.0
    hull = cv2.convexHull(cell_xy.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return ObjectMeasurement(
        length_m=float(L),
        width_m=float(W),
        height_m=float(height),
        yaw_deg=float(yaw),
        centre_m=(float(centre[0]), float(centre[1])),
        cog_m=(float(cog_xy[0]), float(cog_xy[1]), cog_z),
        volume_box_m3=float(L * W * height),
        volume_grid_m3=vol,
        top_area_m2=area,
        n_points=int(h.size),
        n_cells=int(cell_xy.shape[0]),
        quality=float(quality),
        is_box=is_box,
        truncated=truncated,
        hull_m=hull,
        top_fill=float(fill),
    )


def _clip01(x: float) -> float:
    return min(max(float(x), 0.0), 1.0)
