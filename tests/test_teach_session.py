"""A teaching session's judging on synthetic tracks (no camera, no pipeline): what
``tofcell teach`` accepts is what ``tofcell train --session`` accepts, whatever the
order the objects came in."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.records import RunContext
from tofcell.app.teach import TeachConfig, judge_tracks, view_length_m
from tofcell.app.teach_live import TeachSession, load_session
from tofcell.app.tracking import TrackerConfig, TrackResult
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.sim.scenario import load_scenario
from tofcell.models.features import FeatureParams

PARAMS = FeatureParams()


@pytest.fixture(scope="module")
def cal() -> BeltCalibration:
    return calibrate(render_frames(load_scenario("empty"), 1, 5))


def result(
    track_id: int, seen_s: float, speed_m_s: float, dims_m: tuple[float, ...]
) -> TrackResult:
    """A finalised track seen for ``seen_s`` at 15 fps, every frame whole and with
    features (seeded), of fused length, width, height ``dims_m``."""
    n = round(seen_s * 15) + 1
    rng = np.random.default_rng(track_id)
    L, W, H = dims_m
    return TrackResult(
        track_id=track_id,
        t_first_ns=0,
        t_last_ns=round(seen_s * 1e9),
        n_frames=n,
        n_whole=n,
        kind="object",
        length_m=L,
        width_m=W,
        height_m=H,
        volume_m3=L * W * H,
        yaw_deg=0.0,
        x_m=0.5,
        y_m=0.0,
        speed_m_s=speed_m_s,
        heading_deg=0.0,
        quality=1.0,
        truncated=False,
        frame_features=tuple(rng.random(PARAMS.n_features) for _ in range(n)),
        frame_dims=tuple((L, W, H) for _ in range(n)),
        frame_points=tuple(int(p) for p in rng.integers(50, 400, n)),
    )


#: a partial first view: seen 1.8 s, its own speed 0.4 m/s (a transit of 3.3 s over the
#: 1.31 m view alone: rule 1 passes it, and alone it is its class's median), a corner
#: of the plate; then whole plates at 0.25 m/s, seen 5.5 s
PARTIAL = result(1, 1.8, 0.4, (0.10, 0.10, 0.01))
WHOLE = [result(i, 5.5, 0.25, (0.30, 0.20, 0.01)) for i in (2, 3, 4)]


def session(cal: BeltCalibration, out: Path, count: int = 10) -> tuple[TeachSession, list[str]]:
    lines: list[str] = []
    s = TeachSession(
        "plate", "sim://test", count, out, PARAMS, TeachConfig(), TrackerConfig(), lines.append
    )
    s.opened(RunContext("sim://test", calibration=cal))
    return s, lines


def test_a_partial_first_example_is_dropped_once_whole_ones_come(
    cal: BeltCalibration, tmp_path: Path
) -> None:
    s, lines = session(cal, tmp_path / "s")
    assert view_length_m(cal) == pytest.approx(1.31, abs=0.01)
    for r in [PARTIAL, *WHOLE]:
        s.take(r)
    # each accepted when taken, the partial one first (judged alone)
    accepted = [line.split(",")[0] for line in lines if line.startswith("accepted")]
    assert accepted == [
        "accepted 1/10: track 1",
        "accepted 1/10: track 2",  # track 1 dropped at once (the line after)
        "accepted 2/10: track 3",
        "accepted 3/10: track 4",
    ]
    assert [t.track_id for t in s.accepted] == [2, 3, 4]
    # dropped when the second came: the median of two speeds, 0.325 m/s
    transit = view_length_m(cal) / 0.325
    dropped = [line for line in lines if line.startswith("dropped")]
    assert dropped == [
        "dropped (now 1/10): track 1, 28 frames (28 with features), 1.80 s, 100 x 100 x 10 mm: "
        f"seen 1.80 s < 0.5 of the belt transit {transit:.2f} s\n"
    ]
    assert lines[:2] == [
        "teaching 'plate' from sim://test: put 10 objects on the belt, apart, in every pose "
        "it can lie in\n",
        "accepted 1/10: track 1, 28 frames (28 with features), 1.80 s, 100 x 100 x 10 mm\n",
    ]
    assert [v.track.track_id for v in s.refused] == [1] and s.refused[0].dropped
    # the other order: refused at once, the same examples kept
    t, _ = session(cal, tmp_path / "t")
    assert [t.take(r) is not None for r in [*WHOLE, PARTIAL]] == [True] * 4
    assert [x.track_id for x in t.accepted] == [2, 3, 4]
    assert [v.track.track_id for v in t.refused] == [1] and not t.refused[0].dropped


def test_train_accepts_what_teach_accepted(cal: BeltCalibration, tmp_path: Path) -> None:
    s, _ = session(cal, tmp_path / "s")
    for r in [PARTIAL, *WHOLE[:2]]:
        s.take(r)
    assert s.calibration_bytes is not None
    rt = load_session(tmp_path / "s", PARAMS, s.calibration_bytes, "calib.json")
    # train judges a session's tracks with the transit each was saved with
    assert [t.track_id for t in rt.tracks] == [t.track_id for t in s.accepted] == [2, 3]
    assert judge_tracks(rt.tracks, TeachConfig()) == ["", ""]
    assert {t.transit_s for t in rt.tracks} == {s.transit_s()}
    # each view's points (the fusion's weights) come back as they were taken
    assert [t.points for t in rt.tracks] == [list(r.frame_points) for r in WHOLE[:2]]
    assert rt.transit_s == pytest.approx(view_length_m(cal) / 0.25)
    assert not math.isnan(rt.speed_m_s)


def test_the_session_keeps_the_calibration_file_as_it_is_written(
    cal: BeltCalibration, tmp_path: Path
) -> None:
    s, _ = session(cal, tmp_path / "s")
    cal.save(tmp_path / "c.json")
    assert s.calibration_bytes == (tmp_path / "c.json").read_bytes() == cal.to_json_bytes()
