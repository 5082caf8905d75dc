"""Labelled tracks of the tools part, run once per cell and kept on disk (no pickle).

    python benchmarks/track_cache.py --cells 1,2,3 [--widths 320] [--seeds 1,2]
                                     [--teach 12] [--test 2] --work DIR

Runs the tools part of ``benchmarks/robustness.py`` in each development cell and
width (calibration on the empty belt; teaching run of ``--teach`` objects per taught
class on the first object seed, fragment tracks dropped by the teaching rule; a mixed
test stream of taught and never-taught shapes on the second seed, default
configuration), and writes per cell ``DIR/tracks-CELL-WIDTH.npz``: every kept track's
per-frame features, dimensions and points on the object, its fused dimensions, kind,
class and (test tracks) pose and true dimensions, and the test run's extra results.
:func:`load_cell` reads it back as :class:`tofcell.app.teach.TrackFeatures`, so a
decision rule can be studied offline in seconds (``benchmarks/decision.py``). A cell
already in ``DIR`` is not run again (delete it after changing the pipeline).

Development cells (below 1000) and object seeds 1, 2 only: constants are chosen on
these figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness import (
    CAL_FRAMES,
    TAUGHT,
    UNTAUGHT,
    empty_calibration,
    run,
    stream,
    taught_tracks,
    with_stream,
)

from tofcell.app.config import CellConfig
from tofcell.app.teach import (
    TrackFeatures,
    tracks_from_results,
)
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell
from tofcell.hw.sim.score import score


def truth_dims(o: dict[str, Any]) -> tuple[float, float, float]:
    """Length >= width, height (m) of a placed object's posed extents."""
    x, y, z = o["size_m"]
    return (max(x, y), min(x, y), z)


@dataclasses.dataclass
class CellTracks:
    cell: int
    width: int
    teach: list[TrackFeatures]
    test: list[TrackFeatures]
    #: per test track: the object's pose and true (length, width, height) in m
    test_pose: list[str]
    test_truth_m: list[tuple[float, float, float]]
    #: test objects without a result, and results matching no object (or a second one)
    missed: int
    extras: int
    seconds: float


def run_cell(cell_id: int, width: int, seeds: list[int], n_teach: int, n_test: int) -> CellTracks:
    t0 = time.perf_counter()
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    cal = empty_calibration(s0, config)
    teach_seed, test_seed = seeds[0], seeds[-1]
    teach, _, _ = taught_tracks(s0, cal, config, teach_seed, n_teach)
    kinds = (*TAUGHT, *UNTAUGHT)
    s = with_stream(s0, stream(kinds, n_test * len(kinds)), test_seed)
    results, cell = run(s, test_seed, cal, config, True)
    dicts = [r.to_dict() for r in results]
    sc = score(dicts, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)
    test: list[TrackFeatures] = []
    poses: list[str] = []
    truths: list[tuple[float, float, float]] = []
    for rd, o in sc.matched:
        r = next(r for r, d in zip(results, dicts, strict=True) if d is rd)
        test += tracks_from_results(o["kind"], s.name, [r.track])
        poses.append(str(o["pose"]))
        truths.append(truth_dims(o))
    missed = sum(o["kind"] in TAUGHT for o in sc.missed)
    return CellTracks(
        cell_id,
        width,
        teach,
        test,
        poses,
        truths,
        missed,
        len(sc.phantoms),
        time.perf_counter() - t0,
    )


def _pack(tracks: list[TrackFeatures], prefix: str, out: dict[str, np.ndarray]) -> list[Any]:
    feats, dims, pts, idx = [], [], [], []
    meta = []
    for i, t in enumerate(tracks):
        feats += t.features
        dims += t.dims
        pts += t.points or [0] * len(t.features)
        idx += [i] * len(t.features)
        meta.append(
            {
                "class": t.class_name,
                "source": t.source,
                "track_id": t.track_id,
                "kind": t.kind,
                "track_dims": list(t.track_dims),
                "n_frames": t.n_frames,
                "seen_s": t.seen_s,
                "transit_s": t.transit_s,
            }
        )
    n_feat = feats[0].shape[0] if feats else 0
    out[f"{prefix}_features"] = np.array(feats, dtype=np.float64).reshape(-1, n_feat)
    out[f"{prefix}_dims"] = np.array(dims, dtype=np.float64).reshape(-1, 3)
    out[f"{prefix}_points"] = np.array(pts, dtype=np.int64)
    out[f"{prefix}_track"] = np.array(idx, dtype=np.int64)
    return meta


def save_cell(ct: CellTracks, path: Path) -> None:
    arrays: dict[str, np.ndarray] = {}
    meta = {
        "cell": ct.cell,
        "width": ct.width,
        "teach": _pack(ct.teach, "teach", arrays),
        "test": _pack(ct.test, "test", arrays),
        "test_pose": ct.test_pose,
        "test_truth_m": [list(t) for t in ct.test_truth_m],
        "missed": ct.missed,
        "extras": ct.extras,
        "seconds": ct.seconds,
    }
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, allow_pickle=False, **arrays)
    tmp.replace(path)


def _unpack(z: Any, prefix: str, meta: list[dict[str, Any]]) -> list[TrackFeatures]:
    f, d, p, idx = (z[f"{prefix}_{k}"] for k in ("features", "dims", "points", "track"))
    out = []
    for i, m in enumerate(meta):
        sel = np.flatnonzero(idx == i)
        out.append(
            TrackFeatures(
                m["class"],
                m["source"],
                int(m["track_id"]),
                m["kind"],
                [np.array(f[j]) for j in sel],
                [tuple(float(v) for v in d[j]) for j in sel],  # type: ignore[misc]
                tuple(m["track_dims"]),  # type: ignore[arg-type]
                int(m["n_frames"]),
                float(m["seen_s"]),
                float(m["transit_s"]),
                [int(p[j]) for j in sel],
            )
        )
    return out


def load_cell(path: Path) -> CellTracks:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        return CellTracks(
            int(meta["cell"]),
            int(meta["width"]),
            _unpack(z, "teach", meta["teach"]),
            _unpack(z, "test", meta["test"]),
            list(meta["test_pose"]),
            [tuple(t) for t in meta["test_truth_m"]],  # type: ignore[misc]
            int(meta["missed"]),
            int(meta["extras"]),
            float(meta["seconds"]),
        )


def cell_path(work: Path, cell: int, width: int) -> Path:
    return work / f"tracks-{cell}-{width}.npz"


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
