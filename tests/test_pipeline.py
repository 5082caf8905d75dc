"""The per-frame pipeline on simulator frames with known answers, and end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.conftest import render_frames
from tofcell.app.cli import main
from tofcell.app.reasons import Reason
from tofcell.app.vision.pipeline import Pipeline
from tofcell.app.vision.segment import fill_holes
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario
from tofcell.hw.sim.shapes import TOOL_SHAPES

DEFAULT = load_scenario("default")


@pytest.fixture(scope="module")
def pipe() -> Pipeline:
    cal: BeltCalibration = calibrate(render_frames(load_scenario("empty"), 1, 20))
    return Pipeline(cal)


def at_x(x_m: float, s: Scenario = DEFAULT) -> float:
    return -(x_m - s.stream.spawn_x_m) / s.belt.speed_m_s


def scene(*objects: ObjectSpec) -> Scenario:
    return dataclasses.replace(DEFAULT, stream=StreamConfig(objects=objects))


def one_frame(*objects: ObjectSpec, seed: int = 3) -> Frame:
    return render_frames(scene(*objects), seed, 1)[0]


def test_warm_up_runs_every_stage_on_a_synthetic_box(pipe: Pipeline) -> None:
    (o,) = pipe.warm_up().objects  # the synthetic box, 100 mm high, noise-free
    assert o.is_box and abs(o.height_m - 0.1) < 0.001


def test_empty_belt_has_no_objects(pipe: Pipeline) -> None:
    for f in render_frames(load_scenario("empty"), 7, 3, start=20):
        found = pipe.process(f)
        assert found.objects == [] and found.reason is None


def test_one_box_at_45_degrees(pipe: Pipeline) -> None:
    f = one_frame(
        ObjectSpec("box", size_m=(0.30, 0.20, 0.15), yaw_deg=45.0, y_m=0.02, t_enter_s=at_x(0.05))
    )
    (o,) = pipe.process(f).objects
    assert o.is_box and not o.truncated
    assert abs(o.length_m - 0.30) < 0.004 and abs(o.width_m - 0.20) < 0.004
    assert abs(o.height_m - 0.15) < 0.0015
    assert abs(o.yaw_deg - 45.0) < 1.0
    assert abs(o.centre_m[0] - 0.05) < 0.003 and abs(o.centre_m[1] - 0.02) < 0.003
    assert abs(o.volume_box_m3 - 0.009) < 0.0003
    assert abs(o.volume_grid_m3 - 0.009) < 0.0009  # edge cells: the grid integral runs high


def test_touching_boxes_of_different_height_are_two(pipe: Pipeline) -> None:
    f = one_frame(
        ObjectSpec("box", size_m=(0.30, 0.15, 0.15), yaw_deg=10, y_m=0.075, t_enter_s=at_x(0.0)),
        ObjectSpec("box", size_m=(0.25, 0.12, 0.10), yaw_deg=10, y_m=-0.06, t_enter_s=at_x(0.0)),
    )
    objs = sorted(pipe.process(f).objects, key=lambda o: -o.height_m)
    assert len(objs) == 2
    assert abs(objs[0].height_m - 0.15) < 0.002 and abs(objs[1].height_m - 0.10) < 0.002
    assert abs(objs[0].width_m - 0.15) < 0.006 and abs(objs[1].width_m - 0.12) < 0.006


@pytest.mark.parametrize(("refl_a", "refl_b", "expected"), [(0.3, 0.6, 2), (0.5, 0.55, 1)])
def test_touching_boxes_of_equal_height_split_where_the_amplitude_shows_a_seam(
    pipe: Pipeline, refl_a: float, refl_b: float, expected: int
) -> None:
    f = one_frame(
        ObjectSpec(
            "box",
            size_m=(0.30, 0.15, 0.12),
            yaw_deg=10,
            y_m=0.075,
            reflectivity=refl_a,
            t_enter_s=at_x(0.0),
        ),
        ObjectSpec(
            "box",
            size_m=(0.25, 0.12, 0.121),
            yaw_deg=10,
            y_m=-0.06,
            reflectivity=refl_b,
            t_enter_s=at_x(0.0),
        ),
    )
    objs = sorted(pipe.process(f).objects, key=lambda o: -o.length_m)
    assert len(objs) == expected
    if expected == 2:
        assert abs(objs[0].length_m - 0.30) < 0.005 and abs(objs[0].width_m - 0.15) < 0.005
        assert abs(objs[1].length_m - 0.25) < 0.005 and abs(objs[1].width_m - 0.12) < 0.005


def test_box_cut_by_the_field_of_view_is_truncated(pipe: Pipeline) -> None:
    f = one_frame(ObjectSpec("box", size_m=(0.30, 0.20, 0.10), t_enter_s=at_x(0.62)))
    (o,) = pipe.process(f).objects
    assert o.truncated


@pytest.mark.parametrize(
    ("kind", "pose"), [(k, p) for k, s in TOOL_SHAPES.items() for p in s.poses]
)
def test_every_tool_pose_is_one_object(pipe: Pipeline, kind: str, pose: str) -> None:
    for yaw in (25.0, 100.0):
        f = one_frame(ObjectSpec(kind, pose, yaw_deg=yaw, y_m=0.02, t_enter_s=at_x(0.0)))
        objs = pipe.process(f).objects
        assert len(objs) == 1, f"{kind}/{pose} at {yaw} deg gave {len(objs)} objects"


NOT_CUBOID = [
    ("helmet", "upright"),
    ("helmet", "upside_down"),
    ("helmet", "on_side"),
    ("rod_washers", "lying"),
    ("u_channel", "open_up"),
    ("angle_bracket", "apex_up"),
    ("angle_bracket", "leg_down"),
    ("extrusion", "on_side"),
    ("formwork_panel", "face_down"),
]


@pytest.mark.parametrize(("kind", "pose"), NOT_CUBOID)
def test_shapes_that_are_not_cuboids_from_above_are_not_boxes(
    pipe: Pipeline, kind: str, pose: str
) -> None:
    """(A U-channel lying open side down looks like a box from above: the classifier's job.)"""
    f = one_frame(ObjectSpec(kind, pose, yaw_deg=25.0, y_m=0.02, t_enter_s=at_x(0.0)))
    (o,) = pipe.process(f).objects
    assert not o.is_box


def test_bad_frames_give_no_objects_and_a_reason(pipe: Pipeline) -> None:
    good = render_frames(load_scenario("empty"), 1, 1)[0]
    nan = dataclasses.replace(good, depth_m=np.full_like(good.depth_m, np.nan))
    zero = dataclasses.replace(good, depth_m=np.zeros_like(good.depth_m))
    small = dataclasses.replace(good, depth_m=np.ones((10, 10), np.float32))
    assert pipe.process(nan).reason is Reason.NO_VALID_PIXELS
    assert pipe.process(zero).reason is Reason.NO_VALID_PIXELS
    assert pipe.process(small).reason is Reason.WRONG_SHAPE
    for f in (nan, zero, small):
        assert pipe.process(f).objects == []


def test_fill_holes() -> None:
    m = np.zeros((7, 7), np.uint8)
    m[1:6, 1:6] = 1
    m[3, 3] = 0
    m[0, 0] = 0
    out = fill_holes(m)
    assert out[3, 3] == 1 and out[0, 0] == 0 and out.sum() == 25


@settings(max_examples=12, deadline=None, derandomize=True)
@given(yaw=st.floats(-89.0, 89.0), x=st.floats(-0.2, 0.2), y=st.floats(-0.08, 0.08))
def test_box_measurement_is_invariant_to_yaw_and_position(
    pipe: Pipeline, yaw: float, x: float, y: float
) -> None:
    f = one_frame(
        ObjectSpec("box", size_m=(0.26, 0.18, 0.12), yaw_deg=yaw, y_m=y, t_enter_s=at_x(x))
    )
    (o,) = pipe.process(f).objects
    assert abs(o.length_m - 0.26) < 0.004 and abs(o.width_m - 0.18) < 0.004
    assert abs(o.height_m - 0.12) < 0.0015
    d = (o.yaw_deg - yaw + 90.0) % 180.0 - 90.0
    assert abs(d) < 1.0


def test_replay_end_to_end_matches_ground_truth(tmp_path: Path) -> None:
    rec, cal_path, out = tmp_path / "e2e.mcap", tmp_path / "cal.json", tmp_path / "out.jsonl"
    scenario = str(Path(__file__).parent / "data" / "e2e.toml")
    assert (
        main(
            [
                "sim",
                "--scenario",
                scenario,
                "--seed",
                "4",
                "--out",
                str(rec),
                "--depth-encoding",
                "16UC1",
            ]
        )
        == 0
    )
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal_path)]) == 0
    assert main(["replay", str(rec), "--calibration", str(cal_path), "--results", str(out)]) == 0
    results = [json.loads(line) for line in out.read_text().splitlines()]
    from mcap.reader import make_reader

    with rec.open("rb") as fh:
        truth = json.loads(
            next(
                a for a in make_reader(fh).iter_attachments() if a.name == "ground_truth.json"
            ).data
        )
    from tofcell.hw.sim.score import score

    sc = score(results, truth, 20 / 15, 12.0)
    assert not sc.missed and not sc.phantoms
    boxes = [(r, t) for r, t in sc.matched if t["is_box"]]
    assert len(boxes) == 2
    for r, t in boxes:
        assert r["kind"] == "box" and not r["truncated"]
        for key, i in (("length_mm", 0), ("width_mm", 1), ("height_mm", 2)):
            assert abs(r[key] - 1000 * t["size_m"][i]) < 5.0, (key, r, t)
        assert abs(r["speed_mm_s"] - 250.0) < 5.0
    tool = [r for r, t in sc.matched if not t["is_box"]]
    assert len(tool) == 1 and tool[0]["kind"] == "object"
    again = tmp_path / "again.jsonl"
    assert main(["replay", str(rec), "--calibration", str(cal_path), "--results", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()  # deterministic


def test_measure_object_on_a_synthetic_box_top() -> None:
    """A 200 x 100 mm top face 50 mm high, sampled on a 2 mm grid turned by 30 deg."""
    from tofcell.app.vision.measure import measure_object

    step, cam_h, level = 0.002, 1.0, 0.05
    a, b = np.meshgrid(
        np.arange(-0.1, 0.1, step) + step / 2, np.arange(-0.05, 0.05, step) + step / 2
    )
    t = np.radians(30.0)
    x = 0.1 + a * np.cos(t) - b * np.sin(t)
    y = -0.02 + a * np.sin(t) + b * np.cos(t)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, level)], axis=1)
    coef = np.full(x.size, step * step / (cam_h - level) ** 2)  # each sample's footprint
    uv = np.stack([np.indices(a.shape)[1].ravel(), np.indices(a.shape)[0].ravel()], axis=1)
    c = 0.005
    ci = np.unique(np.floor(pts[:, :2] / c).astype(int), axis=0)
    m = measure_object(pts, coef, cam_h, (ci + 0.5) * c, np.full(len(ci), level), c, False, uv)
    assert m.is_box and not m.truncated
    assert abs(m.length_m - 0.2) < 0.001 and abs(m.width_m - 0.1) < 0.001
    assert abs(m.height_m - level) < 2e-5 and abs(abs(m.yaw_deg) - 30.0) < 0.5  # 0.02 mm bins
    assert abs(m.centre_m[0] - 0.1) < 0.001 and abs(m.centre_m[1] + 0.02) < 0.001
    with pytest.raises(ValueError, match="point_area_coef"):
        measure_object(pts, coef[:-1], cam_h, (ci + 0.5) * c, np.full(len(ci), level), c, False)
