"""What a new user hit on a fresh clone (issue 8, point 6): every wrong argument is
one line ``tofcell: error: ...`` and exit status 2, found before any work; the
systemd unit starts under its own sandbox; git ignores what the README writes.

"Before any work" is shown by giving a command an input that does not exist as
well as the wrong argument: the error must be about the argument, so it was
checked before the input was opened.
"""

from __future__ import annotations

import logging
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from importlib.metadata import version
from pathlib import Path

import pytest

from tofcell.app.cli import build_parser, main
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "tofcell.service"
ENV_EXAMPLE = ROOT / "systemd" / "tofcell.env.example"
MISSING_REC = "/nonexistent/in.mcap"


@pytest.fixture(autouse=True)
def _no_tofcell_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """The caller's TOFCELL_* variables must not change what these tests see."""
    for name in ("TOFCELL_CAMERA", "TOFCELL_CALIBRATION", "TOFCELL_MODEL"):
        monkeypatch.delenv(name, raising=False)


def one_error(capsys: pytest.CaptureFixture[str], argv: list[str], expect: int = 2) -> str:
    """Run the CLI, expect exit status ``expect`` (2; 78 for what ``tofcell run`` starts
    from: tests/test_exit_codes.py) and exactly one line ``tofcell: error: ...``."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors
        code = e.code  # type: ignore[assignment]
    err = capsys.readouterr().err.strip().splitlines()
    assert code == expect, err
    assert len(err) == 1 and err[0].startswith("tofcell: error: "), err
    return err[0]


def unwritable_folder(tmp_path: Path) -> Path:
    """A folder no one can create a file in: read-only for its owner, or, for root
    (who may write anyway), sysfs."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    for candidate in (d, Path("/sys")):
        try:
            with tempfile.TemporaryFile(dir=candidate):
                pass
        except OSError:
            return candidate
    pytest.skip("no unwritable folder on this machine")


# -- 1. output paths, checked before any work ----------------------------------------------


def output_cases(out: str) -> dict[str, list[str]]:
    return {
        "sim --out": ["sim", "--scenario", "empty", "--duration", "0.1", "--out", out],
        "calibrate --out": ["calibrate", "--input", MISSING_REC, "--out", out],
        "calibrate --report": [
            "calibrate",
            "--input",
            MISSING_REC,
            "--out",
            str(Path(tempfile.gettempdir()) / "never-written.json"),
            "--report",
            out,
        ],
        "replay --results": ["replay", MISSING_REC, "--calibration", "c.json", "--results", out],
    }


@pytest.mark.parametrize("case", list(output_cases("x")))
def test_missing_output_folder_is_one_line_naming_option_and_path(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "no" / "such" / "folder" / "out.png"
    line = one_error(capsys, output_cases(str(out))[case])
    option = case.split()[1]
    assert f"{option} {out}: folder {out.parent} does not exist" in line
    assert not out.parent.exists()


@pytest.mark.parametrize("case", list(output_cases("x")))
def test_unwritable_output_folder_is_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = unwritable_folder(tmp_path) / "out.png"
    line = one_error(capsys, output_cases(str(out))[case])
    assert f"{case.split()[1]} {out}: folder {out.parent} is not writable" in line


def test_output_onto_a_folder_or_an_input_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = one_error(capsys, ["sim", "--duration", "0.1", "--out", str(tmp_path)])
    assert f"--out {tmp_path}: is a folder, not a file" in line
    rec = tmp_path / "rec.mcap"
    rec.write_bytes(b"a recording")
    line = one_error(capsys, ["calibrate", "--input", str(rec), "--out", str(rec)])
    assert f"--out {rec}: is the same file as --input {rec}" in line
    assert rec.read_bytes() == b"a recording"


def test_an_output_onto_a_session_or_model_file_names_the_option_exactly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An option with two input files (a session's session.json and tracks.npz, a
    model's model.json and model.npz) is named as given, without a stray space."""
    session = tmp_path / "s"
    session.mkdir()
    (session / "session.json").write_text("{}")
    (session / "tracks.npz").write_bytes(b"the session's tracks")
    cal = tmp_path / "c.json"
    cal.write_text("{}")
    out = tmp_path / "m"
    out.mkdir()
    (out / "model.npz").symlink_to(session / "tracks.npz")
    argv = ["train", "--session", str(session), "--calibration", str(cal), "--out", str(out)]
    line = one_error(capsys, [*argv, "--overwrite"])
    assert line == (
        f"tofcell: error: --out {out}/model.npz: is the same file as --session {session} "
        f"{session}/tracks.npz"
    )
    model = tmp_path / "model"
    model.mkdir()
    (model / "model.json").write_text("{}")
    (model / "model.npz").write_bytes(b"a model's arrays")
    res = tmp_path / "r.jsonl"
    res.symlink_to(model / "model.npz")
    line = one_error(capsys, ["replay", "x.mcap", "--model", str(model), "--results", str(res)])
    assert line == f"tofcell: error: --results {res}: is the same file as --model {model}/model.npz"
    assert (session / "tracks.npz").read_bytes() == b"the session's tracks"


def test_report_needs_an_image_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "report.txt"
    line = one_error(
        capsys,
        [
            "calibrate",
            "--input",
            MISSING_REC,
            "--out",
            str(tmp_path / "c.json"),
            "--report",
            str(report),
        ],
    )
    assert f"--report {report}: not an image file name" in line


def test_train_out_onto_a_file_is_refused_before_replaying(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    a.write_bytes(b"")
    b.write_bytes(b"")
    out = tmp_path / "model"
    out.write_text("not a model folder")
    argv = ["train", "--class", f"a={a}", "--class", f"b={b}", "--calibration", "missing.json"]
    line = one_error(capsys, [*argv, "--out", str(out)])
    assert f"--out {out}: is a file, not a folder" in line
    # a folder below a file cannot be created either
    line = one_error(capsys, [*argv, "--out", str(out / "sub")])
    assert f"--out {out / 'sub'}: {out} is a file, not a folder" in line
    # an existing folder (or a missing one) passes the check: the work starts
    # (and here stops at the missing calibration)
    (tmp_path / "old_model").mkdir()
    for ok in (tmp_path / "old_model", tmp_path / "new" / "model"):
        line = one_error(capsys, [*argv, "--out", str(ok)])
        assert "missing.json" in line


def test_train_help_says_what_happens_to_an_existing_model(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "holds a model, or the shipped model's folder, is refused unless --overwrite" in text
    assert "existing file is refused" in text


def test_evaluate_out_dir_below_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "f"
    f.write_text("")
    line = one_error(
        capsys,
        ["evaluate", "--class", "a=b", "--calibration", "c", "--model", "m", "--out-dir", f"{f}/d"],
    )
    assert f"--out-dir {f}/d: {f} is a file, not a folder" in line


def test_surface_degree_range(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = str(tmp_path / "c.json")
    for bad in ("-1", "7", "1000"):
        line = one_error(
            capsys, ["calibrate", "--input", MISSING_REC, "--surface-degree", bad, "--out", out]
        )
        assert f"--surface-degree {bad}: need 0 to 6" in line
    for good in ("0", "6"):  # accepted: the error is the missing input
        line = one_error(
            capsys, ["calibrate", "--input", MISSING_REC, "--surface-degree", good, "--out", out]
        )
        assert MISSING_REC in line
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    assert "0 (flat) to 6" in " ".join(capsys.readouterr().out.split())


# -- 2. values, URI parameters, contradictions ---------------------------------------------


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "--duration", "-1"], "--duration -1: need a finite number >= 0"),
        (["run", "--calibration-frames", "0"], "--calibration-frames 0: need >= 1"),
        (["run", "--average-frames", "-1"], "--average-frames -1: need >= 0"),
        (["sim", "--duration", "-1"], "--duration -1: need a finite number > 0"),
        (["sim", "--duration", "0"], "--duration 0: need a finite number > 0"),
        (["sim", "--scenario", "tools", "--count", "-1"], "--count -1: need >= 0"),
        (["sim", "--seed", "-1"], "--seed -1: need 0 to 18446744073709551615"),
        (["sim", "--duration", "0.001"], "--duration 0.001: shorter than one frame"),
    ],
)
def test_values_out_of_range_are_refused(
    argv: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if argv[0] == "run":  # a missing recording: today's code would stop there instead
        argv = [*argv, "--camera", f"replay://{MISSING_REC}", "--model", "default"]
    else:
        argv = [*argv, "--out", str(tmp_path / "x.mcap")]
    assert expected in one_error(capsys, argv)
    assert not (tmp_path / "x.mcap").exists()


def test_train_values_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["train", "--class", "a=x", "--calibration", "c", "--out", str(tmp_path / "m")]
    assert "--frame-step 0: need >= 1" in one_error(capsys, [*base, "--frame-step", "0"])
    assert "--seed -2: need >= 0" in one_error(capsys, [*base, "--seed", "-2"])
    for bad in ("zernike", "profile,profile", "profile,"):
        line = one_error(capsys, [*base, "--features", bad])
        assert f"--features {bad!r}: need one or more of laplacian, profile" in line


@pytest.mark.parametrize(
    ("uri", "unknown", "known"),
    [
        ("sim://default?sed=3", "sed", "count, endless, frames, kinds, realtime, seed"),
        ("replay://x.mcap?foo=1", "foo", "amplitude_topic, depth_topic, info_topic, realtime"),
        ("sim://empty?seed=1&b=2&a=1", "a, b", "count, endless, frames, kinds, realtime, seed"),
    ],
)
def test_unknown_uri_parameters_are_refused(uri: str, unknown: str, known: str) -> None:
    with pytest.raises(ConfigError) as e:
        open_camera(uri)
    assert f"unknown parameter{'s' if ',' in unknown else ''} {unknown} (known: {known})" in str(
        e.value
    )


@pytest.mark.parametrize("param", ["seed=-1", "frames=-1", "count=-3"])
def test_negative_sim_uri_numbers_are_refused(param: str) -> None:
    with pytest.raises(ConfigError, match=f"parameter {param.split('=')[0]}=.*need >= 0"):
        open_camera(f"sim://tools?{param}")


def test_unknown_uri_parameter_through_the_cli(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["run", "--camera", "sim://empty?sed=3&frames=1", "--model", "none"]
    line = one_error(capsys, argv, expect=78)
    assert "unknown parameter sed (known: count, endless, frames, kinds, realtime, seed)" in line


def test_contradictory_options_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = one_error(capsys, ["run", "--calibration", "missing.json", "--calibration-frames", "30"])
    assert "--calibration missing.json and --calibration-frames 30 exclude each other" in line
    # frames to average need a model to average for
    for argv in (
        ["replay", MISSING_REC, "--results", str(tmp_path / "r.jsonl"), "--model", "none"],
        ["run", "--camera", f"replay://{MISSING_REC}", "--model", "none"],
    ):
        line = one_error(capsys, [*argv, "--average-frames", "3"])
        assert "--average-frames 3: no model" in line


# -- 3. --version, -v anywhere, argparse's errors ------------------------------------------


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"tofcell {version('tofcell')}"


def test_verbose_before_or_after_the_command() -> None:
    p = build_parser()
    assert p.parse_args(["-v", "run"]).verbose is True
    assert p.parse_args(["run", "-v"]).verbose is True
    assert p.parse_args(
        ["replay", "r.mcap", "--calibration", "c", "--results", "o", "--verbose"]
    ).verbose
    assert p.parse_args(["run"]).verbose is False
    assert p.parse_args(["scenarios", "-v"]).verbose is True


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["run", "--duration", "x"], "argument --duration: invalid float value: 'x'"),
        (["run", "--nonsense"], "unrecognized arguments: --nonsense"),
        (["sim"], "the following arguments are required: --out"),
        ([], "the following arguments are required: command"),
    ],
)
def test_argparse_errors_are_one_line(
    argv: list[str], expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert expected in one_error(capsys, argv)


# -- 5. run's defaults from the environment (what the systemd unit relies on) --------------


def test_run_takes_its_defaults_from_the_environment(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    monkeypatch.setenv("TOFCELL_CAMERA", f"replay://{MISSING_REC}")
    monkeypatch.setenv("TOFCELL_MODEL", "")  # empty: the default, the shipped model
    line = one_error(capsys, ["run", "--duration", "1"])
    assert f"{MISSING_REC}: no such recording" in line
    assert re.search(r"model \S+default: classes 0 unknown, 1 box", caplog.text)
    monkeypatch.setenv("TOFCELL_MODEL", "/nonexistent/model")
    assert "/nonexistent/model" in one_error(capsys, ["run", "--duration", "1"], expect=78)
    monkeypatch.setenv("TOFCELL_CALIBRATION", "/nonexistent/calib.json")
    assert "/nonexistent/calib.json" in one_error(capsys, ["run", "--model", "none"], expect=78)
    # the command line wins over the environment
    line = one_error(
        capsys,
        [
            "run",
            "--camera",
            "replay:///elsewhere.mcap",
            "--calibration-frames",
            "5",
            "--model",
            "none",
        ],
    )
    assert "/elsewhere.mcap: no such recording" in line


@pytest.mark.parametrize("option", ["--model", "--camera", "--calibration"])
def test_empty_option_is_refused(option: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert f"{option} '': empty" in one_error(capsys, ["run", option, "", "--duration", "1"])


# -- 5. the systemd unit ----------------------------------------------------------------------


def read_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd unit file as section -> key -> values (keys may repeat, as Environment=)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in path.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path}: {line!r} before any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path}: {line!r} is not KEY=VALUE"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def unit_environment(service: dict[str, list[str]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for item in service.get("Environment", []):
        for word in shlex.split(item):
            k, _, v = word.partition("=")
            env[k] = v
    return env


def writable_under_protect_system_strict(service: dict[str, list[str]]) -> list[Path]:
    """What a ProtectSystem=strict service may write (systemd.exec(5)): its own
    State/Cache/Logs/Runtime directories, ReadWritePaths=, /tmp with PrivateTmp=."""
    roots = {
        "StateDirectory": "/var/lib",
        "CacheDirectory": "/var/cache",
        "LogsDirectory": "/var/log",
        "RuntimeDirectory": "/run",
    }
    out = []
    for key, root in roots.items():
        for value in service.get(key, []):
            out += [Path(root) / name for name in value.split()]
    for value in service.get("ReadWritePaths", []):
        out += [Path(p.lstrip("-+")) for p in value.split()]
    if service.get("PrivateTmp", ["no"])[-1] in ("yes", "true", "1"):
        out += [Path("/tmp"), Path("/var/tmp")]
    return out


def test_unit_writes_only_where_its_sandbox_lets_it() -> None:
    service = read_unit(UNIT)["Service"]
    assert service["ProtectSystem"] == ["strict"]
    env = unit_environment(service)
    writable = writable_under_protect_system_strict(service)
    assert "NUMBA_CACHE_DIR" in env, "numba's cache=True kernels need a writable cache"
    # every path the process writes: numba's cache, and the MCAP log's default folder
    # (log.dir, relative to the working directory); its log lines go to the journal
    for name in ("NUMBA_CACHE_DIR", "TMPDIR", "HOME", "XDG_CACHE_HOME"):
        if name in env:
            p = Path(env[name])
            assert any(p == w or w in p.parents for w in writable), (name, p, writable)
    from tofcell.app.sinks.mcaplog import LogSection

    (cwd,) = service["WorkingDirectory"]
    logs = Path(cwd) / LogSection().dir
    assert any(w in logs.parents for w in writable), (logs, writable)


def test_unit_command_line_names_no_variable() -> None:
    """A missing environment file must not turn ``--model ${TOFCELL_MODEL}`` into
    ``--model ''``: the options come from the environment inside ``tofcell run``."""
    service = read_unit(UNIT)["Service"]
    (exec_start,) = service["ExecStart"]
    assert "$" not in exec_start
    assert all(f.startswith("-") for f in service.get("EnvironmentFile", [])), "optional"


def test_env_example_sets_what_run_reads(capsys: pytest.CaptureFixture[str]) -> None:
    lines = ENV_EXAMPLE.read_text(encoding="utf-8").splitlines()
    names = [x.split("=", 1)[0] for x in lines if x.strip() and not x.startswith("#")]
    # the installed file names the configuration; the options' variables are there,
    # commented out, for the cell that needs them
    assert names == ["TOFCELL_CONFIG"]
    names += [x[1:].split("=", 1)[0] for x in lines if re.match(r"#TOFCELL_\w+=", x)]
    assert names == ["TOFCELL_CONFIG", "TOFCELL_CAMERA", "TOFCELL_CALIBRATION", "TOFCELL_MODEL"]
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    help_text = capsys.readouterr().out
    for name in names:
        assert f"${name}" in help_text


def expand(word: str, env: dict[str, str]) -> str:
    """systemd's ``${NAME}`` in ExecStart (unset: empty)."""
    return re.sub(r"\$\{(\w+)\}", lambda m: env.get(m.group(1), ""), word)


def test_unit_starts_and_runs_without_its_environment_file(tmp_path: Path) -> None:
    """The unit's ExecStart with this venv's ``tofcell``, an empty environment but the
    unit's own Environment= lines, no environment file (only the camera overridden to a
    short simulated run) and NUMBA_CACHE_DIR in a fresh folder: it calibrates, runs
    with the shipped model, and numba writes its cache where the unit says."""
    service = read_unit(UNIT)["Service"]
    env = unit_environment(service)
    cache = tmp_path / "cache"
    cache.mkdir()
    env["NUMBA_CACHE_DIR"] = str(cache)
    env["TOFCELL_CAMERA"] = "sim://empty?seed=1&frames=22"
    (exec_start,) = service["ExecStart"]
    argv = [expand(w, env) for w in shlex.split(exec_start)]
    tofcell = Path(sys.executable).parent / "tofcell"
    assert tofcell.exists() or shutil.which("tofcell")
    argv[0] = str(tofcell) if tofcell.exists() else str(shutil.which("tofcell"))
    proc = subprocess.run(
        argv, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600, check=False
    )
    # exit status 0: frames were processed (the shipped model loaded, as no
    # environment file named one)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "no locator available" not in proc.stderr
    assert any(cache.rglob("*.nbi")), "numba wrote no cache index into NUMBA_CACHE_DIR"


# -- 4. git ignores what the README's examples write ---------------------------------------


def readme_outputs() -> list[str]:
    """The files the README's example commands write (--out, --results, --report) and
    evaluate's PNGs."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    names = re.findall(r"--(?:out|results|report) (\S+)", text.split("Example, from a fresh")[1])
    return sorted({*names, "confusion.png", "features.png"})


def test_gitignore_covers_the_readme_examples() -> None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git work tree")
    names = [*readme_outputs(), "build/teach/empty.mcap"]
    assert {"empty.mcap", "calib.json", "calib.png", "boxes.jsonl"} <= set(names)
    proc = subprocess.run(
        [
            "git",
            "-C",
            str(ROOT),
            "check-ignore",
            "--no-index",
            "--verbose",
            "--non-matching",
            *names,
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    not_ignored = [
        line.split("\t")[-1] for line in proc.stdout.splitlines() if line.startswith("::")
    ]
    assert not not_ignored, f"not in .gitignore: {not_ignored}"
    # and no file of the repository (the shipped model, docs) is ignored by them
    tracked = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "--cached", "--ignored", "--exclude-standard"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert tracked.stdout == ""
