"""Issue 17, must show: random paths for every input and output option of the commands.

Each example draws a command and, for each of its path options, one kind of path:
an existing file (a valid input, or an old output), a missing one (in an existing
folder or not), the twins of ``/dev/null`` and ``/dev/full`` (made with ``mknod`` in
the example's own folder, so that a regression cannot replace the machine's), a FIFO
with or without a reader (outputs only: reading a FIFO blocks), a read-only file, a
symlink to a file, a dangling symlink, a symlink to itself, a folder, and for an
output the very file of one of the command's inputs (by its name, a symlink or a
hard link). The command runs in this process (``tofcell.app.cli.main``) and must:

- end with exit status 0, 1 or 2, never an exception (a traceback);
- say why when it fails: its last stderr line is ``tofcell: error: ...``;
- change no input (every file's SHA-256 before and after), leave every special file
  special and every symlink a symlink, leave no temporary file behind;
- when it fails, change no file at all; when it succeeds, change only its outputs.

The commands are kept cheap: a 2 s recording of a 320 x 240 cell made once.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import select
import shutil
import stat
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tofcell.app.cli import main

CELL = """
name = "fuzz-cell"
fps = 15.0
duration_s = 2.0

[camera]
width = 320
height = 240
fx = 262.5
fy = 262.5
cx = 159.5
cy = 119.5
"""

NULL_DEV = os.makedev(1, 3)
FULL_DEV = os.makedev(1, 7)
#: what an existing output holds before the command runs
OLD = b"an old output\n"

KINDS_IN = ("existing", "missing", "nofolder", "null", "full", "readonly", "symlink")
KINDS_IN += ("dangling", "loop", "dir")
KINDS_OUT = (*KINDS_IN, "fifo", "fifo_noreader", "same", "same_symlink", "same_hardlink")
#: an input is valid (existing, read-only, a symlink to it) half the time, so that
#: enough commands get as far as writing their outputs
VALID_IN = ("existing", "readonly", "symlink")


@dataclass(frozen=True)
class Opt:
    """A path option: its flag ("" for a positional), the kind of file it takes, and
    whether the command writes it."""

    flag: str
    kind: str  # rec | cal | toml | scenario | uri | any (outputs)
    output: bool = False
    suffix: str = ""


COMMANDS: dict[str, tuple[list[str], list[Opt]]] = {
    "sim": (
        ["sim", "--duration", "0.2", "--seed", "3"],
        [Opt("--scenario", "scenario"), Opt("--out", "any", True, ".mcap")],
    ),
    "calibrate": (
        ["calibrate", "--frames", "0:20"],
        [
            Opt("--input", "rec"),
            Opt("--config", "toml"),
            Opt("--out", "any", True, ".json"),
            Opt("--report", "any", True, ".png"),
        ],
    ),
    "replay": (
        ["replay"],
        [
            Opt("", "rec"),
            Opt("--calibration", "cal"),
            Opt("--config", "toml"),
            Opt("--results", "any", True, ".jsonl"),
        ],
    ),
    "run": (
        ["run", "--no-modbus", "--no-log", "--model", "none"],
        [
            Opt("--camera", "uri"),
            Opt("--calibration", "cal"),
            Opt("--config", "toml"),
            Opt("--results", "any", True, ".jsonl"),
        ],
    ),
    "inspect": (["inspect"], [Opt("", "rec"), Opt("--csv", "any", True, ".csv")]),
    "recover": (["recover"], [Opt("", "rec"), Opt("--out", "any", True, ".mcap")]),
}


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The valid inputs, made once: a recording, its calibration, a configuration."""
    d = tmp_path_factory.mktemp("fuzz-world")
    (d / "cell.toml").write_text(CELL)
    rec, cal = d / "rec.mcap", d / "calib.json"
    assert main(["sim", "--scenario", str(d / "cell.toml"), "--seed", "1", "--out", str(rec)]) == 0
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal)]) == 0
    (d / "config.toml").write_text("[calibration]\nframes = 20\n")
    return {"rec": rec, "cal": cal, "toml": d / "config.toml", "scenario": d / "cell.toml"}


def sha(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def snapshot(root: Path) -> dict[str, tuple[str, str]]:
    """Every entry under ``root``: its type, and for a regular file its SHA-256 (for a
    symlink its target)."""
    out: dict[str, tuple[str, str]] = {}
    for p in sorted(root.rglob("*")):
        st_ = p.lstat()
        if stat.S_ISLNK(st_.st_mode):
            out[str(p)] = ("link", os.readlink(p))
        elif stat.S_ISREG(st_.st_mode):
            out[str(p)] = ("file", sha(p))
        elif stat.S_ISDIR(st_.st_mode):
            out[str(p)] = ("dir", "")
        else:
            out[str(p)] = ("special", str(stat.S_IFMT(st_.st_mode)))
    return out


@contextlib.contextmanager
def drained(fifo: Path) -> Iterator[None]:
    """A reader on ``fifo`` that drains it until the end of the block (opened
    read-write, which Linux allows without blocking; a thread empties the pipe so
    that a writer never waits on a full one)."""
    fd = os.open(fifo, os.O_RDWR | os.O_NONBLOCK)
    stop = threading.Event()

    def drain() -> None:
        while not stop.is_set():
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(fd, 1 << 16)

    t = threading.Thread(target=drain, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join(10)
        os.close(fd)


def make_input(d: Path, name: str, kind: str, src: Path) -> Path:
    """A path of ``kind`` for an input whose valid content is ``src``."""
    p = d / name
    if kind == "existing":
        _copy(src, p)
    elif kind == "missing":
        pass
    elif kind == "nofolder":
        p = d / "no-such-folder" / name
    elif kind in ("null", "full"):
        os.mknod(p, stat.S_IFCHR | 0o666, NULL_DEV if kind == "null" else FULL_DEV)
    elif kind == "readonly":
        _copy(src, p)
        p.chmod(0o444)
    elif kind == "symlink":
        (d / "real").mkdir(exist_ok=True)
        _copy(src, d / "real" / name)
        p.symlink_to(d / "real" / name)
    elif kind == "dangling":
        p.symlink_to(d / "gone" / name)
    elif kind == "loop":
        p.symlink_to(p)
    elif kind == "dir":
        p.mkdir()
    else:
        raise AssertionError(kind)
    return p


def _copy(src: Path, dst: Path) -> None:
    if src.stat().st_size > 1_000_000:
        os.link(src, dst)  # a big recording: the same inode, checked all the same
    else:
        shutil.copyfile(src, dst)


def make_output(d: Path, name: str, kind: str, inputs: list[Path]) -> Path:
    p = d / name
    if kind in ("existing", "readonly", "symlink"):
        target = p
        if kind == "symlink":
            (d / "real").mkdir(exist_ok=True)
            target = d / "real" / name
            p.symlink_to(target)
        target.write_bytes(OLD)
        if kind == "readonly":
            p.chmod(0o444)
        return p
    if kind == "fifo" or kind == "fifo_noreader":
        os.mkfifo(p)
        return p
    if kind.startswith("same"):
        real = [i for i in inputs if i.is_file() and not i.is_symlink()]
        if not real:
            return make_input(d, name, "missing", Path())
        victim = real[0]
        if kind == "same":
            return victim
        if kind == "same_symlink":
            p.symlink_to(victim)
        else:
            os.link(victim, p)
        return p
    return make_input(d, name, kind, Path())


def call(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse
        code = int(e.code or 0)
    return code, capsys.readouterr().err.strip().splitlines()


@settings(
    max_examples=150,
    deadline=None,
    derandomize=True,  # the same examples every run (deterministic, as the suite is)
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_no_traceback_no_input_changed_no_output_lost(
    data: st.DataObject, world: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    if os.geteuid() != 0:
        pytest.skip("device node twins need mknod (root)")
    command = data.draw(st.sampled_from(sorted(COMMANDS)), label="command")
    base, opts = COMMANDS[command]
    with tempfile.TemporaryDirectory(prefix="tofcell-fuzz-") as tmp:
        d = Path(tmp)
        argv = list(base)
        inputs: list[Path] = []
        outputs: list[Path] = []
        fifos: list[Path] = []
        for i, o in enumerate(opts):
            if not o.output:
                kind = data.draw(
                    st.one_of(st.sampled_from(VALID_IN), st.sampled_from(KINDS_IN)),
                    label=o.flag or "input",
                )
                src_kind = "rec" if o.kind == "uri" else o.kind
                p = make_input(d, f"in{i}{world[src_kind].suffix}", kind, world[src_kind])
                inputs.append(p)
                value = f"replay://{p}" if o.kind == "uri" else str(p)
            else:
                kind = data.draw(st.sampled_from(KINDS_OUT), label=o.flag)
                p = make_output(d, f"out{i}{o.suffix}", kind, inputs)
                outputs.append(p)
                if kind == "fifo":
                    fifos.append(p)
                value = str(p)
            argv += [o.flag, value] if o.flag else [value]
        before = snapshot(d)
        with contextlib.ExitStack() as stack:
            for f in fifos:
                stack.enter_context(drained(f))
            code, err = call(argv, capsys)
        after = snapshot(d)
        event(f"{command} exit {code}")
        assert code in (0, 1, 2) or (command == "run" and code == 78), (argv, err)  # 78: EX_CONFIG
        if code != 0:
            assert err and err[-1].startswith("tofcell: error: "), (argv, err)
        assert not any("Traceback" in line for line in err), (argv, err)
        assert not [p for p in after if p.endswith(".tmp")], (argv, after)
        # what the command may change: its outputs (their final targets), when it succeeded
        allowed = (
            {os.path.realpath(p) for p in outputs} | {str(p) for p in outputs}
            if code == 0
            else set()
        )
        input_files = {os.path.realpath(p) for p in inputs}
        for path, (typ, digest) in before.items():
            now = after.get(path)
            if typ == "special":
                assert now == (typ, digest), (argv, path, "a special file was replaced")
            elif typ == "link":
                assert now == (typ, digest), (argv, path, "a symlink was replaced")
            elif now != (typ, digest):
                assert path in allowed and os.path.realpath(path) not in input_files, (
                    argv,
                    code,
                    err,
                    path,
                    "changed",
                )
        for path in set(after) - set(before):
            assert path in allowed, (argv, code, err, path, "created")
