"""The belt's edges seen again in one frame: what fixes the camera across the belt and
about the belt's normal (the drift check's lateral shift and yaw).

A plane fit to the free belt sees a height change and a tilt, but not a camera moved
sideways or turned about the belt's normal: the belt looks the same to it. The belt's
edges do not. :class:`EdgeSampler` takes a few lines across the belt (image columns
when the belt runs along ``u``, rows when along ``v``; each :data:`LINE_WIDTH_PX`
pixels wide, their points averaged) into the calibrated belt frame and finds on each
line where the belt seen from its middle ends (:func:`_belt_run`: a point within
``band_m`` of the free belt's plane is belt; the run goes on over points above it or
invalid, objects and guides standing on the edge, and stops at the first two points
below it, the gap to a guide or the floor; what lies beyond, a guide's face or a low
guide's top at the belt's height, is never the edge), puts the edge half a pixel beyond
it, and fits a straight line ``y = m x + c`` to each side's edge points by least median
of squares (:func:`robust_line`: an object along up to half the edge is dropped; a
side no line goes through half the points of is not seen). The calibration keeps the
lines' median over its frames and their spread (:class:`EdgeReference`,
:func:`reference_from`); the drift check compares a frame's lines with it
(:func:`compare_edges`).

What it cannot see: a move along the belt (a uniform belt between straight guides
looks the same from anywhere along it), an edge outside the image (that side is not
compared), a belt whose edges are not a step in height or validity (no guides and a
floor at the belt's level).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError
from tofcell.calib.surface import SurfaceModel
from tofcell.hw.intrinsics import Intrinsics

#: a line across the belt is this many neighbouring columns (rows) wide, averaged:
#: the noise of a line's pixel is that of one pixel over its square root
LINE_WIDTH_PX = 5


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
    #: each sample line's edge point ``(x, y)`` (m; NaN: none on that line), (K, 2)
    left_xy: NDArray[np.float64] | None = None
    right_xy: NDArray[np.float64] | None = None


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
        off = np.arange(LINE_WIDTH_PX) - LINE_WIDTH_PX // 2
        if lines_along == "u":  # columns: line k is u = pos[k] + off, v = 0 .. h-1
            cols = np.clip(pos[:, None] + off[None, :], 0, w - 1)  # (K, W)
            idx = np.arange(h)[None, :, None] * w + cols[:, None, :]
        else:  # rows: v = pos[k] + off, u = 0 .. w-1
            rows = np.clip(pos[:, None] + off[None, :], 0, h - 1)
            idx = rows[:, None, :] * w + np.arange(w)[None, :, None]
        self._idx = idx  # (K, L, W): line k, pixel l along it, neighbour along the belt
        self._rays = camera.normalized_rays().reshape(-1, 2)[idx]  # (K, L, W, 2)
        self._R = T_belt_from_camera[:3, :3]
        self._t = T_belt_from_camera[:3, 3]
        self._surface = surface
        self.band_m = band_m

    def __call__(
        self, depth_m: NDArray[np.float32], plane: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> EdgeFit:
        """The edges in ``depth_m``; ``plane``: the free belt's ``(a, b, c)`` of
        ``h = a x + b y + c`` above the surface model (the drift check's plane fit)."""
        return self._edges(depth_m, plane)[0]

    def step_beyond_m(
        self, depth_m: NDArray[np.float32], plane: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> float:
        """The median height, above the belt, of the 2nd to 4th pixel beyond each
        edge found (a guide standing at the edge: its top; the floor: negative)."""
        _, h, lo, hi, ok_lo, ok_hi = self._edges(depth_m, plane)
        n = h.shape[1]
        rows = np.arange(h.shape[0])
        out = []
        for k in (2, 3, 4):
            out.append(np.where(ok_lo, h[rows, np.clip(lo - k, 0, n - 1)], np.nan))
            out.append(np.where(ok_hi, h[rows, np.clip(hi + k, 0, n - 1)], np.nan))
        v = np.concatenate(out)
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else math.nan

    def _edges(
        self, depth_m: NDArray[np.float32], plane: tuple[float, float, float]
    ) -> tuple[EdgeFit, NDArray[np.float64], Any, Any, Any, Any]:
        d = depth_m.reshape(-1)[self._idx].astype(np.float64)
        cam = np.stack([self._rays[..., 0] * d, self._rays[..., 1] * d, d], axis=-1)
        p = cam @ self._R.T + self._t
        # each line's pixel: the mean point of its LINE_WIDTH_PX neighbours along the
        # belt (the edge runs along it, so the step stays sharp; the noise is less)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all invalid: NaN
            x, y, z = (np.nanmean(p[..., i], axis=2) for i in range(3))
        a, b, c = plane
        with np.errstate(invalid="ignore"):
            h = z - self._surface(x, y) - (a * x + b * y + c)
        with np.errstate(invalid="ignore"):
            belt = np.abs(h) < self.band_m
        with np.errstate(invalid="ignore"):
            over = (h > self.band_m) | np.isnan(h)  # an object, a dark one, a guide
        lo, hi, ok_lo, ok_hi = _belt_run(belt, over, y)
        rows = np.arange(belt.shape[0])
        n = belt.shape[1]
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
            got = robust_line(xs[ok], ys[ok])
            n_kept = 0 if got is None else int(np.count_nonzero(got[2]))
            if got is None or n_kept < max(k, 0.5 * np.count_nonzero(ok)):
                # no straight line through half the points: an object along the edge
                lines.append(None)
                continue
            lines.append(EdgeLine(got[0], got[1], n_kept))
            kept = np.zeros_like(ok)
            kept[np.flatnonzero(ok)[got[2]]] = True
            ok &= kept  # the points the line was fitted to (EdgeFit's *_xy)
        xy = [
            np.where(ok[:, None], np.stack([xs, ys], axis=1), np.nan)
            for ok, xs, ys in ((ok_lo, x_lo, y_lo), (ok_hi, x_hi, y_hi))
        ]
        fit = (
            EdgeFit(lines[0], lines[1], xy[0], xy[1])
            if lo_is_left
            else EdgeFit(lines[1], lines[0], xy[1], xy[0])
        )
        return fit, h, lo, hi, ok_lo, ok_hi


def _belt_run(
    belt: NDArray[np.bool_], over: NDArray[np.bool_], y: NDArray[np.float64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_], NDArray[np.bool_]]:
    """Per line, the ends of the belt seen from its middle: from the belt pixel
    nearest the centreline (y = 0) outward over belt pixels and ``over`` pixels (above
    it or invalid: an object on the belt, a dark one, a guide standing on its edge) up
    to the first two neighbouring pixels below it (the gap to a guide, the floor
    beyond); the end is the
    outermost belt pixel before that whose inner neighbour is belt too. What lies
    beyond the first drop is never the belt's edge: a guide's face or a low guide's
    top at the belt's height behind a gap. Returns ``lo, hi`` (pixel index) and
    whether each is an edge (not the image border, and a belt pixel seen)."""
    n = belt.shape[1]
    idx = np.arange(n)
    with np.errstate(invalid="ignore"):
        start = np.argmin(np.where(belt, np.abs(y), np.inf), axis=1)
    seen = belt.any(axis=1)
    drop = ~belt & ~over
    pair = np.zeros_like(belt)
    pair[:, :-1] = drop[:, :-1] & drop[:, 1:]  # pixels j and j + 1 both below
    s = start[:, None]
    # high end: the first drop pair at or after the start (n: none)
    after = pair & (idx[None, :] > s)
    j_hi = np.where(after.any(axis=1), np.argmax(after, axis=1), n)
    # low end: the last drop pair ending before the start (-1: none)
    before = pair & (idx[None, :] + 1 < s)
    j_lo = np.where(before.any(axis=1), n - 1 - np.argmax(before[:, ::-1], axis=1) + 1, -1)
    inner_hi = np.zeros_like(belt)
    inner_hi[:, 1:] = belt[:, 1:] & belt[:, :-1]  # belt, and its neighbour toward lo
    inner_lo = np.zeros_like(belt)
    inner_lo[:, :-1] = belt[:, :-1] & belt[:, 1:]
    run_hi = inner_hi & (idx[None, :] < j_hi[:, None]) & (idx[None, :] >= s)
    run_lo = inner_lo & (idx[None, :] > j_lo[:, None]) & (idx[None, :] <= s)
    hi = np.where(run_hi.any(axis=1), n - 1 - np.argmax(run_hi[:, ::-1], axis=1), 0)
    lo = np.where(run_lo.any(axis=1), np.argmax(run_lo, axis=1), n - 1)
    ok_hi = seen & run_hi.any(axis=1) & (hi < n - 1)
    ok_lo = seen & run_lo.any(axis=1) & (lo > 0)
    return lo.astype(np.int64), hi.astype(np.int64), ok_lo, ok_hi


def robust_line(
    x: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[float, float, NDArray[np.bool_]] | None:
    """The line ``y = m x + c`` through most of the points: least median of squares
    over the lines through every pair of points (an object along part of the edge,
    up to half the points, does not pull it), then least squares over the points
    within 2.5 of its robust sigmas (at least 0.5 mm). Returns ``m, c`` and which
    points it kept, None with fewer than 3 points."""
    if x.size < 3:
        return None
    i, j = np.triu_indices(x.size, 1)
    dx = x[j] - x[i]
    good = np.abs(dx) > 1e-6
    i, j, dx = i[good], j[good], dx[good]
    if i.size == 0:
        return None
    m = (y[j] - y[i]) / dx
    c = y[i] - m * x[i]
    r2 = (y[None, :] - (m[:, None] * x[None, :] + c[:, None])) ** 2
    med = np.median(r2, axis=1)
    best = int(np.argmin(med))
    sigma = max(1.4826 * (1 + 5 / max(1, x.size - 2)) * math.sqrt(med[best]), 0.0005)
    keep = np.sqrt(r2[best]) < 2.5 * sigma
    if np.count_nonzero(keep) < 3:
        return None
    m1, c1 = np.polyfit(x[keep], y[keep], 1)
    return float(m1), float(c1), keep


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
    median slope and intercept, and their spread, each the larger of two upper
    bounds (95 %, :func:`_upper`): the standard deviation of the fits over the
    frames (angle in degrees; ten frames give it to within a factor of 1.6 only),
    and the spread of a line fitted to points as scattered over the frames as the
    sample lines' points the fits kept, pooled over the lines (many more: ``sigma_p``,
    and a line fit's spread by least squares, ``sigma_p * sqrt(1 / n + mean(x)^2 /
    Sxx)`` for the intercept, ``sigma_p / sqrt(Sxx)`` for the slope)."""

    def stats(
        lines: list[EdgeLine | None], pts: list[NDArray[np.float64] | None]
    ) -> EdgeStats | None:
        got = [ln for ln in lines if ln is not None]
        if not got or len(got) < 0.5 * len(lines):
            return None
        m = np.array([ln.slope for ln in got])
        c = np.array([ln.intercept_m for ln in got])
        ang = np.degrees(np.arctan(m))
        if len(got) < 2:
            return EdgeStats(float(m[0]), float(c[0]), math.nan, math.nan)
        up = _upper(len(got) - 1)
        s_c = up * float(np.std(c, ddof=1))
        s_a = up * float(np.std(ang, ddof=1))
        p_c, p_a, dof = _pooled(pts)
        if math.isfinite(p_c):
            s_c, s_a = max(s_c, _upper(dof) * p_c), max(s_a, _upper(dof) * p_a)
        return EdgeStats(float(np.median(m)), float(np.median(c)), s_c, s_a)

    return EdgeReference(
        lines_along,
        positions_px,
        band_m,
        stats([f.left for f in fits], [f.left_xy for f in fits]),
        stats([f.right for f in fits], [f.right_xy for f in fits]),
        n_frames,
    )


def _upper(dof: int) -> float:
    """The factor from a standard deviation on ``dof`` degrees of freedom to the 95 %
    upper bound of the true one, ``sqrt(dof / chi2_0.05(dof))`` (the chi-square
    quantile by Wilson and Hilferty: 1.65 for 9, 1.09 for 360)."""
    k = max(1, dof)
    q = k * (1 - 2 / (9 * k) - 1.6449 * math.sqrt(2 / (9 * k))) ** 3
    return math.sqrt(k / q) if q > 0 else math.inf


def _pooled(pts: list[NDArray[np.float64] | None]) -> tuple[float, float, int]:
    """The intercept (m) and angle (deg) spread of a line fit to points scattered
    over the frames like ``pts`` (each line's standard deviation over the frames,
    pooled over the lines), and its degrees of freedom (NaN, 0: fewer than 3 lines
    seen in 2 frames)."""
    got = [p for p in pts if p is not None]
    if len(got) < 2:
        return math.nan, math.nan, 0
    xy = np.stack(got)  # (F, K, 2)
    y = xy[..., 1]
    n_seen = np.sum(np.isfinite(y), axis=0)
    use = n_seen >= 2
    if np.count_nonzero(use) < 3:
        return math.nan, math.nan, 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dev = y[:, use] - np.nanmean(y[:, use], axis=0)
        x = np.nanmedian(xy[:, use, 0], axis=0)
    dof = int(np.sum(n_seen[use] - 1))
    var_p = float(np.nansum(dev**2)) / dof
    sxx = float(np.sum((x - x.mean()) ** 2))
    if not sxx > 0:
        return math.nan, math.nan, 0
    s_c = math.sqrt(var_p * (1.0 / x.size + x.mean() ** 2 / sxx))
    return s_c, math.degrees(math.sqrt(var_p / sxx)), dof


@dataclass(frozen=True)
class EdgeDrift:
    """A frame's edges against the reference: the camera moved across the belt by
    ``lateral_m`` (+y: to the left looking downstream) and turned about the belt's
    normal by ``yaw_deg`` (counter-clockwise seen from above), with the spread the
    calibration measured for each (NaN: not measured); ``sides``: edges compared;
    ``disagree_m``, ``disagree_deg``: how far the two edges' moves differ (0 with one
    side: a camera's move shifts and turns both edges alike, an object along one
    edge does not)."""

    lateral_m: float
    yaw_deg: float
    sigma_lateral_m: float
    sigma_yaw_deg: float
    sides: int
    disagree_m: float = 0.0
    disagree_deg: float = 0.0
    sigma_disagree_m: float = math.nan
    sigma_disagree_deg: float = math.nan


def compare_edges(fit: EdgeFit, ref: EdgeReference) -> EdgeDrift:
    """The belt seen shifted by ``dc`` and turned by ``d_theta`` in the calibrated belt
    frame is a camera moved by ``-dc`` and turned by ``-d_theta`` (the intercepts at
    x = 0, the point of the centreline closest to the camera's foot, so a turn of the
    camera moves them little). Over the sides seen now and in the calibration: the
    mean weighted by the inverse of the spread the calibration measured on each (an
    edge seen clearly is not drowned by one behind mixed pixels or a low guide), its
    spread ``1 / sqrt(sum(1 / sigma^2))``; the plain mean and no spread when one is
    not measured. ``disagree_*``: the two sides' difference; ``sigma_disagree_*``
    its spread, ``sqrt(sigma_left^2 + sigma_right^2)``."""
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
    lat, s_lat = _combine(dc, sc)
    yaw, s_yaw = _combine(da, sa)
    return EdgeDrift(
        -lat,
        -yaw,
        s_lat,
        s_yaw,
        len(dc),
        float(np.ptp(dc)),
        float(np.ptp(da)),
        math.hypot(*sc) if len(sc) == 2 else math.nan,
        math.hypot(*sa) if len(sa) == 2 else math.nan,
    )


def _combine(values: list[float], sigmas: list[float]) -> tuple[float, float]:
    """Inverse-variance weighted mean and its spread; plain mean, NaN spread, when a
    spread is not measured (or zero)."""
    s = np.asarray(sigmas, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(s) & (s > 0)):
        return float(v.mean()), math.nan
    w = 1.0 / s**2
    return float(np.sum(w * v) / np.sum(w)), float(1.0 / math.sqrt(float(np.sum(w))))
