"""systemd's service notifications (sd_notify) by the plain datagram protocol.

systemd starts a ``Type=notify`` service with ``NOTIFY_SOCKET`` set to the path of a
Unix datagram socket (a name starting with ``@`` is in the abstract namespace: a NUL
byte replaces the ``@``). Each notification is one datagram of ``KEY=VALUE`` lines:
``READY=1`` (start-up done), ``STATUS=...`` (one line that ``systemctl status``
shows), ``WATCHDOG=1`` (keep-alive), ``EXTEND_TIMEOUT_USEC=...`` (start-up needs more
time), ``STOPPING=1``. With ``WatchdogSec=`` systemd sets ``WATCHDOG_USEC`` (and
``WATCHDOG_PID``, the process it is meant for) and restarts the service when no
``WATCHDOG=1`` comes within that time.

:class:`Notifier` is the daemon's one object for it: :meth:`Notifier.ready`,
:meth:`Notifier.status` (sent only when the text changes), :meth:`Notifier.progress`
(``WATCHDOG=1`` at most every half watchdog interval; the processing loop calls it
once per turn, so that a stalled loop stops it whatever other threads, the Modbus
heartbeat among them, still do) and :meth:`Notifier.stopping`. Outside systemd
(no ``NOTIFY_SOCKET``) every call does nothing. A send never raises into the loop and
never blocks it (the socket is non-blocking: a receiver whose queue is full loses the
datagram): a failure is counted (:attr:`Notifier.send_errors`) and logged once.

:class:`NotifySink` is the sink that feeds it from the frame loop (on the processing
thread): ``READY=1`` at the first processed frame, a ``STATUS=`` line from each
status (frame rate, objects in view, camera moved, a log that cannot be written).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping

from tofcell.app.records import FrameReport, Status
from tofcell.app.sinks.base import Sink

log = logging.getLogger("tofcell.sdnotify")

#: the MCAP log sink's name (its errors: writes that failed, e.g. a full disk)
LOG_SINK = "mcap"


def socket_address(name: str) -> str | bytes:
    """The address of ``NOTIFY_SOCKET`` as :meth:`socket.sendto` takes it: a path, or
    for an abstract name (``@name``) the bytes with a leading NUL."""
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name


def watchdog_interval_s(env: Mapping[str, str], pid: int) -> float | None:
    """The watchdog's timeout in seconds from ``WATCHDOG_USEC`` (None: no watchdog, or
    ``WATCHDOG_PID`` names another process). A malformed value is logged and ignored."""
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID", "")
    try:
        if wpid and int(wpid) != pid:
            return None
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r / WATCHDOG_PID=%r: not a number, no watchdog", usec, wpid)
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """sd_notify for one process (thread-safe; every call is a no-op outside systemd).

    ``env``: where ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` come from
    (default :data:`os.environ`); ``clock``: monotonic seconds (for the watchdog's
    pace). :meth:`progress` sends ``WATCHDOG=1`` when at least half the watchdog
    interval has passed since the last one, so a loop of any frame rate costs one
    datagram per half interval.
    """

    def __init__(
        self,
        env: Mapping[str, str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        env = os.environ if env is None else env
        name = env.get("NOTIFY_SOCKET", "")
        self._address = socket_address(name) if name else None
        self._clock = clock
        self.watchdog_s = watchdog_interval_s(env, os.getpid()) if name else None
        self._lock = threading.RLock()  # a signal handler may send while the loop does
        self._sock: socket.socket | None = None
        self._last_ping: float | None = None
        self._last_status: str | None = None
        self._ready = False
        #: notifications that could not be sent (only the first is logged)
        self.send_errors = 0
        #: notifications sent
        self.sent = 0

    @property
    def enabled(self) -> bool:
        """Run by systemd with a notification socket."""
        return self._address is not None

    @property
    def is_ready(self) -> bool:
        return self._ready

    def ready(self, status: str | None = None) -> None:
        """``READY=1`` (once; later calls only update the status)."""
        with self._lock:
            first = not self._ready
            self._ready = True
        lines = ["READY=1"] if first else []
        if status is not None and status != self._last_status:
            self._last_status = status
            lines.append("STATUS=" + _one_line(status))
        if lines:
            self._send("\n".join(lines))

    def status(self, text: str) -> None:
        """``STATUS=text`` (one line) when it differs from the last one sent."""
        with self._lock:
            if text == self._last_status:
                return
            self._last_status = text
        self._send("STATUS=" + _one_line(text))

    def progress(self) -> None:
        """The processing loop made progress: ``WATCHDOG=1`` when half the watchdog
        interval has passed since the last one (nothing without a watchdog)."""
        if self.watchdog_s is None:
            return
        now = self._clock()
        with self._lock:
            if self._last_ping is not None and now - self._last_ping < self.watchdog_s / 2:
                return
            self._last_ping = now
        self._send("WATCHDOG=1")

    def extend_timeout(self, seconds: float) -> None:
        """The start-up needs up to ``seconds`` more (``EXTEND_TIMEOUT_USEC``): for a
        step that may take longer than ``TimeoutStartSec=`` (a cold numba cache)."""
        self._send(f"EXTEND_TIMEOUT_USEC={round(seconds * 1e6)}")

    def stopping(self) -> None:
        """``STOPPING=1``: the service is shutting down."""
        self._send("STOPPING=1\nSTATUS=stopping")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def _send(self, message: str) -> None:
        if self._address is None:
            return
        try:
            with self._lock:
                if self._sock is None:
                    self._sock = socket.socket(
                        socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                    )
                    # a receiver that does not read (its queue of about ten datagrams
                    # full) must not stall the loop: the datagram is dropped, counted
                    self._sock.setblocking(False)
                self._sock.sendto(message.encode(), self._address)
                self.sent += 1
        except OSError as e:
            self.send_errors += 1
            if self.send_errors == 1:
                log.warning(
                    "sd_notify: cannot send to NOTIFY_SOCKET %r (%s); further failures only "
                    "counted",
                    self._address,
                    e,
                )


def _one_line(text: str) -> str:
    return " ".join(text.split())


def status_text(status: Status, log_errors_before: int) -> str:
    """What the cell is doing, from one status of the loop: ``running at 29.8 fps, 2
    objects in view`` and, where they apply, ``camera moved: results in doubt`` and
    ``log not written (disk full or unwritable)`` (the log sink's errors rose since
    ``log_errors_before``)."""
    if status.no_frames_s > 0:
        f = status.health.camera_fault
        cause = f" (camera {_one_line(f.describe())})" if f is not None else ""
        parts = [f"camera lost: no frame for {status.no_frames_s:.0f} s{cause}"]
    else:
        parts = [f"running at {status.fps:.1f} fps", f"{status.in_view} objects in view"]
    s = status.stats
    parts.append(f"{s.results} results")
    if status.in_doubt:
        parts.append("camera moved: results in doubt, recalibrate")
    elif status.moved:
        parts.append("camera moved?")
    if s.sink_errors.get(LOG_SINK, 0) > log_errors_before:
        parts.append("log not written (disk full or unwritable)")
    return ", ".join(parts)


class NotifySink(Sink):
    """Feeds a :class:`Notifier` from the frame loop, on the processing thread:
    ``READY=1`` at the first processed frame (everything before it, calibration, model
    and kernels, has succeeded), then a ``STATUS=`` line per status (:func:`status_text`).
    The watchdog is not fed here but by the loop itself (:meth:`Notifier.progress`)."""

    name = "sdnotify"
    wants_frames = True

    def __init__(self, notifier: Notifier) -> None:
        self.notifier = notifier
        self._log_errors = 0

    def frame(self, report: FrameReport) -> None:
        if not self.notifier.is_ready:
            self.notifier.ready(f"running: first frame {report.frame.counter} processed")

    def status(self, status: Status) -> None:
        self.notifier.status(status_text(status, self._log_errors))
        self._log_errors = status.stats.sink_errors.get(LOG_SINK, 0)
