"""Labelled tracks of the tools part, run once per cell and kept on disk (no pickle).

    python benchmarks/track_cache.py --cells 1,2,3 [--widths 320] [--seeds 1,2]
                                     [--teach 12] [--test 2] --work DIR

Runs the tools part of ``benchmarks/robustness.py`` in each development cell and
width (calibration on the empty belt; teaching run of ``--teach`` objects per taught
class on the first object seed, fragment tracks dropped by the teaching rule; a mixed
test stream of taught and never-taught shapes on the second seed, default
configuration), and writes per cell ``DIR/tracks-CELL-WIDTH.npz`` (:mod:`cell_tracks`:
every kept track's per-view features of both feature sets, ``robustness.BOTH_SETS``,
dimensions and points on the object, its fused dimensions, kind, class and, for test
tracks, pose and true dimensions, and the test run's missed objects and extra
results), so that a decision rule or a feature set can be studied offline in seconds
(``benchmarks/decision.py``, ``benchmarks/feature_sets.py``). A cell already in
``DIR`` is not run again (delete it after changing the pipeline or the features).

Development cells (below 1000) and object seeds 1, 2 only: constants are chosen on
these figures.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


sys.path.insert(0, str(Path(__file__).resolve().parent))

from cell_tracks import CellTracks, cell_path, save_cell
from robustness import collect_tracks, empty_calibration

from tofcell.app.config import CellConfig
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell


def run_cell(cell_id: int, width: int, seeds: list[int], n_teach: int, n_test: int) -> CellTracks:
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    cal = empty_calibration(s0, config)
    return collect_tracks(cell_id, width, s0, cal, config, seeds, n_teach, n_test)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="1,2,3")
    ap.add_argument("--widths", default="320")
    ap.add_argument("--seeds", default="1,2", help="object seeds: teach,test")
    ap.add_argument("--teach", type=int, default=12)
    ap.add_argument("--test", type=int, default=2)
    ap.add_argument("--work", type=Path, required=True)
    a = ap.parse_args()
    cells = [int(c) for c in a.cells.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    if any(c >= HELD_OUT_FIRST for c in cells) or any(s in (3, 4) for s in seeds):
        sys.exit("track_cache: development cells (< 1000) and seeds (not 3, 4) only")
    for c in cells:
        for w in (int(x) for x in a.widths.split(",")):
            path = cell_path(a.work, c, w)
            if path.is_file():
                continue
            ct = run_cell(c, w, seeds, a.teach, a.test)
            save_cell(ct, path)
            print(
                f"cell {c} {w}: {len(ct.teach)} taught, {len(ct.test)} test tracks, "
                f"{ct.extras} extra, {ct.seconds:.0f} s",
                file=sys.stderr,
            )


if __name__ == "__main__":
    main()
