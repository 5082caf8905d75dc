"""The two feature sets side by side on the same tracks: the paper's Laplacian
eigenvalues against the height-profile and outline descriptors (issue 21, item 7).

    python benchmarks/feature_sets.py --work DIR [--cells 1,2,3] [--widths 320]
                                      [--sets laplacian,profile,both] [--window 0]

Reads the labelled tracks ``benchmarks/track_cache.py --work DIR`` kept (development
cells; every view carries both sets and the dimensions, ``robustness.BOTH_SETS``),
and per cell and feature set trains the classifier on the teaching tracks with that
set's columns alone, as ``tofcell train`` does, and decides every test track as the
live system does (:class:`TrackClassifier`: every whole view, or the last
``--window``, weighted by their points, exactly one SVM positive, the dimension
model; a box no SVM claims is a box). Prints per set: taught tracks named right,
never-taught tracks unknown (or box), round never-taught shapes reported as box, the
cross-validation's share, and the misses. Development cells only: the choice of the
default set is made here; the held-out figures come from ``benchmarks/robustness.py``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cell_tracks import load_cell
from robustness import BOTH_SETS, ROUND, SET_CHOICES, TAUGHT, score_tools

from tofcell.app.config import ClassifySection
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST

#: the sets compared: each with the dimensions (robustness' and both together)
SETS: dict[str, tuple[str, ...]] = {**SET_CHOICES, "both": BOTH_SETS.sets}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--cells", default="")
    ap.add_argument("--widths", default="320")
    ap.add_argument("--sets", default=",".join(SETS))
    ap.add_argument(
        "--window",
        type=int,
        default=ClassifySection().average_frames,
        help="views fused (classify.average_frames: 0 every whole view, the default)",
    )
    a = ap.parse_args()
    paths = sorted(a.work.glob("tracks-*.npz"))
    if a.cells:
        want = {(int(c), int(w)) for c in a.cells.split(",") for w in a.widths.split(",")}
        paths = [p for p in paths if tuple(int(v) for v in p.stem.split("-")[1:]) in want]
    if a.window < 0:
        ap.error(f"--window {a.window}: need >= 0 (0: every whole view)")
    names = a.sets.split(",")
    t0 = time.perf_counter()
    rows: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
    for p in paths:
        ct = load_cell(p)
        if ct.cell >= HELD_OUT_FIRST:
            sys.exit(f"feature_sets: {p} is a held-out cell: development cells only")
        for n in names:
            t1 = time.perf_counter()
            try:
                r = score_tools(ct.teach, ct.test, SETS[n], a.window)
            except ValueError as e:  # a cache of older code (other features per view)
                sys.exit(f"feature_sets: {p}: {e}")
            r.update(cell=ct.cell, width=ct.width, seconds=time.perf_counter() - t1)
            rows[n].append(r)
            print(f"cell {ct.cell}@{ct.width} {n}: {r}", file=sys.stderr)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), python "
        f"{platform.python_version()}; {time.perf_counter() - t0:.0f} s; cells "
        + ", ".join(p.stem for p in paths)
    )
    print(
        "| feature set | taught named right | never-taught unknown | round shapes as box "
        "| cross-validation (rows) | teaching refused |"
    )
    print("|---|---|---|---|---|---|")
    for n in names:
        ok = [r for r in rows[n] if "right" in r]
        right, taught = sum(r["right"] for r in ok), sum(r["taught_tracks"] for r in ok)
        unk, nov = sum(r["unknown"] for r in ok), sum(r["untaught_tracks"] for r in ok)
        rb, nr = sum(r["round_box"] for r in ok), sum(r["round_tracks"] for r in ok)
        cv = sum(r["cv"] for r in ok) / max(len(ok), 1)
        print(
            f"| {n} | {right} / {taught} ({100 * right / max(taught, 1):.1f} %) | "
            f"{unk} / {nov} ({100 * unk / max(nov, 1):.1f} %) | {rb} / {nr} | "
            f"{100 * cv:.1f} % | {len(rows[n]) - len(ok)} |"
        )
    for n in names:
        cost = [r["decide_ms_per_track"] for r in rows[n] if r.get("decide_ms_per_track")]
        views = [r["views_per_track"] for r in rows[n] if r.get("views_per_track")]
        if cost:
            print(
                f"decision {n}: median {sorted(cost)[len(cost) // 2]:.2f} ms per track over the "
                f"cells' medians ({min(cost):.2f}-{max(cost):.2f}), {sum(views) / len(views):.0f} "
                "views fused per track on average"
            )
    for n in names:
        ms = [f"cell {r['cell']}: {m}" for r in rows[n] if "misses" in r for m in r["misses"]]
        print(f"misses {n}: " + ("; ".join(ms) or "none"))
    print(f"round kinds: {', '.join(ROUND)}; taught: {', '.join(TAUGHT)}")


if __name__ == "__main__":
    main()
