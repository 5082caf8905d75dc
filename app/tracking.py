"""Tracks from entry to exit: association by footprint, belt speed, fusion, one result each.

Motion model: constant velocity along the belt (x), no motion across it. The belt
speed is the median of the speeds of the tracks that gave a result so far (each a
least-squares slope of x over time; fragments' slopes are not the belt's), unless it
is configured.

Association is by footprint, so that an object the segmentation cuts into pieces
for a few frames stays one track:

1. Each live track has a footprint: the hull of its last whole single view (while
   it has none, of its last single view), moved on by the belt speed to the frame's
   time. A detection is linked to a track when its centre lies in the track's
   predicted footprint, or the track's predicted centre lies in the detection's
   hull (the detection covers the track: an object entering the view grows).
2. A detection that covers the centres of several tracks is a merged frame for each
   of them (counted): they are seen, none takes it as a view of itself (touching
   objects the segmentation merged). A merge that lasts longer than ``max_missed``
   frames is supported across frames: the tracks were pieces of one object; the
   oldest confirmed one (or the oldest) goes on with the detection (its views so far
   dropped when several were confirmed), the others end there (counted as joined).
3. A track that gets one detection has a single view of itself (fused when whole).
   A track that gets several has been seen in pieces (a split frame, counted): the
   pieces are not fused into its dimensions and do not move its footprint. A split
   is supported (the pieces are objects of their own: the track goes on with the one
   as high as its last view, restarted; the others start tracks) when the pieces'
   heights do not agree (as ``confirm_share`` / ``confirm_floor_m`` define), or when
   a track never confirmed stays in pieces for longer than ``max_missed`` frames.
4. Detections linked to no track go to the nearest predicted track within ``gate_m``
   that got nothing (greedy, nearest pair first); the rest start new tracks.
5. A track is lost when nothing of it was seen for more than ``max_missed`` frames.

A track is confirmed once its latest ``confirm_frames`` whole single views agree in
length, width and height (within ``confirm_share`` of their median, or
``confirm_floor_m``) and in their place across the belt (within ``confirm_share`` of
their length, or ``confirm_floor_m``). Its dimensions are fused over its whole single
views by the median; a result is finalised exactly once, when the track's centre passes
``trigger_x_m`` or the track is lost, and only for a confirmed track: a track never
confirmed (a fragment, a piece at the edge of the view, an object the stream ended
on) ends without a result and is counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

import cv2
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
    #: a detection within no track's footprint joins the nearest predicted track within
    #: this distance that got nothing else in the frame ...
    gate_m: Annotated[float, Gt(0.0)] = 0.08
    #: ... widened by this share of the belt's travel since the previous frame
    #: (dimensionless: a late frame's prediction is less certain)
    gate_travel_share: Annotated[float, Ge(0.0)] = 0.5
    #: a track of which nothing was seen for more frames than this is lost (and finalised)
    max_missed: Annotated[int, Ge(0)] = 3
    #: trigger line: finalise when the centre passes this x (belt frame); not set = when the
    #: track is lost
    trigger_x_m: float | None = None
    #: tracks seen in fewer frames give no result
    min_frames: Annotated[int, Ge(1)] = 3
    #: a track is confirmed (it will give a result) once this many of its latest whole
    #: single views agree in length, width and height
    confirm_frames: Annotated[int, Ge(1)] = 3
    #: they agree when each dimension is within this share of their median, and their
    #: centres across the belt within this share of their length (dimensionless) ...
    confirm_share: Annotated[float, Gt(0.0)] = 0.1
    #: ... or within this distance of it (small objects)
    confirm_floor_m: Annotated[float, Ge(0.0)] = 0.005
    #: a finalised track seen in at least this many frames gives a speed estimate
    speed_min_frames: Annotated[int, Ge(3)] = 5
    #: the belt speed is the median of the speed estimates of this many latest tracks
    speed_window: Annotated[int, Ge(1)] = 50


def footprint_of(m: ObjectMeasurement) -> NDArray[np.float64]:
    """The (K, 2) footprint polygon of a measurement (belt frame, m): its hull, or,
    without one, its rectangle."""
    if m.hull_m.shape[0] >= 3:
        return np.asarray(m.hull_m, dtype=np.float64)
    c, s = np.cos(np.radians(m.yaw_deg)), np.sin(np.radians(m.yaw_deg))
    a, b = 0.5 * m.length_m, 0.5 * m.width_m
    corners = np.array([[a, b], [-a, b], [-a, -b], [a, -b]])
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(corners @ rot.T + np.asarray(m.centre_m), dtype=np.float64)


def inside(poly: NDArray[np.float64], xy: tuple[float, float]) -> bool:
    """Whether the point ``xy`` lies in (or on) the convex polygon ``poly`` (K, 2)."""
    if poly.shape[0] < 3:
        return False
    contour = poly.astype(np.float32).reshape(-1, 1, 2)
    return bool(cv2.pointPolygonTest(contour, (float(xy[0]), float(xy[1])), False) >= 0)


@dataclass
class Track:
    track_id: int
    t_first_ns: int
    t_last_ns: int
    x_m: float
    y_m: float
    #: the single views (one detection of the track in the frame) and their times
    times_ns: list[int] = field(default_factory=list)
    all: list[ObjectMeasurement] = field(default_factory=list)
    missed: int = 0
    finalised: bool = False
    #: footprint polygon (K, 2) at ``fp_t_ns`` and its centre, and whether it comes from
    #: a whole view
    fp: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)), repr=False)
    fp_centre_m: tuple[float, float] = (0.0, 0.0)
    fp_t_ns: int = 0
    fp_whole: bool = False
    #: frames in which the track was seen in pieces, or merged with another track, and
    #: the merged frames since its last view of itself
    split_frames: int = 0
    merged_frames: int = 0
    merged_run: int = 0
    split_run: int = 0
    #: "" whole; a replay's track cut by where the replay began or a gap ("began":
    #: it was in view at the first frame after a restart; "cut": open at a gap)
    partial: str = ""
    #: single views that a lasting merge showed to have been of a piece of the object
    piece_views: int = 0
    #: seen whole and consistent (it will give a result)
    confirmed: bool = False
    #: ended as a piece of another track
    joined: bool = False

    @property
    def n_frames(self) -> int:
        """Frames in which something of the track was seen."""
        return len(self.times_ns) + self.split_frames + self.merged_frames + self.piece_views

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

    def predicted(
        self, t_ns: int, speed_m_s: float
    ) -> tuple[NDArray[np.float64], tuple[float, float]]:
        """The footprint and its centre moved on with the belt to ``t_ns``."""
        dx = speed_m_s * (t_ns - self.fp_t_ns) * 1e-9
        return self.fp + np.array([dx, 0.0]), (self.fp_centre_m[0] + dx, self.fp_centre_m[1])

    def add(self, t_ns: int, m: ObjectMeasurement) -> None:
        """A single view of the track."""
        self.t_last_ns = t_ns
        self.x_m, self.y_m = m.centre_m
        self.times_ns.append(t_ns)
        self.all.append(m)
        self.missed = 0
        self.merged_run = self.split_run = 0
        if not m.truncated or not self.fp_whole:
            # the last whole footprint stands while the object leaves the view
            self.fp, self.fp_centre_m, self.fp_t_ns = footprint_of(m), m.centre_m, t_ns
            self.fp_whole = not m.truncated

    def seen_in_part(self, t_ns: int, speed_m_s: float, split: bool) -> None:
        """Seen in pieces (``split``) or merged with another track: alive, at its
        predicted place, with nothing fused."""
        self.t_last_ns = t_ns
        self.x_m, self.y_m = self.predicted(t_ns, speed_m_s)[1]
        self.missed = 0
        if split:
            self.split_frames += 1
            self.split_run += 1
        else:
            self.merged_frames += 1
            self.merged_run += 1

    def restart(self) -> None:
        """The views so far were of a piece of the object: not fused, and the track is
        confirmed again from its next views."""
        self.piece_views += len(self.times_ns)
        self.times_ns, self.all = [], []
        self.confirmed = self.fp_whole = False

    def check_confirmed(self, config: TrackerConfig) -> None:
        """Confirmed once the latest ``confirm_frames`` whole views agree."""
        if self.confirmed:
            return
        last = self.whole[-config.confirm_frames :]
        if len(last) < config.confirm_frames:
            return
        dims = np.array([(m.length_m, m.width_m, m.height_m) for m in last])
        med = np.median(dims, axis=0)
        tol = np.maximum(config.confirm_share * med, config.confirm_floor_m)
        # and their place across the belt (the belt moves nothing across it: no belt
        # speed needed), within the same share of their length: flying and mixed pixels
        # along a passing box's depth edge come as slivers that agree in size but sit
        # at a different place along that edge in each view
        y = np.array([m.centre_m[1] for m in last])
        y_tol = max(config.confirm_share * float(med[0]), config.confirm_floor_m)
        self.confirmed = bool(
            np.all(np.abs(dims - med) <= tol) and np.all(np.abs(y - np.median(y)) <= y_tol)
        )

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
    #: those frames' foreground points on the object: how well each view saw it (the
    #: classifier weighs views by them)
    frame_points: tuple[int, ...] = field(default=(), repr=False, compare=False)
    #: a replay's track cut by a restart (:attr:`Track.partial`); "" whole
    partial: str = ""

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


@dataclass(frozen=True)
class LiveTrack:
    """A track in view now, as its detection in the last frame shows it (for a robot
    that follows objects before their result)."""

    track_id: int
    x_m: float
    y_m: float
    length_m: float
    width_m: float
    height_m: float
    yaw_deg: float
    #: seen whole and consistent (it will give a result)
    confirmed: bool
    is_box: bool


def mean_yaw_deg(yaws: list[float]) -> float:
    """Mean of axis angles (period 180 deg), in (-90, 90]."""
    a = np.radians(np.asarray(yaws) * 2.0)
    y = float(np.degrees(np.arctan2(np.sin(a).mean(), np.cos(a).mean()))) / 2.0
    return y + 180.0 if y <= -90.0 else y


#: a result's position comes from the frames whose footprint (length x width) is at
#: least this share of the largest footprint the track was seen whole with
POSITION_AREA_SHARE = 0.8


def fuse(track: Track, speed_m_s: float, belt_speed_m_s: float | None = None) -> TrackResult:
    """One result of a track; ``speed_m_s`` is reported as its speed, and its position is
    moved on to ``t_last`` with ``belt_speed_m_s`` (the belt's, all objects ride the
    same belt; not given: ``speed_m_s``)."""
    belt = speed_m_s if belt_speed_m_s is None else belt_speed_m_s
    ms = track.whole or track.all
    boxes = [m for m in ms if m.is_box]
    is_box = len(boxes) * 2 > len(ms)
    use = boxes if is_box else ms
    L = float(np.median([m.length_m for m in use]))
    W = float(np.median([m.width_m for m in use]))
    H = float(np.median([m.height_m for m in use]))
    vol = L * W * H if is_box else float(np.median([m.volume_grid_m3 for m in use]))
    # position at t_last: the median over the frames that saw most of the object (a
    # footprint at least POSITION_AREA_SHARE of the largest of its whole frames) of
    # their centres moved on with the belt to t_last (a truncated footprint's centre is
    # not the object's, and frames that saw only part of it, e.g. pixels lost to low
    # amplitude at the far end of the view or a thin object seen in pieces, do not move
    # the result). They are moved on with the belt's speed, not the track's own: the
    # visible part of a rounded or tall object shifts as the view angle changes (the
    # far side of an upside-down bowl is hidden), so its centre moves slower than the
    # belt, and over a long track that slope would move the result off the object
    # (issue 9: 60-80 mm on upside-down bowls in dev cell 1)
    frame_of = {id(m): i for i, m in enumerate(track.all)}
    areas = np.array([m.length_m * m.width_m for m in ms])
    big = [m for m, a in zip(ms, areas, strict=True) if a >= POSITION_AREA_SHARE * areas.max()]
    ks = [frame_of[id(m)] for m in big]
    x_last = float(
        np.median(
            [
                m.centre_m[0] + belt * (track.t_last_ns - track.times_ns[k]) * 1e-9
                for m, k in zip(big, ks, strict=True)
            ]
        )
    )
    y_last = float(np.median([m.centre_m[1] for m in big]))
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
        frame_points=tuple(m.n_points for m in with_f),
        partial=track.partial,
    )


def _agree(values: list[float], config: TrackerConfig) -> bool:
    """Whether the values agree as a confirmed track's dimensions do: each within
    ``confirm_share`` of their median, or ``confirm_floor_m``."""
    a = np.asarray(values, dtype=np.float64)
    med = float(np.median(a))
    return bool(np.all(np.abs(a - med) <= max(config.confirm_share * med, config.confirm_floor_m)))


def _height_step(pieces: list[ObjectMeasurement], config: TrackerConfig) -> bool:
    """Whether whole pieces with flat tops (boxes) stand at heights that do not agree:
    a step between two tops, which a cut through one object does not make."""
    if not all(m.is_box and not m.truncated for m in pieces):
        return False
    return not _agree([m.height_m for m in pieces], config)


class Tracker:
    """Feeds per-frame measurements; returns the results finalised by each frame."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self.tracks: list[Track] = []
        self._next_id = 1
        #: after :meth:`restart`: the tracks the next frame begins are partial, with
        #: ids of their own (negative: they take none of the run's)
        self._begin_partial = False
        self._next_partial_id = -1
        self._speeds: list[float] = []
        self._last_ns: int | None = None
        #: tracks ended without a result (never confirmed: fragments, pieces at the edge
        #: of the view, objects the stream ended on), and how many of them ended as a
        #: piece of another track
        self.dropped = 0
        self.joined = 0
        #: frames in which a track was seen in pieces, or merged with another track
        self.split_frames = 0
        self.merged_frames = 0
        #: tracks whose lasting pieces became tracks of their own
        self.separated = 0
        #: the belt speed given from outside (the PLC's command block); None: the
        #: configured or measured one
        self.speed_override_m_s: float | None = None

    @property
    def next_track_id(self) -> int:
        """The id the next new track takes."""
        return self._next_id

    @next_track_id.setter
    def next_track_id(self, value: int) -> None:
        self._next_id = value

    @property
    def track_speeds_m_s(self) -> tuple[float, ...]:
        """The finished tracks' speeds the belt speed is the median of (the last
        ``speed_window``)."""
        return tuple(self._speeds)

    @track_speeds_m_s.setter
    def track_speeds_m_s(self, value: tuple[float, ...]) -> None:
        self._speeds = list(value)

    def restart(self, speeds_m_s: tuple[float, ...] = ()) -> list[TrackResult]:
        """A replay that begins mid-run, or goes on after a gap: finalise the open
        tracks as partial ("cut"), take the run's belt speeds (``speeds_m_s``, as the
        log recorded them), and begin the tracks of the next frame as partial
        ("began": they may have begun before it)."""
        for tr in self.tracks:
            tr.partial = tr.partial or "cut"
        out = self.flush()
        self._speeds = list(speeds_m_s)
        self._last_ns = None
        self._begin_partial = True
        return out

    @property
    def speed_m_s(self) -> float:
        """The belt speed in use: the override, else the configured, else the median
        of the finished tracks' speeds, else the initial guess."""
        if self.speed_override_m_s is not None:
            return self.speed_override_m_s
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
        pred = [tr.predicted(t_ns, v) for tr in live]
        hulls = [footprint_of(m) for m in objects]
        got: dict[int, list[int]] = {}  # track index -> detection indices
        merged: set[int] = set()
        unlinked: list[int] = []
        for oi, m in enumerate(objects):
            covers = [ti for ti, (_, c) in enumerate(pred) if inside(hulls[oi], c)]
            linked = [ti for ti, (fp, _) in enumerate(pred) if inside(fp, m.centre_m)]
            linked = sorted(set(linked) | set(covers))
            if not linked:
                unlinked.append(oi)
                continue
            if len(covers) >= 2:
                confirmed = [ti for ti in covers if live[ti].confirmed]
                owner: int | None
                if min(live[ti].merged_run for ti in covers) < cfg.max_missed:
                    merged.update(covers)  # touching objects merged by the segmentation?
                    owner = None
                else:
                    # merged for longer than a track may go unseen: pieces of one object,
                    # the oldest (confirmed) track goes on with it
                    owner = min(confirmed or covers)
                    if len(confirmed) >= 2:
                        live[owner].restart()
                    got.setdefault(owner, []).append(oi)
                for ti in covers:
                    if ti != owner and ti not in merged:
                        self._join(live[ti], got.pop(ti, []), got, owner)
                continue
            if len(covers) == 1:
                ti = covers[0]
            else:
                c = m.centre_m
                ti = min(linked, key=lambda k: np.hypot(pred[k][1][0] - c[0], pred[k][1][1] - c[1]))
            got.setdefault(ti, []).append(oi)
        for ti, tr in enumerate(live):
            if tr.finalised:  # joined another track in this frame
                continue
            seen = got.get(ti, [])
            if ti in merged:
                tr.seen_in_part(t_ns, v, split=False)
                self.merged_frames += 1
            elif len(seen) == 1:
                tr.add(t_ns, objects[seen[0]])
                tr.check_confirmed(cfg)
            elif len(seen) > 1 and (
                (not tr.confirmed and tr.split_run >= cfg.max_missed)
                or _height_step([objects[oi] for oi in seen], cfg)
            ):
                # whole flat-topped pieces of different heights (a step), or pieces of a
                # track never seen whole and consistent, apart for longer than a track may
                # go unseen: objects that came into view together. The track goes on with
                # the piece as high as its last view, or the largest.
                h_last = tr.all[-1].height_m if tr.all else 0.0
                keep = min(
                    seen,
                    key=lambda oi: (
                        abs(objects[oi].height_m - h_last),
                        -cv2.contourArea(hulls[oi].astype(np.float32)),
                    ),
                )
                tr.restart()
                tr.add(t_ns, objects[keep])
                tr.check_confirmed(cfg)
                unlinked += [oi for oi in seen if oi != keep]
                self.separated += 1
            elif len(seen) > 1:
                tr.seen_in_part(t_ns, v, split=True)
                self.split_frames += 1
        # detections within no footprint: the nearest track that got nothing, in the gate
        idle = [
            ti
            for ti, tr in enumerate(live)
            if not tr.finalised and ti not in got and ti not in merged
        ]
        pairs = []
        gate = cfg.gate_m + abs(v) * dt * cfg.gate_travel_share
        for ti in idle:
            px, py = pred[ti][1]
            for oi in unlinked:
                c = objects[oi].centre_m
                d = float(np.hypot(c[0] - px, c[1] - py))
                if d <= gate:
                    pairs.append((d, ti, oi))
        pairs.sort()
        used_t, used_o = set(), set()
        for _, ti, oi in pairs:
            if ti in used_t or oi in used_o:
                continue
            used_t.add(ti)
            used_o.add(oi)
            live[ti].add(t_ns, objects[oi])
            live[ti].check_confirmed(cfg)
        for ti in idle:
            if ti not in used_t:
                live[ti].missed += 1
        for oi in unlinked:
            if oi not in used_o:
                m = objects[oi]
                if self._begin_partial:
                    tr = Track(self._next_partial_id, t_ns, t_ns, m.centre_m[0], m.centre_m[1])
                    tr.partial = "began"
                    self._next_partial_id -= 1
                else:
                    tr = Track(self._next_id, t_ns, t_ns, m.centre_m[0], m.centre_m[1])
                    self._next_id += 1
                tr.add(t_ns, m)
                tr.check_confirmed(cfg)
                self.tracks.append(tr)
        self._begin_partial = False
        return self._finalise(
            lambda tr: (
                tr.missed > cfg.max_missed
                or (cfg.trigger_x_m is not None and tr.x_m >= cfg.trigger_x_m)
            )
        )

    def _join(
        self, piece: Track, its: list[int], got: dict[int, list[int]], owner: int | None
    ) -> None:
        """End ``piece`` as a part of the track at ``owner`` (or of none, when the
        detection merged confirmed tracks), which takes its detections of this frame."""
        if piece.finalised:
            return
        piece.finalised = piece.joined = True
        self.dropped += 1
        self.joined += 1
        if owner is not None:
            got.setdefault(owner, []).extend(o for o in its if o not in got[owner])

    def in_view(self) -> list[LiveTrack]:
        """The tracks seen whole or in part as one detection in the last frame, the
        one nearest the downstream end (largest x) first."""
        out = [
            LiveTrack(
                track_id=tr.track_id,
                x_m=tr.all[-1].centre_m[0],
                y_m=tr.all[-1].centre_m[1],
                length_m=tr.all[-1].length_m,
                width_m=tr.all[-1].width_m,
                height_m=tr.all[-1].height_m,
                yaw_deg=tr.all[-1].yaw_deg,
                confirmed=tr.confirmed,
                is_box=tr.all[-1].is_box,
            )
            for tr in self.tracks
            if not (tr.finalised or tr.joined) and tr.times_ns and tr.times_ns[-1] == self._last_ns
        ]
        return sorted(out, key=lambda t: -t.x_m)

    def flush(self) -> list[TrackResult]:
        """Finalise every open track (end of the stream)."""
        return self._finalise(lambda tr: True)

    def _finalise(self, due: Any) -> list[TrackResult]:
        out = []
        for tr in self.tracks:
            if tr.joined or tr.finalised or not due(tr):
                continue
            tr.finalised = True
            s = tr.speed_m_s()
            if tr.n_frames < self.config.min_frames or not tr.confirmed:
                # never seen whole and consistent: a piece of an object that another
                # track took over, a fragment at the edge of the view, or an object the
                # stream ended on: not an object to report (it would be a phantom at the PLC)
                self.dropped += 1
                continue
            # only a track that gives a result gives a speed estimate: a fragment (a
            # crate's wall seen apart for a few frames) moves at no belt's speed, and
            # early in a run one such estimate would be the belt's speed
            if s is not None and len(tr.times_ns) >= self.config.speed_min_frames:
                self._speeds.append(s)
                del self._speeds[: -self.config.speed_window]
            own = s if s is not None else self.speed_m_s
            belt = own if self.config.speed_m_s is None and not self._speeds else self.speed_m_s
            out.append(fuse(tr, own, belt))
        self.tracks = [t for t in self.tracks if not t.finalised]
        return out
