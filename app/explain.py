"""``tofcell replay --result-id N --explain PNG``: how one result came about.

While a jump replays, :class:`ExplainSink` takes, at every frame, each open track's
view of that frame (its detection: whole or cut at the edge of the view, its length,
width, height) and the track's fused values so far (``tracking.fuse`` of the views up
to that frame, as the result would be were the track to end there). At the end
:func:`explain_text` gives the table of the result's track, frame by frame, and its
class scores (the SVMs' decision values of the mean of the features the class was
averaged over, per class: the class is the one positive score, docs/classification.md),
and :func:`explain_png` draws the track's footprints in the belt plane (whole views
green, cut ones orange, the last one thick) and its heights over time (each view's,
and the fused one).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tofcell.app.records import FrameReport, Result
from tofcell.app.sinks.base import Sink
from tofcell.app.tracking import Track, Tracker, footprint_of, fuse
from tofcell.models.classifier import views_text


@dataclass(frozen=True)
class ViewRow:
    """One frame of a track."""

    counter: int
    device_ns: int
    whole: bool
    #: the view's length, width, height (mm) and the fused ones so far
    view_mm: tuple[float, float, float]
    fused_mm: tuple[float, float, float]
    footprint_m: np.ndarray
    has_features: bool


class ExplainSink(Sink):
    """Collects every open track's views, frame by frame (the jump's replay only)."""

    name = "explain"
    wants_frames = True

    def __init__(self, tracker: Tracker | None = None) -> None:
        #: the replay's tracker (set by :func:`~tofcell.app.offline.replay_run`)
        self.tracker = tracker or Tracker()
        self.rows: dict[int, list[ViewRow]] = {}
        self.results: list[Result] = []

    def frame(self, report: FrameReport) -> None:
        t_ns = report.frame.device_ns
        for tr in self.tracker.tracks:
            if tr.finalised or not tr.all or not tr.times_ns or tr.times_ns[-1] != t_ns:
                continue
            m = tr.all[-1]
            self.rows.setdefault(tr.track_id, []).append(
                ViewRow(
                    report.frame.counter,
                    t_ns,
                    not m.truncated,
                    (m.length_m * 1e3, m.width_m * 1e3, m.height_m * 1e3),
                    _fused_mm(tr, self.tracker),
                    footprint_of(m),
                    m.features is not None,
                )
            )

    def result(self, result: Result) -> None:
        self.results.append(result)


def _fused_mm(tr: Track, tracker: Tracker) -> tuple[float, float, float]:
    s = tr.speed_m_s()
    try:
        r = fuse(tr, s if s is not None else tracker.speed_m_s, tracker.speed_m_s)
    except (ValueError, IndexError, ZeroDivisionError):
        return (float("nan"),) * 3
    return (r.length_m * 1e3, r.width_m * 1e3, r.height_m * 1e3)


def class_scores(result: Result, classifier: Any) -> list[tuple[str, float]]:
    """Per class, the SVM's decision value of the features the track's class was
    decided from (every whole frame, or the last ``average_frames``, weighted by their
    points on the object: :meth:`TrackClassifier.fused`)."""
    feats = result.track.frame_features
    if classifier is None or not feats:
        return []
    mean = classifier.fused(feats, result.track.frame_points)
    values = classifier.model.classifier.decision_values(mean)[0]
    names = classifier.model.classifier.class_names
    return [(n, float(v)) for n, v in zip(names, values, strict=True)]


def explain_text(
    rows: list[ViewRow], result: Result, scores: list[tuple[str, float]], average_frames: int
) -> str:
    """The table of a track's frames and its class scores."""
    t0 = rows[0].device_ns if rows else 0
    lines = [
        f"track {result.track.track_id}: {len(rows)} frames, "
        f"{sum(r.whole for r in rows)} whole views",
        "  frame      t_s  view   L_mm    W_mm    H_mm  | fused L_mm  W_mm    H_mm",
    ]
    for r in rows:
        v, f = r.view_mm, r.fused_mm
        lines.append(
            f"  {r.counter:5d} {(r.device_ns - t0) / 1e9:8.3f}  {'whole' if r.whole else 'cut  '}"
            f" {v[0]:7.1f} {v[1]:7.1f} {v[2]:7.1f} | {f[0]:7.1f} {f[1]:7.1f} {f[2]:7.1f}"
        )
    d = result.to_dict()
    lines.append(
        f"result: {d.get('kind')} {d['length_mm']} x {d['width_mm']} x {d['height_mm']} mm"
        + (
            f", class {d['class_name']} ({d['class_id']}, confidence {d['confidence']})"
            if "class_id" in d
            else ""
        )
    )
    if scores:
        lines.append(
            f"class scores (SVM decision values, features of {views_text(average_frames)} "
            "weighted by their points; the class is the one positive):"
        )
        lines += [f"  {n:<20s} {v:+.3f}" for n, v in scores]
    else:
        lines.append("class scores: none (no model, or no whole frame with features)")
    return "\n".join(lines) + "\n"


def explain_png(rows: list[ViewRow], path: Path, title: str) -> None:
    """Footprints in the belt plane (left) and heights over time (right), as a PNG
    (opencv)."""
    import cv2

    from tofcell.hw.files import write_bytes

    h, w = 480, 960
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    # left: footprints, x along the belt to the right
    pts = np.concatenate([r.footprint_m for r in rows]) if rows else np.zeros((1, 2))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    box = (10, 40, w // 2 - 20, h - 50)  # x0, y0, width, height (px)
    scale = min(box[2] / max(hi[0] - lo[0], 1e-3), box[3] / max(hi[1] - lo[1], 1e-3))

    def px(p: np.ndarray) -> np.ndarray:
        x = box[0] + (p[:, 0] - lo[0]) * scale
        y = box[1] + box[3] - (p[:, 1] - lo[1]) * scale
        return np.stack([x, y], axis=1).astype(np.int32)

    for i, r in enumerate(rows):
        colour = (40, 170, 40) if r.whole else (0, 140, 255)
        cv2.polylines(img, [px(r.footprint_m)], True, colour, 3 if i == len(rows) - 1 else 1)
    cv2.putText(img, "footprints (belt plane)", (box[0], h - 15), 0, 0.45, (0, 0, 0), 1)
    # right: heights over time
    gx0, gy0, gw, gh = w // 2 + 40, 40, w // 2 - 60, h - 90
    cv2.rectangle(img, (gx0, gy0), (gx0 + gw, gy0 + gh), (0, 0, 0), 1)
    if rows:
        t = np.array([(r.device_ns - rows[0].device_ns) / 1e9 for r in rows])
        view = np.array([r.view_mm[2] for r in rows])
        fused = np.array([r.fused_mm[2] for r in rows])
        vals = np.concatenate([view, fused[np.isfinite(fused)]])
        hmin, hmax = float(vals.min()) - 5, float(vals.max()) + 5
        tmax = max(float(t[-1]), 1e-3)

        def gp(ti: float, hv: float) -> tuple[int, int]:
            return int(gx0 + ti / tmax * gw), int(gy0 + gh - (hv - hmin) / (hmax - hmin) * gh)

        for i, r in enumerate(rows):
            c = (40, 170, 40) if r.whole else (0, 140, 255)
            cv2.circle(img, gp(t[i], view[i]), 3, c, -1)
        line = [gp(ti, fv) for ti, fv in zip(t, fused, strict=True) if np.isfinite(fv)]
        if len(line) > 1:
            cv2.polylines(img, [np.array(line, np.int32)], False, (200, 0, 0), 2)
        cv2.putText(img, f"{hmax:.0f} mm", (gx0 - 38, gy0 + 10), 0, 0.35, (0, 0, 0), 1)
        cv2.putText(img, f"{hmin:.0f} mm", (gx0 - 38, gy0 + gh), 0, 0.35, (0, 0, 0), 1)
        cv2.putText(img, f"{tmax:.2f} s", (gx0 + gw - 40, gy0 + gh + 15), 0, 0.35, (0, 0, 0), 1)
    cv2.putText(
        img, "height: views (dots: green whole, orange cut), fused (blue)", (gx0, h - 15), 0,
        0.45, (0, 0, 0), 1,
    )  # fmt: skip
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    write_bytes(path, buf.tobytes())
