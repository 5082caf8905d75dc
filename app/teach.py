"""Teach by example: train the tool classifier on recordings, one class each, and
evaluate a model in the layout of the conveyor paper's Table 2.

Every object tracked in a recording given as ``NAME=REC.mcap`` belongs to class
NAME: an operator runs each tool type through the cell, in several orientations,
and records it. A track's features are those of the frames in which it was whole.
Training uses every ``frame_step``-th of them (neighbouring frames are nearly the
same sample) and groups them by track for the cross-validation; evaluation uses
all of them.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tofcell.app.classify import ClassifyStage, TrackClassifier
from tofcell.app.offline import track_recording
from tofcell.app.progress import Progress
from tofcell.app.tracking import TrackerConfig, TrackResult
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.errors import ConfigError
from tofcell.models.classifier import C_GRID, GAMMA_GRID, ToolClassifier, train
from tofcell.models.errors import ModelError
from tofcell.models.laplacian import FeatureParams
from tofcell.models.store import Model

#: averaging windows of the paper's Table 2 (frames)
WINDOWS = (3, 5, 8)
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]{0,39}$")


@dataclass(frozen=True)
class LabelledRecording:
    class_name: str
    path: Path


def parse_class_args(items: Sequence[str]) -> list[LabelledRecording]:
    """``NAME=REC.mcap`` arguments; the names are checked, the files must exist."""
    out = []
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
        out.append(LabelledRecording(name, p))
    if not out:
        raise ConfigError("no --class NAME=RECORDING.mcap given")
    return out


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


def tracks_from_results(
    class_name: str, source: str, results: Sequence[TrackResult]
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
        )
        for r in results
    ]


def tracks_of_recording(
    rec: LabelledRecording,
    cal: BeltCalibration,
    params: FeatureParams,
    tracker_config: TrackerConfig | None = None,
) -> list[TrackFeatures]:
    """Replay a recording with feature computation; its tracks, labelled."""
    results = track_recording(
        rec.path,
        cal,
        ClassifyStage(features=params),
        tracker_config=tracker_config,
        label=f"features {rec.class_name}",
    )
    return tracks_from_results(rec.class_name, str(rec.path), [r.track for r in results])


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


def train_from_tracks(
    tracks: Sequence[TrackFeatures],
    classes: Sequence[str],
    seed: int = 0,
    frame_step: int = 3,
    folds: int = 5,
    grids: tuple[tuple[float, ...], tuple[float, ...]] | None = None,
    dimension_check: bool = True,
) -> ToolClassifier:
    """Train on labelled tracks; refuses (ModelError) a class without usable tracks.
    ``dimension_check``: keep the tracks' dimensions as examples (see
    :mod:`models.classifier`); False gives the paper's rule alone."""
    require_two_classes(classes)
    for name in classes:
        if not any(t.class_name == name and t.features for t in tracks):
            raise ModelError(
                f"class {name!r}: no object with shape features tracked in its "
                "recordings: nothing to learn from"
            )
    x, labels, groups, dims = training_rows(tracks, frame_step)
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
    )
    bar.close()
    per_class = {}
    pred = clf.predict_ids(x, dims if dimension_check else None)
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
    #: window -> tracks classified right from the average of their last N frames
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
            got = single.for_track(t.kind, [f], np.array(d)).class_name
            conf[t.class_name][got] = conf[t.class_name].get(got, 0) + 1
            r.frames_ok += got in right
        r.n_frames += len(t.features)
        td = np.array(t.track_dims)
        for w, tc in per_window.items():
            r.tracks_ok[w] += tc.for_track(t.kind, t.features, td).class_name in right
    return Evaluation(rep, conf, feats)


def table2(model: Model, ev: Evaluation, novel: Sequence[str] = ()) -> str:
    """The paper's Table 2 layout: success per class for train (the model's own
    training rows), test (single frames here), total, and per track with 3/5/8-frame
    averaging. Classes in ``novel`` are shapes the model never learnt (evaluated with
    the same ``novel``): their rows, after the total, give the share reported as
    unknown."""
    info = model.classifier.info
    train_pc = info.get("train_success_per_class", {})
    train_n = info.get("train_rows_per_class", {})
    assert isinstance(train_pc, dict) and isinstance(train_n, dict)
    lines = [
        "| Class | Success Rate (Train) | Success Rate (Test) | Success Rate (Total) "
        "| Success Rate (av 3) | Success Rate (av 5) | Success Rate (av 8) | tracks | frames |",
        "|---|---|---|---|---|---|---|---|---|",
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
