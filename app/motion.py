"""Which way the objects of a recording move: ``tofcell calibrate``'s check of
``--downstream`` against the belt's measured motion.

The calibration puts the belt frame's x axis along the image direction
``--downstream`` names; only the objects show which way the belt really runs. The
pipeline and the tracker (the one frame loop, :class:`~tofcell.app.runner.Runner`)
run over the frames after the calibration's (at most ``max_frames``), with the new
calibration; each track seen in at least ``min_track_frames`` frames that moved at
least ``min_travel_m`` gives its displacement from its first to its last frame in
the belt frame. Their sum is the belt's direction of motion; it is projected into
the image (the camera's pinhole model at the belt region's centre) to say which
image direction it points to. The frame loop's own INFO lines (its summary) are
DEBUG here: calibrate says what it found in its own words.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from tofcell.app.classify import ClassifyStage
from tofcell.app.records import FrameReport
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Sink
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import EndOfStream, FrameError, FrameTimeout
from tofcell.hw.frame import Frame


@dataclass(frozen=True)
class Motion:
    """The objects' motion in the belt frame the calibration defines."""

    #: tracks that moved far enough to count
    tracks: int
    #: their summed displacement's direction: angle from +x (deg, toward +y)
    angle_deg: float
    #: median speed of those tracks (m/s)
    speed_m_s: float
    #: the image direction ("+u", "-u", "+v", "-v") the motion points to
    image_direction: str
    #: frames looked at
    frames: int


class _Paths(Sink):
    """Every track's belt-frame positions and times, frame by frame."""

    name = "motion"
    wants_frames = True

    def __init__(self) -> None:
        self.paths: dict[int, list[tuple[int, float, float]]] = {}
        self.frames = 0

    def frame(self, report: FrameReport) -> None:
        self.frames += 1
        for t in report.tracks:
            self.paths.setdefault(t.track_id, []).append((report.frame.host_ns, t.x_m, t.y_m))


def _frames(cam: Camera, start: int, max_frames: int, timeout_s: float) -> Iterator[Frame]:
    """Frames ``start`` .. ``start + max_frames - 1`` of a camera (bad frames skipped)."""
    i = 0
    while i < start + max_frames:
        try:
            f = cam.grab(timeout_s)
        except EndOfStream:
            return
        except (FrameTimeout, FrameError):
            continue
        if i >= start:
            yield f
        i += 1


class _AsDebug(logging.Filter):
    """Passes a logger's INFO records on as DEBUG, and only when DEBUG is enabled (the
    logger checked the INFO level before the filter saw the record)."""

    def __init__(self, logger: logging.Logger) -> None:
        super().__init__()
        self._logger = logger

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno == logging.INFO:
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return record.levelno > logging.DEBUG or self._logger.isEnabledFor(logging.DEBUG)


@contextmanager
def _as_debug(logger: logging.Logger) -> Iterator[None]:
    """While inside: ``logger``'s INFO is DEBUG (the frame loop's "stopped after N
    frames" is not calibrate's to say; ``-v`` still shows it)."""
    f = _AsDebug(logger)
    logger.addFilter(f)
    try:
        yield
    finally:
        logger.removeFilter(f)


def measure_motion(
    uri: str,
    cal: BeltCalibration,
    start: int,
    max_frames: int = 450,
    timeout_s: float = 2.0,
    min_track_frames: int = 5,
    min_travel_m: float = 0.02,
) -> Motion:
    """The objects' motion in frames ``start ..`` of ``uri`` (``tracks`` 0, the angle
    NaN: no track moved)."""
    paths = _Paths()
    runner = Runner(
        cal, classify=ClassifyStage(None), sinks=[paths], config=RunnerConfig(drift_every_frames=0)
    )
    with open_camera(uri) as cam, _as_debug(logging.getLogger("tofcell.runner")):
        runner.run(_frames(cam, start, max_frames, timeout_s))
    disp, speeds = [], []
    for p in paths.paths.values():
        if len(p) < min_track_frames:
            continue
        (t0, x0, y0), (t1, x1, y1) = p[0], p[-1]
        d = math.hypot(x1 - x0, y1 - y0)
        if d < min_travel_m or t1 <= t0:
            continue
        disp.append((x1 - x0, y1 - y0))
        speeds.append(d / ((t1 - t0) * 1e-9))
    if not disp:
        return Motion(0, math.nan, math.nan, "", paths.frames)
    dx, dy = np.sum(np.asarray(disp), axis=0)
    return Motion(
        len(disp),
        math.degrees(math.atan2(dy, dx)),
        float(np.median(speeds)),
        _image_direction(cal, float(dx), float(dy)),
        paths.frames,
    )


def _image_direction(cal: BeltCalibration, dx: float, dy: float) -> str:
    """The image direction of a belt-frame direction (dx, dy) at the region's centre."""
    T = cal.T_belt_from_camera
    R, t = T[:3, :3], T[:3, 3]
    c = np.asarray(cal.belt_polygon_m, dtype=np.float64).mean(axis=0)
    n = math.hypot(dx, dy)
    p0 = np.array([c[0], c[1], 0.0])
    p1 = p0 + 0.05 * np.array([dx / n, dy / n, 0.0])
    cam = cal.camera
    uv = []
    for p in (p0, p1):
        q = R.T @ (p - t)
        uv.append((cam.fx * q[0] / q[2], cam.fy * q[1] / q[2]))
    du, dv = uv[1][0] - uv[0][0], uv[1][1] - uv[0][1]
    if abs(du) >= abs(dv):
        return "+u" if du > 0 else "-u"
    return "+v" if dv > 0 else "-v"
