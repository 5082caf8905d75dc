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
from tofcell.app.records import Stats
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Overflow, Sink
from tofcell.app.sinks.console import ConsoleSink
from tofcell.app.sinks.jsonl import jsonl_sink
from tofcell.app.sources import grab_range
from tofcell.app.tracking import TrackerConfig
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration, CalibrationParams, calibrate
from tofcell.hw.camera import Camera, open_camera

log = logging.getLogger("tofcell.cell")


@dataclass(frozen=True)
class RunConfig:
    #: camera URI (sim://, replay://, ...)
    camera_uri: str = "sim://default?realtime=1"
    #: the calibration to use; None: calibrate from the first frames (empty belt)
    calibration: BeltCalibration | None = None
    #: frames of the empty belt to calibrate from (without a calibration)
    calibration_frames: int = 20
    #: seconds to run (0: until stopped or the stream ends)
    duration_s: float = 0.0
    #: tool classifier (None: results without class)
    classifier: TrackClassifier | None = None
    #: JSON-lines results file (None: results only logged)
    results_path: Path | None = None
    #: the loop's settings
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    #: the calibration's settings (when calibrating from the first frames)
    calibration_params: CalibrationParams = field(default_factory=CalibrationParams)
    #: the per-frame pipeline's settings
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    #: the tracker's settings
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


def calibrate_from_camera(
    cam: Camera, n_frames: int, params: CalibrationParams | None = None
) -> BeltCalibration:
    frames = grab_range(cam, 0, n_frames)
    return calibrate(frames, params=params or CalibrationParams(), source={"camera": cam.uri})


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


def run(config: RunConfig, sinks: Sequence[Sink] = ()) -> Stats:
    """Run the cell until the duration ends, the stream ends or a signal stops it.
    Results go to the log, to ``config.results_path`` and to ``sinks``."""
    all_sinks: list[Sink] = [ConsoleSink()]
    if config.results_path is not None:
        all_sinks.append(
            jsonl_sink(config.results_path, config.runner.jsonl_queue_size, Overflow.DROP)
        )
    all_sinks += sinks
    with open_camera(config.camera_uri) as cam:
        log.info("camera %s open", cam.uri)
        cal = config.calibration
        if cal is None:
            log.info(
                "calibrating from the first %d frames (keep the belt empty)",
                config.calibration_frames,
            )
            cal = calibrate_from_camera(cam, config.calibration_frames, config.calibration_params)
        log_calibration(cal)
        runner = Runner(
            cal,
            classify=ClassifyStage(config.classifier),
            sinks=all_sinks,
            config=config.runner,
            pipeline_config=config.pipeline,
            tracker_config=config.tracker,
            live=True,
        )

        def stop(signum: int, frame: FrameType | None) -> None:
            runner.stop()

        old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            return runner.run(cam, config.duration_s)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
