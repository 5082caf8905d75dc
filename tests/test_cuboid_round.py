"""The cuboid test knows round from square (issue 21): an upright drum, a dome or a
curved top is never a box; a box with rounded edges still is; a tool the model names
is never reported as kind box."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.config import CellConfig
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.vision.measure import ObjectMeasurement, hull_fill, measure_object
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import random_cell
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, load_scenario
from tofcell.models.store import load_model, model_dir_of

CAL_FRAMES = 20
DEFAULT = load_scenario("default")

#: (kind, pose) of shapes that must never be a box; the development cells they are
#: seen in (0: the default cell at 640x480; else random cell N at 320x240)
ROUND = [("drum", "upright"), ("bowl", "upside_down"), ("helmet", "upright"), ("pipe", "lying")]
CELLS = [0, 2, 5, 7]


def _scene(s: Scenario, spec: ObjectSpec) -> Scenario:
    st = dataclasses.replace(s.stream, objects=(spec,), random=None)
    return dataclasses.replace(s, stream=st)


def _empty_calibration(s0: Scenario) -> BeltCalibration:
    """The cell's calibration from CAL_FRAMES frames of its empty belt."""
    empty = dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=None))
    return calibrate(render_frames(empty, 0, CAL_FRAMES), params=CellConfig().calibration.fit)


def _views(cell: int, kind: str, pose: str, yaw_deg: float) -> list[ObjectMeasurement]:
    """The measurements of one object as its centre passes belt x = -0.1, 0, 0.1 m
    (the nearest frames), in a development cell calibrated on its empty belt."""
    s0 = DEFAULT if cell == 0 else random_cell(cell, 320)
    cal = _empty_calibration(s0)
    spec = ObjectSpec(kind, pose, yaw_deg=yaw_deg, y_m=0.01, t_enter_s=0.0)
    s = _scene(s0, spec)
    s = dataclasses.replace(s, duration_s=(0.5 - s.stream.spawn_x_m) / s.belt.speed_m_s + 1.0)
    sim = SimCell(s, 1)
    ox = sim.plane_truth()["belt_origin_x_world_m"]
    pipe = Pipeline(cal)
    out = []
    for want in (-0.1, 0.0, 0.1):
        xs = [
            (abs(t["x_m"] - ox - want), i)
            for i in range(s.n_frames)
            for t in sim.truth(i)
            if t["id"] == 0
        ]
        d, i = min(xs)
        assert d < 0.02, f"{kind} never passes belt x {want}"
        objs = pipe.process(sim.frame(i)).objects
        assert objs, f"{kind}/{pose} not found in cell {cell}"
        out.append(max(objs, key=lambda m: m.n_points))
    return out


@pytest.mark.parametrize("cell", CELLS)
@pytest.mark.parametrize(("kind", "pose"), ROUND)
def test_round_shapes_are_never_boxes(cell: int, kind: str, pose: str) -> None:
    """Before: the upright drum (a flat round top filling its footprint) was a box in
    every view in every cell, as the foreign drum was: the top's fill of its rectangle
    was computed on a rectangle whose sides the top's own area set (1 by construction)."""
    for m in _views(cell, kind, pose, 25.0):
        assert not m.is_box, f"{kind}/{pose} in cell {cell}: a box ({m.length_m:.3f} m)"


@pytest.mark.parametrize("cell", CELLS)
def test_a_box_with_rounded_edges_is_a_box(cell: int) -> None:
    """A carton 300 x 200 x 120 mm with its vertical edges rounded (15 mm) is a box:
    its top fills its rectangle but for the corners (1 - (4 - pi) r^2 / (L W) = 0.997).
    A track's kind is the majority of its views: in cell 2 the view at x = -0.1 m sees
    only part of the top (271 x 181 mm, filling 0.81 of its rectangle), the others are
    boxes."""
    views = _views(cell, "rounded_box", "flat", 25.0)
    boxes = [m for m in views if m.is_box]
    assert len(boxes) * 2 > len(views)
    for m in boxes:
        assert abs(m.height_m - 0.12) < 0.004
        assert abs(m.length_m - 0.30) < 0.008 and abs(m.width_m - 0.20) < 0.008


def test_a_tool_the_model_names_is_never_kind_box() -> None:
    """A U-channel lying open side down is a block to the camera (the cuboid test
    calls its views boxes); the shipped model names it u_channel. Before: the result
    read "box 399 x 100 x 60 ... u_channel". Now a result with a taught class is of
    kind object, and a result of kind box has class box."""
    cal = calibrate(render_frames(load_scenario("empty"), 1, CAL_FRAMES))
    spec = ObjectSpec("u_channel", "open_down", yaw_deg=10.0, y_m=0.02, t_enter_s=0.0)
    s = dataclasses.replace(_scene(DEFAULT, spec), duration_s=10.0)
    sim = SimCell(s, 2)
    frames = [sim.frame(i) for i in range(s.n_frames)]
    model = load_model(model_dir_of("default"))
    got = {}
    for name, stage in (
        ("model", ClassifyStage(TrackClassifier(model, 8))),
        ("none", ClassifyStage(None)),
    ):
        out = ListSink()
        Runner(cal, classify=stage, sinks=[out]).run(iter(frames))
        (r,) = out.results
        got[name] = r.to_dict()
    d = got["model"]
    assert d["class_name"] == "u_channel"
    assert d["kind"] == "object"
    assert abs(d["length_mm"] - 400) < 10 and abs(d["height_mm"] - 60) < 5
    # without a model the same track is a box: the cuboid test cannot see the U from
    # above, the class decides the kind
    assert got["none"]["kind"] == "box"
    assert got["none"]["length_mm"] == d["length_mm"]


@pytest.mark.parametrize("noise_mm", [1.0, 4.0, 9.0])
def test_a_flat_round_top_is_not_a_box_a_flat_rectangle_is(noise_mm: float) -> None:
    """A flat top 100 mm above the belt on a 2 mm pixel grid, a disc 240 mm across or
    a 300 x 200 mm rectangle, with Gaussian noise: the disc fills pi / 4 of its
    rectangle (:func:`hull_fill`), the rectangle 1. Before: both were boxes."""
    rng = np.random.default_rng(int(noise_mm))
    step, cam_h, level = 0.002, 1.0, 0.1
    a, b = np.meshgrid(np.arange(-0.15, 0.15, step) + step / 2, np.arange(-0.12, 0.12, step))
    for name, inside in (
        ("disc", a**2 + b**2 <= 0.12**2),
        ("rectangle", (np.abs(a) < 0.15) & (np.abs(b) < 0.1)),
    ):
        x, y = a[inside], b[inside]
        h = level + noise_mm * 1e-3 * rng.standard_normal(x.shape)
        pts = np.stack([x, y, h], axis=1)
        coef = np.full(x.size, step * step / (cam_h - level) ** 2)
        iu, iv = np.indices(a.shape)[1][inside], np.indices(a.shape)[0][inside]
        c = 0.005
        ci = np.unique(np.floor(pts[:, :2] / c).astype(int), axis=0)
        m = measure_object(
            pts,
            coef,
            cam_h,
            (ci + 0.5) * c,
            np.full(len(ci), level),
            c,
            False,
            np.stack([iu, iv], axis=1),
        )
        fill = hull_fill(np.stack([x, y], axis=1))
        if name == "disc":
            assert abs(fill - math.pi / 4) < 0.02
            assert not m.is_box
        else:
            assert fill > 0.99
            assert m.is_box


@pytest.mark.parametrize("noise_mm", [1.0, 3.0, 5.0, 8.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_lying_pipe_is_not_a_box_at_any_noise(noise_mm: float, seed: int) -> None:
    """A pipe 82 mm across lying on the belt, seen from straight above on a 4 mm pixel
    grid with Gaussian noise: at 5-8 mm of noise its top is flat within its band and
    fills its rectangle, and it was a box (seeds 1 and 2 at 5 mm, all at 8 mm); its
    heights fall from the crest to both edges by the band (:func:`convex_drop`)."""
    rng = np.random.default_rng(seed)
    r, step, cam_h = 0.041, 0.004, 1.0
    a, b = np.meshgrid(np.arange(-0.15, 0.15, step) + step / 2, np.arange(-r, r, step) + step / 2)
    h = r + np.sqrt(np.maximum(r * r - b * b, 0.0)) + noise_mm * 1e-3 * rng.standard_normal(a.shape)
    pts = np.stack([a.ravel(), b.ravel(), h.ravel()], axis=1)
    coef = np.full(a.size, step * step / (cam_h - 2 * r) ** 2)
    uv = np.stack([np.indices(a.shape)[1].ravel(), np.indices(a.shape)[0].ravel()], axis=1)
    c = 0.005
    ci, inv = np.unique(np.floor(pts[:, :2] / c).astype(int), axis=0, return_inverse=True)
    cell_h = np.bincount(inv.ravel(), weights=pts[:, 2]) / np.bincount(inv.ravel())
    m = measure_object(pts, coef, cam_h, (ci + 0.5) * c, cell_h, c, False, uv)
    assert not m.is_box


def test_lying_pipes_in_a_noisy_tilted_cell_are_never_boxes() -> None:
    """Development cell 100 at 320x240 (camera 1.58 m up, tilted -19 / -12 deg, about
    10 mm of noise on a pipe's top, whose band then reaches some 30 mm below it):
    lying pipes of their family, turned and off the belt's middle, are never of kind
    box. A change that took the curved-top fall to the nearer end of the top made
    most of their views flat: the far flank, seen obliquely, falls only to its limb
    (15 mm of a 45 mm radius), under the threshold of two pixel sigmas."""
    s0 = random_cell(100, 320)
    cal = _empty_calibration(s0)
    specs = tuple(
        ObjectSpec("pipe", "lying", yaw_deg=yaw, y_m=y, t_enter_s=0.5 + 2.5 * k, variant=k)
        for k, (yaw, y) in enumerate(((0.0, 0.12), (35.0, -0.12), (70.0, 0.0), (90.0, 0.12)))
    )
    s = dataclasses.replace(
        s0,
        stream=dataclasses.replace(s0.stream, random=None, objects=specs),
        duration_s=0.5 + 2.5 * len(specs) + (0.5 - s0.stream.spawn_x_m) / s0.belt.speed_m_s,
    )
    out = ListSink()
    sim = SimCell(s, 2)
    Runner(cal, classify=ClassifyStage(None), sinks=[out]).run(
        sim.frame(i) for i in range(CAL_FRAMES, s.n_frames)
    )
    kinds = [r.to_dict()["kind"] for r in out.results]
    assert len(kinds) == len(specs), kinds
    assert "box" not in kinds, kinds


def test_dark_narrow_boxes_under_a_tilted_camera_are_boxes_in_their_views() -> None:
    """Development cell 30 at 640x480 (the box of held-out cells 1014 and 1016 that came
    out of kind object, issue 21): a dark box 225 x 98 x 175 mm turned 78 deg and one
    220 x 100 x 200 mm turned 60 deg, each alone on the belt, every 3rd frame of its
    transit: at least 90 % of the whole views are boxes. Before (30cf691), 15 of the
    first box's 23 views here, the others curved: the top rows of the side face the
    camera sees lie within a dark top's band, and taken back along their rays to the
    top plane they spread beyond its edge as a ramp (the curved-top fall is now taken
    on the points as measured, where they stand at the edge)."""
    s0 = random_cell(30, 640)
    cal = _empty_calibration(s0)
    for size, y, yaw, refl in (
        ((0.225, 0.098, 0.175), -0.077, 78.0, 0.085),
        ((0.22, 0.10, 0.20), 0.1, 60.0, 0.1),
    ):
        spec = ObjectSpec("box", size_m=size, y_m=y, yaw_deg=yaw, t_enter_s=0.5, reflectivity=refl)
        s = dataclasses.replace(_scene(s0, spec), duration_s=6.0)
        sim = SimCell(s, 1)
        pipe = Pipeline(cal)
        views = [
            m
            for i in range(CAL_FRAMES, s.n_frames, 3)
            for m in pipe.process(sim.frame(i)).objects
            if not m.truncated
        ]
        assert len(views) >= 15, f"box {size}: {len(views)} whole views"
        boxes = [m for m in views if m.is_box]
        assert len(boxes) >= 0.9 * len(views), f"box {size}: {len(boxes)} of {len(views)}"
        for m in boxes:
            assert abs(m.height_m - size[2]) < 0.006
