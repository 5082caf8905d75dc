"""Tool classes per track: the model's decision on features averaged over frames.

As the conveyor paper, a track's class comes from its shape features averaged over
its last ``average_frames`` whole frames (3, 5 or 8 in the paper), fed to the
one-vs-rest SVMs (:mod:`models.classifier`). The class is decided once, when the
track's result is finalised, so what reaches the PLC never flickers.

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
from tofcell.models.classifier import BOX_ID, FIRST_TOOL_ID, UNKNOWN_ID, Decision, fuse_features
from tofcell.models.features import FeatureParams
from tofcell.models.store import Model


class TrackClassifier:
    """A loaded model and the averaging window."""

    def __init__(self, model: Model, average_frames: int) -> None:
        if average_frames < 1:
            raise ConfigError(f"average_frames: need >= 1, got {average_frames}")
        self.model = model
        self.average_frames = average_frames

    def fused(
        self, features: Sequence[NDArray[np.float64]], points: Sequence[int] = ()
    ) -> NDArray[np.float64]:
        """The track's feature vector: its last ``average_frames`` views' features,
        weighted by their points on the object (``points``, one per view; empty: equal
        weights)."""
        n = self.average_frames
        w = np.asarray(points[-n:], dtype=np.float64) if len(points) == len(features) else None
        return fuse_features(np.stack(features[-n:]), w)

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
