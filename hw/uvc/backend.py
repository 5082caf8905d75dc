"""``uvc://VID:PID?serial=S&profile=P`` and ``uvc://emulated?scenario=S&seed=N`` — a
UVC depth camera read by the pyusb driver.

``VID:PID`` in hex (``uvc://2bc5:0401``); ``serial`` picks one of several cameras;
``profile`` is a shipped profile's name or a profile file (default: the generic UVC
depth profile; ``docs/camera.md``). ``uvc://emulated`` is the emulated camera
(:mod:`~tofcell.hw.uvc.emulator`) serving the simulated cell of ``scenario`` and
``seed`` through the same driver, with ``faults`` (``drop:0.01,err:0.001,...``),
``fault_seed``, ``transfer`` (bulk; iso only describes), ``payload_bytes``,
``realtime`` (0: virtual time, frames as fast as read; 1: the clock's pace) and
``frames`` (the stream ends after that many frames; 0, the default: never).

:meth:`UvcCamera.grab` reads payloads of the depth and amplitude streams, reassembles
them (:class:`~tofcell.hw.uvc.payload.Reassembler`) and pairs the two by capture
time. The frame counter is the capture time over the frame interval, so a frame the
device never sent shows as a gap. A frame that is dropped (incomplete, too long, an
error bit, a bad header, a stall, an unplug, no partner) is counted once in
:attr:`UvcCamera.drops` by its :class:`~tofcell.hw.uvc.payload.DropReason` and raised
as :class:`~tofcell.hw.errors.FrameError` (the runner counts it as a bad frame; the
stream goes on). A device that goes away (ENODEV), stops streaming (reads that
timed out for ``RESTART_S`` in all since the last payload; the time between grabs does
not count) or fails otherwise is closed and opened again with back-off (0.1 s
doubling to 1 s, reset at the first good frame: :mod:`tofcell.hw.reconnect`) inside
later grabs, which raise :class:`FrameTimeout` meanwhile: the
process, its camera object and the calibration stay. A camera absent at :meth:`open`
raises :class:`CameraError` (the main job retries the open).
"""

from __future__ import annotations

import logging
import sys
import time
from collections import Counter, deque
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.camera import Camera, bool_param, check_params, int_param
from tofcell.hw.errors import CameraError, ConfigError, EndOfStream, FrameError, FrameTimeout
from tofcell.hw.faults import FaultCause
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.reconnect import Reconnector, keeps_fault
from tofcell.hw.uvc import device as _device
from tofcell.hw.uvc.clock import DeviceClock
from tofcell.hw.uvc.convert import amplitude_from_codes, depth_from_codes, z_per_range
from tofcell.hw.uvc.device import (
    Found,
    Unreadable,
    UsbFault,
    UvcDevice,
    default_backend,
    find_devices,
)
from tofcell.hw.uvc.payload import Assembled, Dropped, DropReason, Reassembler
from tofcell.hw.uvc.profile import GENERIC, CameraProfile, load_profile

log = logging.getLogger("tofcell.uvc")

PARAMS = ("serial", "profile", "nominal_intrinsics")
EMULATED_PARAMS = (
    "profile",
    "scenario",
    "seed",
    "faults",
    "fault_seed",
    "transfer",
    "payload_bytes",
    "realtime",
    "serial",
    "frames",
)
#: no payload for this long on an open stream: the device is opened again
RESTART_S = 2.0

_Event = tuple[int, Assembled | Dropped]

#: the fault cause of a USB transfer's failure (:attr:`UsbFault.kind`)
KIND_CAUSE: dict[str, FaultCause] = {
    "timeout": FaultCause.TIMEOUT,
    "unplugged": FaultCause.UNPLUGGED,
    "stall": FaultCause.STALLED,
    "overflow": FaultCause.BAD_PAYLOAD,
    "access": FaultCause.NO_PERMISSION,
    "busy": FaultCause.BUSY,
    "io": FaultCause.IO,
}
#: the fault cause of a dropped frame (the stream goes on: the camera's last fault)
DROP_CAUSE: dict[DropReason, FaultCause] = {
    DropReason.INCOMPLETE: FaultCause.BAD_PAYLOAD,
    DropReason.TOO_LONG: FaultCause.BAD_PAYLOAD,
    DropReason.ERROR_BIT: FaultCause.BAD_PAYLOAD,
    DropReason.BAD_HEADER: FaultCause.BAD_PAYLOAD,
    DropReason.UNPAIRED: FaultCause.BAD_PAYLOAD,
    DropReason.DUPLICATE: FaultCause.BAD_PAYLOAD,
    DropReason.STALL: FaultCause.STALLED,
    DropReason.TIMEOUT: FaultCause.TIMEOUT,
    DropReason.UNPLUGGED: FaultCause.UNPLUGGED,
}


class Unavailable(CameraError):
    """The camera cannot be opened, and why (:class:`~tofcell.hw.faults.FaultCause`)."""

    def __init__(self, message: str, cause: FaultCause) -> None:
        super().__init__(message)
        self.cause = cause


def cause_of(e: CameraError) -> FaultCause:
    """The fault cause of an error of the driver: a USB failure by its kind, a camera
    that is not there or not readable by what was found; anything else the device
    refused (format, size, negotiation, intrinsics)."""
    if isinstance(e, Unavailable):
        return e.cause
    if isinstance(e, UsbFault):
        return KIND_CAUSE.get(e.kind, FaultCause.IO)
    return FaultCause.REFUSED


class HostClock(Protocol):
    def now_ns(self) -> int: ...  # Unix epoch, ns
    def mono_ns(self) -> int: ...
    def sleep(self, seconds: float) -> None: ...


class SystemClock:
    """The host's clocks."""

    def now_ns(self) -> int:
        return time.time_ns()

    def mono_ns(self) -> int:
        return time.monotonic_ns()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


def parse_vid_pid(target: str, uri: str) -> tuple[int, int]:
    vid, sep, pid = target.partition(":")
    try:
        if not sep:
            raise ValueError
        out = int(vid, 16), int(pid, 16)
    except ValueError:
        raise ConfigError(
            f"camera URI {uri!r}: {target!r} is not VID:PID in hex "
            "(e.g. uvc://2bc5:0401) or 'emulated'"
        ) from None
    if not all(0 <= v <= 0xFFFF for v in out):
        raise ConfigError(f"camera URI {uri!r}: VID:PID {target!r} out of range")
    return out


class UvcCamera(Camera):
    """A UVC depth camera through pyusb (see the module)."""

    def __init__(
        self,
        uri: str,
        profile: CameraProfile,
        backend: Any,  # a pyusb backend; None: libusb's, found at the first open
        vendor_id: int,
        product_id: int,
        serial: str = "",
        clock: HostClock | None = None,
        paced: bool = True,
    ) -> None:
        super().__init__(uri)
        self.profile = profile
        self.backend = backend
        self.vendor_id, self.product_id, self.serial = vendor_id, product_id, serial
        self.clock: HostClock = clock or SystemClock()
        self._paced = paced
        self.emulator: Any = None
        #: frames dropped, by reason (each frame once)
        self.drops: Counter[str] = Counter()
        #: raw bytes of the last frame handed on: (depth, amplitude or None)
        self.last_raw: tuple[bytes, bytes | None] | None = None
        self.intrinsics: Intrinsics | None = None
        #: a profile without intrinsics streams with nominal ones (fx = fy = width, the
        #: image centre): only to record or calibrate them (`tofcell intrinsics`)
        self.nominal_intrinsics = False
        self._dev: UvcDevice | None = None
        self._reasm: list[Reassembler] = []
        self._pending: list[deque[_Event]] = []
        self._stream_counter: list[int] = []
        self._device_clock: DeviceClock | None = None
        self._resolved = -1
        self._owed: deque[tuple[int, DropReason]] = deque()
        self._interval_ns = 1
        self._z_per_range: NDArray[np.float32] | None = None
        self._reconnector = Reconnector(uri, self.clock, log)
        #: time spent in reads that timed out since the last payload (ns): the time
        #: between two grabs is no silence (a bulk device holds its newest frame)
        self._quiet_ns = 0
        #: the stream ends after this many frames (0: never; the emulated camera's
        #: ``frames``, for runs of a fixed length)
        self.max_frames = 0

    @classmethod
    def from_uri(cls, uri: str, target: str, params: dict[str, str]) -> UvcCamera:
        if target == "emulated":
            return _emulated(uri, params)
        check_params(params, PARAMS, uri)
        vid, pid = parse_vid_pid(target, uri)
        profile = load_profile(params.get("profile", GENERIC))
        if not profile.matches(vid, pid):
            raise ConfigError(
                f"camera URI {uri!r}: profile {profile.name} is for "
                f"{profile.vendor_id:04x}:{profile.product_id:04x}, not {vid:04x}:{pid:04x}"
            )
        cam = cls(uri, profile, None, vid, pid, params.get("serial", ""))
        cam.nominal_intrinsics = bool_param(params, "nominal_intrinsics", False, uri)
        return cam

    @property
    def paced(self) -> bool:
        return self._paced

    # -- connection ------------------------------------------------------------------------
    def _find(self) -> Found | None:
        if self.backend is None:  # found at the first open: a URI is checked without it
            bus = _device.USB_SYSFS
            if sys.platform.startswith("linux") and not bus.is_dir():
                raise Unavailable(
                    f"{self.uri}: no USB bus on this machine ({bus} is absent): "
                    f"no camera {self.vendor_id:04x}:{self.product_id:04x} can be attached",
                    FaultCause.NO_USB_BUS,
                )
            self.backend = default_backend()
            if self.backend is None:
                raise Unavailable(
                    f"{self.uri}: no libusb on this machine (pip install libusb-package)",
                    FaultCause.NO_DRIVER,
                )
        unreadable: list[Unreadable] = []
        for f in find_devices(self.backend, unreadable):
            if (f.vendor_id, f.product_id) != (self.vendor_id, self.product_id):
                continue
            if self.serial and f.serial != self.serial:
                continue
            return f
        for u in unreadable:  # there, but not ours to read: say why
            if (u.vendor_id, u.product_id) == (self.vendor_id, self.product_id):
                raise Unavailable(f"{self.uri}: {u.fault}", cause_of(u.fault))
        return None

    def _connect(self) -> None:
        found = self._find()
        if found is None:
            who = f"{self.vendor_id:04x}:{self.product_id:04x}"
            raise Unavailable(
                f"{self.uri}: no camera {who}"
                f"{' serial ' + self.serial if self.serial else ''} on the bus",
                FaultCause.ABSENT,
            )
        dev = UvcDevice(found, self.profile)
        dev.open()
        try:
            depth = dev.streams[0]
            h, w = depth.frame.height, depth.frame.width
            for s in dev.streams[1:]:
                if (s.frame.width, s.frame.height) != (w, h):
                    raise CameraError(
                        f"{self.uri}: amplitude {s.frame.width}x{s.frame.height} "
                        f"is not depth's {w}x{h}"
                    )
            intr = self._intrinsics(dev, w, h)
        except BaseException:  # whatever it was, the device is given back to the system
            try:
                dev.close()
            except Exception:  # the first error is the one to report
                log.exception("%s: closing the device after a failed connect", self.uri)
            raise
        if self.intrinsics is not None and intr != self.intrinsics:
            log.warning("%s: the camera's intrinsics changed at reconnect", self.uri)
        self.intrinsics = intr
        if self.profile.depth_kind == "radial":
            self._z_per_range = z_per_range(intr)
        self._dev = dev
        self._reasm = [Reassembler(s.frame_bytes) for s in dev.streams]
        self._pending = [deque() for _ in dev.streams]
        self._stream_counter = [self._resolved for _ in dev.streams]
        self._interval_ns = depth.control.dwFrameInterval * 100
        hz = depth.control.dwClockFrequency or dev.func.clock_hz
        if self._device_clock is None:
            self._device_clock = DeviceClock(hz)
        else:
            self._device_clock.new_segment(self.clock.now_ns(), self._interval_ns)
        self._quiet_ns = 0
        self._fault = None

    def _intrinsics(self, dev: UvcDevice, w: int, h: int) -> Intrinsics:
        p = self.profile
        fixed = p.fixed_intrinsics()
        if fixed is not None:
            if fixed.shape != (h, w):
                raise CameraError(
                    f"{self.uri}: profile {p.name} intrinsics are "
                    f"{fixed.width}x{fixed.height}, the stream {w}x{h}"
                )
            return fixed
        if p.intrinsics.source == "xu":
            return dev.read_intrinsics(w, h)
        if self.nominal_intrinsics:
            log.warning("%s: nominal intrinsics (fx = fy = %d px): not for measuring", self.uri, w)
            return Intrinsics(w, h, float(w), float(w), (w - 1) / 2, (h - 1) / 2)
        raise CameraError(
            f"{self.uri}: profile {p.name} has no intrinsics "
            "(give them in the profile, or nominal_intrinsics=1 to calibrate them with "
            "tofcell intrinsics: docs/camera.md)"
        )

    def _disconnect(self, reason: DropReason, why: str, cause: FaultCause) -> None:
        for k, r in enumerate(self._reasm):
            self._queue(k, r.abort(reason))
        self._flush_pending(reason)
        if self._dev is not None:
            self._dev.close()
            self._dev = None
        self._set_fault(cause, why)
        self._reconnector.lost(f"{self.uri}: {why}")

    def _flush_pending(self, reason: DropReason) -> None:
        """Frames begun but not resolved when the device went: dropped, each counted
        and owed as a :class:`FrameError` by the next grabs (as any dropped frame)."""
        counters = {c for q in self._pending for c, _ in q if c > self._resolved}
        for c in sorted(counters):
            self.drops[reason] += 1
            self._owed.append((c, reason))
            self._resolved = c
        for q in self._pending:
            q.clear()

    def _reconnect(self, deadline_ns: int) -> None:
        self._reconnector.reopen(
            self._connect, self._retry_failed, lambda: self._fault, deadline_ns
        )

    def _retry_failed(self, e: CameraError) -> None:
        """An open again after a fault failed: the fault now, but a camera that went
        away (unplugged) and is not on the bus yet stays unplugged."""
        cause = cause_of(e)
        if not keeps_fault(self._fault, cause):
            self._set_fault(cause, str(e))

    def _open_internal(self) -> None:
        try:
            self._connect()
        except CameraError as e:
            self._set_fault(cause_of(e), str(e))
            raise

    def _close_internal(self) -> None:
        if self._dev is not None:
            self._dev.close()
            self._dev = None

    # -- frames ----------------------------------------------------------------------------
    def _queue(self, k: int, events: list[Assembled | Dropped]) -> None:
        assert self._device_clock is not None
        for e in events:
            if e.pts is None:
                c = self._stream_counter[k] + 1
            else:
                dev_ns = self._device_clock.device_ns(e.pts, self.clock.now_ns())
                c = round(dev_ns / self._interval_ns)
            self._stream_counter[k] = max(self._stream_counter[k], c)
            self._pending[k].append((c, e))

    def _peek(self, k: int, deadline_ns: int) -> _Event:
        while not self._pending[k]:
            assert self._dev is not None
            remaining_ms = (deadline_ns - self.clock.mono_ns()) // 1_000_000
            if remaining_ms <= 0:
                raise FrameTimeout(f"{self.uri}: no frame within the timeout")
            started = self.clock.mono_ns()
            try:
                payload = self._dev.read_payload(k, int(remaining_ms))
            except UsbFault as f:
                f.stream = k
                if f.kind == "timeout":
                    self._quiet_ns += self.clock.mono_ns() - started
                raise
            self._quiet_ns = 0
            self._queue(k, self._reasm[k].feed(payload, self.clock.now_ns()))
        return self._pending[k][0]

    def _grab_internal(self, timeout_s: float) -> Frame:
        if self.max_frames and self.delivered >= self.max_frames:
            raise EndOfStream(f"{self.uri}: end after {self.max_frames} frames")
        deadline = self.clock.mono_ns() + round(timeout_s * 1e9)
        while True:
            if self._owed:
                c, reason = self._owed.popleft()
                raise FrameError(f"{self.uri}: frame {c} dropped: {reason}")
            if self._dev is None:
                self._reconnect(deadline)
            try:
                frame = self._next_frame(deadline)
            except UsbFault as f:
                self._on_fault(f, deadline)
                continue
            if self._reconnector.good_frame():
                self.reconnects += 1
            return frame

    def _on_fault(self, f: UsbFault, deadline_ns: int) -> None:
        if f.kind == "timeout":
            if self._quiet_ns >= RESTART_S * 1e9:
                self._disconnect(
                    DropReason.TIMEOUT,
                    f"no payload for {RESTART_S:g} s ({f})",
                    FaultCause.NOT_STREAMING,
                )
                return
            self._set_fault(FaultCause.TIMEOUT, str(f))
            raise FrameTimeout(str(f)) from None
        which = range(len(self._reasm)) if f.stream is None else [f.stream]
        if f.kind == "stall":
            assert self._dev is not None
            self._set_fault(FaultCause.STALLED, str(f), ongoing=False)
            for k in which:
                self._queue(k, self._reasm[k].abort(DropReason.STALL))
            try:
                for k in which:
                    self._dev.clear_halt(k)
            except UsbFault as g:
                self._disconnect(DropReason.UNPLUGGED, str(g), cause_of(g))
            return
        if f.kind == "overflow":
            self._set_fault(FaultCause.BAD_PAYLOAD, str(f), ongoing=False)
            for k in which:
                self._queue(k, self._reasm[k].abort(DropReason.TOO_LONG))
            return
        self._disconnect(
            DropReason.UNPLUGGED if f.kind == "unplugged" else DropReason.TIMEOUT,
            str(f),
            cause_of(f),
        )

    def _next_frame(self, deadline_ns: int) -> Frame:
        n = len(self._pending)
        while True:
            heads = [self._peek(k, deadline_ns) for k in range(n)]
            c = min(h[0] for h in heads)
            parts = [self._pending[k].popleft()[1] for k in range(n) if self._pending[k][0][0] == c]
            if c <= self._resolved:
                # the rest of a frame already handed on or counted (a payload after its
                # end), or a whole second frame of the same capture time: counted
                if len(parts) == n and all(isinstance(p, Assembled) for p in parts):
                    self.drops[DropReason.DUPLICATE] += 1
                continue
            self._resolved = c
            whole = [p for p in parts if isinstance(p, Assembled)]
            if len(whole) == n:
                return self._frame(c, whole)
            dropped = [p.reason for p in parts if isinstance(p, Dropped)]
            reason = dropped[0] if dropped else DropReason.UNPAIRED
            self.drops[reason] += 1
            message = f"{self.uri}: frame {c} dropped: {reason}"
            self._set_fault(DROP_CAUSE[reason], message, ongoing=False)
            raise FrameError(message)

    def _frame(self, counter: int, parts: list[Assembled]) -> Frame:
        assert (
            self._dev is not None and self._device_clock is not None and self.intrinsics is not None
        )
        depth_part = parts[0]
        h, w = self.intrinsics.shape
        p = self.profile
        codes = np.frombuffer(depth_part.data, dtype="<u2").reshape(h, w)
        depth = depth_from_codes(codes, p.depth_unit_m, p.invalid_codes, self._z_per_range)
        amp = None
        amp_raw = None
        if len(parts) > 1:
            s = self._dev.streams[1]
            dtype = "<u2" if s.format.bits_per_pixel == 16 else "u1"
            amp_raw = parts[1].data
            amp = amplitude_from_codes(np.frombuffer(amp_raw, dtype=dtype).reshape(h, w))
        now = self.clock.now_ns()
        if depth_part.pts is not None:
            device_ns, host_ns = self._device_clock.stamp(depth_part.pts, now)
        else:  # a device that sends no PTS: its frames take the host's time
            device_ns = host_ns = max(now, (self._last_device_ns or 0) + 1)
        self.last_raw = (depth_part.data, amp_raw)
        return Frame(depth, amp, device_ns, host_ns, counter, self.intrinsics)


class _EmuHostClock:
    """Host time of the emulated camera: the emulator's clock (virtual or real)."""

    def __init__(self, clock: Any, epoch_ns: int) -> None:
        self._clock = clock
        self._epoch = epoch_ns

    def now_ns(self) -> int:
        return int(self._epoch + self._clock.now_ns())

    def mono_ns(self) -> int:
        return int(self._clock.now_ns())

    def sleep(self, seconds: float) -> None:
        self._clock.sleep(seconds)


def _emulated(uri: str, params: dict[str, str]) -> UvcCamera:
    from tofcell.hw.sim.cell import EPOCH_NS, MAX_SEED
    from tofcell.hw.sim.scenario import load_scenario
    from tofcell.hw.uvc.emulator import (
        DEFAULT_PAYLOAD_BYTES,
        EmuClock,
        EmulatedBackend,
        EmulatedDevice,
        Faults,
    )

    check_params(params, EMULATED_PARAMS, uri)
    transfer = params.get("transfer", "bulk")
    if transfer not in ("bulk", "iso"):
        raise ConfigError(f"camera URI {uri!r}: transfer={transfer!r}: bulk or iso")
    realtime = bool_param(params, "realtime", False, uri)
    clock = EmuClock(realtime)
    device = EmulatedDevice(
        load_scenario(params.get("scenario", "default")),
        seed=int_param(params, "seed", 0, uri, minimum=0, maximum=MAX_SEED),
        transfer=transfer,
        payload_bytes=int_param(
            params, "payload_bytes", DEFAULT_PAYLOAD_BYTES, uri, minimum=64, maximum=1 << 24
        ),
        faults=Faults.parse(params.get("faults", ""), uri),
        clock=clock,
        serial=params.get("serial", "EMU0001"),
        fault_seed=int_param(params, "fault_seed", 0, uri, minimum=0),
    )
    profile = load_profile(params.get("profile", "emulated"))
    from tofcell.hw.uvc.emulator import PRODUCT_ID, VENDOR_ID

    cam = UvcCamera(
        uri,
        profile,
        EmulatedBackend([device]),
        VENDOR_ID,
        PRODUCT_ID,
        params.get("serial", ""),
        clock=_EmuHostClock(clock, EPOCH_NS),
        paced=realtime,
    )
    cam.emulator = device
    cam.max_frames = int_param(params, "frames", 0, uri, minimum=0)
    return cam
