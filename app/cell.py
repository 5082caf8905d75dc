"""The main job: open the camera, calibrate (or load a calibration), run the loop.

This is what the systemd service runs. It logs through :mod:`logging` (no prints);
the loop itself (:class:`~tofcell.app.runner.Runner`) survives bad frames, timeouts
and a camera that drops out: each is counted and logged, and the loop goes on until
the duration ends, the stream ends, or SIGTERM/SIGINT asks it to stop.
"""

from __future__ import annotations

import logging
import signal
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.config import CalibrationSection, CellConfig
from tofcell.app.records import Stats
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
from tofcell.app.sources import grab_range
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.camera import Camera, open_camera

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


def calibrate_from_camera(cam: Camera, section: CalibrationSection) -> BeltCalibration:
    """Calibrate from the camera's first ``section.frames`` frames (an empty belt)."""
    frames = grab_range(cam, 0, section.frames, section.grab_timeout_s)
    return calibrate(frames, params=section.fit, source={"camera": cam.uri})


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
    to ``sinks``. The PLC interface starts first (the PLC sees the heartbeat while the
    cell calibrates) and stops last. The first SIGTERM/SIGINT stops the loop after the
    frame in hand and lets the sinks finish; a second one acts as if tofcell had no
    handler (SIGINT: KeyboardInterrupt). ``plc_link``: a started PLC interface to use
    instead of the configuration's (it outlives the run: the caller stops it).
    ``notifier``: systemd's notifications (default: from the environment, a no-op
    outside systemd): STATUS while starting, READY=1 at the first processed frame, the
    loop's watchdog, STOPPING=1 at a signal."""
    notifier = notifier or Notifier()
    try:
        if plc_link is not None:
            return _run(config, sinks, plc_link, notifier)
        notifier.status("starting the PLC interface")
        link = open_plc_link(config.cell.modbus)
        try:
            return _run(config, sinks, link, notifier)
        finally:
            if link is not None:
                link.stop()
    finally:
        notifier.close()


def _run(
    config: RunConfig,
    sinks: Sequence[Sink],
    link: ModbusServer | PlcClient | None,
    notifier: Notifier,
) -> Stats:
    cell = config.cell
    all_sinks: list[Sink] = [ConsoleSink(), NotifySink(notifier)]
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
        all_sinks.append(log_sink)
        if link is not None:
            link.set_event_listener(log_sink.writer.plc_events.append)
    if cell.live.enabled:
        all_sinks.append(LiveViewSink(cell.live, cell.runner.sink_close_timeout_s))
    all_sinks += sinks
    notifier.status(f"opening the camera {cell.camera.uri}")
    with open_camera(cell.camera.uri) as cam:
        log.info("camera %s open", cam.uri)
        cal = config.calibration
        if cal is None:
            log.info(
                "calibrating from the first %d frames (keep the belt empty)",
                cell.calibration.frames,
            )
            notifier.status(f"calibrating from {cell.calibration.frames} frames of the empty belt")
            cal = calibrate_from_camera(cam, cell.calibration)
        log_calibration(cal)
        runner = Runner(
            cal,
            classify=ClassifyStage(config.classifier),
            sinks=all_sinks,
            config=cell.runner,
            pipeline_config=cell.pipeline,
            tracker_config=cell.tracker,
            live=True,
            # the PLC interface outlives the run: its ids are never given twice
            result_ids=link.result_ids if link is not None else None,
            notifier=notifier,
        )
        notifier.status("preparing the pipeline's kernels")
        signals = (signal.SIGTERM, signal.SIGINT)
        old = {s: signal.getsignal(s) for s in signals}

        def stop(signum: int, frame: FrameType | None) -> None:
            runner.stop()
            notifier.stopping()
            for s, h in old.items():  # a second signal is not caught again
                signal.signal(s, h)

        for s in signals:
            signal.signal(s, stop)
        try:
            stats = runner.run(cam, config.duration_s)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            if link is not None:
                link.set_event_listener(None)  # the log of this run is closed
    return stats
