"""The one frame loop: source -> pipeline -> tracker -> classify stage -> sinks.

Used by ``tofcell run`` (a live camera, or any camera URI), ``tofcell replay``,
``tofcell train``/``evaluate``, the benchmarks and the tests. A source is an open
:class:`~tofcell.hw.camera.Camera` (its timeouts and bad frames are counted, the loop
goes on) or any iterable of frames. Per frame: the calibration is checked against
the frame's intrinsics (:func:`check_calibration`), the pipeline finds the objects,
the tracker finalises tracks, the classify stage gives each finalised track its
class once (:class:`~tofcell.app.classify.ClassifyStage`; the pipeline computes shape
features only because that stage asks for them), and every sink gets the result.

The runner owns the stats (:class:`~tofcell.app.records.Stats`) and the reason enum
(:class:`~tofcell.app.reasons.Reason`). It checks whether the belt still lies where
the calibration says (:func:`~tofcell.calib.calibration.check_drift`): in a live run
at every status line, offline every ``drift_every_frames`` frames; a belt away from
it logs a WARNING (when that starts and when it ends) and is counted in each check.

Results in doubt (docs/pipeline.md): once a drift check confirms that the camera
moved (``drift_confirm_checks`` checks in a row beyond the limits), every result of
the run carries ``camera_moved`` (latched: a moved camera does not come back by
itself; only a new calibration, which is a new runner, clears it), and
``runner.results_in_doubt`` decides whether the PLC still gets it. A result
finalised while that is open (no check made yet, or a check beyond the limits not
yet confirmed) waits for the next check, so that one seen after the first check
beyond the limits is flagged too when the next one confirms it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Annotated, Literal, TypeVar

import numpy as np

from tofcell.app.capture import Capture
from tofcell.app.classify import ClassifyStage
from tofcell.app.records import (
    CameraState,
    FrameReport,
    Health,
    Reason,
    Result,
    ResultIds,
    RunCommands,
    RunContext,
    Stats,
    Status,
)
from tofcell.app.sdnotify import Notifier
from tofcell.app.sinks.base import Sink, SinkError
from tofcell.app.tracking import Tracker, TrackerConfig, TrackResult
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import (
    BeltCalibration,
    BeltSample,
    BeltSampler,
    DriftParams,
    DriftReport,
    check_drift,
)
from tofcell.calib.errors import CalibrationError
from tofcell.hw.camera import DEFAULT_TIMEOUT_S, Camera
from tofcell.hw.errors import (
    CameraError,
    ConfigError,
    EndOfStream,
    FrameError,
    FrameTimeout,
    RecordingError,
)
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.settings import Checked, Ge, Gt

__all__ = [
    "Reason",
    "Result",
    "Runner",
    "RunnerConfig",
    "Stats",
    "Status",
    "check_calibration",
]

log = logging.getLogger("tofcell.runner")
_T = TypeVar("_T")

#: bad frames logged one by one before only every 100th is
LOG_FIRST_BAD_FRAMES = 10

#: per-frame times the health's percentiles are taken from (the interval's last ones)
HEALTH_RING = 4096


@dataclass(frozen=True)
class RunnerConfig(Checked):
    """Settings of the frame loop."""

    #: seconds between status lines (INFO) and drift checks in a live run (0: every frame)
    status_every_s: Annotated[float, Ge(0.0)] = 1.0
    #: frames between drift checks when the run is not live (a replay): counted in
    #: frames, so a replay checks the same frames every time (0: no checks)
    drift_every_frames: Annotated[int, Ge(0)] = 150
    #: when has the camera moved (checked at the status interval, or every
    #: drift_every_frames frames)
    drift: DriftParams = field(default_factory=DriftParams)
    #: the camera has moved only when this many drift checks in a row say so (a moved
    #: camera stays moved; objects that make one frame's free belt read tilted, through
    #: multipath beside them, pass)
    drift_confirm_checks: Annotated[int, Ge(1)] = 2
    #: what the PLC gets of a result in doubt (a drift check confirmed that the camera
    #: moved; every result until a new calibration, docs/pipeline.md): "withhold":
    #: nothing (the result takes no result id, so the PLC's ids have no gap; counted in
    #: the status block's results_withheld; still logged and in --results, flagged
    #: camera_moved and withheld); "publish": the result, its flags word's CAMERA_MOVED
    #: bit set (for a PLC program that checks it)
    results_in_doubt: Literal["withhold", "publish"] = "withhold"
    #: a belt-region pixel this high above the belt counts as occupied (status line)
    occupied_height_m: Annotated[float, Gt(0.0)] = 0.010
    #: timeout of one grab from a camera source
    grab_timeout_s: Annotated[float, Gt(0.0)] = DEFAULT_TIMEOUT_S
    #: queue capacity of the JSON-lines sink (results)
    jsonl_queue_size: Annotated[int, Ge(1)] = 1024
    #: at the end of a live run a sink may take this long to write out its queue; then
    #: what is left is dropped (counted) and a sink stuck in a call is abandoned
    sink_close_timeout_s: Annotated[float, Ge(0.0)] = 5.0


def check_calibration(
    cal: BeltCalibration, intrinsics: Intrinsics, source: str, counter: int | None = None
) -> None:
    """CalibrationError unless ``cal`` was made for a camera with ``intrinsics``: the
    one check of a calibration against a camera, by run and replay alike."""
    c = cal.camera
    at = "" if counter is None else f" (frame {counter})"
    if (c.width, c.height) != (intrinsics.width, intrinsics.height):
        raise CalibrationError(
            f"{source}: the calibration is for {c.width}x{c.height}, the camera gives "
            f"{intrinsics.width}x{intrinsics.height}{at}: calibrate this camera"
        )
    if intrinsics != c:
        raise CalibrationError(
            f"{source}: the camera's intrinsics (fx {intrinsics.fx:g}, fy {intrinsics.fy:g}, "
            f"cx {intrinsics.cx:g}, cy {intrinsics.cy:g}, distortion {intrinsics.distortion}) "
            f"differ from the calibration's (fx {c.fx:g}, fy {c.fy:g}, cx {c.cx:g}, "
            f"cy {c.cy:g}, distortion {c.distortion}){at}: recalibrate"
        )


@dataclass(frozen=True)
class Resume:
    """A replay of a run's log numbers as the run did and restarts where it must:
    ``ids``, by a frame's device time (ns), the run's next track id and next result id
    before that frame (``/cell/objects``); ``restarts``, in time order, the device
    times (ns) from which the replay begins mid-run or goes on after a gap: the
    tracker restarts at the first frame at or after each, with the finished tracks'
    speeds the run's tracker had there (:meth:`Tracker.restart`)."""

    ids: Mapping[int, tuple[int, int]] = field(default_factory=dict)
    restarts: Sequence[tuple[int, tuple[float, ...]]] = ()
    #: by device time (ns), the finished tracks' speeds the run's tracker had before
    #: that frame, where the log recorded them (where they changed, first in a file):
    #: the belt speed is the run's even where a replay's partial track gave another
    speeds: Mapping[int, tuple[float, ...]] = field(default_factory=dict)


class _End:
    """The source has no more frames."""


_END = _End()


class _Idle:
    """The capture queue had nothing within the grab timeout (not a camera's answer)."""


_IDLE = _Idle()


class Runner:
    """The frame loop for one calibration (one run: create a new runner for the next).

    ``live``: status lines (to the sinks) and drift checks every ``status_every_s``
    seconds; otherwise (replay, benchmarks) no status and drift checks every
    ``drift_every_frames`` frames. ``result_ids``: where each result's id comes from
    (the PLC interface's, which outlives the run; None: 1, 2, ... for this run).
    ``belt_speed_overrides_m_s``: the belt speed override in force at the frames with
    these device times (ns; None: the measured speed), as if the PLC had set it: a
    replay of a log uses what the run used. :meth:`check_drift_at`: where a replay
    checks the drift. ``notifier``: systemd's (:mod:`tofcell.app.sdnotify`): each turn of
    the loop, a frame or a grab that timed out, is progress for the watchdog; a timeout
    is the status "camera lost".
    """

    def __init__(
        self,
        cal: BeltCalibration,
        *,
        classify: ClassifyStage | None = None,
        sinks: Sequence[Sink] = (),
        config: RunnerConfig | None = None,
        pipeline_config: PipelineConfig | None = None,
        tracker_config: TrackerConfig | None = None,
        live: bool = False,
        result_ids: ResultIds | None = None,
        belt_speed_overrides_m_s: Mapping[int, float | None] | None = None,
        notifier: Notifier | None = None,
        resume: Resume | None = None,
    ) -> None:
        names = [s.name for s in sinks]
        if len(set(names)) != len(names):
            raise ConfigError(f"sinks need distinct names, got {names}")
        self.cal = cal
        self.config = config or RunnerConfig()
        self.classify = classify or ClassifyStage()
        self.sinks = list(sinks)
        self.live = live
        self.notifier = notifier or Notifier({})
        self.result_ids = result_ids or ResultIds()
        self._overrides_m_s = dict(belt_speed_overrides_m_s or {})
        self._resume = resume
        self._restart_i = 0
        self._check_at: frozenset[int] | None = None
        self.pipeline = Pipeline(cal, pipeline_config, self.classify.features)
        self.tracker = Tracker(tracker_config)
        self.stats = Stats()
        #: a plain flag (set from a signal handler: no lock may be taken there)
        self._stopping = False
        #: requests from sinks (the PLC): a drift check, the belt speed
        self.commands = RunCommands()
        self._frame_sinks = [s for s in self.sinks if s.wants_frames]
        self._errors = {s.name: 0 for s in self.sinks}
        self._sampler: BeltSampler | None = None
        self._fits: Intrinsics | None = None
        self._last_counter: int | None = None
        self._bad_since_last = 0
        self._overrun_since_last = 0
        self._moved = False
        self._beyond = 0  # drift checks in a row beyond the limits
        #: results are in doubt (latched): a drift check confirmed that the camera
        #: moved; only a new calibration (a new runner) clears it
        self._in_doubt = False
        #: a drift check has been made in this run
        self._checked = False
        #: tracks finalised while it is open whether the camera moved: they wait for
        #: the next drift check (:meth:`_undecided`)
        self._held: list[TrackResult] = []
        self._faults_base = 0
        self._feature_faults_base = 0
        #: the health's rings (s): the loop's time per frame and the latency from the
        #: frame's arrival to its hand-over to the sinks; one store each per frame
        self._ring_frame_s = np.zeros(HEALTH_RING)
        self._ring_latency_s = np.zeros(HEALTH_RING)
        self._ring_n = 0
        #: when the frame in hand arrived (a capture queue's stamp; None: at its grab)
        self._arrived_s: float | None = None
        self._capture: Capture | None = None
        #: the camera the loop reads (its faults go into the health), if it reads one
        self._camera: Camera | None = None
        #: the last status taken at a frame (a status without frame repeats its figures)
        self._last_status: Status | None = None
        #: the other outputs' drops and errors at the previous status (logging_ok)
        self._outputs_before: dict[str, int] = {}

    def check_drift_at(self, counters: Collection[int]) -> None:
        """Not live: check the drift at the frames with these counters instead of every
        ``drift_every_frames`` frames (none given: that again). A replay of a log checks
        where the run did (its status records), so that its results carry the run's
        doubt."""
        self._check_at = frozenset(counters) if counters else None

    def stop(self) -> None:
        """Ask the loop to stop after the frame in hand (safe from a signal handler or
        another thread)."""
        self._stopping = True

    # -- the loop ----------------------------------------------------------------
    def run(
        self,
        source: Camera | Capture | Iterable[Frame],
        duration_s: float = 0.0,
        on_started: Callable[[], None] | None = None,
    ) -> Stats:
        """Run until the source ends, ``duration_s`` has passed (0: no limit) or
        :meth:`stop`; the stats. Sinks are opened first and closed last; they see
        :meth:`Sink.end` only if the loop ended without error. A :class:`Capture`
        (the camera read in its own thread) is taken from as a camera is grabbed from;
        the frames its queue dropped count as ``Reason.OVERRUN``. ``on_started``: called
        once the sinks are open and the kernels ready, just before the loop takes its
        first frame (the main job starts its capture thread there and reports ready)."""
        name = source.uri if isinstance(source, Camera | Capture) else type(source).__name__
        clf = self.classify.classifier
        context = RunContext(
            name,
            self.classify.class_names(),
            self.commands,
            calibration=self.cal,
            model_meta=clf.model.meta if clf is not None else None,
            model_arrays=clf.model.arrays if clf is not None else None,
            average_frames=clf.average_frames if clf is not None else None,
        )
        opened: list[Sink] = []
        ok = False
        try:
            for s in self.sinks:
                s.open(context)
                opened.append(s)
            self._warm_up()
            if on_started is not None:
                on_started()
            try:
                self._loop(source, name, duration_s)
            except (
                CameraError,
                RecordingError,
            ):  # a camera or a recording that failed: the objects in view were seen,
                # and their results are due as at the end of a stream
                self._finish_tracks()
                raise
            self._finish_tracks()
            self._update_sink_counters()
            for s in self.sinks:
                self._call(s, s.end, self.stats.snapshot())
            ok = True
        finally:
            if isinstance(source, Capture):
                source.stop()  # no grab while the sinks drain: they have the CPU
            self._close(opened, ok)
        # after the sinks closed: the summary counts what they dropped while draining
        log.info("stopped after %s", self.stats.summary())
        if self.stats.reasons:
            log.info("lost or unusable frames by reason: %s", self.stats.reasons_line())
        return self.stats

    def _finish_tracks(self) -> None:
        """The end of the loop: the tracks in view finalised and every result held for
        a drift check released (no check left to decide them: as the last check had
        it). The capture thread is stopped by :meth:`run`, before the sinks close."""
        self._emit(self.tracker.flush())
        self._release()

    def _warm_up(self) -> None:
        log.info(
            "preparing the pipeline's kernels (numba compiles them on the first run after "
            "an install: that may take about 20 s)"
        )
        t0 = time.monotonic()
        self.pipeline.warm_up()
        self._faults_base = self.pipeline.measure_errors
        self._feature_faults_base = self.pipeline.feature_errors
        log.info("kernels ready in %.1f s", time.monotonic() - t0)

    def _loop(
        self, source: Camera | Capture | Iterable[Frame], name: str, duration_s: float
    ) -> None:
        cfg = self.config
        cam = source if isinstance(source, Camera | Capture) else None
        frames = None if isinstance(source, Camera | Capture) else iter(source)
        self._capture = source if isinstance(source, Capture) else None
        self._camera = source.camera if isinstance(source, Capture) else None
        if isinstance(source, Camera):
            self._camera = source
        ring_frame, ring_latency = self._ring_frame_s, self._ring_latency_s
        t_start = time.monotonic()
        t_status, n_status = t_start, 0
        busy_s, busy_max_s = 0.0, 0.0  # the loop's own time per frame, this interval
        idle_since: float | None = None
        t_frame_s = t_start  # when the loop last took a frame
        while not self._stopping:
            if duration_s and time.monotonic() - t_start >= duration_s:
                break
            self._arrived_s = None
            got = next(frames, _END) if frames is not None else self._next(cam)
            t_arrived = self._arrived_s if self._arrived_s is not None else time.monotonic()
            if got is not _END and not isinstance(got, Frame):
                # no frame this turn (the capture queue empty, a timeout, a bad frame):
                # the sinks hear it at the status interval (the status page and
                # /cell/status do not go stale)
                now = time.monotonic()
                if self.live and now - t_status >= cfg.status_every_s:
                    self._status_without_frame(now - t_frame_s)
                    t_status, n_status = now, 0
            if got is _IDLE:
                # the capture queue gave nothing: its thread is stuck in a grab that
                # never returns (a camera's timeout would have come through the queue):
                # no turn of the loop, so the watchdog is not fed
                now = time.monotonic()
                idle_since = now if idle_since is None else idle_since
                waited_s = now - idle_since + cfg.grab_timeout_s
                self.notifier.status(f"no frame from the capture thread for {waited_s:.0f} s")
                continue
            idle_since = None
            self.notifier.progress()  # the watchdog: only this thread's turns feed it
            if got is _END:
                break
            if not isinstance(got, Frame):
                continue  # a timeout or a bad frame: counted, the loop goes on
            t_frame_s = time.monotonic()
            frame = got
            if frame.intrinsics is not self._fits:
                check_calibration(self.cal, frame.intrinsics, name, frame.counter)
                self._fits = frame.intrinsics
            restarting = self._resume is not None and self._restart_due(frame.device_ns)
            if restarting and self._last_counter is not None:
                # a gap in a replayed run (its missing file's frames): said as a gap, not
                # counted as frames the camera dropped
                self._last_counter = frame.counter - 1
                self._bad_since_last = 0
            self._count_gap(frame.counter, cam)
            t_frame = time.perf_counter()
            check_now, speed = self.commands.take()
            if frame.device_ns in self._overrides_m_s:  # a replay: as the run had it
                v = self._overrides_m_s[frame.device_ns]
                speed = None if v == self.tracker.speed_override_m_s else (v,)
            if speed is not None:
                self.tracker.speed_override_m_s = speed[0]
                log.info(
                    "belt speed: %s",
                    "measured" if speed[0] is None else f"{speed[0] * 1000:.0f} mm/s from the PLC",
                )
            if self._resume is not None:
                self._resume_at(frame.device_ns)
            next_ids = (
                self.tracker.next_track_id,
                self.result_ids.peek(),
                self.tracker.track_speeds_m_s,
            )
            found = self.pipeline.process(frame)
            reason = found.reason
            if reason is not None:
                self.stats.count(reason)
            self.stats.frames += 1
            n_status += 1
            self.stats.measurement_faults = self.pipeline.measure_errors - self._faults_base
            self.stats.feature_faults = self.pipeline.feature_errors - self._feature_faults_base
            self._emit(self.tracker.update(frame.device_ns, found.objects))
            if self._frame_sinks:
                report = FrameReport(
                    frame,
                    found,
                    reason,
                    tuple(self.tracker.in_view()),
                    self.tracker.speed_m_s,
                    self.tracker.speed_override_m_s,
                    self._in_doubt,
                    *next_ids,
                )
                for s in self._frame_sinks:
                    self._call(s, s.frame, report)
            dt = time.perf_counter() - t_frame
            busy_s, busy_max_s = busy_s + dt, max(busy_max_s, dt)
            i = self._ring_n % HEALTH_RING
            ring_frame[i] = dt
            ring_latency[i] = time.monotonic() - t_arrived
            self._ring_n += 1
            if self.live:
                now = time.monotonic()
                if check_now or now - t_status >= cfg.status_every_s:
                    fps = n_status / max(now - t_status, 1e-9)
                    ms = (1000 * busy_s / max(n_status, 1), 1000 * busy_max_s)
                    t0 = time.perf_counter()
                    self._status(frame, fps, len(found.objects), ms, n_status)
                    t_status, n_status = now, 0
                    # the status line's own time: in the next interval's figures (it
                    # held this frame's successor)
                    busy_s = busy_max_s = time.perf_counter() - t0
            elif check_now or (
                frame.counter in self._check_at
                if self._check_at is not None
                else cfg.drift_every_frames
                and (self.stats.frames - 1) % cfg.drift_every_frames == 0
            ):
                self._check(frame)

    def _restart_due(self, device_ns: int) -> bool:
        """Does the replay's tracker restart at this frame (:class:`Resume`)?"""
        r = self._resume
        assert r is not None
        return self._restart_i < len(r.restarts) and r.restarts[self._restart_i][0] <= device_ns

    def _resume_at(self, device_ns: int) -> None:
        """A replay of a run's log (:class:`Resume`): restart the tracker where the
        replay begins mid-run or goes on after a gap, and take the run's id counters
        and the tracker's speeds at every frame the log has them for."""
        r = self._resume
        assert r is not None
        restart: tuple[float, ...] | None = None
        while self._restart_i < len(r.restarts) and r.restarts[self._restart_i][0] <= device_ns:
            restart = r.restarts[self._restart_i][1]
            self._restart_i += 1
        if restart is not None:
            self._emit(self.tracker.restart(restart))
        speeds = r.speeds.get(device_ns)
        if speeds is not None:
            self.tracker.track_speeds_m_s = speeds
        ids = r.ids.get(device_ns)
        if ids is not None:
            self.tracker.next_track_id = max(self.tracker.next_track_id, ids[0])
            self.result_ids.set_next(ids[1])

    def _next(self, cam: Camera | Capture | None) -> Frame | _End | _Idle | None:
        """The next frame of a camera or capture queue; None after a timeout or a bad
        frame (counted); :data:`_IDLE` when the capture queue had nothing."""
        assert cam is not None
        try:
            if isinstance(cam, Camera):
                return cam.grab(self.config.grab_timeout_s)
            taken = cam.take(self.config.grab_timeout_s)
            if taken is None:
                return _IDLE  # nothing (a camera's timeouts come through the queue)
            self._arrived_s = taken.arrived_s
            if taken.overrun:
                self.stats.count(Reason.OVERRUN, taken.overrun)
                self._overrun_since_last += taken.overrun
            if taken.timeouts:
                self.stats.count(Reason.TIMEOUT, taken.timeouts)
            if not isinstance(taken.item, Frame):
                raise taken.item
            return taken.item
        except EndOfStream:
            log.info("end of stream")
            return _END
        except FrameTimeout as e:
            self.stats.count(Reason.TIMEOUT)
            log.warning("%s", e)
            self.notifier.status(f"camera lost: {e}")
            return None
        except FrameError as e:
            self.stats.count(Reason.BAD_FRAME)
            self._bad_since_last += 1
            n = self.stats.bad_frames
            if n <= LOG_FIRST_BAD_FRAMES or n % 100 == 0:  # no log flood
                log.warning("bad frame skipped (%d so far): %s", n, e)
            return None

    def _count_gap(self, counter: int, cam: Camera | Capture | None = None) -> None:
        """Frames the camera never delivered: gaps in the counter not explained by the
        bad frames in between nor by the frames the capture queue dropped
        (``Reason.OVERRUN``). At the loop's first frame of a camera, the frames of its
        stream since the first (:attr:`Camera.first_counter`) that nothing took, neither
        the calibration at start (:attr:`Camera.delivered`; of a capture: what the
        camera had delivered before it started) nor the loop: they passed while the
        process was starting (``Reason.STARTING``)."""
        camera = cam.camera if isinstance(cam, Capture) else cam
        if self._last_counter is not None:
            gap = counter - self._last_counter - 1 - self._bad_since_last
            gap -= self._overrun_since_last
            if gap > 0:
                self.stats.count(Reason.DROPPED, gap)
        elif camera is not None and camera.first_counter is not None:
            # before this frame: the calibration's
            taken = cam.taken_before if isinstance(cam, Capture) else camera.delivered - 1
            missed = counter - camera.first_counter - taken - self._bad_since_last
            missed -= self._overrun_since_last
            if missed > 0:
                self.stats.count(Reason.STARTING, missed)
                log.info(
                    "frame %d is the loop's first: %d frames of the camera passed while "
                    "starting (counted as %s)",
                    counter,
                    missed,
                    Reason.STARTING.value,
                )
        self._last_counter = counter
        self._bad_since_last = 0
        self._overrun_since_last = 0

    def _emit(self, tracks: list[TrackResult]) -> None:
        tr = self.tracker
        self.stats.tracks_dropped, self.stats.tracks_joined = tr.dropped, tr.joined
        self.stats.split_frames, self.stats.merged_frames = tr.split_frames, tr.merged_frames
        if self._undecided():
            self._held += tracks
        else:
            self._publish(tracks)

    def _undecided(self) -> bool:
        """Is it open whether the camera moved? (No drift check made yet, or the last
        one beyond the limits and not yet confirmed; never once the doubt latched, nor
        when the loop makes no checks.)"""
        checks = self.live or self._check_at is not None or self.config.drift_every_frames
        if self._in_doubt or not checks:
            return False
        return not self._checked or self._beyond > 0

    def _release(self) -> None:
        """Publish the tracks that waited for a drift check."""
        held, self._held = self._held, []
        self._publish(held)

    def _publish(self, tracks: list[TrackResult]) -> None:
        """Classify, number and hand to every sink: in doubt once the doubt latched; a
        result in doubt withheld from the PLC takes no result id."""
        doubt = self._in_doubt
        withheld = doubt and self.config.results_in_doubt == "withhold"
        for t in tracks:
            # a replay's track cut by a gap takes no id (the run's went on); one cut
            # where the replay began takes the next, as the run's did when it ended
            rid = 0 if withheld or t.partial == "cut" else self.result_ids.take()
            r = replace(self.classify(t), result_id=rid, camera_moved=doubt, withheld=withheld)
            self.stats.results += 1
            self.stats.boxes += r.track.kind == "box"  # the kind follows the class
            self.stats.truncated += t.truncated
            self.stats.results_flagged += doubt
            self.stats.results_withheld += withheld
            for s in self.sinks:
                self._call(s, s.result, r)

    # -- status and drift ----------------------------------------------------------
    def _sample(self, frame: Frame) -> BeltSample:
        """The belt region's pixels the drift check and the status line look at."""
        if self._sampler is None:
            d = self.config.drift
            self._sampler = BeltSampler(self.cal, d.margin_px, d.stride_px)
        return self._sampler(frame.depth_m)

    def _check(self, frame: Frame, sample: BeltSample | None = None) -> tuple[DriftReport, bool]:
        """A drift check (:meth:`_drift`), then the doubt: latched once a check confirms
        the move; the tracks that waited for this check published (flagged if so)."""
        d, moved = self._drift(frame, sample)
        self._checked = True
        if moved and not self._in_doubt:
            self._in_doubt = True
            log.info(
                "frame %d: results are in doubt from now until the cell is calibrated "
                "again: flagged camera_moved%s",
                frame.counter,
                ", withheld from the PLC (runner.results_in_doubt)"
                if self.config.results_in_doubt == "withhold"
                else ", still published to the PLC (runner.results_in_doubt)",
            )
        if self._held and not self._undecided():
            self._release()
        return d, moved

    def _drift(self, frame: Frame, sample: BeltSample | None = None) -> tuple[DriftReport, bool]:
        cfg = self.config
        d = check_drift(frame, self.cal, cfg.drift, sample or self._sample(frame))
        self._beyond = self._beyond + 1 if d.moved(cfg.drift) else 0
        moved = self._beyond >= cfg.drift_confirm_checks
        self.stats.drift_checks += 1
        if moved:
            self.stats.camera_moved += 1
            if not self._moved:
                what = d.beyond(cfg.drift)
                if math.isnan(d.offset_mm):
                    what.append(
                        "no free belt within the drift check's reach of the calibrated surface"
                    )
                log.warning(
                    "frame %d: the belt is not where the calibration says (camera moved?): %s "
                    "[%s; %.0f%% of the belt region near the calibrated surface]: recalibrate",
                    frame.counter,
                    "; ".join(what),
                    d.describe(),
                    100 * d.belt_share,
                )
        elif self._moved:
            log.info(
                "frame %d: the belt is back where the calibration says (%s)",
                frame.counter,
                d.describe(),
            )
        self._moved = moved
        return d, moved

    def _health(self, n_frames: int) -> Health:
        """The health at a status: percentiles of the interval's last ``n_frames``
        per-frame times (at most :data:`HEALTH_RING`), the queues, the camera, the
        outputs."""
        k = min(n_frames, HEALTH_RING, self._ring_n)
        p_frame = p_latency = (math.nan,) * 3
        if k:
            idx = (self._ring_n - k + np.arange(k)) % HEALTH_RING
            q = (50, 95, 99)
            p_frame = tuple(1000 * np.percentile(self._ring_frame_s[idx], q))
            p_latency = tuple(1000 * np.percentile(self._ring_latency_s[idx], q))
        cap, camera = self._capture, self._camera
        sinks = {s.name: s.health() for s in self.sinks}
        st = self.stats
        totals = {
            name: st.sink_drops.get(name, 0) + st.sink_errors.get(name, 0)
            for name in sinks
            if name != "modbus"  # the PLC's own (LOGGING_OK: every other output)
        }
        ok = all(v == self._outputs_before.get(n, 0) for n, v in totals.items())
        self._outputs_before = totals
        return Health(
            frame_ms_p50=float(p_frame[0]),
            frame_ms_p95=float(p_frame[1]),
            frame_ms_p99=float(p_frame[2]),
            latency_ms_p50=float(p_latency[0]),
            latency_ms_p95=float(p_latency[1]),
            latency_ms_p99=float(p_latency[2]),
            samples=k,
            capture_queue_depth=cap.depth if cap is not None else 0,
            capture_queue_size=cap.size if cap is not None else 0,
            camera=CameraState.OPEN,
            camera_faults=st.timeouts + st.bad_frames,
            camera_fault=camera.fault if camera is not None else None,
            camera_last_fault=camera.last_fault if camera is not None else None,
            camera_reconnects=camera.reconnects if camera is not None else 0,
            logging_ok=ok,
            sinks=sinks,
        )

    def _status(
        self,
        frame: Frame,
        fps: float,
        in_view: int,
        frame_ms: tuple[float, float],
        n_frames: int = 0,
    ) -> None:
        sample = self._sample(frame)
        h = sample.h_m
        occupied = float(np.count_nonzero(h > self.config.occupied_height_m)) / max(1, h.size)
        drift, moved = self._check(frame, sample)
        self._update_sink_counters()
        status = Status(
            counter=frame.counter,
            fps=fps,
            valid_share=frame.valid_share,
            occupied_share=occupied,
            in_view=in_view,
            drift=drift,
            moved=moved,
            stats=self.stats.snapshot(),
            frame_ms_mean=frame_ms[0],
            frame_ms_max=frame_ms[1],
            in_doubt=self._in_doubt,
            health=self._health(n_frames),
        )
        self._last_status = status
        for s in self.sinks:
            self._call(s, s.status, status)

    def _status_without_frame(self, no_frames_s: float) -> None:
        """A status when no frame came for a status interval (a camera that times out,
        a capture thread stuck in a grab): the camera ``no_frames`` and 0 fps, the last
        frame's figures (no drift check: there is no frame to check)."""
        self._update_sink_counters()
        last = self._last_status
        health = replace(self._health(0), camera=CameraState.NO_FRAMES)
        status = Status(
            counter=last.counter if last is not None else -1,
            fps=0.0,
            valid_share=last.valid_share if last is not None else 0.0,
            occupied_share=last.occupied_share if last is not None else 0.0,
            in_view=last.in_view if last is not None else 0,
            drift=last.drift if last is not None else DriftReport(math.nan, math.nan, 0.0),
            moved=self._moved,
            stats=self.stats.snapshot(),
            in_doubt=self._in_doubt,
            health=health,
            no_frames_s=max(no_frames_s, 1e-3),
        )
        for s in self.sinks:
            self._call(s, s.status, status)

    # -- sinks ---------------------------------------------------------------------
    def _call(self, sink: Sink, method: Callable[[_T], None], arg: _T) -> None:
        try:
            method(arg)
        except Exception as e:  # noqa: BLE001 - a sink's fault must not stop the loop
            n = self._errors[sink.name] = self._errors[sink.name] + 1
            if n <= LOG_FIRST_BAD_FRAMES or n % 100 == 0:
                log.warning("sink %s failed (%d errors so far): %s", sink.name, n, e)

    def _update_sink_counters(self) -> None:
        for s in self.sinks:
            self.stats.sink_drops[s.name] = s.dropped
            self.stats.sink_errors[s.name] = s.errors + self._errors[s.name]

    def _close(self, opened: list[Sink], ok: bool) -> None:
        """Close every opened sink; re-raise the first SinkError of a run that
        otherwise succeeded (its output is not complete)."""
        first: SinkError | None = None
        for s in opened:
            try:
                s.close()
            except SinkError as e:
                log.error("sink %s: %s", s.name, e)
                first = first or e
            except Exception:
                self._errors[s.name] += 1
                log.exception("sink %s: close failed", s.name)
        self._update_sink_counters()
        if first is not None and ok:
            raise first
