"""Per-stage time of the per-frame pipeline at 640x480, one thread, and two baselines.

    python benchmarks/speed.py [--frames 30] [--repeat 3] [--warmup 3]

Scenes: the default cell with 1, 5 and 10 boxes and tools in view (rendered once,
then the same frames through every variant, in the same process). Every variant
runs ``--warmup`` frames first, untimed, then ``--repeat`` passes over the same
``--frames`` frames, the variants of a table taking turns within each pass, so a
change of the machine's load hits all of them alike. Each time is reported as the
median over all timed frames with its p10-p90; each ratio as the median over the
passes of the ratio of the pass medians, with its min-max across passes.

1. Our stages: points + height grid (numba, with frame subtraction), object mask,
   labelling + height-step split, measurement. Baseline: the same grid stage
   written the straightforward way in numpy (:func:`numpy_height_grid`: whole-image
   arrays, ``np.bincount``), doing the same work: the per-pixel known-scene test
   against the calibrated belt (``Scene.d_lo``/``d_hi``, see
   ``tofcell.app.vision.scene.belt_depth_bounds``), belt pixels counted at belt
   level in their cell without being projected, the others projected into the belt
   cells. It must give our grid (checked on every frame: "same grid").
2. When ``open3d`` is installed (optional extra ``bench``): our whole pipeline
   against a point-cloud pipeline around Open3D (:func:`open3d_pipeline`) that gets
   what ours gets from the calibration: the same crop (the pixels whose points fall
   in our belt cells), the same height test (a pixel is an object point when its
   depth is nearer than the belt surface model plus ``scene.fg_margin_m`` of the
   PipelineConfig along its ray: ``Scene.d_lo``, our kernel's own test), then
   Open3D's ``voxel_down_sample`` (our cell size) and ``cluster_dbscan``, and for
   each cluster our measurement (``measure_object``: top face, cuboid test) on the
   cluster's points. So the two sides differ only in segmentation and clustering:
   ours (height grid, hysteresis mask, labels, joins, splits) against Open3D's
   (voxels, DBSCAN), with our area filter on both. Box errors: |error| of L, W, H
   of every box whose footprint is wholly in view, matched to the nearest reported
   object (centre within 50 mm); boxes with no match are counted, as are reported
   objects matching nothing (within 50 mm of no object's centre: phantoms, pieces).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # Open3D too runs on one thread
sys.path.insert(0, str(Path(__file__).parent))

import numpy as np
from numpy.typing import NDArray
from sim_speed import scene

from tofcell.app.vision.grid import Foreground, GridWorkspace, HeightGrid, project, reflectance_grid
from tofcell.app.vision.measure import measure_object
from tofcell.app.vision.objects import measure_objects
from tofcell.app.vision.pipeline import Pipeline
from tofcell.app.vision.scene import Scene
from tofcell.app.vision.segment import label_objects, scene_mask, touch_counts
from tofcell.app.vision.split import split_on_steps
from tofcell.calib.calibration import calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell

#: DBSCAN's neighbourhood and core size (Open3D side, in voxels of our cell size):
#: eps as before; min_points 20 chosen on this benchmark's own scenes (the project's
#: simulated development cell, 1 and 5 objects) as Open3D's best: 10 leaves
#: hundreds of clusters of belt noise, 30 cuts boxes into pieces
DBSCAN_EPS_M = 0.012
DBSCAN_MIN_POINTS = 20

#: (centre xy, (L, W, H)) of one reported object, belt frame, metres
Found = tuple[tuple[float, float], tuple[float, float, float]]


def frames_of(cell: SimCell, start: int, n: int) -> list[Frame]:
    return [cell.frame(i) for i in range(start, start + n)]


def numpy_height_grid(sc: Scene, frame: Frame) -> HeightGrid:
    """Stages 1-2 without numba, the same work as our kernel: whole-image numpy.

    Frame subtraction first (a depth within [d_lo, d_hi] is the belt: counted in its
    belt cell at height 0, not projected); every other valid pixel is projected and
    kept when it falls in a belt cell; the grid is the mean height per cell.
    """
    d = frame.depth_m.reshape(-1)
    belt = (d >= sc.d_lo) & (d <= sc.d_hi)  # NaN is not the belt
    off = ~belt
    gone = sc.static_cell[off]
    count = sc.static_count - np.bincount(gone[gone >= 0], minlength=sc.n_cells)
    idx = np.flatnonzero(off & (d > 0))
    # float32 products, float64 sums: the kernel's arithmetic, so the same cells
    p = d[idx][:, None] * sc.ray_flat[idx] + sc.t_belt
    inv = 1.0 / sc.cell_m
    fi = (p[:, 0] - sc.x0_m) * inv
    fj = (p[:, 1] - sc.y0_m) * inv
    inside = (fi >= 0) & (fj >= 0) & (fi < sc.nx) & (fj < sc.ny)
    flat = fi[inside].astype(np.int64) * sc.ny + fj[inside].astype(np.int64)
    p = p[inside]
    on_belt = sc.belt_cells.ravel()[flat]
    flat, p = flat[on_belt], p[on_belt]
    h = p[:, 2] - sc.surface_m.ravel()[flat]
    s = np.bincount(flat, weights=h, minlength=sc.n_cells)
    count = count + np.bincount(flat, minlength=sc.n_cells)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(count > 0, s / count, np.nan).reshape(sc.nx, sc.ny)
    return HeightGrid(
        grid, count.reshape(sc.nx, sc.ny).astype(np.int32), sc.x0_m, sc.y0_m, sc.cell_m
    )


def same_grid(a: HeightGrid, b: HeightGrid) -> float:
    """Max |difference| of two height grids (m); inf when their counts or NaNs differ."""
    if not np.array_equal(a.count, b.count):
        return math.inf
    na, nb = np.isnan(a.height_m), np.isnan(b.height_m)
    if not np.array_equal(na, nb):
        return math.inf
    return float(np.max(np.abs(a.height_m[~na] - b.height_m[~nb]), initial=0.0))


def stages(pipe: Pipeline, ws: GridWorkspace, f: Frame) -> dict[str, float]:
    """Our stages one by one on one frame, as :meth:`Pipeline.process` runs them; ms."""
    cfg, sc = pipe.config, pipe.scene
    lc = cfg.label
    t0 = time.perf_counter()
    g, fg = project(f, sc, ws)
    t1 = time.perf_counter()
    m = scene_mask(g, sc, cfg.mask)  # as segment() runs it
    t2 = time.perf_counter()

    def touch(parts: np.ndarray, n: int, fg: Foreground = fg) -> np.ndarray:
        return touch_counts(parts, n, fg, sc, lc.join_step_m)

    lab, n = label_objects(m, lc.min_area_m2, cfg.cell_m, g.count > 0, touch, lc.join_min_pairs)
    lab, n = split_on_steps(
        lab, n, g.height_m, cfg.cell_m, cfg.split, cfg.seam, reflectance_grid(fg)
    )
    t3 = time.perf_counter()
    measure_objects(g, lab, n, fg, sc, cfg, pipe.features)
    t4 = time.perf_counter()
    ms = lambda a, b: (b - a) * 1000  # noqa: E731
    return {
        "grid": ms(t0, t1),
        "mask": ms(t1, t2),
        "label": ms(t2, t3),
        "measure": ms(t3, t4),
        "total": ms(t0, t4),
    }


def timed_ms(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1000


@dataclass
class Spread:
    """Per-frame times (ms) of one variant, by pass."""

    by_pass: list[list[float]]

    def all(self) -> NDArray[np.float64]:
        return np.asarray([t for p in self.by_pass for t in p])

    def median(self) -> float:
        return float(np.median(self.all()))

    def cell(self, digits: int = 1) -> str:
        """'median (p10-p90)'."""
        a = self.all()
        p10, p90 = np.percentile(a, [10, 90])
        return f"{np.median(a):.{digits}f} ({p10:.{digits}f}-{p90:.{digits}f})"


def ratio_cell(num: Spread, den: Spread) -> str:
    """'median x (min-max)' of the per-pass ratios of the pass medians."""
    r = [float(np.median(a) / np.median(b)) for a, b in zip(num.by_pass, den.by_pass, strict=True)]
    return f"{np.median(r):.1f}x ({min(r):.1f}-{max(r):.1f})"


def stage_table(pipe: Pipeline, args: argparse.Namespace) -> None:
    sc = pipe.scene
    ws = GridWorkspace(sc)
    print(
        "| objects | grid ms | mask ms | label+split ms | measure ms | total ms (p10-p90) "
        "| numpy grid ms (p10-p90) | grid speed-up (min-max over passes) | same grid |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for n in (1, 5, 10):
        frames = frames_of(scene(n), 1, args.warmup + args.frames)
        warm, run = frames[: args.warmup], frames[args.warmup :]
        for f in warm:
            stages(pipe, ws, f)
            numpy_height_grid(sc, f)
        ours: dict[str, list[list[float]]] = {
            k: [] for k in ("grid", "mask", "label", "measure", "total")
        }
        base: list[list[float]] = []
        for _ in range(args.repeat):
            per = [stages(pipe, ws, f) for f in run]
            for k, v in ours.items():
                v.append([p[k] for p in per])
            base.append([timed_ms(lambda f=f: numpy_height_grid(sc, f)) for f in run])
        diff = max(same_grid(numpy_height_grid(sc, f), project(f, sc)[0]) for f in run)
        st = {k: Spread(v) for k, v in ours.items()}
        b = Spread(base)
        same = "yes" if diff < 1e-9 else ("no" if math.isinf(diff) else f"max {diff * 1e3:.2g} mm")
        print(
            f"| {n} | {st['grid'].median():.2f} | {st['mask'].median():.2f} | "
            f"{st['label'].median():.2f} | {st['measure'].median():.2f} | {st['total'].cell()} "
            f"| {b.cell()} | {ratio_cell(b, st['grid'])} | {same} |"
        )


def open3d_pipeline(
    frame: Frame, pipe: Pipeline, times: dict[str, float] | None = None
) -> list[Found]:
    """Segmentation and clustering by Open3D, with our calibration crop, our height
    test and our measurement; returns (centre xy, (L, W, H)) per cluster, belt frame.

    1. (numpy) the object points: valid pixels nearer than ``Scene.d_lo`` (the belt
       surface model plus ``fg_margin_m`` along the ray), projected into the belt
       frame, kept where they fall in a belt cell; (x, y, height above the surface).
    2. (Open3D) ``voxel_down_sample`` to our cell size, ``cluster_dbscan``.
    3. (numpy + ours) every point takes its voxel's cluster; each cluster whose
       points cover at least our ``label.min_area_m2`` of grid cells (our area
       filter) is measured by ``measure_object`` on its points, with its cells (mean
       height of its points per grid cell).
    ``times`` gets the ms of the three steps ("prep", "open3d", "measure").
    """
    import open3d as o3d

    sc, cfg = pipe.scene, pipe.config
    t0 = time.perf_counter()
    d = frame.depth_m.reshape(-1)
    pix = np.flatnonzero((d > 0) & (d < sc.d_lo))  # NaN compares false
    p = d[pix][:, None] * sc.ray_flat[pix] + sc.t_belt
    fi = (p[:, 0] - sc.x0_m) / sc.cell_m
    fj = (p[:, 1] - sc.y0_m) / sc.cell_m
    inside = (fi >= 0) & (fj >= 0) & (fi < sc.nx) & (fj < sc.ny)
    flat = fi[inside].astype(np.int64) * sc.ny + fj[inside].astype(np.int64)
    pix, p = pix[inside], p[inside]
    on_belt = sc.belt_cells.ravel()[flat]
    pix, p, flat = pix[on_belt], p[on_belt], flat[on_belt]
    p[:, 2] -= sc.surface_m.ravel()[flat]  # height above the belt surface model
    t1 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    down = pcd.voxel_down_sample(cfg.cell_m)
    labels_down = np.asarray(down.cluster_dbscan(eps=DBSCAN_EPS_M, min_points=DBSCAN_MIN_POINTS))
    q = np.asarray(down.points)
    t2 = time.perf_counter()
    out: list[Found] = []
    if q.shape[0]:
        # each point's voxel: the one its down-sampled mean lies in (Open3D's voxel
        # grid starts half a voxel below the cloud's minimum)
        lo = p.min(axis=0) - 0.5 * cfg.cell_m
        key = lambda a: _voxel_key(a, lo, cfg.cell_m)  # noqa: E731
        kd = key(q)
        order = np.argsort(kd)
        where = np.searchsorted(kd[order], key(p))
        labels = labels_down[order[np.minimum(where, len(order) - 1)]]
        n_vox = np.bincount(labels_down[labels_down >= 0], minlength=1)
        coef_all = sc.area_coef.ravel()
        W = sc.shape[1]
        min_cells = cfg.label.min_area_m2 / cfg.cell_m**2
        for k in np.flatnonzero(n_vox >= min_cells):  # a cell holds one voxel or more
            sel = np.flatnonzero(labels == k)
            cells, inv = np.unique(flat[sel], return_inverse=True)
            if cells.size < min_cells:  # our area filter (label.min_area_m2)
                continue
            cell_h = np.bincount(inv, weights=p[sel, 2]) / np.bincount(inv)
            ci, cj = np.divmod(cells, sc.ny)
            cell_xy = np.stack(
                [sc.x0_m + (ci + 0.5) * sc.cell_m, sc.y0_m + (cj + 0.5) * sc.cell_m], axis=1
            )
            v, u = np.divmod(pix[sel], W)
            m = measure_object(
                p[sel],
                coef_all[pix[sel]],
                sc.camera_height_m,
                cell_xy,
                cell_h,
                sc.cell_m,
                False,
                np.stack([u, v], axis=1),
                cfg.measure,
                cfg.cuboid,
            )
            out.append((m.centre_m, (m.length_m, m.width_m, m.height_m)))
    t3 = time.perf_counter()
    if times is not None:
        times.update(prep=(t1 - t0) * 1000, open3d=(t2 - t1) * 1000, measure=(t3 - t2) * 1000)
    return out


def _voxel_key(a: NDArray[np.float64], lo: NDArray[np.float64], size: float) -> NDArray[np.int64]:
    ijk = np.floor((a - lo) / size).astype(np.int64)
    return (ijk[:, 0] * (1 << 21) + ijk[:, 1]) * (1 << 21) + ijk[:, 2]


def ours_found(pipe: Pipeline, f: Frame) -> list[Found]:
    return [(o.centre_m, (o.length_m, o.width_m, o.height_m)) for o in pipe.process(f).objects]


def open3d_table(pipe: Pipeline, args: argparse.Namespace) -> None:
    c = pipe.config
    print(
        "\nSame frames, our pipeline against Open3D's segmentation and clustering with our "
        f"crop (belt cells), our height test (fg_margin_m {c.scene.fg_margin_m * 1000:g} mm "
        f"above the belt surface model), voxel_down_sample {c.cell_m * 1000:g} mm, "
        f"cluster_dbscan (eps {DBSCAN_EPS_M * 1000:g} mm, min_points {DBSCAN_MIN_POINTS}) and our "
        "measurement; box error = mean |error| over the boxes wholly in view, single frames"
    )
    print(
        "| objects | ours ms (p10-p90) | Open3D side ms (p10-p90) | of which Open3D calls ms "
        "| ratio (min-max over passes) | boxes matched ours / Open3D "
        "| objects matching nothing ours / Open3D | ours box error L/W/H mm "
        "| Open3D box error L/W/H mm |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for n in (1, 5, 10):
        cell = scene(n)
        frames = frames_of(cell, 1, args.warmup + args.frames)
        warm, run = frames[: args.warmup], frames[args.warmup :]
        for f in warm:
            pipe.process(f)
            open3d_pipeline(f, pipe)
        ours: list[list[float]] = []
        o3d_: list[list[float]] = []
        calls: list[float] = []
        for _ in range(args.repeat):
            ours.append([timed_ms(lambda f=f: pipe.process(f)) for f in run])
            row = []
            for f in run:
                t: dict[str, float] = {}
                row.append(timed_ms(lambda f=f, t=t: open3d_pipeline(f, pipe, t)))
                calls.append(t["open3d"])
            o3d_.append(row)
        e_ours = box_errors(cell, [ours_found(pipe, f) for f in run], run, pipe.scene)
        e_o3d = box_errors(cell, [open3d_pipeline(f, pipe) for f in run], run, pipe.scene)
        so, s3 = Spread(ours), Spread(o3d_)
        print(
            f"| {n} | {so.cell()} | {s3.cell(0)} | {np.median(calls):.0f} | {ratio_cell(s3, so)} "
            f"| {e_ours.matched}/{e_ours.boxes} / {e_o3d.matched}/{e_o3d.boxes} "
            f"| {e_ours.unmatched} / {e_o3d.unmatched} | {e_ours.fmt()} | {e_o3d.fmt()} |"
        )


@dataclass
class BoxErrors:
    #: box-frames wholly in view, and how many of them a reported object matched
    boxes: int
    matched: int
    #: reported objects within 50 mm of no object in view (all kinds)
    unmatched: int
    #: mean |error| of L, W, H (mm) over the matched box-frames
    mean_mm: tuple[float, float, float]

    def fmt(self) -> str:
        return " / ".join(f"{v:.1f}" for v in self.mean_mm)


def box_errors(
    cell: SimCell, found: list[list[Found]], frames: list[Frame], sc: Scene
) -> BoxErrors:
    """Box dimension errors of reported objects, nearest centre within 50 mm."""
    errs, boxes, unmatched = [], 0, 0
    for f, objs in zip(frames, found, strict=True):
        present = cell.objects_at(f.counter / cell.scenario.fps)
        for c, _ in objs:
            if all(np.hypot(c[0] - x, c[1] - o.y_m) >= 0.05 for o, x in present):
                unmatched += 1
        for o, x in present:
            if o.kind != "box" or not _wholly_in_view(sc, x, o.y_m, o.size_m, o.yaw_deg):
                continue
            boxes += 1
            near = [(np.hypot(c[0] - x, c[1] - o.y_m), d) for c, d in objs]
            if near and min(near)[0] < 0.05:
                d = min(near)[1]
                errs.append([abs(d[i] - o.size_m[i]) * 1000 for i in range(3)])
    a = np.asarray(errs).reshape(-1, 3)
    mean = tuple(float(v) for v in a.mean(axis=0)) if len(a) else (math.nan,) * 3
    return BoxErrors(boxes, len(a), unmatched, (mean[0], mean[1], mean[2]))


def _wholly_in_view(sc: Scene, x: float, y: float, size: tuple[float, ...], yaw_deg: float) -> bool:
    """The box's footprint corners lie in cells the camera sees (``Scene.in_view``)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    for a in (-0.5, 0.5):
        for b in (-0.5, 0.5):
            px = x + a * size[0] * c - b * size[1] * s
            py = y + a * size[0] * s + b * size[1] * c
            i = math.floor((px - sc.x0_m) / sc.cell_m)
            j = math.floor((py - sc.y0_m) / sc.cell_m)
            if not (0 <= i < sc.nx and 0 <= j < sc.ny and sc.in_view[i, j]):
                return False
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=3, help="untimed frames before each scene")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}; "
        f"{args.warmup} warm-up frames, then {args.frames} frames x {args.repeat} passes"
    )
    empty = scene(0)
    pipe = Pipeline(calibrate(frames_of(empty, 0, 20)))
    pipe.warm_up()
    stage_table(pipe, args)
    try:
        import open3d
    except ImportError:
        print("\nOpen3D pipeline: not run (open3d is not installed; it is optional)")
        return
    print(f"\nopen3d {open3d.__version__}")
    open3d_table(pipe, args)


if __name__ == "__main__":
    main()
