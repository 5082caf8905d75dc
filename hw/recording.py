"""MCAP recordings of ToF frames in Foxglove conventions.

Layout (any tool may write it; tofcell writes it so):

* ``/tof/depth`` — ``foxglove.RawImage``, z-depth, ``32FC1`` in metres (NaN or 0
  invalid) or ``16UC1`` in millimetres (0 invalid). ``timestamp`` = device time of
  the capture; the MCAP log time = host time; the MCAP ``sequence`` = frame counter.
* ``/tof/amplitude`` — ``foxglove.RawImage`` (``32FC1``, ``16UC1``/``mono16`` or
  ``mono8``), same ``timestamp`` as its depth image. Optional.
* ``/tof/camera_info`` — ``foxglove.CameraCalibration`` (K, D, plumb_bob), at
  least once before the first depth image.

Encodings read: ``protobuf`` (foxglove-schemas-protobuf), ``json`` (Foxglove's
JSON schemas, ``bytes`` fields in base64) and ``cdr``: ROS 2 bags with
``sensor_msgs/msg/Image`` and ``sensor_msgs/msg/CameraInfo`` (mcap-ros2-support).
Topic names are configurable (``replay://PATH?depth_topic=...&info_topic=...``).
"""

from __future__ import annotations

import base64
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
import zstandard
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.exceptions import McapError
from mcap_protobuf.writer import Writer as ProtobufWriter
from numpy.typing import NDArray

from tofcell.hw.errors import ConfigError, RecordingError
from tofcell.hw.files import open_output
from tofcell.hw.frame import Frame
from tofcell.hw.intrinsics import DISTORTION_MODEL, Intrinsics

DEPTH_ENCODINGS = ("32FC1", "16UC1")


@dataclass(frozen=True)
class Topics:
    depth: str = "/tof/depth"
    amplitude: str = "/tof/amplitude"
    camera_info: str = "/tof/camera_info"


def _stamp(msg: Any, ns: int) -> None:
    msg.timestamp.seconds = ns // 1_000_000_000
    msg.timestamp.nanos = ns % 1_000_000_000


def raw_image(image: NDArray[Any], encoding: str, stamp_ns: int, frame_id: str) -> RawImage:
    """Encode an (H, W) array as a ``foxglove.RawImage`` (little-endian)."""
    msg = RawImage()
    _stamp(msg, stamp_ns)
    msg.frame_id = frame_id
    msg.height, msg.width = image.shape
    msg.encoding = encoding
    data = np.ascontiguousarray(image).astype(image.dtype.newbyteorder("<"), copy=False)
    msg.step = data.strides[0]
    msg.data = data.tobytes()
    return msg


def camera_calibration(intr: Intrinsics, stamp_ns: int, frame_id: str) -> CameraCalibration:
    msg = CameraCalibration()
    _stamp(msg, stamp_ns)
    msg.frame_id = frame_id
    msg.width, msg.height = intr.width, intr.height
    msg.distortion_model = DISTORTION_MODEL
    msg.D.extend(intr.distortion)
    msg.K.extend(intr.K.ravel().tolist())
    msg.R.extend(np.eye(3).ravel().tolist())
    P = np.zeros((3, 4))
    P[:, :3] = intr.K
    msg.P.extend(P.ravel().tolist())
    return msg


def depth_to_u16_mm(depth_m: NDArray[np.float32]) -> NDArray[np.uint16]:
    """z-depth in metres (NaN invalid) to ``16UC1`` millimetres (0 invalid)."""
    mm = np.rint(np.nan_to_num(depth_m, nan=0.0) * 1000.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


class RecordingWriter:
    """Writes frames to an MCAP file as ``foxglove.RawImage`` + ``CameraCalibration``.

    ``depth_encoding`` ``32FC1`` (default) keeps every bit of the float32 depth;
    ``16UC1`` stores whole millimetres, as most ToF cameras deliver.

    The file is written through :mod:`tofcell.hw.files`: :meth:`close` completes it
    (an existing file is replaced only then, by the complete recording), :meth:`abort`
    drops it (the old file stays as it was); leaving a ``with`` block by an exception
    aborts. A write error (a full disk) is an :class:`~tofcell.hw.files.OutputError`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        topics: Topics | None = None,
        depth_encoding: str = "32FC1",
    ) -> None:
        if depth_encoding not in DEPTH_ENCODINGS:
            raise ConfigError(f"depth encoding {depth_encoding!r}: use one of {DEPTH_ENCODINGS}")
        self.path = Path(path)
        self.topics = topics or Topics()
        self.depth_encoding = depth_encoding
        self._out = open_output(self.path)
        self._file: IO[bytes] = self._out.file
        self._writer = ProtobufWriter(self._file)
        self._last_intrinsics: Intrinsics | None = None
        self.n_frames = 0

    def write(self, frame: Frame) -> None:
        try:
            self._write(frame)
        except OSError as e:
            raise self._out.error(e) from None

    def _write(self, frame: Frame) -> None:
        t = frame.host_ns
        if frame.intrinsics != self._last_intrinsics:
            self._writer.write_message(
                self.topics.camera_info,
                camera_calibration(frame.intrinsics, frame.device_ns, frame.frame_id),
                log_time=t,
                publish_time=t,
            )
            self._last_intrinsics = frame.intrinsics
        seq = frame.counter & 0xFFFFFFFF
        if self.depth_encoding == "32FC1":
            depth = raw_image(frame.depth_m, "32FC1", frame.device_ns, frame.frame_id)
        else:
            depth = raw_image(
                depth_to_u16_mm(frame.depth_m), "16UC1", frame.device_ns, frame.frame_id
            )
        self._writer.write_message(
            self.topics.depth, depth, log_time=t, publish_time=t, sequence=seq
        )
        if frame.amplitude is not None:
            amp = raw_image(frame.amplitude, "32FC1", frame.device_ns, frame.frame_id)
            self._writer.write_message(
                self.topics.amplitude, amp, log_time=t, publish_time=t, sequence=seq
            )
        self.n_frames += 1

    def attach(
        self, name: str, data: bytes, media_type: str = "application/json", log_time_ns: int = 0
    ) -> None:
        try:
            self._writer.add_attachment(0, log_time_ns, name, media_type, data)
        except OSError as e:
            raise self._out.error(e) from None

    def close(self) -> None:
        """Complete the recording and put it in place."""
        if self._out.done:
            return
        try:
            self._writer.finish()
        except OSError as e:
            raise self._out.error(e) from None
        self._out.commit()

    def abort(self) -> None:
        """Drop what was written: an existing file at the path stays as it was."""
        self._out.discard()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.abort()


# ----------------------------------------------------------------------------------------
# decoding


@dataclass(frozen=True)
class DecodedImage:
    stamp_ns: int
    width: int
    height: int
    encoding: str
    step: int
    data: bytes
    frame_id: str


def _json_stamp(d: Any) -> int:
    if not isinstance(d, dict):
        return 0
    return int(d.get("sec", 0)) * 1_000_000_000 + int(d.get("nsec", d.get("nanos", 0)) or 0)


#: ROS 2's message types of images and camera calibrations (encoding "cdr")
ROS2_IMAGE = "sensor_msgs/msg/Image"
ROS2_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"


def _ros2(schema: Any, data: bytes) -> Any:
    """A ROS 2 (CDR) message decoded by mcap-ros2-support, by its schema's msgdef
    (decoders cached per schema)."""
    from mcap_ros2.decoder import DecoderFactory

    key = (schema.id, schema.name, schema.data)
    dec = _ROS2_DECODERS.get(key)
    if dec is None:
        dec = DecoderFactory().decoder_for("cdr", schema)
        if dec is None:
            raise ValueError(f"no ROS 2 decoder for schema {schema.name!r}")
        _ROS2_DECODERS[key] = dec
    return dec(data)


_ROS2_DECODERS: dict[Any, Any] = {}


def decode_image(encoding: str, schema_name: str, data: bytes, schema: Any = None) -> DecodedImage:
    """Decode a ``foxglove.RawImage`` in protobuf or JSON encoding, or a ROS 2
    ``sensor_msgs/msg/Image`` (CDR; ``schema`` the MCAP schema record)."""
    if encoding == "cdr" and schema_name == ROS2_IMAGE and schema is not None:
        m = _ros2(schema, data)
        if m.is_bigendian:
            raise ValueError("big-endian images are not supported")
        return DecodedImage(
            int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec),
            int(m.width),
            int(m.height),
            str(m.encoding),
            int(m.step),
            bytes(m.data),
            str(m.header.frame_id),
        )
    if schema_name != "foxglove.RawImage":
        raise ValueError(f"schema {schema_name!r} is not foxglove.RawImage")
    if encoding == "protobuf":
        m = RawImage.FromString(data)
        return DecodedImage(
            m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos,
            m.width,
            m.height,
            m.encoding,
            m.step,
            m.data,
            m.frame_id,
        )
    if encoding == "json":
        d = json.loads(data)
        return DecodedImage(
            _json_stamp(d.get("timestamp")),
            int(d["width"]),
            int(d["height"]),
            str(d["encoding"]),
            int(d["step"]),
            base64.b64decode(d["data"]),
            str(d.get("frame_id", "")),
        )
    raise ValueError(f"message encoding {encoding!r} is not supported (protobuf, json)")


def decode_calibration(
    encoding: str, schema_name: str, data: bytes, schema: Any = None
) -> Intrinsics:
    """Decode a ``foxglove.CameraCalibration`` (protobuf or JSON) or a ROS 2
    ``sensor_msgs/msg/CameraInfo`` (CDR) to :class:`Intrinsics`."""
    d: dict[str, Any]
    if encoding == "cdr" and schema_name == ROS2_CAMERA_INFO and schema is not None:
        m = _ros2(schema, data)
        d = {
            "width": int(m.width),
            "height": int(m.height),
            "K": [float(v) for v in m.k],
            "D": [float(v) for v in m.d],
            "distortion_model": str(m.distortion_model),
        }
    elif schema_name != "foxglove.CameraCalibration":
        raise ValueError(f"schema {schema_name!r} is not foxglove.CameraCalibration")
    elif encoding == "protobuf":
        m = CameraCalibration.FromString(data)
        d = {
            "width": m.width,
            "height": m.height,
            "K": list(m.K),
            "D": list(m.D),
            "distortion_model": m.distortion_model,
        }
    elif encoding == "json":
        d = json.loads(data)
    else:
        raise ValueError(f"message encoding {encoding!r} is not supported (protobuf, json)")
    model = d.get("distortion_model") or DISTORTION_MODEL
    if not d.get("D"):
        d["D"] = [0.0] * 5
    d["distortion_model"] = model
    try:
        return Intrinsics.from_dict(d, where="camera calibration")
    except ConfigError as e:
        raise ValueError(str(e)) from None


_PIXEL: dict[str, np.dtype[Any]] = {
    "32FC1": np.dtype("<f4"),
    "16UC1": np.dtype("<u2"),
    "mono16": np.dtype("<u2"),
    "mono8": np.dtype("u1"),
}


def image_array(img: DecodedImage, allowed: tuple[str, ...]) -> NDArray[Any]:
    """The pixels of a decoded image as an (H, W) array, checking size and step."""
    if img.encoding not in allowed:
        raise ValueError(f"image encoding {img.encoding!r} is not one of {', '.join(allowed)}")
    dt = _PIXEL[img.encoding]
    row = img.width * dt.itemsize
    if img.width <= 0 or img.height <= 0:
        raise ValueError(f"image size {img.width}x{img.height} is empty")
    if img.step < row:
        raise ValueError(f"step {img.step} is less than width*{dt.itemsize} = {row}")
    if len(img.data) < img.step * (img.height - 1) + row:
        raise ValueError(
            f"data has {len(img.data)} bytes, {img.width}x{img.height} {img.encoding} "
            f"with step {img.step} needs {img.step * img.height}"
        )
    buf = np.frombuffer(img.data, dtype=np.uint8, count=img.step * (img.height - 1) + row)
    rows = np.lib.stride_tricks.as_strided(buf, (img.height, row), (img.step, 1))
    return np.ascontiguousarray(rows).view(dt).reshape(img.height, img.width)


def depth_from_image(img: DecodedImage) -> NDArray[np.float32]:
    """z-depth in metres, float32, NaN invalid, from ``32FC1`` (m) or ``16UC1`` (mm)."""
    a = image_array(img, DEPTH_ENCODINGS)
    if img.encoding == "16UC1":
        d = a.astype(np.float32) * np.float32(0.001)
        d[a == 0] = np.nan
        return d
    d = a.astype(np.float32)
    d[~(d > 0)] = np.nan  # 0, negative and NaN are invalid
    d[np.isinf(d)] = np.nan
    return d


def amplitude_from_image(img: DecodedImage) -> NDArray[np.float32]:
    return image_array(img, ("32FC1", "16UC1", "mono16", "mono8")).astype(np.float32)


# ----------------------------------------------------------------------------------------
# attachments

#: the attachment ``tofcell sim`` writes with the run's ground truth
GROUND_TRUTH = "ground_truth.json"


def attachment(path: str | os.PathLike[str], name: str) -> bytes | None:
    """The attachment ``name`` of a recording (None: there is none, or the file has no
    readable summary to find attachments by)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            for att in make_reader(f, validate_crcs=True).iter_attachments():
                if att.name == name:
                    return bytes(att.data)
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror or e})") from None
    except Exception:  # noqa: BLE001 - no attachment index (a cut file): none
        return None
    return None


#: what reading an MCAP file can raise when the file (not our code) is at fault: the
#: reader's records and CRCs, a cut file, the decompressors (lz4: RuntimeError), a
#: message that does not parse
READ_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    ValueError,
    KeyError,
    RuntimeError,
    EOFError,
    struct.error,
    zstandard.ZstdError,
)


def describe_read_error(e: Exception) -> str:
    """What an error of the mcap reader (or its decompressors, decoders) means, in one
    phrase: a cut or damaged file says so."""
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
            "CRCValidationError",
        )
        or "truncat" in text.lower()
        or "decompress" in text.lower()  # lz4's RuntimeError("LZ4F_decompress failed ...")
    ):
        return f"file is truncated or corrupt ({text})"
    if name == "DecodeError":
        return f"message cannot be decoded ({text})"
    return text


def json_messages(path: str | os.PathLike[str], topic: str) -> list[Any]:
    """The JSON messages of ``topic`` in log-time order (a tofcell log's
    ``/cell/results``, ``/cell/status``); RecordingError naming the file and message if
    one is not JSON."""
    from mcap.reader import make_reader

    out: list[Any] = []
    try:
        with open(path, "rb") as f:
            for i, (_, channel, message) in enumerate(
                make_reader(f, validate_crcs=True).iter_messages(topics=[topic])
            ):
                if channel.message_encoding != "json":
                    raise RecordingError(f"{path}: topic {topic} is not JSON")
                try:
                    out.append(json.loads(message.data))
                except ValueError as e:
                    raise RecordingError(
                        f"{path}: topic {topic} message {i}: not JSON ({e})"
                    ) from None
    except RecordingError:
        raise
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror or e})") from None
    except READ_ERRORS as e:  # the file's fault: one line (a bug of ours: a traceback)
        raise RecordingError(f"{path}: {describe_read_error(e)}") from None
    return out


def ground_truth(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The simulator's ground truth attached to a recording (None: there is none, or
    the file has no readable summary to find attachments by)."""
    data = attachment(path, GROUND_TRUTH)
    if data is None:
        return None
    try:
        truth = json.loads(data)
    except ValueError as e:
        raise RecordingError(f"{path}: {GROUND_TRUTH} is not valid JSON ({e})") from None
    if not isinstance(truth, dict):
        raise RecordingError(f"{path}: {GROUND_TRUTH} is not a JSON object")
    return truth
