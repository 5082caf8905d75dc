"""An emulated UVC depth camera as the kernel's uvcvideo serves it: two V4L2 capture
nodes (Z16 depth, Y16 amplitude) answering the ioctls of :mod:`~tofcell.hw.v4l2.ioctl`
as the kernel does (QUERYCAP, ENUM_FMT, G/S_FMT, REQBUFS, QUERYBUF, QBUF, DQBUF,
STREAMON, STREAMOFF), with memory-mapped buffers filled with the simulator's frames
(depth in whole millimetres, 0 invalid; :func:`~tofcell.hw.uvc.emulator.encode_frame`),
a per-node ``sequence`` from STREAMON and CLOCK_MONOTONIC-like timestamps at the
capture time. So the real ``v4l2://`` code runs in tests without a ``/dev/video*``.

Time is virtual (:class:`~tofcell.hw.uvc.emulator.EmuClock`): a node delivers its next
capture when asked, and the clock moves to that capture's time. Faults: a node path
that does not exist (ENOENT), no permission (EACCES at open), ``unplug()`` (ENODEV from
every call), ``error_every`` (every n-th buffer carries V4L2_BUF_FLAG_ERROR) and
``short_every`` (every n-th buffer is a byte short: ``bytesused`` wrong) and
``lose_every`` (every n-th capture lost by that node: its sequence skips) and
``stopped`` (the camera sends nothing: no buffer fills, the nodes stay open) and
``failing`` (every DQBUF fails with EIO; the nodes open again fine) and ``busy``
(another process streams: S_FMT and REQBUFS answer EBUSY).
"""

from __future__ import annotations

import ctypes
import errno
import math
import os
from dataclasses import dataclass, field

from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import Scenario
from tofcell.hw.uvc.emulator import EmuClock, encode_frame
from tofcell.hw.v4l2 import ioctl as v

#: the monotonic clock's reading at the emulated camera's power-on (ns)
BOOT_NS = 1_000_000_000_000


def _err(code: int) -> OSError:
    return OSError(code, os.strerror(code))


@dataclass
class NodeState:
    """One capture node: its format, buffers and queues."""

    path: str
    kind: str  # "depth" or "amplitude"
    pixfmt: int
    bytes_per_pixel: int
    fmt_set: bool = False
    buffers: list[bytearray] = field(default_factory=list)
    queued: list[int] = field(default_factory=list)
    streaming: bool = False
    sequence: int = 0
    next_index: int = 0
    #: (sequence, capture index, timestamp ns, bytes) of every buffer filled
    served: list[tuple[int, int, int, bytes]] = field(default_factory=list)
    error_every: int = 0
    short_every: int = 0
    #: every n-th capture is lost by this node (its sequence skips it, as the
    #: kernel's does for a frame it dropped)
    lose_every: int = 0


class EmulatedCamera:
    """The camera behind the nodes: the simulated cell and its clock (see the module)."""

    def __init__(
        self,
        scenario: Scenario,
        seed: int = 0,
        depth_path: str = "/dev/video0",
        amplitude_path: str = "/dev/video2",
        clock: EmuClock | None = None,
    ) -> None:
        self.cell = SimCell(scenario, seed, endless=True)
        self.fps = scenario.fps
        self.height, self.width = self.cell.intrinsics.shape
        self.clock = clock or EmuClock()
        self.plugged = True
        self.denied = False
        #: the camera sends nothing (the nodes stay open; no buffer fills)
        self.stopped = False
        #: every DQBUF fails with EIO (the nodes open and stream, no buffer comes)
        self.failing = False
        #: another process streams from the nodes: S_FMT and REQBUFS answer EBUSY (as
        #: uvcvideo does to a file handle that is not the stream's owner)
        self.busy = False
        self.nodes = {
            depth_path: NodeState(depth_path, "depth", v.fourcc("Z16 "), 2),
            amplitude_path: NodeState(amplitude_path, "amplitude", v.fourcc("Y16 "), 2),
        }
        self._cache: tuple[int, bytes, bytes] | None = None

    def unplug(self) -> None:
        self.plugged = False

    def replug(self) -> None:
        self.plugged = True
        for n in self.nodes.values():
            n.buffers.clear()
            n.queued.clear()
            n.streaming = n.fmt_set = False

    def frame_bytes(self, index: int) -> tuple[bytes, bytes]:
        if self._cache is None or self._cache[0] != index:
            f = self.cell.frame(index)
            self._cache = (index, *encode_frame(f.depth_m, f.amplitude))
        return self._cache[1], self._cache[2]

    def next_capture(self) -> int:
        """The index of the first capture at or after the clock's time."""
        return math.ceil(self.clock.now_ns() * self.fps / 1e9 - 1e-6)

    def capture_ns(self, index: int) -> int:
        """The capture time of frame ``index`` on the emulator's clock."""
        return round(index * 1e9 / self.fps)


class EmulatedIo:
    """:class:`~tofcell.hw.v4l2.ioctl.Io` over :class:`EmulatedCamera` nodes."""

    def __init__(self, camera: EmulatedCamera) -> None:
        self.camera = camera
        #: the open file descriptors and their nodes
        self.fds: dict[int, NodeState] = {}
        self._next_fd = 100
        #: opens that succeeded
        self.opens = 0

    def _node(self, fd: int) -> NodeState:
        if not self.camera.plugged:
            raise _err(errno.ENODEV)
        return self.fds[fd]

    def open(self, path: str) -> int:
        cam = self.camera
        if path not in cam.nodes or not cam.plugged:
            raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), path)
        if cam.denied:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), path)
        fd = self._next_fd
        self._next_fd += 1
        self.opens += 1
        self.fds[fd] = cam.nodes[path]
        return fd

    def close(self, fd: int) -> None:
        n = self.fds.pop(fd)
        n.streaming = False
        n.buffers.clear()
        n.queued.clear()

    def mmap(self, fd: int, length: int, offset: int) -> memoryview:
        n = self._node(fd)
        i = offset // max(1, len(n.buffers[0]))
        return memoryview(n.buffers[i])[:length]

    def wait_readable(self, fds: list[int], timeout_s: float) -> list[int]:
        ready = []
        for fd in fds:
            n = self.fds[fd]
            # a device gone or failing is "readable" (POLLERR): the DQBUF says why
            cam = self.camera
            broken = not cam.plugged or cam.failing
            if broken or (n.streaming and n.queued and not cam.stopped):
                ready.append(fd)
        if not ready:
            self.camera.clock.sleep(timeout_s)
        return ready

    def ioctl(self, fd: int, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        n = self._node(fd)
        cam = self.camera
        if request == v.VIDIOC_QUERYCAP:
            assert isinstance(arg, v.Capability)
            arg.driver, arg.card = b"uvcvideo", b"Emulated ToF depth camera"
            arg.bus_info = b"usb-0000:00:14.0-1"
            arg.capabilities = v.CAP_VIDEO_CAPTURE | v.CAP_STREAMING | v.CAP_DEVICE_CAPS
            arg.device_caps = v.CAP_VIDEO_CAPTURE | v.CAP_STREAMING
        elif request == v.VIDIOC_ENUM_FMT:
            assert isinstance(arg, v.FmtDesc)
            if arg.index != 0 or arg.type != v.BUF_TYPE_VIDEO_CAPTURE:
                raise _err(errno.EINVAL)
            arg.pixelformat = n.pixfmt
            arg.description = v.fourcc_name(n.pixfmt).encode()
        elif request in (v.VIDIOC_S_FMT, v.VIDIOC_G_FMT):
            assert isinstance(arg, v.Format)
            if arg.type != v.BUF_TYPE_VIDEO_CAPTURE:
                raise _err(errno.EINVAL)
            if request == v.VIDIOC_S_FMT and (n.buffers or cam.busy):
                raise _err(errno.EBUSY)
            p = arg.fmt.pix  # the driver answers with what it does: its one format
            p.width, p.height, p.pixelformat = cam.width, cam.height, n.pixfmt
            p.field = v.FIELD_NONE
            p.bytesperline = cam.width * n.bytes_per_pixel
            p.sizeimage = p.bytesperline * cam.height
            n.fmt_set = n.fmt_set or request == v.VIDIOC_S_FMT
        elif request == v.VIDIOC_REQBUFS:
            assert isinstance(arg, v.RequestBuffers)
            if cam.busy:
                raise _err(errno.EBUSY)
            if arg.memory != v.MEMORY_MMAP or n.streaming:
                raise _err(errno.EINVAL if not n.streaming else errno.EBUSY)
            size = cam.width * cam.height * n.bytes_per_pixel
            arg.count = min(arg.count, 8)
            n.buffers = [bytearray(size) for _ in range(arg.count)]
            n.queued.clear()
        elif request == v.VIDIOC_QUERYBUF:
            assert isinstance(arg, v.Buffer)
            if arg.index >= len(n.buffers):
                raise _err(errno.EINVAL)
            arg.length = len(n.buffers[arg.index])
            arg.m.offset = arg.index * arg.length
        elif request == v.VIDIOC_QBUF:
            assert isinstance(arg, v.Buffer)
            if arg.index >= len(n.buffers) or arg.index in n.queued:
                raise _err(errno.EINVAL)
            n.queued.append(arg.index)
        elif request == v.VIDIOC_DQBUF:
            assert isinstance(arg, v.Buffer)
            if cam.failing:
                raise _err(errno.EIO)
            if not n.streaming or not n.queued or cam.stopped:
                raise _err(errno.EAGAIN)
            self._fill(n, arg)
        elif request == v.VIDIOC_STREAMON:
            if not n.buffers:
                raise _err(errno.EINVAL)
            n.streaming = True
            n.sequence = -1  # the first buffer after STREAMON is 0
            n.next_index = cam.next_capture()
        elif request == v.VIDIOC_STREAMOFF:
            n.streaming = False
            n.queued.clear()
        else:
            raise _err(errno.ENOTTY)

    def _fill(self, n: NodeState, arg: v.Buffer) -> None:
        """The next capture into the oldest queued buffer (the clock moves to it)."""
        cam = self.camera
        i = n.queued.pop(0)
        k = max(n.next_index, cam.next_capture())
        if n.lose_every and (k + 1) % n.lose_every == 0:
            k += 1
            n.sequence += 1
        cam.clock.wait_until(cam.capture_ns(k))
        depth, amp = cam.frame_bytes(k)
        data = depth if n.kind == "depth" else amp
        buf = n.buffers[i]
        buf[:] = data
        used = len(data)
        n.sequence += 1
        seq = n.sequence
        flags = 0
        if n.error_every and (seq + 1) % n.error_every == 0:
            flags |= v.BUF_FLAG_ERROR
        if n.short_every and (seq + 1) % n.short_every == 0:
            used -= 1
        ts = (BOOT_NS + cam.capture_ns(k)) // 1000 * 1000  # a timeval: microseconds
        n.served.append((seq, k, ts, bytes(data)))
        n.next_index = k + 1
        arg.index, arg.bytesused, arg.flags, arg.sequence = i, used, flags, seq
        arg.field, arg.memory, arg.length = v.FIELD_NONE, v.MEMORY_MMAP, len(buf)
        arg.timestamp.tv_sec, arg.timestamp.tv_usec = divmod(ts // 1000, 1_000_000)


class EmuHostClock:
    """The host's clocks as the emulated camera sees them: CLOCK_MONOTONIC from
    :data:`BOOT_NS`, the epoch ``epoch_ns`` at the emulator's start."""

    def __init__(self, clock: EmuClock, epoch_ns: int) -> None:
        self._clock, self._epoch = clock, epoch_ns

    def now_ns(self) -> int:
        return int(self._epoch + self._clock.now_ns())

    def mono_ns(self) -> int:
        return int(BOOT_NS + self._clock.now_ns())

    def sleep(self, seconds: float) -> None:
        self._clock.sleep(seconds)
