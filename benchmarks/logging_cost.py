"""What the MCAP log costs at 640x480: MB per hour and writer CPU per compression,
and the frame loop's per-frame time with the log on and off.

    .venv/bin/python benchmarks/logging_cost.py [--frames 150] [--repeat 3]

Renders ``--frames`` frames of the default cell with boxes and tools (640x480, its
30 fps) once, after 20 frames of empty belt to calibrate on. Then:

1. the writer alone (no pipeline): each compression writes the same frames and
   their detections into a fresh file; CPU seconds of this process per frame
   (``time.process_time``) and file size, scaled to MB per hour at 30 fps;
2. the frame loop (the runner the cell uses, not live) over the same frames, with
   no log and with the log (zstd) behind its own thread, ``--repeat`` times each,
   alternating: per-frame wall time p50 and p99 of the loop and the frames per
   second.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tofcell.app.records import FrameReport, RunContext
from tofcell.app.runner import Runner
from tofcell.app.sinks.base import Sink
from tofcell.app.sinks.mcaplog import LogSection, LogSink, McapLogWriter
from tofcell.app.vision.pipeline import FrameObjects
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario


class FrameTimes(Sink):
    """The time between frame events: the loop's per-frame time."""

    name = "times"
    wants_frames = True

    def __init__(self) -> None:
        self.t: list[float] = []

    def frame(self, report: FrameReport) -> None:
        self.t.append(time.perf_counter())


def render(n: int) -> tuple[list, list]:
    s = load_scenario("default")
    cell = SimCell(s, seed=2)
    empty = [cell.frame(i) for i in range(20)]
    first = int(s.stream.empty_s * s.fps) + 1
    frames = [cell.frame(i) for i in range(first, first + n)]
    return empty, frames


def writer_cost(frames: list, compression: str, tmp: Path) -> tuple[float, float]:
    """(CPU ms per frame, MB per hour at 30 fps) of the writer alone."""
    d = tmp / compression
    w = McapLogWriter(LogSection(dir=str(d), compression=compression))
    w.open(RunContext("bench"))
    c0 = time.process_time()
    for f in frames:
        w.frame(FrameReport(f, FrameObjects(f.counter, f.device_ns), None))
    w.close()
    cpu = time.process_time() - c0
    size = sum(p.stat().st_size for p in d.glob("*.mcap"))
    return 1000 * cpu / len(frames), size / len(frames) * 30 * 3600 / 1e6


def loop_times(cal, frames: list, log_dir: Path | None) -> tuple[float, float, float]:
    times = FrameTimes()
    sinks: list[Sink] = [times]
    if log_dir is not None:
        sinks.append(LogSink(LogSection(dir=str(log_dir), queue_size=256)))
    runner = Runner(cal, sinks=sinks)
    t0 = time.perf_counter()
    runner.run(iter(frames))
    wall = time.perf_counter() - t0
    dt = np.diff(times.t) * 1000
    return float(np.percentile(dt, 50)), float(np.percentile(dt, 99)), len(frames) / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    empty, frames = render(args.frames)
    cal = calibrate(empty)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        # the simulator's amplitude is fractional (logged 32FC1); a camera's is whole
        # counts (16UC1): both are measured
        camera_like = [
            dataclasses.replace(f, amplitude=np.rint(f.amplitude).astype(np.float32))
            for f in frames
        ]
        print("| frames | compression | writer CPU ms/frame | MB per hour at 30 fps |")
        print("|---|---|---:|---:|")
        for label, fs in (
            ("simulator (amplitude 32FC1)", frames),
            ("camera-like (16UC1)", camera_like),
        ):
            for comp in ("none", "lz4", "zstd"):
                cpu, mbh = writer_cost(fs, comp, tmp / label[:3])
                print(f"| {label} | {comp} | {cpu:.2f} | {mbh:,.0f} |")
        rows: dict[str, list[tuple[float, float, float]]] = {"off": [], "on (zstd)": []}
        loop_times(cal, frames[:10], None)  # warm-up: numba compiles
        for k in range(args.repeat):
            rows["off"].append(loop_times(cal, frames, None))
            rows["on (zstd)"].append(loop_times(cal, frames, tmp / f"loop{k}"))
        print()
        print("| log | loop p50 ms/frame | loop p99 ms/frame | frames/s | runs |")
        print("|---|---:|---:|---:|---:|")
        for name, rs in rows.items():
            p50 = statistics.median(r[0] for r in rs)
            p99 = statistics.median(r[1] for r in rs)
            fps = statistics.median(r[2] for r in rs)
            print(f"| {name} | {p50:.1f} | {p99:.1f} | {fps:.1f} | {len(rs)} |")


if __name__ == "__main__":
    main()
