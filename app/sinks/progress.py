"""A progress bar on stderr while replaying (silent when stderr is not a terminal)."""

from __future__ import annotations

from tofcell.app.progress import Progress
from tofcell.app.records import FrameReport
from tofcell.app.sinks.base import Sink


class ProgressSink(Sink):
    """Advances a :class:`Progress` bar of ``total`` frames, one step per frame."""

    name = "progress"
    wants_frames = True

    def __init__(self, total: int, label: str) -> None:
        self.bar = Progress(total, label)
        self._done = 0

    def frame(self, report: FrameReport) -> None:
        self._done += 1
        self.bar.update(self._done)

    def close(self) -> None:
        self.bar.close()
