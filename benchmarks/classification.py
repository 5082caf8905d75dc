"""Tool classification on simulator runs, in the layout of the paper's Table 2.

    python benchmarks/classification.py [--duration 45] [--count 10] [--test-seeds 2]
                                        [--cache DIR] [--seed-offset 0]

For each taught tool class (``hw.sim.shapes.TRAINED_TOOLS``: the paper's six kinds of
object and an angle) runs of only that shape in random stable poses (flipped ones
included) and random yaw: seed 1 to train, seeds 2, 3, ... to test. The shapes the model
never sees (pipe, bowl, T-bar; seeds 100, ...) measure how often an untaught shape is
reported unknown, and runs of the boxes scenario (seeds 200, ...) how often a carton
keeps class box. ``--seed-offset 1000`` moves every seed by 1000: the held-out runs (the
default model and its constants were chosen on seeds < 1000). Every run goes through the
real pipeline and tracker (as a replay of its recording would: replay is bit-exact);
every object the tracker missed or split (matched against the simulator's ground truth)
counts as a failed track. The runs compute both feature sets (``RUN_FEATURES``); the
variants taught and tested on the same tracks: the paper's eigenvalues alone or with
the object's length, width and height, each with the paper's decision rule alone or
with the dimension check; the profile set (``models.profile``) and both sets, each with
the dimensions and the dimension check. Prints them, the Table 2 layout of the default
configuration beside the paper's figures (86.3 % single-frame test, 98.3 % with 8-frame
averaging), and each set's feature cost per object-frame.

``--cache DIR`` keeps each run's track features as a JSON file, named by the run
(label, seed, duration, count), the feature settings (``FeatureParams.digest``) and
two versions computed at start-up, so that nobody has to remember to bump a number
or clear the cache: :data:`PIPELINE_SOURCES` (the code from a frame to a track's
features: vision stages, tracker, runner, classify stage, teaching's track records,
calibration, features; with the default ``PipelineConfig`` and ``TrackerConfig``)
and :data:`SIMULATOR_SOURCES` (the simulator and its scenario files), each a digest
of the files' bytes read through ``importlib.resources`` (:func:`source_digest`). An
edit of any of those files gives new names, and the old files are never read again
(delete them at leisure).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.resources
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from tofcell.app.classify import ClassifyStage
from tofcell.app.runner import Runner
from tofcell.app.sinks.memory import ListSink
from tofcell.app.teach import (
    WINDOWS,
    TrackFeatures,
    evaluate_tracks,
    table2,
    tracks_from_results,
    train_from_tracks,
)
from tofcell.app.tracking import TrackerConfig, TrackResult
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration, calibrate
from tofcell.hw.sim.cell import SimCell
from tofcell.hw.sim.scenario import RandomStream, Scenario, load_scenario
from tofcell.hw.sim.score import score
from tofcell.hw.sim.shapes import TOOL_SHAPES, TRAINED_TOOLS
from tofcell.models.classifier import ALL_VIEWS
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model

NOVEL = tuple(k for k in TOOL_SHAPES if k not in TRAINED_TOOLS)


#: the modules and packages (all their .py files) whose code makes a run's track
#: features from its frames: the "pipeline version" of the cache
PIPELINE_SOURCES = (
    "tofcell.app.vision",
    "tofcell.app.tracking",
    "tofcell.app.runner",
    "tofcell.app.records",
    "tofcell.app.classify",
    "tofcell.app.teach",
    "tofcell.calib",
    "tofcell.models.laplacian",
    "tofcell.models._features",
    "tofcell.hw.frame",
    "tofcell.hw.intrinsics",
)
#: the simulator's code and scenario files: the "simulator version" of the cache
SIMULATOR_SOURCES = ("tofcell.hw.sim",)


def source_digest(names: tuple[str, ...], extra: str = "") -> str:
    """12 hex digits of SHA-256 over the files of ``names`` (modules: their file;
    packages: every .py and .toml file under them, by relative path) and ``extra``."""
    h = hashlib.sha256(extra.encode())
    for name in names:
        spec = importlib.util.find_spec(name)
        if spec is None:
            raise ModuleNotFoundError(name)
        if spec.submodule_search_locations is None:  # a module
            assert spec.origin is not None
            files = [(name, Path(spec.origin).read_bytes())]
        else:
            files = sorted(_package_files(importlib.resources.files(name), name))
        for rel, data in files:
            h.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()[:12]


def _package_files(
    root: importlib.resources.abc.Traversable, prefix: str
) -> list[tuple[str, bytes]]:
    out = []
    for p in root.iterdir():
        rel = f"{prefix}/{p.name}"
        if p.is_dir():
            if p.name != "__pycache__":
                out += _package_files(p, rel)
        elif p.name.endswith((".py", ".toml")):
            out.append((rel, p.read_bytes()))
    return out


def cache_versions() -> str:
    """The cache names' version part: pipeline and simulator digests."""
    pipe = source_digest(PIPELINE_SOURCES, repr((PipelineConfig(), TrackerConfig())))
    return f"p{pipe}-s{source_digest(SIMULATOR_SOURCES)}"


def shape_run(kind: str, duration_s: float, count: int) -> Scenario:
    s = load_scenario("tools")
    r = dataclasses.replace(s.stream.random or RandomStream(), kinds=(kind,), count=count)
    return dataclasses.replace(
        s, duration_s=duration_s, stream=dataclasses.replace(s.stream, random=r)
    )


def run_tracks(
    s: Scenario,
    seed: int,
    cal: BeltCalibration,
    params: FeatureParams,
    label: str,
    cache: Path | None = None,
) -> tuple[list[TrackFeatures], int]:
    """The labelled tracks of a run and the failures the ground truth shows (missed
    objects and fragments); with ``cache``, kept there as JSON per run, feature
    setting and pipeline and simulator version (see the module's docstring)."""
    key = f"{label}-{seed}-{s.duration_s:g}-{s.stream.random.count if s.stream.random else 0}"
    path = None if cache is None else cache / f"{key}-{params.digest()}-{_VERSIONS}.json"
    if path is not None and path.is_file():
        d = json.loads(path.read_text())
        tracks = [
            TrackFeatures(
                label,
                d["source"],
                t["id"],
                t["kind"],
                [np.array(f) for f in t["f"]],
                [tuple(x) for x in t["d"]],
                tuple(t["td"]),
                points=[int(v) for v in t.get("p", [])],
            )
            for t in d["tracks"]
        ]
        return tracks, int(d["failed"])
    tracks, failed = _run_tracks(s, seed, cal, params, label)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = [
            {
                "id": t.track_id,
                "kind": t.kind,
                "f": [f.tolist() for f in t.features],
                "d": t.dims,
                "td": t.track_dims,
                "p": t.points,
            }
            for t in tracks
        ]
        src = tracks[0].source if tracks else key
        path.write_text(json.dumps({"source": src, "failed": failed, "tracks": rows}))
    return tracks, failed


_VERSIONS = cache_versions()


def _run_tracks(
    s: Scenario, seed: int, cal: BeltCalibration, params: FeatureParams, label: str
) -> tuple[list[TrackFeatures], int]:
    cell = SimCell(s, seed)
    n = round(s.duration_s * s.fps)
    out = ListSink()
    runner = Runner(cal, classify=ClassifyStage(features=params), sinks=[out])
    runner.run(cell.frame(i) for i in range(20, n))
    results: list[TrackResult] = [r.track for r in out.results]
    sc = score([r.to_dict() for r in results], cell.ground_truth(), 20 / s.fps, n / s.fps)
    return tracks_from_results(label, f"{s.name}-{label}-seed{seed}", results), len(
        sc.missed
    ) + len(sc.phantoms)


#: what the runs compute: both feature sets, so that each is taught and tested on the
#: same tracks (:func:`features_of`)
RUN_FEATURES = FeatureParams(sets=("laplacian", "profile"))


def features_of(
    tracks: list[TrackFeatures], sets: tuple[str, ...], with_dims: bool
) -> list[TrackFeatures]:
    """The same tracks with the features of ``sets`` alone and, ``with_dims``, length,
    width, height appended to each frame's (what ``FeatureParams(sets=...,
    with_dimensions=...)`` computes in the pipeline)."""
    cols = RUN_FEATURES.columns(sets, with_dimensions=False)
    out = []
    for t in tracks:
        fs = [f[cols] for f in t.features]
        if with_dims:
            fs = [np.concatenate([f, d]) for f, d in zip(fs, t.dims, strict=True)]
        out.append(dataclasses.replace(t, features=fs))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=45.0, help="seconds per run")
    ap.add_argument("--count", type=int, default=10, help="objects per run")
    ap.add_argument("--cache", type=Path, help="keep the runs' track features here")
    ap.add_argument("--test-seeds", type=int, default=2, help="test runs per class")
    ap.add_argument(
        "--seed-offset",
        type=int,
        default=0,
        help="added to every seed (development: 0; held out: 1000)",
    )
    args = ap.parse_args()
    eig = RUN_FEATURES  # (the graph's parameters are the paper's set's)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; {args.duration:.0f} s runs with {args.count} objects "
        f"each; graph budget {eig.max_points} points, k = {eig.k}"
    )
    empty = SimCell(load_scenario("empty"), 0)
    cal = calibrate([empty.frame(i) for i in range(20)])
    train_tracks: list[TrackFeatures] = []
    for kind in TRAINED_TOOLS:
        tr, _ = run_tracks(
            shape_run(kind, args.duration, args.count),
            1 + args.seed_offset,
            cal,
            eig,
            kind,
            args.cache,
        )
        train_tracks += tr
        print(f"  train {kind}: {len(tr)} tracks", file=sys.stderr)
    test_tracks: list[TrackFeatures] = []
    extra: dict[str, int] = {}
    for kind in (*TRAINED_TOOLS, *NOVEL):
        extra[kind] = 0
        for i in range(args.test_seeds):
            seed = (100 if kind in NOVEL else 2) + i + args.seed_offset
            tr, failed = run_tracks(
                shape_run(kind, args.duration, args.count), seed, cal, eig, kind, args.cache
            )
            test_tracks += tr
            extra[kind] += failed
            print(
                f"  test {kind} seed {seed}: {len(tr)} tracks, {failed} missed or split",
                file=sys.stderr,
            )
    box_tracks: list[TrackFeatures] = []
    for i in range(args.test_seeds):
        s = dataclasses.replace(load_scenario("boxes"), duration_s=args.duration)
        tr, _ = run_tracks(s, 200 + i + args.seed_offset, cal, eig, "box", args.cache)
        box_tracks += [t for t in tr if t.kind == "box"]
    print(f"  boxes: {len(box_tracks)} box tracks", file=sys.stderr)
    summary = [
        "| features | decision | single-frame test | per track av 3 | av 5 | av 8 | whole track "
        "| untaught shapes unknown (whole track) | boxes kept as box (whole track) "
        "| C, gamma | train s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    main_table = ""
    default = FeatureParams(with_dimensions=True)
    both_rules = (("paper's rule", False), ("+ dimension check", True))
    check_only = (("+ dimension check", True),)
    for feat_name, sets, dims, rules in (
        ("eigenvalues (paper)", ("laplacian",), False, both_rules),
        ("eigenvalues + L, W, H", ("laplacian",), True, both_rules),
        ("profile + L, W, H", ("profile",), True, check_only),
        ("eigenvalues + profile + L, W, H", ("laplacian", "profile"), True, check_only),
    ):
        params = FeatureParams(with_dimensions=dims, sets=sets)
        tr_tracks, te_tracks, bx_tracks = (
            features_of(t, sets, dims) for t in (train_tracks, test_tracks, box_tracks)
        )
        if params == default:
            feat_name += " (default)"
        for rule, check in rules:
            t0 = time.perf_counter()
            clf = train_from_tracks(tr_tracks, TRAINED_TOOLS, seed=0, dimension_check=check)
            t_train = time.perf_counter() - t0
            model = Model(clf, params, {})
            ev = evaluate_tracks(model, te_tracks, novel=NOVEL)
            for kind, n in extra.items():
                ev.classes[kind].extra_failures = n
            known = [ev.classes[k] for k in TRAINED_TOOLS]
            frames = sum(r.frames_ok for r in known) / sum(r.n_frames for r in known)
            rates = []
            for w in WINDOWS:
                ok = sum(r.tracks_ok[w] for r in known)
                rates.append(ok / sum(r.n_tracks + r.extra_failures for r in known))
            nov = [ev.classes[k] for k in NOVEL]
            unk = sum(r.tracks_ok[ALL_VIEWS] for r in nov) / sum(
                r.n_tracks + r.extra_failures for r in nov
            )
            kept = evaluate_tracks(model, bx_tracks).classes["box"].track_rate(ALL_VIEWS)
            summary.append(
                f"| {feat_name} | {rule} | {frames:.1%} | "
                + " | ".join(f"{x:.1%}" for x in rates)
                + f" | {unk:.1%} | {kept:.1%} | {clf.info['C']:g}, {clf.info['gamma']:g} "
                f"| {t_train:.0f} |"
            )
            if params == default and check:  # the shipped model's configuration
                main_table = table2(model, ev, novel=NOVEL)
    print(f"\n{len(train_tracks)} training tracks, {len(test_tracks)} test tracks\n")
    print("\n".join(summary))
    print(
        f"\nTable 2 layout, {' + '.join(default.sets)} + L, W, H with the dimension check "
        "(the default model):\n"
    )
    print(main_table)
    print(
        "\nthe paper (Table 2, total): train 95.9 %, test 86.3 %, total 91.2 %, av 3 90.7 %, "
        "av 5 94.1 %, av 8 98.3 %"
    )
    print()
    for sets in (("laplacian",), ("profile",)):
        print(feature_cost(cal, FeatureParams(sets=sets)))


def feature_cost(cal: BeltCalibration, params: FeatureParams) -> str:
    """Feature cost per object-frame: the same frames of every tool shape through the
    pipeline with and without features, in this process; the difference per object."""
    from tofcell.app.vision.pipeline import Pipeline

    frames = []
    for kind in TOOL_SHAPES:
        cell = SimCell(shape_run(kind, 20, 3), 9)
        frames += [cell.frame(i) for i in range(150, 450, 25)]
    plain, with_f = Pipeline(cal), Pipeline(cal, features=params)
    plain.warm_up()
    with_f.warm_up()
    n_obj = sum(1 for f in frames for o in with_f.process(f).objects if o.features is not None)
    t_plain, t_feat = [], []
    for _ in range(3):
        for f in frames:
            t = time.perf_counter()
            plain.process(f)
            t_plain.append(time.perf_counter() - t)
            t = time.perf_counter()
            with_f.process(f)
            t_feat.append(time.perf_counter() - t)
    per_obj = (sum(t_feat) - sum(t_plain)) / (3 * n_obj) * 1000
    return (
        f"feature cost, {'+'.join(params.sets)}: {per_obj:.2f} ms per object-frame "
        f"(graph budget {params.max_points} points; "
        f"{n_obj} objects in {len(frames)} frames; pipeline {1000 * np.median(t_plain):.1f} ms "
        f"median per frame without features, {1000 * np.median(t_feat):.1f} ms with)"
    )


if __name__ == "__main__":
    main()
