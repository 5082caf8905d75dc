"""Health (issue 18 item 5): a simulated run with a real Modbus server, `tofcell status`
read against it, the health block against the /cell/status record of the same
interval in the MCAP log, and `tofcell status` with nothing listening."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.test_mcaplog import json_records_match_their_schemas, read_log
from tofcell.app.cell import RunConfig, run
from tofcell.app.cli import main
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.reasons import Reason
from tofcell.app.records import CameraState
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.mcaplog import LogSection
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.health import read_health
from tofcell.app.sinks.modbus.plc import PlcPoller
from tofcell.app.sinks.modbus.server import ModbusServer

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"


def _health_now(port: int) -> dict[str, Any]:
    async def go() -> dict[str, Any]:
        async with PlcPoller("127.0.0.1", port) as plc:
            return await read_health(plc)

    return asyncio.run(go())


def test_status_command_reads_the_running_cell_and_matches_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    codes: list[int] = []
    held: list[socket.socket] = []
    failure: list[BaseException] = []

    def technician(port: int) -> None:
        try:
            # a PLC stays connected all along (a TCP connection is a client)
            plc = socket.create_connection(("127.0.0.1", port))
            held.append(plc)
            t_end = time.monotonic() + 60
            while time.monotonic() < t_end:  # the first status, two intervals on
                h = _health_now(port)["health"]
                if h is not None and h["status_counter"] and h["fps_0p01"] and h["frame_p50_us"]:
                    break
                time.sleep(0.1)
            time.sleep(0.6)
            codes.append(main(["status", "--port", str(port)]))
            codes.append(main(["status", "--port", str(port), "--json"]))
        except BaseException as e:  # noqa: BLE001 - reported to the test
            failure.append(e)

    with ModbusServer(ModbusSection(port=0)) as srv:
        t = threading.Thread(target=technician, args=(srv.address[1],), daemon=True)
        t.start()
        stats = run(
            RunConfig(
                CellConfig(
                    camera=CameraSection(f"sim://{SCENARIO}?seed=4&realtime=1"),
                    runner=RunnerConfig(status_every_s=0.3),
                    log=LogSection(dir=str(tmp_path)),
                ),
                duration_s=7.0,
            ),
            plc_link=srv,
        )
        t.join(30)
        for c in held:
            c.close()
    assert not failure, failure
    assert codes == [0, 0]
    assert stats.frames > 0
    out = capsys.readouterr().out
    text, js = out.rsplit("\n{", 1)
    for label in (
        "frame rate:",
        "loop time:    p50",
        "latency:      p50",
        "dropped:",
        "queues:       capture",
        "logging:      ok",
        "PLC:          2 connected",
        "camera:       open",
        "drift:        height",
        "in doubt:     no",
    ):
        assert label in text, (label, text)
    assert "fault:        none" in text
    # starting frames were missed while the cell warmed up and calibrated: by reason
    got = json.loads("{" + js)
    h, names = got["health"], got["names"]
    assert names["camera_state"] == "open" and names["fault"] == "none"
    assert "camera_ok" in names["status_bits"] and "calibrated" in names["status_bits"]
    assert got["status"]["clients"] == 2  # the PLC and the command itself

    # the same interval in the log: the /cell/status record with the block's counter
    files = sorted(tmp_path.glob("*.mcap"))
    assert files
    assert "/cell/status" in json_records_match_their_schemas(files[-1])
    records = [r for _, r in read_log(files[-1])[0]["/cell/status"]]
    (rec,) = [r for r in records if r["counter"] == h["status_counter"]]
    rh = rec["health"]
    assert abs(h["fps_0p01"] / 100 - rec["fps"]) <= 0.0051
    for p in rm.PERCENTILES:
        for what in ("frame", "latency"):
            ms = rh[f"{what}_ms_p{p}"]
            assert ms is not None and ms > 0
            assert abs(h[f"{what}_p{p}_us"] / 1000 - ms) <= 0.0011, (what, p)
    assert rh["frame_ms_p50"] <= rh["frame_ms_p95"] <= rh["frame_ms_p99"]
    assert rh["latency_ms_p50"] >= rh["frame_ms_p50"]  # the latency holds the loop's time
    lost = rec["counters"]["lost_frames"]
    for r in Reason:
        assert h[f"frames_{r.value}"] == lost.get(r.value, 0), r
    assert lost.get(Reason.STARTING.value, 0) > 0  # the real-time cell ran while starting
    assert h["capture_queue_depth"] == rh["capture_queue_depth"]
    assert h["capture_queue_capacity"] == rh["capture_queue_size"] > 0
    log_h = rh["sinks"]["mcap"]
    assert h["log_queue_depth"] == log_h["queue_depth"]
    assert h["log_queue_capacity"] == log_h["queue_size"] > 0
    assert h["log_written_mb"] == round(log_h["bytes_written"] / 1e6)
    assert log_h["bytes_written"] > 0 and h["log_faults"] == log_h["faults"] == 0
    assert rh["sinks"]["modbus"]["clients"] >= 1
    assert rh["camera"] == CameraState.OPEN.value
    assert h["camera_faults"] == rh["camera_faults"]
    for reg, key, scale in (
        ("drift_lateral_0p1mm", "drift_lateral_mm", 10),
        ("drift_yaw_0p01deg", "drift_yaw_deg", 100),
    ):
        v = rec[key]
        if v is None or math.isnan(v):
            assert h[reg] == rm.NOT_MEASURED_I16
        else:
            assert abs(h[reg] / scale - v) <= 0.5 / scale + 1e-9
    assert h["connections"] >= 4  # the PLC, the technician's polls and the two commands


def test_status_command_without_a_cell_is_one_line_and_exit_2(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["status", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert err == f"tofcell: error: status: no Modbus server at 127.0.0.1:{port}\n"


def test_health_block_before_any_status_shows_the_camera_absent() -> None:
    with ModbusServer(ModbusSection(port=0)) as srv:
        srv.camera_state(CameraState.ABSENT, 3)
        time.sleep(0.2)
        got = _health_now(srv.address[1])
    h = got["health"]
    assert got["status"]["protocol_version"] == rm.PROTOCOL_VERSION == 5
    assert h is not None and rm.CameraCode(h["camera_state"]) is rm.CameraCode.ABSENT
    assert h["camera_faults"] == 3 and h["status_counter"] == 0
    assert h["drift_lateral_0p1mm"] == rm.NOT_MEASURED_I16


def test_camera_codes_name_the_camera_states() -> None:
    assert [c.name for c in rm.CameraCode] == [s.name for s in CameraState]


def test_status_and_plc_take_the_cells_address_from_its_configuration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cell set to unit id 7 and CDAB discards unit 1's frames: `tofcell status`
    without flags failed against it, with its configuration (--config or
    $TOFCELL_CONFIG) it reads the cell; a flag given wins over the file."""
    with ModbusServer(ModbusSection(port=0, unit_id=7, word_order="CDAB")) as srv:
        port = srv.address[1]
        cfg = tmp_path / "cell.toml"
        cfg.write_text(f'[modbus]\nport = {port}\nunit_id = 7\nword_order = "CDAB"\n')
        assert main(["status", "--config", str(cfg), "--json"]) == 0
        got = json.loads(capsys.readouterr().out)
        assert got["status"]["protocol_version"] == rm.PROTOCOL_VERSION
        monkeypatch.setenv("TOFCELL_CONFIG", str(cfg))
        assert main(["status", "--json"]) == 0
        assert (
            json.loads(capsys.readouterr().out)["status"]["protocol_version"] == rm.PROTOCOL_VERSION
        )
        assert main(["status", "--unit", "1"]) == 2  # the flag wins: unit 1 is not answered
        capsys.readouterr()
        # plc: the word-order check passes with the file's CDAB (ABCD would be refused)
        assert main(["plc", "--count", "0", "--duration", "0.3", "--status-every", "0"]) == 0
        assert "word order" not in capsys.readouterr().err.lower()
        assert main(["plc", "--word-order", "ABCD", "--duration", "0.3"]) == 2
        assert "--word-order CDAB" in capsys.readouterr().err
    zero = tmp_path / "zero.toml"
    zero.write_text("[modbus]\nport = 0\n")
    assert main(["status", "--config", str(zero)]) == 2
    assert "modbus.port 0" in capsys.readouterr().err
