"""Client mode: write each result into the PLC's holding registers, wait for its ack.

For PLCs that can only be Modbus servers. The area at ``client.base_address`` has the
result block's layout (``result_valid`` first, then the record; docs/registers.md),
followed in "echo" mode by two registers where the PLC writes back the result id it
took. One result at a time, the same queue and overrun rules as the server
(:mod:`.handshake`):

1. the head result is written in one request (FC16), ``result_valid`` = 1;
2. it is taken when the PLC acknowledges: "clear" mode, it wrote 0 to
   ``result_valid`` while the record still carries that ``result_id``; "echo" mode,
   the echo registers hold that id;
3. then the next is written.

A connection that fails (refused, timed out, reset) is closed and opened again after
a back-off that doubles from ``reconnect_min_s`` to ``reconnect_max_s``. After a
reconnect the ack is read first: a result the PLC took while the link was down is not
written again, and one it never saw (its registers lost, e.g. a PLC restart) is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from tofcell.app.records import ResultIds
from tofcell.app.sinks.base import SinkError
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusClientSection
from tofcell.app.sinks.modbus.handshake import ResultQueue
from tofcell.app.sinks.modbus.image import (
    EventListener,
    FrameUpdate,
    ResultValues,
    StatusUpdate,
    plc_event,
)
from tofcell.app.sinks.modbus.loop import LoopThread
from tofcell.app.sinks.modbus.registers import RegType, WordOrder

log = logging.getLogger("tofcell.modbus")


class _LinkDown(Exception):
    """The PLC did not answer, or answered with an exception."""


class PlcClient(LoopThread):
    """The client thread: start it, hand it results from any thread, stop it."""

    def __init__(
        self,
        section: ModbusClientSection,
        queue_depth: int,
        order: WordOrder,
        drain_timeout_s: float = 3.0,
    ) -> None:
        super().__init__()
        self.section = section
        self.drain_timeout_s = drain_timeout_s
        self.order = WordOrder(order)
        self.queue: ResultQueue[ResultValues] = ResultQueue(queue_depth)
        #: the result ids of this interface's life (see ModbusServer.result_ids)
        self.result_ids = ResultIds()
        #: ids lost to a full queue (each is logged)
        self.lost: list[int] = []
        self.connects = 0
        self.disconnects = 0
        #: hears of results queued, lost and taken, and of the link (the MCAP log);
        #: called on the client's loop: it must not block
        self.on_event: EventListener | None = None
        self._stop: asyncio.Event | None = None
        self._wake: asyncio.Event | None = None
        #: the id written to the PLC and not yet seen acknowledged
        self._written: int | None = None

    # -- life ------------------------------------------------------------------------
    def start(self) -> None:
        ready = threading.Event()

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            self._stop = asyncio.Event()
            self._wake = asyncio.Event()
            ready.set()
            try:
                loop.run_until_complete(self._run())
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="modbus-client", daemon=True)
        self._thread.start()
        if not ready.wait(5.0):
            raise SinkError("modbus: the client thread did not start")
        s = self.section
        log.info(
            "Modbus TCP client to %s:%d (unit %d, area at %d, ack by %s)",
            s.host,
            s.port,
            s.unit_id,
            s.base_address,
            s.ack,
        )

    def stop(self) -> None:
        """Stop: first wait up to ``drain_timeout_s`` for the PLC to take what is
        queued; the results still queued then are lost, and logged by id."""
        loop, thread, stop = self._loop, self._thread, self._stop
        if loop is None or thread is None or stop is None:
            return
        self._log_lost(self.drain(), self.connects > 0)
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(stop.set)
        thread.join(5.0 + self.section.timeout_s)
        if thread.is_alive():
            log.error("modbus: the client thread did not stop")
        self._thread = None

    def __enter__(self) -> PlcClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the interface of a link (as the server's) -------------------------------------
    def submit_result(self, values: ResultValues, result_id: int | None = None) -> None:
        """Queue a result with its id (None: the next of :attr:`result_ids`)."""
        rid = self.result_ids.take() if result_id is None else result_id
        self._call(self._push, values, rid)

    def submit_frame(self, update: FrameUpdate) -> None:
        """Client mode writes results only."""

    def submit_status(self, update: StatusUpdate) -> None:
        """Client mode writes results only."""

    def running(self, model_loaded: bool) -> None:
        """Client mode writes results only."""

    def not_running(self) -> None:
        """Client mode writes results only."""

    def set_command_handlers(
        self,
        on_check: Callable[[], None] | None,
        on_belt_speed: Callable[[float | None], None] | None,
    ) -> None:
        """Client mode takes no commands."""

    def drain(self, timeout_s: float | None = None) -> list[int]:
        """Wait up to ``timeout_s`` (default ``drain_timeout_s``) for the PLC to take
        the results queued; the ids still queued then."""
        wait = self.drain_timeout_s if timeout_s is None else timeout_s
        t_end = time.monotonic() + wait
        thread = self._thread
        while len(self.queue) and time.monotonic() < t_end and thread and thread.is_alive():
            time.sleep(0.02)
        return self._ids()

    def _ids(self) -> list[int]:
        try:
            ids: list[int] = self.run_on_loop(self.queue.ids, 2.0)
        except Exception:  # noqa: BLE001 - a loop that no longer answers
            return self.queue.ids()
        return ids

    def set_event_listener(self, fn: EventListener | None) -> None:
        """``fn`` gets every event at the PLC interface (see :attr:`on_event`)."""
        self.on_event = fn

    def _push(self, values: ResultValues, result_id: int) -> None:
        _, lost = self.queue.push(values, result_id)
        plc_event(self.on_event, "queued", result_id=result_id, track_id=values["track_id"])
        if lost is not None:
            self.lost.append(lost.result_id)
            plc_event(
                self.on_event, "lost", result_id=lost.result_id, track_id=lost.item["track_id"],
                overruns=self.queue.overruns,
            )  # fmt: skip
            log.warning(
                "result queue full (%d): result %d lost (track %d); %d overruns",
                self.queue.capacity,
                lost.result_id,
                lost.item["track_id"],
                self.queue.overruns,
            )
        assert self._wake is not None
        self._wake.set()

    @property
    def connected_clients(self) -> int:
        """1 while connected to the PLC, else 0 (the health's PLC connections)."""
        return int(self.connects > self.disconnects)

    # -- the link ----------------------------------------------------------------------
    async def _run(self) -> None:
        s = self.section
        assert self._stop is not None
        delay = s.reconnect_min_s
        while not self._stop.is_set():
            client = AsyncModbusTcpClient(
                s.host, port=s.port, timeout=s.timeout_s, retries=0, reconnect_delay=0
            )
            try:
                if await client.connect():
                    self.connects += 1
                    log.info("PLC %s:%d connected", s.host, s.port)
                    plc_event(self.on_event, "connect", peer=f"{s.host}:{s.port}")
                    delay = s.reconnect_min_s
                    await self._deliver(client)
                else:
                    log.debug("PLC %s:%d: no connection", s.host, s.port)
            except (TimeoutError, _LinkDown, ModbusException, OSError) as e:
                self.disconnects += 1
                log.warning("PLC %s:%d: link lost (%s); retry in %.1f s", s.host, s.port, e, delay)
                plc_event(self.on_event, "disconnect", peer=f"{s.host}:{s.port}", reason=str(e))
            finally:
                client.close()
            if self._stop.is_set():
                break
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), delay)
            delay = min(2 * delay, s.reconnect_max_s)

    async def _request(self, coro: Any) -> Any:
        rr = await coro
        if rr.isError():
            raise _LinkDown(f"PLC answered {rr}")
        return rr

    async def _deliver(self, client: AsyncModbusTcpClient) -> None:
        s = self.section
        assert self._stop is not None and self._wake is not None
        base, unit = s.base_address, s.unit_id
        while not self._stop.is_set():
            head = self.queue.head
            if head is None:
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), 1.0)
                except TimeoutError:
                    # idle: one read shows whether the PLC is still there
                    await self._request(
                        client.read_holding_registers(base, count=1, device_id=unit)
                    )
                continue
            if self._written == head.result_id and await self._taken(client, head.result_id):
                self.queue.ack(head.result_id)
                self._written = None
                plc_event(self.on_event, "ack", result_id=head.result_id, taken=True)
                continue
            if self._written != head.result_id:
                values = {"result_valid": 1, "result_id": head.result_id, **head.item}
                regs = rm.encode(rm.RESULT, values, self.order)
                if s.ack == "echo":
                    regs += [0, 0]  # the echo of a result taken before (a stale 1) goes
                # written before the request: if the PLC applied it but the reply was
                # lost, the ack is read first after the reconnect (not written twice)
                self._written = head.result_id
                await self._request(client.write_registers(base, regs, device_id=unit))
                continue
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), s.poll_s)

    async def _taken(self, client: AsyncModbusTcpClient, result_id: int) -> bool:
        """Has the PLC acknowledged ``result_id``? A record it never saw (the area no
        longer holds that id, e.g. after a PLC restart) is forgotten, to be written
        again: False."""
        s = self.section
        echo = s.ack == "echo"
        count = 3 + (rm.RESULT.size - 3 + 2 if echo else 0)
        rr = await self._request(
            client.read_holding_registers(s.base_address, count=count, device_id=s.unit_id)
        )
        regs = rr.registers
        rid = rm.from_registers(RegType.U32, regs[1:3], self.order)
        if echo and rm.from_registers(RegType.U32, regs[-2:], self.order) == result_id:
            return True
        if rid != result_id:
            log.warning(
                "PLC area holds result %d, not %d (PLC restarted?): writing it again",
                rid,
                result_id,
            )
            self._written = None
            return False
        return not echo and regs[0] == 0
