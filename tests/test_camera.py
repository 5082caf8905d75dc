"""The camera interface: URIs, lifecycle, frame validation."""

from __future__ import annotations

import numpy as np
import pytest

from tofcell.hw.camera import Camera, open_camera, parse_uri
from tofcell.hw.errors import CameraError, ConfigError, FrameError
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import Intrinsics


class ListCamera(Camera):
    """A test backend behind the interface: hands out prepared frames."""

    def __init__(self, frames: list[Frame]) -> None:
        super().__init__("list://")
        self.frames = frames

    def _open_internal(self) -> None:
        pass

    def _close_internal(self) -> None:
        pass

    def _grab_internal(self, timeout_s: float) -> Frame:
        return self.frames.pop(0)


INTR = Intrinsics(4, 3, 3.0, 3.0, 1.5, 1.0)


def frame(counter: int, ns: int, depth: np.ndarray | None = None) -> Frame:
    d = np.ones((3, 4), np.float32) if depth is None else depth
    return Frame(d, None, ns, ns, counter, INTR)


def test_uri_parsing_and_unknown_schemes() -> None:
    assert parse_uri("sim://default?seed=3") == ("sim", "default", {"seed": "3"})
    assert parse_uri("replay:///data/a%20b.mcap")[1] == "/data/a b.mcap"
    with pytest.raises(ConfigError, match="unknown scheme 'gige'"):
        open_camera("gige://1.2.3.4")
    with pytest.raises(ConfigError, match="no scheme"):
        open_camera("default")
    with pytest.raises(ConfigError, match="seed='x' is not an integer"):
        open_camera("sim://empty?seed=x")


def test_grab_validates_frames_and_keeps_counters_monotonic() -> None:
    cam = ListCamera(
        [
            frame(1, 10),
            frame(1, 20),
            frame(2, 5),
            frame(3, 30, np.ones((2, 2), np.float32)),
            frame(4, 40),
        ]
    )
    with pytest.raises(CameraError, match="not open"):
        cam.grab()
    with cam:
        assert cam.grab().counter == 1
        with pytest.raises(FrameError, match="counter went from 1 to 1"):
            cam.grab()
        with pytest.raises(FrameError, match="device time went back"):
            cam.grab()
        with pytest.raises(FrameError, match=r"depth is float32 \(2, 2\)"):
            cam.grab()
        assert cam.grab().counter == 4  # the stream stays usable after a bad frame
