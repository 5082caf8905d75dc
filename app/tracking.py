"""Tracks from entry to exit: association, belt speed, fusion, one final result each.

Motion model: constant velocity along the belt (x), no motion across it. The belt
speed is the median of the speeds of the tracks seen so far (each a least-squares
slope of x over time), unless it is configured. Each detection goes to the
nearest predicted track within ``gate_m`` (greedy, nearest pair first). A track's
dimensions are fused over the frames in which it was whole (not truncated), by the
median; a result is finalised exactly once, when the track's centre passes
``trigger_x_m`` or the track is lost (not seen for ``max_missed`` frames). A track
never seen whole (a fragment at the edge of the view, or an object the stream
ended on) gives no result.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray

from tofcell.app.vision.measure import ObjectMeasurement
from tofcell.hw.settings import Checked, Ge, Gt


@dataclass(frozen=True)
class TrackerConfig(Checked):
    """Tracks, belt speed and when a result is finalised."""

    #: belt speed source: the speed if known (configuration or PLC); not set = the median
    #: of the speeds measured by the tracks
    speed_m_s: Annotated[float, Ge(0.0)] | None = None
    #: belt speed assumed before any track gave an estimate
    initial_speed_m_s: Annotated[float, Ge(0.0)] = 0.25
    #: a detection joins the nearest predicted track within this distance ...
    gate_m: Annotated[float, Gt(0.0)] = 0.08
    #: ... widened by this share of the belt's travel since the previous frame
    #: (dimensionless: a late frame's prediction is less certain)
    gate_travel_share: Annotated[float, Ge(0.0)] = 0.5
    #: a track not seen for more frames than this is lost (and finalised)
    max_missed: Annotated[int, Ge(0)] = 3
    #: trigger line: finalise when the centre passes this x (belt frame); not set = when the
    #: track is lost
    trigger_x_m: float | None = None
    #: tracks seen in fewer frames give no result
    min_frames: Annotated[int, Ge(1)] = 3
    #: a finalised track seen in at least this many frames gives a speed estimate
    speed_min_frames: Annotated[int, Ge(3)] = 5
    #: the belt speed is the median of the speed estimates of this many latest tracks
    speed_window: Annotated[int, Ge(1)] = 50


@dataclass
class Track:
    track_id: int
    t_first_ns: int
    t_last_ns: int
    x_m: float
    y_m: float
    times_ns: list[int] = field(default_factory=list)
    all: list[ObjectMeasurement] = field(default_factory=list)
    missed: int = 0
    finalised: bool = False

    @property
    def n_frames(self) -> int:
        return len(self.times_ns)

    def velocity_m_s(self) -> tuple[float, float] | None:
        """Least-squares slopes of x and y over time in the frames where the object was
        whole (while it enters or leaves the view its centre moves slower than the belt)."""
        t = [ti for ti, m in zip(self.times_ns, self.all, strict=True) if not m.truncated]
        xy = np.asarray([m.centre_m for m in self.all if not m.truncated])
        if len(t) < 3 or t[-1] <= t[0]:
            return None
        tt = (np.asarray(t) - t[0]) * 1e-9
        return float(np.polyfit(tt, xy[:, 0], 1)[0]), float(np.polyfit(tt, xy[:, 1], 1)[0])

    def speed_m_s(self) -> float | None:
        """Speed along the belt (x), see :meth:`velocity_m_s`."""
        v = self.velocity_m_s()
        return None if v is None else v[0]

    def add(self, t_ns: int, m: ObjectMeasurement) -> None:
        self.t_last_ns = t_ns
        self.x_m, self.y_m = m.centre_m
        self.times_ns.append(t_ns)
        self.all.append(m)
        self.missed = 0

    @property
    def whole(self) -> list[ObjectMeasurement]:
        return [m for m in self.all if not m.truncated]


@dataclass(frozen=True)
class TrackResult:
    """The one fused result of a track (its class, if any, is decided after fusion by
    the runner's classify stage, see :class:`tofcell.app.records.Result`)."""

    track_id: int
    t_first_ns: int
    t_last_ns: int
    n_frames: int
    n_whole: int
    kind: str
    length_m: float
    width_m: float
    height_m: float
    volume_m3: float
    yaw_deg: float
    x_m: float  # at t_last_ns
    y_m: float
    speed_m_s: float
    #: direction of motion in the belt plane, degrees from belt x (0 = downstream)
    heading_deg: float
    quality: float
    truncated: bool
    #: shape features of the frames in which the object was whole (oldest first), and
    #: those frames' length, width, height (m)
    frame_features: tuple[NDArray[np.float64], ...] = field(default=(), repr=False, compare=False)
    frame_dims: tuple[tuple[float, float, float], ...] = field(
        default=(), repr=False, compare=False
    )

    def to_dict(self) -> dict[str, Any]:
        return {
            "track_id": self.track_id,
            "t_first_ns": self.t_first_ns,
            "t_last_ns": self.t_last_ns,
            "n_frames": self.n_frames,
            "n_whole": self.n_whole,
            "kind": self.kind,
            "length_mm": round(self.length_m * 1000, 2),
            "width_mm": round(self.width_m * 1000, 2),
            "height_mm": round(self.height_m * 1000, 2),
            "volume_l": round(self.volume_m3 * 1000, 4),
            "yaw_deg": round(self.yaw_deg, 2),
            "x_mm": round(self.x_m * 1000, 2),
            "y_mm": round(self.y_m * 1000, 2),
            "speed_mm_s": round(self.speed_m_s * 1000, 2),
            "heading_deg": round(self.heading_deg, 2),
            "quality": round(self.quality, 3),
            "truncated": self.truncated,
        }


def mean_yaw_deg(yaws: list[float]) -> float:
    """Mean of axis angles (period 180 deg), in (-90, 90]."""
    a = np.radians(np.asarray(yaws) * 2.0)
    y = float(np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean()))) / 2.0
    return y + 180.0 if y <= -90.0 else y


def fuse(track: Track, speed_m_s: float) -> TrackResult:
    ms = track.whole or track.all
    boxes = [m for m in ms if m.is_box]
    is_box = len(boxes) * 2 > len(ms)
    use = boxes if is_box else ms
    L = float(np.median([m.length_m for m in use]))
    W = float(np.median([m.width_m for m in use]))
    H = float(np.median([m.height_m for m in use]))
    vol = L * W * H if is_box else float(np.median([m.volume_grid_m3 for m in use]))
    # position at t_last from the last frame in which the object was whole, moved on
    # with the belt (a truncated footprint's centre is not the object's)
    k = max(i for i, m in enumerate(track.all) if m is ms[-1])
    x_w, y_last = ms[-1].centre_m
    x_last = x_w + speed_m_s * (track.t_last_ns - track.times_ns[k]) * 1e-9
    vel = track.velocity_m_s()
    heading = 0.0 if vel is None else float(np.degrees(np.arctan2(vel[1], vel[0])))
    with_f = [m for m in track.whole if m.features is not None]
    feats = tuple(m.features for m in with_f if m.features is not None)
    return TrackResult(
        track_id=track.track_id,
        t_first_ns=track.t_first_ns,
        t_last_ns=track.t_last_ns,
        n_frames=track.n_frames,
        n_whole=len(track.whole),
        kind="box" if is_box else "object",
        length_m=L,
        width_m=W,
        height_m=H,
        volume_m3=vol,
        yaw_deg=mean_yaw_deg([m.yaw_deg for m in use]),
        x_m=x_last,
        y_m=y_last,
        speed_m_s=speed_m_s,
        heading_deg=heading,
        quality=float(np.median([m.quality for m in use])),
        truncated=not track.whole,
        frame_features=feats,
        frame_dims=tuple((m.length_m, m.width_m, m.height_m) for m in with_f),
    )


class Tracker:
    """Feeds per-frame measurements; returns the results finalised by each frame."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        self._next_id = 1
        self._speeds: list[float] = []
        self._last_ns: int | None = None
        #: tracks ended without a result (never seen whole)
        self.dropped = 0

    @property
    def speed_m_s(self) -> float:
        if self.config.speed_m_s is not None:
            return self.config.speed_m_s
        if self._speeds:
            return float(np.median(self._speeds))
        return self.config.initial_speed_m_s

    def update(self, t_ns: int, objects: list[ObjectMeasurement]) -> list[TrackResult]:
        cfg = self.config
        dt = 0.0 if self._last_ns is None else (t_ns - self._last_ns) * 1e-9
        self._last_ns = t_ns
        v = self.speed_m_s
        live = [t for t in self.tracks if not t.finalised]
        pairs = []
        for ti, tr in enumerate(live):
            px = tr.x_m + v * (t_ns - tr.t_last_ns) * 1e-9
            for oi, m in enumerate(objects):
                d = float(np.hypot(m.centre_m[0] - px, m.centre_m[1] - tr.y_m))
                if d <= cfg.gate_m + abs(v) * dt * cfg.gate_travel_share:
                    pairs.append((d, ti, oi))
        pairs.sort()
        used_t, used_o = set(), set()
        for _, ti, oi in pairs:
            if ti in used_t or oi in used_o:
                continue
            used_t.add(ti)
            used_o.add(oi)
            live[ti].add(t_ns, objects[oi])
        for ti, tr in enumerate(live):
            if ti not in used_t:
                tr.missed += 1
        for oi, m in enumerate(objects):
            if oi not in used_o:
                tr = Track(self._next_id, t_ns, t_ns, m.centre_m[0], m.centre_m[1])
                tr.add(t_ns, m)
                self._next_id += 1
                self.tracks.append(tr)
        return self._finalise(
            lambda tr: (
                tr.missed > cfg.max_missed
                or (cfg.trigger_x_m is not None and tr.x_m >= cfg.trigger_x_m)
            )
        )

    def flush(self) -> list[TrackResult]:
        """Finalise every open track (end of the stream)."""
        return self._finalise(lambda tr: True)

    def _finalise(self, due: Any) -> list[TrackResult]:
        out = []
        for tr in self.tracks:
            if tr.finalised or not due(tr):
                continue
            tr.finalised = True
            s = tr.speed_m_s()
            if s is not None and tr.n_frames >= self.config.speed_min_frames:
                self._speeds.append(s)
                del self._speeds[: -self.config.speed_window]
            if tr.n_frames < self.config.min_frames or not tr.whole:
                # never seen whole: a piece of an object at the edge of the view that
                # another track took over, or an object the stream ended on: not an object
                # to report (it would be a phantom at the PLC)
                self.dropped += 1
                continue
            out.append(fuse(tr, s if s is not None else self.speed_m_s))
        self.tracks = [t for t in self.tracks if not t.finalised]
        return out
