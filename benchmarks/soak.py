"""The cell daemon over a long run: memory and per-frame time over one hour of cell
time, and the share of a real-time source's frames processed (issue 18, must show).

    python benchmarks/soak.py [--factor 2] [--soak-frames 108000] [--soak-max-s 0] [--live-s 60]
                              [--parts replay,readme,soak] [--model default]

Every part runs :func:`tofcell.app.cell.run`, the composition root of ``tofcell run``
(its capture thread, its calibration from the camera's first frames, its sinks), with
the MCAP log on (a temporary folder, its cap small: ``max_total_mb`` 400, files of 100
MB), the Modbus server on port 0 and a simulated PLC (a :class:`PlcPoller` in its own
thread with its own event loop: reads the result block every 20 ms and acknowledges
each result, as ``tofcell plc`` does).

- ``replay``: a 30 fps 640x480 recording of the default cell (made once with
  ``tofcell sim``, kept in ``build/soak/``) read back in real time
  (``replay://REC.mcap?realtime=1``) for ``--live-s`` seconds: the recording's frames
  the loop processed from its first (``frames / (frames + overrun + dropped)``) and
  the process's CPU from ready to the end (``time.process_time`` over wall time, in
  cores: every thread of the process, the log's writer and the Modbus server's
  included).
- ``readme``: the README's run command, the simulator in the process
  (``sim://default?realtime=1``, 640x480), for ``--live-s`` seconds: the camera's
  frames the loop processed, from the run's stats (frames, lost by reason, those that
  passed while starting).
- ``soak``: ``--soak-frames`` frames of the default cell at 1/``--factor`` of its
  resolution (the scenario scaled, same field of view), not in real time
  (``endless=1``: the random stream goes on), processed as fast as the machine does.
  A frame sink last in the runner's list samples the resident memory (``VmRSS`` of
  ``/proc/self/status``) every ``--rss-every`` frames and takes each frame's time: from
  the start of ``Pipeline.process`` (wrapped here to note the time) to the frame sink
  (the pipeline, the tracker and the other frame sinks: the loop's own work on the
  frame, the grab excluded). When the count is reached it raises SIGTERM, which stops
  the run as it stops the daemon (so does ``--soak-max-s`` seconds of wall time: the
  longest span that fits). Printed: p50/p99 of that time per window of
  ``--window-s`` seconds of cell time (at 30 fps), RSS at the start (after the first
  window: warm-up, the tracker and the log's buffers filled) and at the end, and the
  slope of a least-squares line through the samples after the first window (MB per
  hour of cell time).

Each part prints its lines as it ends (flushed), so that a run cut short keeps what
it measured.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from tofcell.app.cell import RunConfig, open_plc_link, run
from tofcell.app.classify import TrackClassifier
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.reasons import Reason
from tofcell.app.records import FrameReport, Stats
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.mcaplog import LogSection
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.app.sinks.modbus.plc import PlcError, PlcPoller
from tofcell.app.sinks.modbus.server import ModbusServer
from tofcell.app.vision.pipeline import Pipeline
from tofcell.models.store import load_model, model_dir_of

FPS = 30.0
BUILD = Path("build/soak")

#: perf_counter at the start of the last Pipeline.process (the main thread's)
_T_PROCESS = [0.0]
_process = Pipeline.process


def _timed_process(self: Pipeline, frame: Any) -> Any:
    _T_PROCESS[0] = time.perf_counter()
    return _process(self, frame)


Pipeline.process = _timed_process  # type: ignore[method-assign]


def out(line: str) -> None:
    print(line, flush=True)


def rss_mb() -> float:
    """Resident memory of this process (VmRSS), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class Probe(Sink):
    """Last frame sink: each frame's time since the pipeline began on it, the RSS every
    ``rss_every`` frames; SIGTERM to the process after ``stop_after`` frames (0: never)."""

    name = "soak-probe"
    wants_frames = True

    def __init__(
        self, rss_every: int = 0, stop_after: int = 0, capacity: int = 1 << 16, max_s: float = 0.0
    ) -> None:
        self.rss_every, self.stop_after = rss_every, stop_after
        #: also stop after this many seconds of wall time from the first frame (0: never)
        self.max_s = max_s
        self._t_first = 0.0
        # allocated (and touched) now: the probe's own memory does not grow in the run
        self._frame_s = np.ones(max(capacity, stop_after + 1024))
        self._counter = np.full(len(self._frame_s), -1, dtype=np.int64)
        self._n = 0
        self.rss: list[tuple[int, float]] = []  # (frames processed, MB)
        self._stopping = False

    @property
    def frame_s(self) -> np.ndarray:
        """Each frame's time, s."""
        return self._frame_s[: self._n]

    def gaps_line(self, first_s: float = 5.0) -> str:
        """Where the source's frames the loop missed were: counters skipped within the
        first ``first_s`` seconds (at 30 fps) of the loop's frames, and after."""
        c = self._counter[: min(self._n, len(self._counter))]
        if len(c) < 2:
            return "no frames"
        gap = np.diff(c) - 1
        early = int(gap[: int(first_s * FPS)].sum())
        late = int(gap[int(first_s * FPS) :].sum())
        return f"counters skipped: {early} in the first {first_s:g} s of the loop, {late} after"

    def frame(self, report: FrameReport) -> None:
        if self._n < len(self._frame_s):
            self._frame_s[self._n] = time.perf_counter() - _T_PROCESS[0]
            self._counter[self._n] = report.frame.counter
        self._n += 1
        n = self._n
        if n == 1:
            self._t_first = time.monotonic()
        late = self.max_s and n % 30 == 0 and time.monotonic() - self._t_first >= self.max_s
        if self.rss_every and n % self.rss_every == 0:
            self.rss.append((n, rss_mb()))
        if (late or (self.stop_after and n >= self.stop_after)) and not self._stopping:
            self._stopping = True
            signal.raise_signal(signal.SIGTERM)  # as systemd stops the daemon


class Plc:
    """A simulated PLC in its own thread: take (read, ack) a result every ``poll_s``."""

    def __init__(self, port: int, poll_s: float = 0.02) -> None:
        self.port, self.poll_s = port, poll_s
        self.taken = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, name="soak-plc", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _main(self) -> None:
        asyncio.run(self._poll())

    async def _poll(self) -> None:
        seen = 0
        while not self._stop.is_set():
            try:
                async with PlcPoller("127.0.0.1", self.port) as plc:
                    while not self._stop.is_set():
                        r = await plc.take()
                        if r is not None and r["result_id"] != seen:
                            seen = r["result_id"]
                            self.taken += 1
                            continue
                        await asyncio.sleep(self.poll_s)
            except PlcError:
                self.errors += 1
                await asyncio.sleep(0.2)


def cell_config(camera: str, log_dir: Path) -> CellConfig:
    return CellConfig(
        camera=CameraSection(camera),
        modbus=ModbusSection(port=0, drain_timeout_s=1.0),
        log=LogSection(dir=str(log_dir), max_total_mb=400.0, max_file_mb=100.0, min_free_mb=0.0),
    )


def run_part(
    camera: str,
    duration_s: float,
    clf: TrackClassifier | None,
    probe: Probe,
) -> tuple[Stats, dict[str, float], Plc]:
    """One run of the main job with the log, the Modbus server, a PLC and ``probe``."""
    with tempfile.TemporaryDirectory(prefix="tofcell-soak-") as tmp:
        cell = cell_config(camera, Path(tmp) / "logs")
        link = open_plc_link(cell.modbus)
        assert isinstance(link, ModbusServer)
        plc = Plc(link.address[1])
        plc.start()
        marks: dict[str, float] = {"t0": time.monotonic()}

        def ready() -> None:
            marks["ready_wall"] = time.monotonic()
            marks["ready_cpu"] = time.process_time()

        try:
            stats = run(
                RunConfig(cell, duration_s=duration_s, classifier=clf, on_ready=ready),
                sinks=[probe],
                plc_link=link,
            )
            marks["end_wall"] = time.monotonic()
            marks["end_cpu"] = time.process_time()
        finally:
            plc.stop()
            link.stop()
        marks["log_mb"] = sum(p.stat().st_size for p in (Path(tmp) / "logs").glob("*")) / 1e6
    return stats, marks, plc


def share_line(stats: Stats) -> str:
    r = stats.reasons
    lost = r.get(Reason.OVERRUN, 0) + r.get(Reason.DROPPED, 0)
    share = stats.frames / max(1, stats.frames + lost)
    return (
        f"processed {stats.frames} of {stats.frames + lost} frames from the loop's first "
        f"({100 * share:.2f} %); {stats.starting_frames} passed while starting; "
        f"{stats.results} results; lost by reason: {stats.reasons_line() or 'none'}"
    )


def live_part(name: str, camera: str, duration_s: float, clf: TrackClassifier | None) -> None:
    probe = Probe()
    stats, m, plc = run_part(camera, duration_s, clf, probe)
    wall = m["end_wall"] - m["ready_wall"]
    cores = (m["end_cpu"] - m["ready_cpu"]) / wall
    t = probe.frame_s * 1000
    out(f"[{name}] {camera}, {duration_s:g} s, log and Modbus on")
    out(f"[{name}]   start-up to ready {m['ready_wall'] - m['t0']:.2f} s")
    out(f"[{name}]   {share_line(stats)}")
    out(
        f"[{name}]   {stats.frames / wall:.1f} frames/s processed over {wall:.1f} s from ready "
        f"to the end; CPU {cores:.2f} cores (process_time / wall); per-frame p50 "
        f"{np.percentile(t, 50):.1f} ms, p99 {np.percentile(t, 99):.1f} ms; PLC took "
        f"{plc.taken} results; log {m['log_mb']:.0f} MB on disk at the end"
    )
    out(f"[{name}]   {probe.gaps_line()}")


def recording(duration_s: float) -> Path:
    """The 640x480 30 fps recording of the default cell, made once."""
    rec = BUILD / f"default-{duration_s:g}s.mcap"
    if not rec.exists():
        BUILD.mkdir(parents=True, exist_ok=True)
        tofcell = Path(sys.executable).with_name("tofcell")
        tmp = rec.with_suffix(".part.mcap")
        cmd = [str(tofcell), "sim", "--scenario", "default", "--duration", f"{duration_s:g}"]
        subprocess.run([*cmd, "--out", str(tmp)], check=True)
        tmp.rename(rec)
    return rec


def scaled_scenario(factor: int) -> Path:
    """The default scenario's TOML with its camera at 1/``factor`` of the resolution
    (as :func:`tofcell.hw.sim.scenario.scaled`: same field of view)."""
    text = (resources.files("tofcell.hw.sim") / "scenarios" / "default.toml").read_text()
    if factor == 1:
        return Path("default")
    values: dict[str, str] = {}
    for key in ("width", "height", "fx", "fy", "cx", "cy"):
        m = re.search(rf"^{key} = ([0-9.]+)$", text, re.M)
        assert m is not None, key
        v = float(m.group(1))
        new = (
            str(int(v) // factor)
            if key in ("width", "height")
            else f"{(v + 0.5) / factor - 0.5:g}"
            if key in ("cx", "cy")
            else f"{v / factor:g}"
        )
        values[key] = new
        text = re.sub(rf"^{key} = [0-9.]+$", f"{key} = {new}", text, count=1, flags=re.M)
    text = re.sub(r'^name = "default"$', f'name = "default-{factor}"', text, count=1, flags=re.M)
    BUILD.mkdir(parents=True, exist_ok=True)
    path = BUILD / f"default-{values['width']}x{values['height']}.toml"
    path.write_text(text)
    return path


def soak_part(args: argparse.Namespace, clf: TrackClassifier | None) -> None:
    scenario = scaled_scenario(args.factor)
    camera = f"sim://{scenario}?endless=1"
    probe = Probe(args.rss_every, args.soak_frames, max_s=args.soak_max_s)
    t0 = time.monotonic()
    stats, m, plc = run_part(camera, 0.0, clf, probe)
    wall = m["end_wall"] - m["ready_wall"]
    n = len(probe.frame_s)
    out(
        f"[soak] {camera}: {n} frames ({n / FPS / 3600:.3f} h of cell time at 30 fps) in "
        f"{wall / 60:.1f} min from ready ({n / wall:.1f} frames/s; {time.monotonic() - t0:.0f} s "
        f"in all); CPU {(m['end_cpu'] - m['ready_cpu']) / wall:.2f} cores; PLC took "
        f"{plc.taken} results ({plc.errors} connection errors); {share_line(stats)}; "
        f"sink drops {stats.sink_drops or 'none'}; log {m['log_mb']:.0f} MB at the end"
    )
    per = int(args.window_s * FPS)
    t = probe.frame_s * 1000
    out("[soak] window (cell time) | frames | p50 ms | p99 ms | max ms")
    for k in range(0, n, per):
        w = t[k : k + per]
        out(
            f"[soak] {k / FPS / 60:5.0f}-{min(n, k + per) / FPS / 60:<5.0f} min | {len(w)} | "
            f"{np.percentile(w, 50):.2f} | {np.percentile(w, 99):.2f} | {w.max():.1f}"
        )
    rss = np.array(probe.rss)
    if len(rss) >= 3:
        after = rss[rss[:, 0] >= per] if (rss[:, 0] >= per).sum() >= 2 else rss
        hours = after[:, 0] / FPS / 3600
        slope, _ = np.polyfit(hours, after[:, 1], 1)
        out(
            f"[soak] RSS: first sample {rss[0, 1]:.1f} MB (frame {int(rss[0, 0])}); start "
            f"{after[0, 1]:.1f} MB (frame {int(after[0, 0])}); end {rss[-1, 1]:.1f} MB "
            f"(frame {int(rss[-1, 0])}); min {after[:, 1].min():.1f}, max {after[:, 1].max():.1f} "
            f"MB after the start; slope {slope:+.2f} MB per hour of cell time "
            f"({len(after)} samples every {args.rss_every} frames)"
        )
    out(
        "[soak] RSS samples (frame: MB): "
        + ", ".join(f"{int(f)}: {v:.1f}" for f, v in probe.rss[:: max(1, len(probe.rss) // 24)])
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="replay,readme,soak")
    ap.add_argument("--factor", type=int, default=2, help="soak resolution: 640x480 / factor")
    ap.add_argument("--soak-frames", type=int, default=108_000)
    ap.add_argument(
        "--soak-max-s", type=float, default=0.0, help="end the soak after this wall time"
    )
    ap.add_argument("--rss-every", type=int, default=900)
    ap.add_argument("--window-s", type=float, default=300.0)
    ap.add_argument("--live-s", type=float, default=60.0)
    ap.add_argument("--model", default="default")
    args = ap.parse_args()
    parts = args.parts.split(",")
    out(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()} (shared with other work: load average "
        f"{os.getloadavg()[0]:.1f})"
    )
    clf = None
    if args.model != "none":
        clf = TrackClassifier(load_model(model_dir_of(args.model)), 8)
    if "replay" in parts:
        rec = recording(args.live_s + 10)
        live_part("replay", f"replay://{rec}?realtime=1", args.live_s, clf)
    if "readme" in parts:
        live_part("readme", "sim://default?realtime=1", args.live_s, clf)
    if "soak" in parts:
        soak_part(args, clf)
    out(f"load average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
