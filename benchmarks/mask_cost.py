"""Cost of the object mask (stage 3) per frame: the thin-object square guarded, plain,
and the per-cell test alone, on the same frames in one process.

    python benchmarks/mask_cost.py [--cell 16] [--width 640] [--frames 30] [--repeat 5]

Frames of a development cell's box stream (``benchmarks/robustness.py``'s, object seed
1) with boxes in view, projected once; then the mask as the pipeline runs it
(``tofcell.app.vision.segment.scene_mask``) in three variants taking turns within each
pass: the default (guarded square where cells hold more than 2 pixels), the square of
every cell over every cell, unguarded (no pixel counts: the rule before the pixel
limit), and the per-cell test alone (``smooth_cells = 1``). Prints each variant's
median ms per frame (p10-p90) and its ratio to the per-cell test (median over the
passes of the ratio of the pass medians).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from robustness import CAL_FRAMES, empty_calibration, stream, with_stream

from tofcell.app.config import CellConfig
from tofcell.app.vision.grid import project
from tofcell.app.vision.scene import build_scene
from tofcell.app.vision.segment import object_mask, scene_mask
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import random_cell


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", type=int, default=16)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    config = CellConfig()
    pc = config.pipeline
    s0 = random_cell(a.cell, a.width)
    sc = build_scene(empty_calibration(s0, config), pc)
    s = with_stream(s0, stream(("box",), 8), 1)
    cell = SimCell(s, 1)
    first = CAL_FRAMES + int(4.0 * s.fps)  # boxes in view
    grids = [project(cell.frame(i), sc, None)[0] for i in range(first, first + a.frames)]
    mask = pc.mask
    variants = {
        "default (guarded)": lambda g: scene_mask(g, sc, mask),
        "plain square everywhere": lambda g: object_mask(g.height_m, mask, sc.cell_noise_m),
        "per-cell test alone": lambda g: object_mask(
            g.height_m, dataclasses.replace(mask, smooth_cells=1), sc.cell_noise_m
        ),
    }
    times: dict[str, list[float]] = {k: [] for k in variants}
    pass_medians: dict[str, list[float]] = {k: [] for k in variants}
    for fn in variants.values():  # warm-up
        fn(grids[0])
    for _ in range(a.repeat):
        this = {k: [] for k in variants}
        for g in grids:
            for k, fn in variants.items():
                t = time.perf_counter()
                fn(g)
                this[k].append(1e3 * (time.perf_counter() - t))
        for k in variants:
            times[k] += this[k]
            pass_medians[k].append(float(np.median(this[k])))
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    print(f"cell {a.cell} at {a.width}: {sc.nx} x {sc.ny} cells, {a.frames} frames x {a.repeat}")
    print("| variant | ms per frame, median (p10-p90) | ratio to the per-cell test |")
    print("|---|---|---|")
    base = pass_medians["per-cell test alone"]
    for k in variants:
        t = np.array(times[k])
        r = np.median(np.array(pass_medians[k]) / np.array(base))
        p10, p50, p90 = np.percentile(t, [10, 50, 90])
        print(f"| {k} | {p50:.2f} ({p10:.2f}-{p90:.2f}) | {r:.2f} |")


if __name__ == "__main__":
    main()
