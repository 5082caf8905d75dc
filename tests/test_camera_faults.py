"""The camera's fault and its cause everywhere (issue 19 item 4): the backend's cause
through the camera interface (``Camera.fault`` / ``last_fault``), the Modbus camera
block (``camera_fault``, ``camera_last_fault``, ``camera_reconnects``) beside the
status block's CAMERA_OK bit and fault code, ``/cell/status`` in the MCAP log, the
status line and sd_notify's STATUS=. Through the emulated UVC camera (the real driver
over pyusb's backend interface), a real Modbus server and a real pymodbus client on
127.0.0.1, real MCAP files."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import socket
import threading
from pathlib import Path
from typing import Any

import pytest

from tests.test_mcaplog import json_records_match_their_schemas, read_log
from tests.test_sdnotify import notify_socket, receive  # noqa: F401 - the fixture
from tests.test_v4l2 import REOPENS_IN_5_S, failing_for
from tofcell.app.cell import RunConfig, run
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig
from tofcell.app.runner import RunnerConfig
from tofcell.app.sdnotify import Notifier
from tofcell.app.sinks.mcaplog import LogSection
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.plc import PlcPoller
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import CameraError, FrameError, FrameTimeout
from tofcell.hw.faults import FaultCause
from tofcell.hw.uvc.backend import UvcCamera
from tofcell.hw.uvc.device import UDEV_RULE

E2E = Path(__file__).parent / "data" / "e2e.toml"
F = rm.CameraFaultCode


def emulated(query: str = "") -> UvcCamera:
    cam = open_camera(f"uvc://emulated?scenario={E2E}&seed=4{'&' + query if query else ''}")
    assert isinstance(cam, UvcCamera)
    return cam


# -- the cause through the camera interface (virtual time) ---------------------------


def test_the_codes_name_the_causes() -> None:
    assert [c.name for c in F][1:] == [c.name for c in FaultCause]
    assert F.NONE == 0


def test_a_source_without_causes_reports_none() -> None:
    with open_camera(f"sim://{E2E}?seed=4") as cam:
        cam.grab()
        assert cam.fault is None and cam.last_fault is None


def test_unplug_is_the_fault_until_the_replug_then_only_the_last_one() -> None:
    cam = emulated()
    with cam:
        cam.grab()
        cam.emulator.unplug()
        for _ in range(5):  # the device gone, then not on the bus: still unplugged
            with contextlib.suppress(FrameTimeout, FrameError):
                cam.grab(timeout_s=0.3)
        assert cam.fault is not None and cam.fault.cause is FaultCause.UNPLUGGED
        cam.emulator.replug()
        while True:
            try:
                cam.grab(timeout_s=0.3)
                break
            except (FrameTimeout, FrameError):
                pass
        assert cam.fault is None and cam.reconnects == 1
        assert cam.last_fault is not None and cam.last_fault.cause is FaultCause.UNPLUGGED


def test_a_stream_that_stops_is_not_streaming() -> None:
    cam = emulated()
    with cam:
        cam.grab()
        cam.emulator.stop_streaming()
        causes = []
        for _ in range(6):
            try:
                cam.grab(timeout_s=0.5)
            except FrameTimeout:
                assert cam.fault is not None
                causes.append(cam.fault.cause)
        # timeouts first, then closed and opened again after RESTART_S of nothing
        assert causes[0] is FaultCause.TIMEOUT and FaultCause.NOT_STREAMING in causes


def test_a_gap_between_two_grabs_is_no_stop_of_the_stream() -> None:
    # 2.5 s without a grab, then a read that times out (the next frame comes late):
    # a timeout of this grab, not a stream silent for RESTART_S (the gap is no silence)
    cam = emulated()
    with cam:
        first = cam.grab()
        cam.emulator.clock.sleep(2.5)
        cam.emulator.faults.pause, cam.emulator.faults.pause_ms = 1.0, 100.0
        with pytest.raises(FrameTimeout):
            cam.grab(timeout_s=0.05)
        assert cam.fault is not None and cam.fault.cause is FaultCause.TIMEOUT
        cam.emulator.faults.pause = 0.0
        second = cam.grab()
    assert second.counter > first.counter
    assert cam.reconnects == 0 and cam.fault is None


def test_a_device_that_opens_but_fails_every_read_backs_off_and_counts_no_reconnect(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cam = emulated()
    with cam, caplog.at_level(logging.WARNING, logger="tofcell.uvc"):
        cam.grab()
        opens = cam.emulator.opens
        cam.emulator.faults.eio = 1.0
        failing_for(cam, cam.emulator.clock, 5.0)
        reopens = cam.emulator.opens - opens
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert 3 <= reopens <= REOPENS_IN_5_S
        assert cam.reconnects == 0
        assert cam.fault is not None and cam.fault.cause is FaultCause.IO
        assert len(warnings) <= math.log2(reopens + 1) + 1
        cam.emulator.faults.eio = 0.0
        while True:
            try:
                cam.grab(timeout_s=0.5)
                break
            except (FrameTimeout, FrameError):
                pass
    assert cam.reconnects == 1 and cam.fault is None


@pytest.mark.parametrize(
    ("fault", "cause"),
    [("stall:0.05", FaultCause.STALLED), ("short:0.05", FaultCause.BAD_PAYLOAD)],
)
def test_a_frame_lost_to_a_stall_or_a_wrong_payload_length_is_the_last_fault(
    fault: str, cause: FaultCause
) -> None:
    cam = emulated(f"faults={fault}&fault_seed=5")
    dropped = 0
    with cam:
        while dropped == 0:
            try:
                cam.grab()
            except FrameError:
                dropped += 1
        assert cam.last_fault is not None and cam.last_fault.cause is cause
        while True:  # the stream goes on: no fault now once a frame comes
            try:
                cam.grab()
                break
            except FrameError:
                pass
        assert cam.fault is None


def test_no_permission_names_the_udev_rule() -> None:
    cam = emulated()
    cam.emulator.access_denied = True
    with pytest.raises(CameraError, match="no permission"):
        cam.open()
    assert cam.fault is not None and cam.fault.cause is FaultCause.NO_PERMISSION
    assert UDEV_RULE in cam.fault.message and "\n" not in cam.fault.message


# -- the cell: registers, log, status line -------------------------------------------


class Registers:
    """A PLC polling the status, check and camera blocks (0-39, one request) every
    50 ms on its own connection until stopped."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.samples: list[dict[str, Any]] = []
        self.failure: list[BaseException] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Registers:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(10)
        assert not self.failure, self.failure

    def _run(self) -> None:
        async def go() -> None:
            async with PlcPoller("127.0.0.1", self.port) as plc:
                while not self._stop.is_set():
                    regs = await plc.read(0, rm.CAMERA.end)
                    status = rm.decode(rm.STATUS, regs[: rm.STATUS.end], plc.order)
                    camera = rm.decode(rm.CAMERA, regs[rm.CAMERA.base :], plc.order)
                    self.samples.append({**status, **camera})
                    await asyncio.sleep(0.05)

        try:
            asyncio.run(go())
        except BaseException as e:  # noqa: BLE001 - reported to the test
            self.failure.append(e)


def _ok(s: dict[str, Any]) -> bool:
    return bool(s["status_bits"] & rm.StatusBit.CAMERA_OK)


def _cell(uri: str, tmp_path: Path, duration_s: float) -> RunConfig:
    return RunConfig(
        CellConfig(
            camera=CameraSection(uri, retry_s=0.2, retry_max_s=0.4),
            calibration=CalibrationSection(frames=10),
            runner=RunnerConfig(status_every_s=0.2, grab_timeout_s=0.3),
            log=LogSection(dir=str(tmp_path)),
            modbus=ModbusSection(port=0, camera_timeout_s=0.5),
        ),
        duration_s=duration_s,
    )


def test_an_unplug_during_a_run_is_told_with_its_cause_and_the_replug_clears_it(
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    notify_socket: tuple[socket.socket, str],  # noqa: F811
) -> None:
    """The camera pulled for 1 s every 2.5 s (the emulator's schedule, real time):
    the PLC reads CAMERA_OK clear with camera_fault UNPLUGGED (not just "no frames"),
    then CAMERA_OK again with camera_fault 0, camera_last_fault UNPLUGGED and the
    reconnect counted; /cell/status, the status line and STATUS= say "unplugged"."""
    sock, path = notify_socket
    uri = f"uvc://emulated?scenario={E2E}&seed=4&realtime=1&faults=unplug_every_s:2.5,unplugged_s:1"
    caplog.set_level(logging.INFO)
    cfg = _cell(uri, tmp_path, 4.0)  # the loop's 4 s: one unplug, from 2.5 s to 3.5 s
    messages: list[str] = []
    done = threading.Event()

    def listen() -> None:  # read as systemd does: the socket's queue holds ~10 datagrams
        while not done.is_set():
            messages.extend(receive(sock, 0.05))

    listener = threading.Thread(target=listen)
    listener.start()
    try:
        with ModbusServer(cfg.cell.modbus) as srv, Registers(srv.address[1]) as plc:
            run(cfg, plc_link=srv, notifier=Notifier({"NOTIFY_SOCKET": path}))
    finally:
        done.set()
        listener.join(10)
    running = [s for s in plc.samples if s["status_bits"] & rm.StatusBit.CALIBRATED]
    down = [i for i, s in enumerate(running) if not _ok(s) and s["camera_fault"] == F.UNPLUGGED]
    assert down, running
    s = running[down[0]]
    assert s["fault_code"] == rm.FaultCode.NO_FRAMES and s["status_bits"] & rm.StatusBit.FAULT
    back = [s for s in running[down[0] :] if _ok(s) and s["camera_fault"] == F.NONE]
    assert back, running[down[0] :]
    assert back[-1]["camera_last_fault"] == F.UNPLUGGED and back[-1]["camera_reconnects"] >= 1
    # never a cause while frames come, never "ok" with a cause shown
    assert all(s["camera_fault"] == F.NONE for s in running if _ok(s))

    log_file = sorted(tmp_path.glob("*.mcap"))[-1]
    assert "/cell/status" in json_records_match_their_schemas(log_file)
    health = [r["health"] for _, r in read_log(log_file)[0]["/cell/status"]]
    faults = [h["camera_fault"] for h in health]
    i = faults.index("unplugged")
    assert None in faults[i:]  # back
    assert "UVC camera 1209:7d01" in health[i]["camera_fault_message"]
    lines = [r.getMessage() for r in caplog.records if r.name.startswith("tofcell")]
    assert any("no frame from the camera" in m and "camera unplugged:" in m for m in lines)
    statuses = [m for m in messages if m.startswith("STATUS=")]
    assert any("camera lost" in m and "(camera unplugged:" in m for m in statuses), statuses


def test_no_permission_at_start_is_told_with_its_cause_and_the_udev_rule(
    tmp_path: Path,
) -> None:
    """The device node refuses the process for its first 1 s (no udev rule), then
    lets it in: while the start retries, the PLC reads camera_fault NO_PERMISSION (not
    "absent"), the start-up's line names the udev rule; then CAMERA_OK with
    camera_fault 0 and camera_last_fault NO_PERMISSION."""
    lines: list[str] = []
    uri = f"uvc://emulated?scenario={E2E}&seed=4&realtime=1&faults=denied_s:1"
    cfg = dataclasses.replace(
        _cell(uri, tmp_path, 3.0), on_progress=lambda step, line: lines.append(line)
    )
    with ModbusServer(cfg.cell.modbus) as srv, Registers(srv.address[1]) as plc:
        run(cfg, plc_link=srv)
    starting = [s for s in plc.samples if s["fault_code"] == rm.FaultCode.NOT_RUNNING]
    denied = [s for s in starting if s["camera_fault"] == F.NO_PERMISSION]
    assert denied and not _ok(denied[0]), starting
    back = [s for s in plc.samples if _ok(s)]
    assert back and back[-1]["camera_fault"] == F.NONE
    assert back[-1]["camera_last_fault"] == F.NO_PERMISSION
    told = [line for line in lines if line.startswith("camera not opened (no permission)")]
    assert told and UDEV_RULE in told[0], lines
    log_file = sorted(tmp_path.glob("*.mcap"))[-1]
    health = [r["health"] for _, r in read_log(log_file)[0]["/cell/status"]]
    assert health[-1]["camera_last_fault"] == "no_permission"
