"""The capture thread: the camera read in its own thread into a bounded queue.

A camera whose frames come at its own rate whether or not they are grabbed
(:attr:`Camera.paced`: a real camera, ``sim://...?realtime=1``, ``replay://...?
realtime=1``) is read by :class:`Capture`'s thread as fast as it delivers; the
processing loop takes frames from the queue. When the queue is full the oldest
frame goes (the newest frame wins) and the next frame taken carries how many went
before it (:attr:`Taken.overrun`: counted by the runner as ``Reason.OVERRUN``, kept
apart from the frames the camera itself never delivered). A source that waits for
its reader (a recording, the simulator not in real time) loses nothing: the thread
waits for room instead.

What the camera raises travels through the same queue, in order: a timeout or a
bad frame (the loop counts it and goes on), the end of the stream (the loop ends),
any other :class:`~tofcell.hw.errors.CameraError` (the loop ends with it). A full
queue drops frames, bad frames (counted as overrun: frames the loop never took) and
timeouts (folded into the next item, :attr:`Taken.timeouts`, so that they are still
counted); the stream's last word (its end, a failed camera) is never dropped.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field

from tofcell.hw.camera import Camera
from tofcell.hw.errors import CameraError, FrameError, FrameTimeout
from tofcell.hw.frame import Frame

log = logging.getLogger("tofcell.capture")

__all__ = ["Capture", "Taken"]


@dataclass
class Taken:
    """One item of the capture queue: a frame or what the camera raised instead."""

    #: the frame, or the camera's error (FrameTimeout, FrameError, EndOfStream, ...)
    item: Frame | CameraError
    #: frames dropped from the queue just before this item (newest frame wins; a bad
    #: frame dropped is one of them): all later than the previous item taken, earlier
    #: than this one
    overrun: int = 0
    #: camera timeouts dropped with them (still to be counted)
    timeouts: int = 0
    #: when the grab returned it (time.monotonic(), s): the start of the frame's latency
    arrived_s: float = field(default_factory=time.monotonic)


class Capture:
    """Read ``camera`` (open) in a thread into a queue of at most ``size`` items.

    :meth:`start` starts the thread; :meth:`take` gives the oldest item (None when
    nothing came within its timeout); :meth:`stop` ends the thread (the camera stays
    open: its owner closes it). ``taken_before``: frames the camera had delivered
    before the capture started (the calibration at start), for the runner's count of
    frames that passed while starting. :attr:`overrun`: frames dropped so far.
    """

    def __init__(self, camera: Camera, size: int, grab_timeout_s: float) -> None:
        if size < 1:
            raise ValueError(f"capture queue size {size}: need >= 1")
        self.camera = camera
        self.size = size
        self.grab_timeout_s = grab_timeout_s
        #: drop the oldest frame when full (a paced camera), else wait for room
        self.newest_wins = camera.paced
        self.taken_before = camera.delivered
        self.overrun = 0
        self._items: collections.deque[Taken] = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def uri(self) -> str:
        return self.camera.uri

    @property
    def depth(self) -> int:
        """Items in the queue now."""
        with self._cond:
            return len(self._items)

    def start(self) -> None:
        self.taken_before = self.camera.delivered
        self._thread = threading.Thread(target=self._run, name="tofcell-capture", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float | None = None) -> None:
        """Ask the thread to end and wait for it (up to ``timeout_s``; a grab in hand
        ends within the camera's grab timeout)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(self.grab_timeout_s + 1.0 if timeout_s is None else timeout_s)

    def take(self, timeout_s: float) -> Taken | None:
        """The oldest item of the queue, waiting up to ``timeout_s`` for one."""
        with self._cond:
            if not self._items:
                self._cond.wait_for(lambda: bool(self._items), timeout_s)
            if not self._items:
                return None
            got = self._items.popleft()
            self._cond.notify_all()  # room for a waiting producer
            return got

    # -- the thread ------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                got: Frame | CameraError = self.camera.grab(self.grab_timeout_s)
            except CameraError as e:
                got = e
            except Exception as e:  # a backend's bug ends the stream, logged
                log.exception("camera %s failed", self.camera.uri)
                got = CameraError(f"{self.camera.uri}: {type(e).__name__}: {e}")
            self._put(got)
            if isinstance(got, CameraError) and not isinstance(got, FrameTimeout | FrameError):
                return  # the end of the stream, or a camera that failed: nothing follows

    def _put(self, got: Frame | CameraError) -> None:
        new = Taken(got)
        with self._cond:
            if not self.newest_wins:
                self._cond.wait_for(lambda: len(self._items) < self.size or self._stop.is_set())
            while len(self._items) >= self.size and self._drop_oldest(new):
                pass
            self._items.append(new)
            self._cond.notify_all()

    def _drop_oldest(self, new: Taken) -> bool:
        """Remove the oldest frame, bad frame or timeout of the queue; what it carried,
        and itself, is counted on the item after it (``new`` if it was the last). False
        if nothing can go (only the stream's last word is left: it stays, one beyond
        the size)."""
        for i, t in enumerate(self._items):
            if isinstance(t.item, Frame | FrameTimeout | FrameError):
                del self._items[i]
                nxt = self._items[i] if i < len(self._items) else new
                is_frame = not isinstance(t.item, FrameTimeout)  # a bad frame is a frame
                nxt.overrun += t.overrun + is_frame
                nxt.timeouts += t.timeouts + (not is_frame)
                self.overrun += is_frame
                return True
        return False
