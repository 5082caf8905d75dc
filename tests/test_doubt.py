"""Results that carry their doubt (issue 17, item 3): once the drift check confirms
that the camera moved, every result until a new calibration is flagged
``camera_moved`` in JSON lines, the MCAP log and the Modbus flags word, the PLC's
status block says so, and by default (``runner.results_in_doubt = "withhold"``) the
PLC does not get them (counted); with "publish" it gets them with the flag set.

The cell: the e2e scenario (320x240, three boxes and a U-channel) calibrated on its
unmoved camera, then run with the camera 30 mm higher, through the real simulator,
the real Modbus server and a real pymodbus client on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path

import pytest

from tests.conftest import NO_LOG, render_frames
from tests.modbus_load import plc_beside
from tests.test_mcaplog import json_records_match_their_schemas
from tofcell.app.cell import RunConfig, run
from tofcell.app.cli import main
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.inspect import summarize
from tofcell.app.records import FrameReport, Result, Stats
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.mcaplog import LogSection, LogSink
from tofcell.app.sinks.memory import ListSink
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.recording import json_messages
from tofcell.hw.sim.scenario import load_scenario

E2E = Path(__file__).parent / "data" / "e2e.toml"
SEED = 4
#: a guard against a hung PLC thread, never a measure of speed
GUARD_S = 60.0


def raised_scenario(dst: Path, dz_m: float) -> Path:
    """The e2e scenario with its camera ``dz_m`` higher (as if moved after calibrating)."""
    s = load_scenario(str(E2E))
    x, y, z = s.camera.position_m
    text = E2E.read_text().replace("[camera]\n", f"[camera]\nposition_m = [{x}, {y}, {z + dz_m}]\n")
    dst.write_text(text)
    return dst


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    tmp = tmp_path_factory.mktemp("doubt")
    cal = calibrate(render_frames(load_scenario(str(E2E)), SEED, 20))
    return {"cal": cal, "moved": raised_scenario(tmp / "raised.toml", 0.030), "tmp": tmp}


def run_cell(
    scenario: Path,
    cal: BeltCalibration,
    tmp: Path,
    runner: RunnerConfig,
    log_dir: Path | None = None,
) -> tuple[Stats, list[dict[str, int]], list[dict[str, int]], list[dict[str, object]]]:
    """The main job on ``scenario`` with a PLC beside it: (stats, the results the PLC
    took, the status blocks it read, the JSON lines of --results)."""
    taken: list[dict[str, int]] = []
    statuses: list[dict[str, int]] = []
    stop = threading.Event()
    results = tmp / "results.jsonl"
    log = NO_LOG if log_dir is None else LogSection(dir=str(log_dir))
    with ModbusServer(ModbusSection(port=0, drain_timeout_s=2.0)) as srv:
        t = plc_beside(srv, taken, stop, statuses)
        try:
            stats = run(
                RunConfig(
                    CellConfig(
                        camera=CameraSection(f"sim://{scenario}?seed={SEED}"),
                        runner=runner,
                        log=log,
                    ),
                    calibration=cal,
                    results_path=results,
                ),
                plc_link=srv,
            )
        finally:
            stop.set()
            t.join(GUARD_S)
    lines = [json.loads(x) for x in results.read_text().splitlines()]
    return stats, taken, statuses, lines


def test_a_raised_camera_flags_every_result_and_withholds_it_from_the_plc(
    cell: dict[str, object], tmp_path: Path
) -> None:
    logs = tmp_path / "logs"
    stats, taken, statuses, lines = run_cell(
        cell["moved"],
        cell["cal"],
        tmp_path,
        RunnerConfig(status_every_s=0.0),
        logs,  # type: ignore[arg-type]
    )
    assert stats.camera_moved > 0 and stats.results >= 2
    # JSON lines: every result flagged, none has a PLC id (it was not published)
    assert len(lines) == stats.results
    assert all(r["camera_moved"] is True and r["withheld"] is True for r in lines)
    assert all("result_id" not in r for r in lines)
    assert stats.results_flagged == stats.results_withheld == stats.results
    # the PLC got none, and its handshake shows no gap: no id was taken
    assert taken == []
    running = [s for s in statuses if s["status_bits"] & rm.StatusBit.CALIBRATED]
    last = running[-1]
    assert last["status_bits"] & rm.StatusBit.RESULTS_IN_DOUBT
    assert last["status_bits"] & rm.StatusBit.FAULT
    assert last["fault_code"] == rm.FaultCode.CAMERA_MOVED
    assert last["last_result_id"] == 0 and last["overrun_count"] == 0
    assert last["results_withheld"] == last["results_flagged"] > 0
    # the MCAP log, read back: the same flags, and every record fits its schema
    files = sorted(logs.glob("tofcell-*.mcap"))
    assert files
    logged = [r for f in files for r in json_messages(f, "/cell/results")]
    assert logged == lines
    assert any(s["in_doubt"] for f in files for s in json_messages(f, "/cell/status"))
    for f in files:
        json_records_match_their_schemas(f)
    # tofcell inspect's CSV names the flags
    csv = summarize(files[0]).csv().splitlines()
    head = csv[0].split(",")
    assert "camera_moved" in head and "withheld" in head
    col = head.index("camera_moved")
    assert all(row.split(",")[col] == "True" for row in csv[1:])


def test_with_publish_the_plc_gets_them_with_the_flag_set(
    cell: dict[str, object], tmp_path: Path
) -> None:
    cfg = RunnerConfig(status_every_s=0.0, results_in_doubt="publish")
    stats, taken, statuses, lines = run_cell(cell["moved"], cell["cal"], tmp_path, cfg)  # type: ignore[arg-type]
    assert stats.results >= 2 and len(taken) == stats.results == len(lines)
    assert [r["result_id"] for r in taken] == list(range(1, stats.results + 1))
    assert all(r["flags"] & rm.ResultFlag.CAMERA_MOVED for r in taken)
    assert all(r["camera_moved"] is True and "withheld" not in r for r in lines)
    assert [r["result_id"] for r in lines] == [r["result_id"] for r in taken]
    assert stats.results_flagged == stats.results and stats.results_withheld == 0
    last = [s for s in statuses if s["status_bits"] & rm.StatusBit.CALIBRATED][-1]
    assert last["status_bits"] & rm.StatusBit.RESULTS_IN_DOUBT
    assert last["fault_code"] == rm.FaultCode.CAMERA_MOVED
    assert last["results_flagged"] > 0 and last["results_withheld"] == 0


def test_an_unmoved_camera_flags_nothing(cell: dict[str, object], tmp_path: Path) -> None:
    stats, taken, statuses, lines = run_cell(
        E2E,
        cell["cal"],
        tmp_path,
        RunnerConfig(status_every_s=0.0),  # type: ignore[arg-type]
    )
    assert stats.camera_moved == 0 and stats.results == 3 == len(taken) == len(lines)
    assert not any(r["flags"] & rm.ResultFlag.CAMERA_MOVED for r in taken)
    assert not any("camera_moved" in r or "withheld" in r for r in lines)
    assert stats.results_flagged == stats.results_withheld == 0
    running = [s for s in statuses if s["status_bits"] & rm.StatusBit.CALIBRATED]
    assert running and not any(s["status_bits"] & rm.StatusBit.RESULTS_IN_DOUBT for s in running)
    assert all(s["results_flagged"] == 0 for s in running)


# -- the latch and the results between the first check beyond and the confirming one --


def _far(f: Frame, dz_m: float = 0.02) -> Frame:
    """The frame with the belt ``dz_m`` further away, as if the camera had risen."""
    return dataclasses.replace(f, depth_m=f.depth_m + dz_m)


def test_the_doubt_latches_until_a_new_calibration() -> None:
    # the belt is away in two checks in a row (confirmed), then back where the
    # calibration says: the results stay flagged, since a moved camera does not come
    # back by itself
    s = load_scenario(str(E2E))
    frames = render_frames(s, SEED, 180)
    cal = calibrate(frames[:20])
    out = ListSink()
    cfg = RunnerConfig(drift_every_frames=1, results_in_doubt="publish")
    run_frames = [_far(f) for f in frames[20:22]] + frames[22:]
    Runner(cal, sinks=[out], config=cfg).run(iter(run_frames))
    assert len(out.results) == 3
    assert all(r.camera_moved and not r.withheld for r in out.results)
    assert [r.result_id for r in out.results] == [1, 2, 3]


class _At(Sink):
    """Each result with the number of frames the loop had processed when it came."""

    name = "at"
    wants_frames = True

    def __init__(self) -> None:
        self.n = 0
        self.results: list[tuple[int, Result]] = []

    def frame(self, report: FrameReport) -> None:
        self.n += 1

    def result(self, result: Result) -> None:
        self.results.append((self.n, result))


def test_results_between_the_first_check_beyond_and_the_confirming_one_are_flagged() -> None:
    # drift checks every 10 frames (loop frames 1, 11, 21, ...; each after the frame's
    # results); the camera rises 20 mm at the check before the first result: that
    # check is the first beyond the limits, the next one confirms it, and the first
    # result, finalised in between, waits for it and carries the flag
    every = 10
    s = load_scenario(str(E2E))
    frames = render_frames(s, SEED, 180)[20:]
    cal = calibrate(render_frames(s, SEED, 20))
    cfg = RunnerConfig(drift_every_frames=every)
    plain = _At()
    Runner(cal, sinks=[plain], config=cfg).run(iter(frames))
    assert len(plain.results) == 3 and not any(r.camera_moved for _, r in plain.results)
    first = plain.results[0][0]
    assert (first - 1) % every != 0  # finalised between two checks
    check = every * ((first - 1) // every) + 1  # the last check before it (loop frame)
    moved = frames[: check - 1] + [_far(f) for f in frames[check - 1 :]]
    out = _At()
    stats = Runner(cal, sinks=[out], config=cfg).run(iter(moved))
    assert stats.camera_moved > 0 and out.results
    # it came at the confirming check, flagged; so did every result after it
    assert out.results[0][0] == check + every
    assert all(r.camera_moved and r.withheld and r.result_id == 0 for _, r in out.results)
    assert stats.results_flagged == stats.results_withheld == len(out.results)


def test_a_replay_of_the_log_gives_the_runs_flags(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a live run (a drift check at every frame) whose camera rises 20 mm at loop frame
    # 110, logged lossless (32FC1: the simulator's float depth); the replay checks the
    # drift where the run did (its /cell/status records), not every 150 frames (which
    # would find the move at frame 151, after the results): the same flags
    s = load_scenario(str(E2E))
    frames = render_frames(s, SEED, 180)[20:]
    cal = calibrate(render_frames(s, SEED, 20))
    cal.save(tmp_path / "cal.json")
    moved = frames[:109] + [_far(f) for f in frames[109:]]
    logs = tmp_path / "logs"
    log_sink = LogSink(LogSection(dir=str(logs), depth_encoding="32FC1"))
    out = ListSink()
    cfg = RunnerConfig(status_every_s=0.0)
    stats = Runner(cal, sinks=[out, log_sink], config=cfg, live=True).run(iter(moved))
    assert stats.results_flagged == stats.results == 3
    (log,) = sorted(logs.glob("tofcell-*.mcap"))
    results = tmp_path / "replay.jsonl"
    argv = ["replay", str(log), "--calibration", str(tmp_path / "cal.json")]
    code = main([*argv, "--results", str(results), "--compare"])
    assert "identical: 3 results" in capsys.readouterr().out and code == 0
    replayed = [json.loads(x) for x in results.read_text().splitlines()]
    assert [r["camera_moved"] for r in replayed] == [True] * 3


def _results_log(path: Path, records: list[dict[str, object]]) -> None:
    """A log holding just these ``/cell/results`` records (JSON, as the log writes them)."""
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("tofcell.Result", "jsonschema", b"{}")
        channel = w.register_channel("/cell/results", "json", schema)
        for i, r in enumerate(records):
            w.add_message(channel, i, json.dumps(r).encode(), i)
        w.finish()


def test_compare_pairs_withheld_results_that_have_no_id_by_position(tmp_path: Path) -> None:
    """A log of a camera moved mid-run holds results with ids and withheld ones
    without: the same results replayed are identical, and a difference in a withheld
    one is named by its place."""
    from tofcell.app.offline import compare_results

    published = {"result_id": 7, "track_id": 1, "length_mm": 300.0}
    withheld = [
        {"track_id": t, "length_mm": 200.0, "camera_moved": True, "withheld": True} for t in (2, 3)
    ]
    log_path = tmp_path / "run.mcap"
    _results_log(log_path, [published, *withheld])
    replayed = tmp_path / "replayed.jsonl"
    replayed.write_text("".join(json.dumps(r) + "\n" for r in [published, *withheld]))
    same, text = compare_results(log_path, replayed)
    assert same, text
    changed = [published, withheld[0], {**withheld[1], "length_mm": 201.0}]
    replayed.write_text("".join(json.dumps(r) + "\n" for r in changed))
    same, text = compare_results(log_path, replayed)
    assert not same
    assert "result #3 (track 3): length_mm: recorded 200.0, replayed 201.0" in text
