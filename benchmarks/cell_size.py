"""Choice of the height-grid cell size, by measurement.

    python benchmarks/cell_size.py [--duration 30]

For each cell size: the boxes and tools scenarios at 640x480 (seed 1), fused
|error| p95 of box length / width / height, missed and phantom objects, and the
median time per frame of the loop (the same runner the cell uses: pipeline, tracker).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Iterator

import numpy as np

from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario
from tofcell.hw.sim.score import score


def run(name: str, cell_m: float, duration_s: float) -> tuple[str, int, int, float]:
    s = load_scenario(name)
    cell = SimCell(s, 1)
    n = round(duration_s * s.fps)
    cal = calibrate([cell.frame(i) for i in range(20)])
    frames = [cell.frame(i) for i in range(20, n)]
    ms: list[float] = []

    def timed() -> Iterator[Frame]:
        """The frames, timing the loop from one request for a frame to the next."""
        for f in frames:
            t = time.perf_counter()
            yield f
            ms.append((time.perf_counter() - t) * 1000)

    out = ListSink()
    Runner(cal, sinks=[out], pipeline_config=PipelineConfig(cell_m=cell_m)).run(timed())
    results = [r.to_dict() for r in out.results]
    sc = score(results, cell.ground_truth(), 20 / s.fps, n / s.fps)
    e = sc.box_errors_mm()
    p95 = " / ".join(
        f"{np.percentile(np.abs(e[k]), 95):.2f}" if e[k].size else "-"
        for k in ("length", "width", "height")
    )
    return p95, len(sc.missed), len(sc.phantoms), float(np.median(ms))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.duration:.0f} s per run"
    )
    print(
        "| cell mm | boxes p95 L/W/H mm | boxes missed / phantoms | tools missed / phantoms "
        "| pipeline median ms (boxes) |"
    )
    print("|---|---|---|---|---|")
    for cell_m in (0.003, 0.005, 0.0075, 0.010):
        p95, mb, pb, ms = run("boxes", cell_m, args.duration)
        _, mt, pt, _ = run("tools", cell_m, args.duration)
        print(f"| {cell_m * 1000:g} | {p95} | {mb} / {pb} | {mt} / {pt} | {ms:.1f} |")


if __name__ == "__main__":
    main()
