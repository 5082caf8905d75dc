"""The Modbus sink: the frame loop's results, frames and status, handed to a link.

A link is the server (:class:`~.server.ModbusServer`, the PLC reads) or the client
(:class:`~.client.PlcClient`, we write into the PLC). It lives longer than one run
of the loop (the PLC sees the heartbeat while the cell calibrates, and result ids are
never reused while the process lives), so the sink does not own it. Every call only
converts to register units and hands over to the link's own thread: the frame loop
never waits on a PLC.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from tofcell.app.records import FrameReport, Result, ResultIds, RunContext, SinkHealth, Status
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.modbus.image import (
    FrameUpdate,
    ResultValues,
    StatusUpdate,
    result_values,
)


class Link(Protocol):
    result_ids: ResultIds

    def running(self, model_loaded: bool) -> None: ...
    def not_running(self) -> None: ...
    def submit_result(self, values: ResultValues, result_id: int | None = None) -> None: ...
    def submit_frame(self, update: FrameUpdate) -> None: ...
    def submit_status(self, update: StatusUpdate) -> None: ...
    def set_command_handlers(
        self,
        on_check: Callable[[], None] | None,
        on_belt_speed: Callable[[float | None], None] | None,
    ) -> None: ...
    def drain(self, timeout_s: float | None = None) -> list[int]: ...
    @property
    def connected_clients(self) -> int: ...


class ModbusSink(Sink):
    """Results, frames (live table, counters) and status to the PLC interface."""

    name = "modbus"
    wants_frames = True

    def __init__(self, link: Link) -> None:
        self.link = link
        self._frames = 0
        self._others: dict[str, int] = {}

    def open(self, context: RunContext) -> None:
        self._frames = 0
        self._others = {}
        c = context.commands
        if c is not None:
            self.link.set_command_handlers(c.request_drift_check, c.set_belt_speed)
        self.link.running(context.classes is not None)

    def frame(self, report: FrameReport) -> None:
        self._frames += 1
        self.link.submit_frame(FrameUpdate.of(report, self._frames))

    def result(self, result: Result) -> None:
        if result.withheld:
            # in doubt and not for the PLC (runner.results_in_doubt): it took no id,
            # the status block counts it (results_withheld)
            return
        # the id the frame loop gave it (from link.result_ids): the log names it too
        self.link.submit_result(result_values(result), result.result_id or None)

    def health(self) -> SinkHealth:
        """The PLC connections now (the server's clients; the client mode: 1 while
        connected to the PLC)."""
        return SinkHealth(clients=self.link.connected_clients)

    def status(self, status: Status) -> None:
        self.link.submit_status(StatusUpdate.of(status, self.name, self._others))

    def close(self) -> None:
        # the PLC may take what the end of the run queued (the flushed tracks) while
        # the sinks after this one (the MCAP log) still record it
        self.link.drain()
        self.link.not_running()
        self.link.set_command_handlers(None, None)
