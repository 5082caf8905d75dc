"""The technician's status page, served by the cell while it runs: its JSON and images
with a plain HTTP client, the page itself in headless Chromium (Debian's, driven by
its command line: it loads, updates, and a screenshot shows the objects' boxes), the
token of its one button, and a client that never reads while the loop runs."""

from __future__ import annotations

import json
import re
import shutil
import socket
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.conftest import ANY_PORT, NO_LOG
from tofcell.app.cell import RunConfig, calibrate_from_camera, run
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig
from tofcell.app.records import Stats
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.memory import ListSink
from tofcell.app.sinks.statuspage import BOX_BGR, StatusPageSection
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.camera import open_camera

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def calibration() -> BeltCalibration:
    with open_camera(f"sim://{SCENARIO}?seed=4&frames=20") as cam:
        return calibrate_from_camera(cam, CalibrationSection())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get(url: str, data: bytes | None = None, headers: dict[str, str] | None = None) -> Any:
    req = urllib.request.Request(url, data=data, headers=headers or {})
    with urllib.request.urlopen(req, timeout=10) as r:
        body = r.read()
        return json.loads(body) if r.headers["Content-Type"] == "application/json" else body


def wait_for(what: Callable[[], bool], timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not what():
        if time.monotonic() > t_end:
            raise AssertionError("timed out")
        time.sleep(0.1)


class Cell:
    """The main job on the simulated cell (realtime) with the page on, in the main
    thread (it handles the signals); the test's client in a thread meanwhile."""

    def __init__(self, calibration: BeltCalibration, section: StatusPageSection, uri: str):
        self.calibration = calibration
        self.port = section.port
        self.url = f"http://127.0.0.1:{self.port}"
        self.cell = CellConfig(
            camera=CameraSection(uri),
            runner=RunnerConfig(status_every_s=0.5),
            modbus=ANY_PORT,
            log=NO_LOG,
            status_page=section,
        )
        self.out = ListSink()

    def run_with(self, client: Callable[[Cell], None]) -> Stats:
        """Run the cell to its end while ``client(self)`` runs; re-raise its failure."""
        errors: list[BaseException] = []

        def work() -> None:
            try:
                client(self)
            except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
                errors.append(e)

        t = threading.Thread(target=work)
        t.start()
        stats = run(RunConfig(self.cell, calibration=self.calibration), [self.out])
        t.join(120)
        if errors:
            raise errors[0]
        return stats

    def state(self) -> dict[str, Any]:
        out: dict[str, Any] = get(self.url + "/api/state")
        return out


def realtime_cell(calibration: BeltCalibration, **page: Any) -> Cell:
    return Cell(
        calibration,
        StatusPageSection(enabled=True, port=free_port(), **page),
        f"sim://{SCENARIO}?seed=4&realtime=1",
    )


def chromium(*args: str) -> str:
    assert CHROMIUM is not None
    done = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--user-data-dir=" + args[0],
            *args[1:],
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def dom_counts(dom: str) -> tuple[int, int]:
    """(the frame counter the page shows, the updates it made)."""
    frame = re.search(r'id="frame">(\d+)<', dom)
    updates = re.search(r'data-updates="(\d+)"', dom)
    assert frame and updates, dom[:3000]
    return int(frame.group(1)), int(updates.group(1))


def box_pixels(png: Path) -> int:
    img = cv2.imread(str(png))
    assert img is not None
    return int(np.all(img == np.array(BOX_BGR, np.uint8), axis=2).sum())


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium here (CI installs it)")
def test_the_page_loads_updates_and_shows_the_objects_in_headless_chromium(
    calibration: BeltCalibration, tmp_path: Path
) -> None:
    cell = realtime_cell(calibration)
    stats = cell.run_with(lambda c: browse(c, tmp_path))
    assert stats.results == len(cell.out.results) == 3


def browse(cell: Cell, tmp_path: Path) -> None:
    wait_for(lambda: port_open(cell.port))
    wait_for(lambda: cell.state()["frames"] > 0)
    # without a token the page is read-only: no endpoint changes anything
    assert cell.state()["commands"] is False
    with pytest.raises(urllib.error.HTTPError) as e:
        get(cell.url + "/api/check-calibration", b"", {"X-Tofcell-Token": ""})
    assert e.value.code == 404
    # the page in Chromium: its script polled and filled in the frame counter
    budget = "--virtual-time-budget=3000"
    f1, u1 = dom_counts(chromium(str(tmp_path / "p1"), budget, "--dump-dom", cell.url))
    time.sleep(1.0)
    f2, u2 = dom_counts(chromium(str(tmp_path / "p2"), budget, "--dump-dom", cell.url))
    assert u1 >= 1 and u2 >= 1
    assert f2 > f1 > 0, (f1, f2)  # the cell went on and the page shows it
    # a screenshot while a confirmed object is in view shows its box outline
    shots = []
    for i in range(40):
        st = cell.state()
        if not any(t["confirmed"] for t in st.get("frame", {}).get("tracks", [])):
            if st["ended"]:
                break
            time.sleep(0.2)
            continue
        shot = tmp_path / f"shot{i}.png"
        chromium(
            str(tmp_path / f"s{i}"),
            budget,
            "--window-size=1300,900",
            f"--screenshot={shot}",
            cell.url,
        )
        shots.append((box_pixels(shot), shot))
        if shots[-1][0] >= 50:
            break
    assert shots, "no confirmed object was ever in view"
    best = max(shots)
    shutil.copy(best[1], Path("/tmp/tofcell_statuspage_shot.png"))
    assert best[0] >= 50, shots  # the outline, 2 px wide, of a box some 100 px across
    # the live image is the left column (image width 640 of a 1300 px window)
    img = cv2.imread(str(best[1]))
    ys, xs = np.nonzero(np.all(img == np.array(BOX_BGR, np.uint8), axis=2))
    assert xs.max() < 700 and ys.min() > 30, (xs.min(), xs.max(), ys.min(), ys.max())


def port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1):
            return True
    except OSError:
        return False


def test_a_client_that_never_reads_does_not_stall_the_loop_and_the_button_needs_the_token(
    calibration: BeltCalibration,
) -> None:
    cell = realtime_cell(calibration, token="s3cret", client_timeout_s=60.0)
    stalled: list[socket.socket] = []
    answered: list[int] = []

    def client(c: Cell) -> None:
        wait_for(lambda: port_open(c.port))
        wait_for(lambda: c.state()["frames"] > 0)
        for i in range(8):
            s = socket.socket()
            # a small window: the server's writes to it block within the first image
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect(("127.0.0.1", c.port))
            if i % 2:  # asks for images and never reads the answer
                s.sendall(b"GET /image.png HTTP/1.1\r\nHost: x\r\n\r\n" * 50)
            # else: connects and never sends a request at all
            stalled.append(s)
        # meanwhile the page still answers others, and the cell goes on
        first = c.state()["frames"]
        wait_for(lambda: c.state()["frames"] > first + 15)
        answered.append(c.state()["frames"])
        # the one button: refused without the right token, taken with it
        for token, code in (("", 403), ("wrong", 403)):
            with pytest.raises(urllib.error.HTTPError) as e:
                get(c.url + "/api/check-calibration", b"", {"X-Tofcell-Token": token})
            assert e.value.code == code
        with urllib.request.urlopen(
            urllib.request.Request(
                c.url + "/api/check-calibration", b"", {"X-Tofcell-Token": "s3cret"}
            ),
            timeout=10,
        ) as r:
            assert r.status == 202
        assert c.state()["commands"] is True

    try:
        stats = cell.run_with(client)
    finally:
        for s in stalled:
            s.close()
    assert answered and len(stalled) == 8
    # the run ended with all its results, none dropped by the page
    assert stats.results == len(cell.out.results) == 3, stats.summary()
    assert stats.sink_drops.get("status_page", 0) == 0
