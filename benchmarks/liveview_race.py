"""foxglove-sdk's subscribe race, reproduced without tofcell (docs/logging.md, live view).

Each trial starts a foxglove-sdk WebSocket server, connects one client (the
``websockets`` package, as the tests' client), and then creates three channels and
logs to them at 30 Hz (one of 150 kB, like a 320x240 16UC1 depth image, two small
ones). The client subscribes to each channel as soon as it is advertised. With
``--order after`` the channels are created after the client connected (the live
view's old way); with ``--order before`` before the server starts (its way now).
Counted: the trials in which the server answered a subscribe with "Unknown channel
ID" and the client got no message of that channel.

    .venv/bin/python benchmarks/liveview_race.py --order after --trials 15
    .venv/bin/python benchmarks/liveview_race.py --order before --trials 15

The race needs a busy machine to show (it is a window of a few instructions in the
server); run a CPU-bound process beside it (``--busy 1`` starts one).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import threading
import time
from typing import Any

import foxglove
import websockets
from websockets.typing import Subprotocol

SUBPROTOCOL = Subprotocol("foxglove.sdk.v1")
TOPICS = ("/tof/depth", "/cell/scene", "/cell/status")
DEPTH_BYTES = 153_600


def channels(ctx: Any) -> dict[str, Any]:
    schema = foxglove.Schema(name="blob", encoding="jsonschema", data=b"{}")
    return {
        t: foxglove.Channel(t, schema=schema, message_encoding="json", context=ctx) for t in TOPICS
    }


def publish(chans: dict[str, Any], stop: threading.Event) -> None:
    depth, small = b"d" * DEPTH_BYTES, b"s" * 2000
    t_next = time.monotonic()
    while not stop.is_set():
        chans["/tof/depth"].log(depth)
        chans["/cell/scene"].log(small)
        chans["/cell/status"].log(small)
        t_next += 1 / 30
        time.sleep(max(0.0, t_next - time.monotonic()))


async def client(port: int, seconds: float, connected: threading.Event) -> dict[str, Any]:
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
    connected.set()
    subs: dict[int, str] = {}
    counts = dict.fromkeys(TOPICS, 0)
    errors: list[str] = []
    loop = asyncio.get_running_loop()
    t_end = loop.time() + seconds
    while loop.time() < t_end:
        try:
            raw = await asyncio.wait_for(ws.recv(), 0.5)
        except TimeoutError:
            continue
        if isinstance(raw, bytes):
            if raw[0] == 1 and (t := subs.get(int.from_bytes(raw[1:5], "little"))):
                counts[t] += 1
            continue
        msg = json.loads(raw)
        if msg.get("op") == "status" and msg.get("level") == 2:
            errors.append(msg.get("message", ""))
        elif msg.get("op") == "advertise":
            new = []
            for ch in msg["channels"]:
                if ch["topic"] in TOPICS:
                    subs[len(subs) + 1] = ch["topic"]
                    new.append({"id": len(subs), "channelId": ch["id"]})
            if new:
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
    await ws.close()
    return {"counts": counts, "errors": errors}


def trial(order: str, seconds: float) -> dict[str, Any]:
    ctx = foxglove.Context()
    chans = channels(ctx) if order == "before" else {}
    server = foxglove.start_server(port=0, context=ctx)
    connected, stop = threading.Event(), threading.Event()

    def produce() -> None:
        connected.wait(10)
        time.sleep(0.3)  # the client waits in recv() when the channels appear
        publish(chans or channels(ctx), stop)

    pub = threading.Thread(target=produce)
    pub.start()
    try:
        return asyncio.run(client(server.port, seconds, connected))
    finally:
        stop.set()
        pub.join()
        server.stop()


def busy() -> None:
    while True:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--order", choices=("before", "after"), required=True)
    ap.add_argument("--trials", type=int, default=15)
    ap.add_argument("--seconds", type=float, default=1.5, help="per trial")
    ap.add_argument("--busy", type=int, default=0, help="CPU-bound processes beside it")
    a = ap.parse_args()
    hogs = [multiprocessing.Process(target=busy, daemon=True) for _ in range(a.busy)]
    for h in hogs:
        h.start()
    refused = 0
    try:
        for i in range(a.trials):
            r = trial(a.order, a.seconds)
            missing = [t for t, n in r["counts"].items() if n == 0]
            refused += bool(r["errors"])
            print(f"trial {i + 1}: messages {r['counts']}; errors {r['errors']}; none of {missing}")
    finally:
        for h in hogs:
            h.terminate()
    when = "after the client connected" if a.order == "after" else "before the server started"
    print(f"channels created {when}: {refused} of {a.trials} trials with 'Unknown channel ID'")


if __name__ == "__main__":
    main()
