"""The terminal view of ``tofcell run`` in a real terminal (tmux: a pseudo-terminal
and a screen to read back): the screen shows the frame rate and the results; Ctrl-C
ends the run with the terminal restored (alternate screen left, cursor shown, the
log lines in the scrollback). With stderr not a terminal (the journal): plain log
lines, no escapes."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from tofcell.app.cell import calibrate_from_camera
from tofcell.app.config import CalibrationSection
from tofcell.hw.camera import open_camera

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"
TMUX = shutil.which("tmux")
TOFCELL = str(Path(sys.executable).with_name("tofcell"))


@pytest.fixture(scope="module")
def calibration_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cal") / "cal.json"
    with open_camera(f"sim://{SCENARIO}?seed=4&frames=20") as cam:
        calibrate_from_camera(cam, CalibrationSection()).save(path)
    return path


def wait_for(what: Callable[[], bool], timeout_s: float, said: Callable[[], str]) -> None:
    t_end = time.monotonic() + timeout_s
    while not what():
        if time.monotonic() > t_end:
            raise AssertionError(said())
        time.sleep(0.2)


@pytest.mark.skipif(TMUX is None, reason="no tmux here (CI installs it)")
def test_the_view_shows_frame_rate_and_results_and_ctrl_c_restores_the_terminal(
    calibration_file: Path, tmp_path: Path
) -> None:
    assert TMUX is not None
    sock = f"tofcell-test-{tmp_path.name}"

    def tmux(*args: str) -> str:
        done = subprocess.run([TMUX, "-L", sock, *args], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return done.stdout

    # 600 frames: the three objects pass in the first 180, then the belt runs empty
    uri = f"sim://{SCENARIO}?seed=4&realtime=1&frames=600"
    cmd = (
        f"cd {tmp_path} && TERM=xterm {TOFCELL} run --camera '{uri}' --calibration "
        f"{calibration_file} --no-modbus --no-log; echo EXIT=$?; sleep 600"
    )
    tmux("new-session", "-d", "-x", "130", "-y", "40", cmd)
    try:
        screen = lambda: tmux("capture-pane", "-p")  # noqa: E731
        fps = re.compile(r"frame \d+ +(\d+\.\d) fps +latency +\d+\.\d ms")
        result = re.compile(r"^ +1 +box +box \(0\.\d+\) +\d+\.\d x +\d+\.\d x +\d+\.\d mm", re.M)
        wait_for(
            lambda: (
                bool(result.search(screen())) and tmux("display", "-p", "#{alternate_on}") == "1\n"
            ),
            90.0,
            screen,
        )
        shown = screen()
        m = fps.search(shown)
        assert m and float(m.group(1)) > 5.0, shown  # 15 fps camera
        assert "objects in view" in shown and "last results" in shown, shown
        assert "\nlog\n" in shown and "object 1: box" in shown, shown  # the log pane
        # the log lines go into the pane only: none scrolls over the screen
        assert shown.count("tofcell run ") == 1, shown
        assert not re.search(r"INFO +frame +\d+ +\d+\.\d fps", shown), shown
        tmux("send-keys", "C-c")
        wait_for(lambda: "EXIT=" in screen(), 60.0, screen)
        after = screen()
        assert "EXIT=0" in after, after
        assert tmux("display", "-p", "#{alternate_on} #{cursor_flag}") == "0 1\n", after
        # the run's lines are in the scrollback: the results and the summary
        assert "object 1: box" in after and "stopped after" in after, after
    finally:
        subprocess.run([TMUX, "-L", sock, "kill-server"], capture_output=True)


def test_plain_log_lines_when_stderr_is_not_a_terminal(
    calibration_file: Path, tmp_path: Path
) -> None:
    done = subprocess.run(
        [
            TOFCELL,
            "run",
            "--camera",
            f"sim://{SCENARIO}?seed=4&realtime=1",
            "--calibration",
            str(calibration_file),
            "--no-modbus",
            "--no-log",
            "--duration",
            "4",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PATH": "/usr/bin:/bin", "TERM": "xterm", "HOME": str(tmp_path)},
    )
    assert done.returncode == 0, done.stderr
    assert "\x1b[" not in done.stderr, done.stderr  # no escapes for the journal
    assert re.search(r"INFO +frame +\d+ +\d+\.\d fps", done.stderr), done.stderr
    assert "stopped after" in done.stderr, done.stderr
