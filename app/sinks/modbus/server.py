"""Server mode: a Modbus TCP server (pymodbus, asyncio) in its own thread.

The PLC reads the map of :mod:`.registers` (FC03 or FC04) and writes the ack and the
command registers (FC06, FC16). The server's event loop owns the
:class:`~.image.RegisterImage`: requests are answered from it, and the frame loop's
results, frames and status reach it through ``call_soon_threadsafe`` (pymodbus'
datastores are not thread-safe, and the frame loop must never wait on a client).
Frames are coalesced (the newest wins), results are each queued.

pymodbus is pinned exactly: the datastore below is its server context interface
(``async_getValues``/``async_setValues``, ``old_simulator`` set so that the server
calls it directly), and the connection handler derives from its request handler.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence

from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusServerContext
from pymodbus.exceptions import NoSuchIdException
from pymodbus.server import ModbusTcpServer
from pymodbus.server.requesthandler import ServerRequestHandler

from tofcell.app.records import CameraState, ResultIds
from tofcell.app.sinks.base import SinkError
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.image import (
    FrameUpdate,
    RegisterImage,
    RequestError,
    ResultValues,
    StatusUpdate,
)
from tofcell.app.sinks.modbus.loop import LoopThread
from tofcell.app.sinks.modbus.registers import WordOrder

log = logging.getLogger("tofcell.modbus")

#: pymodbus' own messages logged one by one before only every 100th is (a client that
#: sends garbage must not flood the cell's log)
LOG_FIRST_LIBRARY_MESSAGES = 10


class _RateLimit(logging.Filter):
    """Passes the first LOG_FIRST_LIBRARY_MESSAGES records, then every 100th."""

    def __init__(self) -> None:
        super().__init__()
        self.seen = 0

    def filter(self, record: logging.LogRecord) -> bool:
        self.seen += 1
        return self.seen <= LOG_FIRST_LIBRARY_MESSAGES or self.seen % 100 == 0


def _limit_library_log() -> None:
    # pymodbus logs through the logger "pymodbus.logging" (a parent's filter would not
    # see its records)
    lib = logging.getLogger("pymodbus.logging")
    if not any(isinstance(f, _RateLimit) for f in lib.filters):
        lib.addFilter(_RateLimit())


#: function codes that read registers (a write's reply reads back too); FC23
#: (read/write multiple) is refused: pymodbus applies its write before its read is
#: checked, so a refused FC23 could still have changed something
_READS = frozenset({3, 4, 6, 16})
_WRITES = frozenset({6, 16})


class _Datastore(ModbusServerContext):
    """pymodbus' view of the register image (called on the server's loop only)."""

    def __init__(self, image: RegisterImage, unit_id: int) -> None:
        # not ModbusServerContext.__init__: its device machinery is not used here
        self.old_simulator = True
        self.simdevices = []
        self.image = image
        self.unit_id = unit_id
        #: requests refused, by exception code
        self.refused: dict[int, int] = {}

    def device_ids(self) -> list[int]:
        return [self.unit_id]

    def _check_unit(self, device_id: int) -> None:
        if self.unit_id and device_id != self.unit_id:
            self.refused[0x0B] = self.refused.get(0x0B, 0) + 1
            raise NoSuchIdException(f"unit id {device_id}: this server is unit {self.unit_id}")

    def _refuse(self, e: RequestError) -> ExcCodes:
        self.refused[e.code] = self.refused.get(e.code, 0) + 1
        log.debug("request refused (exception %02d): %s", e.code, e)
        return ExcCodes(e.code)

    async def async_getValues(
        self, device_id: int, func_code: int, address: int, count: int = 1
    ) -> list[int] | list[bool] | ExcCodes:
        self._check_unit(device_id)
        if func_code not in _READS:
            self.refused[1] = self.refused.get(1, 0) + 1
            return ExcCodes.ILLEGAL_FUNCTION
        try:
            return self.image.read(address, count)
        except RequestError as e:
            return self._refuse(e)

    async def async_setValues(
        self, device_id: int, func_code: int, address: int, values: Sequence[int] | Sequence[bool]
    ) -> ExcCodes | None:
        self._check_unit(device_id)
        if func_code not in _WRITES:
            self.refused[1] = self.refused.get(1, 0) + 1
            return ExcCodes.ILLEGAL_FUNCTION
        try:
            self.image.write(address, [int(v) for v in values])
        except RequestError as e:
            return self._refuse(e)
        return None


class _Handler(ServerRequestHandler):
    """One client connection: the allow-list and the client count."""

    def __init__(self, server: _TcpServer) -> None:
        super().__init__(server, server.trace_packet, server.trace_pdu, server.trace_connect)
        self._tofcell = server
        self._counted = False
        self.peer = "?"

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        allow = self._tofcell.allow
        ip = str(peer[0]).removeprefix("::ffff:") if peer else ""  # IPv4 on a dual-stack bind
        if allow and ip not in allow:
            log.warning("client %s refused: not in modbus.allow", self.peer)
            self._tofcell.refused_clients += 1
            self.close()
            return
        self._counted = True
        self._tofcell.on_clients(+1, self.peer)

    def callback_disconnected(self, exc: Exception | None) -> None:
        super().callback_disconnected(exc)
        if self._counted:
            self._counted = False
            self._tofcell.on_clients(-1, self.peer)


class _TcpServer(ModbusTcpServer):
    def __init__(
        self,
        datastore: _Datastore,
        address: tuple[str, int],
        allow: tuple[str, ...],
        on_clients: Callable[[int, str], None],
    ) -> None:
        super().__init__(datastore, address=address)
        self.allow = frozenset(allow)
        self.on_clients = on_clients
        self.refused_clients = 0

    def callback_new_connection(self) -> _Handler:
        return _Handler(self)


class ModbusServer(LoopThread):
    """The server thread: start it, hand it results, frames and status from any
    thread, stop it. ``address`` is where it listens once started."""

    def __init__(self, section: ModbusSection) -> None:
        super().__init__()
        self.section = section
        self.image = RegisterImage(
            section.queue_depth,
            WordOrder(section.word_order),
            section.camera_timeout_s,
            section.belt_moving_min_mm_s,
        )
        self.address: tuple[str, int] = (section.bind, section.port)
        #: the result ids of this interface's life: every run of the frame loop takes
        #: its ids from here (an id reaches the PLC once)
        self.result_ids = ResultIds()
        self._server: _TcpServer | None = None
        self._store: _Datastore | None = None
        self._stopped: asyncio.Event | None = None
        self._frame_lock = threading.Lock()
        self._pending_frame: FrameUpdate | None = None

    # -- life ------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Listen (SinkError naming the address if that is impossible)."""
        _limit_library_log()
        ready = threading.Event()
        failure: list[BaseException] = []

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                loop.run_until_complete(self._serve(ready, failure))
            except BaseException as e:  # noqa: BLE001 - reported to start()
                failure.append(e)
                ready.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=main, name="modbus-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s):
            raise SinkError(f"modbus: the server did not start within {timeout_s:g} s")
        if failure:
            self._thread.join(1.0)
            e = failure[0]
            raise SinkError(
                f"modbus: cannot listen on {self.section.bind}:{self.section.port}: {e}"
            )
        log.info(
            "Modbus TCP server on %s:%d (unit id %s, word order %s, queue %d)",
            self.address[0],
            self.address[1],
            self.section.unit_id or "any",
            self.section.word_order,
            self.section.queue_depth,
        )

    async def _serve(self, ready: threading.Event, failure: list[BaseException]) -> None:
        s = self.section
        self._stopped = asyncio.Event()
        self._store = _Datastore(self.image, s.unit_id)
        server = _TcpServer(self._store, (s.bind, s.port), s.allow, self._on_clients)
        self._server = server
        if not await server.listen():
            failure.append(OSError("address in use or not available"))
            ready.set()
            return
        sockets = getattr(server.transport, "sockets", None) or ()
        if sockets:
            name = sockets[0].getsockname()
            self.address = (str(name[0]), int(name[1]))
        ready.set()
        beat = asyncio.create_task(self._heartbeat(s.heartbeat_period_s))
        try:
            await self._stopped.wait()
        finally:
            beat.cancel()
            await server.shutdown()

    async def _heartbeat(self, period_s: float) -> None:
        loop = asyncio.get_running_loop()
        t = loop.time()
        while True:
            t += period_s
            await asyncio.sleep(max(0.0, t - loop.time()))
            if loop.time() - t > period_s:  # fell behind (a stalled machine): no burst
                t = loop.time()
            try:
                self.image.tick()
            except Exception:  # the heartbeat must go on
                self.callback_errors += 1
                log.exception("modbus: heartbeat update failed")

    def drain(self, timeout_s: float | None = None) -> list[int]:
        """Wait up to ``timeout_s`` (default ``modbus.drain_timeout_s``) for the PLC to
        take the results queued, while a client is connected (no PLC, no wait); the ids
        still queued then."""
        if self._loop is None:
            return []
        wait = self.section.drain_timeout_s if timeout_s is None else timeout_s
        try:
            left: list[int] = self.run_on_loop(self.image.queue.ids)
            t_end = time.monotonic() + wait
            while (
                left and time.monotonic() < t_end and self.run_on_loop(lambda: self.image.clients)
            ):
                time.sleep(0.02)
                left = self.run_on_loop(self.image.queue.ids)
        except Exception:
            log.exception("modbus: could not read the queue")
            return []
        return left

    def stop(self, drain_s: float | None = None) -> None:
        """Stop serving: first :meth:`drain`; the results still queued then are lost,
        and logged by id."""
        loop, thread = self._loop, self._thread
        if loop is None or thread is None or self._stopped is None:
            return
        left = self.drain(drain_s)
        if left:
            self._log_lost(left, self.run_on_loop(lambda: self.image.ever_connected))
        self._call(self.image.stop)
        stopped = self._stopped
        with contextlib.suppress(RuntimeError):  # the loop has ended already
            loop.call_soon_threadsafe(stopped.set)
        thread.join(5.0)
        if thread.is_alive():
            log.error("modbus: the server thread did not stop within 5 s")
        self._thread = None

    def __enter__(self) -> ModbusServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- hand-over from other threads -------------------------------------------------
    def running(self, model_loaded: bool) -> None:
        """The loop runs (calibrated), with or without a model."""
        self._call(self.image.start, model_loaded)

    def not_running(self) -> None:
        self._call(self.image.stop)

    def submit_result(self, values: ResultValues, result_id: int | None = None) -> None:
        """Queue a result with its id (None: the next of :attr:`result_ids`)."""
        rid = self.result_ids.take() if result_id is None else result_id
        self._call(self.image.add_result, values, rid)

    def submit_status(self, update: StatusUpdate) -> None:
        self._call(self.image.add_status, update)

    def submit_frame(self, update: FrameUpdate) -> None:
        """The newest frame wins: one pending hand-over at a time."""
        with self._frame_lock:
            pending = self._pending_frame is not None
            self._pending_frame = update
        if not pending:
            self._call(self._take_frame)

    def _take_frame(self) -> None:
        with self._frame_lock:
            update, self._pending_frame = self._pending_frame, None
        if update is not None:
            self.image.add_frame(update)

    def set_command_handlers(
        self,
        on_check: Callable[[], None] | None,
        on_belt_speed: Callable[[float | None], None] | None,
    ) -> None:
        self._call(self.image.set_handlers, on_check, on_belt_speed)

    def set_event_listener(self, fn: Callable[[dict[str, object]], None] | None) -> None:
        """``fn`` gets every event at the PLC interface (results queued, lost and
        acknowledged, commands, clients), on the server's loop: it must not block."""

        def set_it() -> None:
            self.image.on_event = fn
            for peer in self.image.peers:  # connected before it listened: it hears so
                self.image.event("connect", peer=peer, already=True)

        self._call(set_it)

    @property
    def connected_clients(self) -> int:
        """Modbus clients connected now (an integer the server's loop sets)."""
        return self.image.clients

    def camera_state(self, state: CameraState, faults: int = 0) -> None:
        """What the start-up knows of the camera before the loop runs (absent and
        retried, or open): the health block shows it (from any thread)."""
        self._call(lambda: self.image.set_camera(state, faults))

    def _on_clients(self, delta: int, peer: str) -> None:
        self.image.clients += delta
        if delta > 0:
            self.image.connections += 1
        if delta > 0:
            self.image.peers.append(peer)
        elif peer in self.image.peers:
            self.image.peers.remove(peer)
        self.image.ever_connected = self.image.ever_connected or delta > 0
        self.image.event("connect" if delta > 0 else "disconnect", peer=peer)
        log.info(
            "Modbus client %s %s (%d connected)",
            peer,
            "connected" if delta > 0 else "disconnected",
            self.image.clients,
        )
        self.image.refresh()

    @property
    def refused(self) -> dict[int, int]:
        """Requests refused so far, by Modbus exception code."""
        return dict(self._store.refused) if self._store else {}
