"""Per-frame box footprint errors in random cells, by edge: towards or away from the camera.

    python benchmarks/box_footprint.py [--cells 16,19,2] [--width 640] [--seed 1]
                                       [--boxes 6] [--every 2]

For each cell (:func:`tofcell.hw.sim.random_cell.random_cell`; use development cells,
0-999) and a stream of boxes, every ``--every``-th frame goes through the pipeline;
each whole box it reports (``is_box``, not truncated) is matched to the simulator's
box whose centre is nearest (within 50 mm). Per box and frame: the signed errors of
length and width (result - truth), and of each of the four edges along the box's
own axes (positive: outward), named by whether the camera's foot point lies beyond
that edge (``near``: the camera sees the side face below it) or not (``far``).
Prints per cell the medians and p95 of |error|, and the medians per edge kind.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from tofcell.app.config import CellConfig
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import duration_for, random_cell
from tofcell.hw.sim.scenario import RandomStream

CAL_FRAMES = 20


def cell_errors(
    cell_id: int, width: int, seed: int, n_boxes: int, every: int
) -> dict[str, list[float]]:
    """Signed per-frame errors (mm) of one cell: 'L', 'W', 'near', 'far'."""
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    empty = SimCell(dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=None)), 0)
    cal = calibrate([empty.frame(i) for i in range(CAL_FRAMES)], params=config.calibration.fit)
    r = RandomStream(count=n_boxes, kinds=("box",), gap_m=(0.15, 0.35), dark_share=0.15)
    s = dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=r))
    s = dataclasses.replace(s, duration_s=duration_for(s, seed))
    cell = SimCell(s, seed)
    pipe = Pipeline(cal, config.pipeline)
    cam_xy = pipe.scene.t_belt[:2]
    x_origin = cell.plane_truth()["belt_origin_x_world_m"]
    out: dict[str, list[float]] = {"L": [], "W": [], "H": [], "near": [], "far": [], "A": []}
    for i in range(CAL_FRAMES, s.n_frames, every):
        objs = pipe.process(cell.frame(i)).objects
        truth = [t for t in cell.truth(i) if t["is_box"]]
        for m in objs:
            if not m.is_box or m.truncated or not truth:
                continue
            d = [
                math.hypot(t["x_m"] - x_origin - m.centre_m[0], t["y_m"] - m.centre_m[1])
                for t in truth
            ]
            k = int(np.argmin(d))
            if d[k] > 0.05:
                continue
            t = truth[k]
            L, W, H = t["size_m"]
            cx, cy = t["x_m"] - x_origin, t["y_m"]
            out["L"].append(1000 * (m.length_m - L))
            out["W"].append(1000 * (m.width_m - W))
            out["H"].append(1000 * (m.height_m - H))
            out["A"].append(100 * (m.top_area_m2 / (L * W) - 1))
            # the measured rectangle's edges along the true box's axes
            yaw = math.radians(t["yaw_deg"])
            my = math.radians(m.yaw_deg)
            # pair the measured length axis with the true one (within 45 deg)
            dyaw = (my - yaw + math.pi / 2) % math.pi - math.pi / 2
            ml, mw = (m.length_m, m.width_m) if abs(dyaw) < math.pi / 4 else (m.width_m, m.length_m)
            for axis, (half_t, half_m) in enumerate(((L / 2, ml / 2), (W / 2, mw / 2))):
                ang = yaw + axis * math.pi / 2
                c, sn = math.cos(ang), math.sin(ang)
                shift = (m.centre_m[0] - cx) * c + (m.centre_m[1] - cy) * sn
                cam = (cam_xy[0] - cx) * c + (cam_xy[1] - cy) * sn
                for sign in (1.0, -1.0):
                    edge = 1000 * (half_m - half_t + sign * shift)
                    out["near" if sign * cam > half_t else "far"].append(edge)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="16,19,2")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--boxes", type=int, default=6)
    ap.add_argument("--every", type=int, default=2)
    a = ap.parse_args()
    print(
        "| cell | px | noise mm | tilt deg | frames | L med / p95abs | W med / p95abs "
        "| H med / p95abs | near edge med | far edge med | area med % |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for c in (int(v) for v in a.cells.split(",")):
        s0 = random_cell(c, a.width)
        e = cell_errors(c, a.width, a.seed, a.boxes, a.every)
        f = {k: np.asarray(v) for k, v in e.items()}

        def mp(v: np.ndarray) -> str:
            if v.size == 0:
                return "-"
            return f"{np.median(v):+.1f} / {np.percentile(np.abs(v), 95):.1f}"

        med = lambda v: f"{np.median(v):+.1f} ({v.size})" if v.size else "-"  # noqa: E731
        tilt = "/".join(f"{t:+.0f}" for t in s0.camera.tilt_deg)
        print(
            f"| {c} | {a.width} | {s0.tof.sigma_1m_mm:.1f} | {tilt} | {f['L'].size} | {mp(f['L'])} "
            f"| {mp(f['W'])} | {mp(f['H'])} | {med(f['near'])} | {med(f['far'])} "
            f"| {np.median(f['A']):+.1f} |"
        )


if __name__ == "__main__":
    main()
