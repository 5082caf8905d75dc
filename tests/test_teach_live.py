"""Teaching at the cell on the simulator: ``tofcell teach`` on a live ``sim://`` camera,
then ``tofcell train --session``."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tofcell.app.cli import main
from tofcell.calib.calibration import load_calibration
from tofcell.models.profile import N_PROFILE
from tofcell.models.store import load_model

#: the cell of tests/test_teach.py (320x240, 15 fps); ``{objects}``: the stream
CELL = """
name = "{name}"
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
{stream}
"""

#: a random run of one kind, from 1.5 s of empty belt
RANDOM = """empty_s = 1.5

[stream.random]
count = 2
kinds = ["{kind}"]
gap_m = [0.25, 0.35]
"""

#: a plate leaving the view as the stream starts (a fragment: seen for far less than
#: the belt transit), then two crossing it whole (an object needs about 5 s)
PLATES = """empty_s = 0.0
""" + "".join(
    f'[[stream.objects]]\nkind = "plate"\npose = "flat"\ny_m = 0.0\nt_enter_s = {t}\n'
    for t in (-5.0, 2.5, 4.5)
)


def scenario(tmp: Path, name: str, stream: str) -> Path:
    p = tmp / f"{name}.toml"
    p.write_text(CELL.format(name=name, stream=stream))
    return p


def teach(*args: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["teach", *args])
    return code, out.getvalue()


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    tmp = tmp_path_factory.mktemp("teach_live")
    uch = scenario(tmp, "uch", RANDOM.format(kind="u_channel"))
    plates = scenario(tmp, "plates", PLATES)
    empty = tmp / "empty.mcap"
    sim = ["sim", "--scenario", str(uch), "--seed", "1", "--duration", "1.4"]
    assert main([*sim, "--out", str(empty)]) == 0
    cal = tmp / "cal.json"
    assert main(["calibrate", "--input", str(empty), "--frames", "0:20", "--out", str(cal)]) == 0
    code_u, out_u = teach(
        "--class", "u_channel", "--camera", f"sim://{uch}?seed=1", "--count", "2",
        "--out", str(tmp / "s_uch"), "--calibration", str(cal),
    )  # fmt: skip
    code_p, out_p = teach(
        "--class", "plate", "--camera", f"sim://{plates}?seed=3", "--count", "2",
        "--out", str(tmp / "s_plate"), "--calibration", str(cal),
    )  # fmt: skip
    assert (code_u, code_p) == (0, 0), out_u + out_p
    return {
        "tmp": tmp,
        "cal": cal,
        "empty": empty,
        "uch": uch,
        "s_uch": tmp / "s_uch",
        "s_plate": tmp / "s_plate",
        "out_uch": out_u,
        "out_plate": out_p,
    }


def test_teach_prints_each_example_and_writes_a_session(sessions: dict[str, object]) -> None:
    out = str(sessions["out_uch"]).splitlines()
    accepted = [line for line in out if line.startswith("accepted ")]
    assert [a.split(":")[0] for a in accepted] == ["accepted 1/2", "accepted 2/2"]
    assert all(" frames (" in a and " mm" in a for a in accepted), accepted
    folder = Path(str(sessions["s_uch"]))
    meta = json.loads((folder / "session.json").read_text())
    assert meta["class"] == "u_channel" and meta["camera"].startswith("sim://")
    assert meta["counts"] == {"asked": 2, "accepted": 2, "refused": 0}
    assert meta["stopped_by"] == "count" and meta["software_version"] and meta["date"]
    cal_bytes = Path(str(sessions["cal"])).read_bytes()
    assert (folder / "calibration.json").read_bytes() == cal_bytes  # the file it ran with
    with np.load(folder / "tracks.npz", allow_pickle=False) as z:
        assert z["track_id"].shape == (2,) and z["offsets"][-1] == z["features"].shape[0]
        # the default features (the profile set's 45, without the dimensions)
        assert z["features"].shape[1] == N_PROFILE and z["track_dims_m"].shape == (2, 3)
        assert np.all(np.abs(z["track_dims_m"][:, 0] - 0.4) < 0.01)  # a 400 mm channel


def test_teach_refuses_a_fragment_with_its_reason(sessions: dict[str, object]) -> None:
    out = str(sessions["out_plate"]).splitlines()
    refused = [line for line in out if line.startswith("refused: ")]
    assert len(refused) == 1 and refused[0].startswith("refused: track 1, "), out
    assert "< 0.5 of the belt transit" in refused[0]
    assert sum(line.startswith("accepted ") for line in out) == 2
    meta = json.loads((Path(str(sessions["s_plate"])) / "session.json").read_text())
    assert meta["counts"] == {"asked": 2, "accepted": 2, "refused": 1}
    assert "of the belt transit" in meta["refused"][0]["why"]


def test_train_merges_two_sessions_into_a_model_that_names_a_test_track(
    sessions: dict[str, object],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    model = tmp_path / "m"
    args = ["train", "--session", str(sessions["s_uch"]), "--session", str(sessions["s_plate"])]
    assert main([*args, "--calibration", str(sessions["cal"]), "--out", str(model)]) == 0
    out = capsys.readouterr().out
    assert "u_channel: 2 whole tracks in 1 pose seen" in out
    m = load_model(model)
    assert m.class_ids == {"unknown": 0, "box": 1, "plate": 2, "u_channel": 3}
    training = json.loads((model / "model.json").read_text())["training"]
    assert {r["class"]: r["session"] for r in training["recordings"]} == {
        "u_channel": "s_uch",
        "plate": "s_plate",
    }
    # two tracks a class: the coverage warnings are in the model's training info
    assert any("taught from 2 whole tracks" in w for w in training["coverage_warnings"])
    # ... and each is a log warning line
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert [w for w in warned if w.startswith("class '")] == training["coverage_warnings"]
    # a u-channel of another seed through the replay, with the model
    rec = tmp_path / "u7.mcap"
    assert main(["sim", "--scenario", str(sessions["uch"]), "--seed", "7", "--out", str(rec)]) == 0
    res = tmp_path / "r.jsonl"
    replay = ["replay", str(rec), "--calibration", str(sessions["cal"]), "--results", str(res)]
    assert main([*replay, "--model", str(model)]) == 0
    rows = [json.loads(line) for line in res.read_text().splitlines()]
    assert [r["class_name"] for r in rows] == ["u_channel", "u_channel"]
    # evaluate takes sessions as test tracks too (here its own training tracks)
    capsys.readouterr()
    ev = ["evaluate", "--session", str(sessions["s_uch"]), "--session", str(sessions["s_plate"])]
    ev += ["--calibration", str(sessions["cal"]), "--model", str(model)]
    assert main([*ev, "--out-dir", str(tmp_path / "ev")]) == 0
    table = capsys.readouterr().out.splitlines()
    assert "| u_channel | 0 | 2 | 0 | 0 | 2 | 100.0% |" in table
    assert "| plate | 2 | 0 | 0 | 0 | 2 | 100.0% |" in table
    assert (tmp_path / "ev" / "confusion_tracks.png").is_file()


def test_a_session_of_another_calibration_is_refused(
    sessions: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = tmp_path / "other.json"
    empty = str(sessions["empty"])
    assert main(["calibrate", "--input", empty, "--frames", "0:10", "--out", str(other)]) == 0
    capsys.readouterr()
    s_uch, s_plate = str(sessions["s_uch"]), str(sessions["s_plate"])
    args = ["train", "--session", s_uch, "--session", s_plate, "--out", str(tmp_path / "m")]
    assert main([*args, "--calibration", str(other)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"tofcell: error: --session {s_uch}: recorded with another calibration than {other} "
        f"(its own is {s_uch}/calibration.json): not taught"
    ]
    assert not (tmp_path / "m").exists()


def test_a_session_of_other_features_is_refused(
    sessions: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s_uch, s_plate = str(sessions["s_uch"]), str(sessions["s_plate"])
    args = ["train", "--session", s_uch, "--session", s_plate, "--out", str(tmp_path / "m")]
    assert main([*args, "--calibration", str(sessions["cal"]), "--with-dimensions"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"tofcell: error: --session {s_uch}: recorded ")
    assert err[0].endswith("(--features and --with-dimensions as at the session?): not taught")


def test_a_session_folder_is_not_overwritten(
    sessions: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "s"
    shutil.copytree(str(sessions["s_uch"]), copy)
    code, _ = teach(
        "--class", "u_channel", "--camera", f"sim://{sessions['uch']}?seed=1", "--count", "1",
        "--out", str(copy),
    )  # fmt: skip
    assert code == 2
    assert f"--out {copy}: holds a teaching session already" in capsys.readouterr().err


def test_sigint_stops_the_session_keeping_what_was_accepted(
    sessions: dict[str, object], tmp_path: Path
) -> None:
    folder = tmp_path / "s"
    cmd = [sys.executable, "-m", "tofcell.app.cli", "teach", "--class", "u_channel"]
    cmd += ["--camera", f"sim://{sessions['uch']}?seed=1", "--count", "50", "--out", str(folder)]
    cmd += ["--calibration", str(sessions["cal"])]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # the first accepted example, then the operator's Ctrl-C
        lines.append(line)
        if line.startswith("accepted 1/50"):
            proc.send_signal(signal.SIGINT)
            break
    rest, _ = proc.communicate(timeout=120)
    lines += rest.splitlines(keepends=True)
    assert proc.returncode == 0, lines
    n_accepted = sum(line.startswith("accepted ") for line in lines)
    meta = json.loads((folder / "session.json").read_text())
    assert n_accepted >= 1 and meta["counts"]["accepted"] == n_accepted
    assert meta["stopped_by"] == "a signal, --duration or the end of the stream"
    with np.load(folder / "tracks.npz", allow_pickle=False) as z:
        assert z["track_id"].shape == (n_accepted,)
    assert lines[-1].startswith(f"session {folder}: {n_accepted} of 50 examples of 'u_channel'")


def test_teach_without_a_calibration_keeps_the_one_it_made(
    sessions: dict[str, object], tmp_path: Path
) -> None:
    folder = tmp_path / "s"
    code, out = teach(
        "--class", "u_channel", "--camera", f"sim://{sessions['uch']}?seed=1", "--count", "1",
        "--out", str(folder),
    )  # fmt: skip
    assert code == 0 and "accepted 1/1: " in out, out
    meta = json.loads((folder / "session.json").read_text())
    data = (folder / "calibration.json").read_bytes()
    assert meta["calibration_sha256"] == hashlib.sha256(data).hexdigest()
    cal = load_calibration(folder / "calibration.json")  # a calibration file as any other
    assert cal.camera.shape == (240, 320)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--class", "box"], "--class 'box': a class name must be a letter then"),
        (["--count", "0"], "--count 0: need >= 1"),
        (["--duration", "-1"], "--duration -1: need a finite number >= 0"),
        (["--camera", "sim://nowhere"], "nowhere"),
        (["--calibration", "/nonexistent/c.json"], "/nonexistent/c.json"),
    ],
)
def test_teach_arguments_are_checked_first(
    argv: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = {"--class": "plate", "--camera": "sim://empty", "--count": "2"}
    args.update(dict(zip(argv[::2], argv[1::2], strict=True)))
    flat = [x for kv in args.items() for x in kv]
    assert main(["teach", *flat, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "s").exists()


def test_train_refuses_a_folder_that_is_no_session(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cal = tmp_path / "c.json"
    cal.write_text("{}")
    args = ["train", "--session", str(tmp_path), "--calibration", str(cal)]
    assert main([*args, "--out", str(tmp_path / "m")]) == 2
    assert capsys.readouterr().err.strip() == (
        f"tofcell: error: --session {tmp_path}: not a teaching session folder (no session.json)"
    )


def test_a_session_that_accepts_nothing_writes_nothing(
    sessions: dict[str, object], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "s"
    # two seconds of the stream: no object has crossed the view yet
    code, out = teach(
        "--class", "u_channel", "--camera", f"sim://{sessions['uch']}?seed=1&frames=30",
        "--count", "1", "--out", str(folder), "--calibration", str(sessions["cal"]),
    )  # fmt: skip
    assert code == 1
    assert f"session {folder}: 0 of 1 examples of 'u_channel' accepted" in out
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        f"tofcell: error: no example of 'u_channel' accepted from sim://{sessions['uch']}"
        f"?seed=1&frames=30: no session written to {folder}"
    )
    assert not (folder / "session.json").exists()
