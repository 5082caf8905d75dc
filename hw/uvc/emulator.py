"""An emulated UVC depth camera behind pyusb's backend interface (``uvc://emulated``).

:class:`EmulatedDevice` is the device: its descriptors (an IAD grouping a
VideoControl interface with a camera terminal, an output terminal and a vendor
extension unit that holds the intrinsics, and two VideoStreaming interfaces, Z16
depth and Y16 amplitude, each with one uncompressed format and one frame size of the
simulated scenario), the control requests (GET_DESCRIPTOR, probe/commit with
GET_CUR/MIN/MAX/DEF, the extension unit's intrinsics (control 1) and modulation
frequency (control 2, uint32 Hz), the exposure control) and the streaming
payloads. Frames come from the simulator (:class:`~tofcell.hw.sim.cell.SimCell`):
depth as whole millimetres (0 where invalid), amplitude as 16-bit counts.

Time is the emulator's :class:`EmuClock`: virtual (nothing sleeps, a read that
would wait moves the clock on; deterministic) or, with ``realtime``, the host's.
Frame ``i`` is captured at ``i / fps`` s of the clock and ready 2 ms later; its PTS
counts a 1 GHz device clock from the device's power-on (a replug powers it on
again). A bulk device waits for its host but holds only the newest frame: a read
that comes late gets the newest captured frame, the ones between are gone.

:class:`EmulatedBackend` (``usb.backend.IBackend``) presents the device to pyusb,
so the real driver (:mod:`tofcell.hw.uvc.device`) runs unchanged. Faults on demand:
:meth:`EmulatedDevice.unplug` / :meth:`~EmulatedDevice.replug`, :meth:`~EmulatedDevice.
stop_streaming`, and per payload (or frame) probabilities in :class:`Faults`: dropped
and duplicated payloads, wrong payload lengths, FID glitches, error bits, malformed
headers, stalls, reads failing with EIO and pauses longer than a read's timeout.
The emulator records what it served (:attr:`EmulatedDevice.served`) so tests can
check what the driver delivered.
``transfer="iso"`` gives the isochronous variant's descriptors (streaming settings
1-3 with isochronous endpoints); it does not stream (see ``docs/camera.md``).
"""

from __future__ import annotations

import array
import errno
import hashlib
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import usb.backend
import usb.core

from tofcell.hw.errors import ConfigError
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import Scenario
from tofcell.hw.uvc import spec
from tofcell.hw.uvc.descriptors import Configuration, parse_configuration
from tofcell.hw.uvc.payload import make_header
from tofcell.hw.uvc.probe import StreamControl, block_length

VENDOR_ID = 0x1209
PRODUCT_ID = 0x7D01
XU_GUID = b"tofcell-intrins1"
XU_ID = 4
CAMERA_ID = 1
CLOCK_HZ = 1_000_000_000
READY_NS = 2_000_000  # capture to the first payload
DEFAULT_PAYLOAD_BYTES = 0x20000
BCD_UVC = 0x0110
DEPTH_EP, AMPLITUDE_EP = 0x81, 0x82

# libusb error codes (as pyusb's USBError carries them) with their errno
_LIBUSB = {
    errno.ETIMEDOUT: (-7, "Operation timed out"),
    errno.ENODEV: (-4, "No such device (it may have been disconnected)"),
    errno.EPIPE: (-9, "Pipe error"),
    errno.EOVERFLOW: (-8, "Overflow"),
    errno.ENOENT: (-5, "Entity not found"),
    errno.EBUSY: (-6, "Resource busy"),
    errno.EACCES: (-3, "Access denied (insufficient permissions)"),
    errno.EIO: (-1, "Input/Output Error"),
}


def usb_error(code: int) -> usb.core.USBError:
    """The USBError pyusb's libusb1 backend raises for ``errno`` ``code``."""
    lib, text = _LIBUSB[code]
    return usb.core.USBError(text, lib, code)


# -- descriptors --------------------------------------------------------------------------


def _d(kind: int, body: bytes) -> bytes:
    return bytes((2 + len(body), kind)) + body


def _cs(sub: int, body: bytes) -> bytes:
    return _d(spec.CS_INTERFACE, bytes((sub,)) + body)


def _iface(num: int, alt: int, n_ep: int, sub: int, istr: int = 0) -> bytes:
    return _d(spec.DT_INTERFACE, bytes((num, alt, n_ep, spec.CC_VIDEO, sub, 0, istr)))


def _ep(addr: int, attrs: int, mps: int, interval: int) -> bytes:
    return _d(spec.DT_ENDPOINT, struct.pack("<BBHB", addr, attrs, mps, interval))


def _vs_formats(guid: bytes, bpp: int, w: int, h: int, interval: int) -> bytes:
    fmt = _cs(spec.VS_FORMAT_UNCOMPRESSED, bytes((1, 1)) + guid + bytes((bpp, 1, 0, 0, 0, 0)))
    size = w * h * bpp // 8
    rate = size * 8 * round(1e7 / interval)
    frame = _cs(
        spec.VS_FRAME_UNCOMPRESSED,
        struct.pack("<BBHHIIII", 1, 0, w, h, rate, rate, size, interval)
        + bytes((1,))
        + struct.pack("<I", interval),
    )
    return fmt + frame


def build_configuration(
    width: int, height: int, fps: float, transfer: str = "bulk", amplitude: bool = True
) -> bytes:
    """The emulated camera's configuration descriptor (see the module)."""
    interval = round(1e7 / fps)
    streams = [(1, DEPTH_EP, spec.FORMAT_GUIDS["Z16"], 16)]
    if amplitude:
        streams.append((2, AMPLITUDE_EP, spec.FORMAT_GUIDS["Y16"], 16))
    n_if = 1 + len(streams)
    # VideoControl: header, camera terminal, extension unit, output terminal
    it = _cs(
        spec.VC_INPUT_TERMINAL,
        struct.pack("<BHBB", CAMERA_ID, 0x0201, 0, 0)
        + struct.pack("<HHHB", 0, 0, 0, 3)
        + bytes((0x08, 0, 0)),
    )
    xu = _cs(
        spec.VC_EXTENSION_UNIT, bytes((XU_ID,)) + XU_GUID + bytes((2, 1, CAMERA_ID, 1, 0x03, 0))
    )
    ot = _cs(spec.VC_OUTPUT_TERMINAL, struct.pack("<BHBBB", 3, 0x0101, 0, XU_ID, 0))
    body = it + xu + ot
    members = bytes(n for n, *_ in streams)
    header_len = 12 + len(members)
    total = header_len + len(body)
    vc_header = _cs(
        spec.VC_HEADER, struct.pack("<HHIB", BCD_UVC, total, CLOCK_HZ, len(members)) + members
    )
    vc = _iface(0, 0, 0, spec.SC_VIDEOCONTROL, 2) + vc_header + body
    vs_all = b""
    for num, ep, guid, bpp in streams:
        fmts = _vs_formats(guid, bpp, width, height, interval)
        in_header_len = 13 + 1
        head = _cs(
            spec.VS_INPUT_HEADER,
            struct.pack("<BHBBBBBB", 1, in_header_len + len(fmts), ep, 0, 3, 0, 0, 0) + bytes((0,)),
        )
        if transfer == "bulk":
            vs_all += (
                _iface(num, 0, 1, spec.SC_VIDEOSTREAMING) + head + fmts + _ep(ep, 0x02, 512, 0)
            )
        else:  # alt 0 without endpoints, then 1, 2, 3 high-bandwidth transactions
            vs_all += _iface(num, 0, 0, spec.SC_VIDEOSTREAMING) + head + fmts
            for alt, mps in ((1, 0x0400), (2, 0x0C00), (3, 0x1400)):
                vs_all += _iface(num, alt, 1, spec.SC_VIDEOSTREAMING) + _ep(ep, 0x05, mps, 1)
    iad = _d(
        spec.DT_INTERFACE_ASSOCIATION,
        bytes((0, n_if, spec.CC_VIDEO, spec.SC_VIDEO_INTERFACE_COLLECTION, 0, 2)),
    )
    rest = iad + vc + vs_all
    cfg = _d(spec.DT_CONFIGURATION, struct.pack("<HBBBBB", 9 + len(rest), n_if, 1, 0, 0x80, 250))
    return cfg + rest


def build_device_descriptor() -> bytes:
    """USB 2.0 device descriptor of a composite device with an IAD (class EF/02/01)."""
    return _d(
        spec.DT_DEVICE,
        struct.pack(
            "<HBBBBHHHBBBB", 0x0200, 0xEF, 0x02, 0x01, 64, VENDOR_ID, PRODUCT_ID, 0x0100, 1, 2, 3, 1
        ),
    )


def string_descriptor(text: str) -> bytes:
    return _d(spec.DT_STRING, text.encode("utf-16-le"))


# -- faults and time ------------------------------------------------------------------------


_DURATIONS = ("pause_ms", "unplug_every_s", "unplugged_s", "denied_s")


@dataclass
class Faults:
    """Probabilities of faults: per payload (``drop``, ``dup``, ``short``, ``fid``,
    ``err``, ``bad_header``, ``stall``), per bulk read (``eio``: the read fails with
    EIO, the device stays on the bus) and per frame (``pause``: the device sends
    nothing for ``pause_ms`` before the frame), and a schedule of unplugs. At most one
    payload fault per payload. URI form: ``drop:0.01,err:0.001,unplug_every_s:5``."""

    drop: float = 0.0
    dup: float = 0.0
    short: float = 0.0
    fid: float = 0.0
    err: float = 0.0
    bad_header: float = 0.0
    stall: float = 0.0
    #: a bulk read fails with EIO (the device stays on the bus and opens again)
    eio: float = 0.0
    pause: float = 0.0
    pause_ms: float = 500.0
    #: unplugged for ``unplugged_s`` every ``unplug_every_s`` seconds (0: never)
    unplug_every_s: float = 0.0
    unplugged_s: float = 0.5
    #: the device node refuses the host (EACCES, no udev rule) for the first
    #: ``denied_s`` seconds, then lets it in (the rule installed)
    denied_s: float = 0.0

    @classmethod
    def parse(cls, text: str, uri: str) -> Faults:
        known = [f.name for f in fields(cls)]
        out = cls()
        for item in filter(None, (t.strip() for t in text.split(","))):
            name, _, value = item.partition(":")
            if name not in known:
                raise ConfigError(f"camera URI {uri!r}: fault {name!r} (known: {', '.join(known)})")
            try:
                v = float(value)
            except ValueError:
                raise ConfigError(
                    f"camera URI {uri!r}: fault {name}:{value!r} is not a number"
                ) from None
            if name in _DURATIONS:
                if not v >= 0:
                    raise ConfigError(f"camera URI {uri!r}: fault {name}:{value}: need >= 0")
            elif not 0.0 <= v <= 1.0:
                raise ConfigError(f"camera URI {uri!r}: fault {name}:{value}: need 0..1")
            setattr(out, name, v)
        return out


class EmuClock:
    """The emulator's time (ns from its start): virtual, or the host's in ``realtime``."""

    def __init__(self, realtime: bool = False) -> None:
        self.realtime = realtime
        self._t0 = time.monotonic_ns()
        self._ns = 0

    def now_ns(self) -> int:
        if self.realtime:
            return time.monotonic_ns() - self._t0
        return self._ns

    def wait_until(self, t_ns: int) -> None:
        if self.realtime:
            delay = t_ns - self.now_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
        else:
            self._ns = max(self._ns, t_ns)

    def sleep(self, seconds: float) -> None:
        self.wait_until(self.now_ns() + round(seconds * 1e9))


# -- the device -------------------------------------------------------------------------------


@dataclass
class Served:
    """One frame the device began to send on one stream."""

    index: int
    digest: bytes
    intact: bool = True
    complete: bool = False
    #: the faults put into it (payload number, fault)
    faults: list[tuple[int, str]] = field(default_factory=list)


@dataclass
class _Stream:
    interface: int
    endpoint: int
    kind: str  # "depth" or "amplitude"
    committed: StreamControl | None = None
    probe: StreamControl = field(default_factory=StreamControl)
    pos: int = 0  # position in the device's sequence of captures
    toggle: int = 0
    queue: deque[bytes] = field(default_factory=deque)
    ready_ns: int = 0
    halted: bool = False
    current: Served | None = None


class EmulatedDevice:
    """The emulated camera (see the module). ``served[kind]``: every frame begun."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        transfer: str = "bulk",
        payload_bytes: int = DEFAULT_PAYLOAD_BYTES,
        faults: Faults | None = None,
        clock: EmuClock | None = None,
        serial: str = "EMU0001",
        fault_seed: int = 0,
        amplitude: bool = True,
        source: Callable[[int], tuple[bytes, bytes]] | None = None,
    ) -> None:
        if transfer not in ("bulk", "iso"):
            raise ConfigError(f"emulated camera: transfer {transfer!r}: bulk or iso")
        self.cell = SimCell(scenario, seed, endless=True)
        self.fps = scenario.fps
        self.height, self.width = self.cell.intrinsics.shape
        self.transfer = transfer
        self.payload_bytes = payload_bytes
        self.faults = faults or Faults()
        self.clock = clock or EmuClock()
        self.serial = serial
        self.rng = np.random.default_rng(fault_seed)
        self.device_desc = build_device_descriptor()
        self.config_desc = build_configuration(
            self.width, self.height, self.fps, transfer, amplitude
        )
        self.config: Configuration = parse_configuration(self.config_desc)
        self.strings = {1: "tofcell", 2: "Emulated ToF depth camera", 3: serial}
        self.plugged = True
        self.generation = 0
        self.boot_ns = 0
        self.configured = 1  # the host's kernel sets configuration 1 at enumeration
        self.kernel_driver = {i.number: True for i in self.config.interfaces}
        self.claimed: set[int] = set()
        self.exposure_100us = 10
        self.modulation_hz = 20_000_000  # the extension unit's control 2 (uint32, Hz)
        self.streaming_stopped = False
        #: opens of the device by the host that succeeded
        self.opens = 0
        #: the device node's permissions keep the host out (no udev rule): EACCES
        self.access_denied = False
        self.served: dict[str, list[Served]] = {"depth": [], "amplitude": []}
        self._streams = {DEPTH_EP: _Stream(1, DEPTH_EP, "depth")}
        if amplitude:
            self._streams[AMPLITUDE_EP] = _Stream(2, AMPLITUDE_EP, "amplitude")
        self._rendered: tuple[int, bytes, bytes] | None = None
        #: frame index -> (Z16, Y16) bytes; default: the simulated cell's frames
        self.source = source
        self._seq: dict[int, tuple[int, int]] = {}
        self._seq_len = 0
        self._last_index = -1

    # -- plug ----------------------------------------------------------------------------
    def unplug(self) -> None:
        """The cable is pulled: every open handle fails with ENODEV from now on."""
        self.plugged = False
        for s in self._streams.values():
            if s.current is not None and not s.current.complete:
                s.current.intact = False
            s.queue.clear()
            s.current = None
            s.committed = None

    def replug(self) -> None:
        """The cable is back: a new device (power-on: its clock and state start again)."""
        self.plugged = True
        self.generation += 1
        self.boot_ns = self.clock.now_ns()
        self.configured = 1
        self.kernel_driver = {i.number: True for i in self.config.interfaces}
        self.claimed.clear()
        self.streaming_stopped = False

    def stop_streaming(self, stopped: bool = True) -> None:
        """The device stops sending payloads (until a new commit or a replug)."""
        self.streaming_stopped = stopped

    def apply_schedule(self) -> None:
        """Unplug or replug as :attr:`Faults.unplug_every_s` says for the time now;
        refuse the host while :attr:`Faults.denied_s` says so."""
        if self.faults.denied_s > 0:
            self.access_denied = self.clock.now_ns() < self.faults.denied_s * 1e9
        every = self.faults.unplug_every_s
        if every <= 0:
            return
        t_s = self.clock.now_ns() / 1e9
        k = int(t_s // every)
        out = k >= 1 and t_s - k * every < self.faults.unplugged_s
        if out and self.plugged:
            self.unplug()
        elif not out and not self.plugged:
            self.replug()

    def check(self, generation: int) -> None:
        self.apply_schedule()
        if not self.plugged or generation != self.generation:
            raise usb_error(errno.ENODEV)

    # -- frames ----------------------------------------------------------------------------
    def intrinsics_bytes(self) -> bytes:
        k = self.cell.intrinsics
        return struct.pack("<9d", k.fx, k.fy, k.cx, k.cy, *k.distortion)

    def frame_bytes(self, index: int) -> tuple[bytes, bytes]:
        """Depth (Z16, mm, 0 invalid) and amplitude (Y16) of frame ``index``."""
        if self.source is not None:
            return self.source(index)
        if self._rendered is None or self._rendered[0] != index:
            f = self.cell.frame(index)
            self._rendered = (index, *encode_frame(f.depth_m, f.amplitude))
        return self._rendered[1], self._rendered[2]

    def _start_frame(self, s: _Stream) -> None:
        """The next frame of stream ``s``: every stream sends the same captures in the
        same order (the device's sequence, :meth:`_capture`)."""
        assert s.committed is not None
        if s.pos >= self._seq_len:
            self._capture()
        i, ready = self._seq[s.pos]
        s.pos += 1
        low = min(t.pos for t in self._streams.values())
        for p in [p for p in self._seq if p < low]:
            del self._seq[p]
        s.ready_ns = ready
        period = 1e9 / self.fps
        depth, amp = self.frame_bytes(i)
        data = depth if s.kind == "depth" else amp
        pts = (round(i * period) - self.boot_ns) % (1 << 32)
        served = Served(i, hashlib.blake2b(data, digest_size=16).digest())
        self.served[s.kind].append(served)
        s.current = served
        chunk = s.committed.dwMaxPayloadTransferSize - 12
        fid = s.toggle
        s.toggle ^= 1
        pieces = [data[o : o + chunk] for o in range(0, len(data), chunk)]
        for n, piece in enumerate(pieces):
            eof = n == len(pieces) - 1
            sent = ready + n * 125_000  # a payload per 125 us microframe, roughly
            scr = (round(sent - self.boot_ns) % (1 << 32), (sent // 1_000_000) & 0x7FF)
            p_fid, err, body, bad = fid, False, piece, False
            which = self._payload_fault()
            if which == "fid":
                p_fid ^= 1
            elif which == "err":
                err = True
            elif which == "short":
                body = piece[: int(self.rng.integers(0, len(piece)))]
            elif which == "bad_header":
                bad = True
            head = make_header(p_fid, eof, pts, scr, err)
            payload = head + body
            if bad:
                payload = bytes((len(head) + 5,)) + payload[1:]
            if which is not None:
                served.intact = False
                served.faults.append((n, which))
            if which == "drop":
                continue
            s.queue.append(payload)
            if which == "dup":
                s.queue.append(payload)

    def _payload_fault(self) -> str | None:
        f = self.faults
        for name in ("drop", "dup", "short", "fid", "err", "bad_header"):
            p = getattr(f, name)
            if p and self.rng.random() < p:
                return name
        return None

    def _capture(self) -> None:
        """The next capture: the frame after the last one, or the newest one ready if
        the host came late (a bulk device holds only the newest), ``pause_ms`` late with
        probability ``pause``."""
        now = self.clock.now_ns()
        period = 1e9 / self.fps
        newest = int((now - READY_NS) // period) if now >= READY_NS else -1
        i = max(self._last_index + 1, newest)
        ready = round(i * period) + READY_NS
        if self.faults.pause and self.rng.random() < self.faults.pause:
            ready += round(self.faults.pause_ms * 1e6)
        self._seq[self._seq_len] = (i, ready)
        self._seq_len += 1
        self._last_index = i

    def read(self, ep: int, size: int, timeout_ms: int) -> bytes:
        """One bulk transfer of at most ``size`` bytes: one payload (see the module)."""
        s = self._streams.get(ep)
        if s is None:
            raise usb_error(errno.ENOENT)
        if s.halted:
            raise usb_error(errno.EPIPE)
        if self.faults.eio and self.rng.random() < self.faults.eio:
            raise usb_error(errno.EIO)
        deadline = self.clock.now_ns() + (timeout_ms * 1_000_000 if timeout_ms > 0 else 10**12)
        if s.committed is None or self.streaming_stopped:
            self.clock.wait_until(deadline)
            raise usb_error(errno.ETIMEDOUT)
        if not s.queue:
            if s.current is not None:
                s.current.complete = True
            self._start_frame(s)
        if s.ready_ns > deadline:
            self.clock.wait_until(deadline)
            raise usb_error(errno.ETIMEDOUT)
        self.clock.wait_until(s.ready_ns)
        if self.faults.stall and self.rng.random() < self.faults.stall:
            s.halted = True
            if s.current is not None:
                s.current.intact = False
            s.queue.clear()
            raise usb_error(errno.EPIPE)
        payload = s.queue.popleft()
        if not s.queue and s.current is not None:
            s.current.complete = True
        if len(payload) > size:
            if s.current is not None:
                s.current.intact = False
            raise usb_error(errno.EOVERFLOW)
        return payload

    def clear_halt(self, ep: int) -> None:
        s = self._streams.get(ep)
        if s is not None:
            s.halted = False

    # -- control ---------------------------------------------------------------------------
    def control(
        self, rtype: int, req: int, value: int, index: int, data: bytes, length: int
    ) -> bytes:
        """A control transfer; returns the IN data (OUT: b""). Unknown: a stall."""
        if rtype == 0x80 and req == spec.GET_DESCRIPTOR:
            kind, idx = value >> 8, value & 0xFF
            if kind == spec.DT_DEVICE:
                return self.device_desc[:length]
            if kind == spec.DT_CONFIGURATION and idx == 0:
                return self.config_desc[:length]
            if kind == spec.DT_STRING:
                if idx == 0:
                    return _d(spec.DT_STRING, struct.pack("<H", 0x0409))[:length]
                if idx in self.strings:
                    return string_descriptor(self.strings[idx])[:length]
            raise usb_error(errno.EPIPE)
        if rtype in (spec.REQ_IN, spec.REQ_OUT):
            iface, entity, selector = index & 0xFF, index >> 8, value >> 8
            if iface == 0 and entity == XU_ID and selector == 2:
                if req == spec.GET_LEN:
                    return struct.pack("<H", 4)
                if req == spec.SET_CUR:
                    self.modulation_hz = struct.unpack("<I", data[:4])[0]
                    return b""
                if req in (spec.GET_CUR, spec.GET_DEF):
                    return struct.pack("<I", self.modulation_hz)
            if iface == 0 and entity == XU_ID and selector == 1:
                if req == spec.GET_LEN:
                    return struct.pack("<H", 72)
                if req == spec.GET_INFO:
                    return b"\x01"
                if req == spec.GET_CUR:
                    return self.intrinsics_bytes()[:length]
            if (
                iface == 0
                and entity == CAMERA_ID
                and selector == spec.CT_EXPOSURE_TIME_ABSOLUTE_CONTROL
            ):
                if req == spec.SET_CUR:
                    self.exposure_100us = struct.unpack("<I", data[:4])[0]
                    return b""
                if req in (spec.GET_CUR, spec.GET_DEF):
                    return struct.pack("<I", self.exposure_100us)
            stream = next((s for s in self._streams.values() if s.interface == iface), None)
            if (
                stream is not None
                and entity == 0
                and selector
                in (
                    spec.VS_PROBE_CONTROL,
                    spec.VS_COMMIT_CONTROL,
                )
            ):
                return self._probe(stream, req, selector, data)
        raise usb_error(errno.EPIPE)

    def _answer(self, asked: StreamControl) -> StreamControl:
        interval = round(1e7 / self.fps)
        size = self.width * self.height * 2
        return StreamControl(
            bmHint=asked.bmHint,
            bFormatIndex=1,
            bFrameIndex=1,
            dwFrameInterval=interval,
            dwMaxVideoFrameSize=size,
            dwMaxPayloadTransferSize=min(self.payload_bytes, size + 12),
            dwClockFrequency=CLOCK_HZ,
            bmFramingInfo=3,
            bPreferredVersion=1,
            bMinVersion=1,
            bMaxVersion=1,
        )

    def _probe(self, s: _Stream, req: int, selector: int, data: bytes) -> bytes:
        n = block_length(BCD_UVC)
        if req == spec.SET_CUR:
            asked = StreamControl.unpack(bytes(data))
            if (asked.bFormatIndex, asked.bFrameIndex) not in ((1, 1), (0, 0)):
                raise usb_error(errno.EPIPE)  # a format or frame the device does not have
            answer = self._answer(asked)
            if selector == spec.VS_PROBE_CONTROL:
                s.probe = answer
            else:
                s.committed = answer
                s.queue.clear()
                s.current = None
                s.pos = self._seq_len  # streams start from the next capture
                self.streaming_stopped = False
            return b""
        if req in (spec.GET_CUR, spec.GET_MIN, spec.GET_MAX, spec.GET_DEF):
            block = s.probe if selector == spec.VS_PROBE_CONTROL else (s.committed or s.probe)
            if req != spec.GET_CUR:
                block = self._answer(block)
            return block.pack(n)
        if req == spec.GET_LEN:
            return struct.pack("<H", n)
        if req == spec.GET_INFO:
            return b"\x03"
        raise usb_error(errno.EPIPE)


def encode_frame(depth_m: np.ndarray, amplitude: np.ndarray | None) -> tuple[bytes, bytes]:
    """Z16 (whole mm, little-endian, 0 where not finite, 1..65535 else) and Y16 bytes."""
    mm = np.where(np.isfinite(depth_m), np.rint(np.nan_to_num(depth_m) * 1000.0), 0.0)
    z16 = np.where(np.isfinite(depth_m), np.clip(mm, 1, 65535), 0).astype("<u2")
    amp = np.zeros_like(depth_m) if amplitude is None else amplitude
    y16 = np.clip(np.rint(np.nan_to_num(amp)), 0, 65535).astype("<u2")
    return z16.tobytes(), y16.tobytes()


# -- pyusb's side ------------------------------------------------------------------------------


_DEVICE_FIELDS = [
    "bLength",
    "bDescriptorType",
    "bcdUSB",
    "bDeviceClass",
    "bDeviceSubClass",
    "bDeviceProtocol",
    "bMaxPacketSize0",
    "idVendor",
    "idProduct",
    "bcdDevice",
    "iManufacturer",
    "iProduct",
    "iSerialNumber",
    "bNumConfigurations",
]


class _Desc:
    """A descriptor record as pyusb reads it (attributes)."""

    def __init__(self, **kw: Any) -> None:
        self.__dict__.update(kw)


@dataclass
class _Handle:
    device: EmulatedDevice
    generation: int


class EmulatedBackend(usb.backend.IBackend):
    """pyusb's backend interface over :class:`EmulatedDevice` s (see the module)."""

    def __init__(self, devices: list[EmulatedDevice]) -> None:
        super().__init__()
        self.devices = devices

    def enumerate_devices(self) -> Any:
        for d in self.devices:
            d.apply_schedule()
        return [d for d in self.devices if d.plugged]

    def get_device_descriptor(self, dev: EmulatedDevice) -> Any:
        f = struct.unpack("<BBHBBBBHHHBBBB", dev.device_desc)
        names = _DEVICE_FIELDS
        port = 1 + self.devices.index(dev)
        return _Desc(
            **dict(zip(names, f, strict=True)),
            bus=1,
            address=port + 1 + 100 * dev.generation % 27,
            port_number=port,
            port_numbers=(port,),
            speed=3,
        )

    def get_configuration_descriptor(self, dev: EmulatedDevice, config: int) -> Any:
        if config != 0:
            raise IndexError(config)
        c = dev.config
        return _Desc(
            bLength=9,
            bDescriptorType=spec.DT_CONFIGURATION,
            wTotalLength=c.total_length,
            bNumInterfaces=c.num_interfaces,
            bConfigurationValue=c.value,
            iConfiguration=0,
            bmAttributes=c.attributes,
            bMaxPower=c.max_power,
            extra_descriptors=list(c.extra),
        )

    def _alts(self, dev: EmulatedDevice, intf: int) -> list[Any]:
        numbers = sorted({i.number for i in dev.config.interfaces})
        if intf >= len(numbers):
            raise IndexError(intf)
        return [i for i in dev.config.interfaces if i.number == numbers[intf]]

    def get_interface_descriptor(
        self, dev: EmulatedDevice, intf: int, alt: int, config: int
    ) -> Any:
        alts = self._alts(dev, intf)
        if alt >= len(alts):
            raise IndexError(alt)
        i = alts[alt]
        return _Desc(
            bLength=9,
            bDescriptorType=spec.DT_INTERFACE,
            bInterfaceNumber=i.number,
            bAlternateSetting=i.alternate,
            bNumEndpoints=i.num_endpoints,
            bInterfaceClass=i.cls,
            bInterfaceSubClass=i.subclass,
            bInterfaceProtocol=i.protocol,
            iInterface=i.string_index,
            extra_descriptors=list(i.extra),
        )

    def get_endpoint_descriptor(
        self, dev: EmulatedDevice, ep: int, intf: int, alt: int, config: int
    ) -> Any:
        e = self._alts(dev, intf)[alt].endpoints[ep]
        return _Desc(
            bLength=7,
            bDescriptorType=spec.DT_ENDPOINT,
            bEndpointAddress=e.address,
            bmAttributes=e.attributes,
            wMaxPacketSize=e.max_packet_size,
            bInterval=e.interval,
            bRefresh=0,
            bSynchAddress=0,
            extra_descriptors=list(e.extra),
        )

    def open_device(self, dev: EmulatedDevice) -> _Handle:
        dev.check(dev.generation)
        if dev.access_denied:
            raise usb_error(errno.EACCES)
        dev.opens += 1
        return _Handle(dev, dev.generation)

    def close_device(self, h: _Handle) -> None:
        pass

    def set_configuration(self, h: _Handle, value: int) -> None:
        h.device.check(h.generation)
        h.device.configured = value

    def get_configuration(self, h: _Handle) -> int:
        h.device.check(h.generation)
        return h.device.configured

    def set_interface_altsetting(self, h: _Handle, intf: int, alt: int) -> None:
        h.device.check(h.generation)

    def claim_interface(self, h: _Handle, intf: int) -> None:
        h.device.check(h.generation)
        if h.device.kernel_driver.get(intf):
            raise usb_error(errno.EBUSY)
        h.device.claimed.add(intf)

    def release_interface(self, h: _Handle, intf: int) -> None:
        h.device.check(h.generation)
        h.device.claimed.discard(intf)

    def is_kernel_driver_active(self, h: _Handle, intf: int) -> bool:
        h.device.check(h.generation)
        return bool(h.device.kernel_driver.get(intf))

    def detach_kernel_driver(self, h: _Handle, intf: int) -> None:
        h.device.check(h.generation)
        if not h.device.kernel_driver.get(intf):
            raise usb_error(errno.ENOENT)
        h.device.kernel_driver[intf] = False

    def attach_kernel_driver(self, h: _Handle, intf: int) -> None:
        h.device.check(h.generation)
        h.device.kernel_driver[intf] = True

    def bulk_read(self, h: _Handle, ep: int, intf: int, buff: array.array, timeout: int) -> int:
        h.device.check(h.generation)
        payload = h.device.read(ep, len(buff) * buff.itemsize, timeout)
        memoryview(buff).cast("B")[: len(payload)] = payload
        return len(payload)

    def clear_halt(self, h: _Handle, ep: int) -> None:
        h.device.check(h.generation)
        h.device.clear_halt(ep)

    def ctrl_transfer(
        self,
        h: _Handle,
        rtype: int,
        req: int,
        value: int,
        index: int,
        data: array.array,
        timeout: int,
    ) -> int:
        h.device.check(h.generation)
        n = len(data) * data.itemsize
        if rtype & 0x80:
            out = h.device.control(rtype, req, value, index, b"", n)
            memoryview(data).cast("B")[: len(out)] = out
            return len(out)
        h.device.control(rtype, req, value, index, data.tobytes(), n)
        return n
