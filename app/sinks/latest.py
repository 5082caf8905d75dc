"""The latest state of a live run, for views that show it when they choose to.

A view (the status page's HTTP server, the terminal view's screen) reads at its own
pace what the loop last reported. :class:`LatestSink`'s calls run in the loop's
thread and only assign references (atomic under the GIL) or append to a bounded
deque: they never wait, so they need no queue of their own; the readers run in
their own threads and copy what they take.
"""

from __future__ import annotations

import collections
import time
from typing import Any

from tofcell.app.records import FrameReport, Result, RunCommands, RunContext, Stats, Status
from tofcell.app.sinks.base import Sink
from tofcell.calib.calibration import BeltCalibration


class Latest:
    """What the loop last reported (written by :class:`LatestSink` only)."""

    def __init__(self, results_shown: int) -> None:
        self.report: FrameReport | None = None
        #: the last usable frame report without objects in view (an empty belt)
        self.empty: FrameReport | None = None
        self.status: Status | None = None
        #: the final stats (set at the end of the run)
        self.stats: Stats | None = None
        #: the last results' JSON records (oldest first)
        self.results: collections.deque[dict[str, Any]] = collections.deque(maxlen=results_shown)
        self.frames = 0
        self.calibration: BeltCalibration | None = None
        self.commands: RunCommands | None = None
        self.source = ""
        self.classes: dict[int, str] | None = None
        self.started_ns = time.time_ns()
        self.ended = False


class LatestSink(Sink):
    """A sink that keeps the latest state in :attr:`latest`."""

    wants_frames = True

    def __init__(self, results_shown: int) -> None:
        self.latest = Latest(results_shown)

    def open(self, context: RunContext) -> None:
        s = self.latest
        s.source, s.classes = context.source, context.classes
        s.calibration, s.commands = context.calibration, context.commands

    def frame(self, report: FrameReport) -> None:
        s = self.latest
        s.report = report
        s.frames += 1
        if not report.tracks and report.reason is None:
            s.empty = report

    def result(self, result: Result) -> None:
        self.latest.results.append(result.to_dict())

    def status(self, status: Status) -> None:
        self.latest.status = status

    def end(self, stats: Stats) -> None:
        self.latest.stats = stats
        self.latest.ended = True
