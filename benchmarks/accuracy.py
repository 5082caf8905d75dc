"""Accuracy of fused results against the simulator's ground truth.

    python benchmarks/accuracy.py [--duration 60] [--seeds 1] [--first-seed 1]

For each scenario (boxes, touching, tools) and resolution (640x480, 320x240):
render the run, calibrate on its first 20 frames (empty belt), run the pipeline
and the tracker, match the results to the true objects, and report per-axis
errors of the fused box dimensions (p50, p95, max of |error|), missed and
phantom objects, and the share of touching pairs reported as two objects.
"""

from __future__ import annotations

import argparse
import os
import platform

import numpy as np

from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.calib.calibration import calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import Scenario, load_scenario, scaled
from tofcell.hw.sim.score import Score, score


def run(s: Scenario, seed: int, duration_s: float) -> tuple[Score, tuple[int, int, int, int]]:
    cell = SimCell(s, seed)
    n = round(duration_s * s.fps)

    frame = cell.frame

    cal = calibrate([frame(i) for i in range(20)])
    out = ListSink()
    Runner(cal, sinks=[out]).run(frame(i) for i in range(20, n))
    results = [r.to_dict() for r in out.results]
    truth, t0, t1 = cell.ground_truth(), 20 / s.fps, n / s.fps
    sc = score(results, truth, t0, t1)
    return sc, (
        *sc.pairs_separated(truth, "step", t0, t1),
        *sc.pairs_separated(truth, "similar", t0, t1),
    )


def pct(a: np.ndarray) -> str:
    if a.size == 0:
        return "-"
    b = np.abs(a)
    return f"{np.percentile(b, 50):.2f} / {np.percentile(b, 95):.2f} / {b.max():.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument(
        "--first-seed",
        type=int,
        default=1,
        help="seeds 1, 2 are the development seeds; from 3 on held out",
    )
    ap.add_argument("--scenarios", default="boxes,touching,tools")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.duration:.0f} s per run, seeds "
        f"{args.first_seed}..{args.first_seed + args.seeds - 1}"
    )
    print(
        "| scenario | resolution | objects | boxes measured | length err p50/p95/max mm "
        "| width err | height err | bias L/W/H mm | missed | phantoms "
        "| touching pairs apart: step / similar |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.scenarios.split(","):
        for factor in (1, 2):
            s = scaled(load_scenario(name), factor)
            sc_all = Score()
            errs: list[dict[str, np.ndarray]] = []
            pairs = np.zeros(4, dtype=int)
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                sc, p = run(s, seed, args.duration)
                pairs += p
                sc_all.matched += sc.matched
                sc_all.missed += sc.missed
                sc_all.phantoms += sc.phantoms
                errs.append(sc.box_errors_mm())  # per run: pair groups are per run
            e = {k: np.concatenate([x[k] for x in errs]) for k in ("length", "width", "height")}
            bias = " / ".join(
                f"{np.mean(e[k]):+.2f}" if e[k].size else "-" for k in ("length", "width", "height")
            )
            print(
                f"| {name} | {s.camera.width}x{s.camera.height} | "
                f"{len(sc_all.matched) + len(sc_all.missed)} | {e['length'].size} | "
                f"{pct(e['length'])} | {pct(e['width'])} | {pct(e['height'])} | {bias} | "
                f"{len(sc_all.missed)} | {len(sc_all.phantoms)} | "
                f"{pairs[0]}/{pairs[1]} / {pairs[2]}/{pairs[3]} |"
            )


if __name__ == "__main__":
    main()
