"""Objects the height grid sees poorly: a plate a few mm high under a cell's noise of
several mm is found by its area (the mask's square mean); a top face whose pixels are
sparser than the cells stays whole (the majority over the cells that have points).
Each gives one result."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.vision.config import MaskConfig, PipelineConfig
from tofcell.app.vision.scene import EmptyScene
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


def test_thin_plates_at_640x480_in_a_noisy_cell_give_one_result_each() -> None:
    """Development cell 100 at 640x480 (issue 21: held-out cells 1004 and 1014 refused
    to teach plates at 640x480, none was tracked): cells hold 3-6 pixels, so the
    square's mean ran almost nowhere and a 5-7 mm plate under 7-9 mm of noise per cell
    was not found (0 of 6 before the guarded square)."""
    s = random_cell(100, 640)
    empty = SimCell(dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=None)), 0)
    cal = calibrate([empty.frame(i) for i in range(CAL_FRAMES)])
    stream = RandomStream(count=2, kinds=("plate",), gap_m=(0.25, 0.3), shape_variation=0.15)
    s = dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=stream))
    s = dataclasses.replace(s, duration_s=duration_for(s, 3))
    truth = SimCell(s, 3).ground_truth()["objects"]
    assert [o["kind"] for o in truth] == ["plate", "plate"]
    assert max(o["size_m"][2] for o in truth) < 0.008
    sc = run(s, cal, PipelineConfig())
    assert not sc.missed and not sc.phantoms
    assert len(sc.matched) == 2
    for r, _ in sc.matched:
        assert r["n_frames"] > 30 and r["length_mm"] > 200


def _noisy_belt(shape: tuple[int, int], sigma_m: float, seed: int) -> NDArray[np.float64]:
    return np.random.default_rng(seed).normal(0.0, sigma_m, shape)


#: a dense grid (640x480: 4 pixels a cell) with 6 mm of noise per cell's mean
DENSE_PX = 4
SIGMA_M = 0.006


def _guarded(
    h: NDArray[np.float64],
    empty_height_m: NDArray[np.float64] | None = None,
    count: NDArray[np.int32] | None = None,
) -> NDArray[np.uint8]:
    """The mask with the guarded square: every cell of 4 pixels, all fit for it."""
    noise = np.full(h.shape, SIGMA_M)
    px = np.full(h.size, DENSE_PX, dtype=np.int32)
    empty = EmptyScene(
        np.zeros(h.shape) if empty_height_m is None else empty_height_m,
        np.full(h.shape, float(DENSE_PX)),
        np.ones(h.shape, dtype=bool),
    )
    seen = px.reshape(h.shape) if count is None else count
    return object_mask(h, MaskConfig(), noise, px, seen, empty)


def _plain(h: NDArray[np.float64]) -> NDArray[np.uint8]:
    """The square over every cell (what the cells of one or two pixels take)."""
    noise = np.full(h.shape, SIGMA_M)
    return object_mask(h, MaskConfig(smooth_max_pixels=DENSE_PX), noise, np.full(h.size, DENSE_PX))


def test_the_guarded_square_finds_a_plate_under_the_noise_of_a_dense_grid() -> None:
    h = _noisy_belt((80, 80), SIGMA_M, 1)
    h[20:60, 25:55] += 0.005  # a 5 mm plate, 200 x 150 mm
    per_cell = object_mask(h, MaskConfig(smooth_cells=1), np.full(h.shape, SIGMA_M))
    assert per_cell[20:60, 25:55].mean() < 0.1
    mask = _guarded(h)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    assert n - 1 == 1  # one object, the plate's extent
    x, y, w, hh, _ = stats[1]
    assert abs(y - 20) <= 2 and abs(y + hh - 60) <= 2 and abs(x - 25) <= 2 and abs(x + w - 55) <= 2


def test_a_belt_edge_above_the_surface_model_is_not_an_object() -> None:
    """Development cell 16 at 640x480: the belt's outer 2-3 cm stand 8 mm above the
    surface model on the empty belt (the calibration's static scene says so, see
    ``Scene.empty``); the square's mean found the strip as an object."""
    h = _noisy_belt((120, 80), SIGMA_M, 2)
    empty = np.zeros(h.shape)
    empty[:, 74:] = 0.008
    h += empty
    assert _plain(h)[:, 74:].mean() > 0.5
    per_cell = object_mask(h, MaskConfig(smooth_cells=1), np.full(h.shape, SIGMA_M))
    np.testing.assert_array_equal(_guarded(h, empty_height_m=empty), per_cell)


def test_the_square_beside_a_tall_box_grows_nothing() -> None:
    """A 200 mm box with a one-cell shadow beside it and its mixed pixels beyond: the
    plain square's mean over the belt there takes the box's cells and grows a strip
    beyond what the per-cell test finds; the guarded one leaves out the cells the
    per-cell test found and their neighbours, and the cells seen by fewer pixels than
    the empty belt gave them (the shadow, the mixed pixels): the strip is not grown."""
    h = _noisy_belt((80, 80), SIGMA_M, 3)
    h[20:50, 20:40] = 0.2
    h[20:50, 40] = np.nan  # the box's shadow: no points
    count = np.full(h.shape, DENSE_PX, dtype=np.int32)
    count[20:50, 40] = 0
    count[20:50, 41] = 1  # the box's mixed pixels fall here, at any height below its top
    h[20:50, 41] = np.random.default_rng(4).uniform(0.005, 0.05, 30)
    box = np.zeros(h.shape, dtype=bool)
    box[20:50, 20:40] = True
    per_cell = object_mask(h, MaskConfig(smooth_cells=1), np.full(h.shape, SIGMA_M))
    grown = _plain(h).astype(bool) & ~per_cell.astype(bool)
    assert grown[:, 41:].sum() > 20
    guarded = _guarded(h, count=count)
    assert (guarded.astype(bool) & ~per_cell.astype(bool))[:, 41:].sum() <= 2  # of 58
    np.testing.assert_array_equal(guarded[box], per_cell[box])  # the box as it was
