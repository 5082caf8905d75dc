"""What the camera sees of the empty cell, per pixel: the known scene beside the belt.

Side guides, rails, the belt's edges and the floor beyond are as much a part of the
cell as the belt, and the frames of the empty belt show them. :class:`StaticScene`
keeps, per pixel, the nearest depth seen in those frames and the noise of one frame
there; the pipeline (:func:`tofcell.app.vision.scene.belt_depth_bounds`) then counts a
pixel that saw something other than the belt as foreground only when it is nearer
than that by several times its noise: a guide, a guide's edge where its pixels mix
with the floor, or the belt hidden behind it never become objects, while an object in
front of them still does.
"""

from __future__ import annotations

import base64
import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tofcell.calib.errors import CalibrationError

#: depths are kept in units of 0.1 mm (up to 6.5 m), 0 = never valid
_DEPTH_UNIT_M = 1e-4
#: noise in units of 0.01 mm (up to 655 mm)
_NOISE_UNIT_M = 1e-5


@dataclass(frozen=True, eq=False)
class StaticScene:
    """Per pixel (H, W): the nearest and the mean depth (z, m) of the empty cell (NaN:
    never valid), the noise (1 sigma, m) of one frame's depth there, and the number of
    frames they come from."""

    near_m: NDArray[np.float32]
    noise_m: NDArray[np.float32]
    mean_m: NDArray[np.float32]
    n_frames: int

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.near_m.shape
        return (int(h), int(w))

    def to_dict(self) -> dict[str, Any]:
        near = np.where(np.isfinite(self.near_m), np.round(self.near_m / _DEPTH_UNIT_M), 0).clip(
            0, 65535
        )
        noise = np.round(np.nan_to_num(self.noise_m, nan=0.0) / _NOISE_UNIT_M).clip(0, 65535)
        mean = np.where(np.isfinite(self.mean_m), np.round(self.mean_m / _DEPTH_UNIT_M), 0).clip(
            0, 65535
        )
        return {
            "shape": list(self.shape),
            "n_frames": int(self.n_frames),
            "encoding": "zlib+base64 of little-endian uint16, row-major",
            "near_depth_0.1mm": _pack(near.astype("<u2")),
            "mean_depth_0.1mm": _pack(mean.astype("<u2")),
            "noise_0.01mm": _pack(noise.astype("<u2")),
        }

    @staticmethod
    def from_dict(d: Any, where: str) -> StaticScene:
        if not isinstance(d, dict):
            raise CalibrationError(f"{where}: must be an object")
        try:
            h, w = (int(v) for v in d["shape"])
            near = _unpack(d["near_depth_0.1mm"], (h, w), f"{where}.near_depth_0.1mm")
            mean = _unpack(d["mean_depth_0.1mm"], (h, w), f"{where}.mean_depth_0.1mm")
            noise = _unpack(d["noise_0.01mm"], (h, w), f"{where}.noise_0.01mm")
            n_frames = int(d["n_frames"])
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: missing or malformed field ({e})") from None
        near_m = np.where(near > 0, near * _DEPTH_UNIT_M, np.nan).astype(np.float32)
        mean_m = np.where(mean > 0, mean * _DEPTH_UNIT_M, np.nan).astype(np.float32)
        return StaticScene(near_m, (noise * _NOISE_UNIT_M).astype(np.float32), mean_m, n_frames)


def _pack(a: NDArray[Any]) -> str:
    return base64.b64encode(zlib.compress(np.ascontiguousarray(a).tobytes(), 6)).decode("ascii")


def _unpack(text: Any, shape: tuple[int, int], where: str) -> NDArray[np.float64]:
    if not isinstance(text, str):
        raise CalibrationError(f"{where}: must be a string")
    try:
        raw = zlib.decompress(base64.b64decode(text, validate=True))
    except (ValueError, zlib.error) as e:
        raise CalibrationError(f"{where}: cannot decode ({e})") from None
    if len(raw) != 2 * shape[0] * shape[1]:
        raise CalibrationError(
            f"{where}: holds {len(raw) // 2} values, the shape {shape[0]}x{shape[1]} needs "
            f"{shape[0] * shape[1]}"
        )
    return np.frombuffer(raw, dtype="<u2").reshape(shape).astype(np.float64)


def static_scene(
    stack_m: NDArray[np.float32],
    noise_m: NDArray[np.float64],
    mean_m: NDArray[np.float32],
    min_valid_share: float,
) -> StaticScene:
    """The static scene of a stack (N, H, W) of empty frames' depths (NaN invalid): the
    nearest depth of each pixel valid in at least ``min_valid_share`` of them, the given
    mean depth and noise per pixel (:func:`tofcell.calib.calibration.block_noise`)."""
    n = stack_m.shape[0]
    count = np.isfinite(stack_m).sum(axis=0)
    enough = count >= max(1, math.ceil(min_valid_share * n))
    with np.errstate(all="ignore"):
        near = np.where(
            enough, np.nanmin(np.where(np.isfinite(stack_m), stack_m, np.inf), axis=0), np.nan
        )
    near = np.where(np.isfinite(near), near, np.nan).astype(np.float32)
    return StaticScene(
        near, np.asarray(noise_m, dtype=np.float32), np.asarray(mean_m, np.float32), n
    )
