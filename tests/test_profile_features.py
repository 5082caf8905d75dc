"""The second feature set (issue 21, item 7): height-profile and outline descriptors,
and the feature parameters that name the sets."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from tofcell.models.errors import FeatureError, ModelError
from tofcell.models.features import FeatureParams, feature_vector
from tofcell.models.laplacian import laplacian_eigenvalues
from tofcell.models.profile import ELLIPSE_RADII, HEIGHT_BINS, N_PROFILE, profile_features

#: where the roundness shares sit in the profile vector (after hist, profiles, map)
ROUND_AT = HEIGHT_BINS + 2 * 5 + 2 * 9


@dataclass(frozen=True)
class Rect:
    length_m: float
    width_m: float
    height_m: float
    yaw_deg: float = 0.0
    centre_m: tuple[float, float] = (0.0, 0.0)


def grid_points(inside, half: float, height, step: float = 0.004) -> np.ndarray:
    """Points on a regular grid of ``step`` where ``inside(x, y)``, at ``height(x, y)``."""
    g = np.arange(-half + step / 2, half, step)  # cell centres: no point on a bin edge
    x, y = np.meshgrid(g, g, indexing="ij")
    x, y = x.ravel(), y.ravel()
    keep = inside(x, y)
    return np.stack([x[keep], y[keep], height(x[keep], y[keep])], axis=1)


def turned(p: np.ndarray, deg: float, shift: tuple[float, float]) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    q = p.copy()
    q[:, 0] = c * p[:, 0] - s * p[:, 1] + shift[0]
    q[:, 1] = s * p[:, 0] + c * p[:, 1] + shift[1]
    return q


def slab(length: float, width: float, h: float) -> np.ndarray:
    return grid_points(
        lambda x, y: (np.abs(x) <= length / 2) & (np.abs(y) <= width / 2),
        max(length, width) / 2,
        lambda x, y: np.full_like(x, h),
    )


def disc(diameter: float, h: float) -> np.ndarray:
    r = diameter / 2
    return grid_points(lambda x, y: x * x + y * y <= r * r, r, lambda x, y: np.full_like(x, h))


def test_the_profile_does_not_depend_on_where_the_object_lies_or_how_it_is_turned() -> None:
    p = slab(0.30, 0.12, 0.05)
    a = profile_features(p, Rect(0.30, 0.12, 0.05))
    b = profile_features(turned(p, 37.0, (0.4, -0.2)), Rect(0.30, 0.12, 0.05, 37.0, (0.4, -0.2)))
    assert a.shape == (N_PROFILE,)
    np.testing.assert_allclose(a, b, atol=0.02)
    # turned by half a turn: the same object, the same features (folded coordinates)
    c = profile_features(turned(p, 180.0, (0.0, 0.0)), Rect(0.30, 0.12, 0.05, 0.0))
    np.testing.assert_allclose(a, c, atol=1e-9)


def test_a_round_outline_is_told_from_a_square_one_whatever_its_size() -> None:
    """The corner shares: about 1 for a square top, about 0 for a disc, at any size."""
    for size in (0.12, 0.25, 0.40):
        sq = profile_features(slab(size, size, 0.1), Rect(size, size, 0.1))
        dc = profile_features(disc(size, 0.1), Rect(size, size, 0.1))
        corners_sq = sq[ROUND_AT : ROUND_AT + len(ELLIPSE_RADII)]
        corners_dc = dc[ROUND_AT : ROUND_AT + len(ELLIPSE_RADII)]
        assert np.all(corners_sq > 0.8), (size, corners_sq)
        assert np.all(corners_dc < 0.1), (size, corners_dc)


def test_a_dome_spreads_its_heights_where_a_flat_top_holds_them_in_the_top_bins() -> None:
    r, h = 0.12, 0.10
    dome = grid_points(
        lambda x, y: x * x + y * y <= r * r,
        r,
        lambda x, y: h * np.sqrt(np.maximum(1 - (x * x + y * y) / (r * r), 0.0)),
    )
    d = profile_features(dome, Rect(2 * r, 2 * r, h))
    f = profile_features(disc(2 * r, h), Rect(2 * r, 2 * r, h))
    top = slice(HEIGHT_BINS - 2, HEIGHT_BINS)  # the kernel (one bin) at z = 1
    assert f[top].sum() > 0.9
    assert d[top].sum() < 0.6
    assert np.count_nonzero(d[:HEIGHT_BINS] > 0.02) >= 4
    assert f[:HEIGHT_BINS].sum() == pytest.approx(1.0) == d[:HEIGHT_BINS].sum()


def test_the_height_histogram_moves_little_when_a_face_crosses_a_bin_edge() -> None:
    """Members of one U-channel family, open side up, whose base lies at 15 % to 40 % of
    the height: the base crosses the bin edge at 25 %. From one member to the next (1 %
    of the height apart) the histogram moves by a few hundredths; with hard bins the
    base's whole share (about half the weight) jumped to the next bin at the edge."""
    length, width, h, wall = 0.40, 0.10, 0.06, 0.015

    def inside(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (np.abs(x) <= length / 2) & (np.abs(y) <= width / 2)

    hists = []
    for base in np.arange(0.15, 0.401, 0.01):

        def u_height(x: np.ndarray, y: np.ndarray, b: float = float(base)) -> np.ndarray:
            return np.where(np.abs(y) > width / 2 - wall, h, b * h)

        p = grid_points(inside, length / 2, u_height)
        hists.append(profile_features(p, Rect(length, width, h))[:HEIGHT_BINS])
    steps = np.abs(np.diff(np.array(hists), axis=0)).max(axis=1)
    assert steps.max() < 0.05, steps
    # and the histogram still sees where the base is: across the range it moves
    assert np.abs(hists[-1] - hists[0]).max() > 0.2


def test_points_weighed_by_their_area_count_the_top_view_not_the_sampling() -> None:
    """Half a U-channel sampled twice as densely (nearer the camera, say): with each
    point's area the profile is that of the even sampling; without, it tilts."""
    length, width, h, wall = 0.30, 0.12, 0.06, 0.024  # the wall from rb 0.6, a bin edge

    def u_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.where(np.abs(y) > width / 2 - wall, h, 0.006)

    def inside(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (np.abs(x) <= length / 2) & (np.abs(y) <= width / 2)

    even = grid_points(inside, length / 2, u_height, step=0.002)
    fine = grid_points(inside, length / 2, u_height, step=0.001)
    dense = np.concatenate([even[even[:, 1] < 0], fine[fine[:, 1] >= 0]])
    area = np.where(dense[:, 1] < 0, 0.002**2, 0.001**2)
    rect = Rect(length, width, h)
    ref = profile_features(even, rect)
    np.testing.assert_allclose(profile_features(dense, rect, area), ref, atol=0.03)
    assert np.max(np.abs(profile_features(dense, rect) - ref)) > 0.1
    with pytest.raises(ValueError, match="area_m2"):
        profile_features(dense, rect, area[:-1])


def test_too_few_points_and_a_bad_array_are_refused() -> None:
    with pytest.raises(FeatureError, match="at least"):
        profile_features(np.zeros((5, 3)), Rect(0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        profile_features(np.zeros((50, 2)), Rect(0.1, 0.1, 0.1))


def test_the_feature_vector_holds_the_sets_in_order_and_columns_select_one() -> None:
    p = slab(0.30, 0.12, 0.05)
    m = Rect(0.30, 0.12, 0.05)
    both = FeatureParams(with_dimensions=True, sets=("laplacian", "profile"))
    v = feature_vector(p, m, both)
    assert v.shape == (both.n_features,) == (14 + N_PROFILE + 3,)
    for sets in (("laplacian",), ("profile",)):
        alone = FeatureParams(with_dimensions=True, sets=sets)
        np.testing.assert_array_equal(v[both.columns(sets, True)], feature_vector(p, m, alone))
    np.testing.assert_array_equal(v[:14], laplacian_eigenvalues(p, both))
    with pytest.raises(ValueError, match="order"):
        both.columns(("profile", "laplacian"), True)
    with pytest.raises(ValueError, match="sets"):
        FeatureParams(sets=("laplacian", "laplacian"))
    with pytest.raises(ValueError, match="sets"):
        FeatureParams(sets=("zernike",))


def test_parameters_round_trip_and_a_model_without_sets_is_the_papers() -> None:
    for sets in (("laplacian",), ("profile",), ("profile", "laplacian")):
        p = FeatureParams(with_dimensions=True, sets=sets)
        d = json.loads(json.dumps(p.to_dict()))
        assert FeatureParams.from_dict(d, "x") == p
    legacy = {"k": 14, "max_points": 150, "sigma_voxels": 1.0, "voxel_m": 0.012}
    assert FeatureParams.from_dict(legacy, "x").sets == ("laplacian",)
    assert "sets" not in FeatureParams(sets=("laplacian",)).to_dict()
    assert FeatureParams(sets=("profile",)).to_dict()["sets"] == ["profile"]
    with pytest.raises(ModelError, match=r"model.json: field 'features.params'.*sets"):
        FeatureParams.from_dict({"sets": ["fourier"]}, "model.json: field 'features.params'")
    with pytest.raises(ModelError, match="list of names"):
        FeatureParams.from_dict({"sets": "profile"}, "model.json")


def test_a_model_written_before_the_sets_existed_still_loads() -> None:
    """The shipped model of before the sets (its parameters without 'sets', digest
    836c791ddf138b75, in git at 7051be2): its parameters load as the paper's set and
    give the same digest, so its model.json still checks."""
    legacy = {"k": 14, "max_points": 150, "sigma_voxels": 1.0, "voxel_m": 0.012}
    p = FeatureParams.from_dict({**legacy, "with_dimensions": True}, "model.json")
    assert p.sets == ("laplacian",)
    assert p.digest() == "836c791ddf138b75"
    assert "sets" not in p.to_dict()


def test_the_height_histogram_is_the_per_point_kernel_evaluated_on_nodes() -> None:
    """:func:`height_histogram` shares each point between two nodes and spreads the
    nodes: within 1e-4 of each point spread by the Gaussian itself, and it sums to 1."""
    from tofcell.models.profile import HEIGHT_KERNEL_BINS, height_histogram

    rng = np.random.default_rng(3)
    centres = (np.arange(HEIGHT_BINS) + 0.5) / HEIGHT_BINS
    for n in (16, 300, 4000):
        z = rng.uniform(0.0, 1.0, n)
        z[: n // 4] = 1.0  # a flat top, clipped to 1
        w = rng.uniform(0.0, 1.0, n)
        w /= w.sum()
        g = np.exp(-0.5 * ((z[:, None] - centres) * HEIGHT_BINS / HEIGHT_KERNEL_BINS) ** 2)
        exact = w @ (g / g.sum(axis=1, keepdims=True))
        got = height_histogram(z, w)
        np.testing.assert_allclose(got, exact, atol=1e-4)
        assert got.sum() == pytest.approx(1.0)
