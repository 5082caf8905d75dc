"""The thread both PLC links run on: an asyncio loop of their own, fed from the frame
loop's thread (and any other) without waiting on it."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any

from tofcell.app.sinks.base import SinkError

log = logging.getLogger("tofcell.modbus")


class LoopThread:
    """What the server and the client share: hand a call to the loop (:meth:`_call`),
    call on the loop and wait for its value (:meth:`run_on_loop`), and say at stop
    which results were lost (:meth:`_log_lost`)."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        #: calls handed to the loop that raised (each is logged)
        self.callback_errors = 0

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop soon; never waits, never raises (a loop that is
        not running or closing drops it; a call that raises is counted and logged)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def guarded() -> None:
            try:
                fn(*args)
            except Exception:
                self.callback_errors += 1
                log.exception("modbus: an update failed")

        with contextlib.suppress(RuntimeError):  # closing
            loop.call_soon_threadsafe(guarded)

    def run_on_loop(self, fn: Callable[[], Any], timeout_s: float = 5.0) -> Any:
        """Call ``fn`` on the loop and return its value (SinkError if it is not
        running; TimeoutError after ``timeout_s``)."""
        loop = self._loop
        if loop is None or loop.is_closed() or not loop.is_running():
            raise SinkError("modbus: the link is not running")

        async def call() -> Any:
            return fn()

        return asyncio.run_coroutine_threadsafe(call(), loop).result(timeout_s)

    @staticmethod
    def _log_lost(left: list[int], ever_connected: bool) -> None:
        """The results still queued at stop, lost, by id: a WARNING if a PLC was there
        to take them; with none ever connected (a demo, a test) no one lost them."""
        if not left:
            return
        log.log(
            logging.WARNING if ever_connected else logging.INFO,
            "stopping with %d results the PLC did not take, lost: ids %s%s",
            len(left),
            ", ".join(map(str, left)),
            "" if ever_connected else " (no PLC ever connected)",
        )
