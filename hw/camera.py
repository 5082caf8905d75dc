"""The camera interface and the URI that chooses its backend.

Every camera kind is a subclass of :class:`Camera` living in its own module; the
table :data:`BACKENDS` maps a URI scheme to ``(module, class)`` and is imported
lazily, so a backend whose library is missing breaks only that backend (the
python-can pattern). The public :meth:`Camera.grab` validates what a backend's
``_grab_internal`` returns and keeps the stream's counters and clocks monotonic.

URIs::

    sim://SCENARIO?seed=N&realtime=0|1      simulated cell (hw.sim)
    replay://PATH.mcap?realtime=0|1&depth_topic=...&amplitude_topic=...&info_topic=...
    uvc://VID:PID?serial=S&profile=P           a USB Video Class camera (hw.uvc, pyusb)
    uvc://emulated?scenario=S&seed=N&faults=.. the emulated UVC camera (hw.uvc.emulator)
    v4l2:///dev/videoN?profile=P&amplitude=/dev/videoM  a camera the kernel serves (hw.v4l2)
    v4l2://emulated?scenario=S&seed=N          its emulated nodes (hw.v4l2.emulator)

A backend refuses parameters it does not know (:func:`check_params`), so a typo
such as ``sim://default?sed=3`` is an error, not a silently ignored seed.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Iterable
from types import TracebackType
from typing import Self
from urllib.parse import parse_qsl, unquote, urlsplit

import numpy as np

from tofcell.hw.errors import CameraError, ConfigError, FrameError
from tofcell.hw.faults import CameraFault, FaultCause
from tofcell.hw.frame import Frame

#: URI scheme -> (module, class). Imported only when a URI of that scheme is opened.
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("tofcell.hw.sim.backend", "SimCamera"),
    "replay": ("tofcell.hw.replay", "ReplayCamera"),
    "uvc": ("tofcell.hw.uvc.backend", "UvcCamera"),
    "v4l2": ("tofcell.hw.v4l2.backend", "V4l2Camera"),
}

DEFAULT_TIMEOUT_S = 2.0


class Camera(ABC):
    """A depth camera stream: ``open`` / ``grab(timeout)`` / ``close``, or ``with``."""

    uri: str

    def __init__(self, uri: str) -> None:
        self.uri = uri
        self._is_open = False
        self._last_counter: int | None = None
        self._last_device_ns: int | None = None
        self._first_counter: int | None = None
        self._delivered = 0
        self._fault: CameraFault | None = None
        self._last_fault: CameraFault | None = None
        #: times the backend opened the device again after it failed or went away
        self.reconnects = 0

    # -- lifecycle -------------------------------------------------------------
    def open(self) -> None:
        """Open the device or file. Idempotent."""
        if not self._is_open:
            self._open_internal()
            self._is_open = True
            self._first_counter = self._stream_first_counter()
            self._delivered = 0

    def close(self) -> None:
        """Release the device or file. Idempotent."""
        if self._is_open:
            self._is_open = False
            self._close_internal()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- frames ------------------------------------------------------------------
    def grab(self, timeout_s: float = DEFAULT_TIMEOUT_S) -> Frame:
        """Return the next frame.

        Raises:
            FrameTimeout: no frame within ``timeout_s`` seconds.
            EndOfStream: a finite source has no more frames.
            FrameError: the backend produced a malformed frame (the stream stays usable).
        """
        if not self._is_open:
            raise CameraError(f"{self.uri}: grab() on a camera that is not open")
        frame = self._grab_internal(timeout_s)
        self._check(frame)
        if self._first_counter is None:
            self._first_counter = frame.counter
        self._last_counter = frame.counter
        self._last_device_ns = frame.device_ns
        self._delivered += 1
        self._fault = None  # frames come: whatever kept them away has passed
        return frame

    # -- faults ----------------------------------------------------------------------
    @property
    def fault(self) -> CameraFault | None:
        """What keeps frames from coming now, as the backend knows it (the device
        unplugged, no permission, a stream that stopped...); None while frames come, or
        for a source that knows no causes (the simulator, a recording). Cleared by the
        next frame :meth:`grab` hands out."""
        return self._fault

    @property
    def last_fault(self) -> CameraFault | None:
        """The latest fault since the camera object was made, kept after it passed
        (a stall or a dropped payload that the stream survived, an unplug that ended
        with a replug); None if there was none."""
        return self._last_fault

    def _set_fault(self, cause: FaultCause, message: str, ongoing: bool = True) -> None:
        """A backend reports a fault: ``ongoing`` (frames do not come until it
        passes) or not (one frame lost, the stream goes on: only :attr:`last_fault`)."""
        f = CameraFault(cause, message)
        self._last_fault = f
        if ongoing:
            self._fault = f

    @property
    def first_counter(self) -> int | None:
        """The counter of the stream's first frame since :meth:`open`: where the
        backend knows it (the simulated cell: 0, its clock runs from the open), else
        that of the first frame :meth:`grab` handed out; None before it. The frame
        loop counts the frames from here to its first one that nobody took
        (``Reason.STARTING``)."""
        return self._first_counter

    def stream_until_stopped(self) -> None:
        """Called by the main job (``tofcell run``) before :meth:`open`: a source that
        would end on its own goes on until stopped where it can (the simulated cell's
        random stream); nothing for a real camera or a recording."""
        return None

    @property
    def paced(self) -> bool:
        """Do frames come at the camera's own rate whether or not they are grabbed (a
        live camera; the simulator or a replay in real time)? Then a slow reader loses
        frames; otherwise (a recording, the simulator not in real time) the stream waits
        for its reader and loses nothing."""
        return True

    @property
    def delivered(self) -> int:
        """Frames :meth:`grab` handed out since :meth:`open`."""
        return self._delivered

    def _check(self, frame: Frame) -> None:
        shape = frame.intrinsics.shape
        d = frame.depth_m
        if d.dtype != np.float32 or d.shape != shape:
            raise FrameError(
                f"{self.uri}: frame {frame.counter}: depth is {d.dtype} {d.shape}, "
                f"expected float32 {shape}"
            )
        a = frame.amplitude
        if a is not None and (a.dtype != np.float32 or a.shape != shape):
            raise FrameError(
                f"{self.uri}: frame {frame.counter}: amplitude is {a.dtype} {a.shape}, "
                f"expected float32 {shape}"
            )
        if self._last_counter is not None and frame.counter <= self._last_counter:
            raise FrameError(
                f"{self.uri}: frame counter went from {self._last_counter} to {frame.counter}"
            )
        if self._last_device_ns is not None and frame.device_ns < self._last_device_ns:
            raise FrameError(
                f"{self.uri}: frame {frame.counter}: device time went back "
                f"({self._last_device_ns} -> {frame.device_ns} ns)"
            )

    # -- what a backend implements ---------------------------------------------
    def _stream_first_counter(self) -> int | None:
        """The counter the stream's first frame carries, if known when it opens (a
        backend whose frames come whether or not they are grabbed overrides this)."""
        return None

    @abstractmethod
    def _open_internal(self) -> None: ...

    @abstractmethod
    def _close_internal(self) -> None: ...

    @abstractmethod
    def _grab_internal(self, timeout_s: float) -> Frame: ...


def parse_uri(uri: str) -> tuple[str, str, dict[str, str]]:
    """Split ``scheme://target?k=v`` into ``(scheme, target, params)``."""
    parts = urlsplit(uri)
    if not parts.scheme:
        raise ConfigError(f"camera URI {uri!r}: no scheme (expected one of {sorted(BACKENDS)})")
    target = unquote(parts.netloc + parts.path)
    params = dict(parse_qsl(parts.query, keep_blank_values=True))
    return parts.scheme, target, params


def open_camera(uri: str) -> Camera:
    """Create the backend for ``uri`` (not yet opened: use ``with`` or ``.open()``)."""
    scheme, target, params = parse_uri(uri)
    if scheme not in BACKENDS:
        raise ConfigError(
            f"camera URI {uri!r}: unknown scheme {scheme!r} (known: {sorted(BACKENDS)})"
        )
    module_name, class_name = BACKENDS[scheme]
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:  # a missing optional library breaks only this backend
        raise CameraError(f"camera URI {uri!r}: backend {scheme!r} is unavailable: {e}") from e
    cls = getattr(module, class_name)
    camera: Camera = cls.from_uri(uri, target, params)
    return camera


def check_params(params: dict[str, str], known: Iterable[str], uri: str) -> None:
    """Refuse URI parameters a backend does not know (a typo such as ``sed=3`` would
    otherwise be ignored silently).

    Raises:
        ConfigError: naming the unknown parameters and listing the known ones.
    """
    known = sorted(known)
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ConfigError(
            f"camera URI {uri!r}: unknown parameter{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(unknown)} (known: {', '.join(known)})"
        )


def bool_param(params: dict[str, str], name: str, default: bool, uri: str) -> bool:
    """Read a 0/1/true/false URI parameter."""
    value = params.get(name)
    if value is None:
        return default
    if value.lower() in ("1", "true", "yes", "on"):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"camera URI {uri!r}: parameter {name}={value!r} is not 0/1")


def int_param(
    params: dict[str, str],
    name: str,
    default: int,
    uri: str,
    minimum: int | None = None,
    maximum: int | None = None,
) -> int:
    """Read an integer URI parameter, at least ``minimum`` and at most ``maximum`` if
    given."""
    value = params.get(name)
    if value is None:
        return default
    try:
        number = int(value)
    except ValueError:
        raise ConfigError(
            f"camera URI {uri!r}: parameter {name}={value!r} is not an integer"
        ) from None
    if minimum is not None and number < minimum:
        raise ConfigError(f"camera URI {uri!r}: parameter {name}={value!r}: need >= {minimum}")
    if maximum is not None and number > maximum:
        raise ConfigError(f"camera URI {uri!r}: parameter {name}={value!r}: need <= {maximum}")
    return number
