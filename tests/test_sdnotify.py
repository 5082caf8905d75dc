"""systemd notifications over a real datagram socket: READY, STATUS, the watchdog's
pace, abstract names, a no-op outside systemd, send errors counted; and the watchdog
test: a processing loop stalled on purpose stops WATCHDOG=1 while the Modbus
heartbeat goes on."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import NO_LOG, render_frames
from tofcell.app.capture import Capture
from tofcell.app.cell import RunConfig, run
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.records import FrameReport
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sdnotify import Notifier, NotifySink, watchdog_interval_s
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.plc import PlcPoller
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.calib.calibration import calibrate
from tofcell.hw.camera import Camera
from tofcell.hw.errors import EndOfStream, FrameTimeout
from tofcell.hw.frame import Frame
from tofcell.hw.sim.scenario import load_scenario

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"


@pytest.fixture()
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A datagram socket bound where systemd's would be (a short path: sun_path is
    108 bytes)."""
    path = f"/tmp/tofcell-notify-{os.getpid()}-{id(tmp_path)}.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    try:
        yield s, path
    finally:
        s.close()
        os.unlink(path)


def receive(s: socket.socket, timeout_s: float = 0.0) -> list[str]:
    """Every datagram waiting, and those arriving within ``timeout_s``."""
    out: list[str] = []
    end = time.monotonic() + timeout_s
    while True:
        left = end - time.monotonic()
        if left > 0:
            s.settimeout(left)
        else:
            s.setblocking(False)
        try:
            out.append(s.recv(4096).decode())
        except (BlockingIOError, TimeoutError):
            return out


def test_ready_status_and_stopping_arrive_as_datagrams(
    notify_socket: tuple[socket.socket, str],
) -> None:
    s, path = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled and n.watchdog_s is None
    n.status("calibrating")
    n.status("calibrating")  # unchanged: not sent again
    n.ready("running\nat 30 fps")
    n.ready()  # READY only once
    n.progress()  # no watchdog configured: nothing
    n.stopping()
    n.close()
    assert receive(s) == [
        "STATUS=calibrating",
        "READY=1\nSTATUS=running at 30 fps",
        "STOPPING=1\nSTATUS=stopping",
    ]
    assert n.send_errors == 0


def test_an_abstract_socket_name_is_reached() -> None:
    name = f"tofcell-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        n.ready("up")
        assert receive(s, 1.0) == ["READY=1\nSTATUS=up"]
    finally:
        s.close()


def test_outside_systemd_every_call_is_a_no_op() -> None:
    n = Notifier({"WATCHDOG_USEC": "1000000"})
    assert not n.enabled and n.watchdog_s is None
    n.ready("x")
    n.progress()
    n.stopping()
    assert n.sent == 0 and n.send_errors == 0


def test_a_send_error_is_counted_and_logged_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock"), "WATCHDOG_USEC": "2"})
    for _ in range(3):
        n.status(f"s{_}")  # raises nothing into the caller
    assert n.send_errors == 3 and n.sent == 0
    assert len([r for r in caplog.records if "sd_notify" in r.getMessage()]) == 1


def test_a_receiver_that_does_not_read_never_blocks_the_sender(
    notify_socket: tuple[socket.socket, str],
) -> None:
    """The socket's queue holds about ten datagrams: the rest are dropped and counted,
    and the sender (the processing loop) goes on."""
    s, path = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    done = threading.Event()

    def send() -> None:
        for k in range(1000):
            n.status(f"status {k}")
        done.set()

    t = threading.Thread(target=send, daemon=True)
    t.start()
    assert done.wait(60), "the sender blocked on a full notification socket"
    assert n.sent + n.send_errors == 1000 and n.send_errors > 0
    assert receive(s)[0] == "STATUS=status 0"


def test_the_watchdog_is_fed_at_most_every_half_interval(
    notify_socket: tuple[socket.socket, str],
) -> None:
    s, path = notify_socket
    now = [100.0]
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    n = Notifier(env, clock=lambda: now[0])
    assert n.watchdog_s == 2.0
    for t in (100.0, 100.5, 100.99, 101.0, 101.5, 102.2):
        now[0] = t
        n.progress()
    # sent at 100.0, 101.0 (a half interval later) and 102.2; not at 100.5, 100.99, 101.5
    assert receive(s) == ["WATCHDOG=1"] * 3


def test_a_watchdog_meant_for_another_process_is_ignored() -> None:
    env = {"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert watchdog_interval_s(env, os.getpid()) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "x"}, 1) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "500000"}, 1) == 0.5


class StallingSink(Sink):
    """Blocks the processing thread in its frame call from the ``after``-th frame on,
    until ``release`` is set (a sink stuck in I/O without a queue of its own)."""

    name = "stall"
    wants_frames = True

    def __init__(self, after: int) -> None:
        self.after = after
        self.frames = 0
        self.stalled = threading.Event()
        self.release = threading.Event()

    def frame(self, report: FrameReport) -> None:
        self.frames += 1
        if self.frames == self.after:
            self.stalled.set()
            self.release.wait(60)


def test_a_stalled_loop_stops_the_watchdog_while_the_heartbeat_goes_on(
    notify_socket: tuple[socket.socket, str],
) -> None:
    s, path = notify_socket
    watchdog_s = 0.2  # WATCHDOG=1 every 0.1 s while the loop turns
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(round(watchdog_s * 1e6))})
    stall = StallingSink(after=40)
    seen: dict[str, list[str] | list[int]] = {}
    failure: list[BaseException] = []

    async def heartbeats(port: int) -> list[int]:
        beats = []
        async with PlcPoller("127.0.0.1", port) as p:
            for _ in range(5):
                beats.append((await p.status())["heartbeat"])
                await asyncio.sleep(0.2)
        return beats

    def watch(port: int) -> None:
        try:
            if not stall.stalled.wait(120):
                raise AssertionError("the loop never reached the stalling frame")
            seen["before"] = receive(s)  # all sent before the stall (the loop sends itself)
            seen["beats"] = asyncio.run(heartbeats(port))  # about 1 s: 5 watchdog intervals
            seen["during"] = receive(s)
            stall.release.set()
            seen["after"] = receive(s, 1.0)
        except BaseException as e:  # noqa: BLE001 - reported in the main thread
            failure.append(e)
        finally:
            stall.release.set()
            os.kill(os.getpid(), signal.SIGTERM)  # the cell's handler stops the loop

    # the SIGTERM that ends the run: harmless should the run have ended before it
    old = signal.signal(signal.SIGTERM, lambda signum, frame: None)
    with ModbusServer(ModbusSection(port=0)) as srv:
        t = threading.Thread(target=watch, args=(srv.address[1],))
        t.start()
        try:
            stats = run(
                RunConfig(
                    CellConfig(
                        camera=CameraSection(f"sim://{SCENARIO}?seed=4&realtime=1"),
                        runner=RunnerConfig(status_every_s=0.2),
                        log=NO_LOG,
                    ),
                    # calibrated beforehand: the real-time cell's empty belt is not
                    # what this test is about
                    calibration=calibrate(render_frames(load_scenario(str(SCENARIO)), 4, 20)),
                    duration_s=120,
                ),
                [stall],
                plc_link=srv,
                notifier=notifier,
            )
        finally:
            stall.release.set()
            t.join(30)
            signal.signal(signal.SIGTERM, old)
    assert not failure, failure
    before, during, after = seen["before"], seen["during"], seen["after"]
    assert "READY=1" in "\n".join(map(str, before))
    assert "WATCHDOG=1" in before
    assert not [m for m in during if "WATCHDOG=1" in str(m)]  # stalled: none for 1 s
    beats = seen["beats"]
    assert len(set(beats)) == len(beats)  # the heartbeat went on meanwhile
    assert [m for m in after if "WATCHDOG=1" in str(m)]  # released: fed again
    assert stats.frames >= stall.after


def test_a_log_that_cannot_be_written_shows_in_the_status(
    notify_socket: tuple[socket.socket, str], tmp_path: Path
) -> None:
    """The MCAP log's folder cannot be made (a file is in the way, as a full or
    read-only disk would refuse it): the STATUS line says so while the cell runs on."""
    from tofcell.app.sinks.mcaplog import LogSection

    s, path = notify_socket
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the log folder should be")
    messages: list[str] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            messages.extend(receive(s, 0.1))

    t = threading.Thread(target=listen)
    t.start()
    try:
        stats = run(
            RunConfig(
                CellConfig(
                    camera=CameraSection(f"sim://{SCENARIO}?seed=4"),
                    runner=RunnerConfig(status_every_s=0.1),
                    log=LogSection(dir=str(blocker / "logs"), retry_s=0.1),
                    modbus=ModbusSection(mode="off"),
                ),
                calibration=calibrate(render_frames(load_scenario(str(SCENARIO)), 4, 20)),
            ),
            notifier=Notifier({"NOTIFY_SOCKET": path}),
        )
    finally:
        time.sleep(0.3)
        done.set()
        t.join(10)
    assert stats.sink_errors["mcap"] > 0
    statuses = [m for m in messages if m.startswith("STATUS=running at")]
    assert any("log not written (disk full or unwritable)" in m for m in statuses), statuses


class FlakyCamera(Camera):
    """A camera that delivers the e2e cell's frames, but none for ``lost`` grabs in the
    middle: each of those waits its timeout and raises FrameTimeout, as a camera
    unplugged for a while does."""

    def __init__(self, frames: list[Frame], lost_after: int, lost: int) -> None:
        super().__init__("flaky://e2e")
        self.frames, self.lost_after, self.lost = frames, lost_after, lost
        self.next = 0
        self.timeouts = 0

    def _open_internal(self) -> None:
        pass

    def _close_internal(self) -> None:
        pass

    def _grab_internal(self, timeout_s: float) -> Frame:
        if self.next == self.lost_after and self.timeouts < self.lost:
            self.timeouts += 1
            time.sleep(timeout_s)
            raise FrameTimeout(f"{self.uri}: no frame within {timeout_s} s")
        if self.next >= len(self.frames):
            raise EndOfStream(self.uri)
        self.next += 1
        return self.frames[self.next - 1]


def test_a_camera_that_stops_is_camera_lost_while_the_loop_feeds_the_watchdog(
    notify_socket: tuple[socket.socket, str],
) -> None:
    """Timeouts are turns of the loop: the watchdog goes on (the process is fine; the
    camera is not) and the STATUS line says "camera lost"; then running again."""
    s, path = notify_socket
    frames = render_frames(load_scenario(str(SCENARIO)), 4, 40)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    runner = Runner(
        calibrate(frames[:20]),
        sinks=[NotifySink(notifier)],
        config=RunnerConfig(status_every_s=0.0, grab_timeout_s=0.05),
        live=True,
        notifier=notifier,
    )
    cam = FlakyCamera(frames[20:], lost_after=5, lost=20)  # 1 s without frames
    messages: list[str] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            messages.extend(receive(s, 0.1))

    t = threading.Thread(target=listen)
    t.start()
    try:
        with cam:
            stats = runner.run(cam)
    finally:
        time.sleep(0.2)
        done.set()
        t.join(10)
    assert stats.timeouts == 20 and stats.frames == 20
    lost = next(i for i, m in enumerate(messages) if m.startswith("STATUS=camera lost"))
    back = next(i for i, m in enumerate(messages[lost:]) if m.startswith("STATUS=running")) + lost
    assert messages[lost:back].count("WATCHDOG=1") >= 2, messages  # alive all along
    assert "READY=1" in "\n".join(messages[:lost])


class HangingCamera(FlakyCamera):
    """Delivers ``lost_after`` frames, then hangs in its grab (a driver call that never
    returns: no timeout, no error) until ``release`` is set, then ends the stream."""

    def __init__(self, frames: list[Frame], lost_after: int) -> None:
        super().__init__(frames, lost_after, 0)
        self.release = threading.Event()

    def _grab_internal(self, timeout_s: float) -> Frame:
        if self.next == self.lost_after:
            self.release.wait(30)
            raise EndOfStream(self.uri)
        return super()._grab_internal(timeout_s)


def test_a_grab_that_never_returns_stops_the_watchdog(
    notify_socket: tuple[socket.socket, str],
) -> None:
    """The camera is read on the capture thread: a grab stuck there leaves the frame
    loop waiting on an empty queue. Those waits are not turns of the loop, so the
    watchdog stops (systemd restarts the service) and STATUS says no frame comes."""
    s, path = notify_socket
    frames = render_frames(load_scenario(str(SCENARIO)), 4, 30)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    runner = Runner(
        calibrate(frames[:20]),
        sinks=[NotifySink(notifier)],
        config=RunnerConfig(status_every_s=0.0, grab_timeout_s=0.05),
        live=True,
        notifier=notifier,
    )
    cam = HangingCamera(frames[20:], lost_after=5)
    messages: list[str] = []

    def listen() -> None:
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            messages.extend(receive(s, 0.1))
        cam.release.set()

    t = threading.Thread(target=listen)
    t.start()
    with cam:
        capture = Capture(cam, 2, 0.05)
        try:
            stats = runner.run(capture, on_started=capture.start)
        finally:
            capture.stop()
    t.join(10)
    assert stats.frames >= 1  # (a live camera: the newest of the five may win)
    hung = next(i for i, m in enumerate(messages) if m.startswith("STATUS=no frame from"))
    assert "WATCHDOG=1" in messages[:hung]  # fed while frames came
    assert "WATCHDOG=1" not in messages[hung:], messages[hung:]  # not while the grab hangs
