"""Round shapes through the pipeline without a model, in development cells: how many
results come out of kind box (the cuboid test must call none a box).

    python benchmarks/round_kinds.py [--cells 100,9,16] [--width 320] [--seeds 1,2]
                                     [--kinds pipe,drum,helmet,bowl] [--count 16]

Per cell and object seed: calibration on the cell's empty belt, then a stream of
``--count`` objects of ``--kinds`` drawn from their families (sizes +-15 %, as
``benchmarks/robustness.py`` draws them; some dark), through the runner with the
default configuration and no classifier; prints the results, how many are of kind
box and their length x width. Development cells only (below 1000): the noisy tilted
cells 100, 9 and 16 are where a lying pipe's top is flat within its band.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness import empty_calibration, run, stream, with_stream

from tofcell.app.config import CellConfig
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="100,9,16")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--kinds", default="pipe,drum,helmet,bowl")
    ap.add_argument("--count", type=int, default=16)
    a = ap.parse_args()
    cells = [int(c) for c in a.cells.split(",")]
    if any(c >= HELD_OUT_FIRST for c in cells):
        sys.exit(f"round_kinds: cells from {HELD_OUT_FIRST} on are held out: development only")
    kinds = tuple(a.kinds.split(","))
    config = CellConfig()
    t0 = time.perf_counter()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (shared)")
    print("| cell | px | object seed | results | of kind box | boxes L x W mm |")
    print("|---|---|---|---|---|---|")
    total = boxes = 0
    for c in cells:
        s0 = random_cell(c, a.width)
        cal = empty_calibration(s0, config)
        for seed in (int(v) for v in a.seeds.split(",")):
            s = with_stream(s0, stream(kinds, a.count), seed)
            results, _ = run(s, seed, cal, config, False)
            found = [r.to_dict() for r in results]
            box = [
                f"{d['length_mm']:.0f} x {d['width_mm']:.0f}" for d in found if d["kind"] == "box"
            ]
            total += len(found)
            boxes += len(box)
            listed = ", ".join(box) or "-"
            row = f"| {c} | {a.width} | {seed} | {len(found)} | {len(box)} | {listed} |"
            print(row, flush=True)
    print(f"{boxes} of {total} results of kind box; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
