"""The main job: open the camera, calibrate (or load a calibration), stream frames.

This is what the systemd service runs. It logs through :mod:`logging` (no prints)
and survives bad frames, timeouts and a camera that drops out: each is counted
and logged, and the loop goes on until the duration ends, the stream ends, or
SIGTERM/SIGINT asks it to stop.
"""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass, field
from types import FrameType

import numpy as np

from tofcell.app.classify import TrackClassifier
from tofcell.app.sources import grab_range
from tofcell.app.tracking import Tracker, TrackResult
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import BeltCalibration, CalibrationParams, calibrate, check_drift
from tofcell.calib.errors import CalibrationError
from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import EndOfStream, FrameError, FrameTimeout
from tofcell.hw.frame import Frame

log = logging.getLogger("tofcell.cell")


@dataclass
class RunStats:
    frames: int = 0
    bad_frames: int = 0
    timeouts: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    results: list[TrackResult] = field(default_factory=list)


@dataclass(frozen=True)
class RunConfig:
    camera_uri: str = "sim://default?realtime=1"
    calibration: BeltCalibration | None = None
    calibration_frames: int = 20
    duration_s: float = 0.0  # 0: until stopped or the stream ends
    status_every_s: float = 1.0
    occupied_height_m: float = 0.010
    #: tool classifier (None: results without class)
    classifier: TrackClassifier | None = None


def calibrate_from_camera(cam: Camera, n_frames: int) -> BeltCalibration:
    frames = grab_range(cam, 0, n_frames)
    return calibrate(frames, params=CalibrationParams(), source={"camera": cam.uri})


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


class _Stop:
    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.requested = True


def run(config: RunConfig) -> RunStats:
    """Run the cell until the duration ends, the stream ends or a signal stops it."""
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    stats = RunStats()
    try:
        with open_camera(config.camera_uri) as cam:
            log.info("camera %s open", cam.uri)
            cal = config.calibration
            if cal is None:
                log.info(
                    "calibrating from the first %d frames (keep the belt empty)",
                    config.calibration_frames,
                )
                cal = calibrate_from_camera(cam, config.calibration_frames)
            log_calibration(cal)
            _stream(cam, cal, config, stats, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    log.info(
        "stopped after %d frames (%d bad, %d timeouts)",
        stats.frames,
        stats.bad_frames,
        stats.timeouts,
    )
    return stats


def _stream(
    cam: Camera, cal: BeltCalibration, config: RunConfig, stats: RunStats, stop: _Stop
) -> None:
    region = cal.region_mask(margin_px=6)
    clf = config.classifier
    pipe = Pipeline(cal, features=None if clf is None else clf.model.features)
    pipe.warm_up()
    tracker = Tracker(classifier=clf)
    in_view = 0
    t_start = time.monotonic()
    t_status = t_start
    n_status = 0
    last: Frame | None = None
    while not stop.requested:
        now = time.monotonic()
        if config.duration_s and now - t_start >= config.duration_s:
            break
        try:
            frame = cam.grab()
        except EndOfStream:
            log.info("end of stream")
            break
        except FrameTimeout as e:
            stats.timeouts += 1
            log.warning("%s", e)
            continue
        except FrameError as e:
            stats.bad_frames += 1
            stats.reasons[type(e).__name__] = stats.reasons.get(type(e).__name__, 0) + 1
            if stats.bad_frames <= 10 or stats.bad_frames % 100 == 0:  # no log flood
                log.warning("bad frame skipped (%d so far): %s", stats.bad_frames, e)
            continue
        if frame.intrinsics != cal.camera:
            raise CalibrationError(
                f"{cam.uri}: frame {frame.counter} has intrinsics different from the "
                "calibration's camera: recalibrate"
            )
        stats.frames += 1
        n_status += 1
        last = frame
        found = pipe.process(frame)
        if found.reason:
            stats.reasons[found.reason] = stats.reasons.get(found.reason, 0) + 1
        in_view = len(found.objects)
        _report(tracker.update(frame.device_ns, found.objects), stats)
        now = time.monotonic()
        if now - t_status >= config.status_every_s and last is not None:
            _status(last, cal, region, n_status / (now - t_status), in_view, config)
            t_status, n_status = now, 0
    _report(tracker.flush(), stats)


def _report(results: list[TrackResult], stats: RunStats) -> None:
    for r in results:
        stats.results.append(r)
        log.info(
            "object %d: %s %.1f x %.1f x %.1f mm, yaw %+.1f deg, at x=%.0f y=%.0f mm, "
            "%.0f mm/s, %d frames%s%s",
            r.track_id,
            r.kind,
            r.length_m * 1000,
            r.width_m * 1000,
            r.height_m * 1000,
            r.yaw_deg,
            r.x_m * 1000,
            r.y_m * 1000,
            r.speed_m_s * 1000,
            r.n_frames,
            " (truncated)" if r.truncated else "",
            ""
            if r.class_id is None
            else f", class {r.class_id} {r.class_name} ({r.confidence or 0.0:.2f})",
        )


def _status(
    frame: Frame,
    cal: BeltCalibration,
    region: np.ndarray,
    fps: float,
    in_view: int,
    config: RunConfig,
) -> None:
    h = cal.height_above_belt(frame.depth_m)[region]
    occupied = float(np.count_nonzero(h > config.occupied_height_m)) / max(1, h.size)
    drift = check_drift(frame, cal)
    moved = "  CAMERA MOVED?" if drift.moved() else ""
    log.info(
        "frame %6d  %5.1f fps  valid %5.1f%%  occupied %5.1f%%  objects %d  "
        "belt offset %+5.2f mm  tilt %.3f deg%s",
        frame.counter,
        fps,
        100 * frame.valid_share,
        100 * occupied,
        in_view,
        drift.offset_mm,
        drift.tilt_deg,
        moved,
    )
