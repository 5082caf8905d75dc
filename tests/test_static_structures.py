"""Static structures beside the belt (side guides, their edges, the floor) never
become objects, also while objects pass right beside them."""

from __future__ import annotations

import dataclasses

import pytest

from tests.conftest import render_frames
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario, scaled
from tofcell.hw.sim.score import score


def guarded_cell(tilt_across_deg: float) -> Scenario:
    """The default cell at 320x240 with 120 mm guides standing 10 mm off the belt's
    edges, the camera tilted across the belt (one guide's inner face in view)."""
    s = scaled(load_scenario("default"), 2)
    belt = dataclasses.replace(
        s.belt, rail_height_m=0.12, rail_width_m=0.04, rail_gap_m=0.01, rail_reflectivity=0.9
    )
    cam = dataclasses.replace(s.camera, tilt_deg=(tilt_across_deg, 3.0, 1.0))
    axis = cam.world_from_camera()[:3, 2]  # aimed at the belt's centre, 1 m up
    cam = dataclasses.replace(cam, position_m=tuple(float(v) for v in -axis / -axis[2]))
    return dataclasses.replace(s, belt=belt, camera=cam)


@pytest.mark.parametrize("tilt_across_deg", [-12.0, 12.0])
def test_guides_with_objects_passing_beside_them_give_no_object(tilt_across_deg: float) -> None:
    s = guarded_cell(tilt_across_deg)
    v, hw = s.belt.speed_m_s, s.belt.width_m / 2
    t0 = s.stream.empty_s
    # boxes and tools as close to each guide as they lie on the belt: 15 mm off the edge
    objects = (
        ObjectSpec("box", size_m=(0.25, 0.12, 0.15), y_m=hw - 0.075, t_enter_s=t0),
        ObjectSpec("box", size_m=(0.20, 0.10, 0.05), y_m=-(hw - 0.065), t_enter_s=t0 + 1.6),
        ObjectSpec("u_channel", "open_up", yaw_deg=0.0, y_m=hw - 0.065, t_enter_s=t0 + 3.2),
        ObjectSpec("plate", "flat", yaw_deg=90.0, y_m=-(hw - 0.115), t_enter_s=t0 + 4.8),
    )
    travel_s = (s.stream.exit_x_m - s.stream.spawn_x_m) / v
    s = dataclasses.replace(
        s,
        duration_s=t0 + 4.8 + travel_s,
        stream=dataclasses.replace(s.stream, objects=objects, random=None),
    )
    cal = calibrate(render_frames(s, 1, 20))
    out = ListSink()
    cell = SimCell(s, 1)
    stats = Runner(cal, sinks=[out]).run(cell.frame(i) for i in range(20, s.n_frames))
    results = [r.to_dict() for r in out.results]
    sc = score(results, cell.ground_truth(), 20 / s.fps, s.duration_s)
    assert not sc.phantoms, [(r["x_mm"], r["y_mm"], r["kind"]) for r in sc.phantoms]
    assert not sc.missed
    assert len(sc.matched) == len(objects)
    assert stats.results == len(objects)


def test_the_empty_guarded_belt_gives_nothing() -> None:
    s = guarded_cell(15.0)
    s = dataclasses.replace(s, duration_s=8.0, stream=StreamConfig(empty_s=8.0))
    cal = calibrate(render_frames(s, 1, 20))
    out = ListSink()
    Runner(cal, sinks=[out]).run(SimCell(s, 2).frame(i) for i in range(s.n_frames))
    assert out.results == []
