"""MCAP recordings: sim -> file -> replay://, other tools' files, and bad files."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.writer import Writer as ProtobufWriter

from tests.conftest import render_frames
from tofcell.app.cli import main
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import EndOfStream, RecordingError
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics
from tofcell.hw.recording import RecordingWriter, camera_calibration, ground_truth, raw_image
from tofcell.hw.replay import read_frames
from tofcell.hw.sim.scenario import load_scenario


def replay_all(path: Path) -> list[Frame]:
    out = []
    with open_camera(f"replay://{path}") as cam:
        while True:
            try:
                out.append(cam.grab())
            except EndOfStream:
                return out


def test_sim_recording_round_trips_to_the_mm_and_bit_exactly_in_32FC1(
    empty_recording: Path, tmp_path: Path
) -> None:
    frames = render_frames(load_scenario("empty"), 1, 20)
    # the default, as a ToF camera delivers depth: whole millimetres (16UC1)
    mm = [f.depth_m for f in replay_all(empty_recording)]
    assert len(mm) == 20
    for a, d in zip(frames, mm, strict=True):
        assert np.array_equal(np.isnan(a.depth_m), np.isnan(d))
        ok = ~np.isnan(d)
        assert np.abs(a.depth_m[ok] - d[ok]).max() <= 0.0005 + 1e-6  # rounded to the mm
        assert np.array_equal(np.rint(d[ok] * 1000), np.rint(a.depth_m[ok] * 1000))
    exact = tmp_path / "empty32.mcap"
    argv = ["sim", "--scenario", "empty", "--seed", "1", "--duration", "0.667"]
    assert main([*argv, "--depth-encoding", "32FC1", "--out", str(exact)]) == 0
    back = replay_all(exact)
    assert len(back) == 20
    for a, b in zip(frames, back, strict=True):
        assert a.depth_m.tobytes() == b.depth_m.tobytes()
        assert a.amplitude is not None and b.amplitude is not None
        assert a.amplitude.tobytes() == b.amplitude.tobytes()
        assert (a.counter, a.device_ns, a.host_ns) == (b.counter, b.device_ns, b.host_ns)
        assert a.intrinsics == b.intrinsics
    with empty_recording.open("rb") as f:
        att = {a.name: a for a in make_reader(f).iter_attachments()}
    truth = json.loads(att["ground_truth.json"].data)
    assert truth["scenario"] == "empty" and truth["seed"] == 1 and truth["frames"] == 20
    assert len(truth["camera"]["normal_cam"]) == 3
    assert ground_truth(empty_recording) == truth


def test_a_recording_without_ground_truth_has_none(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    with RecordingWriter(path) as w:
        for f in render_frames(load_scenario("empty"), 2, 2):
            w.write(f)
    assert ground_truth(path) is None
    with RecordingWriter(path) as w:
        w.write(render_frames(load_scenario("empty"), 2, 1)[0])
        w.attach("ground_truth.json", b"[1, 2")
    with pytest.raises(RecordingError, match=r"ground_truth\.json is not valid JSON"):
        ground_truth(path)


def test_16uc1_recording_keeps_millimetres_and_invalid_pixels(tmp_path: Path) -> None:
    frames = render_frames(load_scenario("empty"), 2, 3)
    path = tmp_path / "mm.mcap"
    with RecordingWriter(path, depth_encoding="16UC1") as w:
        for f in frames:
            w.write(f)
    back = list(read_frames(path))
    for a, b in zip(frames, back, strict=True):
        assert np.array_equal(np.isnan(a.depth_m), np.isnan(b.depth_m))
        ok = np.isfinite(a.depth_m)
        assert np.abs(a.depth_m[ok] - b.depth_m[ok]).max() <= 0.0005 + 1e-7


def _intr() -> Intrinsics:
    return Intrinsics(8, 6, 5.0, 5.0, 3.5, 2.5)


def test_json_encoded_recording_from_another_tool(tmp_path: Path) -> None:
    path = tmp_path / "json.mcap"
    depth_mm = np.arange(48, dtype=np.uint16).reshape(6, 8) + 900
    depth_mm[0, 0] = 0
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        img_schema = w.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        cal_schema = w.register_schema("foxglove.CameraCalibration", "jsonschema", b"{}")
        cd = w.register_channel("/cam/depth", "json", img_schema)
        cc = w.register_channel("/cam/info", "json", cal_schema)
        intr = _intr()
        cal = {
            "timestamp": {"sec": 1, "nsec": 0},
            "frame_id": "cam",
            "width": 8,
            "height": 6,
            "distortion_model": "plumb_bob",
            "D": [0, 0, 0, 0, 0],
            "K": intr.K.ravel().tolist(),
            "R": [],
            "P": [],
        }
        w.add_message(cc, 10, json.dumps(cal).encode(), 10)
        for k in range(2):
            img = {
                "timestamp": {"sec": 1, "nsec": k},
                "frame_id": "cam",
                "width": 8,
                "height": 6,
                "encoding": "16UC1",
                "step": 16,
                "data": base64.b64encode(depth_mm.tobytes()).decode(),
            }
            w.add_message(cd, 20 + k, json.dumps(img).encode(), 20 + k)
        w.finish()
    with open_camera(f"replay://{path}?depth_topic=/cam/depth&info_topic=/cam/info") as cam:
        f0, f1 = cam.grab(), cam.grab()
    assert f0.amplitude is None and f0.intrinsics == intr
    assert np.isnan(f0.depth_m[0, 0])
    assert f0.depth_m[0, 1] == np.float32(0.901)
    assert (f0.counter, f1.counter) == (0, 1)
    assert (f0.device_ns, f1.device_ns, f1.host_ns) == (1_000_000_000, 1_000_000_001, 21)


def _write(
    path: Path,
    images: list[tuple[str, np.ndarray, str]],
    with_info: bool = True,
    info: Intrinsics | None = None,
) -> None:
    with path.open("wb") as f:
        w = ProtobufWriter(f)
        if with_info:
            w.write_message(
                "/tof/camera_info",
                camera_calibration(info or _intr(), 0, "tof"),
                log_time=1,
                publish_time=1,
            )
        for k, (topic, arr, enc) in enumerate(images):
            w.write_message(
                topic, raw_image(arr, enc, 5, "tof"), log_time=2 + k, publish_time=2 + k
            )
        w.finish()


def _error(path: Path) -> str:
    with pytest.raises(RecordingError) as e:
        list(read_frames(path))
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_bad_recordings_give_one_line_errors(tmp_path: Path, empty_recording: Path) -> None:
    good = np.ones((6, 8), np.float32)
    p = tmp_path / "enc.mcap"
    _write(p, [("/tof/depth", (good * 255).astype(np.uint8), "rgb8")])
    assert "topic /tof/depth message 0" in _error(p) and "rgb8" in _error(p)

    p = tmp_path / "nocal.mcap"
    _write(p, [("/tof/depth", good, "32FC1")], with_info=False)
    assert "missing calibration" in _error(p)

    p = tmp_path / "size.mcap"
    _write(p, [("/tof/depth", np.ones((4, 8), np.float32), "32FC1")])
    msg = _error(p)
    assert "8x4" in msg and "8x6" in msg and "message 0" in msg

    p = tmp_path / "ampsize.mcap"
    _write(
        p, [("/tof/depth", good, "32FC1"), ("/tof/amplitude", np.ones((3, 8), np.float32), "32FC1")]
    )
    assert "size mismatch" in _error(p)

    p = tmp_path / "nodepth.mcap"
    _write(p, [])
    assert "no depth images" in _error(p)

    data = empty_recording.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: len(data) // 2])
    delivered = []
    with pytest.raises(RecordingError, match="truncated or corrupt") as e:
        for fr in read_frames(p):
            delivered.append(fr)
    assert "\n" not in str(e.value)
    assert 0 < len(delivered) < 20  # what was readable came through first

    with pytest.raises(RecordingError, match="no such recording"):
        open_camera(f"replay://{tmp_path / 'missing.mcap'}").open()


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_a_damaged_chunk_is_an_error_not_pixels(tmp_path: Path, compression: str) -> None:
    # a log's chunk with a few bytes zeroed (a bad sector): the replay names the file
    # and says it is corrupt, whatever the compression, rather than decode garbage
    from tofcell.app.records import FrameReport, RunContext
    from tofcell.app.sinks.mcaplog import LogSection, McapLogWriter
    from tofcell.app.vision.pipeline import FrameObjects

    d = tmp_path / compression
    w = McapLogWriter(LogSection(dir=str(d), compression=compression, chunk_kb=64))
    w.open(RunContext("test"))
    for f in render_frames(load_scenario("empty"), 1, 6):
        w.frame(FrameReport(f, FrameObjects(f.counter, f.device_ns), None))
    w.close()
    log_file = next(d.glob("*.mcap"))
    data = bytearray(log_file.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    bad = tmp_path / f"bad-{compression}.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="truncated or corrupt") as e:
        list(read_frames(bad))
    assert str(bad) in str(e.value)
    from tofcell.app.inspect import summarize

    with pytest.raises(RecordingError, match="not a readable tofcell log") as e:
        summarize(bad)  # tofcell inspect reads every message: it meets the chunk
    assert str(bad) in str(e.value)


def test_cli_reports_bad_recording_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "nocal.mcap"
    _write(p, [("/tof/depth", np.ones((6, 8), np.float32), "32FC1")], with_info=False)
    code = main(["calibrate", "--input", str(p), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("tofcell: error: ")
