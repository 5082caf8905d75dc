"""Belt calibration against the simulator's ground truth, and its refusals."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.cli import main
from tofcell.app.sources import grab_frames
from tofcell.calib.calibration import (
    CalibrationParams,
    DriftParams,
    block_noise,
    calibrate,
    check_drift,
    load_calibration,
)
from tofcell.calib.errors import CalibrationError
from tofcell.calib.region import parse_roi
from tofcell.calib.report import render_report
from tofcell.hw.errors import ConfigError
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import random_cell
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario

POSES = {
    "default": ((0.0, 0.01, 1.0), (3.0, -2.0, 2.0)),
    "high-skewed": ((0.05, -0.03, 1.1), (5.0, 4.0, -5.0)),
    "low-rolled": ((-0.02, 0.02, 0.9), (-4.0, 10.0, 3.0)),
}


def posed(position: tuple[float, ...], tilt: tuple[float, ...]) -> Scenario:
    s = load_scenario("empty")
    return dataclasses.replace(
        s, camera=dataclasses.replace(s.camera, position_m=position, tilt_deg=tilt)
    )


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def check_against_truth(cal, truth: dict) -> None:  # type: ignore[no-untyped-def]
    n_true = np.asarray(truth["normal_cam"])
    assert angle_deg(cal.plane.normal, n_true) < 0.1
    assert float(cal.plane.normal @ n_true) > 0  # toward the camera, as the truth
    assert abs(cal.plane.offset - truth["distance_m"]) < 1e-3
    assert cal.quality["surface_rms_mm"] < 1.0
    T_true = np.asarray(truth["T_belt_from_camera"])
    R_err = cal.T_belt_from_camera[:3, :3] @ T_true[:3, :3].T
    assert math.degrees(math.acos(min(1.0, (np.trace(R_err) - 1) / 2))) < 0.3
    assert np.abs(cal.T_belt_from_camera[:3, 3] - T_true[:3, 3]).max() < 5e-3
    assert abs(cal.belt_width_m - 0.60) < 0.01


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("pose", sorted(POSES))
def test_calibration_recovers_the_true_belt_plane(pose: str, seed: int) -> None:
    s = posed(*POSES[pose])
    frames = render_frames(s, seed, 20)
    cal = calibrate(frames)
    check_against_truth(cal, SimCell(s, seed).plane_truth())


def test_calibration_from_a_replayed_recording(empty_recording: Path) -> None:
    frames = grab_frames(str(empty_recording), 0, 20, 5.0)
    cal = calibrate(frames)
    check_against_truth(cal, SimCell(load_scenario("empty"), 1).plane_truth())


def test_calibration_is_deterministic() -> None:
    frames = render_frames(load_scenario("empty"), 1, 5)
    a, b = calibrate(frames), calibrate(frames)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())


def test_manual_region_of_interest_limits_the_belt_region() -> None:
    s = load_scenario("empty")
    frames = render_frames(s, 1, 20)
    roi = parse_roi("150,150 500,150 500,330 150,330")
    cal = calibrate(frames, roi_uv=roi)
    u, v = cal.pixel_polygon[:, 0], cal.pixel_polygon[:, 1]
    assert u.min() >= 149 and u.max() <= 501 and v.min() >= 149 and v.max() <= 331
    n_true = np.asarray(SimCell(s, 1).plane_truth()["normal_cam"])
    assert angle_deg(cal.plane.normal, n_true) < 0.1


def test_objects_on_the_belt_are_refused_with_the_frames_named() -> None:
    s = load_scenario("empty")
    t_enter = -(0.0 - s.stream.spawn_x_m) / s.belt.speed_m_s
    s = dataclasses.replace(
        s,
        stream=StreamConfig(
            objects=(ObjectSpec("box", size_m=(0.2, 0.15, 0.05), t_enter_s=t_enter),)
        ),
    )
    with pytest.raises(
        CalibrationError, match=r"objects on the belt: 5 of 5 frames.*\(frame: pixels 0 \("
    ):
        calibrate(render_frames(s, 1, 5))


def test_low_objects_on_the_belt_are_refused_too() -> None:
    s = load_scenario("empty")
    t_enter = -(0.1 - s.stream.spawn_x_m) / s.belt.speed_m_s
    s = dataclasses.replace(
        s, stream=StreamConfig(objects=(ObjectSpec("plate", t_enter_s=t_enter),))
    )
    with pytest.raises(CalibrationError, match="objects on the belt"):
        calibrate(render_frames(s, 1, 3))


#: name -> (camera height m, tof.sigma_1m_mm, per-pixel noise at the belt centre mm)
NOISY_CELLS = {
    "low, quiet": (0.9, 0.7, 1.0),
    "high, noisy": (1.35, 2.3, 5.0),
    # the old fixed 4 mm test refused this empty belt in 15 of 20 frames
    "high, noisier": (1.35, 3.5, 7.7),
}


def noisy_cell(name: str, obj: ObjectSpec | None = None) -> Scenario:
    """The empty default cell, straight above the belt at the height and noise of
    ``NOISY_CELLS[name]``, with ``obj`` at x = 0 at the first frame (moving on)."""
    height_m, sigma_1m_mm, _ = NOISY_CELLS[name]
    s = posed((0.0, 0.01, height_m), load_scenario("empty").camera.tilt_deg)
    s = dataclasses.replace(s, tof=dataclasses.replace(s.tof, sigma_1m_mm=sigma_1m_mm))
    if obj is not None:
        t_enter = -(0.0 - s.stream.spawn_x_m) / s.belt.speed_m_s
        s = dataclasses.replace(
            s, stream=StreamConfig(objects=(dataclasses.replace(obj, t_enter_s=t_enter),))
        )
    return s


def centre_noise_mm(frames: list[Frame]) -> float:
    """Median per-pixel temporal standard deviation over the central 40 x 40 pixels."""
    stack = np.stack([f.depth_m for f in frames])
    h, w = stack.shape[1:]
    c = stack[:, h // 2 - 20 : h // 2 + 20, w // 2 - 20 : w // 2 + 20]
    return float(np.nanmedian(np.nanstd(c, axis=0))) * 1000


@pytest.mark.parametrize("name", ["high, noisy", "high, noisier"])
def test_a_high_noisy_camera_calibrates_its_empty_belt(name: str) -> None:
    s = noisy_cell(name)
    frames = render_frames(s, 1, 20)
    assert centre_noise_mm(frames) == pytest.approx(NOISY_CELLS[name][2], rel=0.1)
    cal = calibrate(frames)
    truth = SimCell(s, 1).plane_truth()
    assert angle_deg(cal.plane.normal, np.asarray(truth["normal_cam"])) < 0.1
    assert abs(cal.plane.offset - truth["distance_m"]) < 2e-3
    T_true = np.asarray(truth["T_belt_from_camera"])
    R_err = cal.T_belt_from_camera[:3, :3] @ T_true[:3, :3].T
    assert math.degrees(math.acos(min(1.0, (np.trace(R_err) - 1) / 2))) < 0.3
    assert np.abs(cal.T_belt_from_camera[:3, 3] - T_true[:3, 3]).max() < 5e-3
    assert abs(cal.belt_width_m - 0.60) < 0.01


@pytest.mark.parametrize(
    "obj",
    [
        ObjectSpec("box", size_m=(0.30, 0.20, 0.010), yaw_deg=10.0),  # a 10 mm flat plate
        ObjectSpec("box", size_m=(0.06, 0.04, 0.04), y_m=0.1),  # a small 40 mm box
    ],
    ids=["plate-10mm", "box-40mm"],
)
@pytest.mark.parametrize("name", sorted(NOISY_CELLS))
def test_a_small_object_is_refused_at_low_and_high_noise(name: str, obj: ObjectSpec) -> None:
    frames = render_frames(noisy_cell(name, obj), 2, 8)
    with pytest.raises(
        CalibrationError, match=r"objects on the belt: 8 of 8 frames .* sigma of the noise measured"
    ):
        calibrate(frames)


def test_the_noise_is_measured_past_moving_and_still_objects() -> None:
    rng = np.random.default_rng(3)
    sigma_m = np.linspace(0.001, 0.004, 128)[None, None, :]  # grows to the right
    stack = (rng.standard_normal((12, 96, 128)) * sigma_m).astype(np.float32)
    stack[:, 10:30, 10:60] += 0.03  # a still object: cancels between frames
    for i in range(12):  # a 40 mm bar, 10 px wide, moving 4 px a frame
        stack[i, 40:90, 4 * i : 4 * i + 10] += 0.04
    stack[:, 90:, :] = np.nan  # no measurement: the blocks there get the median
    noise = block_noise(stack, 32)
    assert noise.shape == (96, 128)
    for col in range(0, 128, 32):
        expected = float(sigma_m[0, 0, col : col + 32].mean())
        assert noise[:32, col : col + 32] == pytest.approx(expected, rel=0.1)  # still object
        # the bar's moving edges are a fifth of the differences in its blocks: the median
        # moves little (its threshold rises by at most a quarter there)
        assert noise[32:90, col : col + 32] == pytest.approx(expected, rel=0.25)
    assert np.all(np.isfinite(noise))


def test_one_frame_is_tested_against_the_floor_alone(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING"):
        calibrate(render_frames(load_scenario("empty"), 1, 1))
    assert "one frame: the noise is not measured" in caplog.text


def test_too_few_valid_pixels_and_tilt_are_refused() -> None:
    s = load_scenario("empty")
    dark = dataclasses.replace(s, tof=dataclasses.replace(s.tof, amplitude_min=5000.0))
    with pytest.raises(CalibrationError, match="too few valid pixels: 0% < 30%"):
        calibrate(render_frames(dark, 1, 2))
    with pytest.raises(CalibrationError, match=r"tilted 3\.6 deg .*limit 2"):
        calibrate(render_frames(s, 1, 2), params=CalibrationParams(max_tilt_deg=2.0))
    with pytest.raises(CalibrationError, match="no frames"):
        calibrate([])


def test_calibration_file_round_trip_and_bad_files(tmp_path: Path) -> None:
    cal = calibrate(render_frames(load_scenario("empty"), 1, 5))
    path = tmp_path / "calib.json"
    cal.save(path)
    d = json.loads(path.read_text())
    for key in ("plane", "T_belt_from_camera", "belt_region", "surface_model", "quality", "camera"):
        assert key in d
    assert set(d["plane"]) >= {"normal_cam", "distance_m"}
    back = load_calibration(path)
    assert back.to_dict() == cal.to_dict()
    # the static scene: nearest depth to 0.1 mm, noise to 0.01 mm, NaN where never valid
    assert cal.static is not None and back.static is not None
    ok = np.isfinite(cal.static.near_m)
    assert np.array_equal(ok, np.isfinite(back.static.near_m))
    assert np.abs(back.static.near_m[ok] - cal.static.near_m[ok]).max() <= 0.5e-4 + 1e-6
    assert np.abs(back.static.noise_m - cal.static.noise_m).max() <= 0.5e-5 + 1e-7
    d_old = json.loads(path.read_text())
    d_old.pop("static_scene")  # a file from before the static scene still loads
    (tmp_path / "old.json").write_text(json.dumps(d_old))
    assert load_calibration(tmp_path / "old.json").static is None

    def broken(change, match: str) -> None:  # type: ignore[no-untyped-def]
        dd = json.loads(path.read_text())
        change(dd)
        p = tmp_path / "bad.json"
        p.write_text(json.dumps(dd))
        with pytest.raises(CalibrationError, match=match):
            load_calibration(p)

    broken(lambda dd: dd.pop("surface_model"), r"bad\.json: missing field 'surface_model'")
    broken(lambda dd: dd["plane"].pop("normal_cam"), r"plane: missing field 'normal_cam'")
    broken(lambda dd: dd.update(version=99), "version 99 is not supported")
    broken(lambda dd: dd["plane"].update(normal_cam=[0, 0, 2]), "not a unit vector")
    broken(
        lambda dd: dd.update(T_belt_from_camera=[[1, 0], [0, 1]]),
        r"T_belt_from_camera: expected shape",
    )
    broken(
        lambda dd: dd["surface_model"].update(coefficients_m=[0.0]),
        "coefficients_m: degree 3 needs 10",
    )
    broken(
        lambda dd: dd["static_scene"].update(shape=[10, 10]),
        r"static_scene\.near_depth_0\.1mm: holds 307200 values, the shape 10x10 needs 100",
    )
    broken(lambda dd: dd["static_scene"].pop("noise_0.01mm"), r"static_scene: missing")
    (tmp_path / "nojson.json").write_text("{")
    with pytest.raises(CalibrationError, match="not JSON"):
        load_calibration(tmp_path / "nojson.json")


def test_report_image_shows_the_belt(tmp_path: Path) -> None:
    frames = render_frames(load_scenario("empty"), 1, 5)
    cal = calibrate(frames)
    img = render_report(cal, frames[0].depth_m, frames[0].amplitude)
    assert img.shape == (480 + 90, 640, 3) and img.dtype == np.uint8
    centre = img[240, 320]
    assert not (centre[0] == centre[1] == centre[2])  # heat-mapped, not grey


def test_drift_check_notices_a_moved_camera() -> None:
    s = load_scenario("empty")
    cal = calibrate(render_frames(s, 1, 10))
    same = check_drift(render_frames(s, 5, 1, start=30)[0], cal)
    assert not same.moved() and abs(same.offset_mm) < 0.5
    lowered = posed((0.0, 0.01, 0.995), s.camera.tilt_deg)
    moved = check_drift(render_frames(lowered, 5, 1)[0], cal)
    assert moved.moved() and moved.offset_mm == pytest.approx(5.0, abs=1.0)
    # a quarter of the pixels (the default stride) tells what all of them tell
    frame = render_frames(lowered, 5, 1)[0]
    every = check_drift(frame, cal, DriftParams(stride_px=1))
    assert (every.offset_mm, every.tilt_deg) == pytest.approx(
        (moved.offset_mm, moved.tilt_deg), abs=0.1
    )
    assert DriftParams().stride_px == 2


def test_cli_calibrate_writes_json_and_report(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, rep = tmp_path / "c.json", tmp_path / "c.png"
    assert (
        main(
            [
                "calibrate",
                "--input",
                str(empty_recording),
                "--frames",
                "0:10",
                "--out",
                str(out),
                "--report",
                str(rep),
            ]
        )
        == 0
    )
    assert "camera-to-belt distance" in capsys.readouterr().out
    assert load_calibration(out).quality["n_frames"] == 10
    assert cv2.imread(str(rep)) is not None


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--frames", "5:2"], "--frames '5:2': need 0 <= START < STOP"),
        (["--frames", "0:50"], "has only 20"),
        (["--roi", "1,2 3"], "--roi vertex 2 '3'"),
    ],
)
def test_cli_calibrate_bad_arguments(
    empty_recording: Path,
    tmp_path: Path,
    args: list[str],
    match: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(
        ["calibrate", "--input", str(empty_recording), "--out", str(tmp_path / "c.json"), *args]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and match in err[0]


def test_roi_parsing() -> None:
    assert parse_roi("1,2 3,4 5,6").shape == (3, 2)
    with pytest.raises(ConfigError, match="at least 3"):
        parse_roi("1,2 3,4")


@pytest.mark.parametrize("cell", [16, 19])
def test_a_noisy_random_cell_is_not_refused_for_its_noise(cell: int) -> None:
    # development cells 16 (1.56 m up, 6.2 mm at 1 m) and 19 (0.9 m, 7.9 mm): with a fixed
    # 5 mm RANSAC threshold only 47 % and 80 % of their belt "fitted the plane" (refused)
    s = random_cell(cell, 320)
    empty = dataclasses.replace(s, stream=StreamConfig(empty_s=s.stream.empty_s))
    cal = calibrate(render_frames(empty, 0, 20))
    truth = SimCell(empty, 0).plane_truth()
    assert angle_deg(cal.plane.normal, np.asarray(truth["normal_cam"])) < 0.25
    assert abs(cal.plane.offset - truth["distance_m"]) < 3e-3
    assert cal.quality["inlier_share"] > 0.95


def test_a_binary_or_unreadable_calibration_file_is_a_calibration_error(tmp_path: Path) -> None:
    """The loader itself (not only the CLI's check before work) names the file: a
    daemon that loads the file it was configured with gets a CalibrationError, never a
    UnicodeDecodeError."""
    binary = tmp_path / "calib.json"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(CalibrationError, match=r"calib\.json: the calibration is not UTF-8"):
        load_calibration(binary)
    with pytest.raises(CalibrationError, match=r"missing\.json: cannot read the calibration"):
        load_calibration(tmp_path / "missing.json")
