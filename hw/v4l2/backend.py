"""``v4l2:///dev/videoN?profile=P&amplitude=/dev/videoM`` — a UVC depth camera that the
kernel's uvcvideo serves, read through our own V4L2 ioctl layer (:mod:`.ioctl`).

The depth node (the URI's path) and, if ``amplitude`` names one, the amplitude node are
each opened, checked (VIDIOC_QUERYCAP: a video capture node that streams), asked for the
profile's format (VIDIOC_ENUM_FMT, VIDIOC_S_FMT: Z16/D16 -> ``Z16 ``, Y16 -> ``Y16 ``,
Y8/GREY -> ``GREY``, a vendor GUID -> its FourCC) at the profile's size, given
:data:`BUFFERS` memory-mapped buffers (VIDIOC_REQBUFS, VIDIOC_QUERYBUF, mmap,
VIDIOC_QBUF) and started (VIDIOC_STREAMON). A grab waits (select) for a buffer,
dequeues it (VIDIOC_DQBUF), copies its bytes out and queues it again: the driver's
16-bit words reach :func:`~tofcell.hw.uvc.convert.depth_from_codes` untouched, through
the same profile code as ``uvc://`` (unit, z-depth or radial, invalid codes).

Depth and amplitude are paired by the buffers' timestamps (within half a frame
interval of the profile's ``fps``, else 1/120 s); the frame counter is the depth node's
``sequence`` (a frame the driver dropped is a gap), continued across a reopen. A buffer
with V4L2_BUF_FLAG_ERROR or the wrong ``bytesused`` is dropped, counted in
:attr:`V4l2Camera.drops` and raised as :class:`~tofcell.hw.errors.FrameError`. A node
that goes away (ENODEV) or fails is closed and opened again with back-off inside later
grabs, as ``uvc://`` does, and the cause is :attr:`Camera.fault`.

``v4l2://emulated?scenario=S&seed=N&amplitude=0|1&frames=F`` drives the same code
through :mod:`~tofcell.hw.v4l2.emulator` (virtual time; the stream ends after ``F``
frames, 0 the default: never). Intrinsics come from the profile (or
``nominal_intrinsics=1``): an extension unit is not reached through V4L2 here.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import grp
import logging
import os
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.camera import Camera, bool_param, check_params, int_param
from tofcell.hw.errors import CameraError, ConfigError, EndOfStream, FrameError, FrameTimeout
from tofcell.hw.faults import FaultCause
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.reconnect import Reconnector, keeps_fault
from tofcell.hw.uvc.backend import (
    RESTART_S,
    HostClock,
    SystemClock,
    Unavailable,
    cause_of,
)
from tofcell.hw.uvc.convert import amplitude_from_codes, depth_from_codes, z_per_range
from tofcell.hw.uvc.profile import GENERIC, CameraProfile, IntrinsicsProfile, load_profile
from tofcell.hw.v4l2 import ioctl as v

log = logging.getLogger("tofcell.v4l2")

PARAMS = ("profile", "amplitude", "nominal_intrinsics")
EMULATED_PARAMS = ("profile", "scenario", "seed", "amplitude", "frames")
#: memory-mapped buffers per node
BUFFERS = 4
#: the profile's format names -> V4L2 FourCC (uvcvideo serves UVC's D16 as Z16)
FOURCC = {"Z16": "Z16 ", "D16": "Z16 ", "Y16": "Y16 ", "Y8": "GREY", "GREY": "GREY"}
#: bytes per pixel of the formats the backend converts
BYTES_PER_PIXEL = {"Z16 ": 2, "Y16 ": 2, "GREY": 1}

ERRNO_CAUSE = {
    errno.ENODEV: FaultCause.UNPLUGGED,
    errno.ENXIO: FaultCause.UNPLUGGED,
    errno.ENOENT: FaultCause.ABSENT,
    errno.EACCES: FaultCause.NO_PERMISSION,
    errno.EPERM: FaultCause.NO_PERMISSION,
    errno.EBUSY: FaultCause.BUSY,
}


def pixel_format(name: str) -> str:
    """The V4L2 FourCC of a profile's format name or vendor GUID (its first 4 bytes)."""
    if name in FOURCC:
        return FOURCC[name]
    try:
        guid = bytes.fromhex(name)
    except ValueError:
        guid = b""
    if len(guid) != 16:
        raise ConfigError(f"format {name!r}: Z16, D16, Y16, Y8, GREY or a 32-hex-digit GUID")
    return guid[:4].decode("latin-1")


def check_profile(uri: str, profile: CameraProfile, amplitude_path: str) -> None:
    """The profile's formats are ones the backend can ask a node for, and an amplitude
    node has a format to be asked for: checked at the URI, before any node is opened.

    Raises:
        ConfigError: one line naming the URI, the profile and its field.
    """
    where = f"camera URI {uri!r}: profile {profile.name}"
    try:
        pixel_format(profile.depth_format)
    except ConfigError as e:
        raise ConfigError(f"{where}: depth_format: {e}") from None
    if not amplitude_path:
        return
    if not profile.amplitude_format:
        raise ConfigError(
            f"{where} has no amplitude_format, but amplitude={amplitude_path} names a node "
            "(give the profile's amplitude format, or drop amplitude=)"
        )
    try:
        pixel_format(profile.amplitude_format)
    except ConfigError as e:
        raise ConfigError(f"{where}: amplitude_format: {e}") from None


def permission_hint(path: str) -> str:
    """Who may open ``path``: its group (the service's user needs it)."""
    try:
        st = os.stat(path)
        group = grp.getgrgid(st.st_gid).gr_name
        mode = f"mode {st.st_mode & 0o777:o}, "
    except (OSError, KeyError):
        group, mode = "video", ""
    return (
        f"{mode}group {group}: the service's user needs that group "
        f"(SupplementaryGroups={group} in the unit), docs/camera.md"
    )


@dataclass(frozen=True)
class Captured:
    """One dequeued buffer, its bytes copied out."""

    sequence: int
    timestamp_ns: int
    data: bytes
    flags: int


class Node:
    """One V4L2 capture node opened for one format (see the module)."""

    def __init__(self, io: v.Io, path: str, uri: str) -> None:
        self.io, self.path, self.uri = io, path, uri
        self.fd = -1
        self.card = ""
        self.width = self.height = self.bytes_per_pixel = 0
        self.frame_bytes = 0
        self._maps: list[Any] = []
        self._streaming = False

    def _ioctl(self, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        v.call(self.io, self.fd, self.path, request, arg)

    def _fail(self, what: str, e: OSError) -> Unavailable:
        cause = ERRNO_CAUSE.get(e.errno or 0, FaultCause.IO)
        if isinstance(e, v.IoctlError):
            what = f"{what}: {e.request}"
        text = f"{self.uri}: {self.path}: {what}: {e.strerror or e}"
        if cause is FaultCause.NO_PERMISSION:
            text += f" (no permission: {permission_hint(self.path)})"
        return Unavailable(text, cause)

    def open(self, fmt_name: str, width: int, height: int) -> None:
        """Open, check, set the format, map the buffers, start streaming; on failure
        everything is released and :class:`Unavailable` says why."""
        try:
            self.fd = self.io.open(self.path)
        except FileNotFoundError:
            raise Unavailable(
                f"{self.uri}: {self.path} does not exist (no V4L2 device there: "
                "ls /dev/video*; docs/camera.md)",
                FaultCause.ABSENT,
            ) from None
        except OSError as e:
            raise self._fail("open", e) from None
        try:
            self._setup(pixel_format(fmt_name), fmt_name, width, height)
        except OSError as e:
            self.close()
            raise self._fail("set up", e) from None
        except BaseException:  # whatever it is, the node is not left open
            self.close()
            raise

    def _refuse(self, text: str) -> Unavailable:
        return Unavailable(f"{self.uri}: {self.path} ({self.card}): {text}", FaultCause.REFUSED)

    def _setup(self, want: str, fmt_name: str, width: int, height: int) -> None:
        node = v.query_node(self.io, self.fd, self.path)
        self.card = node.card
        if not node.capture:
            raise self._refuse("not a video capture node (a metadata node? try the next one)")
        if not node.streaming:
            raise self._refuse("does not stream (no VIDIOC_STREAMON)")
        offered = node.formats
        if want not in offered:
            raise self._refuse(
                f"does not offer {fmt_name} ({want.strip()}); offers {', '.join(offered) or 'none'}"
            )
        f = v.Format(type=v.BUF_TYPE_VIDEO_CAPTURE)
        self._ioctl(v.VIDIOC_G_FMT, f)
        p = f.fmt.pix
        if width:
            p.width, p.height = width, height
        p.pixelformat, p.field = v.fourcc(want), v.FIELD_NONE
        self._ioctl(v.VIDIOC_S_FMT, f)
        got = v.fourcc_name(p.pixelformat)
        if got != want or (width and (p.width, p.height) != (width, height)):
            raise self._refuse(
                f"asked for {want.strip()} {width}x{height}, the driver set "
                f"{got.strip()} {p.width}x{p.height}"
            )
        bpp = BYTES_PER_PIXEL.get(want) or max(1, p.bytesperline // max(1, p.width))
        if p.bytesperline != p.width * bpp:
            raise self._refuse(f"rows of {p.bytesperline} bytes for {p.width} pixels (padded)")
        self.width, self.height, self.bytes_per_pixel = p.width, p.height, bpp
        self.frame_bytes = p.width * p.height * bpp
        rb = v.RequestBuffers(count=BUFFERS, type=v.BUF_TYPE_VIDEO_CAPTURE, memory=v.MEMORY_MMAP)
        self._ioctl(v.VIDIOC_REQBUFS, rb)
        if rb.count < 2:
            raise self._refuse(f"gave {rb.count} buffers (need 2)")
        for i in range(rb.count):
            b = v.Buffer(index=i, type=v.BUF_TYPE_VIDEO_CAPTURE, memory=v.MEMORY_MMAP)
            self._ioctl(v.VIDIOC_QUERYBUF, b)
            self._maps.append(self.io.mmap(self.fd, b.length, b.m.offset))
        for i in range(rb.count):
            b = v.Buffer(index=i, type=v.BUF_TYPE_VIDEO_CAPTURE, memory=v.MEMORY_MMAP)
            self._ioctl(v.VIDIOC_QBUF, b)
        self._ioctl(v.VIDIOC_STREAMON, ctypes.c_int(v.BUF_TYPE_VIDEO_CAPTURE))
        self._streaming = True

    def dequeue(self) -> Captured | None:
        """The next filled buffer (None: none ready), given back to the driver.

        Raises:
            OSError: the driver's error (ENODEV: the camera went away).
        """
        b = v.Buffer(type=v.BUF_TYPE_VIDEO_CAPTURE, memory=v.MEMORY_MMAP)
        try:
            self._ioctl(v.VIDIOC_DQBUF, b)
        except BlockingIOError:
            return None
        data = bytes(self._maps[b.index][: b.bytesused])
        self._ioctl(v.VIDIOC_QBUF, b)
        ts = b.timestamp.tv_sec * 1_000_000_000 + b.timestamp.tv_usec * 1000
        return Captured(b.sequence, ts, data, b.flags)

    def close(self) -> None:
        """Stop, unmap, close. Never raises (a node already gone has nothing to stop)."""
        if self.fd < 0:
            return
        quiet = contextlib.suppress(OSError)
        if self._streaming:
            with quiet:
                self.io.ioctl(self.fd, v.VIDIOC_STREAMOFF, ctypes.c_int(v.BUF_TYPE_VIDEO_CAPTURE))
        for m in self._maps:
            with quiet, contextlib.suppress(BufferError, ValueError):
                if hasattr(m, "close"):
                    m.close()
        self._maps, self._streaming = [], False
        with quiet:
            self.io.close(self.fd)
        self.fd = -1


class V4l2Camera(Camera):
    """A UVC depth camera through the kernel's V4L2 nodes (see the module)."""

    def __init__(
        self,
        uri: str,
        profile: CameraProfile,
        depth_path: str,
        amplitude_path: str = "",
        io: v.Io | None = None,
        clock: HostClock | None = None,
        nominal_intrinsics: bool = False,
        paced: bool = True,
    ) -> None:
        super().__init__(uri)
        self.profile = profile
        self.paths = [depth_path] + ([amplitude_path] if amplitude_path else [])
        self.io: v.Io = io or v.LinuxIo()
        self.clock: HostClock = clock or SystemClock()
        self.nominal_intrinsics = nominal_intrinsics
        self._paced = paced
        self.emulator: Any = None
        #: frames dropped, by reason ("error_flag", "wrong_length", "unpaired")
        self.drops: Counter[str] = Counter()
        #: raw bytes of the last frame handed on: (depth, amplitude or None)
        self.last_raw: tuple[bytes, bytes | None] | None = None
        self.intrinsics: Intrinsics | None = None
        self._nodes: list[Node] = []
        self._pending: list[deque[Captured]] = []
        self._z_per_range: NDArray[np.float32] | None = None
        self._half_ns = round(0.5e9 / profile.fps) if profile.fps > 0 else 8_333_333
        self._seq_base: int | None = None
        self._epoch_offset_ns = 0
        self._reconnector = Reconnector(uri, self.clock, log)
        #: the stream ends after this many frames (0: never; the emulated camera's
        #: ``frames``, for runs of a fixed length)
        self.max_frames = 0
        #: time spent waiting for a buffer in vain since the last one (ns)
        self._quiet_ns = 0

    @classmethod
    def from_uri(cls, uri: str, target: str, params: dict[str, str]) -> V4l2Camera:
        if target == "emulated":
            return _emulated(uri, params)
        check_params(params, PARAMS, uri)
        if not target.startswith("/"):
            raise ConfigError(
                f"camera URI {uri!r}: {target!r} is not a device path (v4l2:///dev/video2)"
            )
        profile = load_profile(params.get("profile", GENERIC))
        amplitude = params.get("amplitude", "")
        if amplitude and not amplitude.startswith("/"):
            raise ConfigError(f"camera URI {uri!r}: amplitude={amplitude!r} is not a device path")
        nominal = bool_param(params, "nominal_intrinsics", False, uri)
        check_profile(uri, profile, amplitude)
        return cls(uri, profile, target, amplitude, nominal_intrinsics=nominal)

    @property
    def paced(self) -> bool:
        return self._paced

    # -- connection ----------------------------------------------------------------------
    def _connect(self) -> None:
        p = self.profile
        formats = [p.depth_format, p.amplitude_format]
        nodes: list[Node] = []
        try:
            for path, fmt in zip(self.paths, formats, strict=False):
                node = Node(self.io, path, self.uri)
                node.open(fmt, p.width_px, p.height_px)
                nodes.append(node)
            d = nodes[0]
            for n in nodes[1:]:
                if (n.width, n.height) != (d.width, d.height):
                    raise Unavailable(
                        f"{self.uri}: amplitude {n.width}x{n.height} ({n.path}) is not "
                        f"depth's {d.width}x{d.height}",
                        FaultCause.REFUSED,
                    )
            if nodes[0].bytes_per_pixel != 2:
                raise Unavailable(
                    f"{self.uri}: depth {p.depth_format} is not 16-bit", FaultCause.REFUSED
                )
            intr = self._intrinsics(d.width, d.height)
        except BaseException:  # whatever it is, no node is left open (streaming)
            for n in nodes:
                n.close()
            raise
        self.intrinsics = intr
        if p.depth_kind == "radial":
            self._z_per_range = z_per_range(intr)
        self._nodes = nodes
        self._pending = [deque() for _ in nodes]
        self._seq_base = None
        self._epoch_offset_ns = self.clock.now_ns() - self.clock.mono_ns()
        self._quiet_ns = 0
        self._fault = None

    def _intrinsics(self, w: int, h: int) -> Intrinsics:
        p = self.profile
        fixed = p.fixed_intrinsics()
        if fixed is not None:
            if fixed.shape != (h, w):
                raise Unavailable(
                    f"{self.uri}: profile {p.name} intrinsics are {fixed.width}x"
                    f"{fixed.height}, the stream {w}x{h}",
                    FaultCause.REFUSED,
                )
            return fixed
        if self.nominal_intrinsics:
            log.warning("%s: nominal intrinsics (fx = fy = %d px): not for measuring", self.uri, w)
            return Intrinsics(w, h, float(w), float(w), (w - 1) / 2, (h - 1) / 2)
        how = (
            "reads them from an extension unit, which v4l2:// does not reach (use uvc://)"
            if p.intrinsics.source == "xu"
            else "has no intrinsics"
        )
        raise Unavailable(
            f"{self.uri}: profile {p.name} {how}: give them in the profile, or "
            "nominal_intrinsics=1 to calibrate them with tofcell intrinsics (docs/camera.md)",
            FaultCause.REFUSED,
        )

    def _open_internal(self) -> None:
        try:
            self._connect()
        except CameraError as e:
            self._set_fault(cause_of(e), str(e))
            raise

    def _close_internal(self) -> None:
        for n in self._nodes:
            n.close()
        self._nodes = []

    def _disconnect(self, cause: FaultCause, why: str) -> None:
        self._close_internal()
        self._set_fault(cause, why)
        self._reconnector.lost(why)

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

    # -- frames ----------------------------------------------------------------------------
    def _grab_internal(self, timeout_s: float) -> Frame:
        if self.max_frames and self.delivered >= self.max_frames:
            raise EndOfStream(f"{self.uri}: end after {self.max_frames} frames")
        deadline = self.clock.mono_ns() + round(timeout_s * 1e9)
        while True:
            if not self._nodes:
                self._reconnect(deadline)
            try:
                frame = self._next_frame(deadline)
            except OSError as e:  # an IoctlError names the node and the request
                cause = ERRNO_CAUSE.get(e.errno or 0, FaultCause.IO)
                self._disconnect(cause, f"{self.uri}: {e}")
                continue
            if self._reconnector.good_frame():
                self.reconnects += 1
            return frame

    def _head(self, k: int, deadline_ns: int) -> Captured:
        """The oldest buffer of node ``k``, waiting for one until ``deadline_ns``.

        The driver fills queued buffers while nobody grabs, so the time between two
        grabs is no silence: the stream has stopped only when waits for a buffer came
        back empty for :data:`RESTART_S` in all since the last buffer (the time spent
        waiting, in this grab and the ones before it, never the time between grabs)."""
        node, q = self._nodes[k], self._pending[k]
        while not q:
            now = self.clock.mono_ns()
            left_s = (deadline_ns - now) / 1e9
            if left_s <= 0:
                message = f"{self.uri}: no frame within the timeout"
                self._set_fault(FaultCause.TIMEOUT, message)
                raise FrameTimeout(message)
            wait_s = min(left_s, RESTART_S - self._quiet_ns / 1e9)
            if self.io.wait_readable([node.fd], max(wait_s, 0.0)):
                c = node.dequeue()
                if c is not None:
                    self._quiet_ns = 0
                    q.append(c)
                    continue
            self._quiet_ns += self.clock.mono_ns() - now
            if self._quiet_ns >= RESTART_S * 1e9:
                raise _NotStreaming(node.path)
        return q[0]

    def _next_frame(self, deadline_ns: int) -> Frame:
        try:
            return self._pair(deadline_ns)
        except _NotStreaming as e:
            self._disconnect(
                FaultCause.NOT_STREAMING, f"{self.uri}: {e}: no buffer for {RESTART_S:g} s"
            )
            raise FrameTimeout(f"{self.uri}: the stream stopped; opening it again") from None

    def _pair(self, deadline_ns: int) -> Frame:
        while True:
            depth = self._head(0, deadline_ns)
            if len(self._nodes) == 1:
                self._pending[0].popleft()
                return self._frame(depth, None)
            amp = self._head(1, deadline_ns)
            dt = amp.timestamp_ns - depth.timestamp_ns
            if abs(dt) <= self._half_ns:
                self._pending[0].popleft()
                self._pending[1].popleft()
                return self._frame(depth, amp)
            if dt < 0:  # an amplitude frame without its depth: not a frame of ours
                self._pending[1].popleft()
                self.drops["unpaired"] += 1
                continue
            self._pending[0].popleft()
            self._drop(depth, "unpaired")

    def _drop(self, depth: Captured, reason: str) -> None:
        self.drops[reason] += 1
        message = f"{self.uri}: frame {depth.sequence} dropped: {reason}"
        self._set_fault(FaultCause.BAD_PAYLOAD, message, ongoing=False)
        raise FrameError(message)

    def _frame(self, depth: Captured, amp: Captured | None) -> Frame:
        assert self.intrinsics is not None
        nodes = self._nodes
        for c, node in ((depth, nodes[0]), *(((amp, nodes[1]),) if amp else ())):
            if c.flags & v.BUF_FLAG_ERROR:
                self._drop(depth, "error_flag")
            if len(c.data) != node.frame_bytes:
                self._drop(depth, "wrong_length")
        if self._seq_base is None:  # continue the counter across a reopen
            last = self._last_counter
            self._seq_base = 0 if last is None else last + 1 - depth.sequence
        h, w = self.intrinsics.shape
        p = self.profile
        codes = np.frombuffer(depth.data, dtype="<u2").reshape(h, w)
        depth_m = depth_from_codes(codes, p.depth_unit_m, p.invalid_codes, self._z_per_range)
        amplitude = None
        if amp is not None:
            dtype = "<u2" if nodes[1].bytes_per_pixel == 2 else "u1"
            amplitude = amplitude_from_codes(np.frombuffer(amp.data, dtype=dtype).reshape(h, w))
        self.last_raw = (depth.data, amp.data if amp else None)
        device_ns = depth.timestamp_ns
        return Frame(
            depth_m,
            amplitude,
            device_ns,
            device_ns + self._epoch_offset_ns,
            depth.sequence + self._seq_base,
            self.intrinsics,
        )


class _NotStreaming(Exception):
    """No buffer for RESTART_S on an open node (internal)."""


def _emulated(uri: str, params: dict[str, str]) -> V4l2Camera:
    from tofcell.hw.sim.cell import EPOCH_NS, MAX_SEED
    from tofcell.hw.sim.scenario import load_scenario
    from tofcell.hw.v4l2.emulator import EmuHostClock, EmulatedCamera, EmulatedIo

    check_params(params, EMULATED_PARAMS, uri)
    cam = EmulatedCamera(
        load_scenario(params.get("scenario", "default")),
        seed=int_param(params, "seed", 0, uri, minimum=0, maximum=MAX_SEED),
    )
    k = cam.cell.intrinsics
    profile = load_profile(params.get("profile", "emulated"))
    if profile.intrinsics.source != "profile":  # the emulated nodes' own intrinsics
        fixed = IntrinsicsProfile(
            source="profile", fx_px=k.fx, fy_px=k.fy, cx_px=k.cx, cy_px=k.cy,
            distortion=tuple(k.distortion),  # type: ignore[arg-type]
        )  # fmt: skip
        profile = dataclasses.replace(
            profile, intrinsics=fixed, width_px=cam.width, height_px=cam.height, fps=cam.fps
        )
    depth_path, amp_path = list(cam.nodes)
    if not bool_param(params, "amplitude", True, uri):
        amp_path = ""
    check_profile(uri, profile, amp_path)
    out = V4l2Camera(
        uri,
        profile,
        depth_path,
        amp_path,
        io=EmulatedIo(cam),
        clock=EmuHostClock(cam.clock, EPOCH_NS),
        paced=False,
    )
    out.emulator = cam
    out.max_frames = int_param(params, "frames", 0, uri, minimum=0)
    return out
