"""The few V4L2 ioctls a capture needs, as ctypes structures, and the system calls.

Layouts from ``linux/videodev2.h`` (Linux UAPI, 64-bit: ``struct timeval`` is two
longs, the buffer's ``m`` union is 8 bytes): ``v4l2_capability`` (104 bytes),
``v4l2_fmtdesc`` (64), ``v4l2_format`` (208: ``type`` then a 200-byte union aligned to
8), ``v4l2_requestbuffers`` (20), ``v4l2_buffer`` (88). Request numbers follow the
kernel's ``_IOC(dir, 'V', nr, size)``; the tests check them against the kernel's values
(``VIDIOC_DQBUF`` = 0xC0585611, ...).

:class:`LinuxIo` is the real thing (``os.open``, ``fcntl.ioctl`` on the structure in
place, ``mmap``, ``select``); :class:`~tofcell.hw.v4l2.emulator.EmulatedIo` answers the
same calls as the kernel would, so the backend's code runs unchanged in tests.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import mmap
import os
import select
from dataclasses import dataclass
from typing import Protocol

_IOC_WRITE, _IOC_READ = 1, 2


def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


class Capability(ctypes.Structure):
    _fields_ = [
        ("driver", ctypes.c_char * 16),
        ("card", ctypes.c_char * 32),
        ("bus_info", ctypes.c_char * 32),
        ("version", ctypes.c_uint32),
        ("capabilities", ctypes.c_uint32),
        ("device_caps", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class FmtDesc(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("description", ctypes.c_char * 32),
        ("pixelformat", ctypes.c_uint32),
        ("mbus_code", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32 * 3),
    ]


class PixFormat(ctypes.Structure):
    _fields_ = [
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("pixelformat", ctypes.c_uint32),
        ("field", ctypes.c_uint32),
        ("bytesperline", ctypes.c_uint32),
        ("sizeimage", ctypes.c_uint32),
        ("colorspace", ctypes.c_uint32),
        ("priv", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("ycbcr_enc", ctypes.c_uint32),
        ("quantization", ctypes.c_uint32),
        ("xfer_func", ctypes.c_uint32),
    ]


class _FormatUnion(ctypes.Union):
    _fields_ = [("pix", PixFormat), ("raw_data", ctypes.c_uint8 * 200), ("_align", ctypes.c_void_p)]


class Format(ctypes.Structure):
    _fields_ = [("type", ctypes.c_uint32), ("fmt", _FormatUnion)]


class RequestBuffers(ctypes.Structure):
    _fields_ = [
        ("count", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("memory", ctypes.c_uint32),
        ("capabilities", ctypes.c_uint32),
        ("flags", ctypes.c_uint8),
        ("reserved", ctypes.c_uint8 * 3),
    ]


class TimeVal(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class TimeCode(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("frames", ctypes.c_uint8),
        ("seconds", ctypes.c_uint8),
        ("minutes", ctypes.c_uint8),
        ("hours", ctypes.c_uint8),
        ("userbits", ctypes.c_uint8 * 4),
    ]


class _BufferM(ctypes.Union):
    _fields_ = [
        ("offset", ctypes.c_uint32),
        ("userptr", ctypes.c_ulong),
        ("planes", ctypes.c_void_p),
        ("fd", ctypes.c_int32),
    ]


class Buffer(ctypes.Structure):
    _fields_ = [
        ("index", ctypes.c_uint32),
        ("type", ctypes.c_uint32),
        ("bytesused", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("field", ctypes.c_uint32),
        ("timestamp", TimeVal),
        ("timecode", TimeCode),
        ("sequence", ctypes.c_uint32),
        ("memory", ctypes.c_uint32),
        ("m", _BufferM),
        ("length", ctypes.c_uint32),
        ("reserved2", ctypes.c_uint32),
        ("request_fd", ctypes.c_int32),
    ]


VIDIOC_QUERYCAP = _ioc(_IOC_READ, 0, ctypes.sizeof(Capability))
VIDIOC_ENUM_FMT = _ioc(_IOC_READ | _IOC_WRITE, 2, ctypes.sizeof(FmtDesc))
VIDIOC_G_FMT = _ioc(_IOC_READ | _IOC_WRITE, 4, ctypes.sizeof(Format))
VIDIOC_S_FMT = _ioc(_IOC_READ | _IOC_WRITE, 5, ctypes.sizeof(Format))
VIDIOC_REQBUFS = _ioc(_IOC_READ | _IOC_WRITE, 8, ctypes.sizeof(RequestBuffers))
VIDIOC_QUERYBUF = _ioc(_IOC_READ | _IOC_WRITE, 9, ctypes.sizeof(Buffer))
VIDIOC_QBUF = _ioc(_IOC_READ | _IOC_WRITE, 15, ctypes.sizeof(Buffer))
VIDIOC_DQBUF = _ioc(_IOC_READ | _IOC_WRITE, 17, ctypes.sizeof(Buffer))
VIDIOC_STREAMON = _ioc(_IOC_WRITE, 18, ctypes.sizeof(ctypes.c_int))
VIDIOC_STREAMOFF = _ioc(_IOC_WRITE, 19, ctypes.sizeof(ctypes.c_int))

#: the requests by number, to name the one that failed
REQUEST_NAMES = {
    VIDIOC_QUERYCAP: "VIDIOC_QUERYCAP",
    VIDIOC_ENUM_FMT: "VIDIOC_ENUM_FMT",
    VIDIOC_G_FMT: "VIDIOC_G_FMT",
    VIDIOC_S_FMT: "VIDIOC_S_FMT",
    VIDIOC_REQBUFS: "VIDIOC_REQBUFS",
    VIDIOC_QUERYBUF: "VIDIOC_QUERYBUF",
    VIDIOC_QBUF: "VIDIOC_QBUF",
    VIDIOC_DQBUF: "VIDIOC_DQBUF",
    VIDIOC_STREAMON: "VIDIOC_STREAMON",
    VIDIOC_STREAMOFF: "VIDIOC_STREAMOFF",
}

BUF_TYPE_VIDEO_CAPTURE = 1
MEMORY_MMAP = 1
FIELD_NONE = 1
CAP_VIDEO_CAPTURE = 0x00000001
CAP_STREAMING = 0x04000000
CAP_DEVICE_CAPS = 0x80000000
BUF_FLAG_ERROR = 0x00000040


def fourcc(code: str) -> int:
    """The V4L2 pixel format of a four-character code (``"Z16 "``)."""
    b = code.encode("ascii")
    if len(b) != 4:
        raise ValueError(f"fourcc {code!r} is not four characters")
    return int.from_bytes(b, "little")


def fourcc_name(value: int) -> str:
    return value.to_bytes(4, "little").decode("ascii", "replace")


class Io(Protocol):
    """The system calls of a capture (the kernel's, or the emulator's)."""

    def open(self, path: str) -> int: ...
    def close(self, fd: int) -> None: ...
    def ioctl(self, fd: int, request: int, arg: ctypes.Structure | ctypes.c_int) -> None: ...
    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap | memoryview: ...
    def wait_readable(self, fds: list[int], timeout_s: float) -> list[int]: ...


class LinuxIo:
    """The kernel's V4L2 (``/dev/videoN``)."""

    def open(self, path: str) -> int:
        return os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def close(self, fd: int) -> None:
        os.close(fd)

    def ioctl(self, fd: int, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        fcntl.ioctl(fd, request, arg, True)  # the structure filled in place

    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap:
        return mmap.mmap(fd, length, mmap.MAP_SHARED, mmap.PROT_READ, offset=offset)

    def wait_readable(self, fds: list[int], timeout_s: float) -> list[int]:
        ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        return ready


class IoctlError(OSError):
    """An ioctl failed: its errno and strerror, the node's ``path`` and the
    ``request``'s name (``VIDIOC_DQBUF``)."""

    def __init__(self, e: OSError, path: str, request: int) -> None:
        super().__init__(e.errno, e.strerror or str(e))
        self.path = path
        self.request = REQUEST_NAMES.get(request, f"ioctl 0x{request:08x}")

    def __str__(self) -> str:
        return f"{self.path}: {self.request}: {self.strerror}"


def call(io: Io, fd: int, path: str, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
    """``io.ioctl``; a failure (but EAGAIN, "nothing yet") as :class:`IoctlError`."""
    try:
        io.ioctl(fd, request, arg)
    except BlockingIOError:
        raise
    except OSError as e:
        raise IoctlError(e, path, request) from None


@dataclass(frozen=True)
class NodeCaps:
    """What a node says it is (VIDIOC_QUERYCAP) and the capture formats it offers
    (VIDIOC_ENUM_FMT, FourCC names in its order)."""

    card: str
    bus_info: str
    capture: bool
    streaming: bool
    formats: tuple[str, ...]


#: ENUM_FMT indices asked at most (a driver ends its list with EINVAL)
MAX_FORMATS = 64


def query_node(io: Io, fd: int, path: str) -> NodeCaps:
    """QUERYCAP and ENUM_FMT of an open node (the device's capabilities when the
    driver gives the node's own, V4L2_CAP_DEVICE_CAPS).

    Raises:
        IoctlError: a request failed (ENUM_FMT's EINVAL is the list's end, not one).
    """
    cap = Capability()
    call(io, fd, path, VIDIOC_QUERYCAP, cap)
    caps = cap.device_caps if cap.capabilities & CAP_DEVICE_CAPS else cap.capabilities
    formats = []
    for i in range(MAX_FORMATS):
        d = FmtDesc(index=i, type=BUF_TYPE_VIDEO_CAPTURE)
        try:
            call(io, fd, path, VIDIOC_ENUM_FMT, d)
        except IoctlError as e:
            if e.errno == errno.EINVAL:
                break
            raise
        formats.append(fourcc_name(d.pixelformat))
    return NodeCaps(
        cap.card.decode("utf-8", "replace"),
        cap.bus_info.decode("utf-8", "replace"),
        bool(caps & CAP_VIDEO_CAPTURE),
        bool(caps & CAP_STREAMING),
        tuple(formats),
    )
