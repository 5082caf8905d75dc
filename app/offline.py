"""``tofcell replay`` and the replays of teaching: a recording through the runner."""

from __future__ import annotations

from pathlib import Path

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.records import Result, Stats
from tofcell.app.runner import Runner, RunnerConfig
from tofcell.app.sinks.base import Overflow, Sink
from tofcell.app.sinks.jsonl import jsonl_sink
from tofcell.app.sinks.memory import ListSink
from tofcell.app.sinks.progress import ProgressSink
from tofcell.app.sources import count_frames
from tofcell.app.tracking import TrackerConfig
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.camera import open_camera
from tofcell.hw.recording import Topics


def replay(
    path: Path,
    cal: BeltCalibration,
    results_path: Path,
    classifier: TrackClassifier | None = None,
    config: RunnerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
) -> Stats:
    """Run a recording through the runner; one JSON line per finalised object in
    ``results_path`` (with ``class_id, class_name, confidence`` given a classifier),
    which is replaced only if the replay ended without error."""
    config = config or RunnerConfig()
    sinks = [
        jsonl_sink(results_path, config.jsonl_queue_size, Overflow.BLOCK, atomic=True),
        ProgressSink(count_frames(path, Topics()), "replay"),
    ]
    return run_recording(
        path, cal, ClassifyStage(classifier), sinks, config, pipeline_config, tracker_config
    )


def run_recording(
    path: Path,
    cal: BeltCalibration,
    classify: ClassifyStage,
    sinks: list[Sink],
    config: RunnerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
) -> Stats:
    """The runner (not live) over the recording at ``path``."""
    runner = Runner(
        cal,
        classify=classify,
        sinks=sinks,
        config=config,
        pipeline_config=pipeline_config,
        tracker_config=tracker_config,
    )
    with open_camera(f"replay://{path}") as cam:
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
