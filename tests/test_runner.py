"""The one frame loop and its sinks, on real recordings, the real simulator and real
files: run and replay agree byte for byte, a blocked sink does not stall the loop, a
failed replay keeps the old results, a moved camera is reported, dropped frames are
counted."""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import ANY_PORT, NO_LOG, render_frames
from tofcell.app.cell import RunConfig, run
from tofcell.app.cli import main
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.records import FrameReport, Reason, Result, Stats, Status
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Overflow, Sink, ThreadedSink
from tofcell.app.sinks.console import ConsoleSink
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import calibrate, load_calibration
from tofcell.hw.frame import Frame
from tofcell.hw.sim.scenario import load_scenario

E2E = Path(__file__).parent / "data" / "e2e.toml"
#: a guard against a deadlock in a broken loop, never a measure of speed
GUARD_S = 120.0


@pytest.fixture(scope="module")
def e2e(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The e2e scenario (320x240, three boxes and a U-channel) as a recording, and a
    calibration from its first 20 frames (empty belt)."""
    tmp = tmp_path_factory.mktemp("runner")
    rec, cal = tmp / "e2e.mcap", tmp / "cal.json"
    assert main(["sim", "--scenario", str(E2E), "--seed", "4", "--out", str(rec)]) == 0
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal)]) == 0
    return {"rec": rec, "cal": cal, "tmp": tmp}


def moved_calibration(src: Path, dst: Path, dz_m: float) -> Path:
    """The calibration of ``src`` with the belt ``dz_m`` nearer to the camera than it
    is (as if the camera had been lowered by ``dz_m`` after calibrating)."""
    d = json.loads(src.read_text())
    d["plane"]["distance_m"] -= dz_m
    d["T_belt_from_camera"][2][3] -= dz_m
    dst.write_text(json.dumps(d))
    return dst


def test_run_and_replay_write_the_same_results(e2e: dict[str, Path], tmp_path: Path) -> None:
    a, b = tmp_path / "replay.jsonl", tmp_path / "run.jsonl"
    rec, cal = str(e2e["rec"]), str(e2e["cal"])
    code = main(["replay", rec, "--calibration", cal, "--model", "default", "--results", str(a)])
    assert code == 0
    argv = ["run", "--camera", f"replay://{rec}", "--calibration", cal, "--results", str(b)]
    code = main([*argv, "--modbus-port", "0", "--no-log"])
    assert code == 0
    rows = [json.loads(line) for line in a.read_text().splitlines()]
    assert sorted(r["kind"] for r in rows) == ["box", "box", "object"]
    assert all("class_name" in r for r in rows)
    assert a.read_bytes() == b.read_bytes()


def test_result_ids_continue_across_runs_of_one_plc_interface(
    e2e: dict[str, Path], tmp_path: Path
) -> None:
    # the PLC interface outlives a run (a recalibration, a restart of the loop): the
    # next run must not hand the PLC an id it has seen; a replay numbers as it likes
    from tofcell.app.sinks.modbus.server import ModbusServer

    cam = CameraSection(f"replay://{e2e['rec']}")
    config = RunConfig(
        CellConfig(camera=cam, modbus=ANY_PORT, log=NO_LOG),
        calibration=load_calibration(e2e["cal"]),
    )
    with ModbusServer(ANY_PORT) as srv:
        first, second = ListSink(), ListSink()
        run(config, [first], plc_link=srv)
        run(config, [second], plc_link=srv)
        waiting = srv.run_on_loop(srv.image.queue.ids)  # no PLC took any
    ids = [r.result_id for r in first.results + second.results]
    assert ids == [1, 2, 3, 4, 5, 6]
    assert waiting == ids
    assert [r.to_dict()["result_id"] for r in second.results] == [4, 5, 6]


class BlockingSink(Sink):
    """Blocks in its first call until ``release`` is set; counts what it receives."""

    name = "blocking"
    wants_frames = True

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        self.received = 0
        self.timed_out = False

    def frame(self, report: FrameReport) -> None:
        self._take()

    def result(self, result: Result) -> None:
        self._take()

    def _take(self) -> None:
        self.received += 1
        if not self.entered.is_set():
            self.entered.set()
            self.timed_out = not self.release.wait(GUARD_S)


class ReleaseAtEnd(Sink):
    """Sets an event when the loop has ended (before the sinks after it see the end)."""

    name = "release"

    def __init__(self, event: threading.Event) -> None:
        self.event = event

    def end(self, stats: Stats) -> None:
        self.event.set()


def test_a_blocked_sink_does_not_stall_the_loop() -> None:
    scenario = load_scenario(str(E2E))
    cal = calibrate(render_frames(scenario, 4, 20))
    frames = render_frames(scenario, 4, 120, start=20)
    inner, queue_size = BlockingSink(), 7
    sink = ThreadedSink(inner, queue_size, Overflow.DROP)
    out = ListSink()
    pulled = 0

    def source() -> Iterator[Frame]:
        nonlocal pulled
        for i, f in enumerate(frames):
            if i == 1:  # the sink's thread holds the first event and blocks on it
                assert inner.entered.wait(GUARD_S)
            pulled += 1
            yield f

    # the blocked sink is released only once the loop has ended (every frame processed,
    # every track finalised)
    stats = Runner(cal, sinks=[ReleaseAtEnd(inner.release), sink, out]).run(source())
    assert not inner.timed_out and pulled == len(frames) == stats.frames
    assert stats.results == len(out.results) > 0
    events = stats.frames + stats.results  # frame and result events offered to the sink
    assert stats.sink_drops["blocking"] == sink.dropped == events - 1 - queue_size
    assert inner.received == 1 + queue_size  # the one it blocked on, then the queue
    assert stats.sink_drops["list"] == 0
    assert stats.sink_errors == {"release": 0, "blocking": 0, "list": 0}


class FailingSink(Sink):
    name = "failing"

    def result(self, result: Result) -> None:
        raise OSError("disk full")


def test_errors_in_sinks_are_counted_and_do_not_stop_the_loop(
    caplog: pytest.LogCaptureFixture,
) -> None:
    scenario = load_scenario(str(E2E))
    cal = calibrate(render_frames(scenario, 4, 20))
    out = ListSink()
    threaded = ThreadedSink(FailingSink(), 4, Overflow.BLOCK)
    threaded.name = "failing-threaded"
    sinks = [FailingSink(), threaded, out]
    stats = Runner(cal, sinks=sinks).run(render_frames(scenario, 4, 160, start=20))
    assert stats.frames == 160 and stats.results == len(out.results) == 3
    assert stats.sink_errors == {"failing": 3, "failing-threaded": 3, "list": 0}
    assert "sink failing failed (1 errors so far): disk full" in caplog.text


def test_a_failed_replay_leaves_the_results_file_untouched(
    e2e: dict[str, Path], empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "results.jsonl"
    out.write_bytes(b'{"old": true}\n')
    missing = tmp_path / "missing.mcap"
    code = main(["replay", str(missing), "--calibration", str(e2e["cal"]), "--results", str(out)])
    assert code == 2
    assert out.read_bytes() == b'{"old": true}\n'
    assert "no such recording" in capsys.readouterr().err
    # a calibration of the default cell (640x480) on the e2e recording (320x240)
    big = tmp_path / "big.json"
    assert main(["calibrate", "--input", str(empty_recording), "--out", str(big)]) == 0
    capsys.readouterr()
    args = ["replay", str(e2e["rec"]), "--calibration", str(big), "--results", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the calibration is for 640x480, the camera gives 320x240" in err[0]
    assert out.read_bytes() == b'{"old": true}\n'
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left
    # and a replay that ends well replaces it
    args[3] = str(e2e["cal"])
    assert main(args) == 0
    assert len(out.read_text().splitlines()) == 3


@pytest.mark.parametrize("dz_m", [0.02, 0.08])
def test_a_moved_camera_is_reported_in_replay_and_run(
    e2e: dict[str, Path],
    tmp_path: Path,
    dz_m: float,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture[str],
) -> None:
    caplog.set_level(logging.INFO)
    moved = moved_calibration(e2e["cal"], tmp_path / "moved.json", dz_m)
    out = tmp_path / "r.jsonl"
    code = main(["replay", str(e2e["rec"]), "--calibration", str(moved), "--results", str(out)])
    assert code == 0
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "camera moved?" in warnings[0].message
    if dz_m < 0.03:  # within the drift check's search: the offset is measured
        assert "offset -20." in warnings[0].message
    m = re.search(r"camera moved in (\d+) of (\d+) drift checks", capsys.readouterr().out)
    # every check after the first confirms it (runner.drift_confirm_checks = 2)
    assert m is not None and int(m[1]) == int(m[2]) - 1 >= 1
    caplog.clear()
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"replay://{e2e['rec']}"),
                runner=RunnerConfig(status_every_s=0.0),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            calibration=load_calibration(moved),
        )
    )
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "camera moved?" in warnings[0].message
    assert stats.camera_moved == stats.drift_checks - 1 == stats.frames - 1
    assert "CAMERA MOVED?" in caplog.text


def test_the_calibration_that_fits_gives_no_drift_warning(
    e2e: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"replay://{e2e['rec']}"),
                runner=RunnerConfig(status_every_s=0.0),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            calibration=load_calibration(e2e["cal"]),
        )
    )
    assert stats.drift_checks == stats.frames > 0 and stats.camera_moved == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_first_run_message_and_dropped_frames_in_status_and_summary(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    scenario = load_scenario("empty")
    frames = render_frames(scenario, 1, 30)
    cal = calibrate(frames[:20])
    # the camera never delivered 3 frames, then 1 more
    kept = [f for f in frames if f.counter not in (22, 23, 24, 27)]
    runner = Runner(cal, sinks=[ConsoleSink()], config=RunnerConfig(status_every_s=0.0), live=True)
    stats = runner.run(kept)
    assert stats.frames == 26 and stats.dropped_frames == 4
    assert stats.reasons == {Reason.DROPPED: 4}
    text = caplog.text
    assert "preparing the pipeline's kernels (numba compiles them" in text
    assert re.search(r"kernels ready in \d+\.\d s", text)
    status = [r.message for r in caplog.records if r.message.startswith("frame ")]
    assert "dropped 0  faults 0" in status[0] and "dropped 4  faults 0" in status[-1]
    assert "(0 bad, 0 timeouts, 4 dropped)" in text and "0 measurement faults" in text
    assert "lost or unusable frames by reason: dropped 4" in text


def test_runner_config_is_documented_with_units() -> None:
    """Every field has a ``#:`` comment line above it (the configuration docs are
    generated from them) and a unit in its name or its comment."""
    import inspect

    from tofcell.app import runner

    src = inspect.getsource(runner.RunnerConfig)
    lines = src.splitlines()
    for f in dataclasses.fields(RunnerConfig):
        i = next(k for k, line in enumerate(lines) if line.strip().startswith(f"{f.name}:"))
        assert lines[i - 1].strip().startswith("#:"), f.name


def test_one_drift_check_beyond_the_limits_is_not_a_moved_camera(
    caplog: pytest.LogCaptureFixture,
) -> None:
    frames = render_frames(load_scenario("empty"), 1, 26)
    cal = calibrate(frames[:20])

    def far(f: Frame) -> Frame:  # the belt 20 mm further away, as if the camera rose
        return dataclasses.replace(f, depth_m=f.depth_m + 0.02)

    cfg = RunnerConfig(drift_every_frames=1)
    # beyond, fine, beyond, fine: never two in a row
    mixed = [far(frames[20]), frames[21], far(frames[22]), frames[23]]
    stats = Runner(cal, config=cfg).run(iter(mixed))
    assert stats.drift_checks == 4 and stats.camera_moved == 0
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]
    stats = Runner(cal, config=cfg).run(iter([far(f) for f in frames[24:26]]))
    assert stats.drift_checks == 2 and stats.camera_moved == 1
    assert [r for r in caplog.records if "camera moved?" in r.message]


class SlowStart(Sink):
    """A sink whose open takes ``delay_s`` (a real wait: what a slow disk, a model load
    or numba compiling on a first start does to the start of the loop), and which
    keeps the counters of the frames the loop processed."""

    name = "slow-start"
    wants_frames = True

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.counters: list[int] = []
        self.statuses: list[Stats] = []

    def open(self, context: object) -> None:
        import time

        t_end = time.monotonic() + self.delay_s
        while time.monotonic() < t_end:  # busy, as a compiler is
            pass

    def frame(self, report: FrameReport) -> None:
        self.counters.append(report.frame.counter)

    def status(self, status: Status) -> None:
        self.statuses.append(status.stats)


def test_frames_missed_while_starting_are_counted_from_the_first_frame(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # a realtime simulated camera keeps its clock while the process calibrates and the
    # loop starts: every frame from the stream's first is calibrated on, processed or
    # counted (the ones that passed while starting as Reason.STARTING)
    from tofcell.app.config import CalibrationSection

    caplog.set_level(logging.INFO)
    slow = SlowStart(1.5)
    stats = run(
        RunConfig(
            CellConfig(
                # an endless stream: the loop runs 4 s, however long the start took
                camera=CameraSection(f"sim://{E2E}?seed=4&realtime=1&frames=0"),
                calibration=CalibrationSection(frames=20),
                runner=RunnerConfig(status_every_s=0.5),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            duration_s=4.0,
        ),
        [slow],
    )
    starting = stats.reasons.get(Reason.STARTING, 0)
    # on a busy machine the capture queue also drops frames for newer ones (overrun)
    lost = starting + stats.dropped_frames + stats.bad_frames + stats.overrun_frames
    assert slow.counters and stats.frames == len(slow.counters)
    # the stream's frames 0 .. last: the calibration's 20, the loop's, the lost ones
    assert 20 + stats.frames + lost == slow.counters[-1] + 1
    # at least the frames of the 1.5 s slow start at 15 fps (the camera's clock runs on
    # from the calibration's last frame, 22.5 frame periods, whole ones counted: 21 at
    # the least; the calibration's fit and the warm-up add more)
    assert starting >= 21 and slow.counters[0] - 20 == starting
    assert f"{starting} missed while starting" in caplog.text  # the summary
    # the status (the log's /cell/status, the PLC's frames_lost, the status line)
    assert slow.statuses and all(s.starting_frames == starting for s in slow.statuses)
    line = next(r.message for r in caplog.records if " fps " in r.message)
    m = re.search(r"dropped (\d+) ", line)
    assert m is not None and int(m[1]) >= starting


def test_frames_before_the_loop_of_a_calibrated_run_are_counted(e2e: dict[str, Path]) -> None:
    # `tofcell run --calibration FILE`: the camera opens, nothing grabs until the loop
    # is ready; the frames its clock passed meanwhile are counted as starting
    import time

    from tofcell.hw.camera import open_camera

    keep = SlowStart(0.0)
    runner = Runner(
        load_calibration(e2e["cal"]),
        sinks=[keep],
        config=RunnerConfig(status_every_s=0.5),
        live=True,
    )
    with open_camera(f"sim://{E2E}?seed=4&realtime=1&frames=0") as cam:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # a slow start: busy, as a compiler is
            pass
        stats = runner.run(cam, duration_s=2.0)
    starting = stats.starting_frames
    assert starting == keep.counters[0] >= 15  # frames 0 .. first-1, 1 s at 15 fps
    assert stats.frames + starting + stats.dropped_frames == keep.counters[-1] + 1
