"""When a camera backend opens its device again after a fault, and what it tells.

One policy for every backend that reopens (``uvc://``, ``v4l2://``):

- after a loss (unplug, an I/O error, a stream that stopped) the device is opened again
  after the back-off, which starts at :data:`BACKOFF_FIRST_S` and doubles up to
  :data:`BACKOFF_MAX_S` with every loss or failed open that follows;
- the back-off is reset, and a reconnect counted, only at the first good frame after a
  reopen: a device that opens but fails every read is retried at the slow pace, and
  counts no reconnects;
- the warning of a loss is logged at the first loss after a good frame and then at the
  2nd, 4th, 8th, ... loss in a row (with the count): the journal is not flooded;
- an open that fails after an unplug because the camera is not on the bus yet leaves
  the fault "unplugged" (:func:`keeps_fault`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Protocol

from tofcell.hw.errors import CameraError, FrameTimeout
from tofcell.hw.faults import CameraFault, FaultCause

BACKOFF_FIRST_S = 0.1
BACKOFF_MAX_S = 1.0


class MonoClock(Protocol):
    def mono_ns(self) -> int: ...
    def sleep(self, seconds: float) -> None: ...


def keeps_fault(was: CameraFault | None, cause: FaultCause) -> bool:
    """A failed reopen's ``cause`` does not replace the fault ``was``: the camera went
    away (unplugged) and is not on the bus yet (absent)."""
    return cause is FaultCause.ABSENT and was is not None and was.cause is FaultCause.UNPLUGGED


class Reconnector:
    """The back-off, the reconnect count and the loss warnings of one camera (see the
    module)."""

    def __init__(self, uri: str, clock: MonoClock, log: logging.Logger) -> None:
        self.uri, self.clock, self.log = uri, clock, log
        self.backoff_s = BACKOFF_FIRST_S
        self.next_try_ns = 0
        #: losses since the last good frame
        self.losses = 0
        #: opens tried after a loss (each counted, good or not)
        self.attempts = 0
        self._reopened = False

    def _later(self) -> None:
        self.next_try_ns = self.clock.mono_ns() + round(self.backoff_s * 1e9)
        self.backoff_s = min(2 * self.backoff_s, BACKOFF_MAX_S)

    def lost(self, why: str) -> None:
        """The device was closed after a fault (``why``: the whole line, naming the
        camera): schedule the reopen, warn (rate-limited)."""
        self.losses += 1
        self._later()
        n = self.losses
        if n & (n - 1) == 0:  # 1, 2, 4, 8, ...
            times = f" ({n} times since the last frame)" if n > 1 else ""
            self.log.warning("%s; opening it again%s", why, times)

    def reopen(
        self,
        connect: Callable[[], None],
        failed: Callable[[CameraError], None],
        fault: Callable[[], CameraFault | None],
        deadline_ns: int,
    ) -> None:
        """Open again (``connect``) when the back-off allows, until ``deadline_ns``;
        ``failed`` takes a failed open's error. Raises :class:`FrameTimeout` at the
        deadline with the fault's message."""
        while True:
            now = self.clock.mono_ns()
            if now >= self.next_try_ns:
                self.attempts += 1
                try:
                    connect()
                    self._reopened = True
                    return
                except CameraError as e:
                    failed(e)
                    self._later()
            if self.next_try_ns >= deadline_ns:
                self.clock.sleep(max(0, deadline_ns - now) / 1e9)
                f = fault()
                why = f.message if f else "?"
                raise FrameTimeout(f"{self.uri}: camera not there ({why}); retrying")
            self.clock.sleep((self.next_try_ns - now) / 1e9)

    def good_frame(self) -> bool:
        """A frame came: True if it is the first after a reopen (a reconnect: counted
        by the caller); the back-off starts again at its first step."""
        back = self._reopened
        if back:
            self.log.info("%s: camera back after %d reopen(s)", self.uri, self.attempts)
        self._reopened = False
        self.losses = self.attempts = 0
        self.backoff_s = BACKOFF_FIRST_S
        return back
