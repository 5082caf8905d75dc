"""Labelled tracks of one cell's tools runs, kept on disk (npz without pickle).

What ``benchmarks/robustness.py`` (its ``--work``) and ``benchmarks/track_cache.py``
write per cell and width: every kept teaching and test track's per-view features,
dimensions and points on the object, its fused dimensions, kind and class, and (test
tracks) the object's pose and true dimensions; and the test run's missed objects and
extra results. :func:`load_cell` reads it back as
:class:`tofcell.app.teach.TrackFeatures`, so that a decision rule can be scored
offline in seconds (``benchmarks/decision.py``, ``benchmarks/feature_sets.py``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from tofcell.app.teach import TrackFeatures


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
    #: taught test objects without a result, results matching no object (or a second
    #: one), and never-taught test objects without a result
    missed: int
    extras: int
    seconds: float
    missed_untaught: int = 0
    #: the teaching run's missed objects and extra results, and the fragment tracks
    #: the teaching rule dropped
    teach_missed: int = 0
    teach_extras: int = 0
    teach_dropped: int = 0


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
        "missed_untaught": ct.missed_untaught,
        "teach_missed": ct.teach_missed,
        "teach_extras": ct.teach_extras,
        "teach_dropped": ct.teach_dropped,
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
            int(meta.get("missed_untaught", 0)),
            int(meta.get("teach_missed", 0)),
            int(meta.get("teach_extras", 0)),
            int(meta.get("teach_dropped", 0)),
        )


def cell_path(work: Path, cell: int, width: int) -> Path:
    return work / f"tracks-{cell}-{width}.npz"
