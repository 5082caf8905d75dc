"""The Modbus register map, as data: every block, field, bit and code the PLC sees.

This module is the one definition. The server and the client encode from it, the
commissioning tool (``tofcell plc``) and the tests decode with it, and
``docs/registers.md`` and the CSV for PLC engineers (``tofcell registers``) are
written from it, so none of them can disagree.

Addressing, stated once: an ``address`` here is the 0-based protocol address that
goes into the request (PDU). The same registers are readable as holding registers
(FC03, the "4xxxx" name is 40001 + address) and as input registers (FC04, 30001 +
address). Only the ``ack`` and ``commands`` blocks are writable (FC06, FC16, as
holding registers). A request that touches an address outside the blocks, or writes
outside the writable blocks, gets exception 02 (illegal data address); a write of a
value a field does not accept gets exception 03 (illegal data value).

Values are integers in fixed units (the unit is in the field's name and its
``unit``): mm, mm/s, 0.1 deg, 0.01 deg, ms, permille. A 32-bit value takes two
registers; their order is configurable (:class:`WordOrder`): ABCD (high word first,
the default) or CDAB (low word first, for PLCs that swap words). A value outside its
type's range is saturated and the record's ``CLAMPED`` flag is set.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from tofcell.app.reasons import Reason

#: the layout's version (status register ``protocol_version``): changes whenever an
#: address, type or meaning changes (2: results in doubt: the RESULTS_IN_DOUBT bit,
#: the CAMERA_MOVED result flag, results_flagged and results_withheld, and fault
#: CAMERA_MOVED latched until a new calibration; 3: the health block from address 40,
#: new registers only: every address before stays; 4: the word-order check block
#: (32-35), the status block's link_faults (30-31) and the link block at 400, new
#: registers only; 5: the camera block (36-39): the camera's fault cause, its latest
#: one and its reconnects, new registers only)
PROTOCOL_VERSION = 5

#: registers one read request may ask for (Modbus: 125)
MAX_READ_COUNT = 125


class WordOrder(enum.StrEnum):
    """Order of the two registers of a 32-bit value."""

    #: high word first (big-endian words): value 0x11223344 -> [0x1122, 0x3344]
    ABCD = "ABCD"
    #: low word first (swapped words): 0x11223344 -> [0x3344, 0x1122]
    CDAB = "CDAB"


class RegType(enum.StrEnum):
    """Type of a field: 16 or 32 bits, signed (two's complement) or not; or an IEEE 754
    single (float32), carried here as its 32-bit pattern (:func:`f32_bits`)."""

    U16 = "uint16"
    I16 = "int16"
    U32 = "uint32"
    I32 = "int32"
    F32 = "float32"

    @property
    def n_regs(self) -> int:
        """Registers the value takes."""
        return 2 if self in (RegType.U32, RegType.I32, RegType.F32) else 1

    @property
    def lo(self) -> int:
        return -(1 << (16 * self.n_regs - 1)) if self in (RegType.I16, RegType.I32) else 0

    @property
    def hi(self) -> int:
        bits = 16 * self.n_regs
        return (1 << (bits - 1)) - 1 if self in (RegType.I16, RegType.I32) else (1 << bits) - 1


class StatusBit(enum.IntFlag):
    """Bits of the status register ``status_bits``."""

    #: a camera frame arrived within ``modbus.camera_timeout_s``
    CAMERA_OK = 1 << 0
    #: the pipeline runs with a belt calibration (clear while calibrating at start)
    CALIBRATED = 1 << 1
    #: a tool model is loaded (results carry class ids)
    MODEL_LOADED = 1 << 2
    #: every other output (MCAP log, results file) took every event since the last status
    LOGGING_OK = 1 << 3
    #: the belt speed in use is at least ``modbus.belt_moving_min_mm_s``
    BELT_MOVING = 1 << 4
    #: the last drift check found the belt away from the calibration (camera moved?);
    #: follows each check (RESULTS_IN_DOUBT latches)
    CALIBRATION_DRIFT = 1 << 5
    #: ``fault_code`` is not 0
    FAULT = 1 << 6
    #: a result was lost to a full queue since the last reset (latched; see
    #: ``overrun_count``)
    OVERRUN = 1 << 7
    #: the result block holds a result not yet acknowledged (as ``result_valid``)
    RESULT_VALID = 1 << 8
    #: the belt speed in use is the PLC's (command block), not the measured one
    BELT_SPEED_FROM_PLC = 1 << 9
    #: the drift check confirmed that the camera moved: every result since is in doubt
    #: (flag CAMERA_MOVED; withheld unless runner.results_in_doubt = "publish") until
    #: the cell is calibrated again (latched: a restart of tofcell run with a new
    #: calibration; no command clears it)
    RESULTS_IN_DOUBT = 1 << 10


class FaultCode(enum.IntEnum):
    """Values of the status register ``fault_code`` (the most severe one present)."""

    NONE = 0
    #: no camera frame for ``modbus.camera_timeout_s``
    NO_FRAMES = 1
    #: the drift check says the camera moved: recalibrate (latched with
    #: RESULTS_IN_DOUBT until a new calibration)
    CAMERA_MOVED = 2
    #: the process is starting (no calibration yet) or stopping
    NOT_RUNNING = 3


class CameraCode(enum.IntEnum):
    """Values of the health register ``camera_state`` (the names of
    :class:`~tofcell.app.records.CameraState`)."""

    #: not opened yet: the process is starting
    NOT_OPEN = 0
    #: open, and frames arrive (within ``modbus.camera_timeout_s``)
    OPEN = 1
    #: open, but no frame within ``modbus.camera_timeout_s``
    NO_FRAMES = 2
    #: did not open at start: retried with back-off (``camera.retry_s``)
    ABSENT = 3


class CameraFaultCode(enum.IntEnum):
    """Values of the camera registers ``camera_fault`` and ``camera_last_fault``: why
    the camera gives no frames, as its backend knows it (the names of
    :class:`~tofcell.hw.faults.FaultCause`). The simulator and a recording know no
    causes: 0."""

    #: no fault known (frames come, or a source that knows no causes)
    NONE = 0
    #: the camera went away while open (USB: ENODEV) and is not back
    UNPLUGGED = 1
    #: the camera is not on the bus
    ABSENT = 2
    #: the machine has no USB bus at all
    NO_USB_BUS = 3
    #: the camera is there but the process may not open it: install the udev rule
    #: (/etc/udev/rules.d/70-tofcell-camera.rules: ``tofcell install-service``)
    NO_PERMISSION = 4
    #: the library the camera's backend needs is missing (libusb)
    NO_DRIVER = 5
    #: another process or driver holds the camera
    BUSY = 6
    #: an endpoint stalled: halt cleared, the frame in progress dropped
    STALLED = 7
    #: no frame within the grab's timeout (stream still open)
    TIMEOUT = 8
    #: the camera sent nothing for 2 s: closed and opened again
    NOT_STREAMING = 9
    #: a payload of the wrong length, a bad header or the error bit: frame dropped
    BAD_PAYLOAD = 10
    #: the camera refuses the stream its profile asks for (format, size, intrinsics)
    REFUSED = 11
    #: any other device error
    IO = 12


#: a signed health register whose value was not measured (a drift component without
#: belt edges to compare)
NOT_MEASURED_I16 = -32768


class ResultFlag(enum.IntFlag):
    """Bits of the result register ``flags``."""

    #: the object is a box (the cuboid test held in most of its whole views)
    BOX = 1 << 0
    #: the object was never seen whole (its size is a lower bound)
    TRUNCATED = 1 << 1
    #: the class comes from a loaded model (else ``class_id`` is -1)
    CLASSIFIED = 1 << 2
    #: a value was outside its register's range and was saturated
    CLAMPED = 1 << 3
    #: in doubt: the drift check had confirmed that the camera moved (status bit
    #: RESULTS_IN_DOUBT): position and size may be wrong; only published with
    #: runner.results_in_doubt = "publish"
    CAMERA_MOVED = 1 << 4


class LiveFlag(enum.IntFlag):
    """Bits of a live-table slot's ``flags``."""

    #: the track was seen whole and consistent (it will give a result)
    CONFIRMED = 1 << 0
    #: its last view passed the cuboid test
    BOX = 1 << 1


class Command(enum.IntEnum):
    """Values the PLC may write to the command register ``command``."""

    #: nothing (accepted, no effect)
    NONE = 0
    #: clear the overrun counter and the latched OVERRUN bit (not RESULTS_IN_DOUBT:
    #: a moved camera needs a new calibration)
    RESET_COUNTERS = 1
    #: check the belt against the calibration on the next frame (result in
    #: ``calibration_checks``, ``drift_offset_0p1mm``, ``drift_tilt_0p01deg``)
    CHECK_CALIBRATION = 2


@dataclass(frozen=True)
class Field:
    """One value of a block."""

    name: str
    #: registers from the start of the block (or of the slot)
    offset: int
    type: RegType
    #: the unit of one count ("mm", "0.1 deg", "bits", "count", "-")
    unit: str
    doc: str
    #: the values a write may set (writable blocks only): inclusive range
    write_range: tuple[int, int] | None = None

    @property
    def count(self) -> int:
        return self.type.n_regs


@dataclass(frozen=True)
class Block:
    """A contiguous run of registers; ``slots`` > 1 repeats the fields ``slots`` times,
    ``slot_size`` registers apart."""

    name: str
    base: int
    fields: tuple[Field, ...]
    writable: bool
    doc: str
    slots: int = 1

    @property
    def slot_size(self) -> int:
        last = self.fields[-1]
        return last.offset + last.count

    @property
    def size(self) -> int:
        """Registers of the whole block."""
        return self.slot_size * self.slots

    @property
    def end(self) -> int:
        """One past the last address."""
        return self.base + self.size

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"block {self.name} has no field {name!r}")

    def address(self, name: str, slot: int = 0) -> int:
        """The protocol address of field ``name`` (in slot ``slot``)."""
        if not 0 <= slot < self.slots:
            raise IndexError(f"block {self.name}: slot {slot} of {self.slots}")
        return self.base + slot * self.slot_size + self.field(name).offset


def _fields(
    *rows: tuple[str, RegType, str, str] | tuple[str, RegType, str, str, tuple[int, int]],
) -> tuple[Field, ...]:
    """Fields laid out one after the other from offset 0."""
    out, offset = [], 0
    for row in rows:
        name, tp, unit, doc = row[:4]
        rng = row[4] if len(row) == 5 else None
        out.append(Field(name, offset, tp, unit, doc, rng))
        offset += tp.n_regs
    return tuple(out)


U16, I16, U32, I32, F32 = RegType.U16, RegType.I16, RegType.U32, RegType.I32, RegType.F32

STATUS = Block(
    "status",
    0,
    _fields(
        ("protocol_version", U16, "-", f"layout version of this map ({PROTOCOL_VERSION})"),
        ("status_bits", U16, "bits", "StatusBit: camera ok, calibrated, model, ..."),
        ("fault_code", U16, "-", "FaultCode: 0 none; else the most severe fault"),
        (
            "heartbeat",
            U16,
            "count",
            "advances every modbus.heartbeat_period_s (default 50 ms, 20 Hz; >= 10 Hz) "
            "while the process lives; wraps 65535 -> 0; stale: unchanged for 1000 ms",
        ),
        ("frame_counter", U32, "count", "camera frames processed (advances only with frames)"),
        (
            "camera_time_ms",
            U32,
            "ms",
            "camera clock of the last frame (wraps); the clock "
            "of a result's t_last_ms: age = camera_time_ms - t_last_ms (mod 2^32)",
        ),
        ("belt_speed_mm_s", I16, "mm/s", "belt speed in use (measured, or the PLC's)"),
        ("objects_in_view", U16, "count", "objects the pipeline found in the last frame"),
        ("queue_depth", U16, "count", "results waiting, the presented one included"),
        ("queue_capacity", U16, "count", "results the queue holds (modbus.queue_depth)"),
        ("overrun_count", U32, "count", "results lost to a full queue since the last reset"),
        ("last_result_id", U32, "-", "id of the newest result produced (0: none yet)"),
        ("acked_result_id", U32, "-", "id of the last result the PLC acknowledged (0: none)"),
        ("clients", U16, "count", "Modbus clients connected now"),
        ("calibration_checks", U16, "count", "drift checks done (wraps)"),
        ("drift_offset_0p1mm", I16, "0.1 mm", "belt offset from the calibration at the last check"),
        ("drift_tilt_0p01deg", I16, "0.01 deg", "belt tilt from the calibration at the last check"),
        ("uptime_s", U32, "s", "seconds since the process started"),
        ("frames_lost", U32, "count", "frames bad, timed out or never delivered"),
        (
            "results_flagged",
            U32,
            "count",
            "results in doubt (flag CAMERA_MOVED) in this run, withheld or not",
        ),
        (
            "results_withheld",
            U32,
            "count",
            "results in doubt not published to the PLC (runner.results_in_doubt = "
            '"withhold"): they take no result_id',
        ),
        (
            "link_faults",
            U32,
            "count",
            "Modbus link faults since the start: frames discarded (unit id not served), "
            "connections closed as malformed, idle or displaced, clients refused (the "
            "link block from 400 tells which)",
        ),
    ),
    writable=False,
    doc="health and counters; read it every PLC cycle (the heartbeat shows the process lives)",
)

#: the fixed values of the word-order check block: a PLC reads them first and compares
WORD_ORDER_PATTERN = 0x12345678
FLOAT_PATTERN = 1234.5

CHECK = Block(
    "check",
    32,
    _fields(
        (
            "word_order_check",
            U32,
            "-",
            f"always 0x{WORD_ORDER_PATTERN:08X} ({WORD_ORDER_PATTERN}): read as "
            f"0x{WORD_ORDER_PATTERN & 0xFFFF:04X}{WORD_ORDER_PATTERN >> 16:04X} the words are "
            "swapped (modbus.word_order)",
        ),
        (
            "float_check",
            F32,
            "-",
            f"always {FLOAT_PATTERN} as an IEEE 754 float32 (0x449A5000), in the same word "
            "order; no other field is a float",
        ),
    ),
    writable=False,
    doc="fixed values to check the word order and the float decoding against before "
    "trusting any 32-bit value",
)

CAMERA = Block(
    "camera",
    36,
    _fields(
        (
            "camera_fault",
            U16,
            "-",
            "CameraFaultCode: why the camera gives no frames while CAMERA_OK is clear "
            "(1 unplugged, 2 absent, 4 no permission, 9 not streaming, ...); 0 while "
            "frames come or no cause is known",
        ),
        (
            "camera_last_fault",
            U16,
            "-",
            "CameraFaultCode of the camera's latest fault since the process started, "
            "kept after it passed (a stall, a dropped payload, an unplug ended by a "
            "replug); 0: none",
        ),
        (
            "camera_reconnects",
            U32,
            "count",
            "times the camera was opened again after a fault since the process started",
        ),
    ),
    writable=False,
    doc="the camera's fault and its cause (read with the status block: 0-39 is one "
    "request); updated at each status interval and at start",
)

#: the percentiles of the health block (frame_p50_us, ...)
PERCENTILES = (50, 95, 99)

HEALTH = Block(
    "health",
    40,
    _fields(
        (
            "status_counter",
            U32,
            "count",
            "frame counter of the status interval this block shows (0: none yet; the "
            "log's /cell/status record with this counter holds the same figures)",
        ),
        ("fps_0p01", U16, "0.01 fps", "frames processed per second over the status interval"),
        *(
            (
                f"frame_p{p}_us",
                U32,
                "us",
                f"p{p} of the loop's time per frame over the status interval (pipeline, "
                "tracker, the sinks' calls; not the wait for the camera)",
            )
            for p in PERCENTILES
        ),
        *(
            (
                f"latency_p{p}_us",
                U32,
                "us",
                f"p{p} of the latency from a frame's arrival on the host to its results "
                "handed to the outputs (the capture queue's wait included)",
            )
            for p in PERCENTILES
        ),
        *(
            (
                f"frames_{r.value}",
                U32,
                "count",
                f"frames lost or unusable in this run, reason {r.value}",
            )
            for r in Reason
        ),
        ("capture_queue_depth", U16, "count", "frames in the capture queue now"),
        ("capture_queue_capacity", U16, "count", "frames the capture queue holds"),
        ("log_queue_depth", U16, "count", "events in the MCAP log's queue now"),
        ("log_queue_capacity", U16, "count", "events the MCAP log's queue holds (0: no log)"),
        (
            "sink_queue_max_permille",
            U16,
            "0.001",
            "the fullest output queue now (any sink), share of its capacity",
        ),
        ("sink_drops", U32, "count", "events the outputs dropped (full queues) in this run"),
        ("log_written_mb", U32, "MB", "MB (10^6 bytes) the MCAP log wrote in this run"),
        ("log_faults", U32, "count", "the MCAP log's faults (open, write, complete) in this run"),
        ("camera_state", U16, "-", "CameraCode: 0 not open, 1 open, 2 no frames, 3 absent"),
        (
            "camera_faults",
            U32,
            "count",
            "failed opens at start, timeouts and bad frames since the process started",
        ),
        (
            "drift_lateral_0p1mm",
            I16,
            "0.1 mm",
            f"camera's move across the belt at the last check ({NOT_MEASURED_I16}: no edge)",
        ),
        (
            "drift_yaw_0p01deg",
            I16,
            "0.01 deg",
            f"camera's turn about the belt normal at the last check ({NOT_MEASURED_I16}: no edge)",
        ),
        ("connections", U32, "count", "Modbus connections accepted since the process started"),
    ),
    writable=False,
    doc="the cell's health for the technician (`tofcell status`): percentiles, losses "
    "by reason, queues, outputs, camera; updated at each status interval",
)

RESULT = Block(
    "result",
    100,
    _fields(
        ("result_valid", U16, "-", "1: the record below is a result not yet acknowledged; 0: none"),
        (
            "result_id",
            U32,
            "-",
            "monotonic from 1, never reused while the process lives; a "
            "gap means results were lost (overrun_count)",
        ),
        ("track_id", U32, "-", "the tracker's id of the object"),
        ("class_id", I16, "-", "0 unknown, 1 box, >= 2 a taught tool; -1 no model loaded"),
        ("confidence_permille", U16, "0.001", "confidence of the class (0-1000)"),
        ("length_mm", U16, "mm", "longer side of the footprint"),
        ("width_mm", U16, "mm", "shorter side of the footprint"),
        ("height_mm", U16, "mm", "top above the belt"),
        ("volume_cm3", U32, "cm3", "L x W x H of a box; the height grid's volume otherwise"),
        ("x_mm", I32, "mm", "centre along the belt (belt frame, downstream +) at t_last_ms"),
        ("y_mm", I32, "mm", "centre across the belt (belt frame) at t_last_ms"),
        ("yaw_0p1deg", I16, "0.1 deg", "length axis from belt x, (-900, 900]"),
        ("heading_0p1deg", I16, "0.1 deg", "direction of motion from belt x"),
        ("speed_mm_s", I16, "mm/s", "the object's speed"),
        ("t_last_ms", U32, "ms", "camera clock when last seen (see camera_time_ms)"),
        ("quality_permille", U16, "0.001", "measurement quality (0-1000)"),
        ("flags", U16, "bits", "ResultFlag: box, truncated, classified, clamped, camera moved"),
        ("n_frames", U16, "count", "frames the object was seen in"),
    ),
    writable=False,
    doc="the head of the result queue, one consistent record per read; acknowledge it "
    "by writing its result_id to ack_result_id",
)

ACK = Block(
    "ack",
    200,
    _fields(
        (
            "ack_result_id",
            U32,
            "-",
            "write the result_id taken (both registers, FC16): the "
            "next result is then presented; reads back the last id acknowledged",
            (1, U32.hi),
        ),
    ),
    writable=True,
    doc="the handshake: the only way a result leaves the queue",
)

COMMANDS = Block(
    "commands",
    210,
    _fields(
        (
            "command",
            U16,
            "-",
            "Command: 1 reset counters, 2 check the calibration; reads "
            "back the last command accepted",
            (0, max(Command)),
        ),
        (
            "belt_speed_override",
            U16,
            "-",
            "1: use belt_speed_plc_mm_s instead of the measured belt speed; 0: measured",
            (0, 1),
        ),
        ("belt_speed_plc_mm_s", I16, "mm/s", "the belt speed from the PLC", (-5000, 5000)),
    ),
    writable=True,
    doc="what the PLC may ask of the cell",
)

#: slots of the live table
LIVE_SLOTS = 8

LIVE = Block(
    "live",
    300,
    _fields(
        ("live_count", U16, "count", f"slots in use (the first ones; at most {LIVE_SLOTS})"),
        ("live_frame_counter", U32, "count", "the frame the table shows"),
    ),
    writable=False,
    doc="header of the objects in view now",
)

LIVE_SLOT = Block(
    "live_slot",
    LIVE.end,
    _fields(
        ("track_id", U32, "-", "the tracker's id (its result carries the same track_id)"),
        ("x_mm", I32, "mm", "centre along the belt in this frame"),
        ("y_mm", I32, "mm", "centre across the belt in this frame"),
        ("length_mm", U16, "mm", "longer side of the footprint in this frame"),
        ("width_mm", U16, "mm", "shorter side"),
        ("height_mm", U16, "mm", "top above the belt"),
        ("yaw_0p1deg", I16, "0.1 deg", "length axis from belt x"),
        ("flags", U16, "bits", "LiveFlag: confirmed, box"),
    ),
    writable=False,
    doc="one object in view, nearest the downstream end first",
    slots=LIVE_SLOTS,
)

LINK = Block(
    "link",
    400,
    _fields(
        ("requests", U32, "count", "requests answered with a normal response since the start"),
        (
            "exceptions",
            U32,
            "count",
            "requests answered with an exception response (01-04) since the start",
        ),
        (
            "last_exception",
            U16,
            "-",
            "the last exception sent: function code x 256 + exception code (0: none yet)",
        ),
        (
            "frames_discarded",
            U32,
            "count",
            "whole frames for a unit id the cell does not serve (modbus.unit_id): dropped "
            "unanswered, the connection goes on",
        ),
        (
            "closed_malformed",
            U32,
            "count",
            "connections closed on a frame that cannot be trusted (protocol id not 0, "
            "MBAP length outside 2..254, bytes that are not Modbus)",
        ),
        (
            "closed_idle",
            U32,
            "count",
            "connections closed after modbus.idle_timeout_s without a whole request",
        ),
        (
            "closed_displaced",
            U32,
            "count",
            "connections that gave way to a new one at modbus.max_connections (the one "
            "idle longest)",
        ),
        ("refused_allow", U32, "count", "connections refused: the client is not in modbus.allow"),
        ("max_connections", U16, "count", "modbus.max_connections"),
        ("idle_timeout_s", U16, "s", "modbus.idle_timeout_s, rounded (0: no idle timeout)"),
    ),
    writable=False,
    doc="the Modbus link's own counters: requests, exceptions, frames discarded, "
    "connections closed and why",
)

#: every block, in address order
BLOCKS: tuple[Block, ...] = (
    STATUS,
    CHECK,
    CAMERA,
    HEALTH,
    RESULT,
    ACK,
    COMMANDS,
    LIVE,
    LIVE_SLOT,
    LINK,
)

#: one past the highest address of the map
MAP_END = max(b.end for b in BLOCKS)


def _check_map() -> None:
    """The map's own invariants (at import: a wrong edit fails at once)."""
    last = 0
    for b in BLOCKS:
        if b.base < last:
            raise AssertionError(f"block {b.name} overlaps the block before it")
        last = b.end
        if b.writable != all(f.write_range is not None for f in b.fields):
            raise AssertionError(f"block {b.name}: every writable field needs a write range")
    for b in (STATUS, CHECK, CAMERA, HEALTH, RESULT, ACK, COMMANDS, LINK):
        if b.size > MAX_READ_COUNT:
            raise AssertionError(f"block {b.name} does not fit one read")
    if LIVE.size + LIVE_SLOT.size > MAX_READ_COUNT:
        raise AssertionError("the live table does not fit one read")


_check_map()


def block_at(address: int) -> Block | None:
    """The block that holds ``address`` (None: not in the map)."""
    for b in BLOCKS:
        if b.base <= address < b.end:
            return b
    return None


# -- encoding ------------------------------------------------------------------------


def f32_bits(x: float) -> int:
    """The IEEE 754 single-precision bit pattern of ``x`` (a float32 field's value)."""
    import struct

    return int.from_bytes(struct.pack(">f", x), "big")


def f32_of(bits: int) -> float:
    """The float32 whose bit pattern is ``bits``."""
    import struct

    return float(struct.unpack(">f", bits.to_bytes(4, "big"))[0])


def saturate(tp: RegType, value: float) -> tuple[int, bool]:
    """``value`` rounded to an integer in ``tp``'s range; True if it had to be clamped."""
    if value != value:  # NaN
        return 0, True
    if value in (float("inf"), float("-inf")):
        return (tp.hi if value > 0 else tp.lo), True
    v = round(value)
    if v < tp.lo:
        return tp.lo, True
    if v > tp.hi:
        return tp.hi, True
    return v, False


def to_registers(tp: RegType, value: int, order: WordOrder) -> list[int]:
    """The registers of ``value`` (ValueError outside ``tp``'s range)."""
    if not tp.lo <= value <= tp.hi:
        raise ValueError(f"{value} is outside {tp.value} [{tp.lo}, {tp.hi}]")
    raw = value & ((1 << (16 * tp.n_regs)) - 1)
    if tp.n_regs == 1:
        return [raw]
    hi, lo = raw >> 16, raw & 0xFFFF
    return [hi, lo] if order is WordOrder.ABCD else [lo, hi]


def from_registers(tp: RegType, regs: list[int] | tuple[int, ...], order: WordOrder) -> int:
    """The value of ``tp`` in ``regs`` (``tp.n_regs`` registers)."""
    if len(regs) != tp.n_regs:
        raise ValueError(f"{tp.value} takes {tp.n_regs} registers, got {len(regs)}")
    if tp.n_regs == 1:
        raw = regs[0]
    else:
        hi, lo = (regs[0], regs[1]) if order is WordOrder.ABCD else (regs[1], regs[0])
        raw = (hi << 16) | lo
    bits = 16 * tp.n_regs
    if tp in (RegType.I16, RegType.I32) and raw >> (bits - 1):
        raw -= 1 << bits
    return raw


def encode(block: Block, values: Mapping[str, int], order: WordOrder) -> list[int]:
    """One slot of ``block`` as registers; every field must be given."""
    missing = [f.name for f in block.fields if f.name not in values]
    extra = sorted(set(values) - {f.name for f in block.fields})
    if missing or extra:
        raise ValueError(f"block {block.name}: missing {missing}, unknown {extra}")
    regs: list[int] = []
    for f in block.fields:
        try:
            regs += to_registers(f.type, values[f.name], order)
        except ValueError as e:
            raise ValueError(f"{block.name}.{f.name}: {e}") from None
    return regs


def decode(block: Block, regs: list[int] | tuple[int, ...], order: WordOrder) -> dict[str, int]:
    """One slot of ``block`` (``block.slot_size`` registers) by field name."""
    if len(regs) != block.slot_size:
        raise ValueError(f"block {block.name}: {block.slot_size} registers, got {len(regs)}")
    return {
        f.name: from_registers(f.type, list(regs[f.offset : f.offset + f.count]), order)
        for f in block.fields
    }


# -- the documents ---------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One line of the exported map: a field (in one slot)."""

    name: str
    address: int
    count: int
    type: str
    unit: str
    access: str
    description: str
    block: str

    @property
    def holding(self) -> str:
        """The "4xxxx" name (FC03)."""
        return f"4{self.address + 1:04d}"

    @property
    def input(self) -> str:
        """The "3xxxx" name (FC04)."""
        return f"3{self.address + 1:04d}"


def rows() -> Iterator[Row]:
    """Every field of the map in address order (live slots expanded)."""
    for b in BLOCKS:
        for slot in range(b.slots):
            prefix = f"live[{slot}]." if b.slots > 1 else ""
            for f in b.fields:
                yield Row(
                    name=prefix + f.name,
                    address=b.address(f.name, slot),
                    count=f.count,
                    type=f.type.value,
                    unit=f.unit,
                    access="read/write" if b.writable else "read",
                    description=f.doc,
                    block=b.name,
                )


def _all_bits(cls: type[enum.IntFlag]) -> int:
    out = 0
    for m in cls:
        out |= int(m.value)
    return out


#: the tables of the bit and code fields: (block, field) -> enum
CODE_TABLES: dict[tuple[str, str], type[enum.Enum]] = {
    ("status", "status_bits"): StatusBit,
    ("status", "fault_code"): FaultCode,
    ("health", "camera_state"): CameraCode,
    ("camera", "camera_fault"): CameraFaultCode,
    ("camera", "camera_last_fault"): CameraFaultCode,
    ("result", "flags"): ResultFlag,
    ("live_slot", "flags"): LiveFlag,
    ("commands", "command"): Command,
}

#: ranges narrower than the field's type: (block, field) -> (min, max)
VALUE_RANGES: dict[tuple[str, str], tuple[int, int]] = {
    ("status", "protocol_version"): (PROTOCOL_VERSION, PROTOCOL_VERSION),
    ("check", "word_order_check"): (WORD_ORDER_PATTERN, WORD_ORDER_PATTERN),
    ("result", "result_valid"): (0, 1),
    ("result", "class_id"): (-1, 32767),
    ("result", "confidence_permille"): (0, 1000),
    ("result", "quality_permille"): (0, 1000),
    ("result", "yaw_0p1deg"): (-899, 900),
    ("result", "heading_0p1deg"): (-1800, 1800),
    ("live", "live_count"): (0, LIVE_SLOTS),
    ("health", "sink_queue_max_permille"): (0, 1000),
}


def value_range(block: Block, f: Field) -> tuple[str, str]:
    """The values ``f`` of ``block`` takes (min, max) as the CSV gives them: the write
    range of a writable field, the bits or codes a table defines, a range narrower than
    the type where the field has one, else the type's range."""
    key = (block.name, f.name)
    if f.write_range is not None:
        lo, hi = f.write_range
    elif key in CODE_TABLES:
        cls = CODE_TABLES[key]
        if issubclass(cls, enum.IntFlag):
            lo, hi = 0, _all_bits(cls)
        else:
            lo, hi = 0, max(int(m.value) for m in cls)
    elif key in VALUE_RANGES:
        lo, hi = VALUE_RANGES[key]
    elif f.type is RegType.F32:
        return (str(FLOAT_PATTERN), str(FLOAT_PATTERN)) if f.name == "float_check" else ("", "")
    else:
        lo, hi = f.type.lo, f.type.hi
    return str(lo), str(hi)


CSV_COLUMNS = (
    "name",
    "address",
    "holding",
    "input",
    "count",
    "type",
    "unit",
    "access",
    "min",
    "max",
    "codes",
    "description",
)


def to_csv() -> str:
    """The map as CSV (header row; ``address`` 0-based; one row per field and slot;
    ``min``/``max`` each field's range; ``codes`` the table of its bits or codes in
    the codes CSV, :func:`to_codes_csv`)."""
    import csv
    import io

    by_name = {b.name: b for b in BLOCKS}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows():
        b = by_name[r.block]
        f = b.field(r.name.split(".")[-1])
        lo, hi = value_range(b, f)
        table = CODE_TABLES.get((b.name, f.name))
        w.writerow(
            [
                r.name,
                r.address,
                r.holding,
                r.input,
                r.count,
                r.type,
                r.unit,
                r.access,
                lo,
                hi,
                table.__name__ if table else "",
                r.description,
            ]
        )
    return buf.getvalue()


CODES_COLUMNS = ("table", "register", "address", "kind", "bit", "value", "name", "meaning")


def to_codes_csv() -> str:
    """The bit and code tables as CSV (``docs/registers_codes.csv``): one row per bit
    of a bit field (``kind`` bit: ``bit`` its number, ``value`` its mask) or per value
    of a code field (``kind`` value); ``register`` and ``address`` where it is (a live
    slot's: slot 0)."""
    import csv
    import io

    by_name = {b.name: b for b in BLOCKS}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CODES_COLUMNS)
    for (block, field), cls in CODE_TABLES.items():
        b = by_name[block]
        docs = member_docs(cls)
        bits = issubclass(cls, enum.IntFlag)
        for m in cls:
            v = int(m.value)
            w.writerow(
                [
                    cls.__name__,
                    f"{block}.{field}",
                    b.address(field),
                    "bit" if bits else "value",
                    v.bit_length() - 1 if bits else "",
                    v,
                    m.name,
                    docs.get(str(m.name), ""),
                ]
            )
    return buf.getvalue()


def _enum_table(cls: type[enum.Enum], doc_of: Mapping[str, str], bits: bool) -> list[str]:
    head = "| bit | value | name | meaning |" if bits else "| value | name | meaning |"
    out = [head, "|---:|---:|---|---|" if bits else "|---:|---|---|"]
    for m in cls:
        v = int(m.value)
        meaning = doc_of.get(m.name, "")
        if bits:
            out.append(f"| {v.bit_length() - 1} | {v} | `{m.name}` | {meaning} |")
        else:
            out.append(f"| {v} | `{m.name}` | {meaning} |")
    return out


def member_docs(cls: type) -> dict[str, str]:
    """The ``#:`` comments above an enum's members, read from this module's source."""
    import inspect

    lines = inspect.getsource(cls).splitlines()
    docs: dict[str, str] = {}
    pending: list[str] = []
    for line in lines[1:]:
        s = line.strip()
        if s.startswith("#:"):
            pending.append(s[2:].strip())
        elif "=" in s and not s.startswith(("#", '"')):
            docs[s.split("=")[0].strip()] = " ".join(pending)
            pending = []
        else:
            pending = []
    return docs


def to_markdown(intro: str) -> str:
    """``docs/registers.md``: ``intro`` (the handshake and the PLC example) and the
    tables of every block, bit and code."""
    out = [intro.rstrip(), "", "## Blocks", ""]
    out += [
        "| block | addresses | 4xxxx | 3xxxx | registers | access | what |",
        "|---|---|---|---|---:|---|---|",
    ]
    for b in BLOCKS:
        access = "read/write" if b.writable else "read"
        out.append(
            f"| `{b.name}` | {b.base}-{b.end - 1} | 4{b.base + 1:04d}-4{b.end:04d} | "
            f"3{b.base + 1:04d}-3{b.end:04d} | {b.size} | {access} | {b.doc} |"
        )
    for b in BLOCKS:
        out += ["", f"## `{b.name}` ({b.base}-{b.end - 1})", "", b.doc[0].upper() + b.doc[1:] + "."]
        if b.slots > 1:
            out += [
                "",
                f"{b.slots} slots of {b.slot_size} registers: slot k starts at "
                f"{b.base} + {b.slot_size} k. The table gives slot 0.",
            ]
        out += [
            "",
            "| address | 4xxxx | name | type | unit | access | meaning |",
            "|---:|---|---|---|---|---|---|",
        ]
        for f in b.fields:
            a = b.base + f.offset
            addr = f"{a}" if f.count == 1 else f"{a}-{a + 1}"
            meaning = f.doc
            if f.write_range is not None:
                meaning += f" (accepted: {f.write_range[0]}..{f.write_range[1]})"
            out.append(
                f"| {addr} | 4{a + 1:04d} | `{f.name}` | {f.type.value} | {f.unit} | "
                f"{'read/write' if b.writable else 'read'} | {meaning} |"
            )
    for title, cls, bits in (
        ("`status_bits`: StatusBit", StatusBit, True),
        ("`fault_code`: FaultCode", FaultCode, False),
        ("`camera_state`: CameraCode", CameraCode, False),
        ("`camera_fault`, `camera_last_fault`: CameraFaultCode", CameraFaultCode, False),
        ("`flags` of a result: ResultFlag", ResultFlag, True),
        ("`flags` of a live slot: LiveFlag", LiveFlag, True),
        ("`command`: Command", Command, False),
    ):
        out += ["", f"## {title}", "", *_enum_table(cls, member_docs(cls), bits)]
    return "\n".join(out) + "\n"
