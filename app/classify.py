"""Tool classes per track: the model's decision on features averaged over frames.

A track's class comes from its shape features averaged over every frame in which it
was whole, weighted by the points each saw on the object (``average_frames`` 0, the
default), or over its last ``average_frames`` whole frames as the conveyor paper
(3, 5 or 8), fed to the one-vs-rest SVMs (:mod:`models.classifier`). The whole
transit is the default: the last frames are the object leaving the view, seen from
one side, and a tool whose last views were unlike its teaching was called unknown
(``docs/classification.md``, "Fusion over the whole track"). The class is decided
once, when the track's result is finalised, so what reaches the PLC never flickers.

Boxes: an object the cuboid test calls a box gets class "box" (id 1) unless exactly
one SVM claims it for a trained class. Seen from above, some tools are cuboids (a
U-channel lying open side down is a 400 x 100 x 60 mm block to the camera), and an
operator who taught that tool expects it back; a carton that no SVM claims stays a
box. ``docs/classification.md`` gives how often real boxes keep class box. A track
without features (too small, never whole) is unknown (id 0) with confidence 0.

Kind and class agree by construction: a result with a taught class is of kind
"object" (its track's kind is set so, whatever the cuboid test said of its views), and
a result of kind "box" has class box (id 1): class box is only given to a track of
kind box that no SVM claims. (A result of kind "object" is a taught class or unknown.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from tofcell.app.records import Result
from tofcell.app.tracking import TrackResult
from tofcell.hw.errors import ConfigError
from tofcell.models.classifier import (
    ALL_VIEWS,
    BOX_ID,
    FIRST_TOOL_ID,
    UNKNOWN_ID,
    Decision,
    fuse_features,
    last_views,
)
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model


class TrackClassifier:
    """A loaded model and the averaging window."""

    def __init__(self, model: Model, average_frames: int = ALL_VIEWS) -> None:
        if average_frames < 0:
            raise ConfigError(
                f"average_frames: need >= 0 (0: every whole view), got {average_frames}"
            )
        self.model = model
        self.average_frames = average_frames

    def fused(
        self, features: Sequence[NDArray[np.float64]], points: Sequence[int] = ()
    ) -> NDArray[np.float64]:
        """The track's feature vector: the features of its views that the decision
        fuses (:func:`~tofcell.models.classifier.last_views`: every one, or the last
        ``average_frames``), weighted by their points on the object (``points``, one
        per view; empty: equal weights)."""
        n = self.average_frames
        w = None
        if len(points) == len(features):
            w = np.asarray(last_views(points, n), dtype=np.float64)
        return fuse_features(np.stack(last_views(features, n)), w)

    def classify(
        self,
        features: Sequence[NDArray[np.float64]],
        dims_m: NDArray[np.float64] | None,
        points: Sequence[int] = (),
        single_view: bool = False,
    ) -> Decision:
        """The class of a track from its per-frame features (oldest first) and its
        length, width, height (m; None: no dimension check); ``points``: see
        :meth:`fused`; ``single_view``: ``dims_m`` are one view's own, not the track's
        (evaluation of single frames: :meth:`ToolClassifier.decide`)."""
        if not features:
            return Decision(UNKNOWN_ID, "unknown", 0.0)
        fused = self.fused(features, points)
        return self.model.classifier.decide(fused, dims_m, single_view)[0]

    def for_track(
        self,
        kind: str,
        features: Sequence[NDArray[np.float64]],
        dims_m: NDArray[np.float64] | None,
        box_confidence: float = 1.0,
        points: Sequence[int] = (),
        single_view: bool = False,
    ) -> Decision:
        """A trained class if the SVMs (and the dimension model) say so; else box for
        a box (the cuboid test's kind; confidence ``box_confidence``, e.g. the
        measurement's quality), else unknown."""
        d = self.classify(features, dims_m, points, single_view)
        if d.class_id == UNKNOWN_ID and kind == "box":
            return Decision(BOX_ID, "box", box_confidence)
        return d


class ClassifyStage:
    """The runner's stage after fusion: a class for each finalised track, decided once.

    ``features`` is what the pipeline must compute for it: the classifier's, or those
    given (teaching and benchmarks collect them without a model); None computes none.
    """

    def __init__(
        self, classifier: TrackClassifier | None = None, features: FeatureParams | None = None
    ) -> None:
        self.classifier = classifier
        if features is None and classifier is not None:
            features = classifier.model.features
        self.features = features

    def __call__(self, track: TrackResult) -> Result:
        if self.classifier is None:
            return Result(track)
        d = self.classifier.for_track(
            track.kind,
            track.frame_features,
            np.array([track.length_m, track.width_m, track.height_m]),
            box_confidence=track.quality,
            points=track.frame_points,
        )
        if d.class_id >= FIRST_TOOL_ID and track.kind == "box":
            # a taught tool is never a box, though the cuboid test took its views for
            # one (a U-channel open side down): the kind follows the class
            track = dataclasses.replace(track, kind="object")
        return Result(track, d.class_id, d.class_name, d.confidence)

    def class_names(self) -> dict[int, str] | None:
        """Class names by id, or None without a model."""
        if self.classifier is None:
            return None
        return {i: n for n, i in self.classifier.model.class_ids.items()}
