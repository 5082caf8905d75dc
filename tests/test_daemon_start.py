"""The main job's start-up and threads (issue 18, item 1), on the real simulator, real
recordings and the real runner: a start held busy, an absent camera, objects on the
belt at calibration, the capture queue's drops, a simulated cell that runs until
stopped."""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path

import pytest

from tests.conftest import ANY_PORT, NO_LOG, render_frames, run_without_camera
from tofcell.app.cell import RunConfig, run
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig, ModbusSection
from tofcell.app.reasons import Reason
from tofcell.app.records import FrameReport
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.base import Sink
from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import FrameTimeout
from tofcell.hw.frame import Frame
from tofcell.hw.recording import RecordingWriter
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import generate_objects, load_scenario

DATA = Path(__file__).parent / "data"
BUSY = DATA / "start_busy.toml"  # 1 s of empty belt at 15 fps, then boxes
OBJECT = DATA / "start_object.toml"  # a box under the camera at the first frames


def burn_cpu(seconds: float) -> None:
    """A real busy wait: the process holds a core (and the GIL) doing nothing useful,
    as a slow compile or calibration on a shared machine does."""
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


class Steps:
    """The start-up's progress as the daemon sees it (``RunConfig.on_progress``)."""

    def __init__(self, hold: dict[str, float] | None = None) -> None:
        self.steps: list[str] = []
        self.lines: list[str] = []
        self.ready = 0
        self.hold = hold or {}

    def progress(self, step: str, line: str) -> None:
        self.steps.append(step)
        self.lines.append(line)
        if step in self.hold:
            burn_cpu(self.hold.pop(step))

    def on_ready(self) -> None:
        self.ready += 1


def test_a_start_held_busy_calibrates_on_the_empty_belt(caplog: pytest.LogCaptureFixture) -> None:
    """The issue's failure: the real-time simulator kept its clock while the process
    was busy starting, so the calibration's frames showed objects and the run exited.
    Held busy for 3 s (45 frames; the belt is empty for the first 15) just before the
    calibration takes its frames, the run calibrates on the empty belt and streams."""
    caplog.set_level(logging.INFO)
    steps = Steps(hold={"calibrating": 3.0})
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"sim://{BUSY}?realtime=1&frames=0&seed=2"),
                calibration=CalibrationSection(frames=10),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            duration_s=2.0,
            on_progress=steps.progress,
            on_ready=steps.on_ready,
        )
    )
    assert "calibration: normal_cam=" in caplog.text
    assert "waiting-empty-belt" not in steps.steps  # the first try saw the empty belt
    assert stats.frames > 0 and steps.ready == 1
    # the frames that passed while the process was held are counted, not hidden
    assert stats.starting_frames > 0
    order = [s for s in steps.steps if s in ("plc", "camera", "calibrating", "warm-up", "ready")]
    assert order == ["warm-up", "plc", "camera", "calibrating", "ready"]  # the order


def test_a_cell_without_a_plc_does_not_say_it_starts_one() -> None:
    """modbus.mode off: the start-up's PLC step says there is no PLC interface (it said
    "starting the PLC interface", and started none)."""
    steps = Steps()
    run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"sim://{BUSY}?frames=40&seed=2"),
                calibration=CalibrationSection(frames=10),
                modbus=ModbusSection(mode="off"),
                log=NO_LOG,
            ),
            duration_s=0.5,
            on_progress=steps.progress,
        )
    )
    line = steps.lines[steps.steps.index("plc")]
    assert "no PLC interface" in line and "modbus.mode off" in line, line


def test_the_simulated_empty_belt_is_measured_in_frames_delivered() -> None:
    """However late the reader comes, the first frames it gets (1 s at 15 fps) show
    the empty belt; their counters say how many frames passed."""
    with open_camera(f"sim://{BUSY}?realtime=1&frames=0&seed=2") as cam:
        burn_cpu(1.5)  # beyond the scenario's empty second
        first = [cam.grab() for _ in range(15)]
    assert first[0].counter >= 20  # the clock ran: frames passed
    cell = SimCell(load_scenario(str(BUSY)), 2)
    for i, f in enumerate(first):  # what the scene showed: its frame i, the empty belt
        assert f.depth_m.tobytes() == cell.render(i)[0].tobytes(), f"frame {i}"
        assert cell.truth(i) == []


def write_empty_recording(path: Path) -> None:
    frames = render_frames(load_scenario(str(BUSY)), 1, 15)  # the empty second
    with RecordingWriter(path) as w:
        for f in frames:
            w.write(f)


def test_a_camera_absent_at_start_is_retried(tmp_path: Path) -> None:
    """A live camera that does not open is a fault, retried with back-off, not a
    crash: the recording standing in for it appears once the start has reported it
    absent (on that report, not after a fixed time: a cold numba cache makes the
    warm-up before the camera take longer than any fixed wait)."""
    late = tmp_path / "late.mcap"
    steps = Steps()

    def progress(step: str, line: str) -> None:
        steps.progress(step, line)
        if step == "camera-absent" and not late.exists():
            part = tmp_path / "part.mcap"
            write_empty_recording(part)
            os.replace(part, late)

    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"replay://{late}?realtime=1", retry_s=0.1),
                calibration=CalibrationSection(frames=10),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            on_progress=progress,
            on_ready=steps.on_ready,
        )
    )
    absent = [
        line for s, line in zip(steps.steps, steps.lines, strict=True) if s == "camera-absent"
    ]
    assert absent and "no such recording" in absent[0]
    assert steps.steps[-1] == "ready" and steps.ready == 1
    # 15 frames: 10 for the calibration, 5 for the loop (a live camera's: those whose
    # time passed before the loop was ready are gone, counted as passed while starting,
    # or dropped by the capture queue's newest-wins)
    lost = sum(stats.reasons.get(r, 0) for r in (Reason.OVERRUN, Reason.STARTING))
    assert stats.frames + lost == 5


def test_calibration_with_objects_on_the_belt_waits_for_an_empty_belt(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    steps = Steps()
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"sim://{OBJECT}?seed=1"),
                calibration=CalibrationSection(frames=10, retry_s=0.0),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            on_progress=steps.progress,
        )
    )
    waits = [
        line for s, line in zip(steps.steps, steps.lines, strict=True) if s == "waiting-empty-belt"
    ]
    assert waits and "objects on the belt" in waits[0]
    assert "waiting for an empty belt" in caplog.text
    assert steps.steps[-1] == "ready"
    # 60 frames: 10 per try of the calibration, the rest for the loop
    assert stats.frames == 60 - 10 * (len(waits) + 1)


class SlowFrames(Sink):
    """A frame sink that takes 0.2 s per frame on the processing thread (a sink that
    waits on I/O without a queue of its own): the loop is slower than the camera."""

    name = "slow"
    wants_frames = True

    def __init__(self) -> None:
        self.last_counter = -1

    def frame(self, report: FrameReport) -> None:
        self.last_counter = report.frame.counter
        time.sleep(0.2)


def test_frames_dropped_in_the_capture_queue_are_counted() -> None:
    slow = SlowFrames()
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"sim://{BUSY}?realtime=1&frames=0&seed=3", queue_frames=1),
                calibration=CalibrationSection(frames=10),
                runner=RunnerConfig(status_every_s=0.5),
                modbus=ANY_PORT,
                log=NO_LOG,
            ),
            duration_s=2.0,
        ),
        [slow],
    )
    assert stats.reasons.get(Reason.OVERRUN, 0) > 0
    # every frame of the camera up to the last one processed is accounted for once:
    # calibrated on, processed, or lost with its reason
    lost = sum(
        stats.reasons.get(r, 0)
        for r in (Reason.OVERRUN, Reason.DROPPED, Reason.STARTING, Reason.BAD_FRAME)
    )
    assert 10 + stats.frames + lost == slow.last_counter + 1
    assert f"{stats.overrun_frames} overrun" in stats.summary()


class StopAfter(Sink):
    """Sends SIGTERM to this process at the frame with ``counter`` (the operator's
    stop), and keeps the counters it saw."""

    name = "stop-after"
    wants_frames = True

    def __init__(self, counter: int) -> None:
        self.counter = counter
        self.seen: list[int] = []

    def frame(self, report: FrameReport) -> None:
        self.seen.append(report.frame.counter)
        if report.frame.counter == self.counter:
            os.kill(os.getpid(), signal.SIGTERM)


def test_the_simulated_cell_runs_until_stopped() -> None:
    """The scenario lasts 2 s (30 frames, 8 boxes); under the main job its random
    stream goes on until the run is stopped (here by SIGTERM at frame 150, 10 s of
    scene time), with more boxes than the scenario's."""
    stop = StopAfter(150)
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(f"sim://{BUSY}?seed=4"),
                calibration=CalibrationSection(frames=10),
                modbus=ANY_PORT,
                log=NO_LOG,
            )
        ),
        [stop],
    )
    assert stop.seen[-1] == 150 and stats.frames == 141
    assert stats.results > 8


def test_the_endless_stream_continues_the_scenarios_and_is_seeded() -> None:
    """`sim://default` under the main job: no end at the scenario's 60 s, the first 40
    groups as in a finite run, then more from the same generator, the same for the
    same seed."""
    cam = open_camera("sim://default?seed=5")
    cam.stream_until_stopped()
    assert cam.n_frames == 0  # type: ignore[attr-defined]
    s = load_scenario("default")
    finite = generate_objects(s, 5)
    a, b = SimCell(s, 5, endless=True), SimCell(s, 5, endless=True)
    t_s = 2 * s.duration_s
    assert a.objects_at(t_s) and [o.truth() for o, _ in a.objects_at(t_s)] == [
        o.truth() for o, _ in b.objects_at(t_s)
    ]
    assert [o.truth() for o in a.objects[: len(finite)]] == [o.truth() for o in finite]
    assert len(a.objects) > len(finite)
    assert SimCell(s, 5).objects_at(t_s) == []  # the finite scenario is over by then
    # a URI that says frames keeps them
    kept = open_camera("sim://default?seed=5&frames=100")
    kept.stream_until_stopped()
    assert kept.n_frames == 100  # type: ignore[attr-defined]


def test_the_numba_kernels_release_the_gil() -> None:
    """Every compiled kernel of the pipeline, the simulator and the shape features runs
    without the GIL (``nogil=True``: they touch no Python object), so that the capture
    thread (the simulator renders there) and the processing loop use both cores."""
    import importlib

    from numba.core.registry import CPUDispatcher

    modules = [
        "tofcell.app.vision._grid",
        "tofcell.app.vision._measure",
        "tofcell.app.vision._objects",
        "tofcell.app.vision._segment",
        "tofcell.app.vision._split",
        "tofcell.app.vision._voxels",
        "tofcell.hw.sim._render",
        "tofcell.models._features",
    ]
    kernels = {
        f"{m}.{name}": f
        for m in modules
        for name, f in vars(importlib.import_module(m)).items()
        if isinstance(f, CPUDispatcher)
    }
    assert len(kernels) >= 30
    holding = sorted(k for k, f in kernels.items() if not f.targetoptions.get("nogil"))
    assert holding == []


def test_make_run_takes_the_ports() -> None:
    """`make run` on other ports: a second checkout or a busy port can run the demo."""
    import subprocess

    repo = Path(__file__).parent.parent
    out = subprocess.run(
        ["make", "-n", "-C", str(repo), "run", "MODBUS_PORT=5999", "LIVE_PORT=9999"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "--modbus-port 5999" in out and "--live-port 9999" in out
    default = subprocess.run(
        ["make", "-n", "-C", str(repo), "run"], capture_output=True, text=True, check=True
    ).stdout
    assert "--modbus-port 5020" in default and "--live-port 8765" in default


def test_a_signal_while_the_camera_is_absent_exits_0(tmp_path: Path) -> None:
    """``systemctl stop`` while the start waits for the camera: a clean stop (exit 0),
    not "no frame processed" and exit 1, which left the unit failed."""
    import subprocess

    missing = tmp_path / "missing.mcap"
    proc = subprocess.Popen(
        run_without_camera(missing),
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:  # wait for the start to report the camera absent
        lines.append(line)
        if "no such recording" in line:
            break
    proc.send_signal(signal.SIGTERM)
    _, rest = proc.communicate(timeout=60)
    assert proc.returncode == 0, "".join(lines) + rest
    assert "tofcell: error" not in rest


class TimingOutCamera(Camera):
    """The e2e cell's frames; the first ``lost`` grabs time out (a camera that starts
    streaming a moment after it opened)."""

    def __init__(self, frames: list[Frame], lost: int) -> None:
        super().__init__("timingout://e2e")
        self.frames, self.lost, self.next = frames, lost, 0

    def _open_internal(self) -> None:
        pass

    def _close_internal(self) -> None:
        pass

    def _grab_internal(self, timeout_s: float) -> Frame:
        if self.lost > 0:
            self.lost -= 1
            raise FrameTimeout(f"{self.uri}: no frame within {timeout_s} s")
        self.next += 1
        return self.frames[self.next - 1]


def test_a_timeout_while_calibrating_at_start_is_retried() -> None:
    """A grab that times out during the calibration at start is a camera's passing
    fault: reported and tried again, not an error that ends the daemon (exit 2 and a
    restart loop)."""
    from tofcell.app.cell import _Start, calibrate_when_empty
    from tofcell.app.sdnotify import Notifier

    frames = render_frames(load_scenario(str(DATA / "e2e.toml")), 4, 20)
    steps = Steps()
    config = RunConfig(on_progress=steps.progress)
    start = _Start(config, Notifier({}))
    cam = TimingOutCamera(frames, lost=3)
    with cam:
        cal = calibrate_when_empty(cam, CalibrationSection(frames=10, retry_s=0.01), start)
    assert cal is not None
    # each try met one timeout (a grab of the calibration's frames raises it), the
    # fourth calibrated
    assert steps.steps.count("camera-absent") == 3
    assert steps.steps.count("calibrating") == 4
