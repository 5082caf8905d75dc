import numpy as np
import pytest

from tofcell.hw.errors import ConfigError
from tofcell.hw.intrinsics import Intrinsics, depth_to_points


def make() -> Intrinsics:
    return Intrinsics(64, 48, 52.5, 52.0, 31.5, 23.5, (-0.12, 0.03, 0.0005, -0.0003, 0.001))


def test_rays_invert_the_distortion_model() -> None:
    intr = make()
    rays = intr.normalized_rays()
    pts = np.concatenate([rays.reshape(-1, 2), np.ones((rays.shape[0] * rays.shape[1], 1))], 1)
    uv = intr.project(pts)
    v, u = np.mgrid[0:48, 0:64]
    assert np.abs(uv[:, 0] - u.ravel()).max() < 1e-9
    assert np.abs(uv[:, 1] - v.ravel()).max() < 1e-9


def test_depth_to_points_is_z_depth() -> None:
    intr = make()
    depth = np.full(intr.shape, 2.0, np.float32)
    depth[0, 0] = np.nan
    p = depth_to_points(depth, intr.normalized_rays())
    assert p.shape == (48, 64, 3)
    assert np.all(p[1:, 1:, 2] == 2.0)
    assert np.isnan(p[0, 0]).all()
    with pytest.raises(ValueError, match="does not match"):
        depth_to_points(depth[:10], intr.normalized_rays())


def test_dict_round_trip_and_errors_name_the_field() -> None:
    intr = make()
    assert Intrinsics.from_dict(intr.to_dict()) == intr
    d = intr.to_dict()
    del d["K"]
    with pytest.raises(ConfigError, match="missing field 'K'"):
        Intrinsics.from_dict(d, "calib.json: camera")
    d = intr.to_dict()
    d["distortion_model"] = "equidistant"
    with pytest.raises(ConfigError, match="distortion_model"):
        Intrinsics.from_dict(d)
    with pytest.raises(ConfigError, match="focal"):
        Intrinsics(64, 48, 0.0, 50.0, 32, 24)
