"""What the status page's height image costs, per image, in the server's thread.

    python benchmarks/statuspage_cost.py [--frames 180]

Runs the simulated e2e cell (tests/data/e2e.toml: 320x240, and the default scenario
at 640x480) through the runner with a :class:`StatusPageSink`'s state, and for each
frame with objects in view renders the page's PNG (height above the belt, boxes,
labels: :func:`tofcell.app.sinks.statuspage.height_image` and the PNG encoding),
reporting the median and largest time. The page asks for at most one per
``status_page.image_every_s`` (0.5 s): two a second cost twice this.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from tofcell.app.runner import Runner
from tofcell.app.sinks.latest import LatestSink
from tofcell.app.sinks.statuspage import _png, height_image
from tofcell.calib.calibration import calibrate
from tofcell.hw.camera import open_camera

E2E = Path(__file__).resolve().parent.parent / "tests" / "data" / "e2e.toml"


class Renders(LatestSink):
    name = "renders"

    def __init__(self) -> None:
        super().__init__(1)
        self.ms: list[float] = []

    def frame(self, report):  # type: ignore[no-untyped-def]
        super().frame(report)
        cal = self.latest.calibration
        if report.tracks and cal is not None:
            t0 = time.perf_counter()
            _png(height_image(report, cal))
            self.ms.append((time.perf_counter() - t0) * 1000)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=180)
    a = ap.parse_args()
    print(f"{platform.machine()}, {os.cpu_count()} cores")
    for uri in (f"sim://{E2E}?seed=4", "sim://default?seed=1"):
        with open_camera(f"{uri}&frames={a.frames}") as cam:
            frames = [cam.grab() for _ in range(20)]
            cal = calibrate(frames)
            sink = Renders()
            Runner(cal, sinks=[sink]).run(cam)
        ms = np.array(sink.ms)
        w, h = cal.camera.shape[1], cal.camera.shape[0]
        print(f"{w}x{h}: {len(ms)} images, median {np.median(ms):.1f} ms, max {ms.max():.1f} ms")


if __name__ == "__main__":
    main()
