"""Thin plates in noisy cells at both widths: found, missed, extra, and views with
shape features (the teaching of a class needs them).

    python benchmarks/thin_plates.py [--cells 100] [--widths 640,320] [--count 6] [--seed 1]
                                     [--kind plate] [--smooth-max-pixels N] [--detail]

Per cell and width: the cell's empty-belt calibration, then a stream of ``--count``
plates of the simulator's family (random stable poses, +-15 % sizes; the tools
part's stream of ``benchmarks/robustness.py``) through the pipeline, tracker and
the features' stage, scored against the ground truth. Development cells only (below
1000): it is for finding out why (issue 21: held-out cell 1004 at 640x480 refused to
teach plates, "no object with shape features tracked"). ``--kind box`` streams boxes
instead, and ``--smooth-max-pixels`` overrides ``pipeline.mask.smooth_max_pixels`` (the
cells that hold at most this many of the empty belt's pixels take the plain 5 x 5 mean
test of a thin object, the others the guarded one; default 2).
``--detail`` prints each missed object and each extra result (with the object nearest
it then).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from robustness import CAL_FRAMES, empty_calibration, run, stream, with_stream

from tofcell.app.config import CellConfig
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell
from tofcell.hw.sim.score import score, truth_xy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="100")
    ap.add_argument("--widths", default="640,320")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kind", default="plate")
    ap.add_argument("--smooth-max-pixels", type=int)
    ap.add_argument("--detail", action="store_true", help="print the missed and extra")
    a = ap.parse_args()
    config = CellConfig()
    if a.smooth_max_pixels is not None:
        p = config.pipeline
        mask = dataclasses.replace(p.mask, smooth_max_pixels=a.smooth_max_pixels)
        config = dataclasses.replace(config, pipeline=dataclasses.replace(p, mask=mask))
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    print(f"kind {a.kind}, mask.smooth_max_pixels {config.pipeline.mask.smooth_max_pixels}")
    print(
        "| cell | px | objects | results | missed | extra | views with features per result "
        "| heights mm |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for c in (int(x) for x in a.cells.split(",")):
        if c >= HELD_OUT_FIRST:
            sys.exit(f"thin_plates: cell {c} is held out: development cells only")
        for w in (int(x) for x in a.widths.split(",")):
            s0 = random_cell(c, w)
            cal = empty_calibration(s0, config)
            s = with_stream(s0, stream((a.kind,), a.count), a.seed)
            results, cell = run(s, a.seed, cal, config, True)
            dicts = [r.to_dict() for r in results]
            sc = score(dicts, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)
            views = [len(r.track.frame_features) for r in results]
            heights = [round(1e3 * r.track.height_m) for r in results]
            print(
                f"| {c} | {w} | {a.count} | {len(results)} | {len(sc.missed)} | "
                f"{len(sc.phantoms)} | {views or '-'} | {heights or '-'} |"
            )
            if a.detail:
                for o in sc.missed:
                    size = [round(1e3 * v) for v in o["size_m"]]
                    print(f"  missed: {o['kind']} {size} mm, entered {o['t_enter_s']:.1f} s")
                truth = cell.ground_truth()
                for r in sc.phantoms:
                    t = r["t_last_ns"] * 1e-9
                    at = (r["x_mm"] / 1e3, r["y_mm"] / 1e3)
                    near = min(
                        truth["objects"],
                        key=lambda o: float(np.hypot(*np.subtract(truth_xy(o, t, truth), at))),
                    )
                    nx, ny = truth_xy(near, t, truth)
                    print(
                        f"  extra: {r['length_mm']:.0f} x {r['width_mm']:.0f} x "
                        f"{r['height_mm']:.0f} mm at x {r['x_mm']:.0f} y {r['y_mm']:.0f} mm, "
                        f"{t:.1f} s, first {r['t_first_ns'] * 1e-9:.1f} s; nearest object "
                        f"{near['id']} {near['kind']} at x {1e3 * nx:.0f} y {1e3 * ny:.0f} mm"
                    )


if __name__ == "__main__":
    main()
