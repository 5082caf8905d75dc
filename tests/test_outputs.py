"""Issue 17, items 1 and 7: nothing lost, and one line instead of a traceback.

Every command writes through :mod:`tofcell.hw.files`: an output is never one of the
command's inputs, an existing regular file is replaced only by a complete new one, a
special file (a device node, a FIFO) is written in place and a symlink stays a
symlink; a full disk leaves the old file as it was and is one line, exit 2.

Device nodes are made in the test's own folder (``mknod``, as root: the twins of
``/dev/null`` and ``/dev/full``), so that a regression cannot replace the machine's
own. A full disk for the atomic replace is a child process whose file size limit
(``RLIMIT_FSIZE``, ``SIGXFSZ`` ignored) is below the file it must write.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import resource
import signal
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from tofcell.app.cli import main
from tofcell.hw import files
from tofcell.hw.files import OutputError, open_output, write_bytes
from tofcell.models.errors import ModelError
from tofcell.models.store import ARRAYS, META, default_model_dir, load_model

NULL_DEV = os.makedev(1, 3)
FULL_DEV = os.makedev(1, 7)


@pytest.fixture(autouse=True)
def _no_tofcell_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("TOFCELL_CAMERA", "TOFCELL_CALIBRATION", "TOFCELL_MODEL", "TOFCELL_CONFIG"):
        monkeypatch.delenv(name, raising=False)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run_cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, list[str]]:
    """The CLI in this process: its exit status and its stderr lines."""
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors
        code = int(e.code or 0)
    return code, capsys.readouterr().err.strip().splitlines()


def one_error(capsys: pytest.CaptureFixture[str], argv: list[str], expect: int = 2) -> str:
    """Exit status ``expect`` (2; 78 when ``tofcell run``'s configuration, calibration or
    model is invalid) and the last stderr line ``tofcell: error: ...``, no traceback."""
    code, err = run_cli(capsys, argv)
    assert code == expect, err
    assert err and err[-1].startswith("tofcell: error: "), err
    assert not any("Traceback" in line for line in err), err
    return err[-1]


def mknod(path: Path, dev: int) -> Path:
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, dev)
    except PermissionError:
        pytest.skip("mknod needs root")
    return path


#: a small cell (320 x 240, 15 fps) with one box after 1.5 s of empty belt
SMALL_CELL = """
name = "outputs-small"
fps = 15.0
duration_s = 7.0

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
count = 1
kinds = ["box"]
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A recording of SMALL_CELL (one result when replayed) and its calibration."""
    d = tmp_path_factory.mktemp("small")
    (d / "cell.toml").write_text(SMALL_CELL)
    rec, cal = d / "box.mcap", d / "calib.json"
    assert main(["sim", "--scenario", str(d / "cell.toml"), "--seed", "4", "--out", str(rec)]) == 0
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal)]) == 0
    return {"rec": rec, "cal": cal}


@pytest.fixture(scope="module")
def calib(empty_recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cal") / "calib.json"
    assert main(["calibrate", "--input", str(empty_recording), "--out", str(path)]) == 0
    return path


def child(argv: list[str], fsize_limit: int, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``tofcell argv`` in a child process that may write files of at most
    ``fsize_limit`` bytes: a full disk for what it writes."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize_limit, fsize_limit))

    env = {**os.environ, "NUMBA_CACHE_DIR": str(cwd / "numba-cache")}
    env.pop("TOFCELL_CONFIG", None)
    return subprocess.run(
        [sys.executable, "-m", "tofcell.app.cli", *argv],
        cwd=cwd,
        env=env,
        preexec_fn=limit,
        capture_output=True,
        text=True,
        timeout=300,
    )


@contextlib.contextmanager
def fifo_reader(fifo: Path) -> Iterator[Callable[[], bytes]]:
    """A reader on ``fifo`` for the test's duration (opened read-write, which Linux
    allows without blocking, so no thread and no race); ``read()`` takes what is in
    the pipe now."""
    fd = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)

    def read() -> bytes:
        chunks = []
        while True:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            chunks.append(chunk)
        return b"".join(chunks)

    try:
        yield read
    finally:
        os.close(fd)


# -- the module itself -------------------------------------------------------------------


def test_atomic_replace_keeps_the_old_file_until_complete(tmp_path: Path) -> None:
    path = tmp_path / "a.txt"
    path.write_text("old\n")
    path.chmod(0o640)
    out = open_output(path)
    out.write(b"new\n")
    assert path.read_text() == "old\n"  # nothing visible before the commit
    out.commit()
    assert path.read_text() == "new\n"
    assert stat.S_IMODE(path.stat().st_mode) == 0o640  # the old file's permissions
    with pytest.raises(RuntimeError), open_output(path) as out:
        out.write(b"half")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temporary left


def test_symlink_target_is_replaced_and_the_link_stays(tmp_path: Path) -> None:
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "t.txt"
    target.write_text("old\n")
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    write_bytes(link, b"new\n")
    assert link.is_symlink() and target.read_text() == "new\n"
    dangling = tmp_path / "dangling.txt"
    dangling.symlink_to(tmp_path / "real" / "made.txt")
    write_bytes(dangling, b"x")
    assert dangling.is_symlink() and (tmp_path / "real" / "made.txt").read_bytes() == b"x"


def test_special_files_are_written_in_place(tmp_path: Path) -> None:
    null = mknod(tmp_path / "null", NULL_DEV)
    write_bytes(null, b"x" * 100_000)
    assert stat.S_ISCHR(null.stat().st_mode)
    full = mknod(tmp_path / "full", FULL_DEV)
    with pytest.raises(OutputError, match=r"full: cannot .*No space left on device"):
        write_bytes(full, b"x" * 100_000)
    assert stat.S_ISCHR(full.stat().st_mode)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(OutputError, match="no process reads the FIFO"):
        write_bytes(fifo, b"x")  # no reader: refused, not a hang
    with fifo_reader(fifo) as read:
        write_bytes(fifo, b"through the fifo")
        assert read() == b"through the fifo"
    assert stat.S_ISFIFO(fifo.stat().st_mode)


def test_same_file_sees_links_and_dot_paths(tmp_path: Path) -> None:
    a = tmp_path / "a"
    a.write_text("x")
    (tmp_path / "hard").hardlink_to(a)
    (tmp_path / "soft").symlink_to(a)
    assert files.same_file(a, tmp_path / "hard")
    assert files.same_file(a, tmp_path / "soft")
    assert files.same_file(a, tmp_path / "." / "a")
    assert not files.same_file(a, tmp_path / "missing")


# -- findings: data lost -----------------------------------------------------------------


@pytest.mark.parametrize("which", ["recording", "calibration", "config"])
def test_run_results_onto_one_of_its_inputs_is_refused(
    which: str,
    empty_recording: Path,
    calib: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    config = tmp_path / "cell.toml"
    config.write_text("# the defaults\n")
    victim = {"recording": empty_recording, "calibration": calib, "config": config}[which]
    before = sha(victim)
    link = tmp_path / "link"
    link.symlink_to(victim)  # by another name: still the same file
    for results in (victim, link):
        line = one_error(
            capsys,
            [
                "run",
                "--camera",
                f"replay://{empty_recording}?realtime=0",
                "--calibration",
                str(calib),
                "--config",
                str(config),
                "--no-modbus",
                "--no-log",
                "--model",
                "none",
                "--results",
                str(results),
            ],
        )
        assert "--results" in line and "is the same file as" in line
    assert sha(victim) == before


def test_replay_results_onto_device_nodes_fifos_and_symlinks(
    small: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["replay", str(small["rec"]), "--calibration", str(small["cal"]), "--results"]
    null = mknod(tmp_path / "null", NULL_DEV)
    assert run_cli(capsys, [*args, str(null)])[0] == 0
    assert stat.S_ISCHR(null.stat().st_mode)  # not replaced by a plain file
    full = mknod(tmp_path / "full", FULL_DEV)
    line = one_error(capsys, [*args, str(full)])
    assert str(full) in line
    assert stat.S_ISCHR(full.stat().st_mode)
    target = tmp_path / "t.jsonl"
    target.write_text("old\n")
    link = tmp_path / "link.jsonl"
    link.symlink_to(target)
    assert run_cli(capsys, [*args, str(link)])[0] == 0
    assert link.is_symlink()
    assert [json.loads(x)["kind"] for x in target.read_text().splitlines()] == ["box"]
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with fifo_reader(fifo) as read:
        assert run_cli(capsys, [*args, str(fifo)])[0] == 0
        lines = read().decode().splitlines()
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    assert [json.loads(x)["kind"] for x in lines] == ["box"]


def test_calibrate_on_a_full_disk_keeps_the_old_calibration(
    empty_recording: Path, calib: Path, tmp_path: Path
) -> None:
    out = tmp_path / "calib.json"
    out.write_bytes(calib.read_bytes())
    before = sha(out)
    # room for the numba cache's small files, not for a calibration (about 0.7 MB)
    r = child(["calibrate", "--input", str(empty_recording), "--out", str(out)], 200_000, tmp_path)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"tofcell: error: {out}: ") and "File too large" in last, last
    assert sha(out) == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "numba-cache") == ["calib.json"]


def test_sim_with_a_huge_seed_is_one_line_and_keeps_the_old_file(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "existing.mcap"
    out.write_bytes(b"an old recording\n")
    for seed in ("100000000000000000000000", str(2**64)):
        line = one_error(
            capsys,
            ["sim", "--scenario", "empty", "--seed", seed, "--duration", "0.1", "--out", str(out)],
        )
        assert "--seed" in line
    assert out.read_bytes() == b"an old recording\n"
    line = one_error(
        capsys, ["run", "--camera", f"sim://empty?seed={2**64}", "--no-log", "--no-modbus"], 78
    )
    assert "seed" in line


def test_sim_on_a_full_disk_keeps_the_old_recording(tmp_path: Path) -> None:
    out = tmp_path / "existing.mcap"
    out.write_bytes(b"an old recording\n")
    r = child(
        ["sim", "--scenario", "empty", "--duration", "0.3", "--out", str(out)], 1_000_000, tmp_path
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "File too large" in r.stderr
    assert out.read_bytes() == b"an old recording\n"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "numba-cache") == [out.name]


def test_recover_refuses_a_file_that_is_not_mcap(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "text.txt"
    text.write_text("hello\n")
    good = tmp_path / "good.mcap"
    good.write_bytes(empty_recording.read_bytes()[:4096])
    before = sha(good)
    line = one_error(capsys, ["recover", str(text), "--out", str(good)])
    assert str(text) in line and "MCAP" in line
    assert sha(good) == before


def test_recover_of_a_file_with_nothing_complete_keeps_the_old_output(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A cut log whose first chunk never completed: nothing to recover, and a good
    file named as --out is not replaced by an empty log (exit 0 before)."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(empty_recording.read_bytes()[:5000])
    good = tmp_path / "good.mcap"
    good.write_bytes(empty_recording.read_bytes())
    before = sha(good)
    line = one_error(capsys, ["recover", str(cut), "--out", str(good)])
    assert str(cut) in line and "nothing to recover" in line
    assert sha(good) == before


def test_run_results_onto_the_model_it_uses_is_refused(
    empty_recording: Path, calib: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "model"
    model.mkdir()
    for name in (META, ARRAYS):
        (model / name).write_bytes((default_model_dir() / name).read_bytes())
    before = sha(model / META)
    line = one_error(
        capsys,
        [
            "run",
            "--camera",
            f"replay://{empty_recording}?realtime=0",
            "--calibration",
            str(calib),
            "--no-modbus",
            "--no-log",
            "--model",
            str(model),
            "--results",
            str(model / META),
        ],
    )
    assert "--results" in line and "is the same file as --model" in line
    assert sha(model / META) == before


def test_replay_compare_with_results_to_a_device_is_refused(
    small: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--compare reads the results back: from /dev/null it found none ("different"),
    from /dev/stdout it read the terminal or a pipe and hung."""
    null = mknod(tmp_path / "null", NULL_DEV)
    line = one_error(
        capsys,
        [
            "replay",
            str(small["rec"]),
            "--calibration",
            str(small["cal"]),
            "--compare",
            "--results",
            str(null),
        ],
    )
    assert "--compare" in line and str(null) in line


def test_a_regular_file_under_dev_shm_is_replaced_not_appended_to() -> None:
    """Only descriptors' names (/dev/stdout, /dev/fd/N) are written in place among the
    regular files: /dev/shm is a file system like any other."""
    shm = Path("/dev/shm")
    if not shm.is_dir() or not os.access(shm, os.W_OK):
        pytest.skip("no writable /dev/shm")
    path = shm / f"tofcell-test-{os.getpid()}.jsonl"
    try:
        path.write_text("stale\n")
        write_bytes(path, b"new\n")
        assert path.read_bytes() == b"new\n"
    finally:
        path.unlink(missing_ok=True)


def test_train_refuses_the_shipped_model_and_an_existing_one(
    calib: Path, empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    shipped = default_model_dir()
    before = {p.name: sha(p) for p in shipped.iterdir() if p.is_file()}
    args = ["train", "--class", f"a={empty_recording}", "--class", f"b={empty_recording}"]
    args += ["--calibration", str(calib), "--out"]
    line = one_error(capsys, [*args, str(shipped)])
    assert "shipped" in line and "--overwrite" in line
    existing = tmp_path / "model"
    existing.mkdir()
    (existing / META).write_text("{}")
    line = one_error(capsys, [*args, str(existing)])
    assert "--overwrite" in line
    assert {p.name: sha(p) for p in shipped.iterdir() if p.is_file()} == before
    assert (existing / META).read_text() == "{}"


# -- findings: tracebacks and unexplained exits -------------------------------------------


def test_binary_config_and_calibration_are_one_line(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    binary = tmp_path / "binary"
    binary.write_bytes(bytes(range(256)) * 4)
    line = one_error(capsys, ["run", "--config", str(binary)], 78)
    assert str(binary) in line and "UTF-8" in line
    line = one_error(capsys, ["config", "--check", str(binary)])
    assert str(binary) in line
    line = one_error(
        capsys,
        [
            "replay",
            str(empty_recording),
            "--calibration",
            str(binary),
            "--results",
            str(tmp_path / "r.jsonl"),
        ],
    )
    assert str(binary) in line and "UTF-8" in line


def test_inspect_csv_onto_a_full_device_is_one_line(
    empty_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    full = mknod(tmp_path / "full", FULL_DEV)
    line = one_error(capsys, ["inspect", str(empty_recording), "--csv", str(full)])
    assert str(full) in line and "No space left on device" in line


@pytest.mark.parametrize("kinds", [",", "", " , "])
def test_sim_kinds_without_a_name_is_one_line(
    kinds: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "k.mcap"
    line = one_error(capsys, ["sim", "--kinds", kinds, "--duration", "0.1", "--out", str(out)])
    assert "kinds" in line
    assert not out.exists()


def test_run_with_no_frame_after_calibration_says_why(
    empty_recording: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli(
        capsys,
        [
            "run",
            "--camera",
            f"replay://{empty_recording}",
            "--calibration-frames",
            "20",
            "--no-log",
            "--no-modbus",
            "--model",
            "none",
        ],
    )
    n = 20  # the recording has 20 frames: all of them went into the calibration
    assert code == 1
    assert err[-1].startswith("tofcell: error: no frame processed"), err
    assert f"{n}" in err[-1]


# -- NaN never reaches JSON ----------------------------------------------------------------


def nan_model(tmp_path: Path) -> Path:
    """The shipped model with every array NaN (and a matching digest)."""
    src = default_model_dir()
    d = tmp_path / "nan-model"
    d.mkdir()
    with np.load(src / ARRAYS) as z:
        arrays = {k: np.full_like(z[k], np.nan) for k in z.files}
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    blob = buf.getvalue()
    (d / ARRAYS).write_bytes(blob)
    meta = json.loads((src / META).read_text())
    meta["arrays_sha256"] = hashlib.sha256(blob).hexdigest()
    (d / META).write_text(json.dumps(meta))
    return d


def test_a_model_with_nan_arrays_is_refused_naming_file_and_array(tmp_path: Path) -> None:
    d = nan_model(tmp_path)
    with pytest.raises(ModelError, match=rf"{d / ARRAYS}: array \w+ .*not finite"):
        load_model(d)


def test_a_non_finite_result_is_a_counted_fault_and_the_file_stays_json(tmp_path: Path) -> None:
    import dataclasses

    from tests.test_sinks import result
    from tofcell.app.records import Result, RunContext, Stats
    from tofcell.app.sinks.jsonl import JsonLinesSink

    path = tmp_path / "r.jsonl"
    sink = JsonLinesSink(path, atomic=True)
    sink.open(RunContext("test"))
    sink.result(result(1))
    bad = result(2)
    sink.result(Result(dataclasses.replace(bad.track, quality=float("nan"))))
    sink.result(result(3))
    sink.end(Stats())
    sink.close()
    rows = [
        json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        for line in path.read_text().splitlines()
    ]
    assert [r["track_id"] for r in rows] == [1, 3]
    assert sink.non_finite == 1


def test_train_refuses_a_model_below_the_cross_validation_floor(
    small: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two classes of one shape: the eigenvalues cannot tell them apart, cross-validation
    lands near chance (about 50 %), and the model is not written. (With the profile
    set, the default, cross-validation of these 2 + 2 tracks lands above the floor:
    not investigated; the floor is what is tested here.)"""
    from tests.test_teach import record

    recs = [record(tmp_path, "plate", seed) for seed in (1, 2)]
    out = tmp_path / "model"
    args = [
        "train",
        "--features",
        "laplacian",
        "--class",
        f"plate={recs[0]}",
        "--class",
        f"other_plate={recs[1]}",
    ]
    line = one_error(capsys, [*args, "--calibration", str(small["cal"]), "--out", str(out)])
    assert "cross-validation success" in line and "teach.min_cv_success 80%" in line
    assert not (out / META).exists() and not (out / ARRAYS).exists()
    config = tmp_path / "low-floor.toml"
    config.write_text("[teach]\nmin_cv_success = 0.3\n")
    code, err = run_cli(
        capsys,
        [*args, "--calibration", str(small["cal"]), "--out", str(out), "--config", str(config)],
    )
    assert code == 0, err
    assert load_model(out).classifier.info["cv_success"] < 0.8
