"""Objects the height grid sees poorly: a plate a few mm high under a cell's noise of
several mm is found by its area (the mask's square mean); a top face whose pixels are
sparser than the cells stays whole (the majority over the cells that have points).
Each gives one result."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.vision.config import MaskConfig, PipelineConfig
from tofcell.app.vision.segment import object_mask
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.errors import ConfigError
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import duration_for, random_cell
from tofcell.hw.sim.scenario import RandomStream, Scenario
from tofcell.hw.sim.score import Score, score

#: development cell 4 at 320x240: 1.32 m up, 4 mm of noise at 1 m on a 35 % belt, a
#: dark belt (20 %): about 7.5 mm per cell (one pixel a cell), above a 5 mm plate
CELL = 4
CAL_FRAMES = 20


@pytest.fixture(scope="module")
def noisy_cell() -> tuple[Scenario, BeltCalibration]:
    s = random_cell(CELL, 320)
    empty = SimCell(dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=None)), 0)
    cal = calibrate([empty.frame(i) for i in range(CAL_FRAMES)])
    stream = RandomStream(count=2, kinds=("plate",), gap_m=(0.25, 0.3), shape_variation=0.15)
    s = dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=stream))
    return dataclasses.replace(s, duration_s=duration_for(s, 3)), cal


def run(s: Scenario, cal: BeltCalibration, config: PipelineConfig) -> Score:
    out = ListSink()
    cell = SimCell(s, 3)
    Runner(cal, pipeline_config=config, sinks=[out]).run(
        cell.frame(i) for i in range(CAL_FRAMES, s.n_frames)
    )
    results = [r.to_dict() for r in out.results]
    return score(results, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)


def test_thin_plates_in_a_noisy_cell_give_one_result_each(
    noisy_cell: tuple[Scenario, BeltCalibration],
) -> None:
    s, cal = noisy_cell
    truth = SimCell(s, 3).ground_truth()["objects"]
    assert [o["kind"] for o in truth] == ["plate", "plate"]
    assert max(o["size_m"][2] for o in truth) < 0.008  # thinner than a cell's noise here
    sc = run(s, cal, PipelineConfig())
    assert not sc.missed and not sc.phantoms
    assert len(sc.matched) == 2
    for r, _ in sc.matched:  # tracked through the view, not a fragment of a few frames
        assert r["n_frames"] > 30 and r["length_mm"] > 200


def test_without_the_square_mean_the_plates_are_below_the_noise(
    noisy_cell: tuple[Scenario, BeltCalibration],
) -> None:
    s, cal = noisy_cell
    off = PipelineConfig(mask=MaskConfig(smooth_cells=1))
    sc = run(s, cal, off)
    assert len(sc.missed) == 2 and not sc.matched


def test_the_square_is_centred_on_its_cell() -> None:
    with pytest.raises(ConfigError, match="odd"):
        MaskConfig(smooth_cells=4)


def test_a_top_face_seen_as_a_checkerboard_of_cells_stays_one_object() -> None:
    """Far out in a tilted view at 320x240 the pixels are sparser than the cells: a top
    face has points in every other cell. The cells without points are no votes against
    it; a gap of cells without points between two objects is still not bridged."""
    h = np.full((60, 60), np.nan)
    h[10:30, 10:30] = 0.1  # a 100 mm box top
    h[10:30, 33:50] = 0.1  # a second one, 3 cells away
    ii, jj = np.indices(h.shape)
    h[(ii + jj) % 2 == 1] = np.nan  # seen in a checkerboard
    h[40:55, :] = 0.0  # belt seen in full below
    mask = object_mask(h, MaskConfig())
    n, _ = cv2.connectedComponents(mask, connectivity=8)
    assert n - 1 == 2
    assert mask[11:29, 11:29].all() and mask[11:29, 34:49].all()
    assert not mask[:, 31].any() and not mask[40:, :].any()
    # the old rule (5 of 9, an empty cell a vote against) lost the face
    votes = cv2.boxFilter(
        (np.nan_to_num(h) > 0.005).astype(np.uint8),
        cv2.CV_16U,
        (3, 3),
        normalize=False,
        borderType=cv2.BORDER_CONSTANT,
    )
    assert (votes[11:29, 11:29] >= 5).mean() < 0.6


def test_long_objects_at_the_far_end_of_a_tilted_low_resolution_view_give_one_result() -> None:
    """Development cell 28 at 320x240: 0.83 m up, tilted 12 / 11 deg, barrel distortion
    (k1 -0.24): downstream, the tops of long objects were seen as a checkerboard of
    cells, fell apart and gave pieces behind them (3 extra results of 4 objects)."""
    s = random_cell(28, 320)
    empty = SimCell(dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=None)), 0)
    cal = calibrate([empty.frame(i) for i in range(CAL_FRAMES)])
    stream = RandomStream(
        count=2, kinds=("extrusion", "formwork_panel"), gap_m=(0.2, 0.3), shape_variation=0.15
    )
    s = dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=stream))
    s = dataclasses.replace(s, duration_s=duration_for(s, 4))
    out = ListSink()
    cell = SimCell(s, 4)
    Runner(cal, sinks=[out]).run(cell.frame(i) for i in range(CAL_FRAMES, s.n_frames))
    results = [r.to_dict() for r in out.results]
    sc = score(results, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)
    assert not sc.missed and not sc.phantoms
    assert len(sc.matched) == 2
