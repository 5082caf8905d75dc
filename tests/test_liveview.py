"""The live view with a real WebSocket client speaking Foxglove's protocol while the
main job streams: it receives and decodes depth, scene and status; a client that
stops reading neither stops it nor the frame loop."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
from pathlib import Path

import websockets
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from tests.conftest import ANY_PORT, NO_LOG
from tofcell.app.cell import RunConfig, run
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.runner import RunnerConfig
from tofcell.app.sinks.liveview import LiveSection
from tofcell.app.sinks.memory import ListSink

SCENARIO = Path(__file__).parent / "data" / "e2e.toml"
#: the subprotocol of foxglove-sdk 0.30 (Foxglove's WebSocket protocol)
SUBPROTOCOL = "foxglove.sdk.v1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def connect(port: int, timeout_s: float = 60.0) -> websockets.ClientConnection:
    t_end = asyncio.get_running_loop().time() + timeout_s
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
        except OSError:
            if asyncio.get_running_loop().time() > t_end:
                raise
            await asyncio.sleep(0.1)


async def watch(
    port: int, want: set[str], stop: threading.Event, stall: bool = False
) -> dict[str, list]:
    """Subscribe to the topics in ``want`` as they are advertised; decoded messages
    by topic until each has some or ``stop``; with ``stall``, a second client
    subscribes to the same and never reads again."""
    got: dict[str, list] = {t: [] for t in want}
    ws = await connect(port)
    stalled = await connect(port) if stall else None
    topics: dict[int, str] = {}
    sub_next = 1
    subs: dict[int, str] = {}
    try:

        def enough() -> bool:  # every topic, and a scene with objects in it
            scenes = got.get("/cell/scene", [])
            return all(got.values()) and any(len(u.entities) > 0 for u in scenes)

        while not stop.is_set() and not enough():
            try:
                raw = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break  # the run ended and its server with it: what came is what we have
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg.get("op") == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        topics[ch["id"]] = ch["topic"]
                        if ch["topic"] in want:
                            subs[sub_next] = ch["topic"]
                            new.append({"id": sub_next, "channelId": ch["id"]})
                            sub_next += 1
                    if new:
                        req = json.dumps({"op": "subscribe", "subscriptions": new})
                        await ws.send(req)
                        if stalled is not None:
                            await stalled.send(req)
                continue
            op = raw[0]
            if op != 1:  # 1: message data
                continue
            sub_id, _log_time = struct.unpack_from("<IQ", raw, 1)
            topic = subs.get(sub_id)
            payload = raw[13:]
            if topic == "/tof/depth":
                img = RawImage()
                img.ParseFromString(payload)
                got[topic].append(img)
            elif topic == "/cell/scene":
                u = SceneUpdate()
                u.ParseFromString(payload)
                got[topic].append(u)
            elif topic is not None:
                got[topic].append(json.loads(payload))
    finally:
        await ws.close()
    return got


def live_run(topics: set[str], stall: bool) -> tuple[dict[str, list], object, ListSink]:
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
    got: dict[str, list] = {}

    def client() -> None:
        got.update(asyncio.run(watch(port, topics, stop, stall)))

    t = threading.Thread(target=client)
    t.start()
    try:
        stats = run(RunConfig(cell), [out])
    finally:
        stop.set()
        t.join(30)
    return got, stats, out


def test_a_foxglove_client_receives_depth_scene_and_status_while_the_cell_runs() -> None:
    got, stats, _ = live_run({"/tof/depth", "/cell/scene", "/cell/status"}, stall=False)
    depth, scene, status = got["/tof/depth"], got["/cell/scene"], got["/cell/status"]
    seen = f"{len(depth)} depth, {len(scene)} scene, {len(status)} status messages; {stats}"
    assert depth, seen
    assert all(d.encoding == "16UC1" and (d.width, d.height) == (320, 240) for d in depth)
    assert scene and status and "counter" in status[0], seen
    assert any(len(u.entities) > 0 for u in scene), seen  # objects on the belt, in 3-D


def test_a_client_that_stops_reading_holds_up_neither_the_loop_nor_others() -> None:
    got, _, out = live_run({"/cell/scene", "/cell/status"}, stall=True)
    # the reading client got its messages while the other never read again, and the
    # run ended with all its results
    assert got["/cell/scene"] and got["/cell/status"]
    assert any(len(u.entities) > 0 for u in got["/cell/scene"])
    assert out.results and len(out.results) == 3
