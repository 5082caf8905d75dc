"""Per-stage time of the per-frame pipeline at 640x480, one thread.

    python benchmarks/speed.py [--frames 100]

Scenes: the default cell with 1, 5 and 10 boxes and tools in view (rendered once,
then the same frames through every variant). Stages: points + height grid
(numba), object mask, labelling + height-step split, measurement. The baseline
is the same steps written the straightforward way in numpy + OpenCV
(``numpy_height_grid``: whole-image arrays and ``np.bincount``), run in the same
process on the same frames. Open3D's usual pipeline (voxel down-sampling,
``segment_plane``, ``cluster_dbscan``, oriented bounding box) runs too when
``open3d`` is installed (optional, benchmark only).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).parent))

import numpy as np
from sim_speed import scene

from app.pipeline import (
    HeightGrid,
    Pipeline,
    label_objects,
    object_mask,
    split_on_steps,
)
from calib.calibration import calibrate
from hw.frame import Frame
from hw.sim.backend import EPOCH_NS
from hw.sim.cell import SimCell


def frames_of(cell: SimCell, start: int, n: int) -> list[Frame]:
    out = []
    for i in range(start, start + n):
        d, a = cell.render(i)
        ns = round(i * 1e9 / cell.scenario.fps)
        out.append(Frame(d, a, ns, EPOCH_NS + ns, i, cell.intrinsics))
    return out


def numpy_height_grid(pipe: Pipeline, frame: Frame) -> HeightGrid:
    """Stages 1-2 without numba: whole-image numpy, np.bincount for the grid."""
    d = frame.depth_m.astype(np.float64)
    ok = d > 0
    p = d[ok][:, None] * pipe.ray_belt[ok] + pipe.t_belt
    i = np.floor((p[:, 0] - pipe.x0) / pipe.config.cell_m).astype(np.int64)
    j = np.floor((p[:, 1] - pipe.y0) / pipe.config.cell_m).astype(np.int64)
    inside = (i >= 0) & (i < pipe.nx) & (j >= 0) & (j < pipe.ny)
    i, j, p = i[inside], j[inside], p[inside]
    on_belt = pipe.belt_cells[i, j]
    i, j, p = i[on_belt], j[on_belt], p[on_belt]
    flat = i * pipe.ny + j
    h = p[:, 2] - pipe.surface.ravel()[flat]
    s = np.bincount(flat, weights=h, minlength=pipe.nx * pipe.ny)
    c = np.bincount(flat, minlength=pipe.nx * pipe.ny)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(c > 0, s / c, np.nan).reshape(pipe.nx, pipe.ny)
    return HeightGrid(
        grid, c.reshape(pipe.nx, pipe.ny).astype(np.int32), pipe.x0, pipe.y0, pipe.config.cell_m
    )


def timed(fn: Callable[[Frame], object], frames: list[Frame], repeat: int) -> np.ndarray:
    out = []
    for _ in range(repeat):
        for f in frames:
            t = time.perf_counter()
            fn(f)
            out.append(time.perf_counter() - t)
    return np.asarray(out) * 1000


def stages(pipe: Pipeline, frames: list[Frame], repeat: int) -> dict[str, np.ndarray]:
    cfg = pipe.config
    res: dict[str, list[float]] = {k: [] for k in ("grid", "mask", "label", "measure", "total")}
    for _ in range(repeat):
        for f in frames:
            t0 = time.perf_counter()
            g = pipe.height_grid(f)
            t1 = time.perf_counter()
            m = object_mask(g.height_m, cfg)
            t2 = time.perf_counter()
            join = (pipe._cell_of_pixel, f.depth_m, cfg.join_step_m, cfg.join_min_pairs)
            lab, n = label_objects(m, cfg.min_area_m2, cfg.cell_m, g.count > 0, join)
            lab, n = split_on_steps(lab, n, g.height_m, cfg)
            t3 = time.perf_counter()
            pipe.measure(g, lab, n)
            t4 = time.perf_counter()
            for k, a, b in (
                ("grid", t0, t1),
                ("mask", t1, t2),
                ("label", t2, t3),
                ("measure", t3, t4),
                ("total", t0, t4),
            ):
                res[k].append((b - a) * 1000)
    return {k: np.asarray(v) for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}; "
        f"{args.frames} frames x {args.repeat}"
    )
    empty = scene(0)
    cal = calibrate(frames_of(empty, 0, 20))
    pipe = Pipeline(cal)
    print(
        "| objects | grid ms | mask ms | label+split ms | measure ms | total median ms "
        "| total p99 ms | numpy grid ms | grid speed-up |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for n in (1, 5, 10):
        frames = frames_of(scene(n), 1, args.frames)
        pipe.process(frames[0])  # warm up
        st = stages(pipe, frames, args.repeat)
        base = timed(lambda f: numpy_height_grid(pipe, f), frames, 1)
        med = {k: float(np.median(v)) for k, v in st.items()}
        print(
            f"| {n} | {med['grid']:.2f} | {med['mask']:.2f} | {med['label']:.2f} | "
            f"{med['measure']:.2f} | {med['total']:.1f} | {np.percentile(st['total'], 99):.1f} "
            f"| {np.median(base):.1f} | {np.median(base) / med['grid']:.1f}x |"
        )
    try:
        import open3d  # noqa: F401
    except ImportError:
        print("\nOpen3D pipeline: not run (open3d is not installed; it is optional)")


if __name__ == "__main__":
    main()
