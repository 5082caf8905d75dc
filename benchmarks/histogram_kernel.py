"""The profile's height histogram with hard bins and with its kernel, on the same views.

    python benchmarks/histogram_kernel.py --work DIR [--cells 1,2,3,5,7] [--widths 320]

Reads the views ``benchmarks/view_points.py --out DIR`` kept (development cells:
every view's points, area weights and rectangle) and computes each view's profile
features twice: as :func:`tofcell.models.profile.profile_features` does now (each
point's weight spread over the height bins by a Gaussian one bin wide) and with the
hard bins of before (the first :data:`HEIGHT_BINS` columns replaced by each point's
weight in the one bin its height falls in). Each is taught on the cell's teaching
tracks as ``tofcell train`` does (``train_from_tracks``: dimension model, Platt maps)
and decides the cell's test tracks as the live system does (the whole transit fused,
a box no SVM claims a box). Prints per cell and in total: taught tracks named right
(a missed taught object counts as one named wrong), never-taught tracks unknown (or
box), round shapes (``robustness.ROUND``) reported as boxes, and the misses; then
the cost per view, on the first cell's views in this process: the whole profile as it
is now, and its height histogram with the kernel against hard bins.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness import ROUND, TAUGHT
from view_points import PROFILE

from tofcell.app.classify import TrackClassifier
from tofcell.app.config import CellConfig
from tofcell.app.teach import TrackFeatures, train_from_tracks
from tofcell.models.profile import HEIGHT_BINS, height_histogram, profile_features
from tofcell.models.store import Model

VARIANTS = ("hard bins", "kernel")


def hard_histogram(z: NDArray[np.float64], w: NDArray[np.float64]) -> NDArray[np.float64]:
    """The height histogram of before: each point's weight in the bin of its height."""
    idx = np.minimum((z * HEIGHT_BINS).astype(np.int64), HEIGHT_BINS - 1)
    return np.bincount(idx, weights=w, minlength=HEIGHT_BINS)


def _rect(rect: list[float]) -> SimpleNamespace:
    """A kept view's rectangle (length, width, height, yaw, centre x, y) as the profile
    reads it."""
    length, width, height, yaw, cx, cy = rect
    return SimpleNamespace(
        length_m=length, width_m=width, height_m=height, yaw_deg=yaw, centre_m=(cx, cy)
    )


def view_features(
    p: NDArray[np.float32], area: NDArray[np.float32], rect: list[float], variant: str
) -> NDArray[np.float64]:
    """One view's profile features (and length, width, height) in ``variant``."""
    r = _rect(rect)
    pts, w = p.astype(np.float64), area.astype(np.float64)
    f = profile_features(pts, r, w)
    if variant == "hard bins":
        z = np.clip(pts[:, 2] / max(r.height_m, 1e-4), 0.0, 1.0)
        f[:HEIGHT_BINS] = hard_histogram(z, w / w.sum())
    return np.concatenate([f, [r.length_m, r.width_m, r.height_m]])


def load_tracks(path: Path, variant: str) -> tuple[list[TrackFeatures], list[TrackFeatures], Any]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        pts, area, off = z["points"], z["area"], z["offsets"]
    out: dict[str, list[TrackFeatures]] = {}
    v = 0
    for part in ("teach", "test"):
        out[part] = []
        for i, t in enumerate(meta[part]):
            feats, dims, n = [], [], []
            for view in t["views"]:
                s, e = int(off[v]), int(off[v + 1])
                v += 1
                feats.append(view_features(pts[s:e], area[s:e], view["rect"], variant))
                dims.append(tuple(view["rect"][:3]))
                n.append(int(view["points"]))
            out[part].append(
                TrackFeatures(
                    t["class"],
                    f"{path.name}-{part}",
                    i,
                    t["kind"],
                    feats,
                    dims,
                    tuple(t["track_dims"]),
                    len(feats),
                    math.nan,
                    math.nan,
                    n,
                )
            )
    return out["teach"], out["test"], meta


def score(path: Path, variant: str, average_frames: int) -> dict[str, Any]:
    teach, test, meta = load_tracks(path, variant)
    clf = train_from_tracks(
        teach, TAUGHT, seed=0, dimension_check=True, average_frames=average_frames
    )
    tc = TrackClassifier(Model(clf, PROFILE, {}), average_frames)
    r: dict[str, Any] = {"right": 0, "taught": meta["missed"], "unknown": 0, "seeds": meta["seeds"]}
    r.update(untaught=meta["missed_untaught"], round_box=0, round=0, misses=[])
    for t, pose in zip(test, meta["test_pose"], strict=True):
        d = tc.for_track(t.kind, t.features, np.array(t.track_dims), points=t.points)
        if t.class_name in TAUGHT:
            r["taught"] += 1
            ok = d.class_name == t.class_name
            r["right"] += ok
        else:
            r["untaught"] += 1
            ok = d.class_name in ("unknown", "box")
            r["unknown"] += ok
        if t.class_name in ROUND:
            r["round"] += 1
            r["round_box"] += d.class_name == "box"
        if not ok:
            r["misses"].append(f"{t.class_name} {pose} -> {d.class_name}")
    return r


def cost_ms(path: Path, max_views: int = 2000) -> dict[str, float]:
    """Per view (ms): the profile features as now, and the height histogram alone with
    the kernel and with hard bins, on up to ``max_views`` views of ``path``."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta_json"]).decode())
        pts, area, off = z["points"], z["area"], z["offsets"]
    rects = [v["rect"] for part in ("teach", "test") for t in meta[part] for v in t["views"]]
    step = max(1, len(rects) // max_views)
    views = []
    for i in range(0, len(rects), step):
        s, e = int(off[i]), int(off[i + 1])
        p, w = pts[s:e].astype(np.float64), area[s:e].astype(np.float64)
        z_ = np.clip(p[:, 2] / max(rects[i][2], 1e-4), 0.0, 1.0)
        views.append((p, w, rects[i], z_, w / w.sum()))
    out = {}
    t = time.perf_counter()
    for p, w, rect, _, _ in views:
        profile_features(p, _rect(rect), w)
    out["profile"] = 1e3 * (time.perf_counter() - t) / len(views)
    for name, fn in (("kernel", height_histogram), ("hard bins", hard_histogram)):
        t = time.perf_counter()
        for _, _, _, z_, wn in views:
            fn(z_, wn)
        out[name] = 1e3 * (time.perf_counter() - t) / len(views)
    out["views"] = len(views)
    out["points"] = float(np.mean([len(v[0]) for v in views]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--cells", default="1,2,3,5,7")
    ap.add_argument("--widths", default="320")
    a = ap.parse_args()
    average_frames = CellConfig().classify.average_frames
    t0 = time.perf_counter()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}"
    )
    print()
    print(
        "| cell | px | seeds | histogram | taught named right | never-taught unknown "
        "| round as box | misses |"
    )
    print("|---|---|---|---|---|---|---|---|")
    keys = ("right", "taught", "unknown", "untaught", "round_box", "round")
    total = {v: dict.fromkeys(keys, 0) for v in VARIANTS}
    found: list[Path] = []
    for w in (int(x) for x in a.widths.split(",")):
        for c in (int(x) for x in a.cells.split(",")):
            path = a.work / f"points-{c}-{w}.npz"
            if not path.exists():
                print(f"| {c} | {w} | - | (no {path.name}) | | | | |")
                continue
            found.append(path)
            for v in VARIANTS:
                r = score(path, v, average_frames)
                for k in keys:
                    total[v][k] += r[k]
                print(
                    f"| {c} | {w} | {','.join(map(str, r['seeds']))} | {v} "
                    f"| {r['right']}/{r['taught']} "
                    f"| {r['unknown']}/{r['untaught']} | {r['round_box']}/{r['round']} "
                    f"| {'; '.join(r['misses']) or '-'} |",
                    flush=True,
                )
    print()
    for v, t in total.items():
        share = 100 * t["right"] / max(t["taught"], 1)
        unk = 100 * t["unknown"] / max(t["untaught"], 1)
        print(
            f"{v}: taught named right {t['right']}/{t['taught']} ({share:.1f} %), never-taught "
            f"unknown {t['unknown']}/{t['untaught']} ({unk:.1f} %), round as box "
            f"{t['round_box']}/{t['round']}"
        )
    if found:
        first = found[0]
        c = cost_ms(first)
        print(
            f"cost per view ({first.name}, {c['views']:.0f} views of {c['points']:.0f} points on "
            f"average): profile {c['profile']:.3f} ms, its height histogram with the kernel "
            f"{c['kernel']:.3f} ms, with hard bins {c['hard bins']:.3f} ms"
        )
    print(f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
