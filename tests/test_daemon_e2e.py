"""End to end, as systemd runs it: ``tofcell run`` on the simulated cell (real time)
with a temporary configuration, READY=1 / STATUS / WATCHDOG=1 on a real NOTIFY_SOCKET,
a PLC taking the results over Modbus, SIGTERM, the exit status, and the last MCAP
file: valid, replaying with identical results; no result lost on the way."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tofcell.app.cli import main
from tofcell.app.sinks.modbus.plc import PlcError, PlcPoller

E2E = Path(__file__).parent / "data" / "e2e.toml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_run_as_a_notify_service_until_sigterm(tmp_path: Path) -> None:
    rec, calib = tmp_path / "empty.mcap", tmp_path / "calib.json"
    sim = ["sim", "--scenario", str(E2E), "--seed", "4", "--duration", "1.4", "--out", str(rec)]
    assert main(sim) == 0
    assert main(["calibrate", "--input", str(rec), "--frames", "0:20", "--out", str(calib)]) == 0
    port, logs, results = free_port(), tmp_path / "logs", tmp_path / "results.jsonl"
    cfg = tmp_path / "cell.toml"
    cfg.write_text(
        f'[camera]\nuri = "sim://{E2E}?seed=4&realtime=1"\n'
        f'[calibration]\nfile = "{calib}"\n'
        f'[log]\ndir = "{logs}"\n'
        f"[modbus]\nport = {port}\n"
        "[runner]\nstatus_every_s = 0.5\n",
        encoding="utf-8",
    )
    sock_path = f"/tmp/tofcell-e2e-{os.getpid()}.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(sock_path)
    env = {**os.environ, "NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "2000000"}
    for name in ("TOFCELL_CAMERA", "TOFCELL_CALIBRATION", "TOFCELL_MODEL", "TOFCELL_CONFIG"):
        env.pop(name, None)
    tofcell = Path(sys.executable).parent / "tofcell"
    argv = [str(tofcell), "run", "--config", str(cfg), "--results", str(results)]
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    messages: list[str] = []
    taken: list[dict[str, int]] = []
    done = threading.Event()

    async def plc() -> None:
        """The PLC: take every result until the cell has exited."""
        while not done.is_set():
            try:
                async with PlcPoller("127.0.0.1", port, timeout_s=0.5) as p:
                    while not done.is_set():
                        r = await p.take()
                        if r is not None:
                            taken.append(r)
                        await asyncio.sleep(0.02)
            except PlcError:
                await asyncio.sleep(0.1)  # not listening yet, or gone

    ready = threading.Event()

    def listen() -> None:
        """systemd's side: read every notification until the socket closes."""
        notify.settimeout(0.2)
        while not done.is_set():
            try:
                m = notify.recv(4096).decode()
            except TimeoutError:
                continue
            messages.append(m)
            if m.startswith("READY=1"):
                ready.set()

    listener = threading.Thread(target=listen)
    listener.start()
    try:
        assert ready.wait(600), messages  # a cold numba cache compiles first
        t = threading.Thread(target=lambda: asyncio.run(plc()))
        t.start()
        deadline = time.monotonic() + 120
        # the first result comes at about 9 s of the 12 s scene: SIGTERM while it streams
        while not taken and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert taken, (proc.poll(), messages)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
        time.sleep(0.5)  # the last notifications
        done.set()
        t.join(30)
        listener.join(30)
    finally:
        if proc.poll() is None:
            proc.kill()
        done.set()
        notify.close()
        os.unlink(sock_path)
    assert proc.returncode == 0, err[-3000:]
    assert "end of stream" not in err, "the stream ended before SIGTERM stopped the run"
    text = "\n".join(messages)
    assert "READY=1" in text and "STOPPING=1" in text
    assert "WATCHDOG=1" in text
    assert "STATUS=running at" in text and "STATUS=calibrating" not in text  # a file given
    # no result lost: the PLC took every one the run reported, in order
    lines = [json.loads(x) for x in results.read_text().splitlines()]
    assert [r["result_id"] for r in lines] == [r["result_id"] for r in taken]
    assert len(lines) >= 1
    # the last MCAP file: complete (no .active left), and its replay gives the same results
    assert not list(logs.glob("*.active"))
    last = sorted(logs.glob("*.mcap"))[-1]
    replayed = tmp_path / "replayed.jsonl"
    code = main(["replay", str(last), "--results", str(replayed), "--compare"])
    assert code == 0
    assert replayed.read_text().splitlines() == results.read_text().splitlines()
