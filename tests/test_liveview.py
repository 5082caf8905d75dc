"""The live view with a real WebSocket client speaking Foxglove's protocol while the
main job streams: it receives and decodes depth, scene and status; a client that
stops reading holds up neither the other client nor the frame loop."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import websockets
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from websockets.typing import Subprotocol

from tests.conftest import ANY_PORT, NO_LOG
from tofcell.app.cell import RunConfig, calibrate_from_camera, run
from tofcell.app.config import CalibrationSection, CameraSection, CellConfig
from tofcell.app.records import Stats
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.liveview import JSON_TOPICS, PROTO_TOPICS, LiveSection, LiveViewSink
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.camera import open_camera
from tofcell.hw.sim.scenario import load_scenario

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"
#: the simulator stamps frame i with device time i / fps: a depth image's timestamp
#: says which frame it is
FPS = load_scenario(str(SCENARIO)).fps
#: the subprotocol of foxglove-sdk 0.30 (Foxglove's WebSocket protocol)
SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
TOPICS = {"/tof/depth", "/cell/scene", "/cell/status"}
#: the stalled client's socket receive buffer: small, so that its share of the
#: kernel's buffers is full within seconds (with Linux's autotuning a client that
#: stops reading takes in up to tcp_rmem's maximum, here 32 MB, before the server's
#: per-client backlog even starts to fill)
STALLED_RCVBUF_BYTES = 4096
#: the frame (of 180) at which the stalled client reads what reached it: by then the
#: server's backlog for it (live.backlog 64 messages: some 20 frames) has long been full
CATCH_UP_AT = 120


@pytest.fixture(scope="module")
def calibration() -> BeltCalibration:
    """The calibration the run would make from its first frames, made beforehand from
    the same frames: a realtime run that calibrates at start skips frames while a
    loaded machine is slow and then finds the first object on the belt."""
    with open_camera(f"sim://{SCENARIO}?seed=4&frames=20") as cam:
        return calibrate_from_camera(cam, CalibrationSection())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def connect(
    port: int, rcvbuf_bytes: int | None = None, timeout_s: float = 60.0
) -> websockets.ClientConnection:
    loop = asyncio.get_running_loop()
    t_end = loop.time() + timeout_s
    while True:
        sock = socket.socket()
        if rcvbuf_bytes is not None:  # before connect: it sets the window offered
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        sock.setblocking(False)
        try:
            await loop.sock_connect(sock, ("127.0.0.1", port))
            return await websockets.connect(
                f"ws://127.0.0.1:{port}",
                sock=sock,
                subprotocols=[SUBPROTOCOL],
                max_queue=1 if rcvbuf_bytes is not None else 16,
            )
        except OSError:
            sock.close()
            if loop.time() > t_end:
                raise
            await asyncio.sleep(0.1)


@dataclass
class Seen:
    """What a client received: decoded messages by topic, the frame counter of each
    depth image, and the server's error status messages."""

    got: dict[str, list[Any]] = field(default_factory=lambda: {t: [] for t in TOPICS})
    depth_frames: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def add(self, raw: bytes, subs: dict[int, str]) -> None:
        if raw[0] != 1:  # 1: message data
            return
        sub_id, _log_ns = struct.unpack_from("<IQ", raw, 1)
        topic = subs.get(sub_id)
        payload = raw[13:]
        if topic == "/tof/depth":
            img = RawImage()
            img.ParseFromString(payload)
            self.got[topic].append(img)
            device_ns = img.timestamp.seconds * 1_000_000_000 + img.timestamp.nanos
            self.depth_frames.append(round(device_ns * FPS / 1e9))
        elif topic == "/cell/scene":
            u = SceneUpdate()
            u.ParseFromString(payload)
            self.got[topic].append(u)
        elif topic is not None:
            self.got[topic].append(json.loads(payload))


async def catch_up(
    stalled: websockets.ClientConnection, seen: Seen, subs: dict[int, str], frame: int
) -> None:
    """Read the stalled client until it has a depth image of ``frame`` or later."""
    while not seen.depth_frames or seen.depth_frames[-1] < frame:
        try:
            raw = await asyncio.wait_for(stalled.recv(), 10.0)
        except (TimeoutError, websockets.ConnectionClosed):
            return
        if isinstance(raw, bytes):
            seen.add(raw, subs)


async def watch(port: int, stop: threading.Event, stall: bool) -> tuple[Seen, Seen | None]:
    """A client that subscribes to :data:`TOPICS` as they are advertised and reads
    until the run has ended. With ``stall``, a second client subscribes to the same
    and reads nothing until the first has a depth image of frame :data:`CATCH_UP_AT`;
    then it reads until it has one of that frame too (what its buffers held, then what
    the server kept for it), and stops reading again."""
    seen = Seen()
    ws = await connect(port)
    stalled = await connect(port, STALLED_RCVBUF_BYTES) if stall else None
    late = Seen()
    caught_up = False
    sub_next = 1
    subs: dict[int, str] = {}
    try:
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break  # the run ended and its server with it: what came is what we have
            if isinstance(raw, bytes):
                seen.add(raw, subs)
                frame = seen.depth_frames[-1] if seen.depth_frames else -1
                if stalled is not None and not caught_up and frame >= CATCH_UP_AT:
                    await catch_up(stalled, late, subs, frame)
                    caught_up = True
                continue
            msg = json.loads(raw)
            if msg.get("op") == "status" and msg.get("level") == 2:  # 2: error
                seen.errors.append(msg.get("message", ""))
            if msg.get("op") == "advertise":
                new = []
                for ch in msg["channels"]:
                    if ch["topic"] in TOPICS:
                        subs[sub_next] = ch["topic"]
                        new.append({"id": sub_next, "channelId": ch["id"]})
                        sub_next += 1
                if new:
                    req = json.dumps({"op": "subscribe", "subscriptions": new})
                    await ws.send(req)
                    if stalled is not None:
                        await stalled.send(req)
    finally:
        await ws.close()
        if stalled is not None:
            # once the run has ended, read it out, so that the server's connection to
            # it can end (the server closing the reading client's connection is not
            # the end of the run: the stop waits for the stalled client)
            await asyncio.to_thread(stop.wait, 60.0)
            await catch_up(stalled, Seen(), subs, 1 << 62)
            await stalled.close()
    return seen, late if stalled is not None else None


def live_run(
    calibration: BeltCalibration, stall: bool
) -> tuple[Seen, Seen | None, Stats, ListSink]:
    port = free_port()
    cell = CellConfig(
        camera=CameraSection(f"sim://{SCENARIO}?seed=4&realtime=1"),
        runner=RunnerConfig(status_every_s=0.5),
        modbus=ANY_PORT,
        log=NO_LOG,
        live=LiveSection(enabled=True, port=port),
    )
    out = ListSink()
    stop = threading.Event()
    seen: list[tuple[Seen, Seen | None]] = []

    def client() -> None:
        seen.append(asyncio.run(watch(port, stop, stall)))

    t = threading.Thread(target=client)
    t.start()
    try:
        stats = run(RunConfig(cell, calibration=calibration), [out])
    finally:
        stop.set()
        t.join(60)
    assert seen, "the WebSocket client did not finish"
    return seen[0][0], seen[0][1], stats, out


def test_a_client_finds_every_channel_advertised_when_it_connects() -> None:
    """No channel is created while a client is connected (foxglove-sdk can refuse a
    subscription to a channel advertised then: docs/logging.md)."""
    sink = LiveViewSink(LiveSection(enabled=True, port=0))

    async def first_advertise() -> set[str]:
        ws = await connect(sink.port)
        try:
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10.0))
                if msg.get("op") == "advertise":
                    return {ch["topic"] for ch in msg["channels"]}
        finally:
            await ws.close()

    try:
        first = asyncio.run(first_advertise())
        assert first == {*PROTO_TOPICS, *JSON_TOPICS}
        # what a technician's Foxglove panels open (docs/logging.md), spelled out
        assert first == {"/tof/depth", "/cell/scene", "/tf", "/cell/results", "/cell/status"}
    finally:
        sink.close()


def test_a_foxglove_client_receives_depth_scene_and_status_while_the_cell_runs(
    calibration: BeltCalibration,
) -> None:
    seen, _, stats, _ = live_run(calibration, stall=False)
    depth, scene, status = (seen.got[t] for t in ("/tof/depth", "/cell/scene", "/cell/status"))
    said = f"{len(depth)} depth, {len(scene)} scene, {len(status)} status; {seen.errors}; {stats}"
    assert not seen.errors, said  # e.g. "Unknown channel ID": a subscription refused
    assert depth, said
    assert all(d.encoding == "16UC1" and (d.width, d.height) == (320, 240) for d in depth)
    assert scene and status and "counter" in status[0], said
    assert any(len(u.entities) > 0 for u in scene), said  # objects on the belt, in 3-D


def test_a_client_that_stops_reading_holds_up_neither_the_loop_nor_others(
    calibration: BeltCalibration, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("WARNING", logger="tofcell.live"):
        seen, late, stats, out = live_run(calibration, stall=True)
    assert late is not None
    frames, late_frames = seen.depth_frames, late.depth_frames
    said = (
        f"reading client: {len(frames)} depth, {len(seen.got['/cell/status'])} status, "
        f"errors {seen.errors}; stalled client: depth of frames {late_frames}; {stats}"
    )
    assert not seen.errors, said
    # the stalled client got the frames its buffers held, then those the server kept
    # for it (the newest live.backlog messages): the server dropped the oldest of its
    # backlog, frames the reading client got
    lost = [f for f in frames if min(late_frames) < f < max(late_frames) and f not in late_frames]
    assert len(lost) >= 20, said
    # ... and meanwhile the server went on sending to the reading client, and the
    # loop went on: status records of frames a second and more after the first loss
    counters = [s["counter"] for s in seen.got["/cell/status"]]
    assert len([f for f in frames if f > lost[0]]) >= 20, said
    assert max(counters, default=0) > lost[0] + FPS, (lost[0], counters, said)
    # the run ended with all its results; at its end the stalled client had stopped
    # reading again: the server's stop waited for it (bounded) and left it
    assert len(out.results) == stats.results == 3, said
    assert "holds the server's stop" in caplog.text, said
