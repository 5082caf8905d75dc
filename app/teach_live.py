"""Teaching at the cell: ``tofcell teach`` records the next objects of one class that
pass, and ``tofcell train --session DIR`` teaches them.

The cell's own pipeline runs live (:func:`tofcell.app.cell.run`: the camera, the
calibration, the runner and its classify stage, with the shape features on and no
model). Each finalised track is judged as ``train`` judges a class recording's
tracks (:func:`tofcell.app.teach.judge_tracks`: belt transit, the class's median
time seen and top area) together with the examples accepted so far, all with the
current estimate of the belt transit (:func:`settle`), and either accepted or
refused with the rule's reason; an example accepted earlier that the rule now
refuses is dropped, with its reason. A track without a whole view (no shape
features) is refused too. The session saves its examples with that transit, so
``train --session`` judges them as the session last did. The session stops when it
has ``count`` accepted examples, at SIGINT/SIGTERM (what was accepted is kept), at its
duration or when the camera's stream ends.

A session is a folder (:data:`SESSION_JSON`, :data:`SESSION_NPZ`,
:data:`SESSION_CALIBRATION`, and ``log/`` with the session's MCAP log if asked for),
rewritten after every example accepted or dropped, through :mod:`tofcell.hw.files` (each file
replaced only by a complete new one): a session cut short keeps what it accepted.
The arrays are written and read with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import io
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tofcell.app.records import Result, RunContext, Stats
from tofcell.app.runner import Runner
from tofcell.app.sinks.base import Sink
from tofcell.app.teach import (
    LabelledRecording,
    RecordingTracks,
    TeachConfig,
    TrackFeatures,
    _fps,
    belt_speed_m_s,
    belt_transit_s,
    judge_tracks,
    tracks_from_results,
    view_length_m,
    view_points,
)
from tofcell.app.tracking import TrackerConfig, TrackResult
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.files import read_input, write_all
from tofcell.models.errors import ModelError
from tofcell.models.features import FeatureParams
from tofcell.models.store import software_version

log = logging.getLogger("tofcell.teach")

SESSION_FORMAT = "tofcell-teach-session"
SESSION_VERSION = 1
SESSION_JSON = "session.json"
SESSION_NPZ = "tracks.npz"
#: the calibration the session ran with (the file given, or the one made at its start)
SESSION_CALIBRATION = "calibration.json"


#: ``stopped_by`` of a session that ended before its count (the runner does not say
#: which of these it was)
STOPPED_OTHERWISE = "a signal, --duration or the end of the stream"


def calibration_sha256(data: bytes) -> str:
    """The digest a session and ``train`` compare: SHA-256 of the calibration file."""
    return hashlib.sha256(data).hexdigest()


@dataclass
class Verdict:
    track: TrackFeatures
    #: "" accepted, else why it was refused
    why: str
    #: accepted when taken, refused later (see :func:`settle`)
    dropped: bool = False


class TeachSession:
    """The examples of one class taken from a live run, and the session folder."""

    def __init__(
        self,
        class_name: str,
        camera_uri: str,
        count: int,
        out_dir: Path,
        params: FeatureParams,
        teach: TeachConfig,
        tracker: TrackerConfig,
        write: Callable[[str], object],
        calibration_bytes: bytes | None = None,
    ) -> None:
        self.class_name = class_name
        self.camera_uri = camera_uri
        self.count = count
        self.out_dir = out_dir
        self.params = params
        self.teach = teach
        self.tracker = tracker
        self.write = write
        #: the calibration file's bytes (None until the run has one: made at its start)
        self.calibration_bytes = calibration_bytes
        self.cal: BeltCalibration | None = None
        self.results: list[TrackResult] = []
        self.verdicts: list[Verdict] = []
        self.runner: Runner | None = None
        self.stopped_by = ""
        self.ignored_after_count = 0

    @property
    def accepted(self) -> list[TrackFeatures]:
        return [v.track for v in self.verdicts if not v.why]

    @property
    def refused(self) -> list[Verdict]:
        return [v for v in self.verdicts if v.why]

    @property
    def full(self) -> bool:
        return len(self.accepted) >= self.count

    # -- from the run ----------------------------------------------------------------
    def on_runner(self, runner: Runner) -> None:
        self.runner = runner

    def opened(self, context: RunContext) -> None:
        self.cal = context.calibration
        if self.calibration_bytes is None and self.cal is not None:
            self.calibration_bytes = self.cal.to_json_bytes()
        self.write(
            f"teaching {self.class_name!r} from {self.camera_uri}: put {self.count} "
            f"object{'s' * (self.count != 1)} on the belt, apart, in every pose it can lie in\n"
        )

    def take(self, track: TrackResult) -> Verdict | None:
        """Judge one finalised track (None: the session had its examples already).

        The new track is judged with the examples accepted so far, all with the
        current estimate of the belt transit, by :func:`settle`: an example the rule
        now refuses (a partial view accepted early, when it was the yardstick) is
        dropped and printed with the reason. The folder is rewritten when the
        examples changed, with each track's transit the current one: what is saved is
        what ``train --session`` accepts as it stands."""
        if self.full:
            self.ignored_after_count += 1
            return None
        assert self.cal is not None
        self.results.append(track)
        transit = self.transit_s()
        new = tracks_from_results(self.class_name, str(self.out_dir), [track], transit)[0]
        kept = [v for v in self.verdicts if not v.why]
        dropped: list[Verdict] = []
        if not new.features:
            v = Verdict(new, "no whole view: no frame with shape features")
        else:
            tracks, why = settle([*(k.track for k in kept), new], transit, self.teach)
            for k, t, w in zip(kept, tracks, why, strict=False):
                k.track = t
                if w:
                    k.why, k.dropped = w, True
                    dropped.append(k)
            v = Verdict(tracks[-1], why[-1])
        self.verdicts.append(v)
        if v.why:
            self.write(f"refused: {_what(v.track)}: {v.why}\n")
        else:
            self.write(f"accepted {len(self.accepted)}/{self.count}: {_what(v.track)}\n")
        for k in dropped:
            self.write(
                f"dropped (now {len(self.accepted)}/{self.count}): {_what(k.track)}: {k.why}\n"
            )
        if dropped or not v.why:
            self.save()
        if self.full:
            self.stopped_by = "count"
            if self.runner is not None:
                self.runner.stop()
        return v

    def transit_s(self) -> float:
        """The current estimate of the belt transit (from every track so far)."""
        assert self.cal is not None
        return belt_transit_s(self.cal, belt_speed_m_s(self.results, self.tracker))

    # -- the folder --------------------------------------------------------------------
    def save(self) -> None:
        """Write the session folder (every file replaced only by a complete new one)."""
        arrays = session_arrays(self.accepted, self.params.n_features)
        buf = io.BytesIO()
        np.savez(buf, allow_pickle=False, **arrays)
        blob = buf.getvalue()
        cal_bytes = self.calibration_bytes or b""
        speed = belt_speed_m_s(self.results, self.tracker) if self.results else math.nan
        meta = {
            "format": SESSION_FORMAT,
            "version": SESSION_VERSION,
            "class": self.class_name,
            "camera": self.camera_uri,
            "calibration_sha256": calibration_sha256(cal_bytes),
            "features": {
                "version": self.params.version,
                "digest": self.params.digest(),
                "params": self.params.to_dict(),
            },
            "counts": {
                "asked": self.count,
                "accepted": len(self.accepted),
                "refused": len(self.refused),
            },
            "refused": [
                {
                    "track_id": v.track.track_id,
                    "frames": v.track.n_frames,
                    "seen_s": round(v.track.seen_s, 3),
                    "dims_mm": [round(1000 * d, 1) for d in v.track.track_dims],
                    "why": v.why,
                    "dropped": v.dropped,
                }
                for v in self.refused
            ],
            "belt_speed_m_s": None if math.isnan(speed) else round(speed, 4),
            "view_length_m": round(view_length_m(self.cal), 4) if self.cal else None,
            "fps": round(_fps(self.results, None), 3) if self.results else None,
            "stopped_by": self.stopped_by or "running",
            "software_version": software_version(),
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "tracks_sha256": hashlib.sha256(blob).hexdigest(),
        }
        text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_all(
            [
                (self.out_dir / SESSION_NPZ, blob),
                (self.out_dir / SESSION_CALIBRATION, cal_bytes),
                (self.out_dir / SESSION_JSON, text.encode()),
            ]
        )

    def summary(self) -> str:
        return (
            f"session {self.out_dir}: {len(self.accepted)} of {self.count} examples of "
            f"{self.class_name!r} accepted, {len(self.refused)} refused"
            f" (stopped by: {self.stopped_by or STOPPED_OTHERWISE})"
        )


def settle(
    tracks: Sequence[TrackFeatures], transit_s: float, config: TeachConfig
) -> tuple[list[TrackFeatures], list[str]]:
    """The tracks with the belt transit ``transit_s``, and why each is refused (``""``
    kept): :func:`tofcell.app.teach.judge_tracks` over the tracks still kept, again
    after each refusal (the class's medians move when a track leaves them) until it
    refuses none. What it keeps, judged alone by ``judge_tracks`` as ``train`` judges a
    session, is all kept; the order of the tracks does not matter."""
    timed = _retimed(tracks, transit_s)
    why = [""] * len(timed)
    while True:
        live = [i for i, w in enumerate(why) if not w]
        verdicts = judge_tracks([timed[i] for i in live], config)
        if not any(verdicts):
            return timed, why
        for i, w in zip(live, verdicts, strict=True):
            why[i] = w


def _retimed(tracks: Sequence[TrackFeatures], transit_s: float) -> list[TrackFeatures]:
    """The tracks with the current estimate of the belt transit."""
    return [dataclasses.replace(t, transit_s=transit_s) for t in tracks]


def _what(t: TrackFeatures) -> str:
    L, W, H = (1000 * d for d in t.track_dims)
    return (
        f"track {t.track_id}, {t.n_frames} frames ({len(t.features)} with features), "
        f"{t.seen_s:.2f} s, {L:.0f} x {W:.0f} x {H:.0f} mm"
    )


class TeachSink(Sink):
    """The runner's results into a :class:`TeachSession` (in the loop's thread: the
    runner stops after the frame in hand when the session is full)."""

    name = "teach"

    def __init__(self, session: TeachSession) -> None:
        self.session = session

    def open(self, context: RunContext) -> None:
        self.session.opened(context)

    def result(self, result: Result) -> None:
        self.session.take(result.track)

    def end(self, stats: Stats) -> None:
        if not self.session.stopped_by:
            self.session.stopped_by = STOPPED_OTHERWISE


def session_arrays(tracks: Sequence[TrackFeatures], n_features: int) -> dict[str, np.ndarray]:
    """The arrays of a session's tracks: per frame with features (``features``,
    ``frame_dims_m``, ``frame_points``: the view's points on the object, the fusion's
    weight), per track (``offsets`` into them, ids, fused dimensions, frames
    seen, seconds seen, belt transit, box or not)."""
    feats = [f for t in tracks for f in t.features]
    dims = [d for t in tracks for d in t.dims]
    return {
        "features": np.asarray(feats, dtype=np.float64).reshape(-1, n_features),
        "frame_dims_m": np.asarray(dims, dtype=np.float64).reshape(-1, 3),
        "frame_points": np.asarray(
            [p for t in tracks for p in view_points(t)], dtype=np.int64
        ).reshape(-1),
        "offsets": np.cumsum([0, *(len(t.features) for t in tracks)]).astype(np.int64),
        "track_id": np.array([t.track_id for t in tracks], dtype=np.int64),
        "track_dims_m": np.array([t.track_dims for t in tracks], dtype=np.float64).reshape(-1, 3),
        "n_frames": np.array([t.n_frames for t in tracks], dtype=np.int64),
        "seen_s": np.array([t.seen_s for t in tracks], dtype=np.float64),
        "transit_s": np.array([t.transit_s for t in tracks], dtype=np.float64),
        "is_box": np.array([t.kind == "box" for t in tracks], dtype=np.bool_),
    }


# -- train --session -----------------------------------------------------------------


def load_session(
    folder: Path, params: FeatureParams, calibration_bytes: bytes, calibration_name: str
) -> RecordingTracks:
    """A session folder as the tracks of one labelled source, for ``train``. Refused
    (ModelError, one line naming the folder) when it is no session, when its features
    are not those ``train`` computes (version or parameters) or when it ran with another
    calibration than ``calibration_bytes``."""
    meta_path = folder / SESSION_JSON
    try:
        meta = json.loads(read_input(meta_path, "the teaching session"))
    except ValueError as e:
        raise ModelError(f"{meta_path}: not JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != SESSION_FORMAT:
        raise ModelError(f"{meta_path}: not a teaching session (field 'format')")
    if meta.get("version") != SESSION_VERSION:
        raise ModelError(
            f"{meta_path}: session version {meta.get('version')!r}, this software reads "
            f"{SESSION_VERSION}"
        )
    feat = meta.get("features") or {}
    if feat.get("version") != params.version or feat.get("digest") != params.digest():
        raise ModelError(
            f"--session {folder}: recorded with features version {feat.get('version')!r} "
            f"digest {feat.get('digest')!r}, train computes version {params.version} digest "
            f"{params.digest()} (--features and --with-dimensions as at the session?): not taught"
        )
    if meta.get("calibration_sha256") != calibration_sha256(calibration_bytes):
        raise ModelError(
            f"--session {folder}: recorded with another calibration than {calibration_name} "
            f"(its own is {folder / SESSION_CALIBRATION}): not taught"
        )
    name = meta.get("class")
    if not isinstance(name, str):
        raise ModelError(f"{meta_path}: field 'class' missing")
    npz = folder / SESSION_NPZ
    blob = read_input(npz, "the session's tracks")
    if hashlib.sha256(blob).hexdigest() != meta.get("tracks_sha256"):
        raise ModelError(f"{npz}: SHA-256 does not match field 'tracks_sha256' of {SESSION_JSON}")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            a = {k: np.asarray(z[k]) for k in z.files}
        tracks = _tracks(a, name, str(folder), params.n_features)
    except (ValueError, OSError, KeyError, IndexError) as e:
        raise ModelError(f"{npz}: not readable ({e})") from None
    speed = meta.get("belt_speed_m_s")
    view = meta.get("view_length_m")
    transit = float(np.median(a["transit_s"])) if len(tracks) else math.nan
    fps = meta.get("fps")
    return RecordingTracks(
        LabelledRecording(name, folder),
        tracks,
        float(speed) if isinstance(speed, (int, float)) else math.nan,
        float(view) if isinstance(view, (int, float)) else math.nan,
        transit,
        float(fps) if isinstance(fps, (int, float)) else math.nan,
        0,
    )


def _tracks(a: dict[str, Any], name: str, source: str, n_features: int) -> list[TrackFeatures]:
    off = a["offsets"]
    feats, fdims = a["features"], a["frame_dims_m"]
    if feats.ndim != 2 or feats.shape[1] != n_features or fdims.shape != (feats.shape[0], 3):
        raise ValueError(f"features are not (n, {n_features}) with (n, 3) dimensions")
    # a session written before the fusion weighed views has none: every view weighs
    # the same (TrackFeatures.points empty), and nothing it accepted is lost
    points = a.get("frame_points")
    if points is not None and (points.shape != (feats.shape[0],) or np.any(points < 1)):
        raise ValueError("frame_points: not one positive count per view with features")
    n = len(a["track_id"])
    if (
        off.shape != (n + 1,)
        or off[0] != 0
        or off[-1] != feats.shape[0]
        or np.any(np.diff(off) < 0)
    ):
        raise ValueError("offsets do not fit the features")
    if not np.all(np.isfinite(feats)):
        raise ValueError("features hold values that are not finite")
    out = []
    for i in range(n):
        lo, hi = int(off[i]), int(off[i + 1])
        out.append(
            TrackFeatures(
                name,
                source,
                int(a["track_id"][i]),
                "box" if bool(a["is_box"][i]) else "object",
                [feats[j].astype(np.float64) for j in range(lo, hi)],
                [tuple(float(v) for v in fdims[j]) for j in range(lo, hi)],  # type: ignore[misc]
                tuple(float(v) for v in a["track_dims_m"][i]),  # type: ignore[arg-type]
                int(a["n_frames"][i]),
                float(a["seen_s"][i]),
                float(a["transit_s"][i]),
                points=[] if points is None else [int(p) for p in points[lo:hi]],
            )
        )
    return out
