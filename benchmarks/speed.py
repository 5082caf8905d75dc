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
os.environ.setdefault("OMP_NUM_THREADS", "1")  # Open3D too runs on one thread
sys.path.insert(0, str(Path(__file__).parent))

import numpy as np
from sim_speed import scene

from tofcell.app.vision.grid import Foreground, GridWorkspace, HeightGrid, project, reflectance_grid
from tofcell.app.vision.objects import measure_objects
from tofcell.app.vision.pipeline import Pipeline
from tofcell.app.vision.segment import label_objects, object_mask, touch_counts
from tofcell.app.vision.split import split_on_steps
from tofcell.calib.calibration import calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell


def frames_of(cell: SimCell, start: int, n: int) -> list[Frame]:
    return [cell.frame(i) for i in range(start, start + n)]


def numpy_height_grid(pipe: Pipeline, frame: Frame) -> HeightGrid:
    """Stages 1-2 without numba: whole-image numpy, np.bincount for the grid."""
    sc = pipe.scene
    d = frame.depth_m.astype(np.float64)
    ok = d > 0
    p = d[ok][:, None] * sc.ray_belt[ok] + sc.t_belt
    i = np.floor((p[:, 0] - sc.x0_m) / sc.cell_m).astype(np.int64)  # (no reflectance)
    j = np.floor((p[:, 1] - sc.y0_m) / sc.cell_m).astype(np.int64)
    inside = (i >= 0) & (i < sc.nx) & (j >= 0) & (j < sc.ny)
    i, j, p = i[inside], j[inside], p[inside]
    on_belt = sc.belt_cells[i, j]
    i, j, p = i[on_belt], j[on_belt], p[on_belt]
    flat = i * sc.ny + j
    h = p[:, 2] - sc.surface_m.ravel()[flat]
    s = np.bincount(flat, weights=h, minlength=sc.n_cells)
    c = np.bincount(flat, minlength=sc.n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(c > 0, s / c, np.nan).reshape(sc.nx, sc.ny)
    return HeightGrid(grid, c.reshape(sc.nx, sc.ny).astype(np.int32), sc.x0_m, sc.y0_m, sc.cell_m)


def timed(fn: Callable[[Frame], object], frames: list[Frame], repeat: int) -> np.ndarray:
    out = []
    for _ in range(repeat):
        for f in frames:
            t = time.perf_counter()
            fn(f)
            out.append(time.perf_counter() - t)
    return np.asarray(out) * 1000


def stages(pipe: Pipeline, frames: list[Frame], repeat: int) -> dict[str, np.ndarray]:
    """The stages one by one, as :meth:`Pipeline.process` runs them (its workspace too)."""
    cfg, sc, ws = pipe.config, pipe.scene, GridWorkspace(pipe.scene)
    lc = cfg.label
    res: dict[str, list[float]] = {k: [] for k in ("grid", "mask", "label", "measure", "total")}
    for _ in range(repeat):
        for f in frames:
            t0 = time.perf_counter()
            g, fg = project(f, sc, ws)
            t1 = time.perf_counter()
            m = object_mask(g.height_m, cfg.mask)
            t2 = time.perf_counter()

            def touch(parts: np.ndarray, n: int, fg: Foreground = fg) -> np.ndarray:
                return touch_counts(parts, n, fg, sc, lc.join_step_m)

            lab, n = label_objects(
                m, lc.min_area_m2, cfg.cell_m, g.count > 0, touch, lc.join_min_pairs
            )
            lab, n = split_on_steps(
                lab, n, g.height_m, cfg.cell_m, cfg.split, cfg.seam, reflectance_grid(fg)
            )
            t3 = time.perf_counter()
            measure_objects(g, lab, n, fg, sc, cfg, pipe.features)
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
        return
    print(
        "\nSame frames, ours against Open3D's usual pipeline (crop to the belt, "
        "voxel_down_sample 5 mm, segment_plane, cluster_dbscan, oriented bounding box); "
        "box dimension error = mean |error| over the boxes in view, single frames"
    )
    print(
        "| objects | ours median ms | Open3D median ms | ratio | ours box error L/W/H mm "
        "| Open3D box error L/W/H mm |"
    )
    print("|---|---|---|---|---|---|")
    for n in (1, 5, 10):
        cell = scene(n)
        frames = frames_of(cell, 1, max(5, args.frames // 3))
        pipe.process(frames[0])  # warm
        ours_ms = timed(pipe.process, frames, args.repeat)
        o3d_ms = timed(lambda f: open3d_pipeline(f, cal), frames, 1)
        e_ours = box_errors(
            cell,
            [
                [(o.centre_m, (o.length_m, o.width_m, o.height_m)) for o in pipe.process(f).objects]
                for f in frames
            ],
            frames,
        )
        e_o3d = box_errors(cell, [open3d_pipeline(f, cal) for f in frames], frames)
        fmt = lambda e: " / ".join(f"{v:.1f}" for v in e)  # noqa: E731
        print(
            f"| {n} | {np.median(ours_ms):.1f} | {np.median(o3d_ms):.0f} | "
            f"{np.median(o3d_ms) / np.median(ours_ms):.1f}x | {fmt(e_ours)} | {fmt(e_o3d)} |"
        )


def open3d_pipeline(
    frame: Frame, cal: object
) -> list[tuple[tuple[float, float], tuple[float, float, float]]]:
    """Open3D's usual steps; returns (centre xy, (L, W, H)) per cluster in the belt frame."""
    import open3d as o3d

    from tofcell.calib.calibration import BeltCalibration
    from tofcell.hw.intrinsics import depth_to_points

    assert isinstance(cal, BeltCalibration)
    p = depth_to_points(frame.depth_m, cal.camera.normalized_rays())
    p = cal.to_belt(p[np.isfinite(p[..., 2])])
    lo, hi = cal.belt_polygon_m.min(axis=0), cal.belt_polygon_m.max(axis=0)
    keep = (p[:, 0] > lo[0]) & (p[:, 0] < hi[0]) & (p[:, 1] > lo[1]) & (p[:, 1] < hi[1])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p[keep]))
    pcd = pcd.voxel_down_sample(0.005)
    _, inliers = pcd.segment_plane(distance_threshold=0.005, ransac_n=3, num_iterations=200)
    objs = pcd.select_by_index(inliers, invert=True)
    labels = np.asarray(objs.cluster_dbscan(eps=0.012, min_points=10))
    pts = np.asarray(objs.points)
    out = []
    for k in range(labels.max() + 1 if labels.size else 0):
        c = pts[labels == k]
        if len(c) < 50:
            continue
        obb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c)).get_oriented_bounding_box()
        # the extent closest to the vertical axis is the height
        R = np.asarray(obb.R)
        k_up = int(np.argmax(np.abs(R[2])))
        e = np.asarray(obb.extent)
        h = float(e[k_up])
        lw = sorted((float(v) for i, v in enumerate(e) if i != k_up), reverse=True)
        out.append(((float(obb.center[0]), float(obb.center[1])), (lw[0], lw[1], h)))
    return out


def box_errors(
    cell: SimCell,
    found: list[list[tuple[tuple[float, float], tuple[float, float, float]]]],
    frames: list[Frame],
) -> tuple[float, float, float]:
    """Mean |error| (mm) of L, W, H of the boxes, matching by the nearest centre (< 50 mm)."""
    errs = []
    for f, objs in zip(frames, found, strict=True):
        t = f.counter / cell.scenario.fps
        for o, x in cell.objects_at(t):
            if o.kind != "box":
                continue
            near = [(np.hypot(c[0] - x, c[1] - o.y_m), d) for c, d in objs]
            if near and min(near)[0] < 0.05:
                d = min(near)[1]
                errs.append([abs(d[i] - o.size_m[i]) * 1000 for i in range(3)])
    a = np.asarray(errs).reshape(-1, 3)
    return tuple(float(v) for v in a.mean(axis=0)) if len(a) else (float("nan"),) * 3


if __name__ == "__main__":
    main()
