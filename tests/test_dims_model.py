"""The per-class dimension model, calibrated scores and fusion over a track (issue 21)."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from tofcell.app.classify import TrackClassifier
from tofcell.app.config import ClassifySection
from tofcell.models.calibration import platt_apply, platt_fit, reliability
from tofcell.models.classifier import ALL_VIEWS, fuse_features, last_views, train
from tofcell.models.dimensions import _ranges, edge_margin, fit_dims_model, pooled_half_width
from tofcell.models.errors import ModelError
from tofcell.models.features import FeatureParams
from tofcell.models.store import ARRAYS, META, Model, load_model, save_model

#: a tool in two stable poses (length, width, height in m), and two other classes
PANEL = {"face_up": (0.36, 0.26, 0.04), "on_edge": (0.36, 0.04, 0.26)}
OTHERS = {"helmet": (0.28, 0.22, 0.16), "rod": (0.50, 0.03, 0.03)}


def family(nominal: tuple[float, ...], n: int, rng: np.random.Generator) -> np.ndarray:
    """n members of a +-15 % family (each axis drawn apart), measured with 1.5 mm noise:
    what a class's taught tracks measure."""
    s = rng.uniform(0.85, 1.15, size=(n, 3))
    return np.asarray(nominal) * s + rng.normal(0, 0.0015, size=(n, 3))


def taught(
    seed: int = 0, n_per_pose: int = 6
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """Feature rows (5 per track, well apart per class), labels, groups, track dims."""
    rng = np.random.default_rng(seed)
    centres = {"panel": (0.0, 0.0), "helmet": (4.0, 0.0), "rod": (0.0, 4.0)}
    sizes = {"panel": list(PANEL.values()), "helmet": [OTHERS["helmet"]], "rod": [OTHERS["rod"]]}
    x, y, g, d = [], [], [], []
    track = 0
    for name, noms in sizes.items():
        for nom in noms:
            for dims in family(nom, n_per_pose, rng):
                x.append(rng.normal(centres[name], 0.3, size=(5, 2)))
                y += [name] * 5
                g += [track] * 5
                d += [dims] * 5
                track += 1
    return np.concatenate(x), y, np.asarray(g), np.asarray(d)


@pytest.fixture(scope="module")
def model() -> tuple[object, np.ndarray]:
    x, y, g, d = taught()
    clf = train(x, y, g, d, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.5,), group_dims_m=d)
    return clf, x[0]  # a feature row of the panel


def test_a_class_taught_at_15_percent_is_recognised_at_its_extremes_and_refused_20_outside(
    model: tuple[object, np.ndarray],
) -> None:
    clf, row = model
    for pose, nom in PANEL.items():
        n = np.asarray(nom)
        for corner in ([0.85] * 3, [1.15] * 3, [0.85, 1.15, 1.0], [1.15, 0.85, 1.15]):
            got = clf.decide(row, n * np.asarray(corner))[0]  # type: ignore[attr-defined]
            assert got.class_name == "panel", (pose, corner)
        # 20 % beyond the family's ends on one axis, the others in the family
        for axis in range(3):
            for f in (1.15 * 1.2, 0.85 * 0.8):
                s = np.ones(3)
                s[axis] = f
                got = clf.decide(row, n * s)[0]  # type: ignore[attr-defined]
                assert got.class_name == "unknown", (pose, axis, f)
    # and the panel's shape at the size of neither pose (its length and height alike)
    assert clf.decide(row, np.array([0.36, 0.26, 0.26]))[0].class_name == "unknown"  # type: ignore[attr-defined]


def test_over_random_teaching_draws_the_family_is_kept_and_20_percent_outside_refused() -> None:
    """The same checks over 20 teaching draws of 6 tracks per pose (dimension model
    alone): 6 draws cannot pin a family's ends, so a share: measured 153 of 160
    corners kept, 230 of 240 20 %-outside sizes refused (with the margin of
    leave-one-track-out alone, before the ranges were widened for the family's ends:
    147 and 230)."""
    kept = refused = 0
    for seed in range(20):
        _, y, _, d = taught(seed)
        lab = np.asarray(y)
        per = [np.unique(d[lab == k], axis=0) for k in ("helmet", "panel", "rod")]
        dm = fit_dims_model(per)
        for nom in PANEL.values():
            n = np.asarray(nom)
            for corner in ([0.85] * 3, [1.15] * 3, [0.85, 1.15, 1.0], [1.15, 0.85, 1.15]):
                kept += dm.accepts(1, n * np.asarray(corner))
            for axis in range(3):
                for f in (1.15 * 1.2, 0.85 * 0.8):
                    s = np.ones(3)
                    s[axis] = f
                    refused += not dm.accepts(1, n * s)
    assert kept / 160 >= 0.95 and refused / 240 >= 0.93


def test_poses_are_told_apart_and_a_pose_seen_once_gets_the_pooled_spread() -> None:
    rng = np.random.default_rng(3)
    up = family(PANEL["face_up"], 6, rng)
    edge = family(PANEL["on_edge"], 1, rng)
    dm = fit_dims_model([np.concatenate([up, edge])])
    assert dm.lo_m[0].shape == (2, 3)
    (half,) = dm.info["half_width"]
    assert 0.08 < half < 0.25  # learnt from the face-up pose's six tracks (truth 0.15)
    assert dm.accepts(0, edge[0] * (1 + 0.8 * half))
    assert not dm.accepts(0, edge[0] * (1 + half) + 0.04)


def test_the_margin_is_chosen_on_held_out_tracks() -> None:
    rng = np.random.default_rng(5)
    a = family((0.40, 0.10, 0.06), 10, rng)
    b = family((0.30, 0.20, 0.02), 10, rng)
    dm = fit_dims_model([a, b])
    ch = dm.info["margin_choice"]
    assert ch["held_out_tracks"] == 20 and ch["held_out_accepted"] >= 0.9
    assert ch["impostors_accepted"] == 0.0
    assert 0.0 <= dm.margin <= 2.0
    # ten tracks of one pose per class: the ends need about a quarter of a half-range;
    # each class's ranges reach that with the margin (or the margin itself if wider)
    need = edge_margin((10,))
    assert 0.2 < need < 0.35 and edge_margin((5, 5)) > edge_margin((8, 8)) > need
    assert dm.info["ends_margin"] == [max(need, dm.margin)] * 2
    widened = fit_dims_model([a, b], margin=0.0)
    assert widened.info["ends_margin"] == [need, need]
    assert widened.accepts(0, a.max(axis=0) * 1.02) and not widened.accepts(0, a.max(axis=0) * 1.2)
    # with a margin m below the need, the widened ranges and m reach the need exactly,
    # in half-ranges of the unwidened fit
    m = fit_dims_model([a, b], margin=0.1)
    lo, hi = _ranges(a, pooled_half_width([a, b]))
    h = 0.5 * (hi[0] - lo[0])
    for axis in range(3):
        at = 0.5 * (lo[0] + hi[0])
        for end, sign in ((hi[0], 1.0), (lo[0], -1.0)):
            inside, beyond = at.copy(), at.copy()
            inside[axis] = end[axis] + sign * (need - 0.01) * h[axis]
            beyond[axis] = end[axis] + sign * (need + 0.01) * h[axis]
            assert m.accepts(0, inside) and not m.accepts(0, beyond), (axis, sign)
    assert fit_dims_model([a, b], margin=0.5).margin == 0.5


def test_platt_maps_recover_a_known_probability() -> None:
    rng = np.random.default_rng(0)
    f = rng.normal(0.0, 2.0, 4000)
    p_true = 1 / (1 + np.exp(-(1.5 * f - 0.5)))
    y = rng.uniform(size=f.size) < p_true
    a, b = platt_fit(f, y)
    assert abs(a - 1.5) < 0.15 and abs(b + 0.5) < 0.15
    p = platt_apply(np.array([[a, b]]), f[:, None])[:, 0]
    rows = reliability(p, y, (0.0, 0.25, 0.5, 0.75, 1.0))
    assert sum(r["n"] for r in rows) == f.size
    for r in rows:
        assert r["predicted"] is not None and r["observed"] is not None
        assert abs(r["predicted"] - r["observed"]) < 0.05
    # separable outputs: a finite slope (Platt's smoothed targets)
    a2, _ = platt_fit(np.array([-3.0, -2.0, 2.0, 3.0]), np.array([False, False, True, True]))
    assert np.isfinite(a2) and 0 < a2 < 20


def test_confidence_is_the_calibrated_probability(model: tuple[object, np.ndarray]) -> None:
    clf, row = model
    dec = clf.decide(row, np.asarray(PANEL["face_up"]))[0]  # type: ignore[attr-defined]
    f = clf.decision_values(row)  # type: ignore[attr-defined]
    k = clf.class_names.index("panel")  # type: ignore[attr-defined]
    decision_map = clf.platt[-1:]  # type: ignore[attr-defined]
    assert dec.confidence == pytest.approx(float(platt_apply(decision_map, f[:, k : k + 1])[0, 0]))
    assert 0.5 < dec.confidence < 1.0
    rel = clf.info["cv_reliability"]  # type: ignore[attr-defined]
    assert sum(r["n"] for r in rel) > 0


def test_fusion_weighs_views_by_how_well_they_saw_the_object() -> None:
    x = np.array([[0.0, 0.0], [1.0, 2.0]])
    np.testing.assert_allclose(fuse_features(x), [0.5, 1.0])
    np.testing.assert_allclose(fuse_features(x, np.array([300.0, 100.0])), [0.25, 0.5])
    np.testing.assert_allclose(fuse_features(x, np.zeros(2)), [0.5, 1.0])
    with pytest.raises(ValueError, match="weights"):
        fuse_features(x, np.array([1.0, -1.0]))


def test_a_track_is_decided_from_its_whole_transit_not_its_last_frames(
    model: tuple[object, np.ndarray],
) -> None:
    """A panel seen like its teaching for most of its transit, and like no taught class
    in its last frames (it leaves the view: seen from one side): the default decision
    (every whole view, weighted by points) names it; the paper's last 8 frames do not
    (what the cell did before, ``classify.average_frames`` 8)."""
    clf, _ = model
    rng = np.random.default_rng(3)
    views = [rng.normal((0.0, 0.0), 0.3, 2) for _ in range(24)]
    views += [rng.normal((2.0, 2.0), 0.3, 2) for _ in range(6)]  # between the classes
    points = [400] * 30
    dims = np.asarray(PANEL["face_up"])
    m = Model(clf, FeatureParams(sets=("laplacian",)), {})  # type: ignore[arg-type]
    default = ClassifySection().average_frames
    assert default == ALL_VIEWS
    assert TrackClassifier(m, default).classify(views, dims, points).class_name == "panel"
    assert TrackClassifier(m, 8).classify(views, dims, points).class_name == "unknown"
    assert last_views(views, 8) == views[-8:] and last_views(views, ALL_VIEWS) is views
    with pytest.raises(ValueError, match="average_frames: need >= 0"):
        last_views(views, -1)


def test_a_model_of_the_old_format_is_refused_with_retrain(tmp_path: Path) -> None:
    x, y, g, d = taught(1, n_per_pose=4)
    x14 = np.concatenate([x, np.random.default_rng(0).normal(0, 0.01, (x.shape[0], 12))], axis=1)
    clf = train(x14, y, g, d, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.1,))
    out = save_model(tmp_path / "m", clf, FeatureParams(sets=("laplacian",)), {"digest": "t"})
    m = load_model(out)
    assert m.classifier.dims_model is not None and clf.dims_model is not None
    for a, b in zip(m.classifier.dims_model.hi_m, clf.dims_model.hi_m, strict=True):
        np.testing.assert_array_equal(a, b)
    assert m.classifier.dims_model.margin == clf.dims_model.margin
    np.testing.assert_array_equal(m.classifier.platt, clf.platt)  # type: ignore[arg-type]
    meta = json.loads((out / META).read_text())
    meta["format_version"] = 1  # examples with one tolerance: not this model
    (out / META).write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=r"format_version.*retrain"):
        load_model(out)


def test_a_class_taught_at_one_size_accepts_the_measurements_scatter() -> None:
    """One physical tool shown ten times: its tracks differ by the measurement's
    scatter only (0.3 mm here). The range must still hold a measurement 2.5 mm off on
    any axis (the pipeline measures to about 2 mm at 640x480), and refuse 20 % off.
    Before the floor on the range, the tolerance was the scatter plus 0.15 mm."""
    rng = np.random.default_rng(5)
    one = np.array([0.300, 0.200, 0.012])
    other = np.array([0.450, 0.090, 0.060])
    taught = [one + rng.normal(0, 0.0003, (10, 3)), other + rng.normal(0, 0.0003, (10, 3))]
    m = fit_dims_model(taught)
    for axis in range(3):
        for sign in (-1, 1):
            d = one.copy()
            d[axis] += sign * 0.0025
            assert m.accepts(0, d), (axis, sign)
            far = one.copy()
            far[axis] *= 1 + sign * 0.2
            assert not m.accepts(0, far) or one[axis] * 0.2 < 0.003, (axis, sign)


def test_a_model_without_a_pose_of_three_tracks_has_valid_json_figures() -> None:
    """Two tracks per pose (a short teaching session): nothing can be held out. The
    figures of the margin's choice go into model.json and must be JSON (NaN is not)."""
    taught = [np.array([[0.30, 0.20, 0.01], [0.31, 0.21, 0.01]]), np.array([[0.45, 0.09, 0.06]])]
    m = fit_dims_model(taught)
    assert m.margin == 2.0
    json.dumps(m.info, allow_nan=False)


def test_one_views_dimensions_are_checked_with_the_classes_view_spread() -> None:
    """A single frame's extents scatter more than a track's fused ones. Before the view
    spread, one view 8 mm off (within what the teaching views showed) was refused, and
    the single-frame figure of the fixed cell fell from 99.8 % to 76.7 %."""
    rng = np.random.default_rng(3)
    one = np.array([0.300, 0.200, 0.050])
    other = np.array([0.450, 0.090, 0.060])
    taught = [one + rng.normal(0, 0.0003, (10, 3)), other + rng.normal(0, 0.0003, (10, 3))]
    views = [rng.normal(0, 0.005, (200, 3)), rng.normal(0, 0.001, (200, 3))]
    m = fit_dims_model(taught, None, views)
    assert m.view_m is not None
    assert 0.007 < float(m.view_m[0][0]) < 0.012  # |N(0, 5 mm)|'s 95th percentile: 9.8 mm
    off = one + np.array([0.008, 0.0, 0.0])
    assert not m.accepts(0, off)  # a track this far off is not the class
    assert m.accepts(0, off, single_view=True)  # one view this far off is its scatter
    assert not m.accepts(0, one * np.array([1.2, 1.0, 1.0]), single_view=True)
    # the spread is the class's own: the other class's views scatter by 1 mm
    assert not m.accepts(1, other + np.array([0.008, 0.0, 0.0]), single_view=True)


def test_the_view_spread_is_saved_and_a_model_without_it_still_loads(tmp_path: Path) -> None:
    x, y, g, d = taught(2, n_per_pose=4)
    x14 = np.concatenate([x, np.random.default_rng(0).normal(0, 0.01, (x.shape[0], 12))], axis=1)
    rows_d = d + np.random.default_rng(1).normal(0, 0.004, d.shape)  # each view's own
    clf = train(
        x14, y, g, rows_d, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.1,), group_dims_m=d
    )
    assert clf.dims_model is not None and clf.dims_model.view_m is not None
    out = save_model(tmp_path / "m", clf, FeatureParams(sets=("laplacian",)), {"digest": "t"})
    m = load_model(out).classifier.dims_model
    assert m is not None and m.view_m is not None
    for a, b in zip(m.view_m, clf.dims_model.view_m, strict=True):
        np.testing.assert_array_equal(a, b)
        assert 0.004 < float(a.max()) < 0.012
    # a model written before the view spread: its arrays without dims_view_i
    with np.load(out / ARRAYS, allow_pickle=False) as z:
        kept = {k: z[k] for k in z.files if not k.startswith("dims_view_")}
    buf = io.BytesIO()
    np.savez(buf, **kept)
    (out / ARRAYS).write_bytes(buf.getvalue())
    meta = json.loads((out / META).read_text())
    meta["arrays_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    (out / META).write_text(json.dumps(meta))
    old = load_model(out).classifier.dims_model
    assert old is not None and old.view_m is None
    # one of them alone: refused, naming the missing array
    kept["dims_view_1"] = np.zeros(3)
    buf = io.BytesIO()
    np.savez(buf, **kept)
    (out / ARRAYS).write_bytes(buf.getvalue())
    meta["arrays_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    (out / META).write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=r"model.npz: array dims_view_0 missing"):
        load_model(out)


def test_confidence_follows_the_svm_output_when_every_held_out_track_was_right(
    model: tuple[object, np.ndarray],
) -> None:
    """Before: with no wrong named track held out, the decision map was a constant and
    the shipped model gave every named track 0.986. Now the map pooled over the
    classes: a weaker output gives a lower confidence."""
    clf, _ = model
    assert clf.info["cv_track_success"] == 1.0  # type: ignore[attr-defined]
    assert clf.platt[-1, 0] > 0  # type: ignore[attr-defined]
    k = clf.class_names.index("panel")  # type: ignore[attr-defined]
    centre = np.array([0.0, 0.0])
    edge = np.array([1.2, 0.0])  # towards the helmet's features, still the panel
    fc, fe = clf.decision_values(np.stack([centre, edge]))[:, k]  # type: ignore[attr-defined]
    dc, de = clf.decide(np.stack([centre, edge]), np.stack([PANEL["face_up"]] * 2))  # type: ignore[attr-defined]
    assert fe < fc and dc.class_name == de.class_name == "panel"
    assert de.confidence < dc.confidence
