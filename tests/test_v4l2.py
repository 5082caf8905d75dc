"""``v4l2://``: our V4L2 ioctl layer and the backend over it, driven through an emulated
uvcvideo camera that answers the same ioctls (no /dev/video* on this machine): the
kernel's request numbers and structure sizes, URI parsing, the profile's formats,
frames bit-identical to what the nodes served, z-depth from radial range and invalid
codes by the shared profile code, pairing by timestamp, dropped buffers counted,
unplug and reopen, a missing node, a permission error and a file that is no V4L2 node,
each one line."""

from __future__ import annotations

import ctypes
import dataclasses
import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import render_frames
from tests.test_uvc_emulated import quantised
from tofcell.app.cli import main
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import calibrate
from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import CameraError, ConfigError, FrameError, FrameTimeout
from tofcell.hw.faults import FaultCause
from tofcell.hw.sim.scenario import load_scenario
from tofcell.hw.uvc.convert import depth_from_codes, z_per_range
from tofcell.hw.uvc.emulator import EmuClock
from tofcell.hw.v4l2 import ioctl as v
from tofcell.hw.v4l2.backend import V4l2Camera, pixel_format
from tofcell.hw.v4l2.emulator import EmulatedIo

E2E = Path(__file__).parent / "data" / "e2e.toml"


def emulated(query: str = "") -> V4l2Camera:
    cam = open_camera(f"v4l2://emulated?scenario={E2E}&seed=4{'&' + query if query else ''}")
    assert isinstance(cam, V4l2Camera)
    return cam


def test_request_numbers_and_layouts_are_the_kernels() -> None:
    # linux/videodev2.h on x86_64 (the values strace shows)
    assert v.VIDIOC_QUERYCAP == 0x80685600
    assert v.VIDIOC_ENUM_FMT == 0xC0405602
    assert v.VIDIOC_G_FMT == 0xC0D05604 and v.VIDIOC_S_FMT == 0xC0D05605
    assert v.VIDIOC_REQBUFS == 0xC0145608
    assert v.VIDIOC_QUERYBUF == 0xC0585609
    assert v.VIDIOC_QBUF == 0xC058560F and v.VIDIOC_DQBUF == 0xC0585611
    assert v.VIDIOC_STREAMON == 0x40045612 and v.VIDIOC_STREAMOFF == 0x40045613
    assert ctypes.sizeof(v.Buffer) == 88 and v.Buffer.sequence.offset == 56
    assert v.Buffer.m.offset == 64 and v.Buffer.timestamp.offset == 24
    assert ctypes.sizeof(v.Format) == 208 and v.Format.fmt.offset == 8
    assert v.fourcc("Z16 ") == 0x2036315A and v.fourcc_name(v.fourcc("GREY")) == "GREY"


def test_uri_and_profile_formats() -> None:
    cam = open_camera("v4l2:///dev/video2?amplitude=/dev/video4&nominal_intrinsics=1")
    assert isinstance(cam, V4l2Camera)
    assert cam.paths == ["/dev/video2", "/dev/video4"] and cam.nominal_intrinsics
    assert cam.profile.name == "generic-uvc-depth"
    with pytest.raises(ConfigError, match="unknown parameter sed"):
        open_camera("v4l2:///dev/video2?sed=1")
    with pytest.raises(ConfigError, match="is not a device path"):
        open_camera("v4l2://video2")
    assert pixel_format("Z16") == pixel_format("D16") == "Z16 "
    assert pixel_format("Y8") == pixel_format("GREY") == "GREY" and pixel_format("Y16") == "Y16 "
    assert pixel_format("4d4a5047" + "0" * 24) == "MJPG"  # a vendor GUID: its FourCC


def test_frames_are_bit_identical_to_what_the_nodes_served() -> None:
    n = 200
    cam = emulated()
    sim = render_frames(load_scenario(str(E2E)), 4, n)
    with cam:
        frames = [cam.grab() for _ in range(n)]
    depth_node, amp_node = cam.emulator.nodes.values()
    assert [f.counter for f in frames] == list(range(n))
    for f, s, d, a in zip(frames, sim, depth_node.served, amp_node.served, strict=True):
        assert d[1] == a[1] == f.counter  # the same capture
        q = quantised(s)
        assert f.depth_m.tobytes() == q.depth_m.tobytes()
        assert f.amplitude is not None and q.amplitude is not None
        assert f.amplitude.tobytes() == q.amplitude.tobytes()
        assert f.device_ns == d[2]
    assert not cam.drops and cam.fault is None


def test_radial_range_becomes_z_and_invalid_codes_are_nan(tmp_path: Path) -> None:
    k = load_scenario(str(E2E))
    cell = open_camera(f"sim://{E2E}?seed=4")
    with cell:
        intr = cell.grab().intrinsics
    prof = tmp_path / "radial.toml"
    d = ", ".join(repr(x) for x in intr.distortion)
    prof.write_text(
        f'name = "radial"\nwidth_px = {intr.width}\nheight_px = {intr.height}\n'
        f"fps = {k.fps}\n"
        'depth_format = "Z16"\namplitude_format = "Y16"\ndepth_unit_m = 0.001\n'
        'depth_kind = "radial"\ninvalid_codes = [0, 65535]\n[intrinsics]\n'
        f'source = "profile"\nfx_px = {intr.fx}\nfy_px = {intr.fy}\ncx_px = {intr.cx}\n'
        f"cy_px = {intr.cy}\ndistortion = [{d}]\n"
    )
    cam = emulated(f"profile={prof}")
    with cam:
        f = cam.grab()
    served = cam.emulator.nodes["/dev/video0"].served[0][3]
    raw = np.frombuffer(served, "<u2").reshape(f.depth_m.shape)
    want = depth_from_codes(raw, 0.001, (0, 65535), z_per_range(intr))
    assert np.array_equal(f.depth_m, want, equal_nan=True)
    assert np.isnan(f.depth_m[raw == 0]).all()
    ok = raw > 0
    assert (f.depth_m[ok] < raw[ok] * np.float32(0.001) + 1e-6).all()  # z <= range


def test_depth_and_amplitude_pair_by_timestamp_not_sequence() -> None:
    cam = emulated()
    cam.emulator.nodes["/dev/video2"].lose_every = 7  # the amplitude node loses frames
    got, unpaired = [], 0
    with cam:
        while len(got) < 60:
            try:
                got.append(cam.grab())
            except FrameError as e:
                assert "unpaired" in str(e)
                unpaired += 1
    depth_node, amp_node = cam.emulator.nodes.values()
    by_capture = {k: data for _, k, _, data in amp_node.served}
    seq_to_capture = {seq: k for seq, k, _, _ in depth_node.served}
    for f in got:  # every frame handed on has the amplitude of its own capture
        k = seq_to_capture[f.counter]
        assert f.amplitude is not None
        assert f.amplitude.astype("<u2").tobytes() == by_capture[k]
    assert unpaired == cam.drops["unpaired"] >= 8
    assert cam.last_fault is not None and cam.last_fault.cause is FaultCause.BAD_PAYLOAD


@pytest.mark.parametrize(
    ("fault", "reason"), [("error_every", "error_flag"), ("short_every", "wrong_length")]
)
def test_a_buffer_with_the_error_flag_or_the_wrong_length_is_dropped_and_counted(
    fault: str, reason: str
) -> None:
    cam = emulated()
    setattr(cam.emulator.nodes["/dev/video0"], fault, 5)
    got, dropped = [], 0
    with cam:
        while len(got) < 40:
            try:
                got.append(cam.grab().counter)
            except FrameError:
                dropped += 1
    assert dropped == cam.drops[reason] >= 9
    assert all(c % 5 != 4 for c in got) and got == sorted(got)


def test_unplug_is_a_fault_with_its_cause_and_the_replug_reopens() -> None:
    cam = emulated()
    with cam:
        first = cam.grab().counter
        cam.emulator.unplug()
        for _ in range(3):
            with pytest.raises(FrameTimeout):
                cam.grab(timeout_s=0.3)
        assert cam.fault is not None and cam.fault.cause is FaultCause.UNPLUGGED
        cam.emulator.replug()
        while True:
            try:
                f = cam.grab(timeout_s=0.3)
                break
            except FrameTimeout:
                pass
    assert cam.reconnects == 1 and f.counter > first and cam.fault is None
    assert cam.last_fault is not None and cam.last_fault.cause is FaultCause.UNPLUGGED


def test_a_missing_node_is_one_line_naming_the_path() -> None:
    cam = open_camera("v4l2:///dev/video97?nominal_intrinsics=1")
    with pytest.raises(CameraError) as e:
        cam.open()
    assert str(e.value) == (
        "v4l2:///dev/video97?nominal_intrinsics=1: /dev/video97 does not exist "
        "(no V4L2 device there: ls /dev/video*; docs/camera.md)"
    )
    assert cam.fault is not None and cam.fault.cause is FaultCause.ABSENT


def test_no_permission_names_the_group_to_give_the_service() -> None:
    cam = emulated()
    cam.emulator.denied = True
    with pytest.raises(CameraError) as e:
        cam.open()
    line = str(e.value)
    assert "/dev/video0: open: Permission denied (no permission: " in line
    assert "group video" in line and "SupplementaryGroups=video" in line and "\n" not in line
    assert cam.fault is not None and cam.fault.cause is FaultCause.NO_PERMISSION


def test_a_file_that_is_no_v4l2_node_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "video0"
    path.write_bytes(b"")
    cam = open_camera(f"v4l2://{path}?nominal_intrinsics=1")
    with pytest.raises(CameraError) as e:
        cam.open()  # the real ioctl (fcntl) on a regular file: ENOTTY
    assert str(e.value).startswith(f"v4l2://{path}?nominal_intrinsics=1: {path}: set up: ")
    assert "\n" not in str(e.value)


def test_devices_lists_the_emulated_nodes_with_a_uri_that_names_both() -> None:
    from tofcell.hw.v4l2.emulator import EmulatedCamera, EmulatedIo
    from tofcell.hw.v4l2.listing import node_lines, video_nodes

    emu = EmulatedCamera(load_scenario(str(E2E)))
    io = EmulatedIo(emu)
    (line,) = node_lines(io, ["/dev/video0", "/dev/video1", "/dev/video2"])
    uri = line.split()[0]
    assert uri == "v4l2:///dev/video0?amplitude=/dev/video2"
    assert "Emulated ToF depth camera" in line and "formats Z16" in line
    cam = open_camera(uri)
    assert isinstance(cam, V4l2Camera) and cam.paths == ["/dev/video0", "/dev/video2"]
    every = node_lines(io, ["/dev/video0", "/dev/video1", "/dev/video2"], all_nodes=True)
    assert len(every) == 3 and every[0].startswith("/dev/video1: cannot read it:")
    emu.denied = True
    (denied,) = node_lines(io, ["/dev/video0"])
    assert "cannot read it: Permission denied" in denied and "group video" in denied
    assert video_nodes(Path("/nonexistent")) == []


def test_a_gap_between_two_grabs_is_no_stop_of_the_stream() -> None:
    # the kernel fills the queued buffers meanwhile: 2.5 s without a grab (a slow
    # start, a command grabbing at its own pace) must not tear the stream down
    cam = emulated()
    with cam:
        first = cam.grab()
        cam.emulator.clock.sleep(2.5)
        second = cam.grab()
    assert second.counter > first.counter
    assert cam.reconnects == 0 and cam.fault is None and cam.last_fault is None


def test_a_stream_that_stops_is_not_streaming_after_two_seconds_of_waiting() -> None:
    # grabs of 0.5 s each: timeouts first, then (2 s of waiting in all) closed and
    # opened again, the cause not_streaming
    cam = emulated()
    with cam:
        cam.grab()
        cam.emulator.stopped = True
        causes, messages = [], []
        for _ in range(6):
            with pytest.raises(FrameTimeout):
                cam.grab(timeout_s=0.5)
            assert cam.fault is not None
            causes.append(cam.fault.cause)
            messages.append(cam.fault.message)
        assert causes[:3] == [FaultCause.TIMEOUT] * 3
        assert causes[3] is FaultCause.NOT_STREAMING
        assert messages[3] == f"{cam.uri}: /dev/video0: no buffer for 2 s"
        cam.emulator.stopped = False
        while True:
            try:
                cam.grab(timeout_s=0.5)
                break
            except FrameTimeout:
                pass
    assert cam.fault is None and cam.reconnects == 1


def failing_for(cam: Camera, clock: EmuClock, seconds: float) -> None:
    """Grab for ``seconds`` of emulator time, every grab failing."""
    end = clock.now_ns() + round(seconds * 1e9)
    while clock.now_ns() < end:
        with pytest.raises((FrameTimeout, FrameError)):
            cam.grab(timeout_s=0.5)


#: opens again over 5 s of a device that opens but fails every read: the back-off
#: doubling from 0.1 s to 1 s (log2(1 / 0.1) steps), then one a second, and margin
REOPENS_IN_5_S = math.ceil(math.log2(5 / 0.1)) + 5


def test_a_node_that_opens_but_fails_every_read_backs_off_and_counts_no_reconnect(
    caplog: pytest.LogCaptureFixture,
) -> None:
    cam = emulated()
    io = cam.io
    assert isinstance(io, EmulatedIo)
    with cam, caplog.at_level(logging.WARNING, logger="tofcell.v4l2"):
        cam.grab()
        opens = io.opens
        cam.emulator.failing = True
        failing_for(cam, cam.emulator.clock, 5.0)
        reopens = (io.opens - opens) // len(cam.paths)  # each reopen opens every node
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert 3 <= reopens <= REOPENS_IN_5_S
        assert cam.reconnects == 0
        assert cam.fault is not None and cam.fault.cause is FaultCause.IO
        assert len(warnings) <= math.log2(reopens + 1) + 1
        cam.emulator.failing = False
        while True:
            try:
                cam.grab(timeout_s=0.5)
                break
            except FrameTimeout:
                pass
    assert cam.reconnects == 1 and cam.fault is None


@pytest.mark.parametrize(
    ("fault", "text"), [("failing", "Input/output error"), ("unplug", "No such device")]
)
def test_a_lost_node_is_one_line_naming_the_uri_once_the_node_and_the_ioctl(
    fault: str, text: str, caplog: pytest.LogCaptureFixture
) -> None:
    cam = emulated()
    with cam, caplog.at_level(logging.WARNING, logger="tofcell.v4l2"):
        cam.grab()
        if fault == "failing":
            cam.emulator.failing = True
        else:
            cam.emulator.unplug()
        with pytest.raises(FrameTimeout):
            cam.grab(timeout_s=0.05)
    line = f"{cam.uri}: /dev/video0: VIDIOC_DQBUF: {text}"
    assert [r.getMessage() for r in caplog.records] == [f"{line}; opening it again"]
    assert cam.last_fault is not None and cam.last_fault.message == line


def test_a_profile_whose_formats_the_nodes_cannot_be_asked_for_is_refused_at_the_uri(
    tmp_path: Path,
) -> None:
    def profile(depth: str, amplitude: str) -> Path:
        p = tmp_path / f"p{len(list(tmp_path.iterdir()))}.toml"
        p.write_text(f'name = "bad"\ndepth_format = "{depth}"\namplitude_format = "{amplitude}"\n')
        return p

    no_amp = profile("Z16", "")
    with pytest.raises(ConfigError, match="profile bad has no amplitude_format, but amplitude="):
        open_camera(f"v4l2:///dev/video2?profile={no_amp}&amplitude=/dev/video4")
    open_camera(f"v4l2:///dev/video2?profile={no_amp}")  # no amplitude node: fine
    with pytest.raises(ConfigError, match="profile bad: depth_format: format 'Q16'"):
        open_camera(f"v4l2:///dev/video2?profile={profile('Q16', 'Y16')}")
    with pytest.raises(ConfigError, match="profile bad: amplitude_format: format 'X8'"):
        open_camera(f"v4l2:///dev/video2?profile={profile('Z16', 'X8')}&amplitude=/dev/video4")


def test_no_node_is_left_open_after_a_refused_open_a_close_or_an_unplug() -> None:
    cam = emulated()
    io = cam.io
    assert isinstance(io, EmulatedIo)
    # a profile the URI check would refuse, given to the camera directly: the depth
    # node is open and streaming when the amplitude node's format fails
    for bad in (
        dataclasses.replace(cam.profile, amplitude_format="X8"),
        dataclasses.replace(cam.profile, width_px=cam.emulator.width + 2),  # refused size
    ):
        direct = V4l2Camera(cam.uri, bad, *cam.paths, io=io, clock=cam.clock, paced=False)
        with pytest.raises((ConfigError, CameraError)):
            direct.open()
        assert io.fds == {}
    with cam:
        cam.grab()
        assert len(io.fds) == 2
    assert io.fds == {}
    with cam:
        cam.grab()
        cam.emulator.unplug()
        with pytest.raises(FrameTimeout):
            cam.grab(timeout_s=0.2)
        assert io.fds == {}  # closed at the loss, not only at the close
    assert io.fds == {}


def test_query_node_is_querycap_and_enum_fmt_once_for_the_backend_and_the_listing() -> None:
    cam = emulated()
    io = cam.io
    assert isinstance(io, EmulatedIo)
    fd = io.open("/dev/video2")
    try:
        node = v.query_node(io, fd, "/dev/video2")
    finally:
        io.close(fd)
    assert node == v.NodeCaps(
        "Emulated ToF depth camera", "usb-0000:00:14.0-1", True, True, ("Y16 ",)
    )
    fd = io.open("/dev/video2")
    cam.emulator.unplug()  # a failure other than the list's end: the request named
    with pytest.raises(v.IoctlError, match=r"^/dev/video2: VIDIOC_QUERYCAP: No such device$"):
        v.query_node(io, fd, "/dev/video2")
    io.close(fd)


def test_runner_on_v4l2_emulated_gives_the_results_of_the_quantised_simulator() -> None:
    # the same depth, amplitude and counters; the stamps are the nodes' (a timeval:
    # whole microseconds of CLOCK_MONOTONIC), given to the simulator's frames too
    scenario = load_scenario(str(E2E))
    n = scenario.n_frames
    cam = emulated()
    with cam:
        frames = [cam.grab() for _ in range(n)]
    sim = [
        dataclasses.replace(quantised(s), device_ns=f.device_ns, host_ns=f.host_ns)
        for s, f in zip(render_frames(scenario, 4, n), frames, strict=True)
    ]
    cal = calibrate(sim[:20])
    a, b = ListSink(), ListSink()
    Runner(cal, sinks=[a]).run(iter(sim))
    Runner(cal, sinks=[b]).run(iter(frames))
    assert len(a.results) >= 3
    assert [dataclasses.asdict(r) for r in a.results] == [dataclasses.asdict(r) for r in b.results]


def test_tofcell_run_on_v4l2_emulated_calibrates_and_writes_its_results(tmp_path: Path) -> None:
    # the whole runner (camera open, calibration from the first frames, loop, results
    # file) on the v4l2:// backend; frames=180: the stream ends there, not the clock
    results = tmp_path / "run.jsonl"
    uri = f"v4l2://emulated?scenario={E2E}&seed=4&frames=180"
    argv = ["run", "--camera", uri, "--results", str(results), "--no-modbus", "--no-log"]
    assert main([*argv, "--plain", "--model", "none"]) == 0
    lines = [json.loads(x) for x in results.read_text().splitlines()]
    assert len(lines) == 3 and all(r["length_mm"] > 0 for r in lines)


def test_a_node_another_process_streams_from_is_busy_naming_the_ioctl() -> None:
    cam = emulated()
    cam.emulator.busy = True
    with pytest.raises(CameraError) as e:
        cam.open()
    assert str(e.value) == (
        f"{cam.uri}: /dev/video0: set up: VIDIOC_S_FMT: Device or resource busy"
    )
    assert cam.fault is not None and cam.fault.cause is FaultCause.BUSY
    io = cam.io
    assert isinstance(io, EmulatedIo) and io.fds == {}
