"""The belt's edges seen again in one frame: what fixes the camera across the belt and
about the belt's normal (the drift check's lateral shift and yaw).

A plane fit to the free belt sees a height change and a tilt, but not a camera moved
sideways or turned about the belt's normal: the belt looks the same to it. The belt's
edges do not. :class:`EdgeSampler` takes a few lines of pixels across the belt (image
columns when the belt runs along ``u``, rows when along ``v``; every pixel of each
line) into the calibrated belt frame; :func:`measure_edges` finds on each line the
outermost pair of neighbouring belt pixels at either end (a belt pixel lies within
``band_m`` of the free belt's plane: a guide's top, the floor beyond, an object are
not belt; a single stray pixel, a flying pixel between a guide and the floor, is not a
pair), puts the edge half a pixel beyond it, and fits a straight line ``y = m x + c``
to each side's edge points with :func:`~tofcell.calib.region.fit_line`, the line fit
of the calibration's belt frame (a line whose belt reaches the image border there,
or an object that covers the edge, is an outlier it drops). The calibration keeps
the lines' median over its frames and their spread (:class:`EdgeReference`); the
drift check compares a frame's lines with it.

What it cannot see: a move along the belt (a uniform belt between straight guides
looks the same from anywhere along it), an edge outside the image (that side is not
compared), a belt whose edges are not a step in height or validity (no guides and a
floor at the belt's level).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError
from tofcell.calib.region import fit_line
from tofcell.calib.surface import SurfaceModel
from tofcell.hw.intrinsics import Intrinsics


@dataclass(frozen=True)
class EdgeLine:
    """One belt edge in the belt frame: ``y = slope * x + intercept_m`` (m)."""

    slope: float
    intercept_m: float
    #: the sample lines that gave a point of it (after the fit's outliers)
    n_points: int


@dataclass(frozen=True)
class EdgeFit:
    """Both edges as seen in one frame (None: that side not seen)."""

    left: EdgeLine | None  # the edge with the larger y
    right: EdgeLine | None


@dataclass(frozen=True)
class EdgeStats:
    """One edge as the calibration's frames saw it: the median line and its spread."""

    slope: float
    intercept_m: float
    #: standard deviation over the frames of the intercept (m) and of the angle (deg);
    #: NaN when not measured (one frame, or a reference derived from the mean depth)
    sigma_intercept_m: float
    sigma_angle_deg: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "slope": self.slope,
            "intercept_m": self.intercept_m,
            "sigma_intercept_m": _num(self.sigma_intercept_m),
            "sigma_angle_deg": _num(self.sigma_angle_deg),
        }

    @staticmethod
    def from_dict(d: Any, where: str) -> EdgeStats:
        try:
            return EdgeStats(
                float(d["slope"]),
                float(d["intercept_m"]),
                _nan(d["sigma_intercept_m"]),
                _nan(d["sigma_angle_deg"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: missing or malformed field ({e})") from None


@dataclass(frozen=True)
class EdgeReference:
    """Where the calibration saw the belt's edges, and how it looked for them."""

    #: "u": the sample lines are image columns (the belt runs along u), "v": rows
    lines_along: str
    #: the column (or row) of each sample line
    positions_px: tuple[int, ...]
    #: a pixel within this height (m) of the free belt's plane is belt
    band_m: float
    left: EdgeStats | None
    right: EdgeStats | None
    #: calibration frames it was measured on (0: derived from the mean depth of an
    #: older file's static scene)
    n_frames: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "lines_along": self.lines_along,
            "positions_px": list(self.positions_px),
            "band_m": self.band_m,
            "left": self.left.to_dict() if self.left else None,
            "right": self.right.to_dict() if self.right else None,
            "n_frames": self.n_frames,
        }

    @staticmethod
    def from_dict(d: Any, where: str, shape: tuple[int, int]) -> EdgeReference:
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: must be an object")
        try:
            along = str(d["lines_along"])
            pos = tuple(int(p) for p in d["positions_px"])
            band = float(d["band_m"])
            n = int(d["n_frames"])
            left = None if d["left"] is None else EdgeStats.from_dict(d["left"], f"{where}.left")
            right = (
                None if d["right"] is None else EdgeStats.from_dict(d["right"], f"{where}.right")
            )
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: missing or malformed field ({e})") from None
        if along not in ("u", "v"):
            raise CalibrationError(f"{where}.lines_along: {along!r} is not 'u' or 'v'")
        limit = shape[1] if along == "u" else shape[0]
        if not pos or any(not 0 <= p < limit for p in pos):
            raise CalibrationError(f"{where}.positions_px: need pixels in 0..{limit - 1}")
        if not band > 0:
            raise CalibrationError(f"{where}.band_m must be > 0")
        return EdgeReference(along, pos, band, left, right, n)


def _num(x: float) -> float | None:
    return None if math.isnan(x) else x


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


class EdgeSampler:
    """The sample lines' pixels and rays, found once; :meth:`__call__` measures a frame."""

    def __init__(
        self,
        camera: Intrinsics,
        T_belt_from_camera: NDArray[np.float64],
        surface: SurfaceModel,
        lines_along: str,
        positions_px: tuple[int, ...],
        band_m: float,
    ) -> None:
        h, w = camera.shape
        pos = np.asarray(positions_px, dtype=np.int64)
        if lines_along == "u":  # columns: line k is u = pos[k], v = 0 .. h-1
            vv, uu = np.meshgrid(np.arange(h), pos, indexing="xy")
            idx = vv * w + uu
        else:  # rows: v = pos[k], u = 0 .. w-1
            uu, vv = np.meshgrid(np.arange(w), pos, indexing="xy")
            idx = vv * w + uu
        self._idx = idx  # (K, L)
        self._rays = camera.normalized_rays().reshape(-1, 2)[idx]  # (K, L, 2)
        self._R = T_belt_from_camera[:3, :3]
        self._t = T_belt_from_camera[:3, 3]
        self._surface = surface
        self.band_m = band_m

    def __call__(
        self, depth_m: NDArray[np.float32], plane: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> EdgeFit:
        """The edges in ``depth_m``; ``plane``: the free belt's ``(a, b, c)`` of
        ``h = a x + b y + c`` above the surface model (the drift check's plane fit)."""
        d = depth_m.reshape(-1)[self._idx].astype(np.float64)
        cam = np.stack([self._rays[..., 0] * d, self._rays[..., 1] * d, d], axis=-1)
        p = cam @ self._R.T + self._t
        x, y = p[..., 0], p[..., 1]
        a, b, c = plane
        with np.errstate(invalid="ignore"):
            h = p[..., 2] - self._surface(x, y) - (a * x + b * y + c)
            belt = np.abs(h) < self.band_m
        pair = belt[:, 1:] & belt[:, :-1]
        seen = pair.any(axis=1)
        n = belt.shape[1]
        lo = np.argmax(pair, axis=1)  # outermost belt pixel at the low end: lo
        hi = n - 1 - np.argmax(pair[:, ::-1], axis=1)  # ... at the high end: hi
        rows = np.arange(belt.shape[0])
        ok_lo = seen & (lo > 0)  # the belt reaches the image border: no edge there
        ok_hi = seen & (hi < n - 1)
        y_lo = y[rows, lo] + 0.5 * (y[rows, lo] - y[rows, np.minimum(lo + 1, n - 1)])
        y_hi = y[rows, hi] + 0.5 * (y[rows, hi] - y[rows, np.maximum(hi - 1, 0)])
        x_lo, x_hi = x[rows, lo], x[rows, hi]
        both = ok_lo & ok_hi
        # which end is the left (larger y) edge: the same for every line of one camera
        lo_is_left = bool(np.median(y_lo[both] - y_hi[both]) > 0) if np.any(both) else True
        lines: list[EdgeLine | None] = []
        for ok, xs, ys in ((ok_lo, x_lo, y_lo), (ok_hi, x_hi, y_hi)):
            k = max(4, len(rows) // 3)
            if np.count_nonzero(ok) < k:
                lines.append(None)
                continue
            m, c0, keep = fit_line(xs[ok], ys[ok])
            lines.append(EdgeLine(m, c0, int(np.count_nonzero(keep))))
        left, right = (lines[0], lines[1]) if lo_is_left else (lines[1], lines[0])
        return EdgeFit(left, right)


def sample_positions(
    polygon_uv: NDArray[np.float64], lines_along: str, n_lines: int
) -> tuple[int, ...]:
    """``n_lines`` evenly spaced columns (or rows) over the inner 90 % of the belt
    region's extent along the belt."""
    coord = polygon_uv[:, 0] if lines_along == "u" else polygon_uv[:, 1]
    lo, hi = float(coord.min()), float(coord.max())
    pad = 0.05 * (hi - lo)
    pos = np.unique(np.round(np.linspace(lo + pad, hi - pad, n_lines)).astype(int))
    return tuple(int(p) for p in pos)


def lines_direction(camera: Intrinsics, T_belt_from_camera: NDArray[np.float64]) -> str:
    """The image axis the belt runs along ("u" or "v"): the belt's x axis seen from the
    camera (its camera-frame direction scaled by the focal lengths)."""
    x_cam = T_belt_from_camera[0, :3]  # row 0 of R: the belt's x axis in the camera frame
    return "u" if abs(camera.fx * x_cam[0]) >= abs(camera.fy * x_cam[1]) else "v"


def reference_from(
    fits: list[EdgeFit],
    lines_along: str,
    positions_px: tuple[int, ...],
    band_m: float,
    n_frames: int,
) -> EdgeReference:
    """The reference of frames' fits: per side seen in at least half of them, the
    median slope and intercept and their standard deviations (angle in degrees)."""

    def stats(lines: list[EdgeLine | None]) -> EdgeStats | None:
        got = [ln for ln in lines if ln is not None]
        if not got or len(got) < 0.5 * len(lines):
            return None
        m = np.array([ln.slope for ln in got])
        c = np.array([ln.intercept_m for ln in got])
        ang = np.degrees(np.arctan(m))
        s_c = float(np.std(c, ddof=1)) if len(got) >= 2 else math.nan
        s_a = float(np.std(ang, ddof=1)) if len(got) >= 2 else math.nan
        return EdgeStats(float(np.median(m)), float(np.median(c)), s_c, s_a)

    return EdgeReference(
        lines_along,
        positions_px,
        band_m,
        stats([f.left for f in fits]),
        stats([f.right for f in fits]),
        n_frames,
    )


@dataclass(frozen=True)
class EdgeDrift:
    """A frame's edges against the reference: the camera moved across the belt by
    ``lateral_m`` (+y: to the left looking downstream) and turned about the belt's
    normal by ``yaw_deg`` (counter-clockwise seen from above), with the spread the
    calibration measured for each (NaN: not measured); ``sides``: edges compared."""

    lateral_m: float
    yaw_deg: float
    sigma_lateral_m: float
    sigma_yaw_deg: float
    sides: int


def compare_edges(fit: EdgeFit, ref: EdgeReference) -> EdgeDrift:
    """The belt seen shifted by ``dc`` and turned by ``d_theta`` in the calibrated belt
    frame is a camera moved by ``-dc`` and turned by ``-d_theta`` (the mean over the
    sides seen now and in the calibration; the intercepts at x = 0, the point of the
    centreline closest to the camera's foot, so a turn of the camera moves them little)."""
    dc, da, sc, sa = [], [], [], []
    for now, was in ((fit.left, ref.left), (fit.right, ref.right)):
        if now is None or was is None:
            continue
        dc.append(now.intercept_m - was.intercept_m)
        da.append(math.degrees(math.atan(now.slope) - math.atan(was.slope)))
        sc.append(was.sigma_intercept_m)
        sa.append(was.sigma_angle_deg)
    if not dc:
        return EdgeDrift(math.nan, math.nan, math.nan, math.nan, 0)
    return EdgeDrift(
        -float(np.mean(dc)),
        -float(np.mean(da)),
        float(np.max(sc)),
        float(np.max(sa)),
        len(dc),
    )
