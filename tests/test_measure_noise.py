"""The cuboid test in noisy and tilted cells: a flat top is judged against the noise
its own pixels have, and the side faces a tilted camera sees count as the box's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tofcell.app.config import CellConfig
from tofcell.app.vision.measure import ObjectMeasurement, measure_object
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import duration_for, random_cell
from tofcell.hw.sim.scenario import RandomStream

CAL_FRAMES = 20


def _top(
    noise_m: float, dome_m: float, rng: np.random.Generator
) -> tuple[ObjectMeasurement, float]:
    """A 300 x 200 mm object 100 mm high, sampled on a 2 mm pixel grid: a flat top, or
    a dome rising ``dome_m`` above its rim, with Gaussian noise of ``noise_m``."""
    step, cam_h, level = 0.002, 1.0, 0.1
    a, b = np.meshgrid(np.arange(-0.15, 0.15, step) + step / 2, np.arange(-0.1, 0.1, step))
    dome = dome_m * (1.0 - (a / 0.15) ** 2) * (1.0 - (b / 0.1) ** 2)
    h = level + dome + noise_m * rng.standard_normal(a.shape)
    pts = np.stack([a.ravel(), b.ravel(), h.ravel()], axis=1)
    coef = np.full(a.size, step * step / (cam_h - level) ** 2)
    uv = np.stack([np.indices(a.shape)[1].ravel(), np.indices(a.shape)[0].ravel()], axis=1)
    c = 0.005
    ci = np.unique(np.floor(pts[:, :2] / c).astype(int), axis=0)
    cell_h = np.full(len(ci), level)
    return measure_object(pts, coef, cam_h, (ci + 0.5) * c, cell_h, c, False, uv), level


@pytest.mark.parametrize("noise_mm", [1.0, 4.0, 9.0])
def test_a_flat_top_is_a_box_at_any_noise_a_dome_is_not(noise_mm: float) -> None:
    """A flat top noisier than ``max_top_sigma_m`` (6 mm) is still a box (its spread is
    its pixels' noise); a dome rising 40 mm is not, at the same noise."""
    rng = np.random.default_rng(int(noise_mm))
    flat, level = _top(noise_mm * 1e-3, 0.0, rng)
    assert flat.is_box
    assert abs(flat.height_m - level) < 1e-3
    dome, _ = _top(noise_mm * 1e-3, 0.04, rng)
    assert not dome.is_box


def _cell_box_views(cell_id: int, width: int, seed: int, box_id: int, xs_m: list[float]):
    """Measurements of box ``box_id`` of dev cell ``cell_id``'s box stream (8 boxes of
    the robustness benchmark's stream, object seed ``seed``) in the frames where its
    centre is nearest each belt x of ``xs_m``, and the box's truth."""
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    empty = SimCell(dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=None)))
    cal = calibrate([empty.frame(i) for i in range(CAL_FRAMES)], params=config.calibration.fit)
    r = RandomStream(
        count=8, kinds=("box",), gap_m=(0.15, 0.35), dark_share=0.15, shape_variation=0.15
    )
    s = dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=r))
    s = dataclasses.replace(s, duration_s=duration_for(s, seed))
    cell = SimCell(s, seed)
    ox = cell.plane_truth()["belt_origin_x_world_m"]
    pipe = Pipeline(cal, config.pipeline)
    truth = next(o for o in cell.ground_truth()["objects"] if o["id"] == box_id)
    out = []
    for want in xs_m:
        i = min(
            range(CAL_FRAMES, s.n_frames),
            key=lambda i: min(
                (abs(t["x_m"] - ox - want) for t in cell.truth(i) if t["id"] == box_id),
                default=1e9,
            ),
        )
        t = next(t for t in cell.truth(i) if t["id"] == box_id)
        objs = pipe.process(cell.frame(i)).objects
        out.append(
            min(
                objs,
                key=lambda m: np.hypot(m.centre_m[0] - (t["x_m"] - ox), m.centre_m[1] - t["y_m"]),
            )
        )
    return out, truth


def test_a_dark_noisy_box_in_a_noisy_dev_cell_is_measured_as_a_box() -> None:
    """Dev cell 4 at 640x480 (camera 1.32 m up, 4 mm noise at 1 m): its dark box
    (reflectivity 0.09, 361 x 255 x 134 mm) has about 9 mm of noise per pixel on its
    top, above ``max_top_sigma_m``; before, it was measured as a non-box (height +25 mm,
    a robust maximum). Now each view is a box with its height within 2 mm; the
    footprint within 6 mm (these views: within 1-4 mm; before, 6-9 mm short, as the
    noisiest pixels fell outside a top-face band from a spread measured within 10 mm)."""
    views, truth = _cell_box_views(4, 640, 1, 6, [-0.05, 0.05, 0.15])
    assert truth["reflectivity"] < 0.15
    L, W, H = truth["size_m"]
    for m in views:
        assert m.is_box
        assert abs(m.height_m - H) < 0.002
        assert abs(m.length_m - L) < 0.006 and abs(m.width_m - W) < 0.006


def test_a_box_seen_from_a_tilted_camera_with_its_sides_is_a_box() -> None:
    """Dev cell 2 at 640x480 (tilted 18 deg across and along): downstream, box 4's
    side faces take more than 40 % of its points, so it failed the old share of top
    points and was measured as a non-box (height +8 mm). Its side faces lie under its
    top's outline: a box, height within 2 mm."""
    views, truth = _cell_box_views(2, 640, 1, 4, [0.3, 0.55, 0.75])
    H = truth["size_m"][2]
    for m in views:
        assert m.is_box
        assert abs(m.height_m - H) < 0.002


@pytest.mark.parametrize("box_id", [4, 7])
def test_a_box_footprint_under_a_tilted_noisy_camera_is_unbiased(box_id: int) -> None:
    """Dev cell 16 at 640x480 (camera 1.56 m up, tilted 11 deg across and 9 along,
    6.2 mm noise at 1 m): the top face's points spread along their rays, and the rows
    of the side face the camera sees fall within the top face's noise band. Before,
    extents from the outermost quantiles and one area correction for both sides left
    box 4 (208 x 137 mm) 3-4 mm short and 5 mm wide and box 7 (208 x 180 mm) 4-6 mm
    long in these views; now each is within 2.5 mm (these views: within 1.2 mm)."""
    views, truth = _cell_box_views(16, 640, 1, box_id, [-0.1, 0.0, 0.1])
    L, W, H = truth["size_m"]
    for m in views:
        assert m.is_box and not m.truncated
        assert abs(m.length_m - L) < 0.0025 and abs(m.width_m - W) < 0.0025
        assert abs(m.height_m - H) < 0.003
