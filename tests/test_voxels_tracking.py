"""Teizer's 3-D occupancy grid mode, and the tracker (association, fusion, exactly once)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.tracking import Tracker, TrackerConfig, footprint_of
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.measure import ObjectMeasurement
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import calibrate
from tofcell.hw.errors import ConfigError
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario
from tofcell.hw.sim.shapes import TOOL_SHAPES

DEFAULT = load_scenario("default")


def at_x(x_m: float) -> float:
    return -(x_m - DEFAULT.stream.spawn_x_m) / DEFAULT.belt.speed_m_s


def scene(*objects: ObjectSpec) -> Scenario:
    return dataclasses.replace(DEFAULT, stream=StreamConfig(objects=objects))


@pytest.fixture(scope="module")
def voxel_pipe() -> Pipeline:
    cal = calibrate(render_frames(load_scenario("empty"), 1, 20))
    return Pipeline(cal, PipelineConfig(mode="voxel3d"))


def test_voxel_mode_finds_nothing_on_the_empty_belt(voxel_pipe: Pipeline) -> None:
    for f in render_frames(load_scenario("empty"), 5, 3, start=10):
        assert voxel_pipe.process(f).objects == []


#: voxel mode's known limit: a tray's 3 mm walls on a base lower than the belt
#: threshold are four thin slabs, and 10 mm face-connected voxels do not join them
#: at every corner (the 2-D mode keeps it whole: tests/test_pipeline.py)
VOXEL_SPLITS = {("tray", "open_up")}


@pytest.mark.parametrize(
    ("kind", "pose"),
    [
        pytest.param(
            k,
            p,
            marks=[pytest.mark.xfail(strict=True, reason="thin walls on an unseen base")]
            if (k, p) in VOXEL_SPLITS
            else [],
        )
        for k, s in TOOL_SHAPES.items()
        for p in s.poses
    ],
)
def test_voxel_mode_keeps_each_tool_whole(voxel_pipe: Pipeline, kind: str, pose: str) -> None:
    f = render_frames(scene(ObjectSpec(kind, pose, yaw_deg=25.0, t_enter_s=at_x(0.0))), 2, 1)[0]
    assert len(voxel_pipe.process(f).objects) == 1


def test_voxel_centre_of_gravity_speed_and_direction(voxel_pipe: Pipeline) -> None:
    s = scene(ObjectSpec("box", size_m=(0.2, 0.2, 0.1), y_m=0.05, t_enter_s=at_x(-0.2)))
    frames = render_frames(s, 3, 30)
    (o,) = voxel_pipe.process(frames[0]).objects
    assert np.allclose(o.cog_m, (-0.2, 0.05, 0.05), atol=0.008)
    assert abs(o.volume_grid_m3 - 0.004) < 0.0008  # 10 mm voxels: up to a voxel per side
    tracker = Tracker()
    for f in frames:
        assert tracker.update(f.device_ns, voxel_pipe.process(f).objects) == []
    (r,) = tracker.flush()
    assert abs(r.speed_m_s - 0.25) < 0.01 and abs(r.heading_deg) < 2.0
    assert r.n_frames == 30


def test_unknown_mode_is_refused(voxel_pipe: Pipeline) -> None:
    with pytest.raises(ConfigError, match="pipeline mode 'lidar'"):
        Pipeline(voxel_pipe.cal, PipelineConfig(mode="lidar"))


def m(x: float, y: float, L: float = 0.3, truncated: bool = False) -> ObjectMeasurement:
    return ObjectMeasurement(
        L,
        0.2,
        0.1,
        0.0,
        (x, y),
        (x, y, 0.05),
        L * 0.02,
        L * 0.02,
        L * 0.2,
        1000,
        100,
        0.9,
        True,
        truncated,
        np.zeros((0, 2)),
    )


def test_tracker_finalises_each_object_exactly_once_with_fused_dimensions() -> None:
    tracker = Tracker(TrackerConfig(trigger_x_m=0.3))
    results = []
    dt_ns = 33_333_333
    for k in range(150):
        t = k * dt_ns
        x = -0.6 + 0.25 * t * 1e-9
        objs = [
            m(x, 0.1, L=0.30 + 0.002 * ((-1) ** k), truncated=x < -0.45),
            m(x - 0.5, -0.1, L=0.25),
        ]
        results += tracker.update(t, [o for o in objs if -0.7 < o.centre_m[0] < 0.7])
    results += tracker.flush()
    assert [r.track_id for r in results] == sorted({r.track_id for r in results})
    first = results[0]
    assert first.x_m >= 0.3 - 0.01  # finalised at the trigger line, once
    assert first.length_m == pytest.approx(0.30, abs=0.0021)
    assert first.speed_m_s == pytest.approx(0.25, abs=1e-6) and first.n_whole < first.n_frames
    assert len(results) == 2 and results[1].length_m == pytest.approx(0.25)


def test_tracker_drops_tracks_never_seen_whole() -> None:
    tracker = Tracker()
    out = []
    for k in range(10):
        out += tracker.update(k * 33_333_333, [m(-0.6, 0.0, truncated=True)])
    out += tracker.flush()
    assert out == [] and tracker.dropped == 1


def test_tracker_uses_configured_belt_speed_for_association() -> None:
    tracker = Tracker(TrackerConfig(speed_m_s=1.0, gate_m=0.02))
    for k in range(10):
        tracker.update(k * 100_000_000, [m(-0.5 + 0.1 * k, 0.0)])
    (r,) = tracker.flush()
    assert r.n_frames == 10 and r.speed_m_s == pytest.approx(1.0)


def halves(o: ObjectMeasurement) -> list[ObjectMeasurement]:
    """The two halves of ``o`` along its length, as a segmentation that cut it in two
    would measure them (footprints: the halves of its rectangle)."""
    c, s = np.cos(np.radians(o.yaw_deg)), np.sin(np.radians(o.yaw_deg))
    out = []
    for sign in (-1.0, 1.0):
        centre = (
            o.centre_m[0] + sign * c * o.length_m / 4,
            o.centre_m[1] + sign * s * o.length_m / 4,
        )
        half = dataclasses.replace(
            o, length_m=o.length_m / 2, centre_m=centre, hull_m=np.zeros((0, 2))
        )
        out.append(dataclasses.replace(half, hull_m=footprint_of(half)))
    return out


def test_a_box_split_into_pieces_for_a_few_frames_is_one_track_and_one_result() -> None:
    cal = calibrate(render_frames(load_scenario("empty"), 1, 20))
    pipe = Pipeline(cal)
    box = ObjectSpec("box", size_m=(0.3, 0.2, 0.1), yaw_deg=20.0, t_enter_s=at_x(-0.35))
    frames = render_frames(scene(box), 3, 50)
    seen = [pipe.process(f).objects for f in frames]
    assert all(len(o) == 1 and not o[0].truncated for o in seen)
    tracker = Tracker()
    out = []
    for k, (f, objs) in enumerate(zip(frames, seen, strict=True)):
        if 20 <= k < 25:  # the segmentation cuts the box in two for five frames
            objs = halves(objs[0])
        out += tracker.update(f.device_ns, objs)
    out += tracker.flush()
    (r,) = out
    assert tracker.split_frames == 5 and tracker.dropped == 0
    assert r.n_frames == 50 and r.n_whole == 45  # the pieces are not fused
    assert r.length_m == pytest.approx(0.3, abs=0.005)
    assert r.width_m == pytest.approx(0.2, abs=0.005)


def test_touching_tracks_merged_for_a_frame_stay_two_results() -> None:
    tracker = Tracker(TrackerConfig(speed_m_s=0.25))
    dt_ns = 33_333_333
    out = []
    for k in range(30):
        t = k * dt_ns
        x = -0.3 + 0.25 * t * 1e-9
        a, b = m(x, 0.1), m(x, -0.1)  # 0.2 m wide: they touch along y = 0
        if k == 15:  # one detection covering both
            merged = dataclasses.replace(a, width_m=0.4, centre_m=(x, 0.0), hull_m=np.zeros((0, 2)))
            out += tracker.update(t, [merged])
        else:
            out += tracker.update(t, [a, b])
    out += tracker.flush()
    assert len(out) == 2 and tracker.merged_frames == 2 and tracker.dropped == 0
    assert all(r.width_m == pytest.approx(0.2) for r in out)


def test_pieces_merged_for_longer_than_max_missed_become_one_track() -> None:
    tracker = Tracker(TrackerConfig(speed_m_s=0.25))
    dt_ns = 33_333_333
    out = []
    for k in range(40):
        t = k * dt_ns
        x = -0.3 + 0.25 * t * 1e-9
        # two strips of one object, each consistent, then the whole object
        strips = [m(x, 0.1), m(x, -0.1)]
        out += tracker.update(
            t, strips if k < 10 else [dataclasses.replace(m(x, 0.0), width_m=0.4)]
        )
    out += tracker.flush()
    (r,) = out
    assert r.width_m == pytest.approx(0.4) and tracker.joined == 1


def test_slivers_along_a_passing_box_edge_give_no_result() -> None:
    """Flying and mixed pixels along a box's depth edge (random cell 9, 640x480): a
    thin low piece beside the box every few frames, of the same size each time but at
    another place along the edge. It agrees in size, not in its place across the belt:
    never confirmed, no result; the box gives its one result."""
    tracker = Tracker(TrackerConfig(speed_m_s=0.25))
    dt_ns = 33_333_333
    out = []
    sliver_y = {40: 0.173, 43: 0.170, 46: 0.137, 49: 0.160, 52: 0.128}
    for k in range(120):
        t = k * dt_ns
        x = -0.6 + 0.25 * t * 1e-9
        objs = [m(x, 0.0, L=0.3)]
        if k in sliver_y:
            sliver = dataclasses.replace(
                m(x + 0.2, sliver_y[k], L=0.062), width_m=0.013, height_m=0.021, is_box=False
            )
            objs.append(sliver)
        out += tracker.update(t, [o for o in objs if -0.7 < o.centre_m[0] < 0.7])
    out += tracker.flush()
    (r,) = out
    assert r.length_m == pytest.approx(0.3) and r.kind == "box"
    assert tracker.dropped == 1  # the sliver's track, counted


def test_a_small_object_keeping_its_place_across_the_belt_is_confirmed() -> None:
    tracker = Tracker(TrackerConfig(speed_m_s=0.25))
    dt_ns = 33_333_333
    out = []
    for k in range(60):
        t = k * dt_ns
        x = -0.4 + 0.25 * t * 1e-9
        small = dataclasses.replace(
            m(x, 0.15 + 0.002 * (-1) ** k, L=0.062), width_m=0.013, height_m=0.021
        )
        out += tracker.update(t, [small])
    out += tracker.flush()
    (r,) = out
    assert r.length_m == pytest.approx(0.062)
