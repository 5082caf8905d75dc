"""The drift check in every direction: the smallest move detected, and false alarms.

Simulated: each random cell (``sim://random-N-320``, :mod:`tofcell.hw.sim.random_cell`)
is calibrated on 10 frames of its empty belt; then its camera is moved (with
``dataclasses.replace`` of the scenario's camera pose) sideways (world y), along the
belt (world x) and up (world z) by 2-50 mm, and turned about its own x axis (roll:
about the belt's direction), y axis (pitch) and z axis (yaw: about the optical axis,
nearly the belt's normal) by 0.5-5 deg, and one frame of each move is checked. A
move counts as detected when :meth:`DriftReport.moved` says so; per direction the
smallest size detected in every cell is printed. False alarms: the unmoved camera
with the cell's mixed object stream, every 30th frame (one check a second at 30 fps)
for ``--seconds`` per cell. Foreign: calibrated on ``empty.mcap``, every frame of
each ``moved/*.mcap`` checked, and every 30th frame of ``unmoved.mcap`` and
``boxes.mcap`` for false alarms. Also the time per check at 640x480 and 320x240.

Usage: ``python benchmarks/drift.py [--cells 1000,1001,...] [--seconds 120]``
(constants and mechanisms were chosen on the default cell and development seeds 0-39; the
held-out seeds from 1000 on are reported).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time
from pathlib import Path

import numpy as np

from tofcell.app.sources import grab_frames
from tofcell.calib.calibration import BeltSampler, calibrate, check_drift
from tofcell.hw.camera import open_camera
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import Scenario, StreamConfig, load_scenario, scaled

SIZES = {
    "sideways_mm": [2, 3, 5, 7, 10, 15, 20, 30, 50],
    "along_mm": [5, 10, 20, 50],
    "up_mm": [1, 2, 3, 5, 10, 20, 30],
    "roll_deg": [0.2, 0.3, 0.5, 1, 2, 5],
    "pitch_deg": [0.2, 0.3, 0.5, 1, 2, 5],
    "yaw_deg": [0.2, 0.3, 0.5, 1, 2, 5],
}


def moved(s: Scenario, direction: str, size: float) -> Scenario:
    c = s.camera
    pos, tilt = list(c.position_m), list(c.tilt_deg)
    axis = {"along_mm": 0, "sideways_mm": 1, "up_mm": 2}.get(direction)
    if axis is not None:
        pos[axis] += size / 1000
    else:
        tilt[{"roll_deg": 0, "pitch_deg": 1, "yaw_deg": 2}[direction]] += size
    return dataclasses.replace(
        s, camera=dataclasses.replace(c, position_m=tuple(pos), tilt_deg=tuple(tilt))
    )


def empty(s: Scenario) -> Scenario:
    return dataclasses.replace(s, stream=StreamConfig())


def sim_cell(seed: int, seconds: float) -> tuple[dict[str, float | None], int, int, int]:
    s = load_scenario(f"random-{seed}-320")
    cell = SimCell(empty(s), 1)
    cal = calibrate([cell.frame(i) for i in range(10)])
    smallest: dict[str, float | None] = {}
    for direction, sizes in SIZES.items():
        smallest[direction] = None
        for size in sizes:
            f = SimCell(empty(moved(s, direction, size)), 5).frame(3)
            if check_drift(f, cal).moved():
                smallest[direction] = size
                break
    sampler = BeltSampler(cal, 6, 2)
    busy = SimCell(s, 7)
    n = int(seconds * s.fps) // 30
    single = confirmed = 0
    last = False
    for k in range(n):
        f = busy.frame(30 * k + 15)
        now = check_drift(f, cal, sample=sampler(f.depth_m)).moved()
        single += now
        confirmed += now and last  # the runner's drift_confirm_checks = 2
        last = now
    return smallest, n, single, confirmed


def foreign(folder: Path) -> None:
    cal = calibrate(grab_frames(str(folder / "empty.mcap"), 0, 20, 2.0))
    sampler = BeltSampler(cal, 6, 2)
    for p in sorted((folder / "moved").glob("*.mcap")):
        frames = grab_frames(str(p), 0, 60, 2.0)
        reps = [check_drift(f, cal, sample=sampler(f.depth_m)) for f in frames]
        n = sum(r.moved() for r in reps)
        print(f"  {p.name:20s} moved in {n:2d}/{len(reps)} frames; first: {reps[0].describe()}")
    for name in ("moved/unmoved.mcap", "boxes.mcap"):
        checks = alarms = 0
        with open_camera(f"replay://{folder / name}") as cam:
            i = 0
            while True:
                try:
                    f = cam.grab(2.0)
                except Exception:  # noqa: BLE001 - end of the recording
                    break
                if i % 30 == 0:
                    checks += 1
                    alarms += check_drift(f, cal, sample=sampler(f.depth_m)).moved()
                i += 1
        if checks:
            print(f"  false alarms in {name}: {alarms} of {checks} checks ({i} frames)")


def timing() -> None:
    for res in (640, 320):
        s = load_scenario("default")
        s = s if res == 640 else scaled(s, 2)
        cell = SimCell(empty(s), 1)
        cal = calibrate([cell.frame(i) for i in range(10)])
        sampler = BeltSampler(cal, 6, 2)
        f = SimCell(s, 2).frame(200)
        t = []
        for _ in range(30):
            t0 = time.perf_counter()
            check_drift(f, cal, sample=sampler(f.depth_m))
            t.append(time.perf_counter() - t0)
        print(
            f"  {s.camera.width}x{s.camera.height}: {1000 * np.median(t):.1f} ms per check "
            f"(median of 30; sampling included)"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="1000,1001,1002,1003,1004,1005,1006,1007,1008,1009")
    ap.add_argument("--seconds", type=float, default=360.0, help="unmoved seconds per cell")
    ap.add_argument("--foreign", default="/work/shared/foreign")
    args = ap.parse_args()
    print(f"drift benchmark on {platform.machine()} {platform.node()}")
    print("time per check:")
    timing()
    seeds = [int(x) for x in args.cells.split(",") if x]
    print(f"simulated random cells {seeds} at 320x240:")
    worst: dict[str, float | None] = dict.fromkeys(SIZES, 0.0)
    checks = alarms = confirmed = 0
    for seed in seeds:
        smallest, n, a, c = sim_cell(seed, args.seconds)
        checks, alarms, confirmed = checks + n, alarms + a, confirmed + c
        print(f"  cell {seed}: smallest detected {smallest}; single checks beyond {a}/{n}")
        for k, v in smallest.items():
            w = worst[k]
            worst[k] = None if v is None or w is None else max(w, v)
    print(f"  smallest move detected in every cell: {worst}")
    print(
        f"  unmoved, objects passing: {alarms} of {checks} single checks beyond a limit, "
        f"{confirmed} false alarms confirmed by two checks in a row (the runner's)"
    )
    folder = Path(args.foreign)
    if (folder / "moved").is_dir():
        print(f"foreign recordings in {folder}:")
        foreign(folder)


if __name__ == "__main__":
    main()
