"""Polynomial model of the belt surface's residual height (multipath bias, sag)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError


def _exponents(degree: int) -> list[tuple[int, int]]:
    return [
        (i, j) for total in range(degree + 1) for i in range(total, -1, -1) for j in [total - i]
    ]


@dataclass(frozen=True)
class SurfaceModel:
    """``z(x, y) = sum c_k * (x / scale_x)**i_k * (y / scale_y)**j_k`` in metres.

    Coordinates are belt-frame metres; scaling to about [-1, 1] keeps the fit well
    conditioned. ``degree`` 0 is a flat belt.
    """

    degree: int
    scale_x_m: float
    scale_y_m: float
    coefficients: tuple[float, ...]

    def __call__(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]) -> NDArray[np.float64]:
        u = np.asarray(x_m, dtype=np.float64) / self.scale_x_m
        v = np.asarray(y_m, dtype=np.float64) / self.scale_y_m
        z = np.zeros(np.broadcast(u, v).shape)
        for c, (i, j) in zip(self.coefficients, _exponents(self.degree), strict=True):
            z += c * u**i * v**j
        return z

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "polynomial",
            "degree": self.degree,
            "scale_x_m": self.scale_x_m,
            "scale_y_m": self.scale_y_m,
            "exponents": [list(e) for e in _exponents(self.degree)],
            "coefficients_m": list(self.coefficients),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str) -> SurfaceModel:
        try:
            kind = d["kind"]
            degree = int(d["degree"])
            coefficients = tuple(float(c) for c in d["coefficients_m"])
            sx, sy = float(d["scale_x_m"]), float(d["scale_y_m"])
        except KeyError as e:
            raise CalibrationError(f"{where}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: bad value ({e})") from None
        if kind != "polynomial":
            raise CalibrationError(f"{where}.kind: {kind!r} is not 'polynomial'")
        if len(coefficients) != len(_exponents(degree)):
            raise CalibrationError(
                f"{where}.coefficients_m: degree {degree} needs {len(_exponents(degree))} "
                f"coefficients, got {len(coefficients)}"
            )
        if not (sx > 0 and sy > 0):
            raise CalibrationError(f"{where}: scale_x_m and scale_y_m must be > 0")
        return cls(degree, sx, sy, coefficients)


def fit_surface(
    x_m: NDArray[np.float64],
    y_m: NDArray[np.float64],
    z_m: NDArray[np.float64],
    degree: int,
    scale_x_m: float,
    scale_y_m: float,
) -> SurfaceModel:
    """Least-squares polynomial surface, refitted twice without residuals beyond 4 sigma."""
    u, v = x_m / scale_x_m, y_m / scale_y_m
    A = np.stack([u**i * v**j for i, j in _exponents(degree)], axis=1)
    keep = np.ones(z_m.shape[0], dtype=bool)
    coef: NDArray[Any] = np.zeros(A.shape[1])
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(A[keep], z_m[keep], rcond=None)
        r = z_m - A @ coef
        sigma = 1.4826 * float(np.median(np.abs(r[keep])))
        keep = np.abs(r) <= max(4.0 * sigma, 1e-6)
    return SurfaceModel(degree, scale_x_m, scale_y_m, tuple(float(c) for c in coef))
