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

from tofcell.app.classify import ClassifyStage
from tofcell.app.config import CellConfig
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.teach import (
    TeachConfig,
    TrackFeatures,
    belt_speed_m_s,
    belt_transit_s,
    evaluate_tracks,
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
from tofcell.models.errors import ModelError
from tofcell.models.laplacian import FeatureParams
from tofcell.models.store import Model

#: taught tool classes: the default model's seven and a thin-walled open shape
TAUGHT = (*TRAINED_TOOLS, "open_crate")
#: never taught: must come out unknown (or box)
UNTAUGHT = ("pipe", "bowl", "t_bar", "tray", "clamp")
CAL_FRAMES = 20
#: the targets of issue 9
TARGET_P95_MM = {640: 2.5, 320: 5.0}
TARGET_TOOLS_RIGHT = 0.95
TARGET_UNKNOWN = 0.90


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
    classify = ClassifyStage(features=FeatureParams(with_dimensions=True)) if features else None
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


def labelled_tracks(
    s: Scenario, seed: int, cal: BeltCalibration, config: CellConfig
) -> tuple[list[TrackFeatures], int, int]:
    """Tracks of a run labelled with the kind of the object they match, and the missed
    objects and extra results of the run."""
    results, cell = run(s, seed, cal, config, True)
    truth = cell.ground_truth()
    dicts = [r.to_dict() for r in results]
    sc = score(dicts, truth, CAL_FRAMES / s.fps, s.duration_s)
    kind_of = {id(r): o["kind"] for r, o in sc.matched}
    tracks = []
    for r, d in zip(results, dicts, strict=True):
        if id(d) in kind_of:
            tracks += tracks_from_results(kind_of[id(d)], s.name, [r.track])
    return tracks, len(sc.missed), len(sc.phantoms)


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


def tools_part(
    s0: Scenario,
    cal: BeltCalibration,
    config: CellConfig,
    seeds: list[int],
    n_teach: int,
    n_test: int,
) -> dict[str, Any]:
    """Teach on the first seed, test on the last. Teaching is what ``tofcell train``
    does with a recording per class, on one mixed run whose tracks are labelled with
    the kind of the object they match (the ground truth): per class, the teaching rule
    drops fragment tracks (:func:`tofcell.app.teach.judge_tracks`), and a result that
    matches no object is counted, not taught."""
    teach_seed, test_seed = seeds[0], seeds[-1]
    teach, dropped, sc = taught_tracks(s0, cal, config, teach_seed, n_teach)
    try:
        clf = train_from_tracks(teach, TAUGHT, seed=0, dimension_check=True)
    except ModelError as e:  # teaching refused (a class the camera cannot see): a failure
        return {"refused": str(e), "teach_fragments_dropped": dropped}
    model = Model(clf, FeatureParams(with_dimensions=True), {})
    kinds = (*TAUGHT, *UNTAUGHT)
    s = with_stream(s0, stream(kinds, n_test * len(kinds)), test_seed)
    test, missed, extra = labelled_tracks(s, test_seed, cal, config)
    ev = evaluate_tracks(model, test, novel=UNTAUGHT)
    w = config.classify.average_frames
    known = [ev.classes[k] for k in TAUGHT if k in ev.classes]
    nov = [ev.classes[k] for k in UNTAUGHT if k in ev.classes]
    return {
        "teach_tracks": len(teach),
        "teach_fragments_dropped": dropped,
        "teach_missed": len(sc.missed),
        "teach_extra": len(sc.phantoms),
        "cv": float(clf.info.get("cv_success", float("nan"))),
        "test_missed": missed,
        "test_extra": extra,
        "right": sum(r.tracks_ok.get(w, 0) for r in known),
        "taught_tracks": sum(r.n_tracks for r in known),
        "unknown": sum(r.tracks_ok.get(w, 0) for r in nov),
        "untaught_tracks": sum(r.n_tracks for r in nov),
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


def unit(args: tuple[int, int, list[int], list[str], int, int, int]) -> dict[str, Any]:
    cell_id, width, seeds, parts, n_boxes, n_teach, n_test = args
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
        out["tools"] = tools_part(s0, cal, config, seeds, n_teach, n_test)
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
    return bad


def table(units: list[dict[str, Any]]) -> str:
    rows = [
        "| cell | px | height m | tilt across/along/roll deg | noise mm | guides mm | boxes "
        "missed / extra | box p95 L/W/H mm | tools right | tools extra | untaught unknown "
        "| teach fragments dropped | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for u in units:
        tilt = "/".join(f"{v:+.0f}" for v in u["tilt_deg"][:2]) + f"/{u['tilt_deg'][2]:+.1f}"
        head = (
            f"| {u['cell']} | {u['width']} | {u['height_m']:.2f} | {tilt} | "
            f"{u['noise_mm']:.1f} | {u['rail_mm']:.0f} |"
        )
        if u["calibration"]:
            rows.append(head + " - | - | - | - | - | - | " + "; ".join(verdict(u)) + " |")
            continue
        b, t = u.get("boxes"), u.get("tools")
        bs = (
            f" {b['missed']} / {b['extra']} | " + " / ".join(f"{v:.1f}" for v in b["p95_mm"]) + " |"
            if b
            else " - | - |"
        )
        if t and "refused" in t:
            ts = " refused | - | - | - |"
        elif t:
            n = t["taught_tracks"] + t["test_missed"]
            ts = (
                f" {t['right']}/{n} | {t['test_extra']} | {t['unknown']}/{t['untaught_tracks']} |"
                f" {t['teach_fragments_dropped']} |"
            )
        else:
            ts = " - | - | - | - |"
        v = verdict(u)
        rows.append(head + bs + ts + f" {'; '.join(v) if v else 'met'} |")
    return "\n".join(rows)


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
    ap.add_argument("--work", type=Path, help="keep each cell's figures here (JSON)")
    ap.add_argument("--out", type=Path, help="write the tables here (markdown)")
    ap.add_argument("--foreign", help="folder of the foreign recordings")
    a = ap.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    parts = a.parts.split(",")
    widths = [int(w) for w in a.widths.split(",")]
    todo, done = [], []
    for c in range(a.first_cell, a.first_cell + a.cells):
        for w in widths:
            path = a.work / f"cell-{c}-{w}.json" if a.work else None
            if path is not None and path.is_file():
                done.append(json.loads(path.read_text()))
            else:
                todo.append((c, w, seeds, parts, a.boxes, a.teach, a.test))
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
