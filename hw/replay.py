"""``replay://PATH.mcap`` — a recording as a camera (the librealsense idea).

URI parameters: ``realtime=1`` paces frames by their log times (default 0: as fast
as asked); ``depth_topic``, ``amplitude_topic``, ``info_topic`` override the
default topic names (:class:`hw.recording.Topics`).

Depth and amplitude images are paired by their ``timestamp``. The frame counter
is the MCAP ``sequence`` of the depth message where it increases, else the
previous counter + 1. Any problem in the file raises one :class:`RecordingError`
naming the file, topic and message index; frames before it were already delivered.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import numpy as np
from mcap.reader import McapReader, NonSeekingReader, make_reader
from numpy.typing import NDArray

from hw.camera import Camera, bool_param
from hw.errors import EndOfStream, RecordingError
from hw.frame import Frame
from hw.intrinsics import Intrinsics
from hw.recording import (
    DecodedImage,
    Topics,
    amplitude_from_image,
    decode_calibration,
    decode_image,
    depth_from_image,
)


def read_frames(path: str | Path, topics: Topics | None = None) -> Iterator[Frame]:
    """Yield the frames of an MCAP recording in log-time order."""
    topics = topics or Topics()
    path = Path(path)
    try:
        f: IO[bytes] = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None
    with f:
        yield from _frames(path, f, topics)


def _frames(path: Path, f: IO[bytes], topics: Topics) -> Iterator[Frame]:
    intr: Intrinsics | None = None
    pending: tuple[NDArray[np.float32], DecodedImage, int, int, int] | None = None
    amps: dict[int, NDArray[np.float32]] = {}
    counter = -1
    n_depth = 0
    index = {topics.depth: 0, topics.amplitude: 0, topics.camera_info: 0}
    seen_amplitude = False

    def frame_of(
        p: tuple[NDArray[np.float32], DecodedImage, int, int, int], amp: NDArray[np.float32] | None
    ) -> Frame:
        depth, img, log_ns, cnt, _ = p
        assert intr is not None
        return Frame(depth, amp, img.stamp_ns, log_ns, cnt, intr, img.frame_id or "tof")

    where = "the file header"
    try:
        wanted = [topics.depth, topics.amplitude, topics.camera_info]
        reader: McapReader = make_reader(f)
        try:
            summary = reader.get_summary()
        except Exception:  # noqa: BLE001 - no readable summary (a cut file): stream it
            summary = None
        if summary is None:
            # file order; what precedes a cut or a corrupt record is still delivered
            f.seek(0)
            messages = NonSeekingReader(f).iter_messages(topics=wanted, log_time_order=False)
            amp_channel = None
        else:
            messages = reader.iter_messages(topics=wanted, log_time_order=True)
            amp_channel = topics.amplitude in {c.topic for c in summary.channels.values()}
        for schema, channel, message in messages:
            topic = channel.topic
            i = index[topic]
            index[topic] = i + 1
            where = f"topic {topic} message {i}"
            enc = channel.message_encoding
            sname = schema.name if schema is not None else ""
            if topic == topics.camera_info:
                intr = decode_calibration(enc, sname, message.data)
                continue
            img = decode_image(enc, sname, message.data)
            if topic == topics.amplitude:
                seen_amplitude = True
                amp = amplitude_from_image(img)
                if pending is not None and pending[1].stamp_ns == img.stamp_ns:
                    _check_size(amp, pending[0], path, where)
                    yield frame_of(pending, amp)
                    pending = None
                else:
                    amps[img.stamp_ns] = amp
                    while len(amps) > 8:
                        amps.pop(next(iter(amps)))
                continue
            # depth
            if intr is None:
                raise ValueError(
                    f"no foxglove.CameraCalibration on {topics.camera_info} before this image "
                    "(missing calibration)"
                )
            depth = depth_from_image(img)
            if depth.shape != intr.shape:
                raise ValueError(
                    f"image is {img.width}x{img.height} but the camera calibration says "
                    f"{intr.width}x{intr.height}"
                )
            n_depth += 1
            if pending is not None:
                yield frame_of(pending, None)
                pending = None
            counter = message.sequence if message.sequence > counter else counter + 1
            entry = (depth, img, message.log_time, counter, i)
            amp_now = amps.pop(img.stamp_ns, None)
            if amp_now is not None:
                _check_size(amp_now, depth, path, where)
                yield frame_of(entry, amp_now)
            elif not seen_amplitude and amp_channel is False:
                yield frame_of(entry, None)
            else:
                pending = entry
    except RecordingError:
        raise
    except Exception as e:
        raise RecordingError(f"{path}: {where}: {_describe(e)}") from e
    if pending is not None:
        yield frame_of(pending, None)
    if n_depth == 0:
        raise RecordingError(f"{path}: no depth images on topic {topics.depth}")


def _check_size(
    amp: NDArray[np.float32], depth: NDArray[np.float32], path: Path, where: str
) -> None:
    if amp.shape != depth.shape:
        raise RecordingError(
            f"{path}: {where}: amplitude image {amp.shape[1]}x{amp.shape[0]} does not match "
            f"depth image {depth.shape[1]}x{depth.shape[0]} (size mismatch)"
        )


def _describe(e: Exception) -> str:
    name = type(e).__name__
    text = str(e) or name
    if (
        name
        in (
            "EndOfFile",
            "InvalidMagic",
            "RecordLengthLimitExceeded",
            "error",
            "EOFError",
            "ZstdError",
        )
        or "truncat" in text.lower()
    ):
        return f"file is truncated or corrupt ({text})"
    if name == "DecodeError":
        return f"message cannot be decoded ({text})"
    return text


class ReplayCamera(Camera):
    """Frames from an MCAP recording, through the same interface as a live camera."""

    def __init__(self, uri: str, path: Path, topics: Topics, realtime: bool = False) -> None:
        super().__init__(uri)
        self.path = path
        self.topics = topics
        self.realtime = realtime
        self._it: Iterator[Frame] | None = None
        self._first_log: int | None = None
        self._t0 = 0.0

    @classmethod
    def from_uri(cls, uri: str, target: str, params: dict[str, str]) -> ReplayCamera:
        d = Topics()
        topics = Topics(
            params.get("depth_topic", d.depth),
            params.get("amplitude_topic", d.amplitude),
            params.get("info_topic", d.camera_info),
        )
        return cls(uri, Path(target), topics, bool_param(params, "realtime", False, uri))

    def _open_internal(self) -> None:
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        self._it = read_frames(self.path, self.topics)
        self._first_log = None

    def _close_internal(self) -> None:
        if self._it is not None:
            self._it.close()  # type: ignore[attr-defined]
            self._it = None

    def _grab_internal(self, timeout_s: float) -> Frame:
        assert self._it is not None
        try:
            frame = next(self._it)
        except StopIteration:
            raise EndOfStream(f"{self.uri}: end of recording") from None
        if self.realtime:
            if self._first_log is None:
                self._first_log, self._t0 = frame.host_ns, time.monotonic()
            delay = self._t0 + (frame.host_ns - self._first_log) * 1e-9 - time.monotonic()
            if delay > 0:
                time.sleep(min(delay, timeout_s))
        return frame
