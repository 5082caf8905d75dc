"""Calibration accuracy against the simulator's ground truth.

    python benchmarks/calibration_accuracy.py [--seeds 5] [--frames 20]

For several camera poses (height, tilt, offset) and seeds: the angle between the
fitted and the true belt normal, the error of the camera-to-belt distance, the
belt-surface residual RMS after the surface model, the belt-frame rotation and
origin errors and the belt width found (true: 600 mm). Default ToF settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import platform
import time

import numpy as np

from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario

POSES = {
    "default 1.0 m": ((0.0, 0.01, 1.0), (3.0, -2.0, 2.0)),
    "high, skewed 1.1 m": ((0.05, -0.03, 1.1), (5.0, 4.0, -5.0)),
    "low, rolled 0.9 m": ((-0.02, 0.02, 0.9), (-4.0, 10.0, 3.0)),
    "straight down 1.0 m": ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=20)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.seeds} seeds x {args.frames} frames per pose"
    )
    print(
        "| pose | normal error deg (max) | distance error mm (max abs) | surface RMS mm (max) "
        "| frame rotation error deg (max) | origin error mm (max) | belt width mm (mean) "
        "| calibrate s (median) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    base = load_scenario("empty")
    for name, (pos, tilt) in POSES.items():
        s = dataclasses.replace(
            base, camera=dataclasses.replace(base.camera, position_m=pos, tilt_deg=tilt)
        )
        rows = []
        for seed in range(1, args.seeds + 1):
            cell = SimCell(s, seed)
            frames = [cell.frame(i) for i in range(args.frames)]
            t = time.perf_counter()
            cal = calibrate(frames)
            dt = time.perf_counter() - t
            truth = cell.plane_truth()
            n = np.asarray(truth["normal_cam"])
            T = np.asarray(truth["T_belt_from_camera"])
            R_err = cal.T_belt_from_camera[:3, :3] @ T[:3, :3].T
            rows.append(
                (
                    math.degrees(math.acos(min(1.0, float(cal.plane.normal @ n)))),
                    (cal.plane.offset - truth["distance_m"]) * 1000,
                    cal.quality["surface_rms_mm"],
                    math.degrees(math.acos(min(1.0, (np.trace(R_err) - 1) / 2))),
                    float(np.abs(cal.T_belt_from_camera[:3, 3] - T[:3, 3]).max()) * 1000,
                    cal.belt_width_m * 1000,
                    dt,
                )
            )
        r = np.asarray(rows)
        print(
            f"| {name} | {r[:, 0].max():.4f} | {np.abs(r[:, 1]).max():.2f} | "
            f"{r[:, 2].max():.2f} | {r[:, 3].max():.3f} | {r[:, 4].max():.2f} | "
            f"{r[:, 5].mean():.1f} | {np.median(r[:, 6]):.2f} |"
        )


if __name__ == "__main__":
    main()
