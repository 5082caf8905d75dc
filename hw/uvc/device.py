"""A UVC camera opened through pyusb: find, claim, negotiate, read payloads, release.

:func:`find_devices` lists the UVC video functions on the bus (pyusb over the libusb
of the ``libusb-package`` wheel, or any pyusb backend: the emulator's). :class:`
UvcDevice` opens one as libuvc does: the configuration descriptor read with
GET_DESCRIPTOR and parsed (:mod:`~tofcell.hw.uvc.descriptors`); for the
VideoControl and each VideoStreaming interface it uses, the kernel's driver
(uvcvideo) is detached if it is bound and the interface claimed; on close the
streams are stopped (CLEAR_FEATURE(HALT) of the bulk endpoint, setting 0), the
interfaces released and the kernel driver attached again where it was. Each stream
is negotiated by probe/commit (:mod:`~tofcell.hw.uvc.probe`) and read by bulk
transfers of ``dwMaxPayloadTransferSize`` bytes, each one payload, into one buffer
that is reused (no copy until the frame is whole). Isochronous streaming interfaces
are refused: pyusb's ``iso_read`` submits one transfer at a time and returns only
the sum of its packets' lengths, so neither the packets between two reads nor the
payload boundaries inside one survive (``docs/camera.md``).

USB failures become :class:`UsbFault` with their kind: ``timeout``, ``unplugged``
(ENODEV), ``stall`` (EPIPE), ``overflow`` (a payload longer than the buffer),
``access`` (EACCES: the udev rule is missing), ``busy``, ``io``.
"""

from __future__ import annotations

import array
import contextlib
import errno
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import usb.core
import usb.util

from tofcell.hw.errors import CameraError, ConfigError
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.uvc import spec
from tofcell.hw.uvc.descriptors import (
    FormatDesc,
    FrameDesc,
    StreamingInterface,
    VideoFunction,
    parse_configuration,
    video_functions,
)
from tofcell.hw.uvc.probe import NegotiationError, StreamControl, block_length, settle
from tofcell.hw.uvc.profile import CameraProfile

UDEV_RULE = "/etc/udev/rules.d/70-tofcell-camera.rules"
#: where Linux shows its USB buses (absent: the machine has none)
USB_SYSFS = Path("/sys/bus/usb")


class UsbFault(CameraError):
    """A USB transfer failed; ``kind`` says how (see the module)."""

    def __init__(self, message: str, kind: str) -> None:
        super().__init__(message)
        self.kind = kind
        #: the stream (index) whose transfer failed, where one did
        self.stream: int | None = None


_KINDS = {
    errno.ETIMEDOUT: "timeout",
    errno.ENODEV: "unplugged",
    errno.EPIPE: "stall",
    errno.EOVERFLOW: "overflow",
    errno.EACCES: "access",
    errno.EPERM: "access",
    errno.EBUSY: "busy",
}
_LIBUSB_KINDS = {
    -7: "timeout",
    -4: "unplugged",
    -9: "stall",
    -8: "overflow",
    -3: "access",
    -6: "busy",
}


def fault(e: usb.core.USBError, what: str) -> UsbFault:
    """The :class:`UsbFault` of a pyusb error (by errno, else libusb's code)."""
    kind = _KINDS.get(e.errno or 0) or _LIBUSB_KINDS.get(
        getattr(e, "backend_error_code", 0) or 0, "io"
    )
    text = f"{what}: {e.strerror or e}"
    if kind == "access":
        text += f" (no permission: install the udev rule {UDEV_RULE}, see docs/camera.md)"
    return UsbFault(text, kind)


def default_backend() -> Any:
    """pyusb's libusb1 backend over the libusb of the ``libusb-package`` wheel, else the
    system's; None when there is no libusb at all."""
    try:
        import libusb_package

        backend = libusb_package.get_libusb1_backend()
        if backend is not None:
            return backend
    except ImportError:
        pass
    import usb.backend.libusb1

    return usb.backend.libusb1.get_backend()


@dataclass(frozen=True)
class Found:
    """A UVC video function on the bus."""

    vendor_id: int
    product_id: int
    bus: int
    address: int
    serial: str
    product: str
    function: VideoFunction
    device: Any  # usb.core.Device


def _get_descriptor(dev: Any, kind: int, index: int, length: int) -> bytes:
    return bytes(dev.ctrl_transfer(0x80, spec.GET_DESCRIPTOR, (kind << 8) | index, 0, length))


def read_functions(dev: Any) -> list[VideoFunction]:
    """The UVC functions of a device, from its configuration descriptor."""
    head = _get_descriptor(dev, spec.DT_CONFIGURATION, 0, 9)
    if len(head) < 4:
        raise CameraError(f"configuration descriptor of {len(head)} bytes")
    (total,) = struct.unpack_from("<H", head, 2)
    return video_functions(
        parse_configuration(_get_descriptor(dev, spec.DT_CONFIGURATION, 0, total))
    )


def _string(dev: Any, index: int) -> str:
    if not index:
        return ""
    try:
        raw = _get_descriptor(dev, spec.DT_STRING, index, 255)
    except usb.core.USBError:
        return ""
    return raw[2 : raw[0]].decode("utf-16-le", "replace") if len(raw) >= 2 else ""


def _is_video(dev: Any) -> bool:
    """Has the device a video interface (from the descriptors the OS cached: no
    request to the device, no permission needed)?"""
    try:
        return any(i.bInterfaceClass == spec.CC_VIDEO for cfg in dev for i in cfg)
    except (usb.core.USBError, NotImplementedError):
        return False


@dataclass(frozen=True)
class Unreadable:
    """A video device on the bus that could not be read (no permission, gone)."""

    vendor_id: int
    product_id: int
    bus: int
    address: int
    fault: UsbFault | CameraError


def find_devices(backend: Any, unreadable: list[Unreadable] | None = None) -> Iterator[Found]:
    """Every UVC video function on the bus of ``backend``; a video device that cannot
    be read (no permission, gone) is passed over, and added to ``unreadable``."""
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except usb.core.USBError as e:
        raise fault(e, "list the USB devices") from None
    except usb.core.NoBackendError as e:
        raise CameraError(f"list the USB devices: {e}") from None
    for dev in devices:
        if not _is_video(dev):
            continue
        try:
            funcs = read_functions(dev)
            serial = _string(dev, dev.iSerialNumber)
            product = _string(dev, dev.iProduct)
        except (usb.core.USBError, CameraError) as e:
            if unreadable is not None:
                f = fault(e, "read its descriptors") if isinstance(e, usb.core.USBError) else e
                unreadable.append(Unreadable(dev.idVendor, dev.idProduct, dev.bus, dev.address, f))
            continue
        for f in funcs:
            yield Found(dev.idVendor, dev.idProduct, dev.bus, dev.address, serial, product, f, dev)


@dataclass(frozen=True)
class Stream:
    """A negotiated stream: its interface, format, frame size and control block."""

    interface: StreamingInterface
    format: FormatDesc
    frame: FrameDesc
    control: StreamControl

    @property
    def frame_bytes(self) -> int:
        return self.frame.width * self.frame.height * self.format.bits_per_pixel // 8


def choose(
    func: VideoFunction, fmt: str, width: int, height: int
) -> tuple[StreamingInterface, FormatDesc, FrameDesc]:
    """The streaming interface, format and frame descriptor of format ``fmt`` at
    ``width`` x ``height`` (0 x 0: the format's first frame size)."""
    guid_name = fmt if fmt in spec.FORMAT_GUIDS else fmt.lower()
    offered = []
    for vs in func.streaming:
        for f in vs.formats:
            offered.append(f"{f.name} " + ",".join(f"{fr.width}x{fr.height}" for fr in f.frames))
            if (
                f.name == guid_name
                or f.guid.hex() == guid_name
                or (fmt == "Z16" and f.name == "D16")
            ):
                for fr in f.frames:
                    if width == 0 or (fr.width, fr.height) == (width, height):
                        return vs, f, fr
    raise CameraError(
        f"no streaming interface offers {fmt} at "
        f"{'any size' if width == 0 else f'{width}x{height}'} "
        f"(offered: {'; '.join(offered) or 'none'})"
    )


class UvcDevice:
    """One camera opened for its depth (and amplitude) stream (see the module)."""

    def __init__(self, found: Found, profile: CameraProfile) -> None:
        self.found = found
        self.dev = found.device
        self.profile = profile
        self.func = found.function
        self.detached: list[int] = []
        self.claimed: list[int] = []
        self.streams: list[Stream] = []
        self._buffers: list[array.array] = []
        self._views: list[memoryview] = []

    # -- open ------------------------------------------------------------------------------
    def open(self) -> None:
        """Claim, negotiate and start the streams; on failure everything is released."""
        p = self.profile
        try:
            wanted = [p.depth_format] + ([p.amplitude_format] if p.amplitude_format else [])
            picks = [choose(self.func, f, p.width_px, p.height_px) for f in wanted]
            for vs, _, _ in picks:
                if vs.transfer != "bulk":
                    raise CameraError(
                        f"streaming interface {vs.number} is isochronous: the pyusb driver "
                        "streams bulk only (a camera the kernel serves: use V4L2, docs/camera.md)"
                    )
            try:
                self.dev.get_active_configuration()
            except usb.core.USBError:
                self.dev.set_configuration()  # not configured (no kernel driver did it)
            self._claim(self.func.control_interface)
            for vs, _, _ in picks:
                self._claim(vs.number)
            self.streams = [self._negotiate(*pick) for pick in picks]
            if p.controls.exposure_us:
                self.set_exposure_us(p.controls.exposure_us)
            if p.controls.modulation_hz:
                c = p.controls
                value = struct.pack("<I", c.modulation_hz)
                self.write_xu(bytes.fromhex(c.xu_guid), c.modulation_selector, value)
            for s in self.streams:
                buf = array.array("B", bytes(s.control.dwMaxPayloadTransferSize))
                self._buffers.append(buf)
                self._views.append(memoryview(buf))
        except usb.core.USBError as e:
            self.close()
            raise fault(e, f"{self.name}: open") from None
        except CameraError:
            self.close()
            raise

    @property
    def name(self) -> str:
        f = self.found
        return f"UVC camera {f.vendor_id:04x}:{f.product_id:04x} (bus {f.bus} address {f.address})"

    def _claim(self, number: int) -> None:
        try:
            active = self.dev.is_kernel_driver_active(number)
        except (NotImplementedError, usb.core.USBError):
            active = False  # not on this platform (libuvc: NOT_SUPPORTED is fine)
        if active:
            self.dev.detach_kernel_driver(number)
            self.detached.append(number)
        usb.util.claim_interface(self.dev, number)
        self.claimed.append(number)

    def _ctrl_in(self, req: int, selector: int, index: int, length: int) -> bytes:
        return bytes(self.dev.ctrl_transfer(spec.REQ_IN, req, selector << 8, index, length))

    def _ctrl_out(self, req: int, selector: int, index: int, data: bytes) -> None:
        self.dev.ctrl_transfer(spec.REQ_OUT, req, selector << 8, index, data)

    def _negotiate(self, vs: StreamingInterface, fmt: FormatDesc, frame: FrameDesc) -> Stream:
        n = block_length(self.func.bcd_uvc)
        interval = self.profile.interval_100ns or frame.default_interval_100ns
        if not frame.allows(interval):
            raise NegotiationError(
                f"{fmt.name} {frame.width}x{frame.height}: frame interval {interval} x 100 ns "
                f"not offered ({frame.intervals_100ns})"
            )
        asked = StreamControl(
            bmHint=1, bFormatIndex=fmt.index, bFrameIndex=frame.index, dwFrameInterval=interval
        )
        frame_bytes = frame.width * frame.height * fmt.bits_per_pixel // 8
        self._ctrl_out(spec.SET_CUR, spec.VS_PROBE_CONTROL, vs.number, asked.pack(n))
        got = StreamControl.unpack(self._ctrl_in(spec.GET_CUR, spec.VS_PROBE_CONTROL, vs.number, n))
        got = settle(asked, got, frame_bytes)
        self._ctrl_out(spec.SET_CUR, spec.VS_COMMIT_CONTROL, vs.number, got.pack(n))
        return Stream(vs, fmt, frame, got)

    # -- controls ----------------------------------------------------------------------------
    def set_exposure_us(self, us: int) -> None:
        """The camera terminal's absolute exposure time (100 us steps)."""
        if self.func.camera_terminal_id is None:
            raise CameraError(f"{self.name}: no camera terminal for the exposure control")
        index = (self.func.camera_terminal_id << 8) | self.func.control_interface
        value = struct.pack("<I", max(1, round(us / 100)))
        self._ctrl_out(spec.SET_CUR, spec.CT_EXPOSURE_TIME_ABSOLUTE_CONTROL, index, value)

    def _xu_index(self, guid: bytes) -> int:
        xu = next((x for x in self.func.extension_units if x.guid == guid), None)
        if xu is None:
            raise CameraError(f"{self.name}: no extension unit {guid.hex()}")
        return (xu.unit_id << 8) | self.func.control_interface

    def write_xu(self, guid: bytes, selector: int, value: bytes) -> None:
        """SET_CUR of an extension unit's control."""
        try:
            self._ctrl_out(spec.SET_CUR, selector, self._xu_index(guid), value)
        except usb.core.USBError as e:
            raise fault(e, f"{self.name}: extension unit control {selector}") from None

    def read_xu(self, guid: bytes, selector: int) -> bytes:
        """GET_CUR of an extension unit's control (its length from GET_LEN)."""
        xu = next((x for x in self.func.extension_units if x.guid == guid), None)
        if xu is None:
            raise CameraError(f"{self.name}: no extension unit {guid.hex()}")
        index = (xu.unit_id << 8) | self.func.control_interface
        try:
            (n,) = struct.unpack("<H", self._ctrl_in(spec.GET_LEN, selector, index, 2))
            return self._ctrl_in(spec.GET_CUR, selector, index, n)
        except usb.core.USBError as e:
            raise fault(e, f"{self.name}: extension unit {xu.unit_id} control {selector}") from None

    def read_intrinsics(self, width: int, height: int) -> Intrinsics:
        """The intrinsics from the profile's extension unit (9 float64: fx fy cx cy k1 k2
        p1 p2 k3)."""
        i = self.profile.intrinsics
        raw = self.read_xu(bytes.fromhex(i.xu_guid), i.xu_selector)
        if len(raw) != 72:
            raise CameraError(f"{self.name}: intrinsics control of {len(raw)} bytes, need 72")
        fx, fy, cx, cy, *dist = struct.unpack("<9d", raw)
        k1, k2, p1, p2, k3 = dist
        try:
            return Intrinsics(width, height, fx, fy, cx, cy, (k1, k2, p1, p2, k3))
        except ConfigError as e:  # an unprogrammed unit: zeros, NaN
            raise CameraError(f"{self.name}: the intrinsics control holds no lens: {e}") from None

    # -- streaming ---------------------------------------------------------------------------
    def read_payload(self, k: int, timeout_ms: int) -> memoryview:
        """One payload of stream ``k`` (a view of its buffer, valid until the next read).

        Raises:
            UsbFault: the transfer failed (its ``kind``).
        """
        s = self.streams[k]
        try:
            n = self.dev.read(s.interface.endpoint_address, self._buffers[k], max(1, timeout_ms))
        except usb.core.USBError as e:
            raise fault(e, f"{self.name}: stream {s.format.name}") from None
        return self._views[k][:n]

    def clear_halt(self, k: int) -> None:
        try:
            self.dev.clear_halt(self.streams[k].interface.endpoint_address)
        except usb.core.USBError as e:
            raise fault(e, f"{self.name}: clear halt") from None

    def close(self) -> None:
        """Stop the streams, release the interfaces, give them back to the kernel. Never
        raises (a device already gone has nothing to release)."""
        quiet = contextlib.suppress(usb.core.USBError, NotImplementedError)
        for s in self.streams:
            with quiet:
                self.dev.clear_halt(s.interface.endpoint_address)
        for number in reversed(self.claimed):
            with quiet:
                usb.util.release_interface(self.dev, number)
        for number in self.detached:
            with quiet:
                self.dev.attach_kernel_driver(number)
        self.claimed, self.detached, self.streams = [], [], []
        self._buffers, self._views = [], []
        with quiet:
            usb.util.dispose_resources(self.dev)
