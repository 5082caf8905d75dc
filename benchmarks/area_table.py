"""Single-frame box area, mean and standard deviation, in the layout of the paper's Table 1.

    python benchmarks/area_table.py

One 300 x 250 x 120 mm box (0.075 m^2, about the paper's) rides through the view at
each belt speed, orientation and noise level; every frame in which it is whole
gives an area (length x width). The paper varied the integration time (30, 60):
here the range noise at 1 m (1.0 and 2.0 mm) stands for it. Default 640x480 camera.
"""

from __future__ import annotations

import dataclasses
import os
import platform

import numpy as np

from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import calibrate
from tofcell.hw.frame import Frame
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import ObjectSpec, Scenario, StreamConfig, load_scenario

SIZE = (0.30, 0.25, 0.12)
YAWS = (0.0, 30.0, 60.0)


def frames(s: Scenario, seed: int, start: int, n: int) -> list[Frame]:
    cell = SimCell(s, seed)
    return [cell.frame(i) for i in range(start, start + n)]


def areas(base: Scenario, speed: float, yaw: float, seed: int) -> np.ndarray:
    s = dataclasses.replace(base, belt=dataclasses.replace(base.belt, speed_m_s=speed))
    cal = calibrate(frames(s, seed, 0, 20))
    t_enter = 1.0  # spawn at -1 m, at the centre at 1 + 1 / speed s
    s = dataclasses.replace(
        s,
        stream=StreamConfig(
            objects=(ObjectSpec("box", size_m=SIZE, yaw_deg=yaw, y_m=0.0, t_enter_s=t_enter),)
        ),
    )
    pipe = Pipeline(cal)
    t_mid = t_enter + 1.0 / speed
    n = round(1.2 / speed * s.fps)
    start = round((t_mid - 0.6 / speed) * s.fps)
    out = []
    for f in frames(s, seed, start, n):
        objs = [o for o in pipe.process(f).objects if not o.truncated]
        if len(objs) == 1:
            out.append(objs[0].length_m * objs[0].width_m)
    return np.asarray(out)


def main() -> None:
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; true area {SIZE[0] * SIZE[1]:.4f} m^2"
    )
    print("| noise at 1 m | belt speed | yaw 0 | yaw 30 | yaw 60 | AV | std/mean |")
    print("|---|---|---|---|---|---|---|")
    base = load_scenario("default")
    for sigma in (1.0, 2.0):
        b = dataclasses.replace(base, tof=dataclasses.replace(base.tof, sigma_1m_mm=sigma))
        for speed in (0.25, 0.5):
            cols = [areas(b, speed, yaw, seed=int(10 * sigma + 100 * speed)) for yaw in YAWS]
            allv = np.concatenate(cols)
            cells = " | ".join(f"mu={c.mean():.4f} sigma={c.std():.5f} (n={c.size})" for c in cols)
            print(
                f"| {sigma:.1f} mm | {speed:.2f} m/s | {cells} | mu={allv.mean():.4f} "
                f"sigma={allv.std():.5f} | {allv.std() / allv.mean():.2%} |"
            )


if __name__ == "__main__":
    main()
