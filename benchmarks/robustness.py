"""Robustness: boxes and tools in random cells the pipeline was not tuned on.

    python benchmarks/robustness.py [--cells 20] [--first-cell 1000] [--widths 640,320]
                                    [--seeds 3,4] [--parts boxes,tools] [--jobs 2]
                                    [--work DIR] [--out FILE.md] [--foreign DIR]

Each cell is :func:`tofcell.hw.sim.random_cell.random_cell` (camera height, tilt,
roll, lens, belt, guides, floor and sensor drawn from the cell's seed; cells from
1000 on are held out: no constant was chosen on them), seen at each width. Per cell
and width, with the default configuration throughout:

- calibration on 20 frames of its empty belt (``tofcell calibrate``'s defaults);
- **boxes**: for each object seed (held out: 3 and 4), a stream of ``--boxes`` boxes
  (some dark); every box must give exactly one result (missed and extra results
  counted per cell), fused |error| p95 of length, width, height over the cell's boxes;
- **tools**: teaching as ``tofcell train`` does (``--teach`` objects per taught class
  on the first seed, in one mixed run labelled by the ground truth; fragment tracks
  dropped by the teaching rule), then a mixed test stream of taught and never-taught
  shapes (the second seed, ``--test`` objects per kind): tracks named right (8-frame
  average, as the live system decides), extra results, never-taught shapes reported
  unknown. Tools are drawn from their families (sizes +-15 %, walls +-22 %).

Then ``../shared/foreign`` (check data, if present) as ``benchmarks/foreign.py``.
Prints (and with ``--out`` writes) a table per cell and the worst cell. ``--work``
keeps each cell's figures as JSON and skips cells already there (delete it after
changing the code).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np
from cell_tracks import CellTracks, cell_path, load_cell, save_cell, truth_dims

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.config import CellConfig
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.teach import (
    TeachConfig,
    TrackFeatures,
    belt_speed_m_s,
    belt_transit_s,
    judge_tracks,
    tracks_from_results,
    train_from_tracks,
)
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.calib.errors import CalibrationError
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.random_cell import HELD_OUT_FIRST, duration_for, random_cell
from tofcell.hw.sim.scenario import RandomStream, Scenario
from tofcell.hw.sim.score import score
from tofcell.hw.sim.shapes import TRAINED_TOOLS
from tofcell.models.classifier import last_views
from tofcell.models.errors import ModelError
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model

#: taught tool classes: the default model's seven and a thin-walled open shape
TAUGHT = (*TRAINED_TOOLS, "open_crate")
#: never taught: must come out unknown (or box)
UNTAUGHT = ("pipe", "bowl", "t_bar", "tray", "clamp", "drum")
CAL_FRAMES = 20
#: the targets of issue 9
TARGET_P95_MM = {640: 2.5, 320: 5.0}
TARGET_TOOLS_RIGHT = 0.95
TARGET_UNKNOWN = 0.90
#: the features the tools part computes: both sets and the dimensions, so that each
#: set's model is taught and tested on the same tracks (:func:`with_columns`)
BOTH_SETS = FeatureParams(with_dimensions=True, sets=("laplacian", "profile"))
#: the feature sets compared (each with the dimensions; both together did worst on the
#: development cells, benchmarks/feature_sets.py, and are not taught here)
SET_CHOICES: dict[str, tuple[str, ...]] = {
    "laplacian": ("laplacian",),
    "profile": ("profile",),
}


def stream(kinds: tuple[str, ...], count: int) -> RandomStream:
    return RandomStream(
        count=count, kinds=kinds, gap_m=(0.15, 0.35), dark_share=0.15, shape_variation=0.15
    )


def with_stream(s: Scenario, r: RandomStream, seed: int) -> Scenario:
    s = dataclasses.replace(s, stream=dataclasses.replace(s.stream, random=r))
    return dataclasses.replace(s, duration_s=duration_for(s, seed))


def run(
    s: Scenario, seed: int, cal: BeltCalibration, config: CellConfig, features: bool
) -> tuple[list[Any], SimCell]:
    cell = SimCell(s, seed)
    out = ListSink()
    classify = ClassifyStage(features=BOTH_SETS) if features else None
    runner = Runner(
        cal,
        pipeline_config=config.pipeline,
        tracker_config=config.tracker,
        config=config.runner,
        classify=classify,
        sinks=[out],
    )
    runner.run(cell.frame(i) for i in range(CAL_FRAMES, s.n_frames))
    return out.results, cell


def with_columns(tracks: list[TrackFeatures], sets: tuple[str, ...]) -> list[TrackFeatures]:
    """The tracks with the features of ``sets`` (and the dimensions) alone
    (:data:`BOTH_SETS` holds them all). Each view's columns are what a run computing only
    those sets gives, but a run of both keeps a view only when every set could be
    computed: a view too small for the Laplacian's graph (fewer than k + 1 voxels) has
    no profile here either, where a profile-only run would keep it."""
    n = {f.size for t in tracks for f in t.features}
    if n - {BOTH_SETS.n_features}:
        raise ValueError(
            f"tracks with {sorted(n)} features per view, not {BOTH_SETS.n_features} "
            "(robustness.BOTH_SETS): a cache of older code"
        )
    cols = BOTH_SETS.columns(sets, with_dimensions=True)
    return [dataclasses.replace(t, features=[f[cols] for f in t.features]) for t in tracks]


def features_of(sets: tuple[str, ...]) -> FeatureParams:
    return dataclasses.replace(BOTH_SETS, sets=sets)


def boxes_part(
    s0: Scenario, cal: BeltCalibration, config: CellConfig, seeds: list[int], n: int
) -> dict[str, Any]:
    missed = extra = truncated = 0
    errors: list[tuple[float, float, float]] = []
    for seed in seeds:
        s = with_stream(s0, stream(("box",), n), seed)
        results, cell = run(s, seed, cal, config, False)
        sc = score(
            [r.to_dict() for r in results], cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s
        )
        missed += len(sc.missed)
        extra += len(sc.phantoms)
        e = sc.box_errors_mm()
        errors += list(zip(e["length"], e["width"], e["height"], strict=True))
        truncated += sum(1 for r, _ in sc.matched if r["truncated"])
    a = np.abs(np.asarray(errors, dtype=np.float64).reshape(-1, 3))
    p95 = [float(np.percentile(a[:, k], 95)) if len(a) else float("nan") for k in range(3)]
    return {"missed": missed, "extra": extra, "measured": len(a), "p95_mm": p95}


def empty_calibration(s0: Scenario, config: CellConfig) -> BeltCalibration:
    """The cell's calibration from CAL_FRAMES frames of its empty belt (raises
    :class:`CalibrationError` as ``tofcell calibrate`` refuses)."""
    empty = SimCell(dataclasses.replace(s0, stream=dataclasses.replace(s0.stream, random=None)), 0)
    return calibrate([empty.frame(i) for i in range(CAL_FRAMES)], params=config.calibration.fit)


def taught_tracks(
    s0: Scenario, cal: BeltCalibration, config: CellConfig, seed: int, n_teach: int
) -> tuple[list[TrackFeatures], int, Any]:
    """Teaching as ``tofcell train`` does, on one mixed run of ``n_teach`` objects per
    taught class (object seed ``seed``) whose tracks are labelled with the kind of the
    object they match (the ground truth): per class, the teaching rule drops fragment
    tracks. The kept tracks, how many were dropped, and the run's score."""
    s = with_stream(s0, stream(TAUGHT, n_teach * len(TAUGHT)), seed)
    results, cell = run(s, seed, cal, config, True)
    transit = belt_transit_s(cal, belt_speed_m_s([r.track for r in results], config.tracker))
    dicts = [r.to_dict() for r in results]
    sc = score(dicts, cell.ground_truth(), CAL_FRAMES / s.fps, s.duration_s)
    kind_of = {id(r): o["kind"] for r, o in sc.matched}
    teach: list[TrackFeatures] = []
    dropped = 0
    for k in TAUGHT:
        mine = [r.track for r, d in zip(results, dicts, strict=True) if kind_of.get(id(d)) == k]
        tracks = tracks_from_results(k, f"{s.name}-{k}", mine, transit)
        why = judge_tracks(tracks, TeachConfig())
        dropped += sum(map(bool, why))
        teach += [t for t, w in zip(tracks, why, strict=True) if not w]
    return teach, dropped, sc


#: round shapes, taught or not (an upright drum, a helmet's dome, a bowl upside down, a
#: lying pipe): their results must never be of kind box (a taught helmet reported as a
#: box is a taught track named wrong as well)
ROUND = ("drum", "helmet", "bowl", "pipe")


def score_tools(
    teach: list[TrackFeatures],
    test: list[TrackFeatures],
    sets: tuple[str, ...],
    average_frames: int,
) -> dict[str, Any]:
    """Teach a model on ``teach`` with the features of ``sets`` (and the dimensions) and
    decide the ``test`` tracks as the live system does: taught tracks named right,
    never-taught tracks unknown (or box), round shapes (:data:`ROUND`) reported as
    boxes."""
    teach_s, test_s = with_columns(teach, sets), with_columns(test, sets)
    try:
        clf = train_from_tracks(
            teach_s, TAUGHT, seed=0, dimension_check=True, average_frames=average_frames
        )
    except ModelError as e:  # teaching refused (a class the camera cannot see): a failure
        return {"refused": str(e)}
    model = Model(clf, features_of(sets), {})
    tc = TrackClassifier(model, average_frames)
    right = unknown = round_box = n_round = 0
    misses = []
    decide_s: list[float] = []
    for t in test_s:
        t0 = time.perf_counter()
        d = tc.for_track(t.kind, t.features, np.array(t.track_dims), points=t.points)
        decide_s.append(time.perf_counter() - t0)
        if t.class_name in TAUGHT:
            ok = d.class_name == t.class_name
            right += ok
        else:
            ok = d.class_name in ("unknown", "box")
            unknown += ok
        if not ok:
            misses.append(f"{t.class_name} -> {d.class_name}")
        if t.class_name in ROUND:
            n_round += 1
            round_box += d.class_name == "box"
    return {
        "cv": float(clf.info.get("cv_success", float("nan"))),
        "right": right,
        "taught_tracks": sum(t.class_name in TAUGHT for t in test_s),
        "unknown": unknown,
        "untaught_tracks": sum(t.class_name not in TAUGHT for t in test_s),
        "round_box": round_box,
        "round_tracks": n_round,
        "misses": misses,
        # the decision's cost, once per track (fusion of its views, SVMs, dimension
        # model, calibration): median ms, and the views fused
        "decide_ms_per_track": 1e3 * float(np.median(decide_s)) if decide_s else None,
        "views_per_track": (
            float(np.mean([len(last_views(t.features, average_frames)) for t in test_s]))
            if test_s
            else None
        ),
    }


def collect_tracks(
    cell_id: int,
    width: int,
    s0: Scenario,
    cal: BeltCalibration,
    config: CellConfig,
    seeds: list[int],
    n_teach: int,
    n_test: int,
) -> CellTracks:
    """The cell's labelled tracks: teaching on the first seed (:func:`taught_tracks`),
    then a mixed test stream of taught and never-taught shapes on the last, each result
    labelled with the kind, pose and true dimensions of the object it matches."""
    t0 = time.perf_counter()
    teach_seed, test_seed = seeds[0], seeds[-1]
    teach, dropped, sc_teach = taught_tracks(s0, cal, config, teach_seed, n_teach)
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
    ct = CellTracks(
        cell=cell_id,
        width=width,
        teach=teach,
        test=test,
        test_pose=poses,
        test_truth_m=truths,
        missed=sum(o["kind"] in TAUGHT for o in sc.missed),
        extras=len(sc.phantoms),
        seconds=time.perf_counter() - t0,
        missed_untaught=sum(o["kind"] not in TAUGHT for o in sc.missed),
        teach_missed=len(sc_teach.missed),
        teach_extras=len(sc_teach.phantoms),
        teach_dropped=dropped,
    )
    return ct


def default_set_name() -> str:
    """The name in :data:`SET_CHOICES` of the default feature set."""
    return next(n for n, v in SET_CHOICES.items() if v == FeatureParams().sets)


def with_default_set(u: dict[str, Any]) -> dict[str, Any]:
    """A cell's figures (as kept in ``--work``) with the top-level tools figures those
    of today's default feature set (each set's are in ``by_set``)."""
    t = u.get("tools")
    name = default_set_name()
    if t and name in t.get("by_set", {}) and t.get("default_set") != name:
        per_set = set().union(*(v.keys() for v in t["by_set"].values()))
        kept = {k: v for k, v in t.items() if k not in per_set}
        u = {**u, "tools": {**kept, **t["by_set"][name], "default_set": name}}
    return u


def tools_figures(
    ct: CellTracks, average_frames: int, names: tuple[str, ...] = tuple(SET_CHOICES)
) -> dict[str, Any]:
    """Each feature set of :data:`SET_CHOICES` named in ``names`` (the default set among
    them) taught and tested on the cell's tracks (:func:`score_tools`); the top-level
    figures are the default set's (:class:`FeatureParams`), ``by_set`` has each. A
    missed taught object counts as a taught track named wrong, a missed never-taught one
    as one not reported unknown."""
    by_set = {}
    n_taught = sum(t.class_name in TAUGHT for t in ct.test)
    n_untaught = len(ct.test) - n_taught + ct.missed_untaught
    for name, sets in SET_CHOICES.items():
        if name not in names:
            continue
        v = score_tools(ct.teach, ct.test, sets, average_frames)
        if "right" in v:
            v["untaught_tracks"] += ct.missed_untaught
        by_set[name] = v
    default = default_set_name()
    return {
        "teach_tracks": len(ct.teach),
        "teach_fragments_dropped": ct.teach_dropped,
        "teach_missed": ct.teach_missed,
        "teach_extra": ct.teach_extras,
        "test_missed": ct.missed,
        "test_missed_untaught": ct.missed_untaught,
        "test_taught_tracks": n_taught,
        "test_untaught_tracks": n_untaught,
        "test_extra": ct.extras,
        "default_set": default,
        **by_set[default],
        "by_set": by_set,
    }


def describe(s: Scenario) -> dict[str, Any]:
    c, b, t = s.camera, s.belt, s.tof
    return {
        "height_m": c.position_m[2],
        "tilt_deg": list(c.tilt_deg),
        "noise_mm": t.sigma_1m_mm,
        "rail_mm": 1000 * b.rail_height_m,
        "belt_refl": b.reflectivity,
        "speed_m_s": b.speed_m_s,
    }


def unit(
    args: tuple[int, int, list[int], list[str], int, int, int, Path | None, tuple[str, ...]],
) -> dict[str, Any]:
    """One cell at one width. With a work folder, the tools part's tracks are kept
    there (:mod:`cell_tracks`) and, when already there, scored again without a run."""
    cell_id, width, seeds, parts, n_boxes, n_teach, n_test, work, set_names = args
    t0 = time.perf_counter()
    s0 = random_cell(cell_id, width)
    config = CellConfig()
    out: dict[str, Any] = {"cell": cell_id, "width": width, **describe(s0)}
    try:
        cal = empty_calibration(s0, config)
    except CalibrationError as e:
        out["calibration"] = str(e)
        return out
    out["calibration"] = ""
    if "boxes" in parts:
        out["boxes"] = boxes_part(s0, cal, config, seeds, n_boxes)
    if "tools" in parts:
        path = None if work is None else cell_path(work, cell_id, width)
        if path is not None and path.is_file():
            ct = load_cell(path)
        else:
            ct = collect_tracks(cell_id, width, s0, cal, config, seeds, n_teach, n_test)
            if path is not None:
                save_cell(ct, path)
        out["tools"] = tools_figures(ct, config.classify.average_frames, set_names)
    out["seconds"] = time.perf_counter() - t0
    return out


def verdict(u: dict[str, Any]) -> list[str]:
    """What failed in one cell, in words (empty: everything met)."""
    if u["calibration"]:
        return [f"calibration refused: {u['calibration']}"]
    bad = []
    b = u.get("boxes")
    if b:
        if b["missed"] or b["extra"]:
            bad.append(f"boxes {b['missed']} missed / {b['extra']} extra")
        lim = TARGET_P95_MM[u["width"]]
        for name, v in zip("LWH", b["p95_mm"], strict=True):
            if not v <= lim:
                bad.append(f"box {name} p95 {v:.1f} mm > {lim:g}")
    t = u.get("tools")
    if t and "refused" in t:
        bad.append(f"teaching refused: {t['refused']}")
    elif t:
        n = t["taught_tracks"] + t["test_missed"]
        if n and t["right"] / n < TARGET_TOOLS_RIGHT:
            bad.append(f"tools right {t['right']}/{n}")
        if t["test_extra"]:
            bad.append(f"tools {t['test_extra']} extra")
        if t["untaught_tracks"] and t["unknown"] / t["untaught_tracks"] < TARGET_UNKNOWN:
            bad.append(f"untaught unknown {t['unknown']}/{t['untaught_tracks']}")
        if t.get("round_box"):
            bad.append(f"round shapes as box {t['round_box']}/{t['round_tracks']}")
    return bad


def table(units: list[dict[str, Any]]) -> str:
    rows = [
        "| cell | px | height m | tilt across/along/roll deg | noise mm | guides mm | boxes "
        "missed / extra | box p95 L/W/H mm | tools right | tools extra | untaught unknown "
        "| round as box | right per feature set | teach fragments dropped | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for u in units:
        tilt = "/".join(f"{v:+.0f}" for v in u["tilt_deg"][:2]) + f"/{u['tilt_deg'][2]:+.1f}"
        head = (
            f"| {u['cell']} | {u['width']} | {u['height_m']:.2f} | {tilt} | "
            f"{u['noise_mm']:.1f} | {u['rail_mm']:.0f} |"
        )
        if u["calibration"]:
            rows.append(head + " - | - | - | - | - | - | - | - | " + "; ".join(verdict(u)) + " |")
            continue
        b, t = u.get("boxes"), u.get("tools")
        bs = (
            f" {b['missed']} / {b['extra']} | " + " / ".join(f"{v:.1f}" for v in b["p95_mm"]) + " |"
            if b
            else " - | - |"
        )
        if t and "refused" in t:
            ts = " refused | - | - | - | - | - |"
        elif t:
            n = t["taught_tracks"] + t["test_missed"]
            per = ", ".join(
                f"{name} {v['right']}/{n}" if "right" in v else f"{name} refused"
                for name, v in t.get("by_set", {}).items()
            )
            ts = (
                f" {t['right']}/{n} | {t['test_extra']} | {t['unknown']}/{t['untaught_tracks']} |"
                f" {t.get('round_box', '-')}/{t.get('round_tracks', '-')} | {per or '-'} |"
                f" {t['teach_fragments_dropped']} |"
            )
        else:
            ts = " - | - | - | - | - | - |"
        v = verdict(u)
        rows.append(head + bs + ts + f" {'; '.join(v) if v else 'met'} |")
    return "\n".join(rows)


def tools_totals(units: list[dict[str, Any]]) -> list[str]:
    """Per feature set, the tools figures summed over cells (a refused teaching counts
    its cell's test objects as wrong)."""
    tools = [u["tools"] for u in units if u.get("tools")]
    out = []
    for name in SET_CHOICES:
        right = n = unk = n_unk = rb = n_rb = refused = 0
        for t in tools:
            v = t.get("by_set", {}).get(name)
            if v is None and "refused" in t and not t.get("by_set"):  # (before the sets)
                v = {"refused": t["refused"]}
            if v is None:
                continue
            if "right" not in v:  # its test objects count as wrong
                refused += 1
                n += t.get("test_taught_tracks", 0) + t.get("test_missed", 0)
                n_unk += t.get("test_untaught_tracks", 0)
                continue
            right += v["right"]
            n += v["taught_tracks"] + t["test_missed"]
            unk += v["unknown"]
            n_unk += v["untaught_tracks"]
            rb += v["round_box"]
            n_rb += v["round_tracks"]
        extra = sum(t.get("test_extra", 0) for t in tools)
        if n or refused:
            out.append(
                f"{name}: taught right {right}/{n} ({100 * right / max(n, 1):.1f} %), "
                f"never-taught unknown {unk}/{n_unk} ({100 * unk / max(n_unk, 1):.1f} %), "
                f"round as box {rb}/{n_rb}, extra {extra}, teaching refused in {refused} cells"
            )
    return out


def badness(u: dict[str, Any]) -> float:
    """For naming the worst cell: failures first, then the box p95 over its target."""
    if u["calibration"]:
        return 1e9
    score_ = 1000.0 * len(verdict(u))
    b = u.get("boxes")
    if b:
        score_ += max(b["p95_mm"]) / TARGET_P95_MM[u["width"]]
    return score_


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=20)
    ap.add_argument("--first-cell", type=int, default=HELD_OUT_FIRST)
    ap.add_argument("--widths", default="640,320")
    ap.add_argument("--seeds", default="3,4", help="object seeds (boxes: each; tools: teach,test)")
    ap.add_argument("--parts", default="boxes,tools")
    ap.add_argument("--boxes", type=int, default=8, help="boxes per seed")
    ap.add_argument("--teach", type=int, default=12, help="objects per taught class")
    ap.add_argument("--test", type=int, default=2, help="test objects per kind")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument(
        "--work",
        type=Path,
        help="keep each cell's figures (JSON) and tools tracks (npz) here; a cell whose "
        "JSON is there is not run again, one whose tracks are is scored again",
    )
    ap.add_argument("--out", type=Path, help="write the tables here (markdown)")
    ap.add_argument("--foreign", help="folder of the foreign recordings")
    ap.add_argument(
        "--sets",
        default=",".join(SET_CHOICES),
        help="feature sets each cell's tools are taught with, of "
        f"{', '.join(SET_CHOICES)} (the default set, {default_set_name()}, among them)",
    )
    a = ap.parse_args()
    set_names = tuple(a.sets.split(","))
    if set(set_names) - set(SET_CHOICES) or default_set_name() not in set_names:
        ap.error(f"--sets {a.sets}: of {', '.join(SET_CHOICES)}, {default_set_name()} among them")
    seeds = [int(x) for x in a.seeds.split(",")]
    parts = a.parts.split(",")
    widths = [int(w) for w in a.widths.split(",")]
    todo, done = [], []
    for c in range(a.first_cell, a.first_cell + a.cells):
        for w in widths:
            path = a.work / f"cell-{c}-{w}.json" if a.work else None
            if path is not None and path.is_file():
                done.append(with_default_set(json.loads(path.read_text())))
            else:
                todo.append((c, w, seeds, parts, a.boxes, a.teach, a.test, a.work, set_names))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for u in pool.map(unit, todo):
            done.append(u)
            v = "; ".join(verdict(u)) or "met"
            print(f"cell {u['cell']} {u['width']}: {v}", file=sys.stderr)
            if a.work:
                a.work.mkdir(parents=True, exist_ok=True)
                (a.work / f"cell-{u['cell']}-{u['width']}.json").write_text(json.dumps(u))
    done.sort(key=lambda u: (u["cell"], -u["width"]))
    lines = [
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {time.perf_counter() - t0:.0f} s with {a.jobs} jobs",
        f"cells {a.first_cell}-{a.first_cell + a.cells - 1}, widths {a.widths}, object seeds "
        f"{a.seeds}, parts {a.parts}; {a.boxes} boxes per seed, {a.teach} taught objects per "
        f"class, {a.test} test objects per kind",
        "",
        table(done),
        "",
    ]
    for w in widths:
        units = [u for u in done if u["width"] == w]
        ok = [u for u in units if not verdict(u)]
        worst = max(units, key=badness)
        lines.append(
            f"{w} px: {len(ok)} of {len(units)} cells meet every target; worst cell "
            f"{worst['cell']} ({'; '.join(verdict(worst)) or 'met'})"
        )
        lines += [f"{w} px tools, summed over its cells: {s}" for s in tools_totals(units)]
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")
    from foreign import foreign_dir

    folder = foreign_dir(a.foreign)
    if folder is None:
        print("\nforeign recordings: not found, skipped")
        return
    import foreign

    sys.argv = ["foreign.py", "--dir", str(folder)]
    print("\nforeign recordings (check data), as benchmarks/foreign.py:")
    foreign.main()


if __name__ == "__main__":
    main()
