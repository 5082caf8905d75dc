"""``tofcell replay``: the pipeline and the tracker over a recording, results as JSON lines."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from tofcell.app.classify import TrackClassifier
from tofcell.app.progress import Progress
from tofcell.app.tracking import Tracker, TrackerConfig, TrackResult
from tofcell.app.vision.config import PipelineConfig
from tofcell.app.vision.pipeline import Pipeline
from tofcell.calib.calibration import BeltCalibration
from tofcell.calib.errors import CalibrationError
from tofcell.hw.camera import open_camera
from tofcell.hw.errors import EndOfStream, FrameError
from tofcell.hw.frame import Frame
from tofcell.hw.recording import Topics
from tofcell.models.laplacian import FeatureParams

log = logging.getLogger("tofcell.replay")


@dataclass
class ReplaySummary:
    frames: int = 0
    bad_frames: int = 0
    results: int = 0
    boxes: int = 0
    truncated: int = 0
    reasons: dict[str, int] = field(default_factory=dict)


def count_frames(path: Path, topics: Topics) -> int:
    """Depth messages in a recording (from its summary; 0 if it has none)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - only for the progress bar
        return 0
    if summary is None or summary.statistics is None:
        return 0
    ids = [c.id for c in summary.channels.values() if c.topic == topics.depth]
    return sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)


def replay(
    path: Path,
    cal: BeltCalibration,
    out: IO[str],
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    classifier: TrackClassifier | None = None,
) -> ReplaySummary:
    """Run a recording through the pipeline; write one JSON line per finalised object
    (with ``class_id, class_name, confidence`` given a classifier)."""

    def write(r: TrackResult) -> None:
        out.write(json.dumps(r.to_dict()) + "\n")

    return track_recording(path, cal, write, pipeline_config, tracker_config, classifier)


def track_recording(
    path: Path,
    cal: BeltCalibration,
    on_result: Callable[[TrackResult], None],
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    classifier: TrackClassifier | None = None,
    features: FeatureParams | None = None,
    label: str = "replay",
) -> ReplaySummary:
    """The pipeline and the tracker over a recording; ``on_result`` for every finalised
    object. Shape features are computed with ``features``, or the classifier's. A bad
    message loses its frame (counted as ``bad_message``), nothing else."""
    summary = ReplaySummary()

    def frames() -> Iterator[Frame]:
        with open_camera(f"replay://{path}") as cam:
            while True:
                try:
                    frame = cam.grab()
                except EndOfStream:
                    return
                except FrameError as e:
                    summary.bad_frames += 1
                    summary.reasons["bad_message"] = summary.reasons.get("bad_message", 0) + 1
                    log.warning("%s", e)
                    continue
                if frame.intrinsics != cal.camera:
                    raise CalibrationError(
                        f"{path}: frame {frame.counter} was taken with other "
                        "intrinsics than the calibration's camera"
                    )
                yield frame

    progress = Progress(count_frames(path, Topics()), label)
    track_frames(
        frames(),
        cal,
        on_result,
        pipeline_config,
        tracker_config,
        classifier,
        features,
        progress,
        summary,
    )
    return summary


def track_frames(
    frames: Iterable[Frame],
    cal: BeltCalibration,
    on_result: Callable[[TrackResult], None],
    pipeline_config: PipelineConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    classifier: TrackClassifier | None = None,
    features: FeatureParams | None = None,
    progress: Progress | None = None,
    summary: ReplaySummary | None = None,
) -> ReplaySummary:
    """:func:`track_recording` on any frames (a simulator, a camera)."""
    if features is None and classifier is not None:
        features = classifier.model.features
    pipe = Pipeline(cal, pipeline_config, features)
    pipe.warm_up()
    tracker = Tracker(tracker_config, classifier)
    summary = summary if summary is not None else ReplaySummary()

    def emit(results: list[TrackResult]) -> None:
        for r in results:
            on_result(r)
            summary.results += 1
            summary.boxes += r.kind == "box"
            summary.truncated += r.truncated

    for frame in frames:
        found = pipe.process(frame)
        if found.reason:
            summary.reasons[found.reason] = summary.reasons.get(found.reason, 0) + 1
        emit(tracker.update(frame.device_ns, found.objects))
        summary.frames += 1
        if progress is not None:
            progress.update(summary.frames)
    emit(tracker.flush())
    if progress is not None:
        progress.close()
    return summary
