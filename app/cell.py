"""The main job: open the camera, calibrate (or load a calibration), run the loop.

This is what the systemd service runs. It logs through :mod:`logging` (no prints);
the loop itself (:class:`~tofcell.app.runner.Runner`) survives bad frames, timeouts
and a camera that drops out: each is counted and logged, and the loop goes on until
the duration ends, the stream ends, or SIGTERM/SIGINT asks it to stop.

Start-up, in this order (each step reported to ``RunConfig.on_progress``): the
configuration, calibration file and model come loaded (the CLI); the numba kernels
are compiled or loaded from their cache ("warm-up"; with the calibration file, or
without one with :func:`warm_up_calibration`); the PLC interface starts (heartbeat,
CALIBRATED clear); the camera opens ("camera"; a live camera that is absent is
retried with back-off, "camera-absent"); without a calibration file the belt is
calibrated from the camera's next frames ("calibrating": frames grabbed now, none
from before; objects on the belt: "waiting-empty-belt", and again after
``calibration.retry_s``); the capture thread starts and ``RunConfig.on_ready`` is
called as the loop is about to take its first frame ("ready": where the daemon
sends ``READY=1``).

Threads: the capture thread reads the camera into a bounded queue
(:class:`~tofcell.app.capture.Capture`: newest frame wins for a live camera, drops
counted as ``Reason.OVERRUN``); the processing loop runs in the calling thread
(the main thread: signals are handled there); each sink with I/O has its own queue
and thread; the Modbus server its event loop.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

from tofcell.app.capture import Capture
from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig
from tofcell.app.records import CameraState, Stats
from tofcell.app.runner import Runner
from tofcell.app.sdnotify import Notifier, NotifySink
from tofcell.app.sinks.base import Overflow, Sink
from tofcell.app.sinks.console import ConsoleSink
from tofcell.app.sinks.jsonl import jsonl_sink
from tofcell.app.sinks.liveview import LiveViewSink
from tofcell.app.sinks.mcaplog import LogSink
from tofcell.app.sinks.modbus.client import PlcClient
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.registers import WordOrder
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.app.sinks.modbus.sink import ModbusSink
from tofcell.app.sinks.statuspage import StatusPageSink
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.calib.errors import BeltNotEmpty
from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import (
    CameraError,
    ConfigError,
    EndOfStream,
    FrameError,
    FrameTimeout,
    RecordingError,
)
from tofcell.hw.faults import CameraFault, FaultCause
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario, scaled
from tofcell.models.features import FeatureParams

log = logging.getLogger("tofcell.cell")


@dataclass(frozen=True)
class RunConfig:
    """One run of the main job: the cell's configuration tree and what is not in it."""

    #: every setting (camera, calibration, pipeline, tracker, classifier, loop); the
    #: CLI applies its options and environment variables to it first
    cell: CellConfig = field(default_factory=CellConfig)
    #: the calibration to use; None: calibrate from the first ``cell.calibration.frames``
    #: frames (empty belt)
    calibration: BeltCalibration | None = None
    #: seconds to run (0: until stopped or the stream ends)
    duration_s: float = 0.0
    #: tool classifier (None: results without class)
    classifier: TrackClassifier | None = None
    #: JSON-lines results file (None: results only logged)
    results_path: Path | None = None
    #: shape features to compute without a classifier (teaching at the cell: the
    #: results carry them; None: the classifier's, or none without one)
    features: FeatureParams | None = None
    #: called with the runner once it is made, before its loop (teaching at the cell
    #: stops it when it has its examples; None: nothing)
    on_runner: Callable[[Runner], None] | None = field(default=None, compare=False)
    #: called at each step of the start-up with the step's name and a line for the
    #: operator (the daemon's ``STATUS=``): "warm-up", "plc", "camera", "camera-absent",
    #: "calibrating", "waiting-empty-belt", "ready"; from the thread that called
    #: :func:`run`, and it must return quickly (None: nothing)
    on_progress: Callable[[str, str], None] | None = field(default=None, compare=False)
    #: called once, when the loop takes its first frame: the cell is ready (the
    #: daemon's ``READY=1``; None: nothing)
    on_ready: Callable[[], None] | None = field(default=None, compare=False)


def calibrate_from_camera(
    cam: Camera, section: CalibrationSection, stopped: Callable[[], bool] = lambda: False
) -> BeltCalibration | None:
    """Calibrate from the camera's next ``section.frames`` frames (an empty belt); None
    if ``stopped()`` says so before a grab (a slow camera's twenty frames are not
    waited for by a cell asked to stop)."""
    frames: list[Frame] = []
    while len(frames) < section.frames:
        if stopped():
            return None
        try:
            frames.append(cam.grab(section.grab_timeout_s))
        except EndOfStream:
            raise ConfigError(
                f"{cam.uri}: asked for {section.frames} frames to calibrate from, the "
                f"stream has only {len(frames)}"
            ) from None
    return calibrate(frames, params=section.fit, source={"camera": cam.uri})


#: start-up steps that are faults (logged as warnings; the start goes on trying)
_FAULTS = frozenset({"camera-absent", "waiting-empty-belt"})
#: seconds each such step asks systemd to wait longer for READY=1 (at least twice the
#: longest retry interval, camera.retry_max_s)
_FAULT_EXTEND_S = 60.0


class _Start:
    """The start-up's progress and its stop: set by the first SIGTERM/SIGINT (or
    :meth:`stop`), which also stops the runner once there is one.

    The stop is a plain flag and a byte written to a pipe that :meth:`wait` selects
    on: a signal handler runs in the main thread between two bytecodes, perhaps while
    that thread holds a lock (a :class:`threading.Event`'s is not re-entrant: setting
    one from a handler that interrupted its own ``wait`` deadlocks), so
    :meth:`on_signal` takes none."""

    def __init__(self, config: RunConfig, notifier: Notifier) -> None:
        self.config = config
        self.notifier = notifier
        self._stopped = False
        #: the run's duration bounds the start's waits for a fault to pass (the camera
        #: absent, objects on the belt): monotonic s; inf: no duration. A start that
        #: makes progress (a cold compile, a slow calibration) is never cut.
        self._deadline = time.monotonic() + config.duration_s if config.duration_s else math.inf
        self._expired = False
        #: the last start-up step's line (what the start was doing when it ended)
        self.last_line = ""
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self.runner: Runner | None = None
        #: the PLC interface, told the camera's state at start (the health block)
        self.link: ModbusServer | PlcClient | None = None

    @property
    def stopped(self) -> bool:
        """A stop was asked for (a signal, or :meth:`stop`), or the run's duration
        ended while the start waited for a fault to pass (:meth:`wait`)."""
        return self._stopped or self._expired

    def ended(self) -> Stats:
        """The stats of a start that ended before its loop: stopped by a signal
        (:class:`StoppedAtStart`) or by the end of the run's duration
        (:class:`EndedAtStart`, naming the step it was in)."""
        if self._stopped:
            return StoppedAtStart()
        log.warning(
            "the run's duration (%g s) ended during the start: %s",
            self.config.duration_s,
            self.last_line,
        )
        return EndedAtStart(during=self.last_line)

    def camera(
        self, state: CameraState, failed_opens: int, fault: CameraFault | None = None
    ) -> None:
        """Tell the PLC interface what the start-up knows of the camera (and why it
        did not open, where its backend knows)."""
        if isinstance(self.link, ModbusServer):
            self.link.camera_state(state, failed_opens, fault)

    def progress(self, step: str, line: str, detail: str = "") -> None:
        """Log ``line`` and ``detail`` (a fault, the camera absent or objects on the belt
        at the calibration: WARNING) and hand ``line`` to ``on_progress``."""
        self.last_line = line
        level = logging.WARNING if step in _FAULTS else logging.INFO
        log.log(level, "%s%s", line, f" [{detail}]" if detail else "")
        self.notifier.status(line)  # systemd's STATUS= (a no-op outside systemd)
        if step in _FAULTS:  # waiting for the camera or an empty belt: a start that
            # goes on, not one that hangs (systemd's TimeoutStartSec= counts from here)
            self.notifier.extend_timeout(
                max(_FAULT_EXTEND_S, 2 * self.config.cell.camera.retry_max_s)
            )
        if self.config.on_progress is not None:
            self.config.on_progress(step, line)

    def on_signal(self) -> None:
        """The stop, from a signal handler: no lock taken (the runner's stop is a plain
        flag too; the notifier's lock is re-entrant)."""
        self._stopped = True
        with contextlib.suppress(OSError):  # full (stopped already) or closed: woken
            os.write(self._wake_w, b"\0")
        runner = self.runner
        if runner is not None:
            runner.stop()
        self.notifier.stopping()

    def stop(self) -> None:
        self.on_signal()

    def wait(self, seconds: float) -> bool:
        """Wait ``seconds`` before trying again after a fault, unless stopped first or
        the run's duration ends first; True if so."""
        left_s = self._deadline - time.monotonic()
        if not self._stopped and min(seconds, left_s) > 0:
            select.select([self._wake_r], [], [], min(seconds, left_s))
        if not self._stopped and time.monotonic() >= self._deadline:
            self._expired = True
        return self.stopped

    def close(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)


def camera_not_open(fault: CameraFault | None) -> str:
    """The head of the start-up's line for a camera that did not open: "camera
    absent", or the cause its backend gave where it is another (no permission, busy,
    no USB bus...)."""
    if fault is None or fault.cause is FaultCause.ABSENT:
        return "camera absent"
    return f"camera not opened ({fault.cause.value.replace('_', ' ')})"


def open_with_retry(uri: str, section: CameraSection, start: _Start) -> Camera | None:
    """The camera of ``uri``, open. A live camera (:attr:`Camera.paced`) that does not
    open is a fault: logged, reported ("camera-absent") and tried again after
    ``retry_s``, doubling to ``retry_max_s``, until it opens or the start is stopped
    (None). A source read as fast as possible (a recording, the simulator not in real
    time) is an input: its error ends the run."""
    cam = open_camera(uri)  # a bad URI is a configuration error, never retried
    cam.stream_until_stopped()  # the simulated cell runs until stopped
    wait_s, tries = section.retry_s, 0
    while True:
        if start.stopped:
            return None
        try:
            cam.open()
            if tries:
                log.info("camera %s open after %d failed tries", uri, tries)
            start.camera(CameraState.OPEN, tries)
            return cam
        except (CameraError, RecordingError) as e:
            if not cam.paced:
                raise
            tries += 1
            start.camera(CameraState.ABSENT, tries, cam.fault)
            start.progress(
                "camera-absent",
                f"{camera_not_open(cam.fault)}: {e} (try {tries}; next in {wait_s:.1f} s)",
            )
        if start.wait(wait_s):
            return None
        wait_s = min(2 * wait_s, section.retry_max_s)


class StoppedAtStart(Stats):
    """The (empty) stats of a run stopped by SIGTERM/SIGINT before its loop began:
    nothing was processed, and that is no fault (``tofcell run`` exits 0)."""


class EndedAtStart(Stats):
    """The (empty) stats of a run whose duration ended before its loop began (a
    camera that never opened, a belt never empty): nothing processed, a fault
    (``tofcell run`` exits 1). ``during``: the start-up step's line it ended in."""

    def __init__(self, during: str) -> None:
        super().__init__()
        self.during = during


def calibrate_when_empty(
    cam: Camera, section: CalibrationSection, start: _Start
) -> BeltCalibration | None:
    """Calibrate from the camera's next ``section.frames`` frames; while they show
    objects on the belt (:class:`BeltNotEmpty`), report "waiting-empty-belt", wait
    ``section.retry_s`` and calibrate again from new frames; a grab that timed out or a
    bad frame (a camera's passing fault) is reported ("camera-absent") and tried again
    the same way. None if stopped first.
    Any other refusal is raised (a camera that cannot see a belt does not get one by
    waiting)."""
    tries = 0
    while True:
        tries += 1
        start.progress(
            "calibrating",
            f"calibrating from the next {section.frames} frames (keep the belt empty)"
            + (f": try {tries}" if tries > 1 else ""),
        )
        try:
            return calibrate_from_camera(cam, section, lambda: start.stopped)
        except (FrameTimeout, FrameError) as e:  # a camera's passing fault: try again
            start.progress(
                "camera-absent",
                f"no frames to calibrate from (try {tries}): {e}; trying again",
            )
        except BeltNotEmpty as e:
            why = str(e).split(" (")[0]  # "objects on the belt: N of M frames ... above"
            start.progress(
                "waiting-empty-belt",
                f"waiting for an empty belt to calibrate (try {tries}): {why}",
                str(e),
            )
        # a source that waits for its reader shows new frames without waiting
        if start.wait(section.retry_s if cam.paced else 0.0):
            return None


def log_calibration(cal: BeltCalibration) -> None:
    q = cal.quality
    n = cal.plane.normal
    log.info(
        "calibration: normal_cam=(%+.4f, %+.4f, %+.4f) distance=%.4f m tilt=%.2f deg "
        "belt width=%.1f mm plane rms=%.2f mm surface rms=%.2f mm inliers=%.1f%%",
        n[0],
        n[1],
        n[2],
        cal.plane.offset,
        q["tilt_deg"],
        cal.belt_width_m * 1000,
        q["plane_rms_mm"],
        q["surface_rms_mm"],
        100 * q["inlier_share"],
    )


def open_plc_link(section: ModbusSection) -> ModbusServer | PlcClient | None:
    """The PLC interface of ``section``, started (None when ``mode`` is "off")."""
    link: ModbusServer | PlcClient
    if section.mode == "off":
        return None
    if section.mode == "server":
        link = ModbusServer(section)
    else:
        link = PlcClient(
            section.client,
            section.queue_depth,
            WordOrder(section.word_order),
            section.drain_timeout_s,
        )
    link.start()
    return link


def run(
    config: RunConfig,
    sinks: Sequence[Sink] = (),
    plc_link: ModbusServer | PlcClient | None = None,
    notifier: Notifier | None = None,
) -> Stats:
    """Run the cell until the duration ends, the stream ends or a signal stops it.
    Results go to the log, to ``config.results_path``, to the PLC (``cell.modbus``) and
    to ``sinks``. Start-up in the order of the module's docstring: the kernels first
    (with a calibration file), then the PLC interface (the PLC sees the heartbeat while
    the cell opens the camera and calibrates; it stops last), the camera, the
    calibration. The first SIGTERM/SIGINT stops the start-up or the loop after the
    frame in hand and lets the sinks finish; a second one acts as if tofcell had no
    handler (SIGINT: KeyboardInterrupt). ``plc_link``: a started PLC interface to use
    instead of the configuration's (it outlives the run: the caller stops it). A run
    stopped before the loop began returns empty stats. ``notifier``: systemd's
    notifications (default: from the environment, a no-op outside systemd): STATUS at
    each start-up step, READY=1 at the first processed frame, the loop's watchdog,
    STOPPING=1 at a signal."""
    notifier = notifier or Notifier()
    start = _Start(config, notifier)
    signals = (signal.SIGTERM, signal.SIGINT)
    old = {s: signal.getsignal(s) for s in signals}

    def stop(signum: int, frame: FrameType | None) -> None:
        start.on_signal()
        for s, h in old.items():  # a second signal is not caught again
            signal.signal(s, h)

    for s in signals:
        signal.signal(s, stop)
    try:
        _warm_up(config, config.calibration or warm_up_calibration(), start)
        if start.stopped:  # each step of the start-up begins only if not stopped
            return start.ended()
        if plc_link is not None:
            return _run(config, sinks, plc_link, start)
        if config.cell.modbus.mode == "off":
            start.progress("plc", "no PLC interface (modbus.mode off)")
        else:
            start.progress("plc", "starting the PLC interface")
        link = open_plc_link(config.cell.modbus)
        try:
            return _run(config, sinks, link, start)
        finally:
            if link is not None:
                link.stop()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        notifier.close()
        start.close()


def warm_up_calibration() -> BeltCalibration:
    """A calibration only for compiling the kernels before the camera opens, when the
    cell calibrates from live frames: the simulator's empty cell at 160x120 (numba
    compiles for the types, not the sizes, of the arrays). About 0.3 s."""
    scenario = scaled(load_scenario("empty"), 4)
    cell = SimCell(scenario, 0)
    return calibrate([cell.frame(i) for i in range(3)], source={"warm-up": scenario.name})


def _warm_up(config: RunConfig, cal: BeltCalibration, start: _Start) -> None:
    """Compile (or load from the cache) every kernel of the pipeline, before the camera
    opens: no frame of a live camera waits for the compiler."""
    start.progress(
        "warm-up",
        "warm-up: the pipeline's kernels before the camera streams (compiled once after an "
        "install, then loaded from numba's cache)",
    )
    features = ClassifyStage(config.classifier, config.features).features
    Pipeline(cal, config.cell.pipeline, features).warm_up()


def _run(
    config: RunConfig,
    sinks: Sequence[Sink],
    link: ModbusServer | PlcClient | None,
    start: _Start,
) -> Stats:
    cell = config.cell
    all_sinks: list[Sink] = [ConsoleSink(), NotifySink(start.notifier)]
    if config.results_path is not None:
        all_sinks.append(
            jsonl_sink(
                config.results_path,
                cell.runner.jsonl_queue_size,
                Overflow.DROP,
                atomic=False,  # a live run: every line on disk as it is reported
                close_timeout_s=cell.runner.sink_close_timeout_s,
            )
        )
    # the PLC's sink before the log: it closes first, waiting for the PLC to take the
    # last results, so that the log records that too
    if link is not None:
        all_sinks.append(ModbusSink(link))
    if cell.log.enabled:
        log_sink = LogSink(cell.log, cell.runner.sink_close_timeout_s)
        log_sink.take_records()  # the start-up's faults are in the log too
        all_sinks.append(log_sink)
        if link is not None:
            link.set_event_listener(log_sink.writer.plc_events.append)
    if cell.live.enabled:
        all_sinks.append(LiveViewSink(cell.live, cell.runner.sink_close_timeout_s))
    if cell.status_page.enabled:
        all_sinks.append(StatusPageSink(cell.status_page))
    all_sinks += sinks
    start.link = link
    handed = False  # the sinks are the runner's (it opens and closes them)
    try:
        start.progress("camera", f"opening the camera {cell.camera.uri}")
        cam = open_with_retry(cell.camera.uri, cell.camera, start)
        if cam is None:
            return start.ended()
        with cam:
            log.info("camera %s open", cam.uri)
            cal = config.calibration
            if cal is None:
                cal = calibrate_when_empty(cam, cell.calibration, start)
                if cal is None:
                    return start.ended()
            log_calibration(cal)
            runner = Runner(
                cal,
                classify=ClassifyStage(config.classifier, config.features),
                sinks=all_sinks,
                config=cell.runner,
                pipeline_config=cell.pipeline,
                tracker_config=cell.tracker,
                live=True,
                # the PLC interface outlives the run: its ids are never given twice
                result_ids=link.result_ids if link is not None else None,
                notifier=start.notifier,
            )
            start.runner = runner
            if config.on_runner is not None:
                config.on_runner(runner)
            if start.stopped:
                return start.ended()
            capture = Capture(cam, cell.camera.queue_frames, cell.runner.grab_timeout_s)

            def ready() -> None:
                capture.start()  # now: the loop's first frame is a fresh one
                start.progress("ready", f"ready: {cam.uri}")
                if config.on_ready is not None:
                    config.on_ready()

            handed = True
            try:
                return runner.run(capture, config.duration_s, on_started=ready)
            finally:
                capture.stop()
    finally:
        if not handed:  # a start stopped or failed before the loop: the servers the
            # live view and the status page started (to be seen during the start) go
            _close_unused(all_sinks)
        if link is not None:
            link.set_event_listener(None)  # the log of this run is closed


def _close_unused(sinks: Sequence[Sink]) -> None:
    """Close sinks that no runner opened (a sink accepts :meth:`Sink.close` without
    :meth:`Sink.open`): their servers and threads end with the start that made them."""
    for s in sinks:
        try:
            s.close()
        except Exception:
            log.exception("sink %s: close failed", s.name)
