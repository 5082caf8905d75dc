"""Teach by example: train the tool classifier on recordings, one class each, and
evaluate a model in the layout of the conveyor paper's Table 2.

Every object tracked in a recording given as ``NAME=REC.mcap`` belongs to class
NAME: an operator runs each tool type through the cell, in several orientations,
and records it. A track's features are those of the frames in which it was whole.
Training uses every ``frame_step``-th of them (neighbouring frames are nearly the
same sample) and groups them by track for the cross-validation; evaluation uses
all of them.

Not every track of a class recording is an example of the class: a piece of an
object split off for a few frames, or an object the recording ended on, is tracked
too. :func:`judge_tracks` names the fragments (see :class:`TeachConfig`): a track seen
far shorter than the belt transit (the time an object needs to cross the view: the
calibrated belt region's length along the belt over the belt speed the tracks
measured) or than its class's other tracks, or far smaller in top area than they
are. Fragments are listed and not taught; a recording where they dominate is
refused before training (:func:`refuse_garbage`).
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.offline import track_recording
from tofcell.app.progress import Progress
from tofcell.app.tracking import TrackerConfig, TrackResult
from tofcell.app.vision.config import PipelineConfig
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.errors import ConfigError
from tofcell.hw.recording import ground_truth
from tofcell.hw.settings import SHARE, Checked, Ge, Gt
from tofcell.hw.sim.score import score
from tofcell.models.classifier import (
    ALL_VIEWS,
    C_GRID,
    GAMMA_GRID,
    ToolClassifier,
    last_views,
    train,
)
from tofcell.models.errors import ModelError
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model

#: averaging windows of the paper's Table 2 (frames)
WINDOWS = (3, 5, 8, ALL_VIEWS)
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]{0,39}$")


@dataclass(frozen=True)
class LabelledRecording:
    class_name: str
    path: Path


def parse_class_args(items: Sequence[str]) -> list[LabelledRecording]:
    """``NAME=REC.mcap`` arguments; the names are checked, the files must exist."""
    out: list[LabelledRecording] = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not path:
            raise ConfigError(f"--class {item!r}: need NAME=RECORDING.mcap")
        if not _NAME.match(name) or name in ("unknown", "box"):
            raise ConfigError(
                f"--class {item!r}: class name {name!r} must be a letter then letters, "
                "digits, _ or - (at most 40), and not 'unknown' or 'box'"
            )
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"--class {item!r}: {p} is not a file")
        if any(r.path.resolve() == p.resolve() for r in out):
            raise ConfigError(f"--class {item!r}: {p} is given twice")
        out.append(LabelledRecording(name, p))
    if not out:
        raise ConfigError("no --class NAME=RECORDING.mcap given")
    return out


def check_class_name(option: str, name: str) -> None:
    """A class name as ``--class NAME=...`` takes it (ConfigError naming ``option``)."""
    if not _NAME.match(name) or name in ("unknown", "box"):
        raise ConfigError(
            f"{option} {name!r}: a class name must be a letter then letters, digits, _ or - "
            "(at most 40), and not 'unknown' or 'box'"
        )


@dataclass(frozen=True)
class TeachConfig(Checked):
    """Teaching (`tofcell train`, `evaluate`): fragments, and refused class recordings."""

    #: a track seen for less than this share of the belt transit (the calibrated belt
    #: region's length along the belt over the measured belt speed) is a fragment
    min_transit_share: Annotated[float, SHARE] = 0.5
    #: ... or seen for less than this share of the median time its class's other tracks
    #: were seen (those not short by the rule above)
    min_class_seen_share: Annotated[float, SHARE] = 0.5
    #: ... or with a top area (fused length x width) below this share of the median of
    #: its class's other tracks
    min_class_area_share: Annotated[float, SHARE] = 0.25
    #: a class recording with more fragments than this many per whole track is refused
    max_fragments_per_track: Annotated[float, Ge(0.0)] = 1.0
    #: ... as is one with fewer whole tracks than this (one-vs-rest cross-validation
    #: holds tracks out: a class needs more than one)
    min_whole_tracks: Annotated[int, Ge(1)] = 2
    #: a model whose cross-validated success (held-out tracks named right) is below
    #: this share is not written. 0.8: below the paper's own held-out success (86.3 %)
    #: by a margin, and far above what classes the features cannot tell apart reach
    #: (about chance: 1/n for n classes, 50 % for two); the shipped model reaches 99.6 %
    min_cv_success: Annotated[float, SHARE] = 0.8
    # -- teaching coverage (tofcell.app.coverage): warnings, the model is written --
    #: two whole tracks of a class are one pose seen when each of their fused length,
    #: width and height differ by less than this share of the smaller plus
    #: pose_tolerance_m (single linkage: a chain of such tracks is one pose). 0.2: on
    #: the simulator's tool shapes (true extents), 3 or 12 members of a family (sizes
    #: +-15 %) in each stable pose give no group mixing two poses (the closest two, an
    #: angle on its leg or apex up, differ by 42 %); 12 give one group per pose of
    #: distinct extents, 3 split the plate, bowl and drum into 2 groups and the tray's
    #: 2 poses into 4 (extra warnings); benchmarks/stable_poses.py,
    #: docs/classification.md
    pose_link: Annotated[float, Gt(0.0)] = 0.2
    #: ... plus this (m): the measurement's own error, which a share of a thin axis
    #: cannot absorb (a 6 mm plate measured 10 to 16 mm high at 320x240)
    pose_tolerance_m: Annotated[float, Ge(0.0)] = 0.005
    #: a class taught from fewer whole tracks than this is warned of: the
    #: cross-validation holds tracks out in 5 folds; with fewer tracks than folds some
    #: folds test nothing of the class and its cross-validated figure says little
    min_class_tracks: Annotated[int, Ge(1)] = 5
    #: a pose seen in fewer whole tracks than this is warned of: one example gives no
    #: spread of its sizes and two give one difference (n draws of a uniform family
    #: span (n - 1) / (n + 1) of its range on average: a third for two, half for three)
    min_pose_tracks: Annotated[int, Ge(1)] = 3


@dataclass
class TrackFeatures:
    """One tracked object of a labelled source, with its per-frame features."""

    class_name: str
    source: str
    track_id: int
    kind: str  # "box" or "object", as the tracker fused it
    features: list[NDArray[np.float64]]
    #: length, width, height (m) of the frames with features, and fused over the track
    dims: list[tuple[float, float, float]]
    track_dims: tuple[float, float, float]
    #: frames the track was seen in, and from its first to its last frame (s)
    n_frames: int = 0
    seen_s: float = math.nan
    #: the belt transit of its recording (s; NaN: unknown, see :func:`belt_transit_s`)
    transit_s: float = math.nan
    #: per frame with features: foreground points on the object (how well it was
    #: seen; empty: not known, every view weighs the same)
    points: list[int] = field(default_factory=list)


def view_points(t: TrackFeatures) -> list[int]:
    """A track's points on the object per view with features (the fusion's weights;
    1 each for a track that does not carry them)."""
    return list(t.points) if len(t.points) == len(t.features) else [1] * len(t.features)


def tracks_from_results(
    class_name: str, source: str, results: Sequence[TrackResult], transit_s: float = math.nan
) -> list[TrackFeatures]:
    return [
        TrackFeatures(
            class_name,
            source,
            r.track_id,
            r.kind,
            list(r.frame_features),
            list(r.frame_dims),
            (r.length_m, r.width_m, r.height_m),
            r.n_frames,
            (r.t_last_ns - r.t_first_ns) * 1e-9,
            transit_s,
            list(r.frame_points),
        )
        for r in results
    ]


def belt_speed_m_s(results: Sequence[TrackResult], config: TrackerConfig) -> float:
    """The belt speed of a recording: the configured one, else the median of the
    speeds its tracks measured (those seen whole in enough frames for an estimate,
    else all), else the tracker's initial assumption."""
    if config.speed_m_s is not None:
        return config.speed_m_s
    good = [r.speed_m_s for r in results if r.n_whole >= config.speed_min_frames]
    speeds = good or [r.speed_m_s for r in results]
    return float(np.median(speeds)) if speeds else config.initial_speed_m_s


def view_length_m(cal: BeltCalibration) -> float:
    """Length of the calibrated belt region along the belt (x, m)."""
    x = cal.belt_polygon_m[:, 0]
    return float(x.max() - x.min())


def belt_transit_s(cal: BeltCalibration, speed_m_s: float) -> float:
    """Time (s) a point on the belt needs to cross the calibrated view (NaN when the
    belt does not move)."""
    return view_length_m(cal) / speed_m_s if speed_m_s > 0 else math.nan


@dataclass
class RecordingTracks:
    """What one replay of a labelled recording gave."""

    rec: LabelledRecording
    tracks: list[TrackFeatures]
    speed_m_s: float
    view_length_m: float
    transit_s: float
    fps: float
    #: tracks the tracker ended without a result (never seen whole, or too few frames)
    tracker_dropped: int
    #: the simulator's ground truth attached to the recording (None: not a sim recording)
    truth: dict[str, Any] | None = None
    #: the results of the replay as JSON-ready dicts (for scoring against ``truth``)
    result_dicts: list[dict[str, Any]] = field(default_factory=list)


def tracks_of_recording(
    rec: LabelledRecording,
    cal: BeltCalibration,
    params: FeatureParams,
    tracker_config: TrackerConfig | None = None,
    pipeline_config: PipelineConfig | None = None,
) -> RecordingTracks:
    """Replay a recording with feature computation; its tracks, labelled, with the belt
    speed and transit they show."""
    tc = tracker_config or TrackerConfig()
    results, stats = track_recording(
        rec.path,
        cal,
        ClassifyStage(features=params),
        tracker_config=tc,
        pipeline_config=pipeline_config,
        label=f"features {rec.class_name}",
    )
    tr = [r.track for r in results]
    speed = belt_speed_m_s(tr, tc)
    transit = belt_transit_s(cal, speed)
    truth = ground_truth(rec.path)
    fps = _fps(tr, truth)
    return RecordingTracks(
        rec,
        tracks_from_results(rec.class_name, str(rec.path), tr, transit),
        speed,
        view_length_m(cal),
        transit,
        fps,
        stats.tracks_dropped,
        truth,
        [r.to_dict() for r in results],
    )


def _fps(results: Sequence[TrackResult], truth: Mapping[str, Any] | None) -> float:
    """Frame rate: the ground truth's, else the tracks' (frames over time seen: the
    highest, that of a track seen in every frame; a track that missed frames gives
    less)."""
    if truth is not None and "fps" in truth:
        return float(truth["fps"])
    rates = [
        (r.n_frames - 1) / ((r.t_last_ns - r.t_first_ns) * 1e-9)
        for r in results
        if r.t_last_ns > r.t_first_ns
    ]
    return max(rates, default=math.nan)


def judge_tracks(tracks: Sequence[TrackFeatures], config: TeachConfig) -> list[str]:
    """Why each track is a fragment (``""``: a whole track), in the order given.

    Per class: (1) seen for less than ``min_transit_share`` of its recording's belt
    transit; then, against the median of the class's tracks that rule (1) kept (so
    that fragments cannot drag the medians down), (2) seen for less than
    ``min_class_seen_share`` of their median time, or (3) a top area (fused L x W)
    below ``min_class_area_share`` of their median."""
    why = [""] * len(tracks)
    for name in sorted({t.class_name for t in tracks}):
        idx = [i for i, t in enumerate(tracks) if t.class_name == name]
        for i in idx:
            t = tracks[i]
            if t.seen_s < config.min_transit_share * t.transit_s:
                why[i] = (
                    f"seen {t.seen_s:.2f} s < {config.min_transit_share:g} of the belt "
                    f"transit {t.transit_s:.2f} s"
                )
        kept = [tracks[i] for i in idx if not why[i]]
        if not kept:
            continue
        med_seen_s = float(np.median([t.seen_s for t in kept]))
        med_area_m2 = float(np.median([_area_m2(t) for t in kept]))
        for i in idx:
            t = tracks[i]
            if why[i]:
                continue
            if t.seen_s < config.min_class_seen_share * med_seen_s:
                why[i] = (
                    f"seen {t.seen_s:.2f} s < {config.min_class_seen_share:g} of the "
                    f"class's median {med_seen_s:.2f} s"
                )
            elif _area_m2(t) < config.min_class_area_share * med_area_m2:
                why[i] = (
                    f"top {1e6 * _area_m2(t):.0f} mm2 < {config.min_class_area_share:g} of "
                    f"the class's median {1e6 * med_area_m2:.0f} mm2"
                )
    return why


def _area_m2(t: TrackFeatures) -> float:
    return t.track_dims[0] * t.track_dims[1]


def describe_recording(rt: RecordingTracks, why: Sequence[str]) -> list[str]:
    """Lines for the operator: the tracks found and how long each was seen, against
    the belt transit; one line per fragment (id, frames, seconds, dimensions, why)."""
    n = len(rt.tracks)
    n_frag = sum(bool(w) for w in why)
    n_obj = sum(t.kind == "object" for t in rt.tracks)
    frames = [t.n_frames for t in rt.tracks]
    seen = [t.seen_s for t in rt.tracks]
    transit_frames = rt.transit_s * rt.fps
    lines = [
        f"{rt.rec.path}: {n} tracks ({n_obj} objects) for {rt.rec.class_name}: "
        f"{n - n_frag} whole, {n_frag} fragments (not taught); "
        f"{rt.tracker_dropped} more ended without a result; belt transit "
        f"{rt.transit_s:.2f} s ({transit_frames:.0f} frames: {rt.view_length_m:.3f} m "
        f"at {rt.speed_m_s:.3f} m/s)"
    ]
    if n:
        lines.append(
            f"  seen: median {np.median(frames):.0f} frames ({np.median(seen):.2f} s), "
            f"min {min(frames)} ({min(seen):.2f} s), max {max(frames)} ({max(seen):.2f} s); "
            "per track (frames): " + " ".join(str(f) for f in frames)
        )
    for t, w in zip(rt.tracks, why, strict=True):
        if w:
            L, W, H = (1000 * d for d in t.track_dims)
            lines.append(
                f"  fragment: track {t.track_id}, {t.n_frames} frames, {t.seen_s:.2f} s, "
                f"{L:.0f} x {W:.0f} x {H:.0f} mm: {w}"
            )
    return lines


def refuse_garbage(
    recordings: Sequence[RecordingTracks], why: Mapping[str, Sequence[str]], config: TeachConfig
) -> None:
    """ModelError (one line) naming every recording whose fragments dominate: more
    than ``max_fragments_per_track`` per whole track, or fewer than
    ``min_whole_tracks`` whole tracks. ``why``: :func:`judge_tracks` per source."""
    bad = []
    for rt in recordings:
        w = why[str(rt.rec.path)]
        n_frag = sum(bool(x) for x in w)
        n_whole = len(w) - n_frag
        if n_frag > config.max_fragments_per_track * n_whole:
            reason = f"more than {config.max_fragments_per_track:g} per whole track"
        elif n_whole < config.min_whole_tracks:
            reason = f"fewer than {config.min_whole_tracks} whole tracks"
        else:
            continue
        bad.append(
            f"{rt.rec.path} ({rt.rec.class_name}): {n_frag} fragments and {n_whole} whole "
            f"tracks of {len(w)} ({reason})"
        )
    if bad:
        raise ModelError("class recordings where fragments dominate, not taught: " + "; ".join(bad))


def judge_recordings(
    recordings: Sequence[RecordingTracks], config: TeachConfig
) -> dict[str, list[str]]:
    """:func:`judge_tracks` over all tracks (classes judged across their recordings),
    split by source."""
    tracks = [t for rt in recordings for t in rt.tracks]
    why = judge_tracks(tracks, config)
    out: dict[str, list[str]] = {str(rt.rec.path): [] for rt in recordings}
    for t, w in zip(tracks, why, strict=True):
        out[t.source].append(w)
    return out


def recording_scores(
    recordings: Sequence[RecordingTracks], why: Mapping[str, Sequence[str]]
) -> str:
    """Per recording: tracks found, fragments and, where the simulator's ground truth
    is attached, phantoms (results matching no object, or a second result for one)
    and missed objects (whose centre crossed the view during the recording)."""
    lines = [
        "| Recording | class | tracks | fragments | objects matched | phantoms | missed |",
        "|---|---|---|---|---|---|---|",
    ]
    for rt in recordings:
        w = why[str(rt.rec.path)]
        found = ph = mi = "-"
        if rt.truth is not None:
            if "frames" in rt.truth:
                t1_s = (int(rt.truth["frames"]) - 1) / float(rt.truth["fps"])
            else:
                t1_s = max((r["t_last_ns"] * 1e-9 for r in rt.result_dicts), default=0.0)
            sc = score(rt.result_dicts, rt.truth, 0.0, t1_s)
            found, ph, mi = (str(len(x)) for x in (sc.matched, sc.phantoms, sc.missed))
        lines.append(
            f"| {rt.rec.path.name} | {rt.rec.class_name} | {len(w)} | {sum(bool(x) for x in w)} "
            f"| {found} | {ph} | {mi} |"
        )
    return "\n".join(lines)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def training_rows(
    tracks: Sequence[TrackFeatures], frame_step: int
) -> tuple[NDArray[np.float64], list[str], NDArray[np.int64], NDArray[np.float64]]:
    """Feature rows, their class names, their group (one per track) and dimensions."""
    rows: list[NDArray[np.float64]] = []
    labels: list[str] = []
    groups: list[int] = []
    dims: list[tuple[float, float, float]] = []
    for g, t in enumerate(tracks):
        for f, d in list(zip(t.features, t.dims, strict=True))[::frame_step]:
            rows.append(f)
            labels.append(t.class_name)
            groups.append(g)
            dims.append(d)
    x = np.stack(rows) if rows else np.zeros((0, 0))
    return x, labels, np.asarray(groups, dtype=np.int64), np.asarray(dims).reshape(-1, 3)


def require_two_classes(classes: Sequence[str]) -> None:
    """One-vs-rest needs a rest: ModelError for fewer than two class names."""
    if len(set(classes)) < 2:
        raise ModelError(
            f"training needs at least two classes (one-vs-rest), got {sorted(set(classes))}"
        )


def require_examples(tracks: Sequence[TrackFeatures], classes: Sequence[str]) -> None:
    """ModelError for the first class without a track with shape features."""
    for name in classes:
        if not any(t.class_name == name and t.features for t in tracks):
            raise ModelError(
                f"class {name!r}: no object with shape features tracked in its "
                "recordings: nothing to learn from"
            )


def train_from_tracks(
    tracks: Sequence[TrackFeatures],
    classes: Sequence[str],
    seed: int = 0,
    frame_step: int = 3,
    folds: int = 5,
    grids: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    dimension_check: bool = True,
    average_frames: int = ALL_VIEWS,
) -> ToolClassifier:
    """Train on labelled tracks; refuses (ModelError) a class without usable tracks.
    ``dimension_check``: learn the dimension model from the tracks (see
    :mod:`models.classifier`); False gives the paper's rule alone. The
    cross-validation's held-out tracks are decided as the live system decides a track
    (its whole views, or its last ``average_frames`` of them, weighted by their
    points: :func:`~tofcell.models.classifier.last_views`), and calibrate the
    confidence so."""
    if average_frames < 0:
        raise ValueError(f"average_frames: need >= 0 (0: every whole view), got {average_frames}")
    require_two_classes(classes)
    require_examples(tracks, classes)
    x, labels, groups, dims = training_rows(tracks, frame_step)
    # per row: its view's points on the object (fusion weights) and its track's fused
    # dimensions (the dimension model learns one per track, as the live check sees it)
    points = [p for t in tracks for p in view_points(t)[::frame_step]]
    track_dims = [t.track_dims for t in tracks for _ in t.features[::frame_step]]
    views = {
        g: (
            np.stack(last_views(t.features, average_frames)),
            np.asarray(last_views(view_points(t), average_frames), float),
        )
        for g, t in enumerate(tracks)
        if t.features
    }
    c_grid, gamma_grid = (C_GRID, GAMMA_GRID) if grids is None else grids
    bar = Progress(len(c_grid) * len(gamma_grid), "cross-validation")
    clf = train(
        x,
        labels,
        groups,
        dims if dimension_check else None,
        seed=seed,
        folds=folds,
        c_grid=c_grid,
        gamma_grid=gamma_grid,
        on_step=lambda done, _total: bar.update(done),
        weights=np.asarray(points, dtype=np.float64),
        group_dims_m=np.asarray(track_dims, dtype=np.float64).reshape(-1, 3),
        group_views=views,
    )
    bar.close()
    per_class = {}
    td = np.asarray(track_dims, dtype=np.float64).reshape(-1, 3)
    pred = clf.predict_ids(x, td if dimension_check else None)
    y = np.array([clf.class_id(s) for s in labels])
    for name in clf.class_names:
        sel = y == clf.class_id(name)
        per_class[name] = float(np.mean(pred[sel] == y[sel]))
    clf.info["train_success_per_class"] = per_class
    clf.info["train_rows_per_class"] = {
        n: int(np.sum(y == clf.class_id(n))) for n in clf.class_names
    }
    clf.info["frame_step"] = frame_step
    return clf


@dataclass
class ClassReport:
    n_tracks: int = 0
    n_frames: int = 0
    frames_ok: int = 0
    #: window -> tracks classified right from the average of their last N frames (0:
    #: every whole frame, the cell's default)
    tracks_ok: dict[int, int] = field(default_factory=lambda: {w: 0 for w in WINDOWS})
    #: tracks counted as failures besides (missed objects, fragments: benchmark only)
    extra_failures: int = 0

    def frame_rate(self) -> float:
        return self.frames_ok / self.n_frames if self.n_frames else float("nan")

    def track_rate(self, window: int) -> float:
        n = self.n_tracks + self.extra_failures
        return self.tracks_ok[window] / n if n else float("nan")


@dataclass
class Evaluation:
    classes: dict[str, ClassReport]
    #: predicted name -> count, per true class (single frames)
    confusion: dict[str, dict[str, int]]
    #: per true class: per-frame features (for the eigenvalue plot)
    features: dict[str, list[NDArray[np.float64]]]


def evaluate_tracks(
    model: Model, tracks: Sequence[TrackFeatures], novel: Sequence[str] = ()
) -> Evaluation:
    """Single-frame and per-track success of ``model`` on labelled tracks, decided as
    the live system does (:class:`app.classify.TrackClassifier`: a box that no SVM
    claims is a box); a track without features counts as a failure. For classes in
    ``novel`` (shapes the model never learnt) "unknown" is the right answer (a box
    that no SVM claims too: that is what an unknown cuboid is reported as)."""
    per_window = {w: TrackClassifier(model, w) for w in WINDOWS}
    single = TrackClassifier(model, 1)
    names = sorted({t.class_name for t in tracks})
    rep = {n: ClassReport() for n in names}
    conf: dict[str, dict[str, int]] = {n: {} for n in names}
    feats: dict[str, list[NDArray[np.float64]]] = {n: [] for n in names}
    for t in tracks:
        r = rep[t.class_name]
        r.n_tracks += 1
        right = {"unknown", "box"} if t.class_name in novel else {t.class_name}
        if not t.features:
            conf[t.class_name]["unknown"] = conf[t.class_name].get("unknown", 0) + 1
            r.n_frames += 1
            continue
        feats[t.class_name].extend(t.features)
        for f, d in zip(t.features, t.dims, strict=True):
            got = single.for_track(t.kind, [f], np.array(d), single_view=True).class_name
            conf[t.class_name][got] = conf[t.class_name].get(got, 0) + 1
            r.frames_ok += got in right
        r.n_frames += len(t.features)
        td = np.array(t.track_dims)
        for w, tc in per_window.items():
            got = tc.for_track(t.kind, t.features, td, points=t.points).class_name
            r.tracks_ok[w] += got in right
    return Evaluation(rep, conf, feats)


def table2(model: Model, ev: Evaluation, novel: Sequence[str] = ()) -> str:
    """The paper's Table 2 layout: success per class for train (the model's own
    training rows), test (single frames here), total, and per track with 3/5/8-frame
    averaging and over the whole track (the cell's default). Classes in ``novel`` are
    shapes the model never learnt (evaluated with the same ``novel``): their rows,
    after the total, give the share reported as unknown."""
    info = model.classifier.info
    train_pc = info.get("train_success_per_class", {})
    train_n = info.get("train_rows_per_class", {})
    assert isinstance(train_pc, dict) and isinstance(train_n, dict)
    lines = [
        "| Class | Success Rate (Train) | Success Rate (Test) | Success Rate (Total) "
        "| Success Rate (av 3) | Success Rate (av 5) | Success Rate (av 8) "
        "| Success Rate (whole track) | tracks | frames |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    tot = ClassReport()
    tr_ok = tr_n = 0.0
    for name, r in ev.classes.items():
        if name in novel:
            continue
        t_rate, t_n = float(train_pc.get(name, float("nan"))), int(train_n.get(name, 0))
        total = (t_rate * t_n + r.frames_ok) / (t_n + r.n_frames) if t_n else r.frame_rate()
        lines.append(
            f"| {name} | {_pct(t_rate)} | {_pct(r.frame_rate())} | {_pct(total)} | "
            + " | ".join(_pct(r.track_rate(w)) for w in WINDOWS)
            + f" | {r.n_tracks + r.extra_failures} | {r.n_frames} |"
        )
        tot.n_tracks += r.n_tracks
        tot.extra_failures += r.extra_failures
        tot.n_frames += r.n_frames
        tot.frames_ok += r.frames_ok
        for w in WINDOWS:
            tot.tracks_ok[w] += r.tracks_ok[w]
        if t_n:
            tr_ok += t_rate * t_n
            tr_n += t_n
    tr_rate = tr_ok / tr_n if tr_n else float("nan")
    total = (tr_ok + tot.frames_ok) / (tr_n + tot.n_frames) if tot.n_frames + tr_n else float("nan")
    lines.append(
        f"| Total | {_pct(tr_rate)} | {_pct(tot.frame_rate())} | {_pct(total)} | "
        + " | ".join(_pct(tot.track_rate(w)) for w in WINDOWS)
        + f" | {tot.n_tracks + tot.extra_failures} | {tot.n_frames} |"
    )
    for name in novel:
        if name not in ev.classes:
            continue
        r = ev.classes[name]
        lines.append(
            f"| {name} (never trained: unknown is right) | - | {_pct(r.frame_rate())} | - | "
            + " | ".join(_pct(r.track_rate(w)) for w in WINDOWS)
            + f" | {r.n_tracks + r.extra_failures} | {r.n_frames} |"
        )
    return "\n".join(lines)


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f}%"
