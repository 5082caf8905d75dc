"""Measurements of one object from its belt-frame points (pure numpy).

Height is the top face above the belt surface model, never a bounding box of the
points. A box's footprint comes from its top face: orientation from the minimum
bounding rectangle of the top-face points, extents from robust quantiles, then the
edge bias of point sampling corrected with the top-face area (the sum of the
pixels' footprints on the top plane, an unbiased area estimate): the same
correction ``delta`` is added to both sides so that ``(L + delta) (W + delta)``
equals that area.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from app import _measure

#: share of points trimmed at each end when taking extents along an axis
EXTENT_QUANTILE = 0.002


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


def top_face(h: NDArray[np.float64]) -> tuple[float, float, NDArray[np.bool_]]:
    """Height (m), noise (m) and members of the top face among point heights ``h``.

    The upper half of the points (above half the 99th percentile) gives a first
    level; points within 3 robust sigmas (at least 3 mm) of it are the top face, and
    their median the level (quantiles from fine histograms, numba).
    """
    if h.size == 0:
        raise ValueError("top_face needs at least one point")
    hh = np.ascontiguousarray(h, dtype=np.float64)
    level, sigma, band = _measure.top_face_level(hh)
    top = np.abs(hh - level) < band
    return float(level), float(sigma), top


def yaw_of(angle_rad: float) -> float:
    """Direction angle to (-90, 90] degrees."""
    d = math.degrees(angle_rad)
    while d > 90.0:
        d -= 180.0
    while d <= -90.0:
        d += 180.0
    return d


def rectangle(
    xy: NDArray[np.float64], area_m2: float | None, outline: NDArray[np.float64] | None = None
) -> tuple[float, float, float, tuple[float, float]]:
    """Length, width, yaw (deg) and centre of the rectangle that the points sample.

    ``outline`` (a subset of the points holding their convex hull, e.g. the boundary
    pixels) makes the orientation search cheaper; it does not change the result.
    """
    hull_src = xy if outline is None or len(outline) < 3 else outline
    (_, _), (_, _), ang = cv2.minAreaRect(hull_src.astype(np.float32))
    theta = math.radians(ang)
    c, s = math.cos(theta), math.sin(theta)
    a = xy @ np.array([c, s])
    b = xy @ np.array([-s, c])
    q = EXTENT_QUANTILE
    (a0, a1), (b0, b1) = np.quantile(a, [q, 1 - q]), np.quantile(b, [q, 1 - q])
    la, lb = (a1 - a0) / (1 - 2 * q), (b1 - b0) / (1 - 2 * q)
    ca, cb = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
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


def measure_object(
    points: NDArray[np.float64],
    point_area_coef: NDArray[np.float64],
    camera_height_m: float,
    cell_xy: NDArray[np.float64],
    cell_h: NDArray[np.float64],
    cell_m: float,
    truncated: bool,
    pixel_uv: NDArray[np.int64] | None = None,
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
    """
    h = points[:, 2]
    level, sigma, top = top_face(h)
    xy = points[:, :2]
    top_xy = xy[top]
    area = float(np.sum(point_area_coef[top])) * (camera_height_m - level) ** 2
    cells_area = cell_xy.shape[0] * cell_m * cell_m
    is_box = False
    if top_xy.shape[0] >= 20:
        outline = None if pixel_uv is None else top_xy[_boundary(pixel_uv[top])]
        L, W, yaw, centre = rectangle(top_xy, area, outline)
        fill = area / max(L * W, 1e-12)
        top_share = top_xy.shape[0] / h.size
        cover = area / max(cells_area, 1e-12)  # the top face is the whole footprint
        is_box = bool(
            fill > 0.92 and cover > 0.8 and top_share > 0.6 and sigma < 0.006 and level > 0.008
        )
    if is_box:
        height = level
        quality = float(
            np.clip(fill, 0, 1)
            * np.clip(1.0 - sigma / 0.01, 0, 1)
            * np.clip(top_xy.shape[0] / 500.0, 0, 1)
        )
    else:
        L, W, yaw, centre = rectangle(cell_xy, cells_area)
        height = float(np.quantile(h, 0.995))
        quality = float(
            np.clip(cells_area / max(L * W, 1e-12), 0, 1) * np.clip(h.size / 500.0, 0, 1)
        )
    ch = np.maximum(np.nan_to_num(cell_h), 0.0)
    vol = float(ch.sum()) * cell_m * cell_m
    wsum = float(ch.sum())
    if wsum > 0:
        cog_xy = (ch[:, None] * cell_xy).sum(axis=0) / wsum
        cog_z = 0.5 * float((ch * ch).sum()) / wsum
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
        quality=quality,
        is_box=is_box,
        truncated=truncated,
        hull_m=hull,
    )


def _boundary(uv: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Which of a set of pixels (N, 2) as (u, v) lie on its outline (4-neighbourhood)."""
    return np.asarray(
        _measure.outline(np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]))
    )
