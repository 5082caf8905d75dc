"""Dark narrow tall boxes through the cuboid test, view by view, on a development cell.

    python benchmarks/narrow_boxes.py [--cell 30] [--width 640] [--every 3]

Four boxes placed by hand (a 225 x 98 x 175 mm box turned 78 deg at reflectivity
0.085 and at 0.5, the same box along the belt at 0.085, a 220 x 100 x 200 mm one
turned 60 deg at 0.1) pass the development cell's camera one after another; every
``--every``-th frame goes through the pipeline. Per box: its whole views, how many
the cuboid test called a box, and for each view it did not: the measured W and H and
the values of the test's parts in that view (rectangularity ``hull_fill``, the
curved-top drop ``convex_drop``, the share of points under the rectangle), recorded
by wrapping those functions of ``tofcell.app.vision.measure`` (a diagnostic: the
pipeline is otherwise untouched). Development cells only (below 1000): the box of
held-out cells 1014 and 1016 (issue 21) is found out here.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from robustness import CAL_FRAMES, empty_calibration

from tofcell.app.config import CellConfig
from tofcell.app.vision import measure
from tofcell.app.vision.pipeline import Pipeline
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell
from tofcell.hw.sim.scenario import ObjectSpec
from tofcell.hw.sim.score import truth_xy

#: (size m, y m, yaw deg, reflectivity)
BOXES = (
    ((0.225, 0.098, 0.175), -0.077, 78.0, 0.085),
    ((0.225, 0.098, 0.175), 0.05, 78.0, 0.5),
    ((0.225, 0.098, 0.175), -0.1, 0.0, 0.085),
    ((0.22, 0.10, 0.20), 0.1, 60.0, 0.1),
)


def recording(rec: dict[str, float], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapped(*a: Any, **k: Any) -> Any:
        out = fn(*a, **k)
        rec[name] = float(out)
        return out

    return wrapped


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", type=int, default=30)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--every", type=int, default=3)
    a = ap.parse_args()
    if a.cell >= HELD_OUT_FIRST:
        sys.exit(f"narrow_boxes: cell {a.cell} is held out: development cells only")
    rec: dict[str, float] = {}
    measure.hull_fill = recording(rec, "fill", measure.hull_fill)  # type: ignore[assignment]
    measure.convex_drop = recording(rec, "drop", measure.convex_drop)  # type: ignore[assignment]
    _m = measure._measure
    _m.share_within = recording(rec, "under", _m.share_within)  # type: ignore[assignment]
    config = CellConfig()
    s0 = random_cell(a.cell, a.width)
    cal = empty_calibration(s0, config)
    objs = tuple(
        ObjectSpec(
            kind="box", size_m=sz, y_m=y, yaw_deg=yaw, t_enter_s=1.0 + 3.0 * k, reflectivity=r
        )
        for k, (sz, y, yaw, r) in enumerate(BOXES)
    )
    s = dataclasses.replace(
        s0, stream=dataclasses.replace(s0.stream, random=None, objects=objs), duration_s=18.0
    )
    cell = SimCell(s, 1)
    truth = cell.ground_truth()
    pipe = Pipeline(cal, config.pipeline)
    views = np.zeros(len(objs), dtype=int)
    boxes = np.zeros(len(objs), dtype=int)
    print(f"cell {a.cell} at {a.width}, every {a.every}th frame")
    for i in range(CAL_FRAMES, s.n_frames, a.every):
        rec.clear()
        out = pipe.process(cell.frame(i))
        t = i / s.fps
        for m in out.objects:
            if m.truncated:
                continue
            k = min(
                range(len(objs)),
                key=lambda j: float(
                    np.hypot(*np.subtract(truth_xy(truth["objects"][j], t, truth), m.centre_m))
                ),
            )
            views[k] += 1
            boxes[k] += m.is_box
            if not m.is_box and len(out.objects) == 1:  # the parts' values are its own
                parts = ", ".join(f"{n} {v:.3f}" for n, v in rec.items())
                print(
                    f"  box {k} at x {m.centre_m[0]:+.2f} m: not a box, W {1e3 * m.width_m:.0f} "
                    f"H {1e3 * m.height_m:.0f} mm; {parts}"
                )
    print("| box | size mm | yaw deg | reflectivity | whole views | called box |")
    print("|---|---|---|---|---|---|")
    for k, (sz, _, yaw, r) in enumerate(BOXES):
        size = " x ".join(str(round(1e3 * v)) for v in sz)
        print(f"| {k} | {size} | {yaw:.0f} | {r} | {views[k]} | {boxes[k]} |")


if __name__ == "__main__":
    main()
