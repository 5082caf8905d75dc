"""Pinhole camera intrinsics with plumb_bob (Brown-Conrady) distortion.

Conventions (ROS REP 103/118, OpenCV): camera frame x right, y down, z forward
along the optical axis; pixel (u, v) = (column, row); arrays are indexed
``[row, column]``; depth images hold z-depth in metres, not radial range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError

DISTORTION_MODEL = "plumb_bob"


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of one camera stream.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels (0-based, pixel centres at integers).
        distortion: plumb_bob coefficients ``(k1, k2, p1, p2, k3)``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    _rays: list[NDArray[np.float64]] = field(
        default_factory=list, init=False, repr=False, compare=False, hash=False
    )

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"intrinsics: image size {self.width}x{self.height} must be > 0")
        if not (self.fx > 0 and self.fy > 0):
            raise ConfigError(f"intrinsics: focal lengths fx={self.fx}, fy={self.fy} must be > 0")
        if len(self.distortion) != 5:
            raise ConfigError(
                f"intrinsics: distortion needs 5 plumb_bob coefficients, got {len(self.distortion)}"
            )
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(np.isfinite(values)):
            raise ConfigError("intrinsics: every value must be finite")

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape as ``(rows, columns)`` = ``(height, width)``."""
        return (self.height, self.width)

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 camera matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def D(self) -> NDArray[np.float64]:
        """Distortion coefficients as an array of 5 (k1, k2, p1, p2, k3)."""
        return np.asarray(self.distortion, dtype=np.float64)

    def normalized_rays(self) -> NDArray[np.float64]:
        """Undistorted normalised image coordinates of every pixel centre.

        Returns:
            ndarray of shape (H, W, 2), float64: ``(x/z, y/z)`` of the ray through
            each pixel, so that a pixel with z-depth ``d`` sees the point
            ``d * (x/z, y/z, 1)``. Computed once per instance (iterative
            Newton inversion to 1e-12) and cached; treat it as read-only.
        """
        if not self._rays:
            v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
            rays = undistort_normalized(
                (u - self.cx) / self.fx, (v - self.cy) / self.fy, self.distortion
            )
            rays.setflags(write=False)
            self._rays.append(rays)
        return self._rays[0]

    def project(self, points_cam: NDArray[np.floating[Any]]) -> NDArray[np.float64]:
        """Project camera-frame points (N, 3) in metres to distorted pixels (N, 2) as (u, v)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        xd, yd = _distort(p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], self.distortion)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (also the ``camera`` field of a calibration file)."""
        return {
            "width": self.width,
            "height": self.height,
            "distortion_model": DISTORTION_MODEL,
            "K": self.K.ravel().tolist(),
            "D": list(self.distortion),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "camera") -> Intrinsics:
        """Inverse of :meth:`to_dict`; errors name ``where`` and the field."""
        try:
            K = [float(x) for x in d["K"]]
            D = [float(x) for x in d["D"]]
            width, height = int(d["width"]), int(d["height"])
        except KeyError as e:
            raise ConfigError(f"{where}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: bad value ({e})") from None
        model = d.get("distortion_model", DISTORTION_MODEL)
        if model != DISTORTION_MODEL:
            raise ConfigError(f"{where}.distortion_model: {model!r} is not supported (plumb_bob)")
        if len(K) != 9:
            raise ConfigError(f"{where}.K: needs 9 numbers, got {len(K)}")
        if len(D) < 5:
            D = D + [0.0] * (5 - len(D))
        if len(D) > 5:
            raise ConfigError(f"{where}.D: plumb_bob takes 5 coefficients, got {len(D)}")
        return cls(
            width=width,
            height=height,
            fx=K[0],
            fy=K[4],
            cx=K[2],
            cy=K[5],
            distortion=(D[0], D[1], D[2], D[3], D[4]),
        )


def depth_to_points(depth_m: NDArray[np.float32], rays: NDArray[np.float64]) -> NDArray[np.float64]:
    """Back-project a z-depth image to camera-frame points.

    Args:
        depth_m: ndarray (H, W), z-depth in metres, NaN where invalid.
        rays: ndarray (H, W, 2) from :meth:`Intrinsics.normalized_rays`.

    Returns:
        ndarray (H, W, 3), float64, metres; NaN where the depth is invalid.
    """
    if depth_m.shape != rays.shape[:2]:
        raise ValueError(f"depth shape {depth_m.shape} does not match rays {rays.shape[:2]}")
    d = depth_m.astype(np.float64)
    return np.stack([d * rays[..., 0], d * rays[..., 1], d], axis=-1)


def _distort(
    x: NDArray[np.float64], y: NDArray[np.float64], dist: tuple[float, ...]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort_normalized(
    xd: NDArray[np.float64], yd: NDArray[np.float64], dist: tuple[float, ...]
) -> NDArray[np.float64]:
    """Invert plumb_bob distortion of normalised coordinates by Newton's method.

    Returns ndarray (..., 2) of undistorted ``(x, y)``; raises ConfigError if the
    inversion does not converge to 1e-12 (distortion too strong for the field of view).
    """
    x, y = xd.copy(), yd.copy()
    eps = 1e-7
    for _ in range(30):
        fx, fy = _distort(x, y, dist)
        rx, ry = fx - xd, fy - yd
        if max(float(np.abs(rx).max(initial=0.0)), float(np.abs(ry).max(initial=0.0))) < 1e-13:
            break
        ax, ay = _distort(x + eps, y, dist)
        bx, by = _distort(x, y + eps, dist)
        j11, j21 = (ax - fx) / eps, (ay - fy) / eps
        j12, j22 = (bx - fx) / eps, (by - fy) / eps
        det = j11 * j22 - j12 * j21
        x = x - (j22 * rx - j12 * ry) / det
        y = y - (-j21 * rx + j11 * ry) / det
    fx, fy = _distort(x, y, dist)
    err = max(float(np.abs(fx - xd).max(initial=0.0)), float(np.abs(fy - yd).max(initial=0.0)))
    if not err < 1e-12:
        raise ConfigError(
            f"intrinsics: distortion cannot be inverted over the image (error {err:.1e})"
        )
    return np.stack([x, y], axis=-1)
