"""The vision stages on their own, over their records, without the Pipeline."""

from __future__ import annotations

import dataclasses
import inspect

import cv2
import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.vision import config as vision_config
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.grid import GridWorkspace, project, reflectance_grid
from tofcell.app.vision.objects import measure_objects
from tofcell.app.vision.pipeline import Pipeline
from tofcell.app.vision.scene import Scene, build_scene
from tofcell.app.vision.segment import (
    join_touching_in_image,
    object_mask,
    segment,
    touch_counts,
)
from tofcell.app.vision.split import split_on_steps
from tofcell.calib.calibration import BeltCalibration, CalibrationParams, DriftParams, calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario

DEFAULT = load_scenario("default")
CONFIG = PipelineConfig()


def at_x(x_m: float) -> float:
    return -(x_m - DEFAULT.stream.spawn_x_m) / DEFAULT.belt.speed_m_s


def scene_of(*objects: ObjectSpec) -> Scenario:
    return dataclasses.replace(DEFAULT, stream=StreamConfig(objects=objects))


@pytest.fixture(scope="module")
def cal() -> BeltCalibration:
    return calibrate(render_frames(load_scenario("empty"), 1, 20))


@pytest.fixture(scope="module")
def scene(cal: BeltCalibration) -> Scene:
    return build_scene(cal, CONFIG)


@pytest.fixture(scope="module")
def wall_on_base() -> Frame:
    """A bowl upright: its rim and its floor, cut apart on the grid by the rim's
    occlusion shadow, touch in the image."""
    s = scene_of(ObjectSpec("bowl", "upright", yaw_deg=25.0, y_m=0.02, t_enter_s=at_x(0.0)))
    return render_frames(s, 3, 1)[0]


@pytest.fixture(scope="module")
def two_boxes() -> Frame:
    """Two boxes of one height side by side, of different reflectivity."""
    s = scene_of(
        ObjectSpec(
            "box",
            size_m=(0.30, 0.15, 0.12),
            yaw_deg=10,
            y_m=0.075,
            reflectivity=0.3,
            t_enter_s=at_x(0.0),
        ),
        ObjectSpec(
            "box",
            size_m=(0.25, 0.12, 0.121),
            yaw_deg=10,
            y_m=-0.06,
            reflectivity=0.6,
            t_enter_s=at_x(0.0),
        ),
    )
    return render_frames(s, 3, 1)[0]


def test_scene_is_read_only(scene: Scene) -> None:
    for name in ("ray_flat", "static_cell", "d_lo", "d_hi", "belt_cells", "in_view"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(scene, name)[0] = 0


def test_foreground_of_a_fresh_projection_outlives_the_next_frame(
    scene: Scene, wall_on_base: Frame, two_boxes: Frame
) -> None:
    """Without a workspace, each call's records are its own; with one, the same values."""
    grid_a, fg_a = project(wall_on_base, scene)
    kept = fg_a.points.copy(), fg_a.cell_of_pixel.copy(), grid_a.height_m.copy()
    project(two_boxes, scene)
    assert np.array_equal(fg_a.points, kept[0]) and np.array_equal(fg_a.cell_of_pixel, kept[1])
    ws = GridWorkspace(scene)
    project(two_boxes, scene, ws)  # whatever the workspace held before
    grid_w, fg_w = project(wall_on_base, scene, ws)
    assert np.array_equal(grid_w.height_m, kept[2], equal_nan=True)
    assert np.array_equal(grid_w.count, grid_a.count)
    assert np.array_equal(fg_w.pixel, fg_a.pixel) and np.array_equal(fg_w.points, kept[0])
    assert fg_a.points.shape[0] > 1000


def test_touch_counts_of_the_parts_of_a_bowl_from_its_foreground(
    scene: Scene, wall_on_base: Frame
) -> None:
    grid, fg = project(wall_on_base, scene)
    mask = object_mask(grid.height_m, CONFIG.mask)
    n, parts = cv2.connectedComponents(mask, connectivity=8)
    parts = parts.astype(np.int32)
    lc = CONFIG.label
    assert n - 1 >= 2  # apart on the grid
    counts = touch_counts(parts, n - 1, fg, scene, lc.join_step_m)
    assert counts.shape == (n, n) and not np.tril(counts).any()  # pairs a < b only
    assert counts.sum() > 0  # parts of the grid that touch in the image
    joined, m = join_touching_in_image(parts, n - 1, counts, 1)
    assert m < n - 1 and set(np.unique(joined)) == set(range(m + 1))
    assert segment(grid, fg, scene, CONFIG.mask, lc)[1] == 1
    # a step below any depth difference joins nothing
    assert not touch_counts(parts, n - 1, fg, scene, 1e-9).any()


def test_reflectance_grid_from_the_foreground_record(scene: Scene, two_boxes: Frame) -> None:
    grid, fg = project(two_boxes, scene)
    r = reflectance_grid(fg)
    assert r is not None and r.shape == grid.height_m.shape
    has = fg.n_reflectance > 0
    assert np.array_equal(np.isfinite(r), has)
    # every foreground point counts in its cell: the cells with points above the belt
    assert has.sum() > 0 and np.all(grid.count[has] > 0)
    # the two boxes' reflectivities differ by 2x: so do the cells of their tops
    top = has & (np.nan_to_num(grid.height_m) > 0.1)
    lo, hi = np.percentile(r[top], [10, 90])
    assert hi > 1.6 * lo
    no_amp = dataclasses.replace(two_boxes, amplitude=None)
    assert reflectance_grid(project(no_amp, scene)[1]) is None


def test_stages_composed_by_hand_equal_the_pipeline(
    cal: BeltCalibration, scene: Scene, two_boxes: Frame
) -> None:
    grid, fg = project(two_boxes, scene)
    labels, n = segment(grid, fg, scene, CONFIG.mask, CONFIG.label)
    assert n == 1  # the boxes touch: one component ...
    labels, n = split_on_steps(
        labels, n, grid.height_m, CONFIG.cell_m, CONFIG.split, CONFIG.seam, reflectance_grid(fg)
    )
    assert n == 2  # ... cut at the seam
    found = measure_objects(grid, labels, n, fg, scene, CONFIG)
    assert found.measure_errors == 0
    piped = Pipeline(cal).process(two_boxes).objects
    assert [o.to_dict() for o in found.objects] == [o.to_dict() for o in piped]
    # without reflectance there is no seam to cut at
    assert (
        split_on_steps(
            labels * 0 + (labels > 0),
            1,
            grid.height_m,
            CONFIG.cell_m,
            CONFIG.split,
            CONFIG.seam,
            None,
        )[1]
        == 1
    )


def _config_classes() -> list[type]:
    classes = [c for _, c in inspect.getmembers(vision_config, inspect.isclass)]
    own = [c for c in classes if c.__module__ == vision_config.__name__]
    return [c for c in own if dataclasses.is_dataclass(c)] + [CalibrationParams, DriftParams]


@pytest.mark.parametrize("cls", _config_classes(), ids=lambda c: c.__name__)
def test_every_config_field_is_documented_frozen_and_defaulted(cls: type) -> None:
    """The configuration docs are generated from the ``#:`` comments above the fields."""
    assert cls.__dataclass_params__.frozen  # type: ignore[attr-defined]
    lines = inspect.getsource(cls).splitlines()
    for f in dataclasses.fields(cls):
        assert f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        (k,) = [i for i, line in enumerate(lines) if line.strip().startswith(f"{f.name}:")]
        assert lines[k - 1].strip().startswith("#:"), f"{cls.__name__}.{f.name} has no #: comment"
