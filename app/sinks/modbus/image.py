"""The register image the server answers from, and the cell state behind it.

:class:`RegisterImage` holds every register of the map (:mod:`.registers`) as the PLC
reads them, the result queue with its handshake (:mod:`.handshake`) and the inputs of
the status block. It lives on the server's event loop (not thread-safe): the sink
hands results, frames and status over to that loop, and Modbus requests are answered
from it between those updates, so every read is a consistent snapshot.

The records that cross from the frame loop are built here too, in register units
(:func:`result_values`, :class:`FrameUpdate`, :class:`StatusUpdate`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from tofcell.app.reasons import Reason
from tofcell.app.records import CameraState, FrameReport, Result, Status
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.handshake import AckRefused, ResultQueue
from tofcell.app.sinks.modbus.registers import (
    CameraCode,
    Command,
    FaultCode,
    LiveFlag,
    RegType,
    ResultFlag,
    StatusBit,
    WordOrder,
)
from tofcell.hw.faults import CameraFault

log = logging.getLogger("tofcell.modbus")

#: ids of lost results kept for inspection (every one is logged)
LOST_KEPT = 10000

#: the values of a result record in register units, without result_valid and result_id
ResultValues = dict[str, int]


class RequestError(Exception):
    """A request the map refuses: ``code`` is the Modbus exception code."""

    ILLEGAL_ADDRESS = 2
    ILLEGAL_VALUE = 3

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


#: who hears of what happens at the PLC interface (the MCAP log's /cell/plc)
EventListener = Callable[[dict[str, object]], None]


def plc_event(listener: EventListener | None, kind: str, **fields: object) -> None:
    """Tell ``listener`` of an event at the PLC interface (``kind``: queued, lost, ack,
    command, connect, disconnect), stamped with the host time; its faults are logged."""
    if listener is not None:
        try:
            listener({"event": kind, "t_ns": time.time_ns(), **fields})
        except Exception:
            log.exception("modbus: event listener failed")


def _sat(block: rm.Block, name: str, value: float, clamped: list[str]) -> int:
    v, c = rm.saturate(block.field(name).type, value)
    if c:
        clamped.append(name)
    return v


def result_values(result: Result) -> ResultValues:
    """A result in the result block's units (saturated values set ``CLAMPED``)."""
    t = result.track
    b = rm.RESULT
    clamped: list[str] = []
    flags = ResultFlag(0)
    if t.kind == "box":
        flags |= ResultFlag.BOX
    if t.truncated:
        flags |= ResultFlag.TRUNCATED
    if result.class_id is not None:
        flags |= ResultFlag.CLASSIFIED
    if result.camera_moved:
        flags |= ResultFlag.CAMERA_MOVED
    v = {
        "track_id": _sat(b, "track_id", t.track_id, clamped),
        "class_id": -1
        if result.class_id is None
        else _sat(b, "class_id", result.class_id, clamped),
        "confidence_permille": _sat(
            b, "confidence_permille", 1000 * (result.confidence or 0.0), clamped
        ),
        "length_mm": _sat(b, "length_mm", 1000 * t.length_m, clamped),
        "width_mm": _sat(b, "width_mm", 1000 * t.width_m, clamped),
        "height_mm": _sat(b, "height_mm", 1000 * t.height_m, clamped),
        "volume_cm3": _sat(b, "volume_cm3", 1e6 * t.volume_m3, clamped),
        "x_mm": _sat(b, "x_mm", 1000 * t.x_m, clamped),
        "y_mm": _sat(b, "y_mm", 1000 * t.y_m, clamped),
        "yaw_0p1deg": _sat(b, "yaw_0p1deg", 10 * t.yaw_deg, clamped),
        "heading_0p1deg": _sat(b, "heading_0p1deg", 10 * t.heading_deg, clamped),
        "speed_mm_s": _sat(b, "speed_mm_s", 1000 * t.speed_m_s, clamped),
        "t_last_ms": (t.t_last_ns // 1_000_000) & 0xFFFFFFFF,
        "quality_permille": _sat(b, "quality_permille", 1000 * t.quality, clamped),
        "n_frames": _sat(b, "n_frames", t.n_frames, clamped),
    }
    if clamped:
        flags |= ResultFlag.CLAMPED
        log.warning(
            "track %d: %s outside the registers' range, saturated (flag CLAMPED)",
            t.track_id,
            ", ".join(clamped),
        )
    v["flags"] = int(flags)
    return v


@dataclass(frozen=True)
class FrameUpdate:
    """What one processed frame changes in the registers."""

    counter: int
    device_ns: int
    #: frames the loop processed since the sink opened (the newest frame wins the
    #: hand-over, so the count travels with it)
    frames: int
    objects_in_view: int
    belt_speed_mm_s: float
    #: live-table slots (at most LIVE_SLOTS), as the live_slot block's values
    live: tuple[dict[str, int], ...]

    @classmethod
    def of(cls, report: FrameReport, frames: int) -> FrameUpdate:
        b = rm.LIVE_SLOT
        slots = []
        for t in report.tracks[: rm.LIVE_SLOTS]:
            c: list[str] = []
            flags = (LiveFlag.CONFIRMED if t.confirmed else 0) | (LiveFlag.BOX if t.is_box else 0)
            slots.append(
                {
                    "track_id": _sat(b, "track_id", t.track_id, c),
                    "x_mm": _sat(b, "x_mm", 1000 * t.x_m, c),
                    "y_mm": _sat(b, "y_mm", 1000 * t.y_m, c),
                    "length_mm": _sat(b, "length_mm", 1000 * t.length_m, c),
                    "width_mm": _sat(b, "width_mm", 1000 * t.width_m, c),
                    "height_mm": _sat(b, "height_mm", 1000 * t.height_m, c),
                    "yaw_0p1deg": _sat(b, "yaw_0p1deg", 10 * t.yaw_deg, c),
                    "flags": int(flags),
                }
            )
        return cls(
            counter=report.frame.counter,
            device_ns=report.frame.device_ns,
            frames=frames,
            objects_in_view=len(report.found.objects),
            belt_speed_mm_s=1000 * report.belt_speed_m_s,
            live=tuple(slots),
        )


@dataclass(frozen=True)
class StatusUpdate:
    """What a status of the loop changes in the registers."""

    moved: bool
    drift_offset_mm: float
    drift_tilt_deg: float
    drift_checks: int
    frames_lost: int
    #: every other sink took every event (no drops, no errors)
    others_ok: bool
    #: results in doubt (latched until a new calibration), and the run's counts of
    #: results flagged and withheld
    in_doubt: bool = False
    results_flagged: int = 0
    results_withheld: int = 0
    #: the health block's values of this status, in register units (all of them but
    #: camera_state, camera_faults and connections, which the image keeps)
    health: dict[str, int] = dataclasses.field(default_factory=dict)
    #: the camera's timeouts and bad frames in this run
    camera_faults: int = 0
    #: the camera's fault cause now and its latest one (CameraFaultCode), its reconnects
    camera_fault: int = 0
    camera_last_fault: int = 0
    camera_reconnects: int = 0

    @classmethod
    def of(cls, status: Status, own_name: str, before: dict[str, int]) -> StatusUpdate:
        """``before``: the other sinks' drops and errors at the previous status (updated
        here): LOGGING_OK tells whether they took every event since then."""
        s = status.stats
        totals = {
            k: s.sink_drops.get(k, 0) + s.sink_errors.get(k, 0)
            for k in set(s.sink_drops) | set(s.sink_errors)
            if k != own_name
        }
        others_ok = all(v == before.get(k, 0) for k, v in totals.items())
        before.clear()
        before.update(totals)
        return cls(
            health=health_values(status),
            camera_faults=status.health.camera_faults,
            camera_fault=fault_code(status.health.camera_fault),
            camera_last_fault=fault_code(status.health.camera_last_fault),
            camera_reconnects=status.health.camera_reconnects,
            moved=status.moved,
            drift_offset_mm=status.drift.offset_mm,
            drift_tilt_deg=status.drift.tilt_deg,
            drift_checks=s.drift_checks,
            frames_lost=s.bad_frames + s.timeouts + s.dropped_frames + s.starting_frames,
            others_ok=others_ok,
            in_doubt=status.in_doubt,
            results_flagged=s.results_flagged,
            results_withheld=s.results_withheld,
        )


def fault_code(fault: CameraFault | None) -> int:
    """The register code of a camera's fault (0: none)."""
    return int(rm.CameraFaultCode[fault.cause.name]) if fault is not None else 0


#: the health fields the image fills itself (the rest come with the status)
_IMAGE_HEALTH = ("camera_state", "camera_faults", "connections")


def _us(ms: float) -> float:
    return 0.0 if math.isnan(ms) else 1000 * ms


def health_values(status: Status) -> dict[str, int]:
    """The health block of ``status`` in register units (but camera_state,
    camera_faults and connections: :meth:`RegisterImage.health_values`); saturated."""
    b = rm.HEALTH
    h, s = status.health, status.stats
    c: list[str] = []
    v = {
        "status_counter": max(status.counter, 0) & 0xFFFFFFFF,  # -1: no frame yet
        "fps_0p01": _sat(b, "fps_0p01", 100 * status.fps, c),
    }
    for p in rm.PERCENTILES:
        v[f"frame_p{p}_us"] = _sat(b, f"frame_p{p}_us", _us(getattr(h, f"frame_ms_p{p}")), c)
        v[f"latency_p{p}_us"] = _sat(b, f"latency_p{p}_us", _us(getattr(h, f"latency_ms_p{p}")), c)
    for r in Reason:
        v[f"frames_{r.value}"] = _sat(b, f"frames_{r.value}", s.reasons.get(r, 0), c)
    log_h = h.sink("mcap")
    queues = [x for x in h.sinks.values() if x.queue_size]
    fullest = max((x.queue_depth / x.queue_size for x in queues), default=0.0)
    v.update(
        capture_queue_depth=_sat(b, "capture_queue_depth", h.capture_queue_depth, c),
        capture_queue_capacity=_sat(b, "capture_queue_capacity", h.capture_queue_size, c),
        log_queue_depth=_sat(b, "log_queue_depth", log_h.queue_depth if log_h else 0, c),
        log_queue_capacity=_sat(b, "log_queue_capacity", log_h.queue_size if log_h else 0, c),
        sink_queue_max_permille=_sat(b, "sink_queue_max_permille", 1000 * fullest, c),
        sink_drops=_sat(b, "sink_drops", sum(s.sink_drops.values()), c),
        log_written_mb=_sat(
            b, "log_written_mb", (log_h.bytes_written or 0) / 1e6 if log_h else 0, c
        ),
        log_faults=_sat(b, "log_faults", (log_h.faults or 0) if log_h else 0, c),
        drift_lateral_0p1mm=_drift(b, "drift_lateral_0p1mm", 10 * status.drift.lateral_mm),
        drift_yaw_0p01deg=_drift(b, "drift_yaw_0p01deg", 100 * status.drift.yaw_deg),
    )
    return v


def _drift(block: rm.Block, name: str, value: float) -> int:
    """A drift component in register units; NaN (no belt edge) is NOT_MEASURED_I16."""
    if math.isnan(value):
        return rm.NOT_MEASURED_I16
    v, _ = rm.saturate(block.field(name).type, value)
    return max(v, rm.NOT_MEASURED_I16 + 1)


@dataclass
class LinkCounters:
    """The Modbus link's counters (the ``link`` block), kept by the server."""

    requests: int = 0
    exceptions: int = 0
    #: function code x 256 + exception code of the last exception sent
    last_exception: int = 0
    frames_discarded: int = 0
    closed_malformed: int = 0
    closed_idle: int = 0
    closed_displaced: int = 0
    refused_allow: int = 0
    max_connections: int = 0
    idle_timeout_s: float = 0.0

    @property
    def faults(self) -> int:
        """What the status block's ``link_faults`` sums."""
        return (
            self.frames_discarded
            + self.closed_malformed
            + self.closed_idle
            + self.closed_displaced
            + self.refused_allow
        )

    def values(self) -> dict[str, int]:
        b = rm.LINK
        c: list[str] = []
        return {f.name: _sat(b, f.name, getattr(self, f.name), c) for f in b.fields}


class RegisterImage:
    """Every register of the map, the result queue and the status inputs."""

    def __init__(
        self,
        queue_depth: int,
        order: WordOrder = WordOrder.ABCD,
        camera_timeout_s: float = 2.0,
        belt_moving_min_mm_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.order = WordOrder(order)
        self.queue: ResultQueue[ResultValues] = ResultQueue(queue_depth)
        self.camera_timeout_s = camera_timeout_s
        self.belt_moving_min_mm_s = belt_moving_min_mm_s
        self._clock = clock
        self._t0 = clock()
        self.regs = [0] * rm.MAP_END
        #: what the loop told: its context, the last frame, the last status
        self.running = False
        self.model_loaded = False
        self._frame: FrameUpdate | None = None
        self._frame_t = -math.inf
        self._status: StatusUpdate | None = None
        self.heartbeat = 0
        self.clients = 0
        #: connections accepted since the server started
        self.connections = 0
        #: the camera as the start-up told it (before the loop runs), and its failed
        #: opens; camera faults of the runs before this one
        self.camera = CameraState.NOT_OPEN
        self.camera_open_faults = 0
        #: the camera's fault as the start-up saw it (CameraFaultCode), and the
        #: latest fault and reconnects of the runs before this one
        self.camera_open_fault = 0
        self._camera_last_fault = 0
        self._camera_reconnects_before = 0
        self._camera_faults_before = 0
        self.ever_connected = False
        #: the connected clients' addresses ("host:port")
        self.peers: list[str] = []
        #: the command block as the PLC set it
        self.command = 0
        self.speed_override = 0
        self.speed_plc_mm_s = 0
        #: what the PLC's commands ask of the loop (the server passes them on); a check
        #: asked for before the loop runs waits for it
        self.on_check: Callable[[], None] | None = None
        self.on_belt_speed: Callable[[float | None], None] | None = None
        self.check_pending = False
        #: where the PLC's side of the story goes (the MCAP log's /cell/plc): called on
        #: the server's loop with one event record, must not block
        self.on_event: EventListener | None = None
        #: ids of the results lost to a full queue (the newest LOST_KEPT; each is logged)
        self.lost: deque[int] = deque(maxlen=LOST_KEPT)
        #: the Modbus link's counters (the server counts; the link block shows them)
        self.link = LinkCounters()
        self._put(
            rm.CHECK,
            {
                "word_order_check": rm.WORD_ORDER_PATTERN,
                "float_check": rm.f32_bits(rm.FLOAT_PATTERN),
            },
        )
        self._write_result()
        self._write_commands()
        self._write_ack()
        self._write_live()
        self.refresh()

    # -- inputs from the loop ------------------------------------------------------
    def start(self, model_loaded: bool) -> None:
        """A run starts, with its own calibration: no doubt (RESULTS_IN_DOUBT,
        CAMERA_MOVED) and no counts of it carry over from a run before."""
        self.running = True
        self.model_loaded = model_loaded
        if self._status is not None:
            self._status = dataclasses.replace(
                self._status, moved=False, in_doubt=False, results_flagged=0, results_withheld=0
            )
        self.refresh()

    def stop(self) -> None:
        self.running = False
        if self._status is not None:  # a new run counts its camera faults from 0
            self._camera_faults_before += self._status.camera_faults
            self._camera_reconnects_before += self._status.camera_reconnects
            self._camera_last_fault = self._status.camera_last_fault or self._camera_last_fault
            self._status = dataclasses.replace(
                self._status, camera_faults=0, camera_reconnects=0, camera_last_fault=0
            )
        self.refresh()

    def set_camera(
        self, state: CameraState, open_faults: int = 0, fault: CameraFault | None = None
    ) -> None:
        """The camera as the start-up sees it (absent and retried; open) with its
        failed opens so far and the cause of the last one (None: open, or no cause)."""
        self.camera = state
        self.camera_open_faults = open_faults
        self.camera_open_fault = fault_code(fault)
        if fault is not None:
            self._camera_last_fault = self.camera_open_fault
        self.refresh()

    def event(self, kind: str, **fields: object) -> None:
        """Tell the listener (the MCAP log) what happened at the PLC interface."""
        plc_event(self.on_event, kind, **fields)

    def add_result(self, values: ResultValues, result_id: int) -> None:
        """Queue a result with its id."""
        was_empty = self.queue.head is None
        q, lost = self.queue.push(values, result_id)
        self.event("queued", result_id=q.result_id, track_id=values["track_id"])
        if lost is not None:
            self.lost.append(lost.result_id)
            self.event(
                "lost", result_id=lost.result_id, track_id=lost.item["track_id"],
                overruns=self.queue.overruns,
            )  # fmt: skip
            v = lost.item
            log.warning(
                "result queue full (%d): result %d lost (track %d, class %d, %d x %d x %d mm); "
                "%d overruns since the last reset",
                self.queue.capacity,
                lost.result_id,
                v["track_id"],
                v["class_id"],
                v["length_mm"],
                v["width_mm"],
                v["height_mm"],
                self.queue.overruns,
            )
        if was_empty:
            self._write_result()
        self.refresh()

    def add_frame(self, f: FrameUpdate) -> None:
        self._frame = f
        self._frame_t = self._clock()
        self._write_live()
        self.refresh()

    def add_status(self, s: StatusUpdate) -> None:
        self._status = s
        self.refresh()

    def tick(self) -> None:
        """The heartbeat: advance it and re-evaluate what depends on time."""
        self.heartbeat = (self.heartbeat + 1) & 0xFFFF
        self.refresh()

    def set_handlers(
        self,
        on_check: Callable[[], None] | None,
        on_belt_speed: Callable[[float | None], None] | None,
    ) -> None:
        """Where the PLC's commands go; what the PLC asked before there was a loop to
        take it (the belt speed set during calibration, a check) is passed on now."""
        self.on_check, self.on_belt_speed = on_check, on_belt_speed
        if on_belt_speed is not None and self.speed_override:
            on_belt_speed(self.speed_plc_mm_s / 1000)
        if on_check is not None and self.check_pending:
            self.check_pending = False
            on_check()

    # -- the blocks ----------------------------------------------------------------
    def _put(self, block: rm.Block, values: dict[str, int], slot: int = 0) -> None:
        a = block.base + slot * block.slot_size
        self.regs[a : a + block.slot_size] = rm.encode(block, values, self.order)

    def belt_speed_mm_s(self) -> float:
        if self.speed_override:
            return float(self.speed_plc_mm_s)
        return self._frame.belt_speed_mm_s if self._frame else 0.0

    def camera_ok(self, now: float) -> bool:
        """Frames come (the loop runs and the last came within ``camera_timeout_s``)
        at ``now`` (the image's clock): one reading per refresh, so CAMERA_OK, the
        camera block's cause and the health block's camera_state agree."""
        return self.running and now - self._frame_t <= self.camera_timeout_s

    def status_values(self, now: float | None = None) -> dict[str, int]:
        now = self._clock() if now is None else now
        st, f = self._status, self._frame
        camera_ok = self.camera_ok(now)
        moved = bool(st and st.moved)
        in_doubt = bool(st and st.in_doubt)
        fault = FaultCode.NONE
        if not self.running:
            fault = FaultCode.NOT_RUNNING
        elif not camera_ok:
            fault = FaultCode.NO_FRAMES
        elif moved or in_doubt:
            fault = FaultCode.CAMERA_MOVED
        speed = self.belt_speed_mm_s()
        bits = StatusBit(0)
        for cond, bit in (
            (camera_ok, StatusBit.CAMERA_OK),
            (self.running, StatusBit.CALIBRATED),
            (self.model_loaded, StatusBit.MODEL_LOADED),
            (st is None or st.others_ok, StatusBit.LOGGING_OK),
            (abs(speed) >= self.belt_moving_min_mm_s, StatusBit.BELT_MOVING),
            (moved, StatusBit.CALIBRATION_DRIFT),
            (fault != FaultCode.NONE, StatusBit.FAULT),
            (self.queue.overruns > 0, StatusBit.OVERRUN),
            (self.queue.head is not None, StatusBit.RESULT_VALID),
            (bool(self.speed_override), StatusBit.BELT_SPEED_FROM_PLC),
            (in_doubt, StatusBit.RESULTS_IN_DOUBT),
        ):
            if cond:
                bits |= bit
        b = rm.STATUS
        c: list[str] = []
        off = st.drift_offset_mm if st else 0.0
        tilt = st.drift_tilt_deg if st else 0.0
        return {
            "protocol_version": rm.PROTOCOL_VERSION,
            "status_bits": int(bits),
            "fault_code": int(fault),
            "heartbeat": self.heartbeat,
            "frame_counter": (f.frames if f else 0) & 0xFFFFFFFF,
            "camera_time_ms": ((f.device_ns // 1_000_000) & 0xFFFFFFFF) if f else 0,
            "belt_speed_mm_s": _sat(b, "belt_speed_mm_s", speed, c),
            "objects_in_view": _sat(b, "objects_in_view", f.objects_in_view if f else 0, c),
            "queue_depth": len(self.queue),
            "queue_capacity": self.queue.capacity,
            "overrun_count": _sat(b, "overrun_count", self.queue.overruns, c),
            "last_result_id": self.queue.last_id,
            "acked_result_id": self.queue.acked_id,
            "clients": _sat(b, "clients", self.clients, c),
            "calibration_checks": (st.drift_checks if st else 0) & 0xFFFF,
            "drift_offset_0p1mm": _sat(
                b, "drift_offset_0p1mm", 0.0 if math.isnan(off) else 10 * off, c
            ),
            "drift_tilt_0p01deg": _sat(
                b, "drift_tilt_0p01deg", 0.0 if math.isnan(tilt) else 100 * tilt, c
            ),
            "uptime_s": _sat(b, "uptime_s", now - self._t0, c),
            "frames_lost": _sat(b, "frames_lost", st.frames_lost if st else 0, c),
            "results_flagged": _sat(b, "results_flagged", st.results_flagged if st else 0, c),
            "results_withheld": _sat(b, "results_withheld", st.results_withheld if st else 0, c),
            "link_faults": _sat(b, "link_faults", self.link.faults, c),
        }

    def camera_code(self, now: float | None = None) -> CameraCode:
        """The camera's state at ``now`` (default: the clock now): while the loop runs,
        open or no frames (by ``camera_timeout_s``); before, what the start-up told."""
        if self.running:
            fresh = self.camera_ok(self._clock() if now is None else now)
            return CameraCode.OPEN if fresh else CameraCode.NO_FRAMES
        if self.camera is CameraState.OPEN:
            return CameraCode.OPEN
        return CameraCode[self.camera.name]

    def health_values(self, now: float | None = None) -> dict[str, int]:
        """The health block: the last status's values, with the camera and the
        connections as the image knows them now (zeros before the first status)."""
        st = self._status
        b = rm.HEALTH
        if st is not None and st.health:
            v = dict(st.health)
        else:
            v = {f.name: 0 for f in b.fields if f.name not in _IMAGE_HEALTH}
            v["drift_lateral_0p1mm"] = v["drift_yaw_0p01deg"] = rm.NOT_MEASURED_I16
        faults = self.camera_open_faults + self._camera_faults_before
        faults += st.camera_faults if st else 0
        c: list[str] = []
        v["camera_state"] = int(self.camera_code(now))
        v["camera_faults"] = _sat(b, "camera_faults", faults, c)
        v["connections"] = _sat(b, "connections", self.connections, c)
        return v

    def camera_values(self, now: float | None = None) -> dict[str, int]:
        """The camera block: while the loop runs, the last status's cause while
        CAMERA_OK is clear at ``now`` (0 while frames come); before, the start-up's."""
        st = self._status
        if self.running:
            ok = self.camera_ok(self._clock() if now is None else now)
            fault = st.camera_fault if st is not None and not ok else 0
        else:
            fault = self.camera_open_fault
        last = (st.camera_last_fault if st is not None else 0) or self._camera_last_fault
        reconnects = self._camera_reconnects_before + (st.camera_reconnects if st else 0)
        c: list[str] = []
        return {
            "camera_fault": fault,
            "camera_last_fault": last,
            "camera_reconnects": _sat(rm.CAMERA, "camera_reconnects", reconnects, c),
        }

    def refresh(self) -> None:
        """Rewrite the status, camera and health blocks (and the result block's valid
        word)."""
        now = self._clock()  # one reading: the three blocks tell the same camera state
        self._put(rm.STATUS, self.status_values(now))
        self._put(rm.CAMERA, self.camera_values(now))
        self._put(rm.HEALTH, self.health_values(now))
        self._put(rm.LINK, self.link.values())

    def _write_result(self) -> None:
        head = self.queue.head
        if head is None:
            values = {f.name: 0 for f in rm.RESULT.fields}
            values["class_id"] = -1
        else:
            values = {"result_valid": 1, "result_id": head.result_id, **head.item}
        self._put(rm.RESULT, values)

    def _write_ack(self) -> None:
        self._put(rm.ACK, {"ack_result_id": self.queue.acked_id})

    def _write_commands(self) -> None:
        self._put(
            rm.COMMANDS,
            {
                "command": self.command,
                "belt_speed_override": self.speed_override,
                "belt_speed_plc_mm_s": self.speed_plc_mm_s,
            },
        )

    def _write_live(self) -> None:
        f = self._frame
        live = f.live if f else ()
        self._put(
            rm.LIVE,
            {"live_count": len(live), "live_frame_counter": (f.counter if f else 0) & 0xFFFFFFFF},
        )
        empty = {fl.name: 0 for fl in rm.LIVE_SLOT.fields}
        for k in range(rm.LIVE_SLOTS):
            self._put(rm.LIVE_SLOT, live[k] if k < len(live) else empty, k)

    # -- requests --------------------------------------------------------------------
    def read(self, address: int, count: int) -> list[int]:
        """The registers ``address .. address + count - 1`` (RequestError 02 if any is
        outside the map's blocks)."""
        if count < 1 or address < 0 or address + count > rm.MAP_END:
            raise RequestError(
                RequestError.ILLEGAL_ADDRESS, f"read {address}+{count}: outside the map"
            )
        for a in (address, address + count - 1):
            if rm.block_at(a) is None:
                raise RequestError(
                    RequestError.ILLEGAL_ADDRESS,
                    f"read {address}+{count}: address {a} is not in the map",
                )
        # a gap between blocks inside the range
        a = address
        while a < address + count:
            b = rm.block_at(a)
            if b is None:
                raise RequestError(
                    RequestError.ILLEGAL_ADDRESS,
                    f"read {address}+{count}: address {a} is not in the map",
                )
            a = b.end
        if address + count > rm.LINK.base and address < rm.LINK.end:
            self._put(rm.LINK, self.link.values())  # the counters as of this request
        return self.regs[address : address + count]

    def write(self, address: int, values: Sequence[int]) -> None:
        """Apply a write by the PLC, whole or not at all (RequestError 02: not a
        writable address; 03: a value the field does not take)."""
        n = len(values)
        b = rm.block_at(address)
        if b is None or not b.writable or address + n > b.end or n < 1:
            raise RequestError(
                RequestError.ILLEGAL_ADDRESS,
                f"write {address}+{n}: only the ack ({rm.ACK.base}-{rm.ACK.end - 1}) and "
                f"command ({rm.COMMANDS.base}-{rm.COMMANDS.end - 1}) registers are writable",
            )
        if b is rm.ACK:
            self._write_ack_request(address, values)
        else:
            self._write_command_request(address, values)

    def _write_ack_request(self, address: int, values: Sequence[int]) -> None:
        f = rm.ACK.field("ack_result_id")
        if address != rm.ACK.base or len(values) != f.count:
            raise RequestError(
                RequestError.ILLEGAL_VALUE,
                f"write {address}+{len(values)}: ack_result_id takes both registers "
                f"{rm.ACK.base}-{rm.ACK.base + 1} in one write (FC16)",
            )
        rid = rm.from_registers(RegType.U32, list(values), self.order)
        try:
            taken = self.queue.ack(rid)
        except AckRefused as e:
            raise RequestError(RequestError.ILLEGAL_VALUE, str(e)) from None
        self.event("ack", result_id=rid, taken=taken)
        if taken:
            self._write_result()
            self._write_ack()
            self.refresh()

    def _write_command_request(self, address: int, values: Sequence[int]) -> None:
        b = rm.COMMANDS
        new: dict[str, int] = {}
        for f in b.fields:
            a = b.base + f.offset
            if address <= a and a + f.count <= address + len(values):
                v = rm.from_registers(
                    f.type, list(values[a - address : a - address + f.count]), self.order
                )
                assert f.write_range is not None
                lo, hi = f.write_range
                if not lo <= v <= hi:
                    raise RequestError(
                        RequestError.ILLEGAL_VALUE, f"{f.name} = {v}: need {lo}..{hi}"
                    )
                new[f.name] = v
        if not new:
            raise RequestError(
                RequestError.ILLEGAL_VALUE, f"write {address}+{len(values)}: no whole field"
            )
        self.event("command", **new)
        if "command" in new:
            self.command = new["command"]
            if self.command == Command.RESET_COUNTERS:
                log.info("PLC command: reset counters (overruns %d -> 0)", self.queue.overruns)
                self.queue.reset_counters()
            elif self.command == Command.CHECK_CALIBRATION:
                log.info("PLC command: check the calibration")
                if self.on_check is not None:
                    self.on_check()
                else:
                    self.check_pending = True
        speed_changed = False
        if "belt_speed_override" in new and new["belt_speed_override"] != self.speed_override:
            self.speed_override = new["belt_speed_override"]
            speed_changed = True
        if "belt_speed_plc_mm_s" in new and new["belt_speed_plc_mm_s"] != self.speed_plc_mm_s:
            self.speed_plc_mm_s = new["belt_speed_plc_mm_s"]
            speed_changed = speed_changed or bool(self.speed_override)
        if speed_changed and self.on_belt_speed is not None:
            self.on_belt_speed(self.speed_plc_mm_s / 1000 if self.speed_override else None)
        self._write_commands()
        self.refresh()
