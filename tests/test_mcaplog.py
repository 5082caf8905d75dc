"""The MCAP log of a run, read back with the plain mcap reader: Foxglove schemas,
decodable messages, time order, the results as reported, self-contained files,
rotation and retention, and a log that cannot be written while the cell runs on."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from tests.conftest import ANY_PORT
from tests.modbus_load import plc_beside
from tofcell.app.cell import RunConfig, run
from tofcell.app.classify import TrackClassifier
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig
from tofcell.app.records import FrameReport, RunCommands, RunContext
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.mcaplog import ACTIVE, LogSection
from tofcell.app.sinks.memory import ListSink
from tofcell.app.sinks.modbus import registers as rm
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.plc import PlcPoller
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.models.store import load_model, model_dir_of

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"


class JsonDecoderFactory(McapDecoderFactory):
    """Messages with JSON encoding, decoded by the standard library."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def cell(log: LogSection, uri: str = f"sim://{SCENARIO}?seed=4") -> CellConfig:
    return CellConfig(
        camera=CameraSection(uri),
        runner=RunnerConfig(status_every_s=0.5),
        modbus=ANY_PORT,
        log=log,
    )


def read_log(path: Path) -> tuple[dict[str, list], dict[str, str], list[str], dict[str, dict]]:
    """(messages by topic as (log_time, schema name, decoded), schema name by topic,
    attachment names, metadata by name) of one file, with the plain mcap reader."""
    by_topic: dict[str, list] = {}
    schemas: dict[str, str] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            assert schema is not None
            schemas[channel.topic] = schema.name
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
        f.seek(0)
        reader = make_reader(f)
        attachments = [a.name for a in reader.iter_attachments()]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return by_topic, schemas, attachments, metadata


def json_records_match_their_schemas(path: Path) -> set[str]:
    """Every JSON message of the file is strict JSON (no NaN) and valid under the JSON
    Schema its channel declares in the file (what Foxglove reads); the topics seen."""
    import jsonschema

    def no_constants(name: str) -> None:
        raise ValueError(f"{name} is not JSON")

    seen: set[str] = set()
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema is not None and schema.encoding == "jsonschema"
            record = json.loads(message.data, parse_constant=no_constants)
            jsonschema.validate(record, json.loads(schema.data))
            seen.add(channel.topic)
    return seen


def test_a_run_logs_every_channel_readable_by_the_plain_reader(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO)  # as the CLI sets it: the log channel gets INFO too
    out = ListSink()
    model = TrackClassifier(load_model(model_dir_of("default")), 8)
    stats = run(RunConfig(cell(LogSection(dir=str(tmp_path))), classifier=model), [out])
    files = sorted(tmp_path.iterdir())
    assert [p.suffix for p in files] == [".mcap"]  # complete: no .active left
    msgs, schemas, attachments, metadata = read_log(files[0])
    assert schemas["/tof/depth"] == "foxglove.RawImage"
    assert schemas["/tof/amplitude"] == "foxglove.RawImage"
    assert schemas["/tof/camera_info"] == "foxglove.CameraCalibration"
    assert schemas["/tf"] == "foxglove.FrameTransform"
    assert schemas["/log"] == "foxglove.Log"
    assert schemas["/cell/results"] == "tofcell.Result"
    depth = msgs["/tof/depth"]
    assert len(depth) == stats.frames
    # the simulator's depth has sub-mm detail: kept as it is (log.depth_encoding "auto")
    assert all(d.encoding == "32FC1" and d.width == 320 and d.height == 240 for _, d in depth)
    times = [t for t, _ in depth]
    assert times == sorted(times)  # time order holds
    # the results, exactly as reported (JSON, the same record as `replay --results`)
    results = [
        json.loads(d) if isinstance(d, (bytes, str)) else d for _, d in msgs["/cell/results"]
    ]
    assert results == [r.to_dict() for r in out.results] and len(results) == 3
    assert len(msgs["/cell/objects"]) == stats.frames
    assert msgs["/cell/status"], "no status logged"
    assert any("object 1:" in d.message for _, d in msgs["/log"])
    assert json_records_match_their_schemas(files[0]) >= {
        "/cell/objects",
        "/cell/results",
        "/cell/status",
    }
    status = msgs["/cell/status"][-1][1]
    assert status["counters"]["frames"] > 0 and status["frame_ms_max"] > 0
    # self-contained: the calibration and the model travel with the file
    assert {"calibration.json", "model.json"} <= set(attachments)
    assert json.loads(metadata["tofcell"]["classes"])  # class names by id
    tf = msgs["/tf"][0][1]
    assert tf.parent_frame_id == "belt" and abs(tf.rotation.w) > 0
    # the belt in 3-D: a cube per object in view, labelled, in the belt frame
    assert schemas["/cell/scene"] == "foxglove.SceneUpdate"
    cubes = [e for _, u in msgs["/cell/scene"] for e in u.entities]
    assert cubes and all(e.frame_id == "belt" and len(e.cubes) == 1 for e in cubes)
    ids = {e.id for e in cubes}
    assert {f"track-{r.track.track_id}" for r in out.results} <= ids
    # the scenario's 300 x 200 x 120 mm box, as a box
    assert any(
        "box" in e.texts[0].text
        and abs(e.cubes[0].size.x - 0.30) < 0.02
        and abs(e.cubes[0].size.y - 0.20) < 0.02
        for e in cubes
    )


def test_rotation_and_retention_keep_the_folder_under_its_cap(tmp_path: Path) -> None:
    # files of about 0.3 MB, at most 1 MB kept: a 12 s run at 15 fps writes several
    # (depth in whole mm: the sizes this test was made for)
    log = LogSection(
        dir=str(tmp_path), max_file_mb=0.3, max_total_mb=1.0, chunk_kb=64, depth_encoding="16UC1"
    )
    stats = run(RunConfig(cell(log)))
    files = sorted(tmp_path.glob("*.mcap"))
    assert not list(tmp_path.glob("*" + ACTIVE))
    sizes_mb = [p.stat().st_size / 1e6 for p in files]
    # the retention's rule, checked when the last file opened: the files kept before it,
    # with room for it at max_file_mb, within the cap. (Not the total: a file completes
    # on the write that takes it past max_file_mb, a whole frame of a few hundred kB
    # here, and which frame that is depends on where the status records fell, every
    # 0.5 s of wall time: the total reached 1.36 MB on a loaded machine, 0.95 on a
    # quiet one.)
    assert sum(sizes_mb[:-1]) + 0.3 <= 1.0 + 1e-9, sizes_mb
    assert len(files) >= 2
    # every kept file is complete and replays on its own: its own calibration and,
    # before its first frame, the camera's intrinsics and the belt frame
    frames = 0
    for p in files:
        msgs, _, attachments, _ = read_log(p)
        assert "calibration.json" in attachments
        if "/tof/depth" in msgs:
            assert "/tof/camera_info" in msgs and "/tf" in msgs
            assert msgs["/tof/camera_info"][0][0] <= msgs["/tof/depth"][0][0]
            frames += len(msgs["/tof/depth"])
    assert 0 < frames < stats.frames  # the oldest files were deleted


def test_an_unwritable_log_keeps_the_cell_running_and_the_plc_told(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the log folder should be")
    out = ListSink()
    with ModbusServer(ModbusSection(port=0, drain_timeout_s=0.0)) as srv:
        stats = run(
            RunConfig(cell(LogSection(dir=str(blocker / "logs"), retry_s=0.2))),
            [out],
            plc_link=srv,
        )

        async def status() -> dict[str, int]:
            async with PlcPoller(*srv.address) as p:
                return await p.status()

        s = asyncio.run(status())
    assert stats.results == 3 == len(out.results)  # the pipeline went on
    assert stats.sink_errors["mcap"] > 0  # what could not be logged is counted
    assert not s["status_bits"] & rm.StatusBit.LOGGING_OK


def test_decimated_raw_frames(tmp_path: Path) -> None:
    stats = run(RunConfig(cell(LogSection(dir=str(tmp_path), frame_every=5))))
    msgs, _, _, _ = read_log(next(tmp_path.glob("*.mcap")))
    assert len(msgs["/tof/depth"]) == -(-stats.frames // 5)
    assert len(msgs["/cell/objects"]) == stats.frames  # detections always


def test_calibrating_run_logs_too(tmp_path: Path) -> None:
    c = cell(LogSection(dir=str(tmp_path)), "sim://empty?seed=1&frames=30")
    c = CellConfig(
        camera=c.camera,
        calibration=CalibrationSection(frames=20),
        runner=c.runner,
        modbus=c.modbus,
        log=c.log,
    )
    stats = run(RunConfig(c))
    msgs, _, attachments, _ = read_log(next(tmp_path.glob("*.mcap")))
    assert len(msgs["/tof/depth"]) == stats.frames == 10
    assert "calibration.json" in attachments


def test_replay_of_a_log_reproduces_its_results_exactly(tmp_path: Path) -> None:
    # a camera that delivers whole millimetres (a recording in 16UC1): the log keeps
    # every bit the pipeline saw, and a replay of the log gives the run's results
    from tofcell.app.cli import main

    rec, cal = tmp_path / "rec.mcap", tmp_path / "cal.json"
    assert (
        main(
            [
                "sim",
                "--scenario",
                str(SCENARIO),
                "--seed",
                "4",
                "--depth-encoding",
                "16UC1",
                "--out",
                str(rec),
            ]
        )
        == 0
    )
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal)]) == 0
    logs = tmp_path / "logs"
    argv = ["run", "--camera", f"replay://{rec}", "--calibration", str(cal), "--log-dir", str(logs)]
    assert main([*argv, "--modbus-port", "0"]) == 0
    log_file = next(logs.glob("*.mcap"))
    msgs, _, _, _ = read_log(log_file)
    # whole millimetres, as the camera delivered them (log.depth_encoding "auto")
    assert {d.encoding for _, d in msgs["/tof/depth"]} == {"16UC1"}
    out = tmp_path / "replayed.jsonl"
    # no --calibration: the one the log carries; --compare against /cell/results
    code = main(["replay", str(log_file), "--model", "default", "--results", str(out), "--compare"])
    assert code == 0
    assert len(out.read_text().splitlines()) == 3
    # no model gives different results: the comparison says what differs
    code = main(["replay", str(log_file), "--model", "none", "--results", str(out), "--compare"])
    assert code == 1


def test_inspect_summarises_a_log_and_exports_its_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import csv

    from tofcell.app.cli import main

    stats = run(RunConfig(cell(LogSection(dir=str(tmp_path / "logs")))))
    log_file = next((tmp_path / "logs").glob("*.mcap"))
    out = tmp_path / "results.csv"
    assert main(["inspect", str(log_file), "--csv", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"{stats.frames} frames (0 missing in the frame counter" in text
    assert "3 results (2 boxes)" in text
    rows = list(csv.DictReader(out.open()))
    assert [r["kind"] for r in rows].count("box") == 2 and len(rows) == 3
    assert {"track_id", "length_mm", "class_id"} <= set(rows[0])
    assert [r["result_id"] for r in rows] == ["1", "2", "3"]  # as the PLC saw them


def test_a_run_killed_mid_file_is_recovered_and_replays(tmp_path: Path) -> None:
    # a real process, killed with SIGKILL while it writes: no summary, no footer
    import signal
    import subprocess
    import sys
    import time

    from tofcell.app.cli import main

    logs = tmp_path / "logs"
    cmd = [
        sys.executable,
        "-m",
        "tofcell.app.cli",
        "run",
        "--camera",
        f"sim://{SCENARIO}?seed=4&realtime=1",
    ]
    cmd += ["--log-dir", str(logs), "--modbus-port", "0", "--model", "none"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # wait until the log holds some chunks (64 kB chunks: see below), then kill
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            active = list(logs.glob("*.mcap.active")) if logs.exists() else []
            if active and active[0].stat().st_size > 3_000_000:
                break
            time.sleep(0.2)
        else:
            raise AssertionError("the run never wrote 3 MB of log")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    cut = next(logs.glob("*.mcap.active"))
    out = tmp_path / "recovered.mcap"
    assert main(["recover", str(cut), "--out", str(out)]) == 0
    msgs, schemas, attachments, _ = read_log(out)  # the plain reader takes it
    assert "calibration.json" in attachments and schemas["/tof/depth"] == "foxglove.RawImage"
    assert len(msgs["/tof/depth"]) > 0
    # at most the chunk being written is lost (log.chunk_kb = 4096 before compression)
    assert out.stat().st_size >= cut.stat().st_size - 4096 * 1024 - 65536
    results = tmp_path / "replayed.jsonl"
    assert main(["replay", str(out), "--results", str(results)]) == 0


def test_a_full_disk_keeps_the_pipeline_and_the_plc_interface_running(tmp_path: Path) -> None:
    # a real process whose files may not grow past 6 MB (RLIMIT_FSIZE: what a full
    # disk looks like to the writer, EFBIG), on a stream long enough to hit it
    import re
    import resource
    import signal
    import subprocess
    import sys
    import time

    limit = 6_000_000

    def limited() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a failed write, not a killed process
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    logs = tmp_path / "logs"
    cmd = [
        sys.executable,
        "-m",
        "tofcell.app.cli",
        "run",
        "--camera",
        f"sim://{SCENARIO}?seed=4&realtime=1",
    ]
    cmd += ["--log-dir", str(logs), "--modbus-port", "0", "--model", "none", "--duration", "60"]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=limited
    )
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        port = None
        t0 = time.monotonic()
        while port is None and time.monotonic() - t0 < 60:
            line = proc.stdout.readline()
            lines.append(line)
            m = re.search(r"Modbus TCP server on 127\.0\.0\.1:(\d+)", line)
            port = int(m[1]) if m else None
        assert port is not None, "".join(lines)

        async def watch() -> list[dict[str, int]]:
            seen = []
            async with PlcPoller("127.0.0.1", port) as p:
                t1 = time.monotonic()
                while time.monotonic() - t1 < 40:
                    s = await p.status()
                    seen.append(s)
                    faulted = [x for x in seen if not x["status_bits"] & rm.StatusBit.LOGGING_OK]
                    if (
                        len(faulted) >= 2
                        and seen[-1]["frame_counter"] > faulted[0]["frame_counter"]
                    ):
                        break
                    await asyncio.sleep(0.25)
            return seen

        seen = asyncio.run(watch())
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
        lines.append(rest)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines)
    faulted = [s for s in seen if not s["status_bits"] & rm.StatusBit.LOGGING_OK]
    assert faulted, "the PLC never saw the logging fault"
    # after the fault, frames still advance and the heartbeat goes on
    assert seen[-1]["frame_counter"] > faulted[0]["frame_counter"]
    assert seen[-1]["heartbeat"] != faulted[0]["heartbeat"]
    assert "write failed" in text and proc.returncode == 0
    assert "objects finalised" in text  # the run ended with its summary


def test_the_log_tells_the_plc_side_with_result_ids(tmp_path: Path) -> None:
    import threading

    taken: list[dict[str, int]] = []
    stop = threading.Event()

    out = ListSink()
    with ModbusServer(ModbusSection(port=0)) as srv:
        t = plc_beside(srv, taken, stop)
        try:
            run(RunConfig(cell(LogSection(dir=str(tmp_path)))), [out], plc_link=srv)
        finally:
            stop.set()
            t.join(20)
    msgs, schemas, _, _ = read_log(next(tmp_path.glob("*.mcap")))
    assert schemas["/cell/plc"] == "tofcell.PlcEvent"
    events = [d for _, d in msgs["/cell/plc"]]
    queued = [(e["result_id"], e["track_id"]) for e in events if e["event"] == "queued"]
    # what the PLC got is in the log: result id -> track id -> the result's record
    assert queued == [(r["result_id"], r["track_id"]) for r in taken]
    assert [e["result_id"] for e in events if e["event"] == "ack" and e["taken"]] == [
        r["result_id"] for r in taken
    ]
    assert any(e["event"] == "connect" for e in events)
    # /cell/results names each result by the id the PLC took it under
    results = [d for _, d in msgs["/cell/results"]]
    assert [(d["result_id"], d["track_id"]) for d in results] == queued
    assert [r.result_id for r in out.results] == [d["result_id"] for d in results]
    assert all(d["length_mm"] > 0 for d in results)


class SetsBeltSpeed(Sink):
    """Tells the loop the belt speed at one frame, as the PLC's command block does;
    notes the belt speed in use at every frame."""

    name = "belt-speed"
    wants_frames = True

    def __init__(self, at_counter: int | None, speed_m_s: float) -> None:
        """``at_counter`` None: at the first frame the sink sees."""
        self.at_counter, self.speed_m_s = at_counter, speed_m_s
        self.commands: RunCommands | None = None
        self.in_use: dict[int, float] = {}

    def open(self, context: RunContext) -> None:
        self.commands = context.commands

    def frame(self, report: FrameReport) -> None:
        first = not self.in_use
        self.in_use[report.frame.counter] = report.belt_speed_m_s
        at = report.frame.counter == self.at_counter or (self.at_counter is None and first)
        if at and self.commands is not None:
            self.commands.set_belt_speed(self.speed_m_s)


def replayed_belt_speeds(log_file: Path) -> dict[int, float]:
    """The belt speed in use at each frame of a replay of ``log_file`` by frame counter
    (the PLC's override as the log recorded it)."""
    from tofcell.app.classify import ClassifyStage
    from tofcell.app.offline import (
        recorded_belt_speed_overrides,
        recorded_calibration,
        run_recording,
    )

    again = SetsBeltSpeed(at_counter=-1, speed_m_s=0.0)
    run_recording(
        log_file,
        recorded_calibration(log_file),
        ClassifyStage(None),
        [again],
        belt_speed_overrides_m_s=recorded_belt_speed_overrides(log_file),
    )
    return again.in_use


def test_a_simulator_log_in_32FC1_with_a_plc_belt_speed_replays_exactly(tmp_path: Path) -> None:
    # the simulator's depth has sub-mm detail and its amplitude is fractional: logged
    # as 32FC1 both, and the belt speed the PLC set mid-run, the replay is the run
    from tofcell.app.cli import main

    told = SetsBeltSpeed(at_counter=60, speed_m_s=0.2)
    run(RunConfig(cell(LogSection(dir=str(tmp_path), depth_encoding="32FC1"))), [told])
    log_file = next(tmp_path.glob("*.mcap"))
    msgs, _, _, _ = read_log(log_file)
    assert {d.encoding for _, d in msgs["/tof/depth"]} == {"32FC1"}
    assert {d.encoding for _, d in msgs["/tof/amplitude"]} == {"32FC1"}
    # taken before the next frame, and recorded with every frame from there on
    overrides = {d["counter"]: d["belt_speed_override_m_s"] for _, d in msgs["/cell/objects"]}
    assert {c for c, v in overrides.items() if v is not None} == {c for c in overrides if c > 60}
    assert {v for v in overrides.values() if v is not None} == {0.2}
    assert told.in_use[61] == 0.2 and told.in_use[60] != 0.2
    out = tmp_path / "replayed.jsonl"
    code = main(["replay", str(log_file), "--results", str(out), "--compare"])
    assert code == 0 and len(out.read_text().splitlines()) == 3
    # the replay ran with the belt speed as the run did, from the same frame on
    assert replayed_belt_speeds(log_file) == told.in_use


def small_frames(n: int) -> list:
    """``n`` frames of the e2e cell with a box in view, from an 80x60 camera (the
    log's sizes scale with the pixels; the rules do not)."""
    import dataclasses

    from tests.conftest import render_frames
    from tofcell.hw.sim.scenario import load_scenario

    s = load_scenario(str(SCENARIO))
    cam = dataclasses.replace(s.camera, width=80, height=60, fx=65.6, fy=65.6, cx=39.5, cy=29.5)
    return render_frames(dataclasses.replace(s, camera=cam), 4, n, start=45)


def folder_bytes(d: Path) -> int:
    return sum(p.stat().st_size for p in d.iterdir() if p.is_file())


@pytest.mark.parametrize("cap", ["total", "free disk"])
def test_an_hour_of_log_files_stays_under_its_caps(tmp_path: Path, cap: str) -> None:
    # an hour of 10 fps on the writer's own clock: files complete by duration (60 s)
    # or size, and the folder stays under its cap after every frame; a disk short of
    # free space keeps only the file being written
    import dataclasses

    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    base = small_frames(10)
    fps, seconds = 10, 3600
    cap_mb, chunk_kb = 3.0, 64
    now_s = [0.0]
    section = LogSection(
        dir=str(tmp_path),
        max_file_s=60.0,
        max_file_mb=1.0,
        max_total_mb=cap_mb,
        min_free_mb=0.0 if cap == "total" else 1e12,  # more than any disk has free
        chunk_kb=chunk_kb,
        frame_every=50,  # a raw frame every 5 s: a minute's file is under 1 MB
    )
    w = McapLogWriter(section, clock=lambda: now_s[0])
    w.open(RunContext("an hour"))
    worst = 0
    for i in range(fps * seconds):
        now_s[0] = i / fps
        t_ns = 1_700_000_000_000_000_000 + i * 1_000_000_000 // fps
        fr = dataclasses.replace(base[i % len(base)], counter=i, host_ns=t_ns, device_ns=t_ns)
        w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
        worst = max(worst, folder_bytes(tmp_path))  # after every frame
        if cap == "free disk":  # only the active file, or the one just completed
            assert len(list(tmp_path.iterdir())) <= 1
    w.close()
    assert w.faults == 0 and w.lost == 0
    assert seconds / 60 <= len(w.completed) <= seconds / 60 + 1  # by duration
    assert worst <= cap_mb * 1e6 + 2 * chunk_kb * 1024  # give or take a chunk
    kept = sorted(tmp_path.glob("*.mcap"))
    assert not list(tmp_path.glob("*" + ACTIVE))
    assert kept == sorted(w.completed)[-len(kept) :]  # the newest kept, the oldest gone
    if cap == "free disk":
        assert len(kept) == 1
    # each kept file is complete, its own, and spans a minute of frames (the last:
    # what was left at the end)
    for k, p in enumerate(kept):
        msgs, _, _, _ = read_log(p)
        times = [t for t, _ in msgs["/cell/objects"]]
        shortest_s = 0 if k == len(kept) - 1 else 59
        assert shortest_s * 1_000_000_000 <= times[-1] - times[0] <= 60 * 1_000_000_000
        assert "/tof/depth" in msgs and "/tof/camera_info" in msgs


def test_a_log_of_raw_frames_with_objects_only_replays_exactly(tmp_path: Path) -> None:
    # the empty belt before, between and after the objects is left out of the raw
    # frames; the replay sees every frame that could change a track and gives the
    # run's results
    from tofcell.app.cli import main

    log = LogSection(dir=str(tmp_path), depth_encoding="32FC1", raw_frames="with_objects")
    told = SetsBeltSpeed(at_counter=None, speed_m_s=0.2)  # on the empty belt: not kept
    run(RunConfig(cell(log)), [told])
    log_file = next(tmp_path.glob("*.mcap"))
    msgs, _, _, _ = read_log(log_file)
    kept, frames = len(msgs["/tof/depth"]), len(msgs["/cell/objects"])
    assert 0 < kept < 0.9 * frames  # the empty belt at least was left out
    assert len(msgs["/tof/amplitude"]) == kept
    out = tmp_path / "replayed.jsonl"
    code = main(["replay", str(log_file), "--results", str(out), "--compare"])
    assert code == 0 and len(out.read_text().splitlines()) == 3
    # the PLC's belt speed, set on a frame the log left out, in force at every frame
    # the replay has, as in the run
    replayed = replayed_belt_speeds(log_file)
    assert len(replayed) == kept and min(told.in_use) not in replayed
    assert replayed == {c: told.in_use[c] for c in replayed}
    assert set(replayed.values()) == {0.2}


def test_plc_events_and_log_lines_survive_rotation(tmp_path: Path) -> None:
    # a file completes after nearly every frame: the PLC events and log records that
    # wait for the writer go into the next file, none lost between two
    import dataclasses

    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    base = small_frames(1)[0]
    w = McapLogWriter(LogSection(dir=str(tmp_path), max_file_mb=0.01, chunk_kb=64))
    w.open(RunContext("rotating"))
    for i in range(10):
        w.plc_events.append({"event": "ack", "t_ns": i, "result_id": i + 1, "taken": True})
        fr = dataclasses.replace(base, counter=i, host_ns=base.host_ns + i, device_ns=i)
        w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
    w.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 5 and w.lost == 0
    acks = [d["result_id"] for p in files for _, d in read_log(p)[0].get("/cell/plc", [])]
    assert acks == list(range(1, 11))


def test_two_runs_within_a_second_keep_both_files(tmp_path: Path) -> None:
    # a service restarted at once names its first file in the same second as the last
    # run's: it must not overwrite it
    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    fr = small_frames(1)[0]
    for run_name in ("first", "second"):
        w = McapLogWriter(LogSection(dir=str(tmp_path)))
        w.open(RunContext(run_name))
        w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
        w.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 2
    assert [read_log(p)[3]["tofcell"]["source"] for p in files] == ["first", "second"]


def test_replay_of_a_simulator_run_compares_identical_with_no_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the README's `tofcell run` on the simulated cell (calibrated at start, the
    # default model, the default log), not realtime: the log is self-contained and
    # keeps every bit the camera delivered, so `tofcell replay LOG --compare` with
    # nothing else gives what the PLC got
    from tofcell.app.cli import main

    logs = tmp_path / "logs"
    argv = ["run", "--camera", f"sim://{SCENARIO}?seed=4", "--log-dir", str(logs)]
    assert main([*argv, "--modbus-port", "0"]) == 0
    log_file = next(logs.glob("*.mcap"))
    msgs, _, attachments, _ = read_log(log_file)
    assert {"calibration.json", "model.json", "model.npz"} <= set(attachments)
    recorded = [d for _, d in msgs["/cell/results"]]
    assert len(recorded) == 3 and all("class_id" in r for r in recorded)
    capsys.readouterr()
    assert main(["replay", str(log_file), "--compare"]) == 0
    assert "identical: 3 results, as recorded" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.jsonl"))  # no results file asked for, none written
    # replayed without the model: each result's class fields differ, by result id
    assert main(["replay", str(log_file), "--compare", "--model", "none"]) == 1
    out = capsys.readouterr().out
    first = recorded[0]
    rid = first["result_id"]
    assert f"result {rid} (track {first['track_id']}): class_id: recorded " in out
    assert f"class_id: recorded {first['class_id']}, replayed (absent)" in out
    assert "length_mm" not in out  # the dimensions are the run's, to the bit


def test_the_model_a_log_carries_is_checked_as_a_model_folder_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # arrays that are not the ones model.json names: refused, naming the log; a log
    # of the version before the arrays travelled, of the shipped model: that model
    from tofcell.app.cli import main
    from tofcell.app.offline import recorded_model
    from tofcell.app.sinks.mcaplog import McapLogWriter

    shipped = load_model(model_dir_of("default"))
    assert shipped.arrays is not None
    logs = {}
    for name, arrays in (("tampered", shipped.arrays[:-8] + b"12345678"), ("older", None)):
        d = tmp_path / name
        w = McapLogWriter(LogSection(dir=str(d)))
        w.open(RunContext("test", model_meta=shipped.meta, model_arrays=arrays))
        w.close()
        logs[name] = next(d.glob("*.mcap"))
    from tests.conftest import render_frames
    from tofcell.calib.calibration import calibrate
    from tofcell.hw.sim.scenario import load_scenario

    cal = tmp_path / "cal.json"  # (these logs carry none)
    calibrate(render_frames(load_scenario(str(SCENARIO)), 4, 20)).save(cal)
    capsys.readouterr()
    code = main(["replay", str(logs["tampered"]), "--compare", "--calibration", str(cal)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert f"{logs['tampered']}: attachment/model.npz: SHA-256 does not match" in err[0]
    older = recorded_model(logs["older"])
    assert older is not None and older.arrays == shipped.arrays


def retry_on_a_full_disk(log_dir: str, limit: int) -> None:
    """In a child process: a log writer whose files may not grow past ``limit`` bytes
    (RLIMIT_FSIZE: EFBIG, what a full disk is to the writer), fed 80x60 frames for two
    minutes on its own clock (a retry every 10 s); prints its faults and losses."""
    import resource
    import signal

    import numpy as np

    from tofcell.app.sinks.mcaplog import McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects
    from tofcell.hw.frame import Frame
    from tofcell.hw.intrinsics import Intrinsics

    intr = Intrinsics(80, 60, 65.6, 65.6, 39.5, 29.5)
    rng = np.random.default_rng(0)  # incompressible depth: a chunk every few frames
    now_s = [0.0]
    w = McapLogWriter(LogSection(dir=log_dir, chunk_kb=64, retry_s=10.0), clock=lambda: now_s[0])
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a failed write, not a killed process
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    w.open(RunContext("a full disk"))
    for i in range(240):
        now_s[0] = i * 0.5
        depth = rng.uniform(0.5, 1.5, (60, 80)).astype(np.float32)
        fr = Frame(depth, None, i * 50_000_000, 1_700_000_000_000_000_000 + i * 50_000_000, i, intr)
        w.frame(FrameReport(fr, FrameObjects(fr.counter, fr.device_ns), None))
    w.close()
    print(json.dumps({"faults": w.faults, "lost": w.lost}))


@pytest.mark.parametrize("limit", [0, 4096, 200_000])
def test_retries_on_a_full_disk_leave_no_file_without_data(tmp_path: Path, limit: int) -> None:
    # a file whose open or first chunk failed holds nothing a recovery could use: it is
    # removed (today's 0-byte .active every retry_s: 8,600 a day); a file that got
    # whole chunks before the disk filled stays, and recovers
    import subprocess
    import sys

    from tofcell.app.cli import main

    logs = tmp_path / "logs"
    code = f"from tests.test_mcaplog import retry_on_a_full_disk as f; f({str(logs)!r}, {limit})"
    repo = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    counts = json.loads(done.stdout.strip().splitlines()[-1])
    assert counts["faults"] >= 6  # the disk was full at every retry of the two minutes
    left = sorted(logs.iterdir())
    assert not [p for p in left if p.stat().st_size == 0]
    if limit < 100_000:  # not one chunk fits: nothing is left
        assert left == []
        return
    assert len(left) == counts["faults"]  # each try got chunks on disk: all kept
    for p in left:
        assert p.name.endswith(".mcap" + ACTIVE)
        out = tmp_path / p.name.replace(ACTIVE, "")
        assert main(["recover", str(p), "--out", str(out)]) == 0
        assert read_log(out)[0]["/tof/depth"]


def test_make_run_keeps_its_logs_under_the_cap_the_readme_states(tmp_path: Path) -> None:
    # the README's first command passes the log's cap through the configuration that
    # `make run-config` writes; the writer keeps a folder under max_total_mb (the hour
    # test above), with files of a quarter of it
    import re
    import subprocess

    from tofcell.app.config import load_config

    repo = Path(__file__).resolve().parents[1]
    cap = re.search(r"^LOG_MAX_MB \?= (\d+)$", (repo / "Makefile").read_text(), re.M)
    assert cap is not None
    first_lines = (repo / "README.md").read_text().split("\n\n")[1]
    assert f"logs/ kept under {int(cap[1]) // 1000} GB" in first_lines
    for mb, config in ((int(cap[1]), tmp_path / "default.toml"), (12, tmp_path / "12.toml")):
        argv = ["make", "-s", "-C", str(repo), "run-config", f"RUN_CONFIG={config}"]
        subprocess.run([*argv, f"LOG_MAX_MB={mb}"], check=True, timeout=60)
        log = load_config(config).log
        assert log.max_total_mb == mb and log.max_file_mb == mb // 4
    dry = subprocess.run(
        ["make", "-n", "-C", str(repo), "run"], capture_output=True, text=True, check=True
    ).stdout
    assert "tofcell run --config build/make-run.toml " in dry
