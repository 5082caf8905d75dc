"""``tofcell run`` exits 78 (EX_CONFIG) with one line naming the file and the key when
what it starts from is invalid: every kind of invalid configuration, camera URI,
calibration file or model. systemd's unit does not restart on 78. Argument errors and
the other commands stay at 2; ``tofcell config --check`` covers every section."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tofcell.app.cli import main
from tofcell.hw.errors import EX_CONFIG

E2E = Path(__file__).parent / "data" / "e2e.toml"
FAST = ["--duration", "1", "--no-modbus", "--no-log"]


@pytest.fixture(autouse=True)
def _no_tofcell_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("TOFCELL_CAMERA", "TOFCELL_CALIBRATION", "TOFCELL_MODEL", "TOFCELL_CONFIG"):
        monkeypatch.delenv(name, raising=False)


def exit_line(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str]:
    """The exit status and the one line on stderr that says why."""
    try:
        code = main(argv)
    except SystemExit as e:
        code = int(e.code or 0)
    err = capsys.readouterr().err.strip().splitlines()
    errors = [x for x in err if x.startswith("tofcell: error: ")]
    assert len(errors) == 1, err
    return code, errors[0]


def toml(tmp_path: Path, text: str) -> str:
    p = tmp_path / "cell.toml"
    p.write_text(text, encoding="utf-8")
    return str(p)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[runner\n", r"cell\.toml: not valid TOML"),
        ("[tracker]\ngate_mm = 80\n", r"cell\.toml: unknown key 'tracker\.gate_mm'"),
        (
            '[runner]\nstatus_every_s = "often"\n',
            r"cell\.toml: runner\.status_every_s = .often.: need a number",
        ),
        (
            "[runner]\nstatus_every_s = -1\n",
            r"cell\.toml: runner: status_every_s = -1\.0: need >= 0",
        ),
        ('[modbus]\nmode = "sometimes"\n', r"cell\.toml: .*mode"),
        ("[modbus]\nport = 70000\n", r"cell\.toml: .*port"),
        (
            '[log]\nraw_frames = "with_objects"\nraw_margin_frames = 1\n',
            r"log\.raw_margin_frames 1: .* must exceed tracker\.max_missed",
        ),
        ('[camera]\nuri = "gige://x"\n', r"cell\.toml: camera\.uri: .*unknown scheme 'gige'"),
        (
            '[camera]\nuri = "sim://empty?sed=3"\n',
            r"cell\.toml: camera\.uri: .*unknown parameter sed",
        ),
        (
            '[camera]\nuri = "sim:///nonexistent/scenario.toml"\n',
            r"cell\.toml: camera\.uri: .*/nonexistent/scenario\.toml",
        ),
        (
            '[classify]\nmodel = "/nonexistent/model"\n',
            r"cell\.toml: classify\.model: /nonexistent/model/\S+: missing",
        ),
        (
            '[calibration]\nfile = "/nonexistent/calib.json"\n',
            r"cell\.toml: calibration\.file: /nonexistent/calib\.json: cannot read",
        ),
    ],
    ids=[
        "toml-syntax",
        "unknown-key",
        "wrong-type",
        "out-of-range",
        "not-a-choice",
        "port-range",
        "keys-that-disagree",
        "camera-scheme",
        "camera-parameter",
        "scenario-file",
        "model-missing",
        "calibration-missing",
    ],
)
def test_an_invalid_configuration_exits_78_naming_file_and_key(
    text: str, expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = toml(tmp_path, text)
    code, line = exit_line(capsys, ["run", "--config", cfg, *FAST])
    assert code == EX_CONFIG, line
    assert re.search(expected, line), line
    # the same file, checked: the same problem, exit 2 (config is another command)
    code, check_line = exit_line(capsys, ["config", "--check", cfg])
    assert code == 2
    assert re.search(expected, check_line), check_line


def test_a_missing_configuration_file_exits_78(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TOFCELL_CONFIG", str(tmp_path / "gone.toml"))
    code, line = exit_line(capsys, ["run", *FAST])
    assert code == EX_CONFIG and "gone.toml" in line


def test_invalid_calibration_files_exit_78(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cam = ["--camera", f"sim://{E2E}?seed=4", "--model", "none"]
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json", encoding="utf-8")
    no_field = tmp_path / "nofield.json"
    no_field.write_text(json.dumps({"format": "x"}), encoding="utf-8")
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    for path in (bad_json, no_field, binary, tmp_path / "missing.json"):
        code, line = exit_line(capsys, ["run", *cam, "--calibration", str(path), *FAST])
        assert code == EX_CONFIG, line
        assert path.name in line, line


def test_a_calibration_for_another_camera_exits_78(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A calibration of the default cell (640x480) used with the e2e cell (320x240):
    found at the first frame, not at start, and still the file's fault."""
    calib = tmp_path / "calib.json"
    assert main(["calibrate", "--input", str(empty_recording), "--out", str(calib)]) == 0
    capsys.readouterr()
    argv = ["run", "--camera", f"sim://{E2E}?seed=4", "--calibration", str(calib)]
    code, line = exit_line(capsys, [*argv, "--model", "none", *FAST])
    assert code == EX_CONFIG, line
    assert "calib.json" in line and "the calibration is for 640x480" in line


def test_a_tampered_model_exits_78(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text("{", encoding="utf-8")
    (model / "model.npz").write_bytes(b"")
    argv = ["run", "--camera", f"sim://{E2E}?seed=4", "--model", str(model), *FAST]
    code, line = exit_line(capsys, argv)
    assert code == EX_CONFIG, line
    assert str(model) in line


def test_the_camera_uri_from_the_environment_is_named(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TOFCELL_CAMERA", "sim://empty?sed=3")
    code, line = exit_line(capsys, ["run", *FAST])
    assert code == EX_CONFIG
    assert line.startswith("tofcell: error: TOFCELL_CAMERA: camera URI 'sim://empty?sed=3'")


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--duration", "-1"],
        ["run", "--calibration", "c.json", "--calibration-frames", "3"],
        ["run", "--modbus-port", "70000"],
        ["run", "--nonsense"],
    ],
)
def test_argument_errors_of_run_stay_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code, _ = exit_line(capsys, argv)
    assert code == 2


def test_a_refused_live_calibration_is_not_78(capsys: pytest.CaptureFixture[str]) -> None:
    """Objects on the belt while calibrating from live frames: the belt's state, not the
    files'; systemd may try again (or the daemon waits for an empty belt)."""
    argv = ["run", "--camera", f"sim://{E2E}?seed=4", "--calibration-frames", "100"]
    # not FAST's 1 s: --duration bounds the start's waits for an empty belt, and on a
    # busy machine the first 100 frames took longer than that (exit 1, the duration's
    # end); the unpaced stream ends long before 600 s, refusing the calibration
    code, line = exit_line(
        capsys, [*argv, "--model", "none", "--duration", "600", "--no-modbus", "--no-log"]
    )
    assert code == 2, line
    assert "frames to calibrate from" in line, line


def test_the_process_exit_status_is_78(tmp_path: Path) -> None:
    """What systemd sees: the status of the process itself."""
    cfg = toml(tmp_path, "[tracker]\ngate_mm = 80\n")
    tofcell = Path(sys.executable).parent / "tofcell"
    proc = subprocess.run(
        [str(tofcell), "run", "--config", cfg, *FAST],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 78, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"tofcell: error: {cfg}: unknown key 'tracker.gate_mm' (known")


def test_config_check_covers_every_section(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A file valid in every table is valid; the tables the loader reads and what the
    keys name (camera, calibration file, model) are each checked."""
    from tofcell.app.config import reference_toml

    cfg = toml(tmp_path, reference_toml())
    assert main(["config", "--check", cfg]) == 0
    assert capsys.readouterr().out.strip() == f"{cfg}: valid"
