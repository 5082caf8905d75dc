"""Teach by example end to end: sim recordings -> tofcell train -> replay/evaluate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tofcell.app.cli import main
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
    for png in ("confusion.png", "eigenvalues.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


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
