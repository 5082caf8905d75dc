"""Teaching coverage and the per-track confusion matrix (`tofcell train`, `evaluate`).

A class is taught from whole tracks, each one example of the tool in one pose and
one size. Which poses a class was shown cannot be known on a real cell (the software
does not know the tool's stable poses), so it is read from the data: the class's
tracks are grouped by their fused dimensions (:func:`poses`: single linkage on the
per-axis relative difference), and each group is a *pose seen*. :func:`coverage`
reports, per class, the poses with their number of tracks and the spread of their
sizes, and warns (:class:`~tofcell.app.teach.TeachConfig`) of a class with too few tracks or a pose
with too few examples. On the simulator the recordings carry the objects' poses
(ground truth): :func:`missing_stable_poses` names a stable pose of the shape never
shown.

:func:`track_confusion` is what ``evaluate`` reports per track, decided as the cell
decides (:class:`~tofcell.app.classify.TrackClassifier`): rows the true classes
(never-taught ones included), columns what was reported (each taught class, unknown,
box), with per-class precision and recall and the unknown rate.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tofcell.models.dimensions import poses as dimension_poses

if TYPE_CHECKING:
    from tofcell.app.teach import RecordingTracks, TeachConfig, TrackFeatures
    from tofcell.models.store import Model

#: what the confusion matrix's columns end with, after the taught classes
UNKNOWN, BOX = "unknown", "box"


def poses(ex: NDArray[np.float64], link: float, abs_m: float = 0.0) -> list[NDArray[np.float64]]:
    """Single-linkage groups of the rows of ``ex`` ((n, 3): length, width, height, m):
    two rows are linked when every axis differs by less than ``link`` times the
    smaller of the two plus ``abs_m`` (a measurement tolerance: a thin axis, a plate's
    6 mm, is not split by the noise of its measurement); in the order of their first
    row."""
    return [ex[g] for g in pose_groups(ex, link, abs_m)]


def pose_groups(
    ex: NDArray[np.float64], link: float, abs_m: float = 0.0
) -> list[NDArray[np.int64]]:
    """The row indices of each group of :func:`poses` (the dimension model's grouping,
    :func:`tofcell.models.dimensions.poses`, with this link and tolerance)."""
    return dimension_poses(np.asarray(ex, dtype=np.float64).reshape(-1, 3), link, abs_m)


@dataclass(frozen=True)
class PoseSeen:
    """One group of a class's tracks of similar dimensions."""

    n_tracks: int
    #: per axis (length, width, height), mm
    min_mm: tuple[float, float, float]
    max_mm: tuple[float, float, float]

    @property
    def spread(self) -> tuple[float, float, float]:
        """(max - min) / mean per axis (0 for one track)."""
        return tuple(  # type: ignore[return-value]
            (hi - lo) / ((hi + lo) / 2) if hi + lo > 0 else 0.0
            for lo, hi in zip(self.min_mm, self.max_mm, strict=True)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "tracks": self.n_tracks,
            "min_mm": [round(v, 1) for v in self.min_mm],
            "max_mm": [round(v, 1) for v in self.max_mm],
        }


@dataclass(frozen=True)
class ClassCoverage:
    name: str
    n_tracks: int
    poses: list[PoseSeen]
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        """For the operator: the class's tracks and poses, then its warnings."""
        n = len(self.poses)
        out = [f"{self.name}: {self.n_tracks} whole tracks in {n} pose{'s' * (n != 1)} seen"]
        for i, p in enumerate(self.poses, 1):
            rng = " x ".join(
                f"{lo:.0f}" if round(lo) == round(hi) else f"{lo:.0f}-{hi:.0f}"
                for lo, hi in zip(p.min_mm, p.max_mm, strict=True)
            )
            sp = " / ".join(f"{100 * s:.0f}" for s in p.spread)
            out.append(f"  pose {i}: {p.n_tracks} tracks, {rng} mm, spread {sp} %")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "tracks": self.n_tracks,
            "poses": [p.to_dict() for p in self.poses],
            "warnings": list(self.warnings),
        }


def class_coverage(
    name: str, dims_m: Sequence[tuple[float, float, float]], config: TeachConfig
) -> ClassCoverage:
    """Poses seen and warnings of one class from its whole tracks' fused dimensions."""
    ex = np.asarray(dims_m, dtype=np.float64).reshape(-1, 3)
    seen = [
        PoseSeen(
            len(g),
            tuple(float(v) for v in 1000 * g.min(axis=0)),  # type: ignore[arg-type]
            tuple(float(v) for v in 1000 * g.max(axis=0)),  # type: ignore[arg-type]
        )
        for g in poses(ex, config.pose_link, config.pose_tolerance_m)
    ]
    seen.sort(key=lambda p: -p.n_tracks)
    warnings = []
    if len(ex) < config.min_class_tracks:
        warnings.append(
            f"class {name!r}: taught from {len(ex)} whole tracks, fewer than "
            f"teach.min_class_tracks {config.min_class_tracks}: show it more "
            "objects, in every pose it can lie in"
        )
    for i, p in enumerate(seen, 1):
        if p.n_tracks < config.min_pose_tracks:
            L, W, H = (0.5 * (lo + hi) for lo, hi in zip(p.min_mm, p.max_mm, strict=True))
            warnings.append(
                f"class {name!r}: pose {i} ({L:.0f} x {W:.0f} x {H:.0f} mm) seen in "
                f"{p.n_tracks} tracks, fewer than teach.min_pose_tracks "
                f"{config.min_pose_tracks}: its sizes are not learnt (show it more often "
                "in that pose)"
            )
    return ClassCoverage(name, len(ex), seen, warnings)


def coverage(
    dims_by_class: Mapping[str, Sequence[tuple[float, float, float]]], config: TeachConfig
) -> dict[str, ClassCoverage]:
    """:func:`class_coverage` of every class, in sorted name order."""
    return {n: class_coverage(n, dims_by_class[n], config) for n in sorted(dims_by_class)}


def missing_stable_poses(class_name: str, truth_objects: Iterable[Mapping[str, Any]]) -> list[str]:
    """Warnings for the simulator's stable poses of each shape in ``truth_objects``
    (a recording's ground truth ``objects``) that none of them lies in: only the
    simulator knows a shape's stable poses."""
    from tofcell.hw.sim.shapes import TOOL_SHAPES

    shown: dict[str, set[str]] = {}
    for o in truth_objects:
        shown.setdefault(str(o.get("kind")), set()).add(str(o.get("pose")))
    out = []
    for kind in sorted(shown):
        shape = TOOL_SHAPES.get(kind)
        if shape is None:
            continue
        missing = sorted(set(shape.poses) - shown[kind])
        if missing:
            out.append(
                f"class {class_name!r}: the simulator's {kind} has {len(shape.poses)} stable "
                f"poses; never shown in its recordings: {', '.join(missing)}"
            )
    return out


# -- the confusion matrix of evaluate ------------------------------------------------------


@dataclass(frozen=True)
class Confusion:
    """Tracks by true class (rows) and reported name (columns)."""

    rows: list[str]
    cols: list[str]
    counts: NDArray[np.int64]  # (len(rows), len(cols))
    #: true classes the model never learnt (unknown, or box, is right for them)
    novel: frozenset[str] = frozenset()

    def count(self, truth: str, reported: str) -> int:
        return int(self.counts[self.rows.index(truth), self.cols.index(reported)])

    def recall(self, name: str) -> float:
        """Share of the tracks of taught class ``name`` reported as ``name``."""
        i = self.rows.index(name)
        n = int(self.counts[i].sum())
        return self.count(name, name) / n if n and name in self.cols else float("nan")

    def precision(self, name: str) -> float:
        """Share of the tracks reported as ``name`` that are of class ``name``."""
        j = self.cols.index(name)
        n = int(self.counts[:, j].sum())
        right = self.count(name, name) if name in self.rows else 0
        return right / n if n else float("nan")

    def unknown_rate(self, rows: Iterable[str]) -> float:
        """Share of the tracks of ``rows`` reported unknown."""
        idx = [self.rows.index(r) for r in rows]
        n = int(self.counts[idx].sum())
        return int(self.counts[idx, self.cols.index(UNKNOWN)].sum()) / n if n else float("nan")

    def markdown(self) -> str:
        """The matrix, then per row recall (taught) or the share unknown or box
        (never taught), per taught class precision, and the unknown rates."""
        head = "| true \\ reported | " + " | ".join(self.cols) + " | tracks | recall |"
        lines = [head, "|---" * (len(self.cols) + 3) + "|"]
        for i, r in enumerate(self.rows):
            n = int(self.counts[i].sum())
            if r in self.novel:
                ok = self.count(r, UNKNOWN) + self.count(r, BOX)
                rec = f"{_pct(ok / n if n else float('nan'))} unknown or box"
                label = f"{r} (never taught)"
            else:
                rec, label = _pct(self.recall(r)), r
            cells = " | ".join(str(int(v)) for v in self.counts[i])
            lines.append(f"| {label} | {cells} | {n} | {rec} |")
        taught = [c for c in self.cols if c not in (UNKNOWN, BOX)]
        lines.append(
            "| precision | "
            + " | ".join(_pct(self.precision(c)) if c in taught else "-" for c in self.cols)
            + " | | |"
        )
        rows_t = [r for r in self.rows if r not in self.novel]
        rows_n = [r for r in self.rows if r in self.novel]
        rates = [f"taught classes {_pct(self.unknown_rate(rows_t))}"] if rows_t else []
        if rows_n:
            rates.append(f"never-taught classes {_pct(self.unknown_rate(rows_n))}")
        lines.append("")
        lines.append("reported unknown: " + ", ".join(rates))
        return "\n".join(lines)


def track_confusion(
    rows: Sequence[str], taught: Sequence[str], reported: Iterable[tuple[str, str]]
) -> Confusion:
    """The matrix of (true class, reported name) pairs: rows ``rows`` (the true
    classes, in order), columns ``taught`` then unknown and box; a true class not in
    ``taught`` is never-taught."""
    cols = [*taught, UNKNOWN, BOX]
    counts = np.zeros((len(rows), len(cols)), dtype=np.int64)
    for truth, got in reported:
        counts[rows.index(truth), cols.index(got)] += 1
    return Confusion(list(rows), cols, counts, frozenset(set(rows) - set(taught)))


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f}%"


#: the per-track confusion matrix's figure in ``evaluate --out-dir``
TRACK_CONFUSION_PNG = "confusion_tracks.png"


def coverage_of(
    taught: Sequence[TrackFeatures], sources: Sequence[RecordingTracks], config: TeachConfig
) -> dict[str, ClassCoverage]:
    """The coverage of every class of the whole tracks ``taught``, with the warnings
    of the simulator's stable poses never shown where ``sources`` carry its ground
    truth."""
    dims: dict[str, list[tuple[float, float, float]]] = {}
    for t in taught:
        dims.setdefault(t.class_name, []).append(t.track_dims)
    out = coverage(dims, config)
    truth: dict[str, list[Mapping[str, Any]]] = {}
    for rt in sources:
        if rt.truth is not None and isinstance(rt.truth.get("objects"), list):
            truth.setdefault(rt.rec.class_name, []).extend(rt.truth["objects"])
    for name, objects in truth.items():
        if name in out:
            out[name].warnings.extend(missing_stable_poses(name, objects))
    return out


def confusion_of_tracks(model: Model, tracks: Sequence[TrackFeatures], window: int) -> Confusion:
    """Each track decided as the cell decides it (the features of its whole frames,
    or of its last ``window`` (``classify.average_frames``), weighted by their points
    on the object, :meth:`TrackClassifier.for_track`: a box no SVM claims is a box, a
    track without a whole view unknown), against its true class."""
    from tofcell.app.classify import TrackClassifier

    tc = TrackClassifier(model, window)
    rows = sorted({t.class_name for t in tracks})
    taught = list(model.classifier.class_names)
    rows = [r for r in taught if r in rows] + [r for r in rows if r not in taught]
    pairs = [
        (
            t.class_name,
            tc.for_track(t.kind, t.features, np.array(t.track_dims), points=t.points).class_name,
        )
        for t in tracks
    ]
    return track_confusion(rows, taught, pairs)
