"""The README's main job on the simulated cell: start-up to ready and the share of the
camera's frames the loop processed (issue 18, item 1).

    python benchmarks/startup.py [--camera 'sim://default?realtime=1'] [--duration 60]
                                 [--busy-s 0] [--model default]

Runs :func:`tofcell.app.cell.run` as ``tofcell run`` does (no MCAP log, no live view,
the Modbus server on a free port), with ``on_progress`` timing each start-up step
from the call; ``--busy-s`` burns the CPU that long just before the calibration takes
its frames (the issue's busy machine). Prints the seconds to each step and to ready,
the frames processed against the camera's frames from the loop's first to its last
(the loop's own share: ``processed / (processed + overrun + dropped)``), the frames
that passed while starting, and the lost frames by reason.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from tofcell.app.cell import RunConfig, run
from tofcell.app.classify import TrackClassifier
from tofcell.app.config import CameraSection, CellConfig
from tofcell.app.reasons import Reason
from tofcell.app.sinks.mcaplog import LogSection
from tofcell.app.sinks.modbus.config import ModbusSection
from tofcell.models.store import load_model, model_dir_of


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", default="sim://default?realtime=1")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--busy-s", type=float, default=0.0)
    ap.add_argument("--model", default="default")
    args = ap.parse_args()

    t0 = time.monotonic()
    steps: list[tuple[str, float]] = []

    def progress(step: str, line: str) -> None:
        steps.append((step, time.monotonic() - t0))
        if step == "calibrating" and args.busy_s > 0:
            end = time.monotonic() + args.busy_s
            while time.monotonic() < end:
                pass

    clf = None
    if args.model != "none":
        clf = TrackClassifier(load_model(model_dir_of(args.model)), 8)
    stats = run(
        RunConfig(
            CellConfig(
                camera=CameraSection(args.camera),
                modbus=ModbusSection(port=0, drain_timeout_s=0.0),
                log=LogSection(enabled=False),
            ),
            duration_s=args.duration,
            classifier=clf,
            on_progress=progress,
        )
    )
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores (shared with other work)")
    print(f"camera: {args.camera}, loop {args.duration:g} s, busy {args.busy_s:g} s")
    for step, t in steps:
        print(f"  {t:6.2f} s  {step}")
    r = stats.reasons
    lost = r.get(Reason.OVERRUN, 0) + r.get(Reason.DROPPED, 0)
    share = stats.frames / max(1, stats.frames + lost)
    print(
        f"processed {stats.frames} of {stats.frames + lost} camera frames from the loop's "
        f"first ({100 * share:.2f} %); {stats.starting_frames} passed while starting; "
        f"{stats.results} results; lost by reason: {stats.reasons_line() or 'none'}"
    )


if __name__ == "__main__":
    main()
