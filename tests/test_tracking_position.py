"""A result's position on objects whose visible part lags the belt (issue 9)."""

from __future__ import annotations

import dataclasses

from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.tracking import TrackerConfig
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import random_cell
from tofcell.hw.sim.scenario import ObjectSpec
from tofcell.hw.sim.score import score

CAL_FRAMES = 20


def test_upside_down_bowl_in_a_tilted_dev_cell_gives_one_result_on_the_object() -> None:
    # dev cell 1 at 320 px (camera tilted ~18 deg): the far side of an upside-down bowl
    # is hidden, so the centre of its visible part moves ~5 % slower than the belt;
    # moved on to t_last with that slope, the result was 71 mm behind the bowl (an
    # extra result and a missed object in benchmarks/robustness.py)
    s0 = random_cell(1, 320)
    bowl = ObjectSpec(
        kind="bowl",
        pose="upside_down",
        yaw_deg=67.6,
        y_m=-0.093,
        t_enter_s=1.0,
        reflectivity=0.41,
        variant=1746310708,
    )
    transit_s = (s0.stream.exit_x_m - s0.stream.spawn_x_m) / s0.belt.speed_m_s
    s = dataclasses.replace(
        s0,
        stream=dataclasses.replace(s0.stream, objects=(bowl,), random=None),
        duration_s=bowl.t_enter_s + transit_s + 0.5,
    )
    cell = SimCell(s, 0)
    cal = calibrate([cell.frame(i) for i in range(CAL_FRAMES)])
    out = ListSink()
    Runner(cal, tracker_config=TrackerConfig(speed_m_s=s.belt.speed_m_s), sinks=[out]).run(
        cell.frame(i) for i in range(CAL_FRAMES, s.n_frames)
    )
    results = [r.to_dict() for r in out.results]
    sc = score(results, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)
    assert len(results) == 1
    assert len(sc.matched) == 1 and not sc.phantoms and not sc.missed
