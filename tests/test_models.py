"""Shape features, the one-vs-rest classifier and model directories."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tofcell.models.classifier import FIRST_TOOL_ID, UNKNOWN_ID, train
from tofcell.models.errors import FeatureError, ModelError
from tofcell.models.features import FeatureParams
from tofcell.models.laplacian import downsample, laplacian_eigenvalues
from tofcell.models.store import ARRAYS, META, load_model, save_model

NDArrayLike = list[float] | tuple[float, ...] | np.ndarray


def rot(axis: NDArrayLike, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a /= np.linalg.norm(a)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def l_shape(n: int, seed: int, scale: float = 1.0) -> np.ndarray:
    """Points on an L-angle (250 mm, 60 mm legs) as a camera above sees it, with noise."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.125, 0.0, 0.0], [0.125, 0.06, 0.0], size=(n // 2, 3))
    b = rng.uniform([-0.125, 0.0, 0.0], [0.125, 0.0, 0.06], size=(n - n // 2, 3))
    p = np.concatenate([a, b]) * scale
    return p + rng.normal(0, 0.0008, p.shape)


def test_eigenvalues_are_invariant_to_rotation_and_translation() -> None:
    p = l_shape(6000, 1)
    ev = laplacian_eigenvalues(p)
    assert ev.shape == (14,) and np.all(np.diff(ev) >= -1e-12) and ev[0] > 0
    for axis, deg in (((0, 0, 1), 37.0), ((1, 2, 0.5), 71.0), ((0.3, -1, 2), 160.0)):
        q = p @ rot(axis, deg).T + np.array([0.4, -0.2, 1.1])
        ev2 = laplacian_eigenvalues(q)
        # exactly the same points: the same up to rounding (PCA frame + centred voxels)
        assert np.max(np.abs(ev2 - ev) / ev) < 1e-6


def test_eigenvalues_tolerate_a_new_noisy_sampling() -> None:
    ev = laplacian_eigenvalues(l_shape(6000, 1))
    ev2 = laplacian_eigenvalues(l_shape(6000, 2) @ rot((0, 0, 1), 50).T)
    assert np.median(np.abs(ev2 - ev) / ev) < 0.1


def test_eigenvalues_are_scale_sensitive() -> None:
    """A scaled copy that keeps the base voxel has a longer graph: its lowest eigenvalues
    (which go with 1 / length^2, the algebraic connectivity first) are smaller."""
    small = laplacian_eigenvalues(l_shape(6000, 1, scale=0.5))
    big = laplacian_eigenvalues(l_shape(6000, 1, scale=0.8))
    assert np.all(big[:2] < small[:2] * 0.8)
    assert np.max(np.abs(big - small) / small) > 0.2


def test_feature_cost_is_bounded_by_the_point_budget() -> None:
    prm = FeatureParams(max_points=100)
    u, voxel = downsample(l_shape(20000, 3), prm)
    assert 15 < u.shape[0] <= 100 and voxel > prm.voxel_m


def test_too_few_points_is_a_feature_error_not_any_value_error() -> None:
    """The pipeline keeps an object without features on FeatureError only: a bug's
    ValueError (a wrong shape) is not mistaken for a small object."""
    with pytest.raises(FeatureError, match="at least"):
        laplacian_eigenvalues(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="need \\(N, 3\\)") as e:
        laplacian_eigenvalues(np.zeros((50, 2)))
    assert not isinstance(e.value, FeatureError)


def blobs(seed: int, n: int = 40) -> tuple[np.ndarray, list[str], np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = {"a": [0.0, 0.0], "b": [3.0, 0.0], "c": [0.0, 3.0]}
    x, y, g = [], [], []
    for k, (name, c) in enumerate(centres.items()):
        x.append(rng.normal(c, 0.4, size=(n, 2)))
        y += [name] * n
        g += [k * 100 + i // 5 for i in range(n)]
    return np.concatenate(x), y, np.asarray(g)


def test_decision_rule_matches_sklearn_svms() -> None:
    from sklearn.svm import SVC

    x, y, g = blobs(1)
    clf = train(x, y, g, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.5,))
    xs = (x - clf.mean) / clf.scale
    for k, name in enumerate(clf.class_names):
        ref = SVC(kernel="rbf", C=10.0, gamma=0.5).fit(xs, [s == name for s in y])
        np.testing.assert_allclose(
            clf.decision_values(x)[:, k], ref.decision_function(xs), rtol=1e-7, atol=1e-9
        )
    ids = clf.predict_ids(x)
    assert np.mean(ids == [clf.class_id(s) for s in y]) > 0.97
    far = clf.decide(np.array([20.0, -20.0]))[0]  # far from every class: no SVM positive
    assert far.class_id == UNKNOWN_ID and far.class_name == "unknown"
    assert clf.class_id("a") == FIRST_TOOL_ID


def test_dimension_model_reports_other_sizes_as_unknown() -> None:
    x, y, g = blobs(4)
    size = {"a": (0.40, 0.10, 0.06), "b": (0.30, 0.20, 0.01), "c": (0.23, 0.19, 0.11)}
    # each track (group) of a class 0..2 % larger than the last: a family's spread
    dims = np.array([size[s] for s in y]) * (1 + 0.003 * (np.asarray(g)[:, None] % 8))
    clf = train(x, y, g, dims, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.5,))
    assert clf.dims_model is not None
    assert [lo.shape for lo in clf.dims_model.lo_m] == [(1, 3)] * 3  # one pose per class
    row = x[0]  # a sample of class a
    assert clf.decide(row, np.array(size["a"]))[0].class_name == "a"
    assert clf.decide(row, np.array(size["a"]) * 1.02)[0].class_name == "a"
    assert clf.decide(row, np.array([0.35, 0.09, 0.09]))[0].class_name == "unknown"
    assert clf.decide(row)[0].class_name == "a"  # no dimensions: the paper's rule alone


def test_training_is_deterministic_for_a_seed() -> None:
    x, y, g = blobs(2)
    a = train(x, y, g, seed=4, folds=3, c_grid=(1.0, 10.0), gamma_grid=(0.1, 1.0))
    b = train(x, y, g, seed=4, folds=3, c_grid=(1.0, 10.0), gamma_grid=(0.1, 1.0))
    assert a.info == b.info
    np.testing.assert_array_equal(a.decision_values(x), b.decision_values(x))


@pytest.fixture
def saved(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    x, y, g = blobs(3)
    x14 = np.concatenate([x, np.zeros((x.shape[0], 12))], axis=1)
    x14[:, 2:] = np.random.default_rng(0).normal(size=(x.shape[0], 12)) * 0.01
    dims = np.tile([0.3, 0.2, 0.1], (x.shape[0], 1)) + (np.asarray(g)[:, None] % 3) * 0.01
    clf = train(x14, y, g, dims, seed=0, folds=3, c_grid=(10.0,), gamma_grid=(0.1,))
    d = save_model(
        tmp_path / "m",
        clf,
        FeatureParams(sets=("laplacian",)),
        {"digest": "test"},
        date="2026-12-14",
    )
    return d, x14, clf.decision_values(x14)


def test_model_round_trips_with_identical_predictions(
    saved: tuple[Path, np.ndarray, np.ndarray],
) -> None:
    d, x, f = saved
    m = load_model(d)
    np.testing.assert_array_equal(m.classifier.decision_values(x), f)
    dm = m.classifier.dims_model
    assert dm is not None and [lo.shape for lo in dm.lo_m] == [(1, 3)] * 3
    assert m.classifier.dims_match(0, np.array([0.31, 0.21, 0.11]))
    assert not m.classifier.dims_match(0, np.array([0.40, 0.21, 0.11]))
    assert m.classifier.platt is not None and m.classifier.platt.shape == (4, 2)
    assert m.class_ids == {"unknown": 0, "box": 1, "a": 2, "b": 3, "c": 4}
    meta = json.loads((d / META).read_text())
    assert meta["features"]["params"]["k"] == 14 and meta["training"]["digest"] == "test"


def test_a_tampered_model_is_refused(saved: tuple[Path, np.ndarray, np.ndarray]) -> None:
    d, _, _ = saved
    blob = bytearray((d / ARRAYS).read_bytes())
    blob[len(blob) // 2] ^= 0x01
    (d / ARRAYS).write_bytes(bytes(blob))
    with pytest.raises(ModelError, match=r"model\.npz: SHA-256 does not match"):
        load_model(d)


def test_an_incompatible_model_is_refused(saved: tuple[Path, np.ndarray, np.ndarray]) -> None:
    d, _, _ = saved
    meta = json.loads((d / META).read_text())
    meta["features"]["version"] = 999
    (d / META).write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=r"features\.version.*retrain"):
        load_model(d)
    meta["features"]["version"] = FeatureParams.from_dict(meta["features"]["params"], "x").version
    meta["features"]["params"]["k"] = 10  # the digest no longer matches
    (d / META).write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=r"features\.digest"):
        load_model(d)


def test_a_model_directory_without_files_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="missing"):
        load_model(tmp_path)


def test_pickled_arrays_are_never_loaded(saved: tuple[Path, np.ndarray, np.ndarray]) -> None:
    """An npz holding an object array (which needs pickle) is refused even with a
    matching digest."""
    import hashlib
    import io

    d, _, _ = saved
    buf = io.BytesIO()
    np.savez(buf, mean=np.array([object()], dtype=object))
    (d / ARRAYS).write_bytes(buf.getvalue())
    meta = json.loads((d / META).read_text())
    meta["arrays_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    (d / META).write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="not readable"):
        load_model(d)
