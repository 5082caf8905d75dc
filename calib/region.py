"""The belt region: in the image (pixel polygon) and on the belt (hull, MBR, edges)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError
from tofcell.hw.errors import ConfigError


def parse_roi(text: str) -> NDArray[np.float64]:
    """Parse a pixel polygon ``"u,v u,v u,v ..."`` (at least 3 vertices)."""
    points = []
    for k, item in enumerate(text.split()):
        try:
            u, v = (float(s) for s in item.split(","))
        except ValueError:
            raise ConfigError(f"--roi vertex {k + 1} {item!r}: expected 'u,v' in pixels") from None
        points.append((u, v))
    if len(points) < 3:
        raise ConfigError(f"--roi needs at least 3 vertices 'u,v', got {len(points)}")
    return np.asarray(points, dtype=np.float64)


def polygon_mask(polygon_uv: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.bool_]:
    """Pixels (H, W) inside a (u, v) polygon."""
    mask = np.zeros(shape, dtype=np.uint8)
    cv2.fillPoly(mask, [np.round(polygon_uv).astype(np.int32).reshape(-1, 1, 2)], 1)
    return mask.astype(bool)


def largest_component(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The largest 4-connected component of a mask, after a 3x3 opening."""
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=4)
    if n <= 1:
        return np.zeros_like(mask)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return np.asarray(labels == k)


def hull_polygon(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Convex hull (u, v) of a pixel mask, counter-clockwise."""
    v, u = np.nonzero(mask)
    pts = np.stack([u, v], axis=1).astype(np.int32)
    return cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)


@dataclass(frozen=True)
class BeltEdges:
    """Belt edges fitted in a plane coordinate system (a along the belt, b across)."""

    slope: float  # db/da of the belt direction
    b_left: float  # intercept of the edge with the larger b
    b_right: float
    width_m: float


def fit_edges(a: NDArray[np.float64], b: NDArray[np.float64], bins: int = 24) -> BeltEdges:
    """Fit straight lines to both long edges of the belt points.

    The points are binned along ``a`` (inner 90 % of the range); in each bin the
    0.3 % and 99.7 % quantiles of ``b`` are edge samples; a line is fitted to each
    edge, twice, dropping samples more than 3 robust sigmas off (bins where the
    image border, not a rail, bounds the belt).
    """
    lo, hi = np.quantile(a, [0.05, 0.95])
    edges = np.linspace(lo, hi, bins + 1)
    which = np.digitize(a, edges) - 1
    centres, low, high = [], [], []
    for k in range(bins):
        sel = which == k
        if np.count_nonzero(sel) < 50:
            continue
        bl, bh = np.quantile(b[sel], [0.003, 0.997])
        centres.append(0.5 * (edges[k] + edges[k + 1]))
        low.append(bl)
        high.append(bh)
    if len(centres) < 4:
        raise CalibrationError("too few points along the belt to find its edges")
    ac = np.asarray(centres)
    m_lo, c_lo, _ = fit_line(ac, np.asarray(low))
    m_hi, c_hi, _ = fit_line(ac, np.asarray(high))
    m = 0.5 * (m_lo + m_hi)
    width = (c_hi - c_lo) / np.sqrt(1 + m * m)
    return BeltEdges(m, c_hi, c_lo, float(width))


def fit_line(
    a: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[float, float, NDArray[np.bool_]]:
    """Line ``y = m a + c`` by least squares, refitted twice without the points more
    than 3 robust sigmas off (the belt edges' fit); returns m, c and the points kept."""
    keep = np.ones(a.size, dtype=bool)
    m, c = 0.0, float(np.median(y))
    for _ in range(3):
        m, c = np.polyfit(a[keep], y[keep], 1)
        r = y - (m * a + c)
        s = 1.4826 * float(np.median(np.abs(r[keep]))) + 1e-5
        new = np.abs(r) < 3 * s
        if new.sum() < 3:
            break
        keep = new
    return float(m), float(c), keep


def mbr(points_xy: NDArray[np.float64]) -> dict[str, Any]:
    """Minimum bounding rectangle of 2-D points (m): centre, size, angle, corners."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(points_xy.astype(np.float32))
    corners = cv2.boxPoints(((cx, cy), (w, h), ang))
    return {
        "centre_m": [float(cx), float(cy)],
        "size_m": [float(w), float(h)],
        "angle_deg": float(ang),
        "corners_m": corners.astype(np.float64).tolist(),
    }
