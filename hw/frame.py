"""The frame record that every camera backend produces."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tofcell.hw.intrinsics import Intrinsics


@dataclass(frozen=True, eq=False)
class Frame:
    """One depth + amplitude capture.

    Attributes:
        depth_m: ndarray (H, W), float32, z-depth in metres (REP 118); NaN where invalid.
        amplitude: ndarray (H, W), float32, modulation amplitude in sensor counts, or
            None when the source has none. Not calibrated across cameras.
        device_ns: capture time on the device clock, ns (monotonic per stream).
        host_ns: time the host received the frame, ns (Unix epoch for live cameras;
            the recorded log time for replays).
        counter: frame counter of the stream, strictly increasing.
        intrinsics: the intrinsics the pixels belong to.
        frame_id: coordinate frame name of the camera.
    """

    depth_m: NDArray[np.float32]
    amplitude: NDArray[np.float32] | None
    device_ns: int
    host_ns: int
    counter: int
    intrinsics: Intrinsics
    frame_id: str = "tof"

    @property
    def valid(self) -> NDArray[np.bool_]:
        """Mask (H, W) of pixels with a valid depth."""
        return np.isfinite(self.depth_m)

    @property
    def valid_share(self) -> float:
        """Share of pixels with a valid depth, 0..1."""
        return float(np.count_nonzero(self.valid)) / self.depth_m.size
