"""The drift check in every direction (issue 17, item 2) and the calibration's sanity
refusals (item 4): the simulator's camera moved after calibrating, the foreign moved
recordings, an unmoved camera with objects passing, a version 1 calibration file."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from pathlib import Path

import pytest

from tests.conftest import render_frames
from tofcell.app.cli import main
from tofcell.app.sources import grab_frames
from tofcell.calib.calibration import (
    BeltCalibration,
    BeltSampler,
    calibrate,
    check_drift,
    from_dict,
)
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import Scenario, StreamConfig, load_scenario, scaled

E2E = Path(__file__).parent / "data" / "e2e.toml"


def moved(s: Scenario, **kw: float) -> Scenario:
    """The scenario's camera moved: ``along``, ``side``, ``up`` (m, world frame) and
    ``roll``, ``pitch``, ``yaw`` (deg, about the camera's own x, y, z axes)."""
    c = s.camera
    pos, tilt = list(c.position_m), list(c.tilt_deg)
    for i, k in enumerate(("along", "side", "up")):
        pos[i] += kw.get(k, 0.0)
    for i, k in enumerate(("roll", "pitch", "yaw")):
        tilt[i] += kw.get(k, 0.0)
    cam = dataclasses.replace(c, position_m=tuple(pos), tilt_deg=tuple(tilt))
    return dataclasses.replace(s, camera=cam)


@pytest.fixture(scope="module")
def small() -> tuple[Scenario, BeltCalibration]:
    s = scaled(load_scenario("empty"), 2)
    return s, calibrate(render_frames(s, 1, 10))


@pytest.mark.parametrize(
    ("move", "field", "size"),
    [
        ({"side": 0.010}, "lateral_mm", 10.0),
        ({"side": -0.050}, "lateral_mm", -50.0),
        ({"up": 0.005}, "offset_mm", -5.0),
        ({"up": 0.030}, "offset_mm", -30.0),
        ({"yaw": 1.0}, "yaw_deg", -1.0),  # about the camera's z (down): clockwise from above
        ({"roll": 1.0}, "tilt_deg", 1.0),
    ],
)
def test_each_move_is_reported_with_its_size(
    small: tuple[Scenario, BeltCalibration], move: dict[str, float], field: str, size: float
) -> None:
    s, cal = small
    frame = render_frames(moved(s, **move), 5, 1, start=3)[0]
    d = check_drift(frame, cal)
    assert d.moved(), d.describe()
    assert getattr(d, field) == pytest.approx(size, abs=0.15 * abs(size) + 0.3), d.describe()
    assert d.edges_compared == 2


def test_a_roll_moves_the_belt_sideways_and_tilts_it(
    small: tuple[Scenario, BeltCalibration],
) -> None:
    s, cal = small
    d = check_drift(render_frames(moved(s, roll=1.0), 5, 1)[0], cal)
    # the camera 1 m above the belt turned by 1 deg about the belt's direction: its
    # view moves by about tan(1 deg) x 1 m = 17 mm across
    assert d.lateral_mm == pytest.approx(17.5, abs=2.0)
    assert any("across the belt" in b for b in d.beyond())


def test_a_move_along_the_belt_is_not_observable(small: tuple[Scenario, BeltCalibration]) -> None:
    s, cal = small
    d = check_drift(render_frames(moved(s, along=0.05), 5, 1)[0], cal)
    assert math.isnan(d.along_mm) and "along: not observable" in d.describe()
    assert not d.moved()


def test_no_false_alarm_on_an_unmoved_camera_with_objects_passing() -> None:
    s = load_scenario(str(E2E))
    frames = render_frames(s, 4, 150)
    cal = calibrate(frames[:20])
    sampler = BeltSampler(cal, 6, 2)
    reports = [check_drift(f, cal, sample=sampler(f.depth_m)) for f in frames[20::5]]
    assert [r.describe() for r in reports if r.moved()] == []
    assert all(r.edges_compared == 2 for r in reports)


def test_a_version_1_file_loads_and_its_check_does_what_it_can(
    small: tuple[Scenario, BeltCalibration], caplog: pytest.LogCaptureFixture
) -> None:
    s, cal = small
    d = cal.to_dict()
    assert d["version"] == 2 and "drift_reference" in d
    d["version"] = 1
    del d["drift_reference"]
    old = from_dict(json.loads(json.dumps(d)), "old.json")
    assert old.edges is None
    frame = render_frames(moved(s, side=0.02), 5, 1)[0]
    caplog.set_level(logging.WARNING)
    sampler = BeltSampler(old, 6, 2)
    reports = [check_drift(frame, old, sample=sampler(frame.depth_m)) for _ in range(3)]
    assert all(r.lateral_mm == pytest.approx(20.0, abs=2.0) for r in reports)
    assert len([r for r in caplog.records if "version 1" in r.message]) == 1  # said once
    # without a static scene as well: height and tilt only, said so
    del d["static_scene"]
    older = from_dict(d, "older.json")
    r = check_drift(render_frames(moved(s, up=0.01), 5, 1)[0], older)
    assert r.moved() and math.isnan(r.lateral_mm) and "not checked" in r.note


def _foreign() -> Path:
    for p in (
        Path(__file__).resolve().parents[2] / "shared" / "foreign",
        Path("/work/shared/foreign"),
    ):
        if (p / "moved" / "moves.json").is_file():
            return p
    pytest.skip("no foreign moved recordings: ../shared/foreign/moved is absent")


def test_foreign_moved_recordings_report_each_move_with_its_size() -> None:
    folder = _foreign()
    cal = calibrate(grab_frames(str(folder / "empty.mcap"), 0, 20, 2.0))
    sampler = BeltSampler(cal, 6, 2)
    expect = {  # recording: (field, size)
        "sideways_50mm.mcap": ("lateral_mm", 50.0),
        "sideways_10mm.mcap": ("lateral_mm", 10.0),
        "higher_20mm.mcap": ("offset_mm", -20.0),
        "tilt_1deg.mcap": ("tilt_deg", 1.0),
        # rolled about the belt's direction by 2 deg, 1.22 m up: tilted and 43 mm across
        "roll_2deg.mcap": ("tilt_deg", 2.0),
    }
    for name, (field, size) in expect.items():
        frames = grab_frames(str(folder / "moved" / name), 0, 60, 2.0)[::15]
        for f in frames:
            d = check_drift(f, cal, sample=sampler(f.depth_m))
            assert d.moved(), (name, d.describe())
            assert getattr(d, field) == pytest.approx(size, abs=0.1 * abs(size) + 0.3), name
    for name in ("unmoved.mcap", "along_50mm.mcap"):  # along: not observable
        for f in grab_frames(str(folder / "moved" / name), 0, 60, 2.0)[::5]:
            d = check_drift(f, cal, sample=sampler(f.depth_m))
            assert not d.moved(), (name, d.describe())


@pytest.fixture(scope="module")
def e2e_rec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rec = tmp_path_factory.mktemp("drift") / "e2e.mcap"
    assert main(["sim", "--scenario", str(E2E), "--seed", "4", "--out", str(rec)]) == 0
    return rec


def test_calibrate_refuses_a_downstream_across_the_belt(
    e2e_rec: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c.json"
    argv = ["calibrate", "--input", str(e2e_rec), "--frames", "0:20", "--downstream", "+v"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "belt width 12" in err and "extends only 6" in err and "+u or -u" in err
    assert not out.exists()


def test_calibrate_refuses_a_downstream_against_the_objects_motion(
    e2e_rec: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c.json"
    argv = ["calibrate", "--input", str(e2e_rec), "--frames", "0:20", "--downstream=-u"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--downstream -u disagrees with the belt's motion" in err and "toward +u" in err
    assert not out.exists()
    assert main(["calibrate", "--input", str(e2e_rec), "--frames", "0:20", "--out", str(out)]) == 0
    assert "moved toward +u" in capsys.readouterr().out


def test_calibrate_on_a_recording_without_objects_says_it_did_not_check(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "c.json"
    argv = ["calibrate", "--input", str(empty_recording), "--frames", "0:10", "--out", str(out)]
    assert main(argv) == 0
    assert "direction of motion: not checked" in capsys.readouterr().out


def test_calibrate_takes_a_downstream_that_starts_with_a_minus(
    e2e_rec: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # argparse takes "-u" for an option: the plain form must reach the calibration
    # (which refuses it here: the objects move toward +u), not fail in argparse
    out = tmp_path / "c.json"
    argv = ["calibrate", "--input", str(e2e_rec), "--frames", "0:20", "--downstream", "-u"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "expected one argument" not in err
    assert "--downstream -u disagrees with the belt's motion" in err


def test_calibrate_does_not_print_the_runner_summary_of_its_motion_check(
    e2e_rec: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG)
    out = tmp_path / "c.json"
    argv = ["calibrate", "--input", str(e2e_rec), "--frames", "0:20", "--out", str(out)]
    assert main(argv) == 0
    assert "moved toward +u" in capsys.readouterr().out
    said = [r for r in caplog.records if "stopped after" in r.getMessage()]
    assert said, "the runner's summary is still logged (at DEBUG)"
    assert all(r.levelno == logging.DEBUG for r in said), [r.levelname for r in said]


def _empty(s: Scenario) -> Scenario:
    return dataclasses.replace(s, stream=StreamConfig())


@pytest.mark.parametrize(
    ("cell", "why"),
    [
        (2, "a guide 22 mm high behind an 18 mm gap: its face at the belt's height"),
        (40, "a guide 18 mm high behind a 12 mm gap of mixed pixels: its top read as belt"),
    ],
)
def test_a_sideways_move_and_a_yaw_are_seen_beside_a_low_guide(cell: int, why: str) -> None:
    # development cells (seeds < 1000) where the outermost belt pixels of a line lay,
    # now and then, on the guide: the edges' spread at calibration was 4-8 mm and a
    # 50 mm move went unseen (cell 2) or needed 50 mm (cell 40)
    s = load_scenario(f"random-{cell}-320")
    cal = calibrate(render_frames(_empty(s), 1, 10))
    for move, field, size in (
        ({"side": 0.010}, "lateral_mm", 10.0),
        ({"yaw": 1.0}, "yaw_deg", -1.0),
    ):
        d = check_drift(render_frames(_empty(moved(s, **move)), 5, 1, start=3)[0], cal)
        assert d.moved(), (why, d.describe())
        assert getattr(d, field) == pytest.approx(size, abs=0.3 * abs(size)), (why, d.describe())
    d = check_drift(render_frames(_empty(s), 5, 1, start=3)[0], cal)
    assert not d.moved(), (why, d.describe())
    assert d.limits().lateral_mm < 8.0 and d.limits().yaw_deg < 0.8, d.limits()


@pytest.mark.parametrize(
    ("cell", "frames"),
    [
        # tilt 0.31-0.44 deg and height -3.3 mm with flat objects and their multipath
        (7, (14, 37, 39, 40, 42, 43, 53)),
        # an object along one edge: "across +156 mm, yaw -3.2 deg"
        (13, (27, 34, 36)),
    ],
)
def test_objects_passing_do_not_move_the_camera(cell: int, frames: tuple[int, ...]) -> None:
    # the checks (one a second, frame 30 k + 15) of development cells that were beyond
    # a limit with the camera unmoved
    s = load_scenario(f"random-{cell}-320")
    cal = calibrate(render_frames(_empty(s), 1, 10))
    sampler = BeltSampler(cal, 6, 2)
    busy = SimCell(s, 7)
    for k in frames:
        f = busy.frame(30 * k + 15)
        d = check_drift(f, cal, sample=sampler(f.depth_m))
        assert not d.moved(), (k, d.describe(), d.beyond())
    # ... while the camera turned by 1 deg or raised by 5 mm is still seen in most
    # of these busy frames (in the others the fit's error is as large: the runner's
    # next checks see it)
    for move in ({"pitch": 1.0}, {"up": 0.005}):
        cell_moved = SimCell(moved(s, **move), 7)
        hits = 0
        for k in frames:
            f = cell_moved.frame(30 * k + 15)
            hits += check_drift(f, cal, sample=sampler(f.depth_m)).moved()
        assert hits > len(frames) // 2, (move, hits)
