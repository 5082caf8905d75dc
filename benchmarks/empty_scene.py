"""The empty scene the thin-object test compares with: expected against measured, and
what the object mask makes of an empty belt.

    python benchmarks/empty_scene.py [--cells 1,4,16,100] [--widths 640,320] [--frames 40]

Per development cell and width: the calibration on 20 empty frames (as
``benchmarks/robustness.py``), then ``--frames`` other empty frames (another seed).
Prints

- the belt cells fit for the guarded square (``Scene.empty.usable``), the share of
  belt cells holding more than 2 of the empty belt's pixels (where the square is
  guarded) and the median noise of a cell's mean height;
- the expected empty height (``Scene.empty.height_m``, from the static scene alone)
  against the mean height the frames gave, over the belt's outer 3 cm on either side
  and over the rest (median of the cells' means, and the median |difference| per
  cell), where the surface model may not follow the belt;
- the cells of the object mask per empty frame: the default; the square of every
  cell over every cell (``smooth_max_pixels`` unbounded, unguarded); the per-cell
  test alone (``smooth_cells = 1``).

Development cells only (below 1000).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from robustness import empty_calibration

from tofcell.app.config import CellConfig
from tofcell.app.vision.grid import project
from tofcell.app.vision.scene import build_scene
from tofcell.app.vision.segment import object_mask, scene_mask
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell

EDGE_M = 0.03


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="1,4,16,100")
    ap.add_argument("--widths", default="640,320")
    ap.add_argument("--frames", type=int, default=40)
    a = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    print(
        "| cell | px | fit cells | cells > 2 px | cell noise mm | "
        "edge: measured / expected mm, median abs diff | "
        "inside: measured / expected mm, median abs diff | mask cells per empty frame: "
        "default / plain square everywhere / per-cell only |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for c in (int(x) for x in a.cells.split(",")):
        if c >= HELD_OUT_FIRST:
            sys.exit(f"empty_scene: cell {c} is held out: development cells only")
        for w in (int(x) for x in a.widths.split(",")):
            print(row(c, w, a.frames))


def row(cell_id: int, width: int, n_frames: int) -> str:
    config = CellConfig()
    pc = config.pipeline
    s0 = random_cell(cell_id, width)
    sc = build_scene(empty_calibration(s0, config), pc)
    empty_sc = sc.empty
    assert empty_sc is not None
    empty = SimCell(dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=None)), 7)
    plain = dataclasses.replace(pc.mask, smooth_max_pixels=1 << 30)
    per_cell = dataclasses.replace(pc.mask, smooth_cells=1)
    heights = []
    masked = np.zeros(3)
    for i in range(100, 100 + n_frames):
        g, _ = project(empty.frame(i), sc, None)
        heights.append(g.height_m)
        masked += [
            scene_mask(g, sc, pc.mask).sum(),
            object_mask(g.height_m, plain, sc.cell_noise_m, sc.static_count).sum(),
            object_mask(g.height_m, per_cell, sc.cell_noise_m).sum(),
        ]
    with warnings.catch_warnings():  # a cell no frame gave points: NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        measured = np.nanmean(np.array(heights), axis=0)
    y = sc.y0_m + (np.arange(sc.ny) + 0.5) * sc.cell_m
    belt_y = y[np.any(sc.belt_cells, axis=0)]
    edge_cols = (y < belt_y.min() + EDGE_M) | (y > belt_y.max() - EDGE_M)
    ok = sc.belt_cells & np.isfinite(measured)
    parts = []
    for where in (ok & edge_cols[None, :], ok & ~edge_cols[None, :]):
        m, e = 1e3 * measured[where], 1e3 * empty_sc.height_m[where]
        parts.append(f"{np.median(m):.1f} / {np.median(e):.1f}, {np.median(np.abs(m - e)):.1f}")
    fit = f"{empty_sc.usable.sum()} of {sc.belt_cells.sum()}"
    px = sc.static_count.reshape(sc.belt_cells.shape)[sc.belt_cells]
    assert sc.cell_noise_m is not None
    dense = f"{np.mean(px > 2):.0%}"
    noise = f"{1e3 * np.median(sc.cell_noise_m[sc.belt_cells]):.1f}"
    per = masked / n_frames
    return (
        f"| {cell_id} | {width} | {fit} | {dense} | {noise} | {parts[0]} | {parts[1]} | "
        f"{per[0]:.1f} / {per[1]:.1f} / {per[2]:.1f} |"
    )


if __name__ == "__main__":
    main()
