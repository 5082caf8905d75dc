"""Why a tool is named wrong: the stage that failed, per miss, in development cells.

    python benchmarks/why_tools.py [--cells 1,2,3] [--widths 320] [--seeds 1,2]
                                   [--teach 12] [--test 2] [--work DIR] [--out FILE.md]

Runs the tools part of ``benchmarks/robustness.py`` (teaching on the first object
seed, a mixed test stream of taught and never-taught shapes on the second, default
configuration, 8-frame average) in each cell and width, and gives every test track
and every extra result the first stage, in the pipeline's order, that failed:

- **no result**: an object that crossed the view gave no result (segmentation or
  tracking);
- **no whole view**: the track has no frame with shape features (never whole);
- **measurement off**: the fused length, width or height differs from the truth (the
  posed shape's extents) by more than 15 mm + 5 % (the dimension check's tolerance):
  pieces, mixed pixels or a view that hides part of the object; the SVM and the
  check that follow see features of another object;
- **SVM vote**: no SVM positive, several positive, or one wrong class positive (the
  paper's rule), with the measurement within tolerance;
- **dimension check**: exactly the right SVM positive, the check refused it;
- **cuboid decision**: a taught tool that no SVM claimed reported as kind box (counted
  as box, not unknown), or a never-taught round shape (pipe, bowl) called a box;
- **open-set rule**: a never-taught shape named as a taught class (one SVM positive
  and the dimensions within tolerance of a taught example);
- **extra**: a result that matches no object, or a second result for one; with its
  kind and dimensions beside the nearest object's.

Only development cells (below 1000) and development object seeds (1, 2): this is for
finding out why, not for figures of merit. Instrumentation lives here, not in the
daemon: it calls the model's own decision function on the tracks the runner gave.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")


import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cell_tracks import truth_dims
from robustness import (
    CAL_FRAMES,
    TAUGHT,
    UNTAUGHT,
    empty_calibration,
    features_of,
    run,
    stream,
    taught_tracks,
    with_columns,
    with_stream,
)

from tofcell.app.classify import TrackClassifier
from tofcell.app.config import CellConfig
from tofcell.app.teach import (
    TrackFeatures,
    tracks_from_results,
    train_from_tracks,
)
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, random_cell
from tofcell.hw.sim.score import score, truth_xy
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model

ROUND = ("pipe", "bowl")
#: "measurement off": (absolute m, relative) tolerance per axis against the truth (the
#: dimension check's before issue 21)
DIMS_TOLERANCE = (0.015, 0.05)
STAGES = (
    "no result",
    "no whole view",
    "measurement off",
    "SVM vote",
    "dimension check",
    "cuboid decision",
    "open-set rule",
)


def dims_off(got: tuple[float, float, float], want: tuple[float, float, float]) -> bool:
    a, r = DIMS_TOLERANCE
    return any(abs(g - w) > a + r * w for g, w in zip(got, want, strict=True))


def diagnose(
    model: Model, t: TrackFeatures, truth: dict[str, Any], window: int, novel: bool
) -> dict[str, Any]:
    """One test track: the live decision and the first stage that failed ('' if
    right)."""
    clf = model.classifier
    tc = TrackClassifier(model, window)
    td = np.array(t.track_dims)
    want = truth_dims(truth)
    row: dict[str, Any] = {
        "class": t.class_name,
        "pose": truth["pose"],
        "kind": t.kind,
        "dims_mm": [round(1000 * v, 1) for v in t.track_dims],
        "truth_mm": [round(1000 * v, 1) for v in want],
        "whole_frames": len(t.features),
        "frames": t.n_frames,
    }
    got = tc.for_track(t.kind, t.features, td).class_name
    row["got"] = got
    if not t.features:
        row["stage"] = "" if novel else "no whole view"
        return row
    mean = np.mean(np.stack(t.features[-window:]), axis=0)
    f = clf.decision_values(mean)[0]
    pos = [clf.class_names[i] for i in np.flatnonzero(f > 0)]
    row["svm_positive"] = pos
    row["svm_top"] = clf.class_names[int(np.argmax(f))]
    row["dims_m"] = list(t.track_dims)
    off = dims_off(t.track_dims, want)
    row["measurement_off"] = off
    if novel:
        if got in clf.class_names:
            row["stage"] = "measurement off" if off else "open-set rule"
        elif got == "box" and t.class_name in ROUND:
            row["stage"] = "cuboid decision"
        else:
            row["stage"] = ""
        return row
    if got == t.class_name:
        row["stage"] = ""
    elif off:
        row["stage"] = "measurement off"
    elif pos != [t.class_name]:
        row["stage"] = "SVM vote"
    elif not clf.dims_match(clf.class_names.index(t.class_name), td):
        row["stage"] = "dimension check"
        assert clf.dims_model is not None
        k = clf.class_names.index(t.class_name)
        row["excess"] = round(clf.dims_model.excess(k, td), 2)
        row["margin"] = round(clf.dims_model.margin, 2)
    elif got == "box":
        row["stage"] = "cuboid decision"
    else:
        row["stage"] = "?"
    return row


def cell_unit(
    cell_id: int, width: int, seeds: list[int], n_teach: int, n_test: int
) -> dict[str, Any]:
    """Teach and test in one cell as ``robustness.collect_tracks``, with a row per track."""
    t0 = time.perf_counter()
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    cal = empty_calibration(s0, config)
    teach_seed, test_seed = seeds[0], seeds[-1]
    teach, _, _ = taught_tracks(s0, cal, config, teach_seed, n_teach)
    sets = FeatureParams().sets  # the default set's columns of the runs' both sets
    teach = with_columns(teach, sets)
    clf = train_from_tracks(teach, TAUGHT, seed=0, dimension_check=True)
    model = Model(clf, features_of(sets), {})
    kinds = (*TAUGHT, *UNTAUGHT)
    s = with_stream(s0, stream(kinds, n_test * len(kinds)), test_seed)
    results, cell = run(s, test_seed, cal, config, True)
    truth = cell.ground_truth()
    dicts = [r.to_dict() for r in results]
    sc = score(dicts, truth, CAL_FRAMES / s.fps, s.duration_s)
    rows = []
    for rd, o in sc.matched:
        r = next(r for r, d in zip(results, dicts, strict=True) if d is rd)
        (t,) = with_columns(tracks_from_results(o["kind"], s.name, [r.track]), sets)
        rows.append(diagnose(model, t, o, config.classify.average_frames, o["kind"] in UNTAUGHT))
    for o in sc.missed:
        rows.append(
            {
                "class": o["kind"],
                "pose": o["pose"],
                "stage": "no result" if o["kind"] in TAUGHT else "",
                "got": "-",
                "truth_mm": [round(1000 * v, 1) for v in truth_dims(o)],
            }
        )
    extras = []
    for d in sc.phantoms:
        t_s = d["t_last_ns"] * 1e-9
        near = min(
            truth["objects"],
            key=lambda o: float(
                np.hypot(*np.subtract(truth_xy(o, t_s, truth), (d["x_mm"] / 1e3, d["y_mm"] / 1e3)))
            ),
        )
        dist = float(
            np.hypot(*np.subtract(truth_xy(near, t_s, truth), (d["x_mm"] / 1e3, d["y_mm"] / 1e3)))
        )
        extras.append(
            {
                "kind": d["kind"],
                "dims_mm": [round(d[k], 1) for k in ("length_mm", "width_mm", "height_mm")],
                "frames": d["n_frames"],
                "whole": d["n_whole"],
                "near": near["kind"],
                "near_pose": near["pose"],
                "near_mm": round(1000 * dist),
                "near_truth_mm": [round(1000 * v, 1) for v in truth_dims(near)],
            }
        )
    return {
        "cell": cell_id,
        "width": width,
        "cv": float(clf.info.get("cv_success", float("nan"))),
        # the taught tracks' dimensions per class (m), for studying a dimension model
        "examples_m": {
            n: [list(t.track_dims) for t in teach if t.class_name == n] for n in clf.class_names
        },
        "rows": rows,
        "extras": extras,
        "seconds": time.perf_counter() - t0,
    }


def summary(units: list[dict[str, Any]]) -> str:
    """Counts of misses per stage, taught and never-taught apart, and extra results."""
    taught: Counter[str] = Counter()
    novel: Counter[str] = Counter()
    n_t = n_n = 0
    for u in units:
        for r in u["rows"]:
            if r["class"] in UNTAUGHT:
                n_n += 1
                novel[r["stage"]] += 1
            else:
                n_t += 1
                taught[r["stage"]] += 1
    lines = [
        "| stage that failed | taught tracks | never-taught tracks |",
        "|---|---|---|",
    ]
    for st in STAGES:
        lines.append(f"| {st} | {taught.get(st, 0)} | {novel.get(st, 0)} |")
    lines.append(f"| (right) | {taught.get('', 0)} | {novel.get('', 0)} |")
    lines.append(f"| total | {n_t} | {n_n} |")
    n_extra = sum(len(u["extras"]) for u in units)
    lines.append(f"| extra results | {n_extra} | |")
    return "\n".join(lines)


def details(units: list[dict[str, Any]]) -> str:
    lines = [
        "| cell | px | class | pose | stage | got | kind | SVM positive | dims mm | truth mm "
        "| dimension model: excess |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for u in units:
        for r in u["rows"]:
            if not r["stage"]:
                continue
            pos = ",".join(r.get("svm_positive", [])) or "-"
            dm = "x".join(f"{v:.0f}" for v in r.get("dims_mm", [])) or "-"
            tm = "x".join(f"{v:.0f}" for v in r["truth_mm"])
            near = "-"
            if "excess" in r:
                near = f"{r['excess']:.2f} half-ranges out (margin {r['margin']:.2f})"
            lines.append(
                f"| {u['cell']} | {u['width']} | {r['class']} | {r['pose']} | {r['stage']} | "
                f"{r['got']} | {r.get('kind', '-')} | {pos} | {dm} | {tm} | {near} |"
            )
        for e in u["extras"]:
            dm = "x".join(f"{v:.0f}" for v in e["dims_mm"])
            tm = "x".join(f"{v:.0f}" for v in e["near_truth_mm"])
            lines.append(
                f"| {u['cell']} | {u['width']} | (extra) near {e['near']} | {e['near_pose']} | "
                f"extra, {e['near_mm']} mm off, {e['frames']} frames ({e['whole']} whole) | - | "
                f"{e['kind']} | - | {dm} | {tm} | - |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="1,2,3")
    ap.add_argument("--widths", default="320")
    ap.add_argument("--seeds", default="1,2", help="object seeds: teach,test")
    ap.add_argument("--teach", type=int, default=12)
    ap.add_argument("--test", type=int, default=2)
    ap.add_argument("--work", type=Path)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    cells = [int(c) for c in a.cells.split(",")]
    seeds = [int(x) for x in a.seeds.split(",")]
    if any(c >= HELD_OUT_FIRST for c in cells) or any(s in (3, 4) for s in seeds):
        sys.exit("why_tools: development cells (< 1000) and seeds (not 3, 4) only")
    t0 = time.perf_counter()
    units = []
    for c in cells:
        for w in (int(x) for x in a.widths.split(",")):
            path = a.work / f"why-{c}-{w}.json" if a.work else None
            if path is not None and path.is_file():
                units.append(json.loads(path.read_text()))
                continue
            u = cell_unit(c, w, seeds, a.teach, a.test)
            print(f"cell {c} {w}: {u['seconds']:.0f} s", file=sys.stderr)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(u))
            units.append(u)
    text = "\n".join(
        [
            f"machine: {platform.machine()}, {os.cpu_count()} cores (shared), python "
            f"{platform.python_version()}; {time.perf_counter() - t0:.0f} s",
            f"cells {a.cells}, widths {a.widths}, object seeds {a.seeds}; {a.teach} taught "
            f"objects per class, {a.test} test objects per kind",
            "",
            summary(units),
            "",
            details(units),
        ]
    )
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
