"""Server mode: a Modbus TCP server (asyncio) in its own thread.

The PLC reads the map of :mod:`.registers` (FC03 or FC04) and writes the ack and the
command registers (FC06, FC16). The server's event loop owns the
:class:`~.image.RegisterImage`: requests are answered from it, and the frame loop's
results, frames and status reach it through ``call_soon_threadsafe`` (the frame loop
must never wait on a client). Frames are coalesced (the newest wins), results are
each queued.

The request loop is ours (:class:`_Connection`, over :mod:`.framing`): each TCP
segment is cut into whole frames, and every frame is answered at once, in order, from
the image (the image lives on this loop and answers synchronously, so a pipelined
burst is answered whole before anything else changes the image). pymodbus builds the
response PDUs; its server stack is not used: its socket framer keeps a frame it
cannot decode at the head of its buffer (the connection then never answers again),
its request handler keeps one request per connection (a second one in the same
segment is lost) and answers an undecodable request with function code 0x80
(docs/registers.md, "Framing and exceptions").

Connections: ``modbus.allow`` refuses clients by IP; at ``modbus.max_connections`` a
new connection makes the one idle longest give way; ``modbus.idle_timeout_s`` closes a
connection without a whole request for that long. Each is counted in the link block
and told to the event listener (the MCAP log's ``/cell/plc``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable

from tofcell.app.records import CameraState, ResultIds
from tofcell.app.sinks.base import SinkError
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.framing import Frame, MbapReader, answer, encode_frame
from tofcell.app.sinks.modbus.image import (
    FrameUpdate,
    RegisterImage,
    ResultValues,
    StatusUpdate,
)
from tofcell.app.sinks.modbus.loop import LoopThread
from tofcell.app.sinks.modbus.registers import WordOrder
from tofcell.hw.faults import CameraFault

log = logging.getLogger("tofcell.modbus")

#: frames for a unit id not served: the first of a connection is told to the event
#: listener and logged, then every DISCARD_EVENT_EVERY-th (a misconfigured PLC polls
#: at its cycle rate: the log must not fill with it)
DISCARD_EVENT_EVERY = 100
#: connections closed on a malformed frame: the first LOG_FIRST_CLOSES are logged one
#: by one, then every LOG_CLOSE_EVERY-th (a garbage stream must not flood the cell's
#: log; the link block and /cell/plc count every one)
LOG_FIRST_CLOSES, LOG_CLOSE_EVERY = 10, 100
#: a connection closed on a malformed frame is half-closed first (FIN after the
#: answers to the frames before it) and what the client still sends is read and
#: dropped for this long: closing at once would make the client's kernel see a reset
#: for data still in flight and throw away the answers it has not read yet
LINGER_S = 1.0


class _Connection(asyncio.Protocol):
    """One client connection: frames in, answers out, in order."""

    def __init__(self, server: _Server) -> None:
        self.server = server
        self.reader = MbapReader()
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.counted = False
        #: loop time of the connection or of its last whole request
        self.last_request = server.loop.time()
        self.discarded = 0
        #: half-closed after a malformed frame: what comes in is dropped
        self.lingering = False

    # -- asyncio ------------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        ip = str(peer[0]).removeprefix("::ffff:") if peer else ""  # IPv4 on a dual-stack bind
        self.server.accept(self, ip)

    def connection_lost(self, exc: Exception | None) -> None:
        self.server.forget(self)

    def pause_writing(self) -> None:
        # a client that sends requests and does not read the answers: stop reading
        # its requests until the answers are taken (the buffer stays bounded)
        if self.transport is not None:
            self.transport.pause_reading()

    def resume_writing(self) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.resume_reading()

    def data_received(self, data: bytes) -> None:
        transport = self.transport
        if transport is None or transport.is_closing() or self.lingering:
            return
        frames = self.reader.feed(data)
        out = [a for f in frames if (a := self._answer(f)) is not None]
        if out:
            transport.write(b"".join(out))
        if self.reader.broken is not None:
            self.server.close_malformed(self, self.reader.broken)

    # -- requests -----------------------------------------------------------------
    def _answer(self, f: Frame) -> bytes | None:
        srv = self.server
        self.last_request = srv.loop.time()
        link = srv.image.link
        if srv.unit_id and f.unit != srv.unit_id:
            link.frames_discarded += 1
            self.discarded += 1
            if self.discarded == 1 or self.discarded % DISCARD_EVENT_EVERY == 0:
                log.warning(
                    "client %s: frame for unit id %d discarded (this cell is unit %d; %d "
                    "so far on this connection)",
                    self.peer,
                    f.unit,
                    srv.unit_id,
                    self.discarded,
                )
                srv.image.event("discarded", peer=self.peer, unit_id=f.unit, count=self.discarded)
            srv.image.refresh()  # the status block's link_faults
            return None
        a = answer(f.pdu, srv.image, srv.on_failure)
        if a.exception is None:
            link.requests += 1
        else:
            link.exceptions += 1
            link.last_exception = (a.pdu[0] & 0x7F) << 8 | a.exception
            srv.refused[a.exception] = srv.refused.get(a.exception, 0) + 1
        return encode_frame(f.tid, f.unit, a.pdu)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()  # what is written is sent first

    def linger(self) -> None:
        """Half-close (the answers written go out, then a FIN), drop what comes in,
        close after LINGER_S or at the client's own FIN."""
        t = self.transport
        if t is None or t.is_closing():
            return
        self.lingering = True
        if t.can_write_eof():
            t.write_eof()
            self.server.loop.call_later(LINGER_S, t.close)
        else:
            t.close()


class _Server:
    """The connections of one listening socket, and their limits."""

    def __init__(
        self,
        image: RegisterImage,
        section: ModbusSection,
        on_clients: Callable[[int, str], None],
        on_failure: Callable[[Exception], None],
    ) -> None:
        self.loop = asyncio.get_running_loop()
        self.image = image
        self.unit_id = section.unit_id
        self.allow = frozenset(section.allow)
        self.max_connections = section.max_connections
        self.idle_timeout_s = section.idle_timeout_s
        self.on_clients = on_clients
        self.on_failure = on_failure
        #: the connections served (accepted, not yet lost)
        self.conns: list[_Connection] = []
        #: exception responses sent, by code
        self.refused: dict[int, int] = {}
        #: connections half-closed after a malformed frame, not yet gone
        self.lingering: set[_Connection] = set()
        image.link.max_connections = section.max_connections
        image.link.idle_timeout_s = section.idle_timeout_s

    def accept(self, c: _Connection, ip: str) -> None:
        link = self.image.link
        if self.allow and ip not in self.allow:
            log.warning("client %s refused: not in modbus.allow", c.peer)
            link.refused_allow += 1
            self.image.event("refused", peer=c.peer, reason="allow")
            self.image.refresh()
            c.close()
            return
        if len(self.conns) >= self.max_connections:
            oldest = min(self.conns, key=lambda x: x.last_request)
            idle_s = self.loop.time() - oldest.last_request
            log.warning(
                "client %s: %d connections (modbus.max_connections): %s, idle %.1f s, gives way",
                c.peer,
                len(self.conns),
                oldest.peer,
                idle_s,
            )
            link.closed_displaced += 1
            self.image.event(
                "closed", peer=oldest.peer, reason="displaced", detail=f"by {c.peer}"
            )  # fmt: skip
            self._drop(oldest)
            self.image.refresh()
        self.conns.append(c)
        c.counted = True
        self.on_clients(+1, c.peer)

    def _drop(self, c: _Connection, linger: bool = False) -> None:
        """Close ``c`` (``linger``: :meth:`_Connection.linger`) and stop counting it now
        (its connection_lost comes later)."""
        if c in self.conns:
            self.conns.remove(c)
        if c.counted:
            c.counted = False
            self.on_clients(-1, c.peer)
        if linger:
            c.linger()
            self.lingering.add(c)
        else:
            c.close()

    def forget(self, c: _Connection) -> None:
        self.lingering.discard(c)
        if c in self.conns:
            self.conns.remove(c)
        if c.counted:
            c.counted = False
            self.on_clients(-1, c.peer)

    def close_malformed(self, c: _Connection, why: str) -> None:
        n = self.image.link.closed_malformed + 1
        if n <= LOG_FIRST_CLOSES or n % LOG_CLOSE_EVERY == 0:
            log.warning(
                "client %s: %s: connection closed (%d so far%s)",
                c.peer,
                why,
                n,
                f"; only every {LOG_CLOSE_EVERY}th is logged" if n >= LOG_FIRST_CLOSES else "",
            )
        self.image.link.closed_malformed = n
        self.image.event("closed", peer=c.peer, reason="malformed", detail=why)
        self._drop(c, linger=True)
        self.image.refresh()

    def sweep_idle(self) -> None:
        """Close the connections without a whole request for ``idle_timeout_s``."""
        if not self.idle_timeout_s:
            return
        now = self.loop.time()
        for c in [c for c in self.conns if now - c.last_request >= self.idle_timeout_s]:
            log.info(
                "client %s: no whole request for %.1f s (modbus.idle_timeout_s): closed",
                c.peer,
                now - c.last_request,
            )
            self.image.link.closed_idle += 1
            self.image.event(
                "closed", peer=c.peer, reason="idle",
                detail=f"{c.reader.pending} bytes of a frame pending",
            )  # fmt: skip
            self._drop(c)
            self.image.refresh()

    def close_all(self) -> None:
        for c in list(self.conns):
            self._drop(c)
        for c in list(self.lingering):
            c.close()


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
        self._server: _Server | None = None
        self._stopped: asyncio.Event | None = None
        self._frame_lock = threading.Lock()
        self._pending_frame: FrameUpdate | None = None

    # -- life ------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Listen (SinkError naming the address if that is impossible)."""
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
            "Modbus TCP server on %s:%d (unit id %s, word order %s, queue %d, at most %d "
            "connections, idle timeout %s)",
            self.address[0],
            self.address[1],
            self.section.unit_id or "any",
            self.section.word_order,
            self.section.queue_depth,
            self.section.max_connections,
            f"{self.section.idle_timeout_s:g} s" if self.section.idle_timeout_s else "none",
        )

    async def _serve(self, ready: threading.Event, failure: list[BaseException]) -> None:
        s = self.section
        self._stopped = asyncio.Event()
        loop = asyncio.get_running_loop()
        conns = _Server(self.image, s, self._on_clients, self._on_failure)
        self._server = conns
        try:
            listener = await loop.create_server(
                lambda: _Connection(conns), s.bind, s.port, reuse_address=True
            )
        except OSError as e:
            failure.append(e)
            ready.set()
            return
        if listener.sockets:
            name = listener.sockets[0].getsockname()
            self.address = (str(name[0]), int(name[1]))
        ready.set()
        beat = asyncio.create_task(self._heartbeat(s.heartbeat_period_s))
        sweep = asyncio.create_task(self._sweep(conns))
        try:
            await self._stopped.wait()
        finally:
            beat.cancel()
            sweep.cancel()
            listener.close()
            conns.close_all()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(listener.wait_closed(), 2.0)

    async def _sweep(self, conns: _Server) -> None:
        """The idle timeout, checked a few times per timeout (at most every second)."""
        period = min(1.0, self.section.idle_timeout_s / 4) or 1.0
        while True:
            await asyncio.sleep(period)
            try:
                conns.sweep_idle()
            except Exception:  # the server must go on
                self.callback_errors += 1
                log.exception("modbus: idle sweep failed")

    def _on_failure(self, e: Exception) -> None:
        self.callback_errors += 1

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

    def camera_state(
        self, state: CameraState, faults: int = 0, fault: CameraFault | None = None
    ) -> None:
        """What the start-up knows of the camera before the loop runs (absent and
        retried, or open) and the cause of its last failed open: the health and camera
        blocks show it (from any thread)."""
        self._call(lambda: self.image.set_camera(state, faults, fault))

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
        return dict(self._server.refused) if self._server else {}
