"""The records the frame loop hands to its sinks: results, frame reports, status, stats.

One reason enum (:class:`~tofcell.app.reasons.Reason`) names every way a frame can
be lost or unusable; the PLC status bits will be built from it. One stats record
(:class:`Stats`) counts them, with the results, the measurement faults, the drift
checks and what each sink dropped.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import math
import threading
from dataclasses import dataclass, field
from typing import Any

from tofcell.app.reasons import Reason
from tofcell.app.tracking import LiveTrack, TrackResult
from tofcell.app.vision.pipeline import FrameObjects
from tofcell.calib.calibration import BeltCalibration, DriftReport
from tofcell.hw.errors import ConfigError
from tofcell.hw.faults import CameraFault
from tofcell.hw.frame import Frame

__all__ = [
    "MAX_RESULT_ID",
    "CameraState",
    "FrameReport",
    "Health",
    "Reason",
    "Result",
    "ResultIds",
    "RunCommands",
    "RunContext",
    "SinkHealth",
    "Stats",
    "Status",
    "next_result_id",
]

#: the largest result id (a 32-bit register pair at the PLC); the one after it is 1
MAX_RESULT_ID = 0xFFFFFFFF


def next_result_id(result_id: int) -> int:
    """The id after ``result_id``: 1, 2, ..., MAX_RESULT_ID, then 1 again (0 is never
    an id: "none yet")."""
    return result_id % MAX_RESULT_ID + 1


class ResultIds:
    """The result ids of one process (thread-safe): ``first``, then each the one after
    the last (:func:`next_result_id`). The PLC interface owns one for as long as it
    lives and every run of the frame loop takes its ids from it, so that an id is never
    given twice to the PLC; a replay makes its own."""

    def __init__(self, first: int = 1) -> None:
        if not 1 <= first <= MAX_RESULT_ID:
            raise ConfigError(f"first result id {first}: need 1..{MAX_RESULT_ID}")
        self._next = first
        self._lock = threading.Lock()

    def take(self) -> int:
        """The next id."""
        with self._lock:
            rid = self._next
            self._next = next_result_id(rid)
            return rid

    def peek(self) -> int:
        """The id :meth:`take` would give now."""
        return self._next

    def set_next(self, rid: int) -> None:
        """Go on from ``rid`` (a replay: as the log says the run did)."""
        with self._lock:
            self._next = rid


@dataclass(frozen=True)
class Result:
    """One finalised track as the cell reports it: the fused measurements and, with a
    model, the class decided once for the whole track."""

    track: TrackResult
    #: the classifier's decision (None without a model)
    class_id: int | None = None
    class_name: str | None = None
    #: 0..1 (dimensionless)
    confidence: float | None = None
    #: the id the runner gave it (1, 2, ...; what the PLC takes and acknowledges, the
    #: log's /cell/results and /cell/plc name it); 0: none (a result outside a run,
    #: or one withheld from the PLC)
    result_id: int = 0
    #: in doubt: the drift check had confirmed that the camera moved (latched until a
    #: new calibration), or confirmed it at the check after the one that first found
    #: the belt away, while this result waited for it (docs/pipeline.md, "Results in
    #: doubt")
    camera_moved: bool = False
    #: in doubt and not published to the PLC (``runner.results_in_doubt =
    #: "withhold"``): it has no result id and is logged only
    withheld: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The JSON record of ``tofcell replay --results`` (keys, order and rounding
        are a contract with the consumers of the file): ``result_id`` first (when it
        has one), then the track's fields, then the class, then ``camera_moved`` and
        ``withheld`` (each only when true: a result without them is not in doubt)."""
        d: dict[str, Any] = {"result_id": self.result_id} if self.result_id else {}
        d.update(self.track.to_dict())
        if self.class_id is not None:
            d["class_id"] = self.class_id
            d["class_name"] = self.class_name
            d["confidence"] = round(float(self.confidence or 0.0), 3)
        if self.camera_moved:
            d["camera_moved"] = True
        if self.withheld:
            d["withheld"] = True
        if self.track.partial:
            # a replay's only: its track was cut where the replay began or by a gap
            d["partial"] = self.track.partial
        return d


@dataclass(frozen=True)
class FrameReport:
    """One processed frame: the frame itself and what the pipeline found in it."""

    frame: Frame
    found: FrameObjects
    #: why it gave no objects (None: the frame was usable)
    reason: Reason | None
    #: the tracks seen in this frame (downstream first), and the belt speed in use
    tracks: tuple[LiveTrack, ...] = ()
    belt_speed_m_s: float = 0.0
    #: the belt speed the loop was told to use (the PLC's belt_speed_override), in
    #: force at this frame; None: the measured one. The log records it with every
    #: frame, so that a replay uses it at the same frames
    belt_speed_override_m_s: float | None = None
    #: results are in doubt (the camera moved: :attr:`Status.in_doubt`)
    in_doubt: bool = False
    #: the loop's next track id and next result id before this frame (None: not
    #: known); the log records them, so that a replay beginning mid-run numbers as the
    #: run did
    next_track_id: int | None = None
    next_result_id: int | None = None
    #: the finished tracks' speeds the tracker's belt speed is the median of, before
    #: this frame (the log records them where they change and first in every file)
    track_speeds_m_s: tuple[float, ...] | None = None


@dataclass
class Stats:
    """Counters of one run of the loop (a sink gets a copy, see :meth:`snapshot`)."""

    #: frames processed by the pipeline
    frames: int = 0
    #: results reported (finalised tracks), and how many were boxes or truncated
    results: int = 0
    boxes: int = 0
    truncated: int = 0
    #: lost or unusable frames by reason
    reasons: dict[Reason, int] = field(default_factory=dict)
    #: objects the pipeline found but could not measure (degenerate shapes)
    measurement_faults: int = 0
    #: whole objects too small for shape features (they stay objects, without class)
    feature_faults: int = 0
    #: tracks that ended without a result: never seen whole and consistent, or in too
    #: few frames (a fragment of an object, or an object the stream ended on) ...
    tracks_dropped: int = 0
    #: ... and how many of them ended as a piece of another track
    tracks_joined: int = 0
    #: frames in which a track was seen in pieces (the segmentation split an object),
    #: and in which touching objects' tracks were seen merged into one detection
    split_frames: int = 0
    merged_frames: int = 0
    #: drift checks made, and how many found the belt away from where the
    #: calibration says (has the camera moved?)
    drift_checks: int = 0
    camera_moved: int = 0
    #: results flagged camera_moved (in doubt), and how many of them were withheld
    #: from the PLC (runner.results_in_doubt)
    results_flagged: int = 0
    results_withheld: int = 0
    #: events each sink dropped (full queue), and its errors, by sink name
    sink_drops: dict[str, int] = field(default_factory=dict)
    sink_errors: dict[str, int] = field(default_factory=dict)

    def count(self, reason: Reason, n: int = 1) -> None:
        self.reasons[reason] = self.reasons.get(reason, 0) + n

    @property
    def bad_frames(self) -> int:
        """Frames lost because the camera or recording gave them malformed."""
        return self.reasons.get(Reason.BAD_FRAME, 0)

    @property
    def timeouts(self) -> int:
        return self.reasons.get(Reason.TIMEOUT, 0)

    @property
    def dropped_frames(self) -> int:
        """Frames the camera never delivered (gaps in the frame counter)."""
        return self.reasons.get(Reason.DROPPED, 0)

    @property
    def starting_frames(self) -> int:
        """Frames of the camera that passed while the process was starting."""
        return self.reasons.get(Reason.STARTING, 0)

    @property
    def overrun_frames(self) -> int:
        """Frames the capture queue dropped for newer ones (the loop was too slow)."""
        return self.reasons.get(Reason.OVERRUN, 0)

    def snapshot(self) -> Stats:
        return copy.deepcopy(self)

    def summary(self) -> str:
        """One line: frames, losses, faults, drift and sink drops."""
        text = (
            f"{self.frames} frames ({self.bad_frames} bad, {self.timeouts} timeouts, "
            f"{self.dropped_frames} dropped"
            + (f", {self.starting_frames} missed while starting" if self.starting_frames else "")
            + (f", {self.overrun_frames} overrun" if self.overrun_frames else "")
            + f"), {self.results} objects finalised "
            f"({self.boxes} boxes, {self.truncated} truncated), "
            f"{self.measurement_faults} measurement faults, {self.tracks_dropped} tracks "
            f"without a result ({self.tracks_joined} joined another track), "
            f"{self.split_frames} split frames, {self.merged_frames} merged frames, camera "
            f"moved in "
            f"{self.camera_moved} of {self.drift_checks} drift checks"
        )
        if self.results_flagged:
            text += (
                f", {self.results_flagged} results in doubt (camera moved; "
                f"{self.results_withheld} withheld from the PLC)"
            )
        drops = {k: v for k, v in self.sink_drops.items() if v}
        errors = {k: v for k, v in self.sink_errors.items() if v}
        if drops:
            text += ", sink drops " + ", ".join(f"{k} {v}" for k, v in sorted(drops.items()))
        if errors:
            text += ", sink errors " + ", ".join(f"{k} {v}" for k, v in sorted(errors.items()))
        return text

    def counters(self) -> dict[str, Any]:
        """The counters as a JSON-ready record (the log's ``/cell/status``)."""
        return {
            "frames": self.frames,
            "results": self.results,
            "boxes": self.boxes,
            "truncated": self.truncated,
            "lost_frames": {k.value: v for k, v in sorted(self.reasons.items())},
            "measurement_faults": self.measurement_faults,
            "feature_faults": self.feature_faults,
            "tracks_dropped": self.tracks_dropped,
            "tracks_joined": self.tracks_joined,
            "split_frames": self.split_frames,
            "merged_frames": self.merged_frames,
            "drift_checks": self.drift_checks,
            "camera_moved": self.camera_moved,
            "results_flagged": self.results_flagged,
            "results_withheld": self.results_withheld,
            "sink_drops": dict(sorted(self.sink_drops.items())),
            "sink_errors": dict(sorted(self.sink_errors.items())),
        }

    def reasons_line(self) -> str:
        """``"no_valid_pixels 3, timeout 1"`` (sorted by name; "" when none)."""
        return ", ".join(f"{k.value} {v}" for k, v in sorted(self.reasons.items()))


class CameraState(enum.StrEnum):
    """What the camera is doing (the health block's ``camera_state``)."""

    #: not opened yet (the process is starting)
    NOT_OPEN = "not_open"
    #: open, and frames arrive
    OPEN = "open"
    #: open, but no frame within ``modbus.camera_timeout_s``
    NO_FRAMES = "no_frames"
    #: did not open: retried with back-off (``camera.retry_s``)
    ABSENT = "absent"


@dataclass(frozen=True)
class SinkHealth:
    """One sink's figures at a status (what it has; None: not a figure of this sink)."""

    #: events in its queue now, and the queue's capacity (0: the sink has no queue)
    queue_depth: int = 0
    queue_size: int = 0
    #: bytes it wrote so far in this run (the MCAP log)
    bytes_written: int | None = None
    #: its output's faults so far (the MCAP log: files it could not open, write or complete)
    faults: int | None = None
    #: peers connected now (the PLC interface: Modbus clients of the server; the client
    #: mode: 1 while connected to the PLC)
    clients: int | None = None


@dataclass(frozen=True)
class Health:
    """The health of a live run over one status interval (docs/statuspage.md, "Health").

    Percentiles come from bounded rings of per-frame times that the loop writes (one
    store per frame; sorted only at the status): ``frame_ms_*`` the loop's own time
    per frame (pipeline, tracker, the sinks' calls; not the wait for the camera),
    ``latency_ms_*`` from the frame's arrival on this host (the capture thread's
    monotonic stamp, or the grab's return) to its results and report handed to the
    sinks: the time in the capture queue included. (The frame's device stamp runs on
    the camera's clock and the simulator's stamps are synthetic: neither compares with
    the host's clock.) ``samples``: frames in the interval the rings hold (the last
    :data:`~tofcell.app.runner.HEALTH_RING` at most). No frame: NaN.
    """

    frame_ms_p50: float = math.nan
    frame_ms_p95: float = math.nan
    frame_ms_p99: float = math.nan
    latency_ms_p50: float = math.nan
    latency_ms_p95: float = math.nan
    latency_ms_p99: float = math.nan
    samples: int = 0
    #: frames in the capture queue now, and its capacity (0: no capture thread)
    capture_queue_depth: int = 0
    capture_queue_size: int = 0
    #: the camera's state and its faults in this run (timeouts and bad frames)
    camera: CameraState = CameraState.OPEN
    camera_faults: int = 0
    #: why the camera gives no frames now, as its backend knows it (the device
    #: unplugged, no permission, a stream that stopped: :class:`FaultCause`); None
    #: while frames come, or for a source that knows no causes (simulator, recording)
    camera_fault: CameraFault | None = None
    #: the camera's latest fault in this run, kept after it passed (None: none yet)
    camera_last_fault: CameraFault | None = None
    #: times the camera's backend opened the device again after a fault
    camera_reconnects: int = 0
    #: every output other than the PLC's took every event since the previous status
    #: (no drops, no errors: the status bit LOGGING_OK)
    logging_ok: bool = True
    #: each sink's figures, by sink name
    sinks: dict[str, SinkHealth] = field(default_factory=dict)

    def sink(self, name: str) -> SinkHealth | None:
        return self.sinks.get(name)

    def to_dict(self) -> dict[str, Any]:
        """The JSON record (``/cell/status``'s ``health``): times in ms rounded to 1 us,
        NaN as null, sinks' figures without the ones they do not have."""

        def ms(x: float) -> float | None:
            return None if math.isnan(x) else round(x, 3)

        return {
            "frame_ms_p50": ms(self.frame_ms_p50),
            "frame_ms_p95": ms(self.frame_ms_p95),
            "frame_ms_p99": ms(self.frame_ms_p99),
            "latency_ms_p50": ms(self.latency_ms_p50),
            "latency_ms_p95": ms(self.latency_ms_p95),
            "latency_ms_p99": ms(self.latency_ms_p99),
            "samples": self.samples,
            "capture_queue_depth": self.capture_queue_depth,
            "capture_queue_size": self.capture_queue_size,
            "camera": self.camera.value,
            "camera_faults": self.camera_faults,
            "camera_fault": self.camera_fault.cause.value if self.camera_fault else None,
            "camera_fault_message": self.camera_fault.message if self.camera_fault else "",
            "camera_last_fault": (
                self.camera_last_fault.cause.value if self.camera_last_fault else None
            ),
            "camera_reconnects": self.camera_reconnects,
            "logging_ok": self.logging_ok,
            "sinks": {
                k: {f: v for f, v in dataclasses.asdict(h).items() if v is not None}
                for k, h in sorted(self.sinks.items())
            },
        }


@dataclass(frozen=True)
class Status:
    """What the status line shows, once per status interval of a live run."""

    counter: int
    #: frames per second processed since the previous status
    fps: float
    #: share of valid pixels in the last frame, and of belt-region pixels higher than
    #: the occupied height (0..1)
    valid_share: float
    occupied_share: float
    #: objects the pipeline found in the last frame
    in_view: int
    drift: DriftReport
    #: the drift check found the belt away from where the calibration says
    moved: bool
    stats: Stats
    #: the loop's time per frame since the previous status (pipeline, tracker and the
    #: sinks' calls; not the wait for the camera): mean and largest, milliseconds
    frame_ms_mean: float = 0.0
    frame_ms_max: float = 0.0
    #: results are in doubt: a drift check confirmed that the camera moved, at this
    #: status or before (latched until a new calibration, while ``moved`` follows each
    #: check)
    in_doubt: bool = False
    #: percentiles, queues, camera, outputs (:class:`Health`)
    health: Health = field(default_factory=Health)
    #: seconds since the loop's last frame when no frame came for a status interval
    #: (the camera gives none: ``health.camera`` is ``no_frames``, ``fps`` 0; counter,
    #: shares, objects and drift are the last frame's, no drift check was made); 0: a
    #: status taken at a frame
    no_frames_s: float = 0.0


class RunCommands:
    """Requests to the running loop from another thread (the PLC's command block):
    thread-safe; the loop takes them before each frame."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._drift = False
        self._speed: tuple[float | None] | None = None

    def request_drift_check(self) -> None:
        """Check the belt against the calibration on the next frame (a status follows)."""
        with self._lock:
            self._drift = True

    def set_belt_speed(self, speed_m_s: float | None) -> None:
        """Use this belt speed from the next frame on (None: the measured one again)."""
        with self._lock:
            self._speed = (speed_m_s,)

    def take(self) -> tuple[bool, tuple[float | None] | None]:
        """(a drift check was asked for, the belt speed to set as a 1-tuple or None
        when unchanged); both requests are cleared."""
        with self._lock:
            out = (self._drift, self._speed)
            self._drift, self._speed = False, None
        return out


@dataclass(frozen=True)
class RunContext:
    """What a sink learns when it is opened."""

    #: the source's URI or name
    source: str
    #: class names by id of the model, if results carry classes
    classes: dict[int, str] | None = None
    #: requests a sink may pass to the loop (a live run's PLC)
    commands: RunCommands | None = None
    #: the calibration the loop runs with, and the model's metadata (model.json)
    calibration: BeltCalibration | None = None
    model_meta: dict[str, Any] | None = None
    #: the model's arrays (model.npz) and the frames its class averages over: with the
    #: metadata, what a replay needs to classify as the run did
    model_arrays: bytes | None = None
    average_frames: int | None = None
