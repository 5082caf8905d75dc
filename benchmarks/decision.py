"""The track decision offline: dimension model, fusion and calibration, before / after.

    python benchmarks/decision.py --work DIR [--cells 1,2,3] [--widths 320]

Reads the labelled tracks ``benchmarks/track_cache.py --work DIR`` kept (development
cells, teaching on object seed 1, test stream on seed 2; the features of ``--sets``,
default the default set's, of a cache holding both), trains the classifier on
each cell's teaching tracks as ``tofcell train`` does (``train_from_tracks``: the
dimension model and the Platt maps included) and decides every test track with:

- **dimension check**: *examples* (before issue 21: within 15 mm + 5 % of one taught
  track on every axis) or *model* (:mod:`models.dimensions`);
- **fusion**: *last 8* (the plain mean of the features of the last 8 whole views,
  before) or *weighted* (the last ``average_frames`` views weighted by their points on
  the object, :meth:`TrackClassifier.fused`), or *all* (every whole view, weighted);

and the rest as the live system (exactly one SVM positive; a box no SVM claims is a
box). Prints per variant: taught tracks named right, never-taught tracks unknown (or
box), and the extra results of the test runs (they do not depend on the decision);
then the reliability of the calibrated confidence on held-out teaching tracks (the
cross-validation's, summed over cells) and on the test streams' taught tracks.
Development cells only.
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

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cell_tracks import CellTracks, load_cell
from robustness import BOTH_SETS, TAUGHT, UNTAUGHT, features_of, with_columns

from tofcell.app.classify import TrackClassifier
from tofcell.app.teach import TrackFeatures, train_from_tracks
from tofcell.models.calibration import reliability
from tofcell.models.classifier import RELIABILITY_EDGES, ToolClassifier, fuse_features
from tofcell.models.dimensions import fit_dims_model
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model, load_model, save_model

WINDOW = 8


def old_examples(teach: list[TrackFeatures], names: list[str]) -> list[NDArray[np.float64]]:
    """The dimension examples of before: per class, each taught track's median frame
    dimensions (every third frame, as training used)."""
    out = []
    for n in names:
        ex = [np.median(np.array(t.dims[::3]), axis=0) for t in teach if t.class_name == n]
        out.append(np.array(ex).reshape(-1, 3))
    return out


def old_match(ex: NDArray[np.float64], d: NDArray[np.float64]) -> bool:
    tol = 0.015 + 0.05 * ex
    return bool(np.any(np.all(np.abs(ex - d) <= tol, axis=1)))


def fused(t: TrackFeatures, fusion: str) -> NDArray[np.float64]:
    f = np.stack(t.features)
    w = np.asarray(t.points, dtype=np.float64)
    if fusion == "last 8":
        return fuse_features(f[-WINDOW:])
    if fusion == "weighted":
        return fuse_features(f[-WINDOW:], w[-WINDOW:])
    return fuse_features(f, w)


def decide(
    clf: ToolClassifier,
    ex: list[NDArray[np.float64]],
    t: TrackFeatures,
    dims: str,
    fusion: str,
) -> tuple[str, float]:
    """The reported class name and confidence of one test track."""
    if not t.features:
        return "unknown", 0.0
    f = clf.decision_values(fused(t, fusion))[0]
    pos = np.flatnonzero(f > 0)
    td = np.array(t.track_dims)
    if pos.size == 1:
        k = int(pos[0])
        ok = old_match(ex[k], td) if dims == "examples" else clf.dims_match(k, td)
        if ok:
            p = clf.probabilities(f)
            return clf.class_names[k], float(p[0, k]) if p is not None else float("nan")
    return ("box" if t.kind == "box" else "unknown"), float("nan")


VARIANTS = (
    ("examples", "last 8"),
    ("model", "last 8"),
    ("examples", "weighted"),
    ("model", "weighted"),
    ("model", "all"),
)


def trained(ct: CellTracks, work: Path, retrain: bool, sets: tuple[str, ...]) -> ToolClassifier:
    """The cell's classifier, trained once and kept in ``work`` (``retrain``: again)."""
    d = work / f"model-{ct.cell}-{ct.width}-{'+'.join(sets)}"
    if d.is_dir() and not retrain:
        # the SVMs as trained; the dimension model refitted by this code from the
        # tracks' dimensions, as training fits the final model's (cheap)
        clf = load_model(d).classifier
        clf.dims_model = fit_dims_model(
            [
                np.array([t.track_dims for t in ct.teach if t.class_name == n])
                for n in clf.class_names
            ]
        )
        return clf
    clf = train_from_tracks(ct.teach, TAUGHT, seed=0, dimension_check=True, average_frames=WINDOW)
    save_model(d, clf, features_of(sets), {"digest": f"cell {ct.cell}"})
    return clf


def run_cell(ct: CellTracks, work: Path, retrain: bool, sets: tuple[str, ...]) -> dict[str, Any]:
    t0 = time.perf_counter()
    n = {f.size for t in (*ct.teach, *ct.test) for f in t.features}
    if n == {BOTH_SETS.n_features}:
        ct.teach, ct.test = with_columns(ct.teach, sets), with_columns(ct.test, sets)
    elif sets != ("laplacian",) or n != {FeatureParams(with_dimensions=True).n_features}:
        sys.exit(
            f"decision: cell {ct.cell}@{ct.width}: {sorted(n)} features per view fit neither "
            f"both sets ({BOTH_SETS.n_features}) nor --sets {','.join(sets)}"
        )
    clf = trained(ct, work, retrain, sets)
    ex = old_examples(ct.teach, clf.class_names)
    out: dict[str, Any] = {"cell": ct.cell, "width": ct.width, "extras": ct.extras}
    for dims, fusion in VARIANTS:
        right = n_t = unk = n_u = 0
        conf, ok = [], []
        misses = []
        for t, pose in zip(ct.test, ct.test_pose, strict=True):
            got, c = decide(clf, ex, t, dims, fusion)
            if t.class_name in UNTAUGHT:
                n_u += 1
                unk += got in ("unknown", "box")
            else:
                n_t += 1
                right += got == t.class_name
                if got in clf.class_names:
                    conf.append(c)
                    ok.append(got == t.class_name)
            if got != t.class_name and not (t.class_name in UNTAUGHT and got in ("unknown", "box")):
                why = ""
                if got == "unknown" and clf.dims_model is not None and t.features:
                    f = clf.decision_values(fused(t, fusion))[0]
                    pos = [clf.class_names[i] for i in np.flatnonzero(f > 0)]
                    why = f" (SVM {','.join(pos) or '-'}"
                    if pos == [t.class_name]:
                        k = clf.class_names.index(t.class_name)
                        ex_ = clf.dims_model.excess(k, np.array(t.track_dims))
                        why += f"; dims {ex_:.2f} out"
                    why += ")"
                misses.append(f"{t.class_name} {pose} -> {got}{why}")
        out[f"{dims}/{fusion}"] = {
            "right": right,
            "taught": n_t,
            "unknown": unk,
            "novel": n_u,
            "conf": conf,
            "ok": ok,
            "misses": misses,
        }
    # the live decision's cost per track (fusion, SVMs, dimension model, calibration)
    tc = TrackClassifier(Model(clf, features_of(sets), {}), WINDOW)
    timed = [t for t in ct.test if t.features]
    t1 = time.perf_counter()
    for _ in range(20):
        for t in timed:
            tc.for_track(t.kind, t.features, np.array(t.track_dims), points=t.points)
    out["decision_ms"] = 1000 * (time.perf_counter() - t1) / (20 * max(len(timed), 1))
    out["cv_reliability"] = clf.info["cv_reliability"]
    out["margin"] = clf.dims_model.margin if clf.dims_model is not None else None
    out["seconds"] = time.perf_counter() - t0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--cells", default="")
    ap.add_argument("--widths", default="320")
    ap.add_argument("--retrain", action="store_true", help="train again (models kept in --work)")
    ap.add_argument(
        "--sets",
        default=",".join(FeatureParams().sets),
        help="feature sets of a cache that holds them all (robustness.BOTH_SETS)",
    )
    a = ap.parse_args()
    paths = sorted(a.work.glob("tracks-*.npz"))
    if a.cells:
        want = {(int(c), int(w)) for c in a.cells.split(",") for w in a.widths.split(",")}
        paths = [p for p in paths if tuple(int(v) for v in p.stem.split("-")[1:]) in want]
    t0 = time.perf_counter()
    sets = tuple(a.sets.split(","))
    units = [run_cell(load_cell(p), a.work, a.retrain, sets) for p in paths]
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), python "
        f"{platform.python_version()}; {time.perf_counter() - t0:.0f} s; cells "
        + ", ".join(f"{u['cell']}@{u['width']}" for u in units)
    )
    print("| dimension check | fusion | taught named right | never-taught unknown | extra |")
    print("|---|---|---|---|---|")
    extras = sum(u["extras"] for u in units)
    for dims, fusion in VARIANTS:
        k = f"{dims}/{fusion}"
        r = sum(u[k]["right"] for u in units)
        n = sum(u[k]["taught"] for u in units)
        un = sum(u[k]["unknown"] for u in units)
        nn = sum(u[k]["novel"] for u in units)
        print(
            f"| {dims} | {fusion} | {r} / {n} ({100 * r / max(n, 1):.1f} %) | "
            f"{un} / {nn} ({100 * un / max(nn, 1):.1f} %) | {extras} |"
        )
    for dims, fusion in VARIANTS:
        k = f"{dims}/{fusion}"
        ms = [f"cell {u['cell']}: {m}" for u in units for m in u[k]["misses"]]
        print(f"misses {k}: " + "; ".join(ms))
    print("margins (half-ranges): " + ", ".join(f"{u['margin']:.2f}" for u in units))
    # reliability: held-out teaching tracks (cross-validation), summed over cells
    print("\nreliability of the confidence of named tracks")
    print(
        "| confidence | held-out teaching tracks: n | mean confidence | share right "
        "| test taught tracks: n | mean confidence | share right |"
    )
    print("|---|---|---|---|---|---|---|")
    k = "model/weighted"
    conf = np.array([c for u in units for c in u[k]["conf"]])
    ok = np.array([o for u in units for o in u[k]["ok"]], dtype=bool)
    test_rel = reliability(conf, ok, RELIABILITY_EDGES)
    for i, tr in enumerate(test_rel):
        cv = [u["cv_reliability"][i] for u in units]
        n_cv = sum(int(b["n"]) for b in cv)
        pred = sum(b["n"] * b["predicted"] for b in cv if b["n"]) / n_cv if n_cv else None
        obs = sum(b["n"] * b["observed"] for b in cv if b["n"]) / n_cv if n_cv else None
        f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        print(
            f"| {tr['lo']:.2f}-{tr['hi']:.2f} | {n_cv} | {f(pred)} | {f(obs)} | {tr['n']} | "
            f"{f(tr['predicted'])} | {f(tr['observed'])} |"
        )
    print(
        "live decision per track (ms, median over cells): "
        f"{np.median([u['decision_ms'] for u in units]):.2f}"
    )
    print(
        "seconds per cell (training or loading + decisions): "
        + ", ".join(f"{u['seconds']:.0f}" for u in units)
    )


if __name__ == "__main__":
    main()
