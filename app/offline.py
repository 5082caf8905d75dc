"""``tofcell replay`` and the replays of teaching: a recording through the runner."""

from __future__ import annotations

from pathlib import Path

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
    import json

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
    record (``/cell/status``) is one check. Empty for a recording that is not a tofcell
    log (a replay then checks every ``runner.drift_every_frames`` frames)."""
    return {
        rec["counter"]
        for rec in json_messages(path, STATUS_TOPIC)
        if isinstance(rec, dict) and isinstance(rec.get("counter"), int)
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
    recorded on ``/cell/results``."""
    import json

    recorded = json_messages(recording, RESULTS_TOPIC)
    replayed = [json.loads(line) for line in results_path.read_text().splitlines() if line]
    if recorded and not any(isinstance(r, dict) and "result_id" in r for r in recorded):
        # a log written before results carried their id: compare the rest
        replayed = [{k: v for k, v in r.items() if k != "result_id"} for r in replayed]
    if recorded == replayed:
        return True, f"identical: {len(replayed)} results, as recorded\n"
    lines = [f"different: {len(recorded)} recorded, {len(replayed)} replayed"]
    for i in range(max(len(recorded), len(replayed))):
        a = recorded[i] if i < len(recorded) else None
        b = replayed[i] if i < len(replayed) else None
        if a == b:
            continue
        if a is None or b is None:
            lines.append(f"  result {i}: only {'replayed' if a is None else 'recorded'}: {a or b}")
            continue
        diff = ", ".join(
            f"{k} {a.get(k)!r} -> {b.get(k)!r}"
            for k in sorted(set(a) | set(b))
            if a.get(k) != b.get(k)
        )
        lines.append(f"  result {i} (track {a.get('track_id')}): {diff}")
    return False, "\n".join(lines) + "\n"
