"""Where frames come from: a camera URI or a recording path, and frame ranges."""

from __future__ import annotations

from pathlib import Path

from tofcell.hw.camera import Camera, open_camera
from tofcell.hw.errors import ConfigError, EndOfStream
from tofcell.hw.frame import Frame
from tofcell.hw.recording import Topics


def to_uri(source: str) -> str:
    """A camera URI as given, or ``replay://`` for a path to a recording."""
    return source if "://" in source else f"replay://{source}"


def parse_range(text: str) -> tuple[int, int]:
    """``"A:B"`` (frame positions, B exclusive) or ``"N"`` (the first N)."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            start, stop = int(a or 0), int(b)
        else:
            start, stop = 0, int(text)
    except ValueError:
        raise ConfigError(f"--frames {text!r}: expected START:STOP or N (whole numbers)") from None
    if start < 0 or stop <= start:
        raise ConfigError(f"--frames {text!r}: need 0 <= START < STOP")
    return start, stop


def grab_range(camera: Camera, start: int, stop: int, timeout_s: float) -> list[Frame]:
    """Frames at positions ``start`` .. ``stop - 1`` of an open camera's stream."""
    frames = []
    for i in range(stop):
        try:
            f = camera.grab(timeout_s)
        except EndOfStream:
            break
        if i >= start:
            frames.append(f)
    if len(frames) < stop - start:
        raise ConfigError(
            f"{camera.uri}: asked for frames {start}:{stop}, the stream has only "
            f"{start + len(frames)}"
        )
    return frames


def grab_frames(source: str, start: int, stop: int, timeout_s: float) -> list[Frame]:
    """Frames ``start`` .. ``stop - 1`` of a recording path or camera URI."""
    with open_camera(to_uri(source)) as cam:
        return grab_range(cam, start, stop, timeout_s)


def count_frames(path: Path, topics: Topics) -> int:
    """Depth messages in a recording (from its summary; 0 if it has none)."""
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - only for the progress bar
        return 0
    if summary is None or summary.statistics is None:
        return 0
    ids = [c.id for c in summary.channels.values() if c.topic == topics.depth]
    return sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)
