"""The simulated cell against its own stated model and exact geometry."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import quiet, render_frames
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import ConfigError, EndOfStream
from tofcell.hw.sim import _render
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import (
    BeltConfig,
    CameraConfig,
    ObjectSpec,
    Scenario,
    StreamConfig,
    TofConfig,
    list_scenarios,
    load_scenario,
)
from tofcell.hw.sim.shapes import TRAINED_TOOLS


def with_objects(s: Scenario, *objects: ObjectSpec) -> Scenario:
    return dataclasses.replace(s, stream=StreamConfig(objects=objects))


def at_x(x_m: float, s: Scenario) -> float:
    """t_enter_s that puts an object's reference point at x = x_m at time 0."""
    return -(x_m - s.stream.spawn_x_m) / s.belt.speed_m_s


def belt_heights(cell: SimCell, depth: np.ndarray) -> np.ndarray:
    """Height above the true belt plane (m) of every pixel, from the true pose."""
    rays = cell.intrinsics.normalized_rays()
    p = np.stack([depth * rays[..., 0], depth * rays[..., 1], depth], -1)
    T = cell.T_world_from_camera
    return p @ T[2, :3] + T[2, 3]


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    s = load_scenario("default")
    a = render_frames(s, 7, 2, start=150)
    b = render_frames(s, 7, 2, start=150)
    c = render_frames(s, 8, 2, start=150)
    for fa, fb, fc in zip(a, b, c, strict=True):
        assert fa.depth_m.tobytes() == fb.depth_m.tobytes()
        assert fa.amplitude is not None and fb.amplitude is not None
        assert fa.amplitude.tobytes() == fb.amplitude.tobytes()
        assert fa.depth_m.tobytes() != fc.depth_m.tobytes()


def _range_std_mm(s: Scenario, n: int = 60) -> float:
    frames = render_frames(s, 3, n)
    cell = SimCell(s, 3)
    norm = np.linalg.norm(
        np.concatenate(
            [cell.intrinsics.normalized_rays(), np.ones((*cell.intrinsics.shape, 1))], -1
        ),
        axis=-1,
    )
    H, W = cell.intrinsics.shape
    win = (slice(H // 2 - 20, H // 2 + 20), slice(W // 2 - 20, W // 2 + 20))
    r = np.stack([f.depth_m[win] * norm[win] for f in frames])
    return float(np.sqrt(r.var(axis=0, ddof=1).mean()) * 1000)


def test_noise_at_1m_on_reference_target_matches_configured_sigma() -> None:
    s = load_scenario("flat_target")
    assert s.camera.position_m[2] == 1.0 and s.belt.reflectivity == s.tof.reference_reflectivity
    measured = _range_std_mm(s)
    assert abs(measured - s.tof.sigma_1m_mm) <= 0.1 * s.tof.sigma_1m_mm, measured


@pytest.mark.parametrize(
    ("reflectivity", "height_m", "factor"), [(0.25, 1.0, 2.0), (1.0, 2.0, 2.0)]
)
def test_noise_grows_with_distance_and_falls_with_reflectivity(
    reflectivity: float, height_m: float, factor: float
) -> None:
    """Stated model: sigma = sigma_1m * sqrt(A_ref / A) with A ~ rho / r**2."""
    s = load_scenario("flat_target")
    s = dataclasses.replace(
        s,
        belt=dataclasses.replace(s.belt, reflectivity=reflectivity),
        camera=dataclasses.replace(s.camera, position_m=(0.0, 0.0, height_m)),
    )
    measured = _range_std_mm(s)
    assert abs(measured - factor * s.tof.sigma_1m_mm) <= 0.1 * factor * s.tof.sigma_1m_mm


def test_invalid_exactly_where_amplitude_is_below_the_limit() -> None:
    s = load_scenario("default")
    s = with_objects(
        s, ObjectSpec("box", size_m=(0.3, 0.2, 0.1), reflectivity=0.03, t_enter_s=at_x(0.0, s))
    )
    f = render_frames(s, 1, 1)[0]
    assert f.amplitude is not None
    low = f.amplitude < s.tof.amplitude_min
    assert low.sum() > 1000  # the dark box and the far floor drop out
    assert np.array_equal(np.isnan(f.depth_m), low)


@pytest.mark.parametrize("kind", ["box", "rod_washers", "helmet"])
def test_ray_caster_puts_object_tops_at_their_true_height(kind: str) -> None:
    s = quiet(load_scenario("default"))
    spec = ObjectSpec(kind, pose="", size_m=(0.3, 0.2, 0.123), t_enter_s=at_x(0.0, s))
    s = with_objects(s, spec)
    cell = SimCell(s, 0)
    depth, _ = cell.render(0)
    h = belt_heights(cell, depth)
    top = np.nanmax(h[np.abs(h) < 0.5])
    expected = cell.objects[0].size_m[2]
    assert abs(top - expected) < 2e-3  # nearest pixel sample of the top (a dome peaks at a point)
    if kind == "box":
        assert abs(expected - 0.123) < 1e-12
        flat = h[np.abs(h - 0.123) < 1e-3]
        assert flat.size > 2000 and np.abs(flat - 0.123).max() < 1e-6  # float32 depth


def test_flying_pixels_mix_the_surfaces_at_depth_edges_only() -> None:
    base = quiet(load_scenario("default"))
    s = with_objects(base, ObjectSpec("box", size_m=(0.3, 0.2, 0.15), t_enter_s=at_x(0.0, base)))
    flying = dataclasses.replace(s, tof=dataclasses.replace(s.tof, flying_pixel_share=1.0))
    cell = SimCell(s, 0)
    norm = np.linalg.norm(
        np.concatenate(
            [cell.intrinsics.normalized_rays(), np.ones((*cell.intrinsics.shape, 1))], -1
        ),
        axis=-1,
    )
    clean = cell.render(0)[0] * norm  # radial range: the sensor mixes ranges
    mixed = SimCell(flying, 0).render(0)[0] * norm
    changed = np.abs(mixed - clean) > 0.005
    assert changed.sum() > 200
    pad = np.pad(clean, 1, mode="edge")
    neigh = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    jump = np.abs(neigh - clean).max(axis=0)
    assert np.all(jump[changed] > s.tof.depth_edge_m)  # only at depth edges
    lo = np.minimum(clean, neigh.min(axis=0))
    hi = np.maximum(clean, neigh.max(axis=0))
    ok = (mixed[changed] >= lo[changed] - 1e-6) & (mixed[changed] <= hi[changed] + 1e-6)
    assert ok.all()  # between the two surfaces, never beyond


def test_multipath_pushes_the_belt_down_near_tall_objects_only() -> None:
    base = quiet(load_scenario("default"))
    s = with_objects(base, ObjectSpec("box", size_m=(0.3, 0.2, 0.2), t_enter_s=at_x(0.0, base)))
    mp = dataclasses.replace(s, tof=dataclasses.replace(s.tof, multipath_mm=2.0))
    c0, c1 = SimCell(s, 0), SimCell(mp, 0)
    h0, h1 = belt_heights(c0, c0.render(0)[0]), belt_heights(c1, c1.render(0)[0])
    d = (h1 - h0) * 1000  # mm; negative = measured further away
    belt = np.abs(h0) < 1e-6
    cell = c0
    rays = cell.intrinsics.normalized_rays()
    depth = c0.render(0)[0]
    p = np.stack([depth * rays[..., 0], depth * rays[..., 1], depth], -1)
    T = cell.T_world_from_camera
    xw, yw = p @ T[0, :3] + T[0, 3], p @ T[1, :3] + T[1, 3]
    gap = np.maximum(np.abs(xw) - 0.15, 0) + np.maximum(np.abs(yw) - 0.10, 0)
    near = belt & (np.abs(xw) < 0.1) & (np.abs(yw) > 0.13) & (np.abs(yw) < 0.16)
    far = belt & (gap > 0.4) & (np.abs(yw) < 0.05)  # away from the box and the rails
    assert near.sum() > 500 and far.sum() > 500
    assert np.median(d[near]) < -1.0
    assert np.abs(d[far]).max() < 0.1


def test_objects_enter_upstream_and_leave_downstream() -> None:
    s = load_scenario("default")
    cell = SimCell(s, 4)
    o = cell.objects[0]
    v, st = s.belt.speed_m_s, s.stream
    assert not [q for q, _ in cell.objects_at(o.t_enter_s - 0.1) if q.id == o.id]
    present = dict((q.id, x) for q, x in cell.objects_at(o.t_enter_s + 1.0))
    assert present[o.id] == pytest.approx(st.spawn_x_m + v * 1.0)
    t_exit = o.t_enter_s + (st.exit_x_m - st.spawn_x_m) / v
    assert not [q for q, _ in cell.objects_at(t_exit + 0.1) if q.id == o.id]
    assert {ob.kind for ob in cell.objects} >= {"box", *TRAINED_TOOLS}


def test_random_stream_has_touching_pairs_and_dark_boxes() -> None:
    cell = SimCell(load_scenario("touching"), 2)
    boxes = [o for o in cell.objects if o.kind == "box"]
    pairs = [
        (a, b)
        for a, b in itertools.pairwise(boxes)
        if abs(a.t_enter_s - b.t_enter_s) < 1.0 and abs(a.yaw_deg - b.yaw_deg) < 1e-9
    ]
    assert len(pairs) >= 10
    steps = [abs(a.size_m[2] - b.size_m[2]) for a, b in pairs]
    assert min(steps) <= 0.003 and max(steps) >= 0.02
    dark = [o for o in SimCell(load_scenario("boxes"), 2).objects if o.reflectivity <= 0.1]
    assert dark


def test_sim_camera_counts_frames_and_ends() -> None:
    with open_camera("sim://empty?seed=1&frames=3") as cam:
        frames = [cam.grab() for _ in range(3)]
        with pytest.raises(EndOfStream):
            cam.grab()
    assert [f.counter for f in frames] == [0, 1, 2]
    assert frames[1].device_ns - frames[0].device_ns == round(1e9 / 30)


def test_default_toml_states_the_documented_defaults() -> None:
    s = load_scenario("default")
    assert s.camera == CameraConfig()
    assert s.belt == BeltConfig()
    assert s.tof == TofConfig()


def test_every_shipped_scenario_loads() -> None:
    names = list_scenarios()
    assert {"default", "empty", "boxes", "touching", "tools", "flat_target"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name


def test_scenario_errors_name_the_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[belt]\nwidht_m = 0.5\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: unknown key 'belt\.widht_m'"):
        load_scenario(str(bad))
    bad.write_text("[belt]\nwidth_m = 'wide'\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: belt\.width_m = 'wide': need a number"):
        load_scenario(str(bad))
    bad.write_text("[[stream.objects]]\nkind = 'anvil'\n")
    with pytest.raises(ConfigError, match=r"objects\[0\]\.kind 'anvil' unknown"):
        load_scenario(str(bad))
    with pytest.raises(ConfigError, match="unknown scenario 'nope'"):
        load_scenario("nope")


def test_numba_sensor_model_matches_its_numpy_twin() -> None:
    from tofcell.hw.sim.reference import sense_reference

    s = load_scenario("default")
    s = with_objects(
        s,
        ObjectSpec("box", size_m=(0.3, 0.2, 0.15), reflectivity=0.08, t_enter_s=at_x(0.0, s)),
        ObjectSpec("helmet", "upside_down", y_m=0.15, t_enter_s=at_x(0.3, s)),
    )
    cell = SimCell(s, 9)
    depth, amp = cell.render(3)
    key = np.uint64(_render.frame_key(9, 3))
    d_ref, a_ref = sense_reference(
        cell._t, cell._cos, cell._rho, cell._ray_norm, cell._illum, cell._bias, cell._tof, key
    )
    both = np.isfinite(depth) & np.isfinite(d_ref)
    assert np.count_nonzero(np.isfinite(depth) != np.isfinite(d_ref)) <= 10  # threshold ties
    assert np.abs(depth[both] - d_ref[both]).max() < 1e-5
    assert np.abs(amp - a_ref).max() < 1e-2


# -- random cells and shape families ---------------------------------------------------


def test_random_cells_are_deterministic_and_within_their_ranges() -> None:
    from tofcell.hw.sim.random_cell import RANGES, random_cell

    assert random_cell(7) == random_cell(7)
    assert load_scenario("random-7-320") == random_cell(7, 320)
    heights, tilts, noises = [], [], []
    for c in range(30):
        s = random_cell(c)
        cam, tof = s.camera, s.tof
        heights.append(cam.position_m[2])
        tilts.append(max(abs(cam.tilt_deg[0]), abs(cam.tilt_deg[1])))
        noises.append(tof.sigma_1m_mm)
        assert RANGES["roll_deg"][0] <= cam.tilt_deg[2] <= RANGES["roll_deg"][1]
        assert 0.0 <= s.belt.rail_height_m <= 0.12
        assert tof.reference_reflectivity == 0.35  # noise quoted on a 35 % belt at 1 m
        # objects appear and vanish outside the view
        assert s.stream.spawn_x_m < -0.5 and s.stream.exit_x_m > 0.5
    assert min(heights) >= 0.8 and max(heights) <= 1.6 and max(heights) - min(heights) > 0.5
    assert max(tilts) <= 20.0 and max(tilts) > 15.0
    assert min(noises) >= 1.0 and max(noises) <= 8.0 and max(noises) > 5.0


def test_a_random_cell_shows_the_whole_belt_width() -> None:
    from tofcell.hw.sim.random_cell import random_cell

    for c in (2, 11):
        s = random_cell(c, 320)
        cell = SimCell(s, 0)
        depth, _ = cell.render(0)
        # the belt's pixels reach across the view: both belt edges are in the image
        sid = cell._bg[3]
        belt = sid == _render.BELT_ID
        assert belt.any(axis=1).sum() > 0 and np.isfinite(depth[belt]).mean() > 0.9
        rows = np.flatnonzero(belt.any(axis=1))
        assert rows.min() > 0 and rows.max() < s.camera.height - 1


def test_tool_families_vary_within_their_bounds() -> None:
    from tofcell.hw.sim.scenario import ObjectSpec, place
    from tofcell.hw.sim.shapes import TOOL_SHAPES

    for kind in TOOL_SHAPES:
        nominal = np.array(place(ObjectSpec(kind), 0).size_m)
        sizes = np.array([place(ObjectSpec(kind, variant=v), 0).size_m for v in range(12)])
        ratio = sizes / nominal
        # sizes vary by +-15 %, walls (a clamp's height, a plate's thickness) by +-22.5 %
        assert np.all(ratio > 0.77) and np.all(ratio < 1.23), kind
        assert np.ptp(ratio[:, 0]) > 0.05, kind  # members differ
        again = place(ObjectSpec(kind, variant=3), 0).size_m
        assert again == place(ObjectSpec(kind, variant=3), 0).size_m
