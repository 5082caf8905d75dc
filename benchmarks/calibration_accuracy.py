"""Calibration accuracy against the simulator's ground truth.

    python benchmarks/calibration_accuracy.py [--seeds 5] [--frames 20]

For several camera poses (height, tilt, offset), noise levels and seeds: the angle
between the fitted and the true belt normal, the error of the camera-to-belt
distance, the belt-surface residual RMS after the surface model, the belt-frame
rotation and origin errors and the belt width found (true: 600 mm). Default ToF
settings but for the noise (``tof.sigma_1m_mm``) of the last rows, whose per-pixel
noise at the centre of the belt (the temporal standard deviation over the frames)
is printed; a refused calibration is a row with its reason.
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
from tofcell.calib.errors import CalibrationError
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import load_scenario

#: name -> (camera position m, tilt deg, tof.sigma_1m_mm: None = the default)
POSES: dict[str, tuple[tuple[float, ...], tuple[float, ...], float | None]] = {
    "default 1.0 m": ((0.0, 0.01, 1.0), (3.0, -2.0, 2.0), None),
    "high, skewed 1.1 m": ((0.05, -0.03, 1.1), (5.0, 4.0, -5.0), None),
    "low, rolled 0.9 m": ((-0.02, 0.02, 0.9), (-4.0, 10.0, 3.0), None),
    "straight down 1.0 m": ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), None),
    "low, quiet 0.9 m": ((0.0, 0.01, 0.9), (3.0, -2.0, 2.0), 0.7),
    "high, noisy 1.35 m": ((0.0, 0.01, 1.35), (3.0, -2.0, 2.0), 2.3),
    "high, noisier 1.35 m": ((0.0, 0.01, 1.35), (3.0, -2.0, 2.0), 3.5),
}


def centre_noise_mm(frames: list[Frame]) -> float:
    """Median over the central 40 x 40 pixels of the per-pixel temporal std (mm)."""
    stack = np.stack([f.depth_m for f in frames])
    h, w = stack.shape[1:]
    c = stack[:, h // 2 - 20 : h // 2 + 20, w // 2 - 20 : w // 2 + 20]
    return float(np.nanmedian(np.nanstd(c, axis=0))) * 1000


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
        "| pose | noise at the belt centre mm | normal error deg (max) "
        "| distance error mm (max abs) | surface RMS mm (max) "
        "| frame rotation error deg (max) | origin error mm (max) | belt width mm (mean) "
        "| calibrate s (median) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    base = load_scenario("empty")
    for name, (pos, tilt, sigma_1m_mm) in POSES.items():
        s = dataclasses.replace(
            base, camera=dataclasses.replace(base.camera, position_m=pos, tilt_deg=tilt)
        )
        if sigma_1m_mm is not None:
            s = dataclasses.replace(s, tof=dataclasses.replace(s.tof, sigma_1m_mm=sigma_1m_mm))
        rows, noise, refused = [], [], []
        for seed in range(1, args.seeds + 1):
            cell = SimCell(s, seed)
            frames = [cell.frame(i) for i in range(args.frames)]
            noise.append(centre_noise_mm(frames))
            t = time.perf_counter()
            try:
                cal = calibrate(frames)
            except CalibrationError as e:
                refused.append(f"seed {seed}: {e}")
                continue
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
        label = f"{name} ({len(refused)} of {args.seeds} refused)" if refused else name
        if not rows:
            print(f"| {label} | {np.mean(noise):.1f} | refused: {refused[0]} |")
            continue
        r = np.asarray(rows)
        print(
            f"| {label} | {np.mean(noise):.1f} | {r[:, 0].max():.4f} | "
            f"{np.abs(r[:, 1]).max():.2f} | {r[:, 2].max():.2f} | {r[:, 3].max():.3f} | "
            f"{r[:, 4].max():.2f} | {r[:, 5].mean():.1f} | {np.median(r[:, 6]):.2f} |"
        )
        for why in refused:
            print(f"|  | refused, {why} |")


if __name__ == "__main__":
    main()
