"""Log lines: one per finalised object and the status line of a live run.

Through :mod:`logging` (INFO), like the rest of the cell; the handler decides where
they go (stderr, the journal).
"""

from __future__ import annotations

import logging

from tofcell.app.records import Result, Status
from tofcell.app.sinks.base import Sink

log = logging.getLogger("tofcell.cell")


class ConsoleSink(Sink):
    """``object N: box ...`` per result and the status line (the runner logs the
    summary once every sink is closed, so that it counts what they dropped)."""

    name = "console"

    def result(self, result: Result) -> None:
        r = result.track
        log.info(
            "object %d: %s %.1f x %.1f x %.1f mm, yaw %+.1f deg, at x=%.0f y=%.0f mm, "
            "%.0f mm/s, %d frames%s%s%s",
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
            if result.class_id is None
            else f", class {result.class_id} {result.class_name} ({result.confidence or 0.0:.2f})",
            _doubt(result),
        )

    def status(self, status: Status) -> None:
        s = status.stats
        if status.no_frames_s > 0:
            f = status.health.camera_fault
            log.warning(
                "no frame from the camera for %.0f s (last frame %d): %s",
                status.no_frames_s,
                status.counter,
                f"camera {f.describe()}" if f is not None else "camera lost?",
            )
            return
        log.info(
            "frame %6d  %5.1f fps  valid %5.1f%%  occupied %5.1f%%  objects %d  "
            "dropped %d  faults %d  fragments %d  split frames %d  belt offset %+5.2f mm  "
            "tilt %.3f deg%s%s",
            status.counter,
            status.fps,
            100 * status.valid_share,
            100 * status.occupied_share,
            status.in_view,
            s.dropped_frames + s.starting_frames,
            s.measurement_faults,
            s.tracks_dropped,
            s.split_frames,
            status.drift.offset_mm,
            status.drift.tilt_deg,
            "  CAMERA MOVED?" if status.moved else "",
            "  RESULTS IN DOUBT (recalibrate)" if status.in_doubt else "",
        )


def _doubt(result: Result) -> str:
    """The line's note of a result in doubt (the camera moved)."""
    if not result.camera_moved:
        return ""
    return " IN DOUBT (camera moved" + (", withheld from the PLC)" if result.withheld else ")")
