"""``tofcell replay`` and the replays of teaching: a recording through the runner."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.records import MAX_RESULT_ID, Result, ResultIds, Stats
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Overflow, Sink
from tofcell.app.sinks.jsonl import jsonl_sink
from tofcell.app.sinks.memory import ListSink
from tofcell.app.sinks.progress import ProgressSink
from tofcell.app.sources import count_frames
from tofcell.app.tracking import TrackerConfig
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration, from_dict
from tofcell.calib.errors import CalibrationError
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import RecordingError
from tofcell.hw.recording import Topics, attachment, json_messages
from tofcell.models.errors import ModelError
from tofcell.models.store import ARRAYS, META, Model, default_model_dir, load_model

#: topics of the results and the detections in a tofcell log (app/sinks/mcaplog.py)
RESULTS_TOPIC = "/cell/results"
OBJECTS_TOPIC = "/cell/objects"
STATUS_TOPIC = "/cell/status"


def replay(
    path: Path,
    cal: BeltCalibration,
    results_path: Path,
    classifier: TrackClassifier | None = None,
    config: RunnerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    first_result_id: int = 1,
    belt_speed_overrides_m_s: dict[int, float | None] | None = None,
) -> Stats:
    """Run a recording through the runner; one JSON line per finalised object in
    ``results_path`` (with ``class_id, class_name, confidence`` given a classifier),
    which is replaced only if the replay ended without error. The results are
    numbered from ``first_result_id`` (:func:`recorded_first_result_id`: as the log
    numbered them); ``belt_speed_overrides_m_s``: the PLC's belt speed in force at the
    frames with those device times (:func:`recorded_belt_speed_overrides`)."""
    config = config or RunnerConfig()
    sinks = [
        jsonl_sink(results_path, config.jsonl_queue_size, Overflow.BLOCK, atomic=True),
        ProgressSink(count_frames(path, Topics()), "replay"),
    ]
    return run_recording(
        path,
        cal,
        ClassifyStage(classifier),
        sinks,
        config,
        pipeline_config,
        tracker_config,
        ResultIds(first_result_id),
        belt_speed_overrides_m_s,
    )


def run_recording(
    path: Path,
    cal: BeltCalibration,
    classify: ClassifyStage,
    sinks: list[Sink],
    config: RunnerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    result_ids: ResultIds | None = None,
    belt_speed_overrides_m_s: dict[int, float | None] | None = None,
) -> Stats:
    """The runner (not live) over the recording at ``path``."""
    runner = Runner(
        cal,
        classify=classify,
        sinks=sinks,
        config=config,
        pipeline_config=pipeline_config,
        tracker_config=tracker_config,
        result_ids=result_ids,
        belt_speed_overrides_m_s=belt_speed_overrides_m_s,
    )
    with open_camera(f"replay://{path}") as cam:
        runner.check_drift_at(recorded_drift_checks(path))  # a log: where its run did
        return runner.run(cam)


def track_recording(
    path: Path,
    cal: BeltCalibration,
    classify: ClassifyStage,
    tracker_config: TrackerConfig | None = None,
    label: str = "replay",
    pipeline_config: PipelineConfig | None = None,
) -> tuple[list[Result], Stats]:
    """The results and stats of a recording (with a progress bar labelled ``label``)."""
    out = ListSink()
    stats = run_recording(
        path,
        cal,
        classify,
        [out, ProgressSink(count_frames(path, Topics()), label)],
        pipeline_config=pipeline_config,
        tracker_config=tracker_config,
    )
    return out.results, stats


def recorded_calibration(path: Path) -> BeltCalibration:
    """The calibration a tofcell log carries (attachment ``calibration.json``)."""
    data = attachment(path, "calibration.json")
    if data is None:
        raise CalibrationError(
            f"{path}: carries no calibration.json (not a tofcell log?): give --calibration"
        )
    try:
        d = json.loads(data)
    except ValueError as e:
        raise CalibrationError(f"{path}: calibration.json is not JSON ({e})") from None
    return from_dict(d, f"{path}: calibration.json")


def recorded_model(path: Path) -> Model | None:
    """The model a tofcell log carries (attachments ``model.json`` and ``model.npz``,
    checked as :func:`~tofcell.models.store.load_model` checks a folder); None for a
    recording without one (a camera's, the simulator's, a run without a model). A log
    written before it carried the arrays gives the shipped model if its arrays are the
    ones ``model.json`` names (``arrays_sha256``); else ModelError: give --model."""
    import shutil
    import tempfile

    meta = attachment(path, META)
    if meta is None:
        return None
    arrays = attachment(path, ARRAYS)
    if arrays is None:
        try:
            sha = json.loads(meta).get("arrays_sha256")
        except (ValueError, AttributeError):
            sha = None
        shipped = default_model_dir()
        if sha is not None and sha == json.loads((shipped / META).read_text()).get("arrays_sha256"):
            return load_model(shipped)
        raise ModelError(
            f"{path}: carries {META} but not {ARRAYS} (a log of an older version, of a "
            "model that is not the shipped one): give --model DIR, or --model none"
        )
    tmp = Path(tempfile.mkdtemp(prefix="tofcell-model-"))
    try:
        (tmp / META).write_bytes(meta)
        (tmp / ARRAYS).write_bytes(arrays)
        try:
            model = load_model(tmp)
        except ModelError as e:  # named as the log's, not the temporary folder's
            raise ModelError(str(e).replace(str(tmp), f"{path}: attachment")) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    model.path = None
    return model


def recorded_average_frames(path: Path) -> int | None:
    """The frames the run averaged each track's class over (metadata ``tofcell``,
    ``average_frames``; 0 every whole frame; None: not recorded)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            meta = next(
                (dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "tofcell"),
                {},
            )
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror or e})") from None
    except Exception:  # noqa: BLE001 - no summary to find metadata by (a cut file): none
        return None
    v = meta.get("average_frames")
    return int(v) if v is not None and v.isdigit() else None


def recorded_first_result_id(path: Path) -> int:
    """The id of the first result a tofcell log recorded (1 for a recording without
    results: a camera's, the simulator's, a log of a run that gave none)."""
    for r in json_messages(path, RESULTS_TOPIC):
        rid = r.get("result_id") if isinstance(r, dict) else None
        if isinstance(rid, int) and 1 <= rid <= MAX_RESULT_ID:
            return rid
        if isinstance(r, dict) and r.get("withheld") is True:
            continue  # withheld from the PLC: it took no id
        break
    return 1


def recorded_drift_checks(path: Path) -> set[int]:
    """The frame counters at which a tofcell log's run checked the drift: every status
    record (``/cell/status``) taken at a frame is one check (one without a frame,
    ``no_frames_s`` > 0, is not). Empty for a recording that is not a tofcell log (a
    replay then checks every ``runner.drift_every_frames`` frames)."""
    return {
        rec["counter"]
        for rec in json_messages(path, STATUS_TOPIC)
        if isinstance(rec, dict)
        and isinstance(rec.get("counter"), int)
        and not rec.get("no_frames_s")
    }


def recorded_belt_speed_overrides(path: Path) -> dict[int, float | None]:
    """The PLC's belt speed in force at each frame of a tofcell log, by the frame's
    device time (ns; m/s, None: the measured one); empty for a recording that is not
    a tofcell log, or one written before the log carried it. RecordingError for a
    record that is not what the log writes."""
    out: dict[int, float | None] = {}
    for rec in json_messages(path, OBJECTS_TOPIC):
        if not isinstance(rec, dict) or "belt_speed_override_m_s" not in rec:
            continue
        v, t = rec["belt_speed_override_m_s"], rec.get("device_ns")
        if not isinstance(t, int) or not (v is None or isinstance(v, (int, float))):
            raise RecordingError(
                f"{path}: {OBJECTS_TOPIC}: a record without device_ns or "
                f"with a belt speed that is not a number: {rec}"
            )
        out[t] = None if v is None else float(v)
    return out


def compare_results(recording: Path, results_path: Path) -> tuple[bool, str]:
    """(identical, a readable report) of a replay's results against those the log
    recorded on ``/cell/results``: results are paired by ``result_id``, by position
    where not every result has an id of its own (a log written before results carried
    it, results withheld from the PLC, which take none); per result that differs, one
    line per field with both values."""
    recorded = [r for r in json_messages(recording, RESULTS_TOPIC) if isinstance(r, dict)]
    replayed = [json.loads(line) for line in results_path.read_text().splitlines() if line]
    ids = [r["result_id"] for r in recorded if "result_id" in r]
    if recorded and not ids:
        # a log written before results carried their id: compare the rest, in order
        replayed = [{k: v for k, v in r.items() if k != "result_id"} for r in replayed]
    # by id where every result has its own; in order where some have none (results
    # withheld from the PLC take no id) or an id repeats
    by_id = bool(recorded) and len(ids) == len(recorded) and len(set(ids)) == len(ids)
    if recorded == replayed:
        return True, f"identical: {len(replayed)} results, as recorded\n"

    def key(i: int, r: dict[str, Any]) -> Any:
        return r.get("result_id") if by_id else i

    a_by = {key(i, r): r for i, r in enumerate(recorded)}
    b_by = {key(i, r): r for i, r in enumerate(replayed)}
    keys = list(a_by) + [k for k in b_by if k not in a_by]
    differ = [k for k in keys if a_by.get(k) != b_by.get(k)]
    lines = [
        f"different: {len(recorded)} recorded, {len(replayed)} replayed, {len(differ)} not the same"
    ]
    for k in differ:
        a, b = a_by.get(k), b_by.get(k)
        name = f"result {k}" if by_id else f"result #{k + 1}"
        if a is None or b is None:
            only, r = ("recorded", a) if b is None else ("replayed", b)
            assert r is not None
            lines.append(f"  {name} (track {r.get('track_id')}): only {only}: {json.dumps(r)}")
            continue
        for field in [*a, *(f for f in b if f not in a)]:
            if a.get(field, _ABSENT) != b.get(field, _ABSENT):
                lines.append(
                    f"  {name} (track {a.get('track_id')}): {field}: recorded "
                    f"{_shown(a, field)}, replayed {_shown(b, field)}"
                )
    return False, "\n".join(lines) + "\n"


_ABSENT = object()


def _shown(r: dict[str, Any], field: str) -> str:
    return json.dumps(r[field]) if field in r else "(absent)"


def replay_run(
    run: Any,
    cal: BeltCalibration,
    classifier: TrackClassifier | None = None,
    config: RunnerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    sinks: list[Sink] | None = None,
) -> tuple[Stats, list[Result], Any]:
    """The files of one run (:class:`~tofcell.app.runlog.Run`) through the runner as
    one stream: (stats, results, the camera, whose ``segments`` say what was
    replayed). The tracker restarts where the replay begins mid-run and after each
    gap, the id counters are the run's at every frame (``runner.Resume``), the belt
    speed the PLC set and the drift checks are where the run had them; from
    ``start_ns`` to ``stop_ns`` (device times) only, for a jump."""
    from tofcell.app.runlog import RunCamera, resume_of

    out = ListSink()
    read = run.files_between(start_ns, stop_ns)  # the files with frames in the window
    files = [f.path for f in read]
    if not files:
        raise RecordingError(f"run {run.run_id}: no frames to replay")
    overrides: dict[int, float | None] = {}
    checks: set[int] = set()
    for f in read:  # each file read once (its records), the camera reads it again
        overrides.update(f.belt_speed_overrides_m_s())
        checks |= f.drift_checks
    resume = resume_of(run, start_ns, stop_ns)
    first = next((fr.next_ids[1] for f in read for fr in f.frames if fr.next_ids), None)
    total = sum(count_frames(p, Topics()) for p in files)
    runner = Runner(
        cal,
        classify=ClassifyStage(classifier),
        sinks=[out, ProgressSink(total, "replay"), *(sinks or [])],
        config=config,
        pipeline_config=pipeline_config,
        tracker_config=tracker_config,
        result_ids=ResultIds(first if first is not None else recorded_first_result_id(files[0])),
        belt_speed_overrides_m_s=overrides,
        resume=resume,
    )
    from tofcell.app.explain import ExplainSink

    for s in sinks or []:
        if isinstance(s, ExplainSink):
            s.tracker = runner.tracker  # it reads the open tracks at every frame
    cam = RunCamera(run, start_ns, stop_ns)
    with cam:
        runner.check_drift_at(checks)
        stats = runner.run(cam)
    return stats, out.results, cam
