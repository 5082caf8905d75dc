"""Simulator frame rate at 640x480 on one core.

    python benchmarks/sim_speed.py [--frames N]

Scenes: the default cell empty, and with 5 and 10 objects (boxes and tools) in
view. For each: median and p99 time of a whole ``SimCell.render`` (ray casting,
multipath, sensor model), the frame rate and its ratio to the 30 fps the demo
and the tests need; and, in the same process on the same buffers, the sensor
model (the largest stage) as the numba kernel against its straightforward numpy
twin ``hw.sim.reference.sense_reference``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from collections.abc import Callable

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np

from tofcell.hw.sim import _render
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.reference import sense_reference
from tofcell.hw.sim.scenario import ObjectSpec, StreamConfig, load_scenario

KINDS = [
    "box",
    "u_channel",
    "helmet",
    "box",
    "rod_washers",
    "extrusion",
    "box",
    "formwork_panel",
    "angle_bracket",
    "plate",
]


def scene(n_objects: int) -> SimCell:
    """The default cell with ``n_objects`` in two rows across the view."""
    s = load_scenario("default")
    v, x0 = s.belt.speed_m_s, s.stream.spawn_x_m
    objs = []
    for k in range(n_objects):
        x = -0.45 + 0.9 * (k // 2) / max(1, (n_objects - 1) // 2)
        y = -0.14 if k % 2 else 0.14
        objs.append(
            ObjectSpec(
                KINDS[k],
                size_m=(0.22, 0.16, 0.05 + 0.02 * k),
                yaw_deg=17.0 * k,
                y_m=y,
                t_enter_s=-(x - x0) / v,
            )
        )
    return SimCell(dataclasses.replace(s, stream=StreamConfig(objects=tuple(objs))), seed=1)


def timed(fn: Callable[[int], object], n: int) -> np.ndarray:
    """Milliseconds of ``fn(i)`` for i = 1 .. n."""
    out = []
    for i in range(1, n + 1):
        t = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t)
    return np.asarray(out) * 1000


def bench_scene(n: int, frames: int) -> str:
    """One table row for a scene with ``n`` objects."""
    c = scene(n)
    c.render(0)  # compile (cached) and warm up
    render = timed(c.render, frames)
    H, W = c.intrinsics.shape
    depth, amp = np.empty((H, W), np.float32), np.empty((H, W), np.float32)
    key = np.uint64(_render.frame_key(1, 0))

    def kernel(_: int) -> None:
        _render.sense(
            c._t,
            c._cos,
            c._rho,
            c._id,
            c._ray_norm,
            c._illum,
            c._bias,
            c._tof,
            key,
            _render.NORMALS,
            _render.SINE,
            c._r_work,
            c._a_work,
            depth,
            amp,
        )

    def twin(_: int) -> None:
        sense_reference(c._t, c._cos, c._rho, c._ray_norm, c._illum, c._bias, c._tof, key)

    k_ms = float(np.median(timed(kernel, frames)))
    t_ms = float(np.median(timed(twin, max(5, frames // 10))))
    med = float(np.median(render))
    return (
        f"| {n} | {med:.1f} | {np.percentile(render, 99):.1f} | {1000 / med:.0f} | "
        f"{1000 / med / 30:.1f} | {k_ms:.1f} | {t_ms:.0f} | {t_ms / k_ms:.0f}x |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, "
        f"{args.frames} frames per scene"
    )
    print(
        "| objects in view | render median ms | render p99 ms | fps | x real time (30 fps) "
        "| sensor model numba ms | numpy twin ms | numba speed-up |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for n in (0, 5, 10):
        print(bench_scene(n, args.frames))


if __name__ == "__main__":
    main()
