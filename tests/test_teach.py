"""Teach by example end to end: sim recordings -> tofcell train -> replay/evaluate."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tofcell.app.cli import main
from tofcell.app.teach import TeachConfig, TrackFeatures, judge_tracks
from tofcell.models.store import load_model

SCENARIO = """
name = "teach-{kind}"
fps = 15.0
duration_s = {duration}

[camera]
width = 320
height = 240
fx = 262.5
fy = 262.5
cx = 159.5
cy = 119.5

[stream]
empty_s = 1.5

[stream.random]
count = {count}
kinds = ["{kind}"]
gap_m = [0.25, 0.35]
"""


#: plates placed by hand (15 fps, 12 s, the cell of SCENARIO): ``{objects}`` are
#: ``[[stream.objects]]`` tables. At 0.25 m/s an object needs about 5 s to cross the view.
PLACED = """
name = "placed-plates"
fps = 15.0
duration_s = 12.0

[camera]
width = 320
height = 240
fx = 262.5
fy = 262.5
cx = 159.5
cy = 119.5

[stream]
empty_s = 0.0
{objects}
"""


def plate_at(t_enter_s: float, y_m: float = 0.0) -> str:
    """A plate (300 x 200 mm along x, y) crossing the spawn line at ``t_enter_s``."""
    return (
        f'[[stream.objects]]\nkind = "plate"\npose = "flat"\ny_m = {y_m}\nt_enter_s = {t_enter_s}\n'
    )


def record_placed(tmp: Path, name: str, plates: list[str]) -> Path:
    toml = tmp / f"{name}.toml"
    toml.write_text(PLACED.format(objects="\n".join(plates)))
    out = tmp / f"{name}.mcap"
    assert main(["sim", "--scenario", str(toml), "--seed", "3", "--out", str(out)]) == 0
    return out


def record(tmp: Path, kind: str, seed: int, count: int = 2, duration: float = 12.0) -> Path:
    toml = tmp / f"{kind}.toml"
    toml.write_text(SCENARIO.format(kind=kind, count=count, duration=duration))
    out = tmp / f"{kind}-{seed}.mcap"
    assert main(["sim", "--scenario", str(toml), "--seed", str(seed), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def taught(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("teach")
    recs = {k: record(tmp, k, 1) for k in ("u_channel", "plate")}
    empty = tmp / "empty.mcap"
    assert (
        main(
            [
                "sim",
                "--scenario",
                str(tmp / "plate.toml"),
                "--seed",
                "1",
                "--duration",
                "1.4",
                "--out",
                str(empty),
            ]
        )
        == 0
    )
    cal = tmp / "cal.json"
    assert main(["calibrate", "--input", str(empty), "--frames", "0:20", "--out", str(cal)]) == 0
    model = tmp / "model"
    code = main(
        [
            "train",
            "--class",
            f"u_channel={recs['u_channel']}",
            "--class",
            f"plate={recs['plate']}",
            "--calibration",
            str(cal),
            "--out",
            str(model),
        ]
    )
    assert code == 0
    return {"cal": cal, "model": model, "empty": empty, "tmp": tmp, **recs}


def test_train_writes_a_model_with_stable_class_ids(taught: dict[str, Path]) -> None:
    m = load_model(taught["model"])
    assert m.class_ids == {"unknown": 0, "box": 1, "plate": 2, "u_channel": 3}
    meta = json.loads((taught["model"] / "model.json").read_text())
    files = {r["class"]: r["file"] for r in meta["training"]["recordings"]}
    assert files == {"u_channel": "u_channel-1.mcap", "plate": "plate-1.mcap"}
    assert len(meta["training"]["digest"]) == 64 and meta["cross_validation"]["cv_folds"] >= 2


def test_replay_with_the_model_adds_classes(taught: dict[str, Path], tmp_path: Path) -> None:
    test_rec = record(tmp_path, "u_channel", 7)
    out = tmp_path / "r.jsonl"
    args = ["replay", str(test_rec), "--calibration", str(taught["cal"]), "--results", str(out)]
    assert main([*args, "--model", str(taught["model"])]) == 0
    first = out.read_bytes()
    rows = [json.loads(line) for line in first.decode().splitlines()]
    assert len(rows) == 2
    for r in rows:
        assert r["class_name"] == "u_channel" and r["class_id"] == 3
        assert 0.0 < r["confidence"] <= 1.0
    assert main([*args, "--model", str(taught["model"])]) == 0
    assert out.read_bytes() == first  # deterministic: byte-identical on a second replay
    assert main(args) == 0  # without a model: no class fields
    assert all("class_id" not in json.loads(line) for line in out.read_text().splitlines())


def test_evaluate_prints_table_2_and_writes_the_figures(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = record(tmp_path, "plate", 8)
    code = main(
        [
            "evaluate",
            "--class",
            f"plate={rec}",
            "--calibration",
            str(taught["cal"]),
            "--model",
            str(taught["model"]),
            "--out-dir",
            str(tmp_path),
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "| Class | Success Rate (Train) | Success Rate (Test)" in out
    row = next(line for line in out.splitlines() if line.startswith("| plate |"))
    assert row.split("|")[5].strip() == "100.0%"  # av 3: both tracks right
    # per recording: tracks, fragments, objects matched, phantoms, missed (ground truth)
    assert f"| {rec.name} | plate | 2 | 0 | 2 | 0 | 0 |" in out.splitlines()
    for png in ("confusion.png", "confusion_tracks.png", "features.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # per track, as the cell decides: rows the true classes, columns the model's
    # classes, unknown and box
    assert "| true \\ reported | plate | u_channel | unknown | box | tracks | recall |" in out
    assert "| plate | 2 | 0 | 0 | 0 | 2 | 100.0% |" in out.splitlines()
    assert "reported unknown: taught classes 0.0%" in out


def test_train_without_objects_fails_clearly(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "train",
            "--class",
            f"plate={taught['plate']}",
            "--class",
            f"u_channel={taught['empty']}",
            "--calibration",
            str(taught["cal"]),
            "--out",
            str(tmp_path / "m"),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "tofcell: error: class 'u_channel': no object with shape features tracked in its "
        "recordings: nothing to learn from"
    ]
    assert not (tmp_path / "m").exists()


def test_train_needs_two_classes(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["train", "--class", f"plate={taught['plate']}", "--calibration", str(taught["cal"])]
    assert main([*args, "--out", str(tmp_path / "m")]) == 2
    assert "at least two classes" in capsys.readouterr().err


def test_bad_class_arguments_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--class", "box=x.mcap", "--calibration", "c.json", "--out", "m"]) == 2
    assert "not 'unknown' or 'box'" in capsys.readouterr().err
    assert main(["train", "--class", "plate", "--calibration", "c.json", "--out", "m"]) == 2
    assert "need NAME=RECORDING.mcap" in capsys.readouterr().err


def test_a_recording_given_twice_is_refused(
    taught: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    p = taught["plate"]
    args = ["train", "--class", f"plate={p}", "--class", f"u_channel={p}"]
    assert main([*args, "--calibration", str(taught["cal"]), "--out", "m"]) == 2
    assert f"--class 'u_channel={p}': {p} is given twice" in capsys.readouterr().err


def test_train_lists_and_drops_fragments(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # two plates cross the whole view; a third enters 3 s before the recording ends:
    # seen whole for a few frames, but for far less than the belt transit
    rec = record_placed(tmp_path, "cut", [plate_at(1.5), plate_at(3.5), plate_at(9.0)])
    model = tmp_path / "m"
    args = ["train", "--class", f"u_channel={taught['u_channel']}", "--class", f"plate={rec}"]
    assert main([*args, "--calibration", str(taught["cal"]), "--out", str(model)]) == 0
    out = capsys.readouterr().out.splitlines()
    plate = next(line for line in out if line.startswith(f"{rec}: "))
    assert "3 tracks (3 objects) for plate: 2 whole, 1 fragments (not taught)" in plate
    assert "belt transit" in plate
    frag = [line for line in out if line.startswith("  fragment: ")]
    assert len(frag) == 1 and "of the belt transit" in frag[0], frag
    # the clean recording of the other class: nothing dropped
    uch = next(line for line in out if line.startswith(f"{taught['u_channel']}: "))
    assert "2 whole, 0 fragments" in uch
    meta = json.loads((model / "model.json").read_text())
    assert meta["training"]["tracks"] == 4 and meta["training"]["fragments_not_taught"] == 1


def test_a_recording_of_fragments_is_refused(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # one plate leaving the view as the recording starts, one crossing it whole, two
    # side by side entering it as the recording ends: 3 fragments for 1 whole track
    rec = record_placed(
        tmp_path,
        "garbage",
        [plate_at(-5.0), plate_at(2.5), plate_at(9.0, 0.14), plate_at(9.0, -0.14)],
    )
    model = tmp_path / "m"
    args = ["train", "--class", f"u_channel={taught['u_channel']}", "--class", f"plate={rec}"]
    assert main([*args, "--calibration", str(taught["cal"]), "--out", str(model)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "tofcell: error: class recordings where fragments dominate, not taught: "
        f"{rec} (plate): 3 fragments and 1 whole tracks of 4 (more than 1 per whole track)"
    ]
    assert not model.exists()


def test_the_fragment_rule_reads_its_configuration(
    taught: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the same two clean recordings, with a class that needs three whole tracks
    cfg = tmp_path / "cell.toml"
    cfg.write_text("[teach]\nmin_whole_tracks = 3\n")
    args = ["train", "--class", f"u_channel={taught['u_channel']}", "--class"]
    args += [f"plate={taught['plate']}", "--calibration", str(taught["cal"])]
    assert main([*args, "--config", str(cfg), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert f"{taught['u_channel']} (u_channel): 0 fragments and 2 whole tracks of 2 " in err
    assert "(fewer than 3 whole tracks)" in err


def test_judge_tracks_by_transit_class_time_and_area() -> None:
    def track(i: int, seen_s: float, dims_m: tuple[float, float, float]) -> TrackFeatures:
        return TrackFeatures("c", "r", i, "object", [], [], dims_m, 30, seen_s, 5.0)

    whole = (0.30, 0.20, 0.05)
    tracks = [
        track(1, 6.0, whole),
        track(2, 6.2, whole),
        track(3, 5.8, whole),
        track(4, 2.0, whole),  # < 0.5 of the 5 s transit
        track(5, 6.1, (0.05, 0.02, 0.05)),  # a sliver: 1.7 % of the median top area
        track(6, 6.0, (0.24, 0.10, 0.05)),  # another pose: 40 % of the median area
    ]
    why = judge_tracks(tracks, TeachConfig())
    assert [bool(w) for w in why] == [False, False, False, True, True, False]
    assert "of the belt transit 5.00 s" in why[3] and "of the class's median" in why[4]
    # the class's own median catches what a wrong transit lets through
    slow = [dataclasses.replace(t, transit_s=1.0) for t in tracks]
    why = judge_tracks(slow, TeachConfig())
    assert "of the class's median 6.00 s" in why[3]
