"""``tofcell`` command line.

Every reported problem is one line ``tofcell: error: ...`` on stderr and exit
status 2; a traceback means a bug. ``tofcell run`` exits 78 (EX_CONFIG) instead when
what it starts from is invalid (configuration, camera URI, calibration file, model):
:class:`~tofcell.hw.errors.InvalidSetup`, on which systemd does not restart it; its
argument errors stay 2. Arguments are checked before a command does
any work (:mod:`tofcell.app.cli_checks`): each command's ``check`` runs in
:func:`main` before the command itself, and fills in the defaults that depend on
other options or on the environment.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

from tofcell.app.cli_checks import (
    check_image_name,
    check_int_range,
    check_min_float,
    check_not_empty,
    check_not_input,
    check_output_dir,
    check_output_file,
    check_text_file,
    env_default,
    uri_input_path,
)
from tofcell.hw.errors import ConfigError, InvalidSetup, TofcellError
from tofcell.hw.files import InputPaths, write_text

if TYPE_CHECKING:
    from tofcell.app.classify import TrackClassifier
    from tofcell.app.config import CalibrationSection, CellConfig
    from tofcell.app.runlog import Run
    from tofcell.app.sinks.base import Sink
    from tofcell.app.sinks.modbus.config import ModbusSection
    from tofcell.calib.calibration import BeltCalibration
    from tofcell.models.features import FeatureParams

# one BLAS thread (set before numpy loads): the eigen-solves of the shape features are
# small, and a fixed thread count keeps replays byte-identical
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

log = logging.getLogger("tofcell")
#: tofcell evaluate's plot of the features per class (the paper's Figure 10 for the
#: eigenvalues)
FEATURES_PNG = "features.png"

#: environment variables read by ``tofcell run`` as the defaults of its options (the
#: systemd unit's environment file sets them); unset or empty: the built-in default
ENV_CAMERA = "TOFCELL_CAMERA"
ENV_CALIBRATION = "TOFCELL_CALIBRATION"
ENV_MODEL = "TOFCELL_MODEL"
ENV_CONFIG = "TOFCELL_CONFIG"


def _version() -> str:
    try:
        return version("tofcell")
    except PackageNotFoundError:  # run from a tree that is not installed
        return "unknown"


class _Parser(argparse.ArgumentParser):
    """argparse's errors as one line ``tofcell: error: ...`` (exit status 2), as every
    other reported problem."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"tofcell: error: {message} (see: {self.prog} --help)\n")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)-7s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


@contextmanager
def invalid_setup(where: str = "") -> Iterator[None]:
    """What ``tofcell run`` starts from: an error of the configuration, calibration or
    model layer in the block is :class:`InvalidSetup` (exit 78), its message prefixed
    with ``where`` (where the value came from, when the message cannot say)."""
    from tofcell.calib.errors import CalibrationError
    from tofcell.models.errors import ModelError

    try:
        yield
    except (ConfigError, CalibrationError, ModelError) as e:
        raise InvalidSetup(f"{where}{e}") from e


def cmd_run(args: argparse.Namespace) -> int:
    from tofcell.app.cell import EndedAtStart, RunConfig, StoppedAtStart, run
    from tofcell.app.service import limit_threads
    from tofcell.app.sinks.terminal import TerminalView, wanted
    from tofcell.calib.calibration import load_calibration
    from tofcell.calib.errors import CalibrationError

    limit_threads(1)
    with invalid_setup(args.calibration_from):
        cal = load_calibration(args.calibration) if args.calibration else None
    with invalid_setup(args.model_from):
        classifier = _classifier(args.model, args.average_frames)
    tree = args.tree
    cell = dataclasses.replace(
        tree,
        camera=dataclasses.replace(tree.camera, uri=args.camera),
        calibration=dataclasses.replace(tree.calibration, frames=args.calibration_frames),
        modbus=args.modbus,
        log=args.log,
        live=args.live_section,
        status_page=args.status_page_section,
    )
    try:
        stats = run(
            RunConfig(
                cell=cell,
                calibration=cal,
                duration_s=args.duration,
                classifier=classifier,
                results_path=Path(args.results) if args.results else None,
            ),
            # the terminal view when stderr is a terminal; plain log lines otherwise
            [TerminalView(sys.stderr)] if not args.plain and wanted(sys.stderr) else [],
        )
    except CalibrationError as e:
        if cal is None:  # calibrating from live frames was refused: not the files' fault
            raise
        # a calibration file for another camera (size, intrinsics): the file is wrong
        raise InvalidSetup(f"{args.calibration_from}{args.calibration}: {e}") from e
    if stats.frames > 0:
        return 0
    if isinstance(stats, StoppedAtStart):
        log.info("stopped before the first frame was processed (a signal during the start)")
        return 0
    if isinstance(stats, EndedAtStart):
        sys.stderr.write(
            f"tofcell: error: --duration {args.duration:g} s ended before the first frame "
            f"was processed, during the start: {stats.during}\n"
        )
        return 1
    why = f" ({stats.reasons_line()})" if stats.reasons else ""
    sys.stderr.write(
        f"tofcell: error: no frame processed after the calibration{why}: {args.camera} "
        "ended or delivered nothing usable (a recording needs more frames than "
        f"--calibration-frames {args.calibration_frames}, or give --calibration)\n"
        if cal is None
        else f"tofcell: error: no frame processed{why}: {args.camera} ended or delivered "
        "nothing usable\n"
    )
    return 1


def _classifier(model_dir: str, average_frames: int) -> TrackClassifier | None:
    """The tool classifier of ``model_dir``; "none" runs without classes."""
    from tofcell.app.classify import TrackClassifier
    from tofcell.models.store import load_model, model_dir_of

    if model_dir == "none":
        return None
    path = model_dir_of(model_dir)
    model = load_model(path)
    log.info(
        "model %s: classes %s",
        path,
        ", ".join(f"{i} {n}" for n, i in sorted(model.class_ids.items(), key=lambda t: t[1])),
    )
    return TrackClassifier(model, average_frames)


def cmd_sim(args: argparse.Namespace) -> int:
    from tofcell.app.progress import Progress
    from tofcell.hw.camera import open_camera
    from tofcell.hw.errors import EndOfStream
    from tofcell.hw.recording import RecordingWriter
    from tofcell.hw.sim.backend import SimCamera

    uri = f"sim://{args.scenario}?seed={args.seed}"
    if args.kinds:
        uri += f"&kinds={args.kinds}"
    if args.count is not None:
        uri += f"&count={args.count}"
    cam = open_camera(uri)
    assert isinstance(cam, SimCamera)
    n = round(
        (args.duration if args.duration is not None else cam.scenario.duration_s) * cam.scenario.fps
    )
    if n < 1:
        raise ConfigError(
            f"--duration {args.duration:g}: shorter than one frame of scenario "
            f"{args.scenario} ({cam.scenario.fps:g} fps)"
        )
    cam.n_frames = n
    progress = Progress(n, f"sim {args.scenario}")
    with cam, RecordingWriter(args.out, depth_encoding=args.depth_encoding) as writer:
        for i in range(n):
            try:
                writer.write(cam.grab())
            except EndOfStream:
                break
            progress.update(i + 1)
        progress.close()
        truth = cam.ground_truth()
        truth["frames"] = writer.n_frames
        writer.attach("ground_truth.json", json.dumps(truth, indent=1).encode())
    log.info(
        "wrote %d frames of scenario %s (seed %d) to %s",
        writer.n_frames,
        args.scenario,
        args.seed,
        args.out,
    )
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tofcell.app.sources import grab_frames, parse_range, to_uri
    from tofcell.calib.calibration import calibrate
    from tofcell.calib.region import parse_roi
    from tofcell.calib.report import encode_report, render_report

    start, stop = parse_range(args.frames)
    roi = parse_roi(args.roi) if args.roi else None
    section = args.tree.calibration
    frames = grab_frames(args.input, start, stop, section.grab_timeout_s)
    params = dataclasses.replace(
        section.fit, downstream=args.downstream, surface_degree=args.surface_degree
    )
    cal = calibrate(
        frames,
        roi_uv=roi,
        params=params,
        source={"input": to_uri(args.input), "range": [start, stop]},
    )
    motion = _check_downstream(to_uri(args.input), cal, stop, args.downstream, section)
    also: list[tuple[str, bytes]] = []
    if args.report:  # rendered first: the two files are put in place together
        from tofcell.calib.calibration import average_depth

        depth = average_depth(frames, params.min_pixel_valid_share)
        image = render_report(cal, depth, frames[-1].amplitude)
        also.append((args.report, encode_report(args.report, image)))
    cal.save(args.out, also=tuple(also))
    q = cal.quality
    n = cal.plane.normal
    sys.stdout.write(
        f"calibration written to {args.out}\n"
        f"  plane normal (camera) ({n[0]:+.5f}, {n[1]:+.5f}, {n[2]:+.5f})\n"
        f"  camera-to-belt distance {cal.plane.offset * 1000:.1f} mm, "
        f"tilt {q['tilt_deg']:.2f} deg\n"
        f"  belt width {cal.belt_width_m * 1000:.1f} mm, inliers {q['inlier_share']:.1%}\n"
        f"  residual rms: plane {q['plane_rms_mm']:.2f} mm, after surface model "
        f"{q['surface_rms_mm']:.2f} mm\n"
        f"  {motion}\n"
    )
    if args.report:
        sys.stdout.write(f"  report image {args.report}\n")
    return 0


def _check_downstream(
    uri: str,
    cal: BeltCalibration,
    stop: int,
    downstream: str,
    section: CalibrationSection,
    max_frames: int = 450,
) -> str:
    """Refuse a ``--downstream`` that disagrees with the objects' motion in the frames
    of a recording after the calibration's (at most ``max_frames``: the pipeline and
    the tracker with the new calibration, :mod:`tofcell.app.motion`): they must move
    within 45 deg of the belt frame's +x. A live camera or a recording without moving
    objects is not checked; the line returned says so, or what was measured."""
    if not uri.startswith("replay://"):
        return (
            f"direction of motion: not checked against --downstream {downstream} (not a recording)"
        )
    from tofcell.app.motion import measure_motion
    from tofcell.calib.errors import CalibrationError

    m = measure_motion(uri, cal, stop, max_frames, section.grab_timeout_s)
    if m.tracks == 0:
        return (
            f"direction of motion: not checked against --downstream {downstream} (no object "
            f"moves in the {m.frames} frames of the recording after the calibration's)"
        )
    seen = (
        f"{m.tracks} objects in frames {stop}-{stop + m.frames - 1} moved toward "
        f"{m.image_direction} ({m.angle_deg:+.0f} deg from the belt's x axis, median "
        f"{m.speed_m_s * 1000:.0f} mm/s)"
    )
    if abs(m.angle_deg) > 45.0:
        raise CalibrationError(
            f"--downstream {downstream} disagrees with the belt's motion: {seen}; "
            f"calibrate with --downstream {m.image_direction}"
        )
    return f"direction of motion: {seen}, as --downstream {downstream} says"


def cmd_replay(args: argparse.Namespace) -> int:
    from tofcell.app.runlog import expand, find_runs, read_run_file

    paths = expand(args.recording)
    jump = args.result_id is not None or args.at is not None
    if len(paths) == 1 and not jump and read_run_file(paths[0]).seq == 0:
        return _replay_recording(args, paths[0])
    runs = find_runs(paths)
    return _replay_run(args, _the_run(args, runs))


def _the_run(args: argparse.Namespace, rs: list[Run]) -> Run:
    """The run a replay is of: --run's, the only one, or the one that holds
    --result-id."""
    if args.run is not None:
        for r in rs:
            if r.run_id == args.run:
                return r
        raise ConfigError(f"--run {args.run}: not among {', '.join(r.run_id for r in rs)}")
    if args.result_id is not None:
        holding = [r for r in rs if any(e.result_id == args.result_id for e in r.index())]
        if len(holding) == 1:
            return holding[0]
    if len(rs) > 1:
        raise ConfigError(
            f"the files given hold {len(rs)} runs ({', '.join(r.run_id for r in rs)}): "
            "give --run ID (tofcell inspect lists them)"
        )
    return rs[0]


def _replay_run(args: argparse.Namespace, run: Run) -> int:
    """A run's files as one stream; or, with --result-id / --at, just what one result
    needs (docs/logging.md, "A run")."""
    import json as _json

    from tofcell.app.offline import recorded_calibration, replay_run
    from tofcell.app.runlog import compare_run, find_result, parse_at, result_at, window_for
    from tofcell.calib.calibration import load_calibration

    rec = run.files[0].path
    cal = load_calibration(args.calibration) if args.calibration else recorded_calibration(rec)
    clf = _replay_classifier(args, rec)
    tree = args.tree
    seqs = [f.seq for f in run.files]
    sys.stdout.write(
        f"run {run.run_id}: {len(run.files)} files"
        + (f" (numbers {seqs[0]}-{seqs[-1]})" if seqs[0] else "")
        + "\n"
    )
    if (line := run.start_line()) is not None:
        sys.stdout.write(line + "\n")
    for g in run.gaps:
        sys.stdout.write(g.line() + "; the replay goes on after it with the tracker restarted\n")
    span = run.device_span()
    run_s = (span[1] - span[0]) / 1e9 if span else 0.0
    target = None
    start = stop = None
    found = None
    if args.result_id is not None:
        found = find_result(run, args.result_id)
    elif args.at is not None:
        found = result_at(run, parse_at(args.at, run))
    if found is not None:
        target = found[0]
        start, stop = window_for(run, found[1], args.lead_s)
    sinks: list[Sink] = []
    if args.explain:
        from tofcell.app.explain import ExplainSink

        sinks.append(ExplainSink())
    stats, results, cam = replay_run(
        run,
        cal,
        clf,
        tree.runner,
        tree.pipeline,
        tree.tracker,
        start_ns=start,
        stop_ns=stop,
        sinks=sinks,
    )
    replayed_s = sum(s.last_ns - s.first_ns for s in cam.segments) / 1e9
    sys.stdout.write(f"{stats.summary()}\n")
    if stats.reasons:
        sys.stdout.write(f"lost or unusable frames by reason: {stats.reasons_line()}\n")
    records = [r.to_dict() for r in results]
    if target is not None:
        mine = [r for r in results if r.to_dict().get("result_id") == target.get("result_id")]
        if not mine:
            mine = [r for r in results if r.track.t_first_ns == target["t_first_ns"]]
        records = [r.to_dict() for r in mine[:1]]
        sys.stdout.write(
            f"result {target.get('result_id')} (track {target['track_id']}): replayed "
            f"{replayed_s:.2f} s of the run's {run_s:.2f} s\n"
        )
        if args.explain and mine:
            from tofcell.app.explain import ExplainSink, class_scores, explain_png, explain_text

            ex = sinks[0]
            assert isinstance(ex, ExplainSink)
            rows = ex.rows.get(mine[0].track.track_id, [])
            avg = clf.average_frames if clf is not None else 0
            sys.stdout.write(explain_text(rows, mine[0], class_scores(mine[0], clf), avg))
            title = f"result {target.get('result_id')}, track {target['track_id']}"
            explain_png(rows, Path(args.explain), title)
            sys.stdout.write(f"footprints and heights -> {args.explain}\n")
    else:
        sys.stdout.write(f"replayed {replayed_s:.2f} s of the run's {run_s:.2f} s\n")
    if args.results:
        write_text(args.results, "".join(_json.dumps(r, allow_nan=False) + "\n" for r in records))
        sys.stdout.write(f"{len(records)} results -> {args.results}\n")
    if not args.compare:
        return 0
    if target is not None:
        if records == [target]:
            sys.stdout.write(f"identical: result {target.get('result_id')}, as recorded\n")
            return 0
        from tofcell.app.runlog import Segment

        if not records:
            sys.stdout.write(
                f"different: result {target.get('result_id')} not reproduced (no replayed "
                "result of its track)\n"
            )
            return 1
        _, text = compare_run([target], records, [Segment(start or 0, stop or 0, False)], 0)
        sys.stdout.write(text)
        return 1
    same, text = compare_run(run.results(), records, cam.segments, tree.tracker.max_missed)
    sys.stdout.write(text)
    return 0 if same else 1


def _replay_recording(args: argparse.Namespace, rec: Path) -> int:
    """One recording that is not a run's file (a camera's, the simulator's, a log
    written before issue 22): as before."""
    import tempfile

    from tofcell.app.offline import (
        compare_results,
        recorded_belt_speed_overrides,
        recorded_calibration,
        recorded_first_result_id,
        replay,
    )
    from tofcell.calib.calibration import load_calibration

    if args.calibration:
        cal = load_calibration(args.calibration)
    else:
        cal = recorded_calibration(rec)
        log.info("calibration: the one recorded in %s", rec)
    clf = _replay_classifier(args, rec)
    tree = args.tree
    with tempfile.TemporaryDirectory(prefix="tofcell-replay-") as tmp:
        # --compare alone: the results go to a temporary file, compared, then removed
        out_path = Path(args.results) if args.results else Path(tmp) / "results.jsonl"
        s = replay(
            rec,
            cal,
            out_path,
            classifier=clf,
            config=tree.runner,
            pipeline_config=tree.pipeline,
            tracker_config=tree.tracker,
            # numbered as the log numbered them, the belt speed as the PLC set it (a
            # missing file: the replay names it)
            first_result_id=recorded_first_result_id(rec) if rec.is_file() else 1,
            belt_speed_overrides_m_s=recorded_belt_speed_overrides(rec) if rec.is_file() else None,
        )
        sys.stdout.write(f"{s.summary()}{f' -> {out_path}' if args.results else ''}\n")
        if s.reasons:
            sys.stdout.write(f"lost or unusable frames by reason: {s.reasons_line()}\n")
        if args.compare:
            same, text = compare_results(rec, out_path)
            sys.stdout.write(text)
            return 0 if same else 1
    return 0


def _replay_classifier(args: argparse.Namespace, rec: Path) -> TrackClassifier | None:
    """The classifier of a replay: --model's ("none": none), else the model the log
    carries, else the configuration's (--config), else none; averaging over
    --average-frames, else what the log recorded, else the configuration's."""
    from tofcell.app.classify import TrackClassifier
    from tofcell.app.offline import recorded_average_frames, recorded_model
    from tofcell.models.classifier import views_text

    recorded = rec.is_file()  # a missing file: the replay names it
    average = args.average_frames
    if average is None and recorded:
        average = recorded_average_frames(rec)
    if average is None:
        average = args.tree.classify.average_frames
    if args.model is not None:
        return _classifier(args.model, average)
    model = recorded_model(rec) if recorded else None
    if model is not None:
        log.info("model: the one recorded in %s (features of %s)", rec, views_text(average))
        return TrackClassifier(model, average)
    if args.config:
        return _classifier(args.tree.classify.model, average)  # as that run did
    if args.average_frames is not None:
        raise ConfigError(
            f"--average-frames {args.average_frames}: no model whose classes it would "
            f"average ({rec} carries none: give --model)"
        )
    return None


def _feature_params(args: argparse.Namespace) -> FeatureParams:
    """The features of ``--features`` and ``--with-dimensions`` (train, teach)."""
    from tofcell.models.features import FeatureParams

    sets = tuple(s.strip() for s in args.features.split(","))
    return FeatureParams(with_dimensions=args.with_dimensions, sets=sets)


def cmd_train(args: argparse.Namespace) -> int:
    from tofcell.app.coverage import coverage_of
    from tofcell.app.teach import (
        describe_recording,
        file_sha256,
        judge_recordings,
        parse_class_args,
        refuse_garbage,
        require_examples,
        require_two_classes,
        tracks_of_recording,
        train_from_tracks,
    )
    from tofcell.app.teach_live import SESSION_NPZ, load_session
    from tofcell.calib.calibration import load_calibration
    from tofcell.models.errors import ModelError
    from tofcell.models.store import save_model

    recs = parse_class_args(args.cls) if args.cls or not args.session else []
    cal = load_calibration(args.calibration)
    params = _feature_params(args)
    # the sessions first: one recorded with another calibration or feature version is
    # refused before the replays, which take long
    cal_bytes = Path(args.calibration).read_bytes()
    sessions = [load_session(Path(d), params, cal_bytes, args.calibration) for d in args.session]
    classes = sorted({r.class_name for r in recs} | {s.rec.class_name for s in sessions})
    require_two_classes(classes)
    tree = args.tree
    found = [tracks_of_recording(rec, cal, params, tree.tracker, tree.pipeline) for rec in recs]
    found += sessions
    why = judge_recordings(found, tree.teach)
    for rt in found:
        sys.stdout.write("\n".join(describe_recording(rt, why[str(rt.rec.path)])) + "\n")
    all_tracks = [t for rt in found for t in rt.tracks]
    tracks = [
        t for rt in found for t, w in zip(rt.tracks, why[str(rt.rec.path)], strict=True) if not w
    ]
    # a class without any usable object first (the plainer reason), then the fragments
    require_examples(all_tracks, classes)
    refuse_garbage(found, why, tree.teach)
    sources = [
        {"class": rec.class_name, "file": rec.path.name, "sha256": file_sha256(rec.path)}
        for rec in recs
    ] + [
        {
            "class": s.rec.class_name,
            "session": s.rec.path.name,
            "sha256": file_sha256(s.rec.path / SESSION_NPZ),
        }
        for s in sessions
    ]
    cover = coverage_of(tracks, found, tree.teach)
    for c in cover.values():
        sys.stdout.write("\n".join(c.lines()) + "\n")
        for w in c.warnings:
            log.warning("%s", w)
    clf = train_from_tracks(
        tracks,
        classes,
        seed=args.seed,
        frame_step=args.frame_step,
        dimension_check=not args.no_dimension_check,
        average_frames=tree.classify.average_frames,
    )
    digest = hashlib.sha256(
        json.dumps(sorted(sources, key=lambda s: (s["class"], s["sha256"]))).encode()
    ).hexdigest()
    cv = float(clf.info["cv_success"])
    floor = tree.teach.min_cv_success
    if not cv >= floor:
        raise ModelError(
            f"the model's cross-validation success is {cv:.1%}, below teach.min_cv_success "
            f"{floor:.0%}: not written to {args.out} (classes the features cannot tell "
            "apart, or too few objects; see the lines above)"
        )
    out = save_model(
        Path(args.out),
        clf,
        params,
        {
            "digest": digest,
            "recordings": sources,
            "calibration": Path(args.calibration).name,
            "tracks": len(tracks),
            "fragments_not_taught": len(all_tracks) - len(tracks),
            "coverage": {n: c.to_dict() for n, c in cover.items()},
            "coverage_warnings": [w for c in cover.values() for w in c.warnings],
        },
    )
    info = clf.info
    sys.stdout.write(
        f"model written to {out}: classes "
        + ", ".join(f"{clf.class_id(n)} {n}" for n in clf.class_names)
        + f"; C={info['C']:g} gamma={info['gamma']:g}, cross-validation success "
        f"{float(info['cv_success']):.1%} ({info['cv_folds']} folds), "
        f"{info['n_samples']} samples\n"
    )
    return 0


def cmd_teach(args: argparse.Namespace) -> int:
    from tofcell.app.cell import RunConfig, run
    from tofcell.app.service import limit_threads
    from tofcell.app.sinks.mcaplog import LogSection
    from tofcell.app.sinks.modbus.config import ModbusSection
    from tofcell.app.teach_live import TeachSession, TeachSink
    from tofcell.calib.calibration import load_calibration

    limit_threads(1)
    cal = load_calibration(args.calibration) if args.calibration else None
    tree = args.tree
    out = Path(args.out)
    cell = dataclasses.replace(
        tree,
        camera=dataclasses.replace(tree.camera, uri=args.camera),
        # teaching is not production: no PLC, no live view, no status page
        modbus=ModbusSection(mode="off"),
        live=dataclasses.replace(tree.live, enabled=False),
        status_page=dataclasses.replace(tree.status_page, enabled=False),
        log=dataclasses.replace(tree.log, enabled=True, dir=str(out / "log"))
        if args.log
        else LogSection(enabled=False),
    )
    session = TeachSession(
        args.class_name,
        args.camera,
        args.count,
        out,
        _feature_params(args),
        tree.teach,
        tree.tracker,
        _print_now,
        Path(args.calibration).read_bytes() if args.calibration else None,
    )
    run(
        RunConfig(
            cell=cell,
            calibration=cal,
            duration_s=args.duration,
            features=session.params,
            on_runner=session.on_runner,
        ),
        [TeachSink(session)],
    )
    if session.accepted:
        session.save()  # the final counts (the folder holds every accepted example)
    sys.stdout.write(session.summary() + "\n")
    if not session.accepted:
        sys.stderr.write(
            f"tofcell: error: no example of {args.class_name!r} accepted from {args.camera}: "
            f"no session written to {out}\n"
        )
        return 1
    return 0


def _print_now(text: str) -> None:
    """Write to stdout at once (a pipe is block-buffered: the operator sees each
    example as it is judged)."""
    sys.stdout.write(text)
    sys.stdout.flush()


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tofcell.app.coverage import TRACK_CONFUSION_PNG, confusion_of_tracks
    from tofcell.app.plots import confusion_png, feature_png, track_confusion_png, write_png
    from tofcell.app.teach import (
        evaluate_tracks,
        judge_recordings,
        parse_class_args,
        recording_scores,
        table2,
        tracks_of_recording,
    )
    from tofcell.app.teach_live import load_session
    from tofcell.calib.calibration import load_calibration
    from tofcell.models.classifier import views_text
    from tofcell.models.store import load_model

    recs = parse_class_args(args.cls) if args.cls or not args.session else []
    cal = load_calibration(args.calibration)
    model = load_model(args.model)
    cal_bytes = Path(args.calibration).read_bytes()
    sessions = [
        load_session(Path(d), model.features, cal_bytes, args.calibration) for d in args.session
    ]
    names = [r.class_name for r in recs] + [s.rec.class_name for s in sessions]
    novel = sorted({n for n in names if n not in model.class_ids})
    tree = args.tree
    found = [
        tracks_of_recording(rec, cal, model.features, tree.tracker, tree.pipeline) for rec in recs
    ]
    found += sessions
    tracks = [t for rt in found for t in rt.tracks]
    ev = evaluate_tracks(model, tracks, novel=novel)
    sys.stdout.write(table2(model, ev, novel=novel) + "\n")
    if novel:
        sys.stdout.write(f"classes the model never learnt (unknown is right): {', '.join(novel)}\n")
    sys.stdout.write(
        "\ntracks per recording; fragments by the teaching rule ([teach]); phantoms and "
        "missed objects against the simulator's ground truth where it is attached:\n"
        + recording_scores(found, judge_recordings(found, tree.teach))
        + "\n"
    )
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cols = ["unknown", "box", *model.classifier.class_names]
    write_png(out_dir / "confusion.png", confusion_png(ev.confusion, cols))
    first = model.features.sets[0]  # its first set's features, as they come
    if first == "laplacian":
        title, start = "eigenvalue index (beta_2 ...): mean +- std per class", 2
    else:
        title, start = "profile feature index (models/profile.py): mean +- std per class", 1
    n = model.features.set_size(first)
    write_png(out_dir / FEATURES_PNG, feature_png(ev.features, n, title, start))
    window = tree.classify.average_frames
    conf = confusion_of_tracks(model, tracks, window)
    sys.stdout.write(
        f"\nper track (features of {views_text(window)}, as the cell decides; "
        "classify.average_frames):\n" + conf.markdown() + "\n"
    )
    write_png(out_dir / TRACK_CONFUSION_PNG, track_confusion_png(conf))
    sys.stdout.write(
        f"wrote {out_dir / 'confusion.png'}, {out_dir / TRACK_CONFUSION_PNG} and "
        f"{out_dir / FEATURES_PNG}\n"
    )
    return 0


def check_config_file(path: str) -> CellConfig:
    """Every section of a configuration file as ``tofcell run`` would take it: the
    keys, types and ranges of each table (:func:`load_config`), then what they name:
    the camera URI (its backend's parameters, a simulator scenario file), the
    calibration file (read and checked) and the model (loaded). The first problem
    raises, naming the file and the dotted key."""
    from tofcell.app.config import load_config
    from tofcell.calib.calibration import load_calibration
    from tofcell.calib.errors import CalibrationError
    from tofcell.hw.camera import open_camera
    from tofcell.models.errors import ModelError
    from tofcell.models.store import load_model, model_dir_of

    tree = load_config(path)
    checks: list[tuple[str, Callable[[], object]]] = [
        ("camera.uri", lambda: open_camera(tree.camera.uri))
    ]
    if tree.calibration.file:
        checks.append(("calibration.file", lambda: load_calibration(tree.calibration.file)))
    if tree.classify.model != "none":
        checks.append(("classify.model", lambda: load_model(model_dir_of(tree.classify.model))))
    for key, check in checks:
        try:
            check()
        except (ConfigError, CalibrationError, ModelError) as e:
            raise ConfigError(f"{path}: {key}: {e}") from e
    return tree


def cmd_config(args: argparse.Namespace) -> int:
    from tofcell.app.config import reference_markdown, reference_toml

    if args.check_file:
        check_config_file(args.check_file)
        sys.stdout.write(f"{args.check_file}: valid\n")
        return 0
    sys.stdout.write(reference_markdown() if args.format == "md" else reference_toml())
    return 0


def cmd_install_service(args: argparse.Namespace) -> int:
    from tofcell.app.service import install, uninstall

    root = Path(args.root)
    if args.uninstall:
        rep = uninstall(root, purge=args.purge)
    else:
        venv = Path(args.venv) if args.venv else None
        config = Path(args.config) if args.config else None
        rep = install(root, venv, config, tuple(args.allow_ip))
    for what, paths in (("wrote", rep.written), ("kept", rep.kept), ("removed", rep.removed)):
        for rel in paths:
            sys.stdout.write(f"{what} {root / rel}\n")
    for cmd in rep.commands:
        sys.stdout.write(f"ran {' '.join(cmd)}\n")
    if not args.uninstall:
        sys.stdout.write(
            "next: commission the cell (docs/service.md), then systemctl enable --now tofcell\n"
        )
    return 0


def _check_install_service(args: argparse.Namespace) -> None:
    check_not_empty("--root", args.root)
    if args.purge and not args.uninstall:
        raise ConfigError("--purge: only with --uninstall")
    if args.uninstall and (args.config or args.allow_ip or args.venv):
        raise ConfigError("--uninstall takes no --config, --allow-ip or --venv")
    if not Path(args.root).is_dir():
        raise ConfigError(f"--root {args.root}: not a folder")
    if args.config:
        check_not_empty("--config", args.config)


def cmd_inspect(args: argparse.Namespace) -> int:
    from tofcell.app.inspect import runs_csv, runs_text, summarize
    from tofcell.app.runlog import expand, find_runs

    paths = expand(args.log)
    if len(paths) > 1 or Path(args.log[0]).is_dir():
        runs = find_runs(paths)
        sys.stdout.write(runs_text(runs))
        if args.csv:
            run = _the_run(args, runs)
            sys.stdout.flush()
            write_text(args.csv, runs_csv(run))
            sys.stdout.write(f"{len(run.results())} results of run {run.run_id} -> {args.csv}\n")
        return 0
    s = summarize(paths[0])
    sys.stdout.write(s.text())
    if args.csv:
        sys.stdout.flush()  # the summary first, should --csv be /dev/stdout
        write_text(args.csv, s.csv())
        sys.stdout.write(f"{len(s.results)} results -> {args.csv}\n")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from tofcell.app.recover import recover

    r = recover(Path(args.file), Path(args.out))
    where = "the file was complete" if r.stopped is None else f"read up to the cut ({r.stopped})"
    sys.stdout.write(
        f"{r.messages} messages, {r.attachments} attachments -> {args.out} ({where})\n"
    )
    return 0


def cmd_registers(args: argparse.Namespace) -> int:
    from tofcell.app.sinks.modbus.docs import registers_markdown
    from tofcell.app.sinks.modbus.registers import to_codes_csv, to_csv

    text = {"csv": to_csv, "codes": to_codes_csv, "md": registers_markdown}[args.format]()
    sys.stdout.write(text)
    return 0


def cmd_plc(args: argparse.Namespace) -> int:
    import asyncio

    from tofcell.app.sinks.modbus.plc import play_plc

    return asyncio.run(play_plc(args))


def cmd_status(args: argparse.Namespace) -> int:
    import asyncio

    from tofcell.app.sinks.modbus.health import show_status

    if not args.verbose:  # no answer is our one line, not also the library's warning
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    try:
        return asyncio.run(show_status(args))
    except KeyboardInterrupt:
        return 0  # the end of --watch


def cmd_intrinsics(args: argparse.Namespace) -> int:
    from tofcell.app.sources import parse_range, to_uri
    from tofcell.calib.intrinsics import fit_intrinsics, profile_text
    from tofcell.hw.camera import open_camera
    from tofcell.hw.errors import EndOfStream

    start, stop = parse_range(args.frames)
    amps = []
    with open_camera(to_uri(args.input)) as cam:  # up to STOP frames, or the stream's end
        for i in range(stop):
            try:
                f = cam.grab(5.0)
            except EndOfStream:
                break
            if i >= start and (i - start) % args.step == 0 and f.amplitude is not None:
                amps.append(f.amplitude)
    if not amps:
        raise ConfigError(f"--input {args.input}: its frames have no amplitude images")
    fit = fit_intrinsics(amps, args.pattern, args.square_mm / 1000.0)
    k = fit.intrinsics
    write_text(args.out, profile_text(fit, to_uri(args.input)))
    sys.stdout.write(
        f"fx {k.fx:.2f} fy {k.fy:.2f} cx {k.cx:.2f} cy {k.cy:.2f} px, distortion "
        f"{', '.join(f'{x:.5f}' for x in k.distortion)}; RMS {fit.rms_px:.3f} px over "
        f"{fit.views_used} of {fit.views_total} images; wrote {args.out}\n"
    )
    return 0


def _pattern(text: str) -> tuple[int, int]:
    cols, sep, rows = text.partition("x")
    try:
        out = int(cols), int(rows)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: need COLSxROWS, e.g. 9x6") from None
    if not sep or min(out) < 2 or max(out) > 50:
        raise argparse.ArgumentTypeError(f"{text!r}: need COLSxROWS, each 2 to 50")
    return out


def _check_intrinsics(args: argparse.Namespace) -> None:
    check_output_file("--out", args.out)
    check_not_input("--out", args.out, {"--input": uri_input_path(args.input) or args.input})
    check_int_range("--step", args.step, 1, 10**6)
    if not 0 < args.square_mm < 1000:
        raise ConfigError(f"--square-mm {args.square_mm:g}: need 0 < mm < 1000")


def cmd_devices(args: argparse.Namespace) -> int:
    from tofcell.hw.uvc.listing import device_lines
    from tofcell.hw.v4l2.ioctl import LinuxIo
    from tofcell.hw.v4l2.listing import node_lines, video_nodes

    lines = device_lines(all_functions=args.all)
    nodes = video_nodes()
    if nodes:  # the kernel's cameras too (v4l2://)
        lines += node_lines(LinuxIo(), nodes, all_nodes=args.all)
    for line in lines:
        sys.stdout.write(line + "\n")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    from tofcell.hw.sim.scenario import list_scenarios, load_scenario

    for name in list_scenarios():
        s = load_scenario(name)
        sys.stdout.write(f"{name:<12} {s.duration_s:5.0f} s  {s.description}\n")
    return 0


# -- checks before work: one per command, run by main() --------------------------------


def _load_tree(args: argparse.Namespace) -> CellConfig:
    """The configuration of ``--config`` (the defaults without it), kept as ``args.tree``."""
    from tofcell.app.config import CellConfig, load_config

    args.tree = load_config(args.config) if args.config else CellConfig()
    return args.tree


def _check_model_args(args: argparse.Namespace, average_default: int) -> None:
    if args.model is not None:
        check_not_empty("--model", args.model)
    if args.average_frames is None:
        args.average_frames = average_default
    elif args.model is None or args.model == "none":
        raise ConfigError(
            f"--average-frames {args.average_frames}: no model whose classes it would "
            "average (give --model)"
        )
    check_int_range("--average-frames", args.average_frames, 0)


def _origin(args: argparse.Namespace, option_value: str | None, env: str, key: str) -> str:
    """Where a setting of run came from, as the prefix of an error's line: "" for an
    option (its message names it), the environment variable, or the configuration
    file and the dotted key (or the default's key)."""
    if option_value is not None:
        return ""
    if env_default(env, None) is not None:
        return f"{env}: "
    return f"{args.config or 'the default'}: {key}: "


def _check_run(args: argparse.Namespace) -> None:
    """Each of run's settings from its option, else its environment variable, else the
    configuration file (--config), else the configuration's default."""
    if args.config is None:
        args.config = env_default(ENV_CONFIG, None)
    with invalid_setup():
        tree = _load_tree(args)
    from tofcell.hw.camera import open_camera

    given = {"camera": args.camera, "calibration": args.calibration, "model": args.model}
    if args.camera is None:
        args.camera = env_default(ENV_CAMERA, tree.camera.uri)
    check_not_empty("--camera", args.camera)
    with invalid_setup(_origin(args, given["camera"], ENV_CAMERA, "camera.uri")):
        open_camera(args.camera)  # the URI and its scenario file (nothing opened yet)
    if args.calibration is not None:
        check_not_empty("--calibration", args.calibration)
        if args.calibration_frames is not None:
            raise ConfigError(
                f"--calibration {args.calibration} and --calibration-frames "
                f"{args.calibration_frames} exclude each other: load a calibration or "
                "calibrate from the first frames"
            )
    elif args.calibration_frames is None:
        args.calibration = env_default(ENV_CALIBRATION, tree.calibration.file or None)
    elif env_default(ENV_CALIBRATION, None) is not None:
        log.info("--calibration-frames given: calibrating, %s not used", ENV_CALIBRATION)
    if args.calibration_frames is None:
        args.calibration_frames = tree.calibration.frames
    check_int_range("--calibration-frames", args.calibration_frames, 1)
    check_min_float("--duration", args.duration, 0.0)
    # where the calibration and the model come from, for the messages of exit 78
    args.calibration_from = _origin(args, given["calibration"], ENV_CALIBRATION, "calibration.file")
    if args.calibration:
        with invalid_setup(args.calibration_from):
            check_text_file("--calibration", args.calibration)
    if args.results is not None:
        check_output_file("--results", args.results)
        check_not_input(
            "--results",
            args.results,
            {
                "--camera": uri_input_path(args.camera),
                "--calibration": args.calibration,
                "--config": args.config,
            },
        )
    if args.model is None:
        args.model = env_default(ENV_MODEL, tree.classify.model)
    args.model_from = _origin(args, given["model"], ENV_MODEL, "classify.model")
    _check_model_args(args, tree.classify.average_frames)
    if args.results is not None and args.model != "none":
        check_not_input("--results", args.results, _model_files(args.model))
    modbus = tree.modbus
    if args.modbus_port is not None:
        check_int_range("--modbus-port", args.modbus_port, 0, 65535)
        modbus = dataclasses.replace(modbus, port=args.modbus_port)
    if args.modbus_bind is not None:
        check_not_empty("--modbus-bind", args.modbus_bind)
        modbus = dataclasses.replace(modbus, bind=args.modbus_bind)
    if args.no_modbus:
        modbus = dataclasses.replace(modbus, mode="off")
    args.modbus = modbus
    logging_ = tree.log
    if args.log_dir is not None:
        check_not_empty("--log-dir", args.log_dir)
        logging_ = dataclasses.replace(logging_, dir=args.log_dir, enabled=True)
    if args.no_log:
        logging_ = dataclasses.replace(logging_, enabled=False)
    args.log = logging_
    live = tree.live
    if args.live or args.live_port is not None:
        live = dataclasses.replace(live, enabled=True)
    if args.live_port is not None:
        check_int_range("--live-port", args.live_port, 0, 65535)
        live = dataclasses.replace(live, port=args.live_port)
    args.live_section = live
    page = tree.status_page
    if args.status_page or args.status_port is not None:
        page = dataclasses.replace(page, enabled=True)
    if args.status_port is not None:
        check_int_range("--status-port", args.status_port, 0, 65535)
        page = dataclasses.replace(page, port=args.status_port)
    args.status_page_section = page


def _check_recover(args: argparse.Namespace) -> None:
    check_output_file("--out", args.out)
    check_not_input("--out", args.out, {"file": args.file})


def _check_inspect(args: argparse.Namespace) -> None:
    if args.csv is not None:
        check_output_file("--csv", args.csv)
        check_not_input("--csv", args.csv, {f"log {a}": a for a in args.log})


def _check_cell_address(args: argparse.Namespace) -> None:
    """``--host``, ``--port``, ``--unit``, ``--word-order`` of a command that reads a
    running cell: a flag that was not given takes the ``modbus`` section of the cell's
    configuration (``--config``, else ``$TOFCELL_CONFIG``, else the defaults)."""
    if args.config is None:
        args.config = env_default(ENV_CONFIG, None)
    if args.config is not None:
        check_not_empty("--config", args.config)
    mb = _load_tree(args).modbus
    if args.port is None:
        if mb.port == 0:
            raise ConfigError(
                f"--port: not given, and {args.config or 'the default configuration'} has "
                "modbus.port 0 (any free port: the cell logs the one it took); give --port"
            )
        args.port = mb.port
    if args.unit is None:
        args.unit = mb.unit_id or 1
    if args.word_order is None:
        args.word_order = mb.word_order
    check_not_empty("--host", args.host)
    check_int_range("--port", args.port, 1, 65535)
    check_int_range("--unit", args.unit, 0, 255)


def _check_plc(args: argparse.Namespace) -> None:
    _check_cell_address(args)
    check_min_float("--poll", args.poll, 0.0, inclusive=False)
    check_min_float("--duration", args.duration, 0.0)
    check_int_range("--count", args.count, 0)
    check_min_float("--status-every", args.status_every, 0.0)


def _check_status(args: argparse.Namespace) -> None:
    _check_cell_address(args)
    check_min_float("--watch", args.watch, 0.0)


def _check_sim(args: argparse.Namespace) -> None:
    from tofcell.hw.sim.cell import MAX_SEED

    check_output_file("--out", args.out)
    check_not_input("--out", args.out, {"--scenario": args.scenario})
    check_int_range("--seed", args.seed, 0, MAX_SEED)
    if args.kinds is not None and not [k for k in args.kinds.split(",") if k.strip()]:
        raise ConfigError(f"--kinds {args.kinds!r}: names no shape (comma-separated names)")
    if args.duration is not None:
        check_min_float("--duration", args.duration, 0.0, inclusive=False)
    if args.count is not None:
        check_int_range("--count", args.count, 0)


def _check_calibrate(args: argparse.Namespace) -> None:
    from tofcell.calib.calibration import MAX_SURFACE_DEGREE

    tree = _load_tree(args)
    fit = tree.calibration.fit
    if args.frames is None:
        args.frames = f"0:{tree.calibration.frames}"
    if args.downstream is None:
        args.downstream = fit.downstream
    if args.surface_degree is None:
        args.surface_degree = fit.surface_degree
    check_int_range("--surface-degree", args.surface_degree, 0, MAX_SURFACE_DEGREE)
    inputs = {"--input": uri_input_path(args.input) or args.input, "--config": args.config}
    check_output_file("--out", args.out)
    check_not_input("--out", args.out, inputs)
    if args.report is not None:
        check_output_file("--report", args.report)
        check_image_name("--report", args.report)
        check_not_input("--report", args.report, {**inputs, "--out": args.out})


def _check_replay(args: argparse.Namespace) -> None:
    if args.results is None and not args.compare and not args.explain:
        raise ConfigError("replay: give --results FILE, --compare, or both")
    if args.result_id is not None and args.at is not None:
        raise ConfigError("--result-id and --at: give one")
    jump = args.result_id is not None or args.at is not None
    if not jump and (args.lead_s is not None or args.explain):
        raise ConfigError("--lead-s and --explain: only with --result-id or --at")
    if args.result_id is not None:
        check_int_range("--result-id", args.result_id, 1)
    if args.lead_s is not None:
        check_min_float("--lead-s", args.lead_s, 0.0)
    if args.explain:
        check_output_file("--explain", args.explain)
        check_image_name("--explain", args.explain)
        check_not_input("--explain", args.explain, {f"recording {a}": a for a in args.recording})
    if args.results is not None:
        check_output_file("--results", args.results)
        if args.compare and _written_in_place(args.results):
            raise ConfigError(
                f"--results {args.results} with --compare: compare reads the results "
                "back, which a device, FIFO or stdout cannot give; name a file, or leave "
                "--results out"
            )
        check_not_input(
            "--results",
            args.results,
            {
                **{f"recording {a}": a for a in args.recording},
                "--calibration": args.calibration,
                "--config": args.config,
            },
        )
    if args.calibration:
        check_text_file("--calibration", args.calibration)
    _load_tree(args)
    # no --model: the log's (cmd_replay); no --average-frames: the log's, else the
    # configuration's
    if args.model is not None:
        check_not_empty("--model", args.model)
    if args.average_frames is not None:
        if args.model == "none":
            raise ConfigError(
                f"--average-frames {args.average_frames}: no model whose classes it would "
                "average (--model none)"
            )
        check_int_range("--average-frames", args.average_frames, 0)
    if args.results is not None and args.model not in (None, "none"):
        check_not_input("--results", args.results, _model_files(args.model))


def _written_in_place(path: str) -> bool:
    """Is ``path`` a device, a FIFO or a descriptor (written in place, not a file)?"""
    from tofcell.hw.files import classify_output

    return classify_output(path)[1]


def _model_files(model: str) -> dict[str, tuple[str, str]]:
    """The files of a model directory (``--model`` ``default`` or a path), as inputs."""
    from tofcell.models.errors import ModelError
    from tofcell.models.store import ARRAYS, META, model_dir_of

    try:
        d = model_dir_of(model)
    except ModelError:
        return {}  # loading it names the problem
    return {"--model": (str(d / META), str(d / ARRAYS))}


def _class_inputs(args: argparse.Namespace) -> dict[str, InputPaths]:
    """The inputs of train and evaluate: the recordings of --class, the sessions' files,
    the calibration and the configuration (keyed by the option as given)."""
    inputs: dict[str, InputPaths] = {"--calibration": args.calibration, "--config": args.config}
    for item in args.cls:
        inputs[f"--class {item}"] = item.partition("=")[2] or None
    for d in getattr(args, "session", []):
        inputs[f"--session {d}"] = (str(Path(d) / "session.json"), str(Path(d) / "tracks.npz"))
    return inputs


def _check_features(args: argparse.Namespace) -> None:
    """``--features``: known set names, each once (train, teach; FeatureParams checks)."""
    from tofcell.models.feature_names import FEATURE_SETS

    try:
        _feature_params(args)
    except ValueError:
        raise ConfigError(
            f"--features {args.features!r}: need one or more of {', '.join(FEATURE_SETS)}, "
            "comma-separated, each once"
        ) from None


def _check_train(args: argparse.Namespace) -> None:
    from tofcell.models.errors import ModelError
    from tofcell.models.store import ARRAYS, META, default_model_dir

    _check_features(args)
    check_output_dir("--out", args.out)
    out = Path(args.out)
    try:
        shipped = default_model_dir()
    except ModelError:
        shipped = None  # not installed: nothing to protect
    if not args.overwrite:
        if shipped is not None and out.exists() and os.path.samefile(out, shipped):
            raise ConfigError(
                f"--out {args.out}: is the folder of the model shipped in the package "
                f"({shipped}): write the new model elsewhere, or give --overwrite"
            )
        there = [n for n in (META, ARRAYS) if (out / n).exists() or (out / n).is_symlink()]
        if there:
            raise ConfigError(
                f"--out {args.out}: holds a model ({', '.join(there)}): give --overwrite "
                "to replace it, or another folder"
            )
    for name in (META, ARRAYS):
        if out.is_dir():
            check_output_file("--out", str(out / name))
        check_not_input("--out", str(out / name), _class_inputs(args))
    check_int_range("--seed", args.seed, 0)
    check_int_range("--frame-step", args.frame_step, 1)
    check_text_file("--calibration", args.calibration)
    _check_sessions(args)
    _load_tree(args)


def _check_sessions(args: argparse.Namespace) -> None:
    for d in args.session:
        check_not_empty("--session", d)
        if not (Path(d) / "session.json").is_file():
            raise ConfigError(f"--session {d}: not a teaching session folder (no session.json)")
    if not args.cls and not args.session:
        raise ConfigError("no --class NAME=RECORDING.mcap or --session DIR given")


def _check_teach(args: argparse.Namespace) -> None:
    from tofcell.app.teach import check_class_name
    from tofcell.hw.camera import open_camera

    check_class_name("--class", args.class_name)
    _check_features(args)
    check_not_empty("--camera", args.camera)
    check_int_range("--count", args.count, 1)
    check_min_float("--duration", args.duration, 0.0)
    check_output_dir("--out", args.out)
    if (Path(args.out) / "session.json").exists():
        raise ConfigError(
            f"--out {args.out}: holds a teaching session already: give another folder"
        )
    inputs = {
        "--camera": uri_input_path(args.camera),
        "--calibration": args.calibration,
        "--config": args.config,
    }
    for name in ("session.json", "tracks.npz", "calibration.json"):
        check_not_input("--out", str(Path(args.out) / name), inputs)
    if args.calibration is not None:
        check_text_file("--calibration", args.calibration)
    _load_tree(args)
    open_camera(args.camera)  # the URI and its scenario file (nothing opened yet)


def _check_evaluate(args: argparse.Namespace) -> None:
    check_output_dir("--out-dir", args.out_dir)
    inputs = {**_class_inputs(args), **_model_files(args.model)}
    for name in ("confusion.png", "confusion_tracks.png", FEATURES_PNG):
        check_not_input("--out-dir", str(Path(args.out_dir) / name), inputs)
    check_text_file("--calibration", args.calibration)
    _check_sessions(args)
    _load_tree(args)


# -- the parser ------------------------------------------------------------------------


def _model_args(p: argparse.ArgumentParser, model_help: str, average_default: str) -> None:
    p.add_argument(
        "--model",
        help="tool classifier model directory, 'default' for the model shipped in the "
        "package" + model_help,
    )
    p.add_argument(
        "--average-frames",
        type=int,
        help="frames whose features are averaged for a track's class: 0 every frame in "
        "which the track was whole, else its last N (the paper: 3, 5, 8) "
        f"(default {average_default}; only with a model)",
    )


def _class_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--class",
        dest="cls",
        action="append",
        default=[],
        metavar="NAME=REC.mcap",
        help="a recording whose objects are all of class NAME (repeat for more)",
    )
    p.add_argument("--calibration", required=True, help="calibration JSON of the cell")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration: its teach section (which tracks are fragments), and the "
        "pipeline and tracker sections the replays use (default: the defaults)",
    )


def _cell_address_args(p: argparse.ArgumentParser, mb: ModbusSection) -> None:
    """Where a command that reads a running cell over Modbus finds it (plc, status):
    the defaults of ``--port``, ``--unit`` and ``--word-order`` are the ``modbus``
    section of ``--config`` (resolved in :func:`_check_cell_address`)."""
    p.add_argument(
        "--config",
        metavar="FILE",
        help="the cell's TOML configuration, whose modbus section gives the defaults of "
        f"--port, --unit and --word-order (default ${ENV_CONFIG}, as tofcell run; on an "
        "installed cell /etc/tofcell/tofcell.toml; without either, the defaults below)",
    )
    p.add_argument("--host", default="127.0.0.1", help="the cell's address (default 127.0.0.1)")
    p.add_argument(
        "--port", type=int, help=f"Modbus TCP port (default the cell's modbus.port, {mb.port})"
    )
    p.add_argument(
        "--unit",
        type=int,
        help=f"unit id to send (default the cell's modbus.unit_id, or 1 when it is 0: "
        f"{mb.unit_id or 1}; a cell with modbus.unit_id 0 answers any, one with it set "
        "answers that one only and discards the others unanswered)",
    )
    p.add_argument(
        "--word-order",
        choices=("ABCD", "CDAB"),
        help="order of 32-bit values' registers (default the cell's modbus.word_order, "
        f"{mb.word_order})",
    )


def build_parser() -> argparse.ArgumentParser:
    from tofcell.app.config import CellConfig
    from tofcell.calib.calibration import MAX_SURFACE_DEGREE
    from tofcell.models.feature_names import DEFAULT_SETS

    defaults = CellConfig()  # the defaults quoted in the help, defined once in the tree
    p = _Parser(
        prog="tofcell",
        description="Conveyor cell with a ToF camera: calibrate the belt, measure and "
        "classify the objects on it, record and replay.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    # -v after the command too: SUPPRESS leaves the main parser's value alone unless given
    verbose = _Parser(add_help=False)
    verbose.add_argument(
        "-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging"
    )
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser(
        "run",
        parents=[verbose],
        help="the main job: calibrate (or load a calibration) and stream",
        description="Open the camera, calibrate from the first frames of an empty "
        "belt (or load --calibration), then stream frames with a status line "
        "every second. A live camera absent at start is retried; objects on the belt "
        "at the calibration: it waits for an empty belt and tries again. Stops on "
        "SIGTERM/SIGINT, at --duration or at the end of a finite source (the simulated "
        "cell's random stream has none: sim://...&frames=N to end it). The environment "
        f"variables {ENV_CAMERA}, {ENV_CALIBRATION} "
        f"and {ENV_MODEL} give the defaults of --camera, --calibration and --model (the "
        "systemd unit sets them in its environment file); unset or empty, the built-in "
        "default applies. An option given on the command line wins. Exit status 78 "
        "(EX_CONFIG: systemd's unit does not restart on it) when the configuration, camera "
        "URI, calibration file or model is invalid, 2 for other problems; under systemd "
        "(NOTIFY_SOCKET) it sends READY=1, STATUS= and WATCHDOG=1 (docs/service.md).",
    )
    r.add_argument(
        "--camera",
        help="camera URI: sim://SCENARIO?seed=N, replay://PATH.mcap (default "
        f"${ENV_CAMERA}, else the configuration's camera.uri, {defaults.camera.uri})",
    )
    r.add_argument(
        "--calibration",
        help=f"calibration JSON to use instead of calibrating (default ${ENV_CALIBRATION}, "
        "else the configuration's calibration.file, else calibrate); excludes "
        "--calibration-frames",
    )
    r.add_argument(
        "--calibration-frames",
        type=int,
        help="frames of empty belt to calibrate from, at least 1 (default the "
        f"configuration's calibration.frames, {defaults.calibration.frames}); excludes "
        f"--calibration, and a calibration in ${ENV_CALIBRATION} is then not used",
    )
    r.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="seconds to run, >= 0; 0 = until stopped (default 0)",
    )
    r.add_argument(
        "--results", help="JSON-lines file to write, one line per object (as replay writes)"
    )
    r.add_argument(
        "--config",
        metavar="FILE",
        help=f"the cell's TOML configuration (see 'tofcell config'; default ${ENV_CONFIG}, "
        "else none: the defaults); the options above and their environment variables "
        "override its values",
    )
    _model_args(
        r,
        f" (default ${ENV_MODEL}, else the configuration's classify.model, "
        f"{defaults.classify.model!r}; 'none' for no classes)",
        str(defaults.classify.average_frames),
    )
    mb = defaults.modbus
    r.add_argument(
        "--modbus-port",
        type=int,
        metavar="N",
        help=f"Modbus TCP port of the PLC interface, 0 for any free one (default the "
        f"configuration's modbus.port, {mb.port})",
    )
    r.add_argument(
        "--modbus-bind",
        metavar="ADDR",
        help="address the Modbus server listens on: the interface to the PLC network in a "
        f"cell (default the configuration's modbus.bind, {mb.bind}: loopback, for the demo)",
    )
    r.add_argument(
        "--no-modbus", action="store_true", help='no PLC interface (as modbus.mode = "off")'
    )
    r.add_argument(
        "--log-dir",
        metavar="DIR",
        help="folder of the MCAP log, created (default the configuration's log.dir, "
        f"{defaults.log.dir!r}, relative to the working directory)",
    )
    r.add_argument("--no-log", action="store_true", help="no MCAP log (as log.enabled = false)")
    r.add_argument(
        "--live",
        action="store_true",
        help="serve the live view for Foxglove (WebSocket, default "
        f"ws://{defaults.live.host}:{defaults.live.port}; as live.enabled = true)",
    )
    r.add_argument(
        "--live-port",
        type=int,
        metavar="N",
        help="port of the live view, 0 for any free one (implies --live; default "
        f"{defaults.live.port})",
    )
    r.add_argument(
        "--status-page",
        action="store_true",
        help="serve the technician's status page (HTTP, default "
        f"http://{defaults.status_page.bind}:{defaults.status_page.port}/; as "
        "status_page.enabled = true)",
    )
    r.add_argument(
        "--status-port",
        type=int,
        metavar="N",
        help="port of the status page, 0 for any free one (implies --status-page; default "
        f"{defaults.status_page.port})",
    )
    r.add_argument(
        "--plain",
        action="store_true",
        help="plain log lines on stderr even when it is a terminal (without it a terminal "
        "shows the terminal view: frame rate, latency, objects in view, last results, log)",
    )
    r.set_defaults(func=cmd_run, check=_check_run)

    s = sub.add_parser(
        "sim",
        parents=[verbose],
        help="write an MCAP recording of a simulated scenario",
        description="Render a scenario and write it as an MCAP recording in "
        "Foxglove conventions, with the ground truth as the attachment "
        "ground_truth.json.",
    )
    s.add_argument(
        "--scenario",
        default="default",
        help=(
            "shipped scenario name, TOML path, or random-N[-320] (a random cell, "
            "docs/simulator.md; see 'tofcell scenarios')"
        ),
    )
    s.add_argument("--seed", type=int, default=0, help="random seed, >= 0 (default 0)")
    s.add_argument(
        "--duration", type=float, help="seconds, > 0, at least one frame (default: the scenario's)"
    )
    s.add_argument(
        "--kinds", help="replace the kinds of the random stream: comma-separated shape names"
    )
    s.add_argument(
        "--count", type=int, help="replace the number of objects of the random stream (>= 0)"
    )
    s.add_argument("--out", required=True, help="output .mcap (its folder must exist)")
    s.add_argument(
        "--depth-encoding",
        choices=("16UC1", "32FC1"),
        default="16UC1",
        help="16UC1 whole millimetres, as ToF cameras deliver (default), or 32FC1 float "
        "metres, every bit of the simulator's sub-mm depth (larger; what the cell's log "
        "keeps of a simulated camera)",
    )
    s.set_defaults(func=cmd_sim, check=_check_sim)

    c = sub.add_parser(
        "calibrate",
        parents=[verbose],
        help="calibrate the belt from frames of the empty belt",
        description="Fit the belt plane, region, frame and surface model; "
        "write the calibration JSON (and a report PNG).",
    )
    c.add_argument("--input", required=True, help="recording .mcap or camera URI")
    fit = defaults.calibration.fit
    c.add_argument(
        "--frames",
        help="frame range START:STOP (default 0:N, N the configuration's calibration.frames, "
        f"{defaults.calibration.frames})",
    )
    c.add_argument("--roi", help='belt region as a pixel polygon "u,v u,v u,v ..."')
    c.add_argument(
        "--downstream",
        choices=("+u", "-u", "+v", "-v"),
        help="image direction in which the belt runs (default the configuration's "
        f"calibration.fit.downstream, {fit.downstream}: +u is to the right)",
    )
    c.add_argument(
        "--surface-degree",
        type=int,
        help=f"degree of the belt surface polynomial, 0 (flat) to {MAX_SURFACE_DEGREE} "
        f"(default the configuration's calibration.fit.surface_degree, {fit.surface_degree})",
    )
    c.add_argument(
        "--config",
        metavar="FILE",
        help="the cell's TOML configuration: its [calibration.fit] section (RANSAC, "
        "refusal limits) and frame count; the options above override it",
    )
    c.add_argument("--out", required=True, help="calibration JSON to write (its folder must exist)")
    c.add_argument("--report", help="calibration report PNG to write (its folder must exist)")
    c.set_defaults(func=cmd_calibrate, check=_check_calibrate)

    rp = sub.add_parser(
        "replay",
        parents=[verbose],
        help="measure the objects of a recording or log, one JSON line each",
        description="Run the per-frame pipeline and the tracker over a "
        "recording and write one JSON line per finalised object. A log written by "
        "tofcell run carries its calibration (used unless --calibration is given), its "
        "model (used unless --model is given), the belt speed the PLC set (set again at "
        "the same frame) and its results, numbered by result_id as the PLC got them "
        "(--compare checks the replay against them). A folder, several files or a glob: "
        "the files of one run in order as one stream, gaps named, results the files "
        "do not hold whole listed as partial; --result-id or --at: only what one result "
        "needs (docs/logging.md, 'A run').",
    )
    rp.add_argument(
        "recording",
        nargs="+",
        help="recording .mcap, or the log of tofcell run: a file, several, a folder or a "
        "glob (quoted); the files of one run are replayed in order as one stream",
    )
    rp.add_argument("--run", metavar="ID", help="the run to replay, when the files hold several")
    rp.add_argument(
        "--result-id",
        type=int,
        metavar="N",
        help="replay only what result N needs (from the file that holds the start of its "
        "track, or --lead-s before it) and write that result",
    )
    rp.add_argument(
        "--at",
        metavar="TIME",
        help="as --result-id, for the result in view at TIME: an ISO time "
        "(2026-12-16T14:02:00Z, the cell's clock) or seconds into the run",
    )
    rp.add_argument(
        "--lead-s",
        type=float,
        metavar="S",
        help="with --result-id or --at: begin S seconds before the track's first frame "
        "(default: at the start of the file that holds it)",
    )
    rp.add_argument(
        "--explain",
        metavar="PNG",
        help="with --result-id or --at: print the track's frames (whole or cut, each "
        "view's and the fused dimensions), its class scores, and write a PNG of its "
        "footprints and heights over time",
    )
    rp.add_argument(
        "--calibration",
        help="calibration JSON (default: the one a tofcell log carries, calibration.json)",
    )
    rp.add_argument(
        "--compare",
        action="store_true",
        help="compare the results with those the log recorded (/cell/results): exit 0 if "
        "identical, else print the fields that differ, by result id, and exit 1",
    )
    rp.add_argument(
        "--results",
        help="JSON-lines file to write (its folder must exist; needed unless --compare)",
    )
    rp.add_argument(
        "--config",
        metavar="FILE",
        help="the TOML configuration the recording's run used (its pipeline, tracker and "
        "runner sections; default: the defaults)",
    )
    _model_args(
        rp,
        ", 'none' for results without classes (default: the model a tofcell log carries, "
        "else the one of --config, else none)",
        "the run's, as its log records it, else the configuration's "
        f"classify.average_frames, {defaults.classify.average_frames}",
    )
    rp.set_defaults(func=cmd_replay, check=_check_replay)
    tr = sub.add_parser(
        "train",
        parents=[verbose],
        help="teach the tool classifier from recordings, one class each",
        description="Replay each recording (every object tracked in it belongs to its "
        "class), compute the shape features of every whole frame, train the one-vs-rest "
        "RBF SVMs with cross-validated C and gamma, and write the model directory. "
        "Class ids: 0 unknown, 1 box, then the classes in sorted name order from 2. "
        "Teaching sessions of 'tofcell teach' (--session) are merged in. Tracks that are "
        "fragments of an object are listed and not taught. Prints, per class, the poses "
        "seen (groups of whole tracks of similar dimensions) with their tracks and size "
        "spread, and warns (log and model.json) of a class with fewer than "
        "teach.min_class_tracks tracks or a pose seen in fewer than teach.min_pose_tracks.",
    )
    _class_args(tr)
    tr.add_argument(
        "--session",
        action="append",
        default=[],
        metavar="DIR",
        help="a teaching session folder written by 'tofcell teach' (repeat for more; with "
        "or without --class): its accepted examples are taught as its class; a session "
        "recorded with another calibration than --calibration, or other features, is "
        "refused",
    )
    tr.add_argument(
        "--out",
        required=True,
        help="model directory to write, created with missing parents; a folder that "
        "holds a model, or the shipped model's folder, is refused unless --overwrite (an "
        "existing file is refused); a model whose cross-validation success is below "
        "teach.min_cv_success is not written",
    )
    tr.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the model in --out (each file by a complete new one)",
    )
    tr.add_argument("--seed", type=int, default=0, help="cross-validation seed, >= 0 (default 0)")
    tr.add_argument(
        "--frame-step",
        type=int,
        default=3,
        help="use every N-th whole frame of a track for training, N >= 1 (default 3)",
    )
    tr.add_argument(
        "--features",
        default=",".join(DEFAULT_SETS),
        metavar="SET[,SET]",
        help="the shape features: profile (height profile and top outline) or laplacian "
        "(the conveyor paper's graph-Laplacian eigenvalues), or both comma-separated "
        f"(default {','.join(DEFAULT_SETS)}; docs/classification.md compares them)",
    )
    tr.add_argument(
        "--with-dimensions",
        action="store_true",
        help="add length, width and height to the shape features",
    )
    tr.add_argument(
        "--no-dimension-check",
        action="store_true",
        help="the paper's decision rule alone: no dimension model (by default each "
        "class learns the sizes of its poses and refuses an object outside them; "
        "untaught shapes are then often given a class)",
    )
    tr.set_defaults(func=cmd_train, check=_check_train)
    te = sub.add_parser(
        "teach",
        parents=[verbose],
        help="teach at the cell: record the next N objects of one class that pass",
        description="Run the cell's pipeline live on --camera (as 'tofcell run' does, "
        "with the shape features on, no model and no PLC), judge each object that passes "
        "as 'tofcell train' judges a class recording's tracks (a fragment of an object, "
        "seen too short against the belt transit or the class's median, or too small "
        "against its median top area, is refused with the reason; so is an object never "
        "seen whole), print each accepted and refused one (the accepted ones are judged "
        "again with each new object and the current belt transit: one the rule now "
        "refuses is dropped, with the reason), and stop when --count were "
        "accepted, at SIGINT/SIGTERM, at --duration or at the end of the stream, keeping "
        "what was accepted. The session folder (--out) holds session.json (class, camera, "
        "calibration digest, counts, software version, date), tracks.npz (the accepted "
        "tracks' features and dimensions), calibration.json (the calibration it ran "
        "with) and, with --log, the MCAP log in log/. 'tofcell train --session DIR' "
        "teaches it. Exit status 1 when no example was accepted (no session is written).",
    )
    te.add_argument(
        "--class",
        dest="class_name",
        required=True,
        metavar="NAME",
        help="the class of every object put on the belt during the session",
    )
    te.add_argument(
        "--camera",
        required=True,
        help="camera URI: sim://SCENARIO?seed=N, replay://PATH.mcap, uvc://...",
    )
    te.add_argument("--count", type=int, required=True, help="accepted examples to record, >= 1")
    te.add_argument(
        "--out",
        required=True,
        metavar="SESSION_DIR",
        help="session folder to write, created with missing parents; one that holds a "
        "session is refused",
    )
    te.add_argument(
        "--calibration",
        help="calibration JSON of the cell (default: calibrate from the first "
        "calibration.frames frames, belt empty; the session keeps it as calibration.json: "
        "train with it)",
    )
    te.add_argument(
        "--config",
        metavar="FILE",
        help="TOML configuration: its teach (fragments), pipeline, tracker, calibration "
        "and camera sections (default: the defaults)",
    )
    te.add_argument(
        "--features",
        default=",".join(DEFAULT_SETS),
        metavar="SET[,SET]",
        help="the shape features, as train --features (a session is taught only by a "
        f"train with the same features; default {','.join(DEFAULT_SETS)})",
    )
    te.add_argument(
        "--with-dimensions",
        action="store_true",
        help="the features with length, width and height (as train --with-dimensions: "
        "a session is taught only by a train with the same features)",
    )
    te.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="seconds to run at most, >= 0; 0 = until --count or stopped (default 0)",
    )
    te.add_argument(
        "--log",
        action="store_true",
        help="write the session's MCAP log in SESSION_DIR/log, with the configuration's "
        "log settings (default: no log)",
    )
    te.set_defaults(func=cmd_teach, check=_check_teach)
    ev = sub.add_parser(
        "evaluate",
        parents=[verbose],
        help="success rates of a model on labelled recordings (the paper's Table 2)",
        description="Replay each recording, classify every whole frame and every track "
        "(features averaged over its last 3, 5 and 8 frames and over all of them), print the "
        "success rates "
        "per class in the layout of the paper's Table 2, and write a confusion matrix "
        "and features.png, the means and standard deviations per class of the model's "
        "first feature set (the eigenvalues: the paper's Figure 10). "
        "A class the model does not know is scored on being reported unknown. Then the "
        "per-track confusion matrix (each track decided as the cell decides it, from the "
        "views classify.average_frames fuses, 0 all: rows the true classes, never-taught ones "
        "included; columns each class, unknown, box), per-class precision and recall and "
        "the unknown rate, as a table and as confusion_tracks.png.",
    )
    _class_args(ev)
    ev.add_argument(
        "--session",
        action="append",
        default=[],
        metavar="DIR",
        help="a teaching session folder of 'tofcell teach' (repeat for more; with or "
        "without --class): its accepted examples, as test tracks of its class",
    )
    ev.add_argument("--model", required=True, help="model directory")
    ev.add_argument(
        "--out-dir",
        default=".",
        help="where to write the PNGs, created with missing parents (default .)",
    )
    ev.set_defaults(func=cmd_evaluate, check=_check_evaluate)

    cf = sub.add_parser(
        "config",
        parents=[verbose],
        help="the configuration tree: defaults, reference, check a file",
        description="Print every configuration key with its default and meaning (TOML, "
        "or Markdown for the docs), or check a configuration file.",
    )
    what = cf.add_mutually_exclusive_group()
    what.add_argument(
        "--defaults", action="store_true", help="print the whole tree with its defaults (default)"
    )
    what.add_argument(
        "--check", dest="check_file", metavar="FILE", help="validate a TOML configuration file"
    )
    cf.add_argument("--format", choices=("toml", "md"), default="toml", help="output of --defaults")
    cf.set_defaults(func=cmd_config)

    ins = sub.add_parser(
        "inspect",
        parents=[verbose],
        help="summarise a tofcell log (time span, frames, results, faults)",
        description="Print what a log of tofcell run holds: time span, frames and gaps in "
        "their counter, detections, results, warnings and errors logged, the last status "
        "and the messages per topic; --csv writes its results as CSV. Of a folder, several "
        "files or a glob: the runs, their files in order with spans and results, gaps.",
    )
    ins.add_argument(
        "log",
        nargs="+",
        help="a log file of tofcell run (.mcap); a folder, several files or a glob: the "
        "runs in them, their files in order, time spans, gaps, results and faults",
    )
    ins.add_argument(
        "--csv",
        metavar="FILE",
        help="write the results as CSV (header row); of a folder: every result of the run",
    )
    ins.add_argument("--run", metavar="ID", help="the run --csv writes, when there are several")
    ins.set_defaults(result_id=None)
    ins.set_defaults(func=cmd_inspect, check=_check_inspect)

    rc = sub.add_parser(
        "recover",
        parents=[verbose],
        help="a valid MCAP file from a log the process could not finish (.active)",
        description="Read a log file that ends in the middle (the process was killed, "
        "the power failed) front to back, keep every record up to the first incomplete "
        "one (the completed chunks) and write them into a new, complete file, which "
        "replays and opens in Foxglove. The standard 'mcap recover' does the same.",
    )
    rc.add_argument("file", help="the cut log (NAME.mcap.active)")
    rc.add_argument("--out", required=True, help="the recovered file to write")
    rc.set_defaults(func=cmd_recover, check=_check_recover)

    rg = sub.add_parser(
        "registers",
        parents=[verbose],
        help="print the Modbus register map (CSV for PLC engineers, or Markdown)",
        description="Print the register map the PLC reads, from the code that serves it: "
        "CSV (a header row; name, 0-based address, 4xxxx and 3xxxx names, count, type, "
        "unit, access, min, max, the code table's name, description), the bit and code "
        "tables as CSV (--format codes) or Markdown (docs/registers.md).",
    )
    rg.add_argument(
        "--format",
        choices=("csv", "codes", "md"),
        default="csv",
        help="output (default csv): csv the map (docs/registers.csv), codes its bit and code "
        "tables (docs/registers_codes.csv), md docs/registers.md",
    )
    rg.set_defaults(func=cmd_registers)

    pl = sub.add_parser(
        "plc",
        parents=[verbose],
        help="play the PLC: poll a running cell, take and acknowledge its results",
        description="A commissioning tool: connect to the cell's Modbus server as the PLC "
        "would, print every result as one JSON line (stdout; its flags also by name in "
        "flag_names, a result in doubt after a camera move with a WARNING) after "
        "acknowledging it, and "
        "the status block every --status-every seconds (stderr). First it reads the "
        "word-order check block and refuses (exit 2, naming the right --word-order) when "
        "the words are swapped. Reconnects when the cell goes away. Ends after --count "
        "results or --duration seconds (0: until Ctrl-C).",
    )
    _cell_address_args(pl, mb)
    pl.add_argument("--poll", type=float, default=0.1, help="seconds between polls (default 0.1)")
    pl.add_argument(
        "--count", type=int, default=0, help="stop after this many results (0: no limit)"
    )
    pl.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help=(
            "seconds to run (0: until stopped); a start that still waits for its "
            "camera or an empty belt when they have passed ends there (exit 1)"
        ),
    )
    pl.add_argument(
        "--status-every", type=float, default=1.0, help="seconds between status lines (0: none)"
    )
    pl.add_argument("--no-ack", action="store_true", help="read only: never acknowledge (watch)")
    pl.add_argument(
        "--raw",
        action="store_true",
        help="also the registers as read: each result's block in hex (its JSON line's raw, "
        "and a dump on stderr), and the status block's with each status line",
    )
    pl.set_defaults(func=cmd_plc, check=_check_plc)

    sv = sub.add_parser(
        "install-service",
        parents=[verbose],
        help="install (or remove) the systemd service: unit, user, folders, configuration",
        description="Install tofcell as a systemd service under --root (default /): the "
        "unit with ExecStart at this venv's tofcell, the drop-ins the configuration needs "
        "(a Modbus port below 1024; the PLC network), the user tofcell (sysusers.d), "
        "/etc/tofcell/tofcell.env and a starter /etc/tofcell/tofcell.toml (each only when "
        "missing) and the state, cache and log folders; then systemctl daemon-reload when "
        "the root is / and systemd runs. Run it again after changing the configuration's "
        "modbus section. --uninstall removes the unit, its drop-ins and the user's line, "
        "and keeps configuration, calibration and logs (--purge removes them and the user "
        "too). docs/service.md.",
    )
    sv.add_argument("--root", default="/", help="install under this folder (default /)")
    sv.add_argument(
        "--venv",
        help="the venv whose bin/tofcell the unit runs, as seen on the target (default: "
        "the one running this command)",
    )
    sv.add_argument(
        "--config",
        metavar="FILE",
        help="a configuration to install as /etc/tofcell/tofcell.toml when none is there",
    )
    sv.add_argument(
        "--allow-ip",
        action="append",
        default=[],
        metavar="CIDR",
        help="an address or network the unit may talk to besides loopback (the PLC; "
        "repeat for more; modbus.allow and modbus.client.host are added by themselves)",
    )
    sv.add_argument("--uninstall", action="store_true", help="remove the service")
    sv.add_argument(
        "--purge", action="store_true", help="with --uninstall: also configuration, data, user"
    )
    sv.set_defaults(func=cmd_install_service, check=_check_install_service)
    stp = sub.add_parser(
        "status",
        parents=[verbose],
        help="the running cell's health, read over Modbus (for the technician at the cell)",
        description="Read the status and health blocks of a running tofcell (its Modbus "
        "server) and print them for a person: fault and status bits by name, frame rate, "
        "the loop's time per frame and the latency (p50/p95/p99 over the last status "
        "interval), frames dropped by reason, queue depths, logging, PLC connections, "
        "camera state, belt drift and results in doubt (docs/statuspage.md, 'Health'). "
        "Read-only: it takes no result. No answer from the cell: one line, exit 2.",
    )
    _cell_address_args(stp, mb)
    stp.add_argument(
        "--watch",
        type=float,
        default=0.0,
        metavar="S",
        help="read again every S seconds until Ctrl-C (default 0: once)",
    )
    stp.add_argument(
        "--json", action="store_true", help="one JSON object per read (the decoded blocks)"
    )
    stp.set_defaults(func=cmd_status, check=_check_status)

    ip = sub.add_parser(
        "intrinsics",
        parents=[verbose],
        help="calibrate a camera's intrinsics from amplitude images of a checkerboard",
        description="Find a checkerboard's inner corners in the amplitude images of a "
        "recording or camera (OpenCV), fit pinhole + plumb_bob (calibrateCamera) and write "
        "them as a camera profile file (docs/camera.md). A uvc:// camera whose profile has "
        "no intrinsics streams for this with nominal_intrinsics=1 in its URI.",
    )
    ip.add_argument("--input", required=True, help="recording .mcap or camera URI")
    ip.add_argument("--pattern", required=True, type=_pattern, help="inner corners COLSxROWS")
    ip.add_argument("--square-mm", required=True, type=float, help="side of a square, mm")
    ip.add_argument(
        "--frames",
        default="0:300",
        help="frame range START:STOP (default 0:300, or up to the recording's end)",
    )
    ip.add_argument("--step", type=int, default=1, help="every STEP-th frame (default 1)")
    ip.add_argument("--out", required=True, help="camera profile TOML to write")
    ip.set_defaults(func=cmd_intrinsics, check=_check_intrinsics)

    dv = sub.add_parser(
        "devices",
        parents=[verbose],
        help="list the attached USB (UVC) cameras that a known camera profile fits, with "
        "the URI that opens each (uvc://, and v4l2:// for /dev/video* nodes the kernel "
        "serves whose formats a generic profile fits); one line and exit 0 when there is "
        "no USB bus, no libusb or no camera",
    )
    dv.add_argument(
        "--all", action="store_true", help="every UVC video function and video node, fitted or not"
    )
    dv.set_defaults(func=cmd_devices)

    sc = sub.add_parser("scenarios", parents=[verbose], help="list the shipped simulator scenarios")
    sc.set_defaults(func=cmd_scenarios)
    return p


def _join_minus_values(argv: Sequence[str]) -> list[str]:
    """``--downstream -u`` as ``--downstream=-u``: argparse takes a value that starts
    with '-' for an option ("expected one argument")."""
    out: list[str] = []
    for a in argv:
        if out and out[-1] == "--downstream" and a in ("-u", "-v"):
            out[-1] = f"--downstream={a}"
        else:
            out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_minus_values(sys.argv[1:] if argv is None else argv))
    _setup_logging(args.verbose)
    try:
        check = getattr(args, "check", None)
        if check is not None:
            check(args)  # before any work: a wrong argument costs nothing
        code: int = args.func(args)
        return code
    except TofcellError as e:
        sys.stderr.write(f"tofcell: error: {e}\n")
        exit_code: int = getattr(e, "exit_code", 2)  # InvalidSetup: 78
        return exit_code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
