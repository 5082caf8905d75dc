"""Every view's points of one development cell's tools part, kept on disk (no pickle).

    python benchmarks/view_points.py --cell 5 [--width 320] [--seeds 1,6] [--test 3]
                                     --out DIR

Runs the tools part of ``benchmarks/robustness.py`` in a development cell (teaching
run of 12 objects per taught class on the first object seed, fragment tracks dropped
by the teaching rule; a mixed test stream of ``--test`` objects per kind on the
second seed; the profile set only) and keeps, for every view of every kept track, what
the profile features are computed from: the object's belt-frame points, each point's
area weight and the measured rectangle (``DIR/points-CELL-WIDTH.npz``, 0.2-0.7 GB at
320x240, about 2.3 GB at 640x480). A change to the profile's formula can then be
taught and scored on the same views in a minute (``benchmarks/histogram_kernel.py``)
instead of a run of the cell.

The points are those the pipeline handed to the features: this script wraps the
pipeline's ``feature_vector`` to keep its inputs and returns its features unchanged.
Development cells (below 1000) and object seeds other than 3, 4 only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))

import robustness

import tofcell.app.vision.objects as objects
from tofcell.app.config import CellConfig
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell
from tofcell.models.features import FeatureParams
from tofcell.models.profile import SupportsRectangle

#: the features of these runs: the profile and the dimensions (the Laplacian's graph is
#: the slow part of a run, and the profile is the default set)
PROFILE = FeatureParams(with_dimensions=True, sets=("profile",))

Kept = tuple[NDArray[np.float32], NDArray[np.float32], tuple[float, ...]]


def keeping(kept: dict[bytes, Kept]) -> Any:
    """The pipeline's ``feature_vector``, keeping each call's inputs in ``kept`` under
    the bytes of the features it returned (a track's views carry those features)."""
    compute = objects.feature_vector

    def feature_vector(
        points_m: NDArray[np.float64],
        m: SupportsRectangle,
        params: FeatureParams,
        area_m2: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        f = compute(points_m, m, params, area_m2)
        area = np.ones(len(points_m)) if area_m2 is None else area_m2
        rect = (m.length_m, m.width_m, m.height_m, m.yaw_deg, *m.centre_m)
        kept[f.tobytes()] = (np.asarray(points_m, np.float32), np.asarray(area, np.float32), rect)
        return f

    return feature_vector


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", type=int, required=True)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--seeds", default="1,6", help="object seeds: teach,test")
    ap.add_argument("--test", type=int, default=3, help="test objects per kind")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    if a.cell >= HELD_OUT_FIRST or any(s in (3, 4) for s in seeds):
        sys.exit("view_points: development cells (< 1000) and seeds (not 3, 4) only")
    t0 = time.perf_counter()
    kept: dict[bytes, Kept] = {}
    objects.feature_vector = keeping(kept)  # type: ignore[assignment]
    robustness.BOTH_SETS = PROFILE  # the runs' features (robustness.run reads it)
    s0 = random_cell(a.cell, a.width)
    config = CellConfig()
    cal = robustness.empty_calibration(s0, config)
    ct = robustness.collect_tracks(a.cell, a.width, s0, cal, config, seeds, 12, a.test)
    meta: dict[str, Any] = {
        "cell": a.cell,
        "width": a.width,
        "seeds": seeds,
        "test_pose": ct.test_pose,
        "missed": ct.missed,
        "missed_untaught": ct.missed_untaught,
        "extras": ct.extras,
    }
    pts: list[NDArray[np.float32]] = []
    area: list[NDArray[np.float32]] = []
    off = [0]
    for part in ("teach", "test"):
        meta[part] = []
        for t in getattr(ct, part):
            views = []
            for f, n in zip(t.features, t.points, strict=True):
                p, w, rect = kept[f.tobytes()]
                pts.append(p)
                area.append(w)
                off.append(off[-1] + len(p))
                views.append({"rect": list(rect), "points": int(n)})
            meta[part].append(
                {
                    "class": t.class_name,
                    "kind": t.kind,
                    "track_dims": list(t.track_dims),
                    "views": views,
                }
            )
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / f"points-{a.cell}-{a.width}.npz"
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        allow_pickle=False,
        points=np.concatenate(pts) if pts else np.zeros((0, 3), np.float32),
        area=np.concatenate(area) if area else np.zeros(0, np.float32),
        offsets=np.array(off, dtype=np.int64),
        meta_json=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    )
    tmp.replace(path)
    print(
        f"{path}: {len(meta['teach'])} teaching and {len(meta['test'])} test tracks, "
        f"{len(off) - 1} views, {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
