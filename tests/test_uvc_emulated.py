"""The real UVC driver through the emulated camera (pyusb's backend interface): the
frames it delivers are the ones the device served, bit for bit; faults are dropped and
counted once each; unplugs are survived; the runner on ``uvc://emulated`` gives what
it gives on the simulator's frames quantised to whole millimetres."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import render_frames
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import calibrate
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import CameraError, ConfigError, FrameError, FrameTimeout
from tofcell.hw.frame import Frame
from tofcell.hw.sim.scenario import load_scenario
from tofcell.hw.uvc.backend import UvcCamera
from tofcell.hw.uvc.convert import amplitude_from_codes, depth_from_codes
from tofcell.hw.uvc.emulator import encode_frame

E2E = Path(__file__).parent / "data" / "e2e.toml"


def emulated(query: str = "") -> UvcCamera:
    cam = open_camera(f"uvc://emulated?scenario={E2E}&seed=4{'&' + query if query else ''}")
    assert isinstance(cam, UvcCamera)
    return cam


def digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=16).digest()


def quantised(f: Frame) -> Frame:
    """A simulator frame as the Z16/Y16 camera delivers it: whole mm, 0 invalid."""
    z16, y16 = encode_frame(f.depth_m, f.amplitude)
    h, w = f.depth_m.shape
    depth = depth_from_codes(np.frombuffer(z16, "<u2").reshape(h, w), 0.001, (0,))
    amp = amplitude_from_codes(np.frombuffer(y16, "<u2").reshape(h, w))
    return dataclasses.replace(f, depth_m=depth, amplitude=amp)


def test_frames_are_bit_identical_to_what_the_emulator_served_over_a_long_run() -> None:
    n = 600
    cam = emulated()
    sim = render_frames(load_scenario(str(E2E)), 4, n)
    with cam:
        for i in range(n):
            f = cam.grab()
            q = quantised(sim[i])
            assert f.counter == i and f.device_ns == sim[i].device_ns
            assert f.intrinsics == sim[i].intrinsics  # read from the extension unit
            assert f.depth_m.tobytes() == q.depth_m.tobytes()
            assert f.amplitude is not None and q.amplitude is not None
            assert f.amplitude.tobytes() == q.amplitude.tobytes()
            assert cam.last_raw is not None
            served = cam.emulator.served
            assert digest(cam.last_raw[0]) == served["depth"][i].digest
            assert digest(cam.last_raw[1] or b"") == served["amplitude"][i].digest
    assert not cam.drops and cam.delivered == n
    stamps = [s.index for s in cam.emulator.served["depth"]]
    assert stamps == list(range(n))


def test_kernel_driver_detached_while_open_and_attached_again_at_close() -> None:
    cam = emulated()
    dev = cam.emulator
    assert all(dev.kernel_driver.values())
    with cam:
        cam.grab()
        assert not any(dev.kernel_driver.values()) and dev.claimed == {0, 1, 2}
    assert all(dev.kernel_driver.values()) and not dev.claimed


def test_a_camera_whose_intrinsics_control_is_unprogrammed_is_refused_and_given_back() -> None:
    """An extension unit that returns zeros (a unit nobody calibrated): the error names
    the camera and the control, and the device goes back to its kernel driver (it was
    left detached, a ConfigError of the lens that named no camera)."""
    cam = emulated()
    dev = cam.emulator
    dev.intrinsics_bytes = lambda: bytes(72)  # the emulated device's control, all zeros
    with pytest.raises(CameraError, match=r"1209:7d01.*intrinsics control holds no lens"), cam:
        cam.grab()
    assert all(dev.kernel_driver.values()) and not dev.claimed


def test_probe_commit_through_the_device() -> None:
    cam = emulated("payload_bytes=8000")
    with cam:
        assert cam._dev is not None
        for s in cam._dev.streams:
            c = s.control
            assert (c.bFormatIndex, c.bFrameIndex, c.dwFrameInterval) == (1, 1, 666667)
            assert c.dwMaxPayloadTransferSize == 8000
            assert c.dwMaxVideoFrameSize == 320 * 240 * 2 == s.frame_bytes
        f = cam.grab()
    assert f.depth_m.shape == (240, 320)


def test_exposure_and_modulation_controls_from_the_profile(tmp_path: Path) -> None:
    text = Path(__file__).parents[1].joinpath("hw/uvc/profiles/emulated.toml").read_text()
    prof = tmp_path / "cam.toml"
    controls = (
        'exposure_us = 1200\nmodulation_hz = 60000000\nxu_guid = "746f6663656c6c2d696e7472696e7331"'
    )
    prof.write_text(text.replace("exposure_us = 0", controls))
    cam = emulated(f"profile={prof}")
    with cam:
        assert cam.emulator.exposure_100us == 12
        assert cam.emulator.modulation_hz == 60_000_000
    prof.write_text(text.replace("exposure_us = 0", "modulation_hz = 60000000"))
    with pytest.raises(ConfigError, match="modulation_hz needs xu_guid"):
        emulated(f"profile={prof}")


FAULTS = "drop:0.004,dup:0.004,short:0.004,fid:0.004,err:0.004,bad_header:0.004,stall:0.002"


def test_faults_are_dropped_never_handed_on_and_each_frame_counted_once() -> None:
    cam = emulated(f"faults={FAULTS}&fault_seed=7&payload_bytes=16000")
    delivered: dict[int, tuple[bytes, bytes]] = {}
    errors = 0
    with cam:
        n = 0
        while n < 1500 or n - 1 not in delivered:  # end on a frame handed on
            n += 1
            try:
                f = cam.grab()
            except FrameError:
                errors += 1
                continue
            assert cam.last_raw is not None and cam.last_raw[1] is not None
            delivered[f.counter] = (digest(cam.last_raw[0]), digest(cam.last_raw[1]))
            n = f.counter + 1
    served = cam.emulator.served
    last = max(delivered)
    depth = {s.index: s for s in served["depth"] if s.index <= last}
    amp = {s.index: s for s in served["amplitude"] if s.index <= last}
    # every frame handed on is the one served, and every frame served whole on both
    # streams was handed on
    for c, (d, a) in delivered.items():
        assert d == depth[c].digest and a == amp[c].digest
    whole = {i for i in depth if depth[i].intact and i in amp and amp[i].intact}
    assert whole <= set(delivered)
    faulty = set(depth) | set(amp)
    assert len(faulty - whole) > 100  # the faults happened
    # each frame begun is handed on or counted as dropped, once
    resolved = set(depth) | set(amp)
    assert len(delivered) + sum(cam.drops.values()) == len(resolved)
    assert sum(cam.drops.values()) == errors
    assert len(delivered) > 800
    for reason in ("incomplete", "error_bit", "stall"):
        assert cam.drops[reason] > 0, cam.drops


def test_a_pause_longer_than_the_timeout_is_a_timeout_and_loses_nothing() -> None:
    cam = emulated("faults=pause:0.1,pause_ms:800&fault_seed=3")
    timeouts = 0
    got = []
    with cam:
        while len(got) < 200:
            try:
                got.append(cam.grab(timeout_s=0.5).counter)
            except FrameTimeout:
                timeouts += 1
    assert timeouts > 5 and not cam.drops
    assert got == sorted(got)


def test_a_device_that_stops_streaming_is_opened_again() -> None:
    cam = emulated()
    with cam:
        cam.grab()
        cam.emulator.stop_streaming()
        timeouts = 0
        while True:
            try:
                f = cam.grab(timeout_s=0.5)
                break
            except FrameTimeout:
                timeouts += 1
        assert timeouts >= 4 and cam.reconnects == 1  # after RESTART_S of nothing
        assert f.counter > 0


def test_100_unplug_replug_cycles_the_stream_back_within_2_s_each() -> None:
    cam = emulated()
    dev = cam.emulator
    clock = dev.clock
    rng = np.random.default_rng(11)
    errors = 0
    counters: list[int] = []
    with cam:
        for cycle in range(100):
            for _ in range(int(rng.integers(1, 4))):
                try:
                    counters.append(cam.grab().counter)
                except FrameError:
                    errors += 1
            dev.unplug()
            until = clock.now_ns() + int(rng.uniform(0.05, 4.0) * 1e9)
            while clock.now_ns() < until:
                try:
                    cam.grab(timeout_s=0.2)
                    raise AssertionError("a frame from an unplugged camera")
                except FrameTimeout:
                    pass
                except FrameError:
                    errors += 1
            dev.replug()
            t_replug = clock.now_ns()
            while True:
                try:
                    counters.append(cam.grab(timeout_s=0.3).counter)
                    break
                except FrameTimeout:
                    pass
                except FrameError:
                    errors += 1
                assert clock.now_ns() - t_replug < 2e9, f"cycle {cycle}: not back in 2 s"
            assert clock.now_ns() - t_replug <= 2e9
    assert cam.reconnects == 100
    assert counters == sorted(set(counters))  # strictly increasing across reconnects
    assert sum(cam.drops.values()) == errors  # every frame lost in an unplug counted
    assert cam.intrinsics == dev.cell.intrinsics


def test_a_camera_absent_at_open_is_an_error_then_opens_when_it_comes() -> None:
    cam = emulated()
    cam.emulator.unplug()
    with pytest.raises(CameraError, match="no camera 1209:7d01 on the bus"):
        cam.open()
    cam.emulator.replug()
    with cam:
        assert cam.grab().depth_m.shape == (240, 320)


def test_runner_on_uvc_emulated_gives_the_results_of_the_quantised_simulator() -> None:
    scenario = load_scenario(str(E2E))
    n = scenario.n_frames
    sim = [quantised(f) for f in render_frames(scenario, 4, n)]
    cal = calibrate(sim[:20])
    a, b = ListSink(), ListSink()
    Runner(cal, sinks=[a]).run(iter(sim))
    cam = emulated()
    with cam:
        frames = [cam.grab() for _ in range(n)]
    Runner(cal, sinks=[b]).run(iter(frames))
    assert len(a.results) >= 3
    assert [dataclasses.asdict(r) for r in a.results] == [dataclasses.asdict(r) for r in b.results]


def test_runner_keeps_its_calibration_through_unplugs() -> None:
    scenario = load_scenario(str(E2E))
    cal = calibrate([quantised(f) for f in render_frames(scenario, 4, 20)])
    cam = emulated("faults=unplug_every_s:3,unplugged_s:0.7")
    sink = ListSink()
    runner = Runner(cal, sinks=[sink])
    with cam:
        stats = runner.run(_frames_until(cam, 12.0))
    assert cam.reconnects == 3 and runner.cal is cal
    assert stats.snapshot().frames > 100
    assert sink.results  # objects measured after the unplugs too


def _frames_until(cam: UvcCamera, t_s: float):  # type: ignore[no-untyped-def]
    while cam.emulator.clock.now_ns() < t_s * 1e9:
        try:
            yield cam.grab(timeout_s=0.5)
        except (FrameTimeout, FrameError):
            continue


def test_tofcell_run_on_uvc_emulated_writes_what_replay_writes_of_the_mm_recording(
    tmp_path: Path,
) -> None:
    # the simulator's recording in whole millimetres (16UC1) holds the depth the Z16
    # camera delivers: the main job on the emulated camera and a replay of that
    # recording give the same result lines, byte for byte
    from tofcell.app.cli import main

    rec, cal = tmp_path / "s16.mcap", tmp_path / "cal.json"
    a, b = tmp_path / "replay.jsonl", tmp_path / "run.jsonl"
    argv = ["sim", "--scenario", str(E2E), "--seed", "4", "--depth-encoding", "16UC1"]
    assert main([*argv, "--out", str(rec)]) == 0
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(cal)]) == 0
    assert main(["replay", str(rec), "--calibration", str(cal), "--results", str(a)]) == 0
    uri = f"uvc://emulated?scenario={E2E}&seed=4&frames=180"
    run = ["run", "--camera", uri, "--calibration", str(cal), "--results", str(b)]
    assert main([*run, "--no-modbus", "--no-log", "--plain", "--model", "none"]) == 0
    assert len(a.read_text().splitlines()) == 3
    assert a.read_bytes() == b.read_bytes()
