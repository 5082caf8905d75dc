"""The MCAP log: every frame, detection, result, status and log line of a run, in
files that Foxglove opens and ``tofcell replay`` replays.

The writer runs behind its own bounded queue and thread (:class:`LogSink`): a slow
or full disk never stalls the frame loop or the PLC interface. What could not be
logged is counted (the sink's ``dropped`` and ``errors``, and so the PLC's
``LOGGING_OK`` bit) and the writer tries again with a new file every
``retry_s``.

Channels (protobuf with the standard Foxglove schemas where one exists, JSON with a
JSON Schema otherwise):

- ``/tof/depth`` ``foxglove.RawImage`` 16UC1 (mm, 0 invalid) when that is lossless
  (a camera's whole mm), else 32FC1 (``depth_encoding``);
  ``/tof/amplitude`` ``foxglove.RawImage`` 16UC1 (whole counts; 32FC1 for a source
  with fractional amplitude); ``/tof/camera_info``
  ``foxglove.CameraCalibration`` (first in every file and on change);
- ``/tf`` ``foxglove.FrameTransform``: the belt frame from the calibration (parent
  ``belt``, child the camera's frame id), first in every file;
- ``/cell/scene`` ``foxglove.SceneUpdate``: one cube per object in view, labelled,
  in the belt frame (Foxglove's 3D panel shows the belt);
- ``/cell/objects`` (per frame: the detections), ``/cell/results`` (every result as
  ``tofcell replay --results`` writes it), ``/cell/plc`` (what happened at the PLC
  interface: results queued with their result id and track id, lost, acknowledged,
  commands, clients), ``/cell/status`` (health, counters),
  ``/log`` ``foxglove.Log`` (the process' log records at INFO and above).

Every file starts with the calibration (attachment ``calibration.json``) and the
model's metadata (``model.json``) and a metadata record ``tofcell`` (version,
source, classes), so that one file replays on its own. Files are written as
``NAME.mcap.active`` and renamed to ``NAME.mcap`` when complete (rotation by size
and duration, as rosbag2's max bag size and duration); the oldest complete files are
deleted while the folder, with room for the next file at its full size, would hold
more than ``max_total_mb``, or the disk has less than ``min_free_mb`` free (the file
just completed is kept). Chunks are compressed (``compression``; docs/benchmarks.md
says why lz4): after a crash the chunks completed before it are recoverable
(``tofcell recover``, ``mcap recover``).
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Annotated, Any, Literal

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from tofcell.app.records import FrameReport, Result, RunContext, SinkHealth, Stats, Status
from tofcell.app.sinks.base import Overflow, Sink, ThreadedSink
from tofcell.calib.calibration import BeltCalibration
from tofcell.hw.faults import FaultCause
from tofcell.hw.frame import Frame
from tofcell.hw.recording import Topics, camera_calibration, depth_to_u16_mm, raw_image
from tofcell.hw.settings import Checked, Ge, Gt

log = logging.getLogger("tofcell.log")

ACTIVE = ".active"

_MS = {"type": ["number", "null"], "description": "ms (null: no frame in the interval)"}
_COUNT = {"type": "integer", "minimum": 0}
_CAUSES = [c.value for c in FaultCause]

#: ``/cell/status``'s ``health`` (:class:`~tofcell.app.records.Health`)
_HEALTH_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "percentiles over the status interval, queues, camera, outputs",
    "properties": {
        **{f"{what}_ms_p{p}": _MS for what in ("frame", "latency") for p in (50, 95, 99)},
        "samples": _COUNT,
        "capture_queue_depth": _COUNT,
        "capture_queue_size": _COUNT,
        "camera": {"enum": ["not_open", "open", "no_frames", "absent"]},
        "camera_faults": _COUNT,
        "camera_fault": {
            "enum": [*_CAUSES, None],
            "description": "why the camera gives no frames now (its backend's cause; null: "
            "frames come, or a source without causes)",
        },
        "camera_fault_message": {"type": "string"},
        "camera_last_fault": {
            "enum": [*_CAUSES, None],
            "description": "the camera's latest fault in this run (null: none)",
        },
        "camera_reconnects": _COUNT,
        "logging_ok": {"type": "boolean"},
        "sinks": {
            "type": "object",
            "additionalProperties": {
                "type": "object",
                "properties": {
                    "queue_depth": _COUNT,
                    "queue_size": _COUNT,
                    "bytes_written": _COUNT,
                    "faults": _COUNT,
                    "clients": _COUNT,
                },
                "required": ["queue_depth", "queue_size"],
                "additionalProperties": False,
            },
        },
    },
    "required": ["frame_ms_p50", "latency_ms_p50", "samples", "camera", "sinks"],
    "additionalProperties": False,
}


#: the JSON channels and their JSON Schemas (documented in docs/logging.md)
JSON_CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/cell/objects": (
        "tofcell.FrameObjects",
        {
            "type": "object",
            "properties": {
                "counter": {"type": "integer"},
                "device_ns": {"type": "integer"},
                "reason": {"type": ["string", "null"]},
                "objects": {"type": "array", "items": {"type": "object"}},
                "belt_speed_override_m_s": {
                    "type": ["number", "null"],
                    "description": "the PLC's belt speed in force (null: measured)",
                },
                "next_track_id": {
                    "type": "integer",
                    "description": "the tracker's next track id before this frame",
                },
                "next_result_id": {
                    "type": "integer",
                    "description": "the next result id before this frame",
                },
                "track_speeds_m_s": {
                    "type": "array",
                    "items": {"type": "number"},
                    "description": "the finished tracks' speeds (m/s) the belt speed is "
                    "the median of, before this frame: first in every file and where "
                    "they change",
                },
            },
        },
    ),
    "/cell/results": (
        "tofcell.Result",
        {
            "type": "object",
            "description": "one finalised object, as the PLC gets it (docs/logging.md); "
            "one withheld from the PLC has no result_id",
            "properties": {
                "result_id": {"type": "integer", "minimum": 1},
                "track_id": {"type": "integer"},
                "t_first_ns": {"type": "integer"},
                "t_last_ns": {"type": "integer"},
                "n_frames": {"type": "integer"},
                "n_whole": {"type": "integer"},
                "kind": {"enum": ["box", "object"]},
                "length_mm": {"type": "number"},
                "width_mm": {"type": "number"},
                "height_mm": {"type": "number"},
                "volume_l": {"type": "number"},
                "yaw_deg": {"type": "number"},
                "x_mm": {"type": "number"},
                "y_mm": {"type": "number"},
                "speed_mm_s": {"type": "number"},
                "heading_deg": {"type": "number"},
                "quality": {"type": "number"},
                "truncated": {"type": "boolean"},
                "class_id": {"type": "integer"},
                "class_name": {"type": "string"},
                "confidence": {"type": "number"},
                "camera_moved": {
                    "const": True,
                    "description": "in doubt: the drift check had confirmed that the camera "
                    "moved (absent: not in doubt)",
                },
                "withheld": {
                    "const": True,
                    "description": "in doubt and not published to the PLC "
                    "(runner.results_in_doubt): no result_id",
                },
            },
            "required": ["track_id", "t_last_ns", "kind", "length_mm"],
            "additionalProperties": False,
        },
    ),
    "/cell/status": (
        "tofcell.Status",
        {
            "type": "object",
            "description": "the status interval's health, timings and counters",
            "properties": {
                "counter": {"type": "integer"},
                "fps": {"type": "number"},
                "valid_share": {"type": "number"},
                "occupied_share": {"type": "number"},
                "in_view": {"type": "integer"},
                "drift_offset_mm": {"type": ["number", "null"]},
                "drift_tilt_deg": {"type": ["number", "null"]},
                "drift_lateral_mm": {"type": ["number", "null"]},
                "drift_yaw_deg": {"type": ["number", "null"]},
                "drift_along_mm": {"type": ["number", "null"]},
                "moved": {"type": "boolean"},
                "in_doubt": {
                    "type": "boolean",
                    "description": "results are in doubt: the camera moved (latched until "
                    "a new calibration)",
                },
                "frame_ms_mean": {"type": "number"},
                "frame_ms_max": {"type": "number"},
                "no_frames_s": {
                    "type": "number",
                    "description": "seconds since the last frame when none came for a "
                    "status interval (no drift check made; the counter and shares are the "
                    "last frame's); 0: a status taken at a frame, where the drift was checked",
                },
                "counters": {
                    "type": "object",
                    "properties": {
                        "frames": {"type": "integer"},
                        "results": {"type": "integer"},
                        "lost_frames": {
                            "type": "object",
                            "additionalProperties": {"type": "integer"},
                        },
                        "sink_drops": {
                            "type": "object",
                            "additionalProperties": {"type": "integer"},
                        },
                        "sink_errors": {
                            "type": "object",
                            "additionalProperties": {"type": "integer"},
                        },
                    },
                    "additionalProperties": {"type": "integer"},
                },
                "summary": {"type": "string"},
                "health": _HEALTH_SCHEMA,
                "log_lost": {"type": "integer", "description": "events the log could not write"},
                "log_faults": {"type": "integer", "description": "the log's write faults"},
                "log_retention": {
                    "type": "object",
                    "description": "runs that lost their oldest files to retention: by "
                    "run id, the file it now begins at",
                    "additionalProperties": {"type": "integer", "minimum": 1},
                },
            },
            "required": ["counter", "fps", "counters", "summary"],
            "additionalProperties": False,
        },
    ),
    "/cell/plc": (
        "tofcell.PlcEvent",
        {
            "type": "object",
            "properties": {
                "event": {
                    "enum": [
                        "queued",
                        "lost",
                        "ack",
                        "command",
                        "connect",
                        "disconnect",
                        "closed",
                        "refused",
                        "discarded",
                    ]
                },
                "t_ns": {"type": "integer"},
                "result_id": {"type": "integer"},
                "track_id": {"type": "integer"},
                "peer": {"type": "string"},
                "already": {
                    "type": "boolean",
                    "description": "connect: the client was connected before this log began",
                },
                "reason": {
                    "type": "string",
                    "description": "closed: malformed, idle or displaced; refused: allow",
                },
                "detail": {"type": "string", "description": "closed: what was wrong"},
                "unit_id": {"type": "integer", "description": "discarded: the unit id asked"},
                "count": {
                    "type": "integer",
                    "description": "discarded: frames discarded on this connection so far",
                },
            },
            "required": ["event", "t_ns"],
        },
    ),
}


@dataclass(frozen=True)
class LogSection(Checked):
    """The MCAP log of the run (docs/logging.md)."""

    #: write the log
    enabled: bool = True
    #: folder of the log files (created); relative to the working directory
    dir: str = "logs"
    #: depth as the camera delivered it: "auto" (default) writes each frame in
    #: "16UC1" (whole mm, 0 invalid) when that holds every bit of its depth (a ToF
    #: camera's), else in "32FC1" (float metres: the simulator's sub-mm depth), so that
    #: a replay of the log reproduces the run's results exactly; "16UC1" always (whole
    #: mm: lossy for a sub-mm source, half the size) or "32FC1" always
    depth_encoding: Literal["auto", "16UC1", "32FC1"] = "auto"
    #: chunk compression: "lz4" (default: a quarter of a core at 30 fps 640x480,
    #: 103 GB/h), "zstd" (two thirds of lz4's size for twice its CPU) or "none"
    #: (docs/benchmarks.md, "Logging cost")
    compression: Literal["zstd", "lz4", "none"] = "lz4"
    #: chunk size before compression (kB): what a crash can lose at most
    chunk_kb: Annotated[int, Ge(64)] = 4096
    #: a file is completed and the next one started at this size (MB) ...
    max_file_mb: Annotated[float, Gt(0.0)] = 1024.0
    #: ... or after this many seconds
    max_file_s: Annotated[float, Gt(0.0)] = 600.0
    #: the oldest complete files are deleted while the folder (with room for the next
    #: file at max_file_mb) would hold more than this (MB)
    max_total_mb: Annotated[float, Gt(0.0)] = 20480.0
    #: ... or the disk has less than this free (MB)
    min_free_mb: Annotated[float, Ge(0.0)] = 1024.0
    #: raw frames (depth, amplitude) of every Nth frame only (1: all); detections,
    #: results and status are always logged. A replay of a decimated log runs the
    #: pipeline on the frames kept only: its tracks and results differ from the run's
    frame_every: Annotated[int, Ge(1)] = 1
    #: raw frames "all" (of every frame_every-th), or only "with_objects": while the
    #: pipeline finds objects or tracks are in view, and ``raw_margin_frames`` after.
    #: A replay of such a log gives the run's results (a frame without objects changes
    #: no track); the empty belt between objects is not kept
    raw_frames: Literal["all", "with_objects"] = "all"
    #: frames kept after the last one with objects or tracks (more than the tracker's
    #: max_missed: the replay must see a track lost as the run did)
    raw_margin_frames: Annotated[int, Ge(0)] = 15
    #: events the writer's queue holds (a slow disk: then events are dropped, counted)
    queue_size: Annotated[int, Ge(1)] = 256
    #: after a write failure (full disk, unwritable folder) try a new file this often
    retry_s: Annotated[float, Gt(0.0)] = 10.0


def _compression(name: str) -> CompressionType:
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
        name
    ]


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    w = float(np.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2.0)
    x = float(np.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2.0)
    y = float(np.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2.0)
    z = float(np.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2.0)
    x = float(np.copysign(x, R[2, 1] - R[1, 2]))
    y = float(np.copysign(y, R[0, 2] - R[2, 0]))
    z = float(np.copysign(z, R[1, 0] - R[0, 1]))
    return x, y, z, w


def belt_transform(cal: BeltCalibration, frame: Frame) -> FrameTransform:
    """The belt frame (parent ``belt``) of the camera's frame, from the calibration."""
    T = cal.T_belt_from_camera
    tf = FrameTransform()
    tf.timestamp.seconds, tf.timestamp.nanos = divmod(frame.device_ns, 1_000_000_000)
    tf.parent_frame_id = "belt"
    tf.child_frame_id = frame.frame_id
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
    q = _quaternion(T[:3, :3])
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
    return tf


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def status_record(status: Status) -> dict[str, Any]:
    """The JSON record of ``/cell/status``."""
    return {
        "counter": status.counter,
        "fps": round(status.fps, 2),
        "valid_share": round(status.valid_share, 4),
        "occupied_share": round(status.occupied_share, 4),
        "in_view": status.in_view,
        # null when the check found no free belt to measure (JSON has no NaN)
        "drift_offset_mm": _finite(status.drift.offset_mm),
        "drift_tilt_deg": _finite(status.drift.tilt_deg),
        # across and yaw from the belt edges (null: not seen); along: not observable
        "drift_lateral_mm": _finite(status.drift.lateral_mm),
        "drift_yaw_deg": _finite(status.drift.yaw_deg),
        "drift_along_mm": _finite(status.drift.along_mm),
        "moved": status.moved,
        "in_doubt": status.in_doubt,
        "frame_ms_mean": round(status.frame_ms_mean, 2),
        "frame_ms_max": round(status.frame_ms_max, 2),
        "no_frames_s": round(status.no_frames_s, 3),
        "counters": status.stats.counters(),
        "summary": status.stats.summary(),
        "health": status.health.to_dict(),
    }


#: how long a scene entity stays in Foxglove's 3D panel unless the next frame renews it
SCENE_LIFETIME_NS = 500_000_000
#: colour (r, g, b, a) of the objects in view while results are in doubt
DOUBT_RGBA = (0.9, 0.1, 0.1, 0.6)


def scene_update(report: FrameReport) -> SceneUpdate:
    """The objects in view as boxes in the belt frame (``foxglove.SceneUpdate``): one
    cube per track seen in the frame, its size and pose from that view, labelled with
    the track id and size; green once the track is confirmed, orange before; red, and
    labelled "CAMERA MOVED", while results are in doubt (the camera moved)."""
    import math

    msg = SceneUpdate()
    fr = report.frame
    for t in report.tracks:
        e = msg.entities.add()
        e.timestamp.seconds, e.timestamp.nanos = divmod(fr.device_ns, 1_000_000_000)
        e.frame_id = "belt"
        e.id = f"track-{t.track_id}"
        e.lifetime.seconds, e.lifetime.nanos = divmod(SCENE_LIFETIME_NS, 1_000_000_000)
        c = e.cubes.add()
        c.pose.position.x, c.pose.position.y, c.pose.position.z = t.x_m, t.y_m, t.height_m / 2
        half = math.radians(t.yaw_deg) / 2
        c.pose.orientation.z, c.pose.orientation.w = math.sin(half), math.cos(half)
        c.size.x, c.size.y, c.size.z = t.length_m, t.width_m, max(t.height_m, 0.001)
        c.color.r, c.color.g, c.color.b, c.color.a = (
            DOUBT_RGBA
            if report.in_doubt
            else (0.1, 0.8, 0.2, 0.6)
            if t.confirmed
            else (1.0, 0.6, 0.1, 0.6)
        )
        label = e.texts.add()
        label.pose.position.x, label.pose.position.y = t.x_m, t.y_m
        label.pose.position.z = t.height_m + 0.03
        label.pose.orientation.w = 1.0
        label.billboard = True
        label.font_size = 14
        label.scale_invariant = True
        label.color.r = label.color.g = label.color.b = label.color.a = 1.0
        kind = "box" if t.is_box else "object"
        label.text = (
            f"{t.track_id} {kind} {t.length_m * 1000:.0f}x{t.width_m * 1000:.0f}x"
            f"{t.height_m * 1000:.0f} mm"
        ) + (" CAMERA MOVED" if report.in_doubt else "")
    return msg


def whole_mm(depth_m: np.ndarray, mm: np.ndarray) -> bool:
    """Does ``mm`` (:func:`depth_to_u16_mm` of ``depth_m``) hold every bit of the depth:
    is the depth read back from it (:func:`~tofcell.hw.recording.depth_from_image`'s
    conversion) ``depth_m`` itself, NaN where it is NaN? True for a camera that
    delivers whole millimetres (a Z16 sensor, a ``16UC1`` recording), False for the
    simulator's sub-mm depth."""
    back = mm.astype(np.float32) * np.float32(0.001)
    valid = mm != 0
    if not np.array_equal(valid, ~np.isnan(depth_m)):
        return False
    return bool(np.array_equal(back[valid], depth_m[valid]))


def _amplitude(fr: Frame) -> Any:
    """The amplitude image: 16UC1 when its values are whole counts (a camera's),
    32FC1 otherwise (the simulator's), so that it is logged without loss."""
    a = fr.amplitude
    assert a is not None
    if np.all(np.isfinite(a)) and np.all((a >= 0) & (a <= 65535)) and np.all(a == np.rint(a)):
        return raw_image(a.astype(np.uint16), "16UC1", fr.device_ns, fr.frame_id)
    return raw_image(a, "32FC1", fr.device_ns, fr.frame_id)


class _File:
    """One open log file: the MCAP writer and its channels."""

    def __init__(self, path: Path, section: LogSection, t_open_s: float) -> None:
        self.path = path
        self.active = path.with_name(path.name + ACTIVE)
        #: when it was opened (the writer's clock, seconds)
        self.t_open = t_open_s
        #: written to its end (summary, footer): never removed, whatever follows
        self.complete = False
        self._f: IO[bytes] = open(self.active, "wb")  # noqa: SIM115 - closed in finish()
        try:
            self.w = McapWriter(
                self._f,
                chunk_size=section.chunk_kb * 1024,
                compression=_compression(section.compression),
            )
            self.w.start(profile="", library="tofcell")
        except BaseException:
            self.abandon()
            self.discard_if_empty()
            raise
        self._channels: dict[str, int] = {}
        self._proto_schemas: dict[str, int] = {}
        self._json_schemas: dict[str, int] = {}
        self.intrinsics: object = None
        self.tf_written = False
        #: the tracker's speeds written last into this file (None: not yet)
        self.track_speeds_m_s: tuple[float, ...] | None = None
        #: what the metadata record ``tofcell_index`` says of the file when it is
        #: complete (:meth:`finish`): its frames' first and last device and host times,
        #: their number, its results (id, track, track times, log time) and the
        #: warnings and errors in its /log, so that a folder of a run's files is
        #: listed and a result found from the files' summaries alone
        self.frame_span: list[int] = []  # device first, last; host first, last
        self.frames = 0
        self.results: list[list[int]] = []
        self.warnings = 0
        self.errors = 0

    def _proto_channel(self, topic: str, msg: Any) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            name = type(msg).DESCRIPTOR.full_name
            sid = self._proto_schemas.get(name)
            if sid is None:
                sid = self._proto_schemas[name] = register_schema(self.w, type(msg))
            ch = self._channels[topic] = self.w.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=sid
            )
        return ch

    def _json_channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            name, schema = JSON_CHANNELS[topic]
            sid = self.w.register_schema(
                name=name, encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode()
            )
            ch = self._channels[topic] = self.w.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid
            )
        return ch

    def proto(self, topic: str, msg: Any, t_ns: int, seq: int = 0) -> None:
        self.w.add_message(
            self._proto_channel(topic, msg),
            log_time=t_ns,
            data=msg.SerializeToString(),
            publish_time=t_ns,
            sequence=seq,
        )

    def json(self, topic: str, record: dict[str, Any], t_ns: int, seq: int = 0) -> None:
        # strict JSON (Foxglove's reader has no NaN): a record with one is refused
        data = json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
        self.w.add_message(
            self._json_channel(topic), log_time=t_ns, data=data, publish_time=t_ns, sequence=seq
        )

    @property
    def size(self) -> int:
        return self._f.tell()

    def index_record(self) -> dict[str, str]:
        """The metadata record ``tofcell_index`` (strings: MCAP metadata)."""
        span = self.frame_span or [0, 0, 0, 0]
        return {
            "frames": str(self.frames),
            "first_device_ns": str(span[0]),
            "last_device_ns": str(span[1]),
            "first_host_ns": str(span[2]),
            "last_host_ns": str(span[3]),
            # [result_id (0: none), track_id, t_first_ns, t_last_ns, log time]
            "results": json.dumps(self.results, separators=(",", ":")),
            "warnings": str(self.warnings),
            "errors": str(self.errors),
        }

    def finish(self) -> Path:
        """Complete the file (its index record, summary, index, footer) and give it
        its final name."""
        try:
            self.w.add_metadata("tofcell_index", self.index_record())
            self.w.finish()
        finally:
            self._f.close()
        self.complete = True  # (a failed rename leaves a complete file, never removed)
        os.replace(self.active, self.path)
        return self.path

    def abandon(self) -> None:
        """Close after a write failure: what reached the disk stays (``.active``,
        recoverable), unless :meth:`discard_if_empty` removes it."""
        with contextlib.suppress(OSError):
            self._f.close()

    def discard_if_empty(self) -> bool:
        """Remove the closed ``.active`` file if it holds no complete chunk, so nothing
        a recovery could give back (a failed open, header or first chunk: on a full
        disk, every retry's file); True if it was removed. A file with a chunk stays
        for ``tofcell recover``; a completed file is never here."""
        if self.complete or _holds_a_chunk(self.active):
            return False
        with contextlib.suppress(FileNotFoundError):
            self.active.unlink()
        return True


def _holds_a_chunk(path: Path) -> bool:
    """Does the MCAP file at ``path`` begin with records up to one complete chunk (read
    with the mcap library's streaming reader, which stops at a cut record)?"""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    try:
        with path.open("rb") as f:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    return True
    except Exception:  # noqa: BLE001 - a cut, empty or unreadable file: no chunk
        return False
    return False


class McapLogWriter(Sink):
    """The writer (runs in :class:`LogSink`'s thread)."""

    name = "mcap"
    wants_frames = True

    def __init__(
        self,
        section: LogSection,
        topics: Topics | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.section = section
        self.topics = topics or Topics()
        #: seconds, for the files' age and the retry after a fault (a test runs an
        #: hour of files in seconds with a clock of its own)
        self.clock = clock
        self.dir = Path(section.dir)
        self.file: _File | None = None
        self.context: RunContext | None = None
        #: files completed, events that could not be written (a fault), and when the
        #: next try of a new file is due after a fault
        self.completed: list[Path] = []
        self.lost = 0
        self.faults = 0
        #: bytes written into this run's files so far (the completed ones and the
        #: current one, as far as written: what the status's health shows)
        self.bytes_written = 0
        self._bytes_done = 0
        self._retry_at = 0.0
        self._frames = 0
        self._seq = 0
        #: the run (issue 22): its id (the stem of its first file's name), the number
        #: of the file being written (1, 2, ...; a file that could not be begun
        #: leaves its number out: a gap a replay names) and the last file's name
        self.run_id = ""
        self.file_seq = 0
        self.prev_file = ""
        #: runs in the folder that lost their oldest files to retention, by id: the
        #: file each now begins at (the status's ``log_retention``)
        self.retention: dict[str, int] = {}
        self._runs_of: dict[str, tuple[str, int]] = {}
        #: frames in a row without objects or tracks (raw_frames = "with_objects"); the
        #: start of a run counts as quiet
        self._quiet_frames = 1 << 30
        #: log time of results and status: the host time of the frame that gave them
        #: (the log's time order is the frames')
        self._t_ns = 0
        #: log records and PLC events waiting for the writer's thread (appended from
        #: other threads; a deque's append and popleft are thread-safe)
        self.records: collections.deque[logging.LogRecord] = collections.deque(maxlen=1000)
        self.plc_events: collections.deque[dict[str, Any]] = collections.deque(maxlen=10000)

    # -- files -------------------------------------------------------------------------
    def _name(self) -> Path:
        """A new file's name; never one in the folder already (a run that restarts
        within the second its last file was named must not overwrite it)."""
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        while True:
            self._seq += 1
            path = self.dir / f"tofcell-{stamp}-{self._seq:03d}.mcap"
            if not path.exists() and not path.with_name(path.name + ACTIVE).exists():
                return path

    def _open(self) -> _File | None:
        """The current file, or a new one; None while faulted (counted)."""
        if self.file is not None:
            return self.file
        now = self.clock()
        if now < self._retry_at:
            return None
        f: _File | None = None
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            # room for the new file too: the folder, its active file included, stays
            # under max_total_mb (give or take a chunk)
            s = self.section
            self._retain(incoming_mb=min(s.max_file_mb, s.max_total_mb))
            f = _File(self._name(), s, now)
            self.run_id = self.run_id or f.path.stem
            self.file_seq += 1
            self._header(f)
        except OSError as e:
            if f is not None:  # what it created goes (a full disk: every retry_s)
                f.abandon()
                f.discard_if_empty()
            self._fault(f"cannot open a log file in {self.dir}: {e}")
            return None
        self.file = f
        log.info("logging to %s", f.active)
        return f

    def _header(self, f: _File) -> None:
        ctx = self.context
        meta = {
            "version": _version(),
            "source": ctx.source if ctx else "",
            "classes": json.dumps(ctx.classes if ctx and ctx.classes else {}),
            # the run's files put back in order, a missing one named (docs/logging.md)
            "run_id": self.run_id,
            "file_seq": str(self.file_seq),
            "prev_file": self.prev_file,
        }
        if ctx is not None and ctx.average_frames is not None:
            meta["average_frames"] = str(ctx.average_frames)
        f.w.add_metadata("tofcell", meta)
        if ctx is not None and ctx.calibration is not None:
            f.w.add_attachment(
                0,
                0,
                "calibration.json",
                "application/json",
                json.dumps(ctx.calibration.to_dict()).encode(),
            )
        if ctx is not None and ctx.model_meta is not None:
            f.w.add_attachment(
                0, 0, "model.json", "application/json", json.dumps(ctx.model_meta).encode()
            )
        if ctx is not None and ctx.model_arrays is not None:
            # the arrays too (43 kB for the shipped model): replay loads the model from
            # the log (checked against model.json's arrays_sha256, as from a folder)
            f.w.add_attachment(0, 0, "model.npz", "application/octet-stream", ctx.model_arrays)

    def _tf(self, f: _File, frame: Frame) -> None:
        """The belt frame from the calibration, once per file (before its first frame)."""
        ctx = self.context
        f.tf_written = True
        if ctx is not None and ctx.calibration is not None:
            f.proto("/tf", belt_transform(ctx.calibration, frame), frame.host_ns)

    def _fault(self, message: str) -> None:
        self.faults += 1
        self._retry_at = self.clock() + self.section.retry_s
        if self.faults <= 10 or self.faults % 100 == 0:
            log.error(
                "log: %s (%d faults; next try in %.0f s)",
                message,
                self.faults,
                self.section.retry_s,
            )

    def _failed(self, e: OSError) -> None:
        f, self.file = self.file, None
        what = "?"
        if f is not None:
            f.abandon()
            if f.discard_if_empty():
                what = f"{f.active} removed (it held no complete chunk)"
            else:
                what = f"{f.active} left as it is (tofcell recover)"
                self.prev_file = f.active.name
        self.lost += 1
        self._fault(f"write failed ({e}): file {what}")

    def _rotate_if_due(self) -> None:
        f = self.file
        s = self.section
        if f is None:
            return
        if f.size >= s.max_file_mb * 1e6 or self.clock() - f.t_open >= s.max_file_s:
            self._complete()

    def _complete(self) -> None:
        f, self.file = self.file, None
        if f is None:
            return
        try:
            path = f.finish()
        except OSError as e:
            f.abandon()
            f.discard_if_empty()
            self.lost += 1
            self._fault(f"cannot complete {f.active}: {e}")
            return
        with contextlib.suppress(OSError):
            self._bytes_done += path.stat().st_size
        self.bytes_written = self._bytes_done
        self.completed.append(path)
        self.prev_file = path.name
        log.info("log file complete: %s", path)
        # retention runs when the next file opens: the file just completed is kept
        # (the last of a run is the one a diagnosis wants)

    def _run_of(self, path: Path) -> tuple[str, int]:
        """(run id, number in it) of a complete file (metadata ``tofcell``; a file
        without them, or unreadable: a run of its own, number 0); cached by name."""
        key = path.name
        got = self._runs_of.get(key)
        if got is None:
            from mcap.reader import make_reader

            meta: dict[str, str] = {}
            try:
                with path.open("rb") as f:
                    meta = next(
                        (dict(m.metadata) for m in make_reader(f).iter_metadata()
                         if m.name == "tofcell"),
                        {},
                    )  # fmt: skip
            except Exception:  # noqa: BLE001 - not readable: a run of its own
                meta = {}
            seq = meta.get("file_seq", "")
            got = (meta.get("run_id") or path.stem, int(seq) if seq.isdigit() else 0)
            self._runs_of[key] = got
        return got

    def _retain(self, incoming_mb: float) -> None:
        """Delete the oldest complete files while the folder is over its cap or the
        disk is short of free space (never the active file). Runs are kept whole where
        they can be: the oldest run goes first, from its first file on, so no run has
        a hole; a run deleted whole, and one that lost its oldest files, is said in
        the process' log and ``/log``, and the latter in the status
        (``log_retention``: by run, the file it now begins at)."""
        s = self.section
        files = [p for p in self.dir.glob("tofcell-*.mcap") if p.is_file()]
        runs = {p: self._run_of(p) for p in files}
        first_of: dict[str, str] = {}
        for p in sorted(files):
            first_of.setdefault(runs[p][0], p.name)
        files.sort(key=lambda p: (first_of[runs[p][0]], runs[p][1], p.name))
        total = sum(p.stat().st_size for p in files) / 1e6
        touched: dict[str, int] = {}
        while files:
            free = shutil.disk_usage(self.dir).free / 1e6
            if total + incoming_mb <= s.max_total_mb and free >= s.min_free_mb:
                break
            old = files.pop(0)
            size = old.stat().st_size / 1e6
            old.unlink()
            total -= size
            run_id = runs[old][0]
            touched[run_id] = touched.get(run_id, 0) + 1
            self._runs_of.pop(old.name, None)
            log.info("log retention: deleted %s (%.1f MB)", old.name, size)
        for run_id, n in touched.items():
            left = [runs[p][1] for p in files if runs[p][0] == run_id]
            if run_id == self.run_id:
                left.append(self.file_seq + 1)  # the file about to be begun
            if not left:
                self.retention.pop(run_id, None)
                self._note(f"log retention: run {run_id} deleted whole ({n} files, the oldest)")
                continue
            begins = min(left)
            self.retention[run_id] = begins
            self._note(
                f"log retention: run {run_id} lost its oldest files (1-{begins - 1}): it "
                f"begins at file {begins} (a replay of it names this)"
            )

    def _note(self, message: str) -> None:
        """A line in the process' log and in ``/log`` (the writer's own logger is not
        fed back into the log: the record goes to the writer's queue directly)."""
        log.info("%s", message)
        self.records.append(
            logging.LogRecord("tofcell.log", logging.INFO, __file__, 0, message, None, None)
        )

    # -- events --------------------------------------------------------------------------
    def _write(self, fn: Any) -> None:
        f = self._open()
        if f is None:
            self.lost += 1
            self._drain_records(None)
            return
        if not self._drain_records(f):
            return
        try:
            fn(f)
        except OSError as e:
            self._failed(e)
            return
        except ValueError as e:  # a record that is not strict JSON: lost, counted
            self.lost += 1
            if self.lost <= 10 or self.lost % 100 == 0:
                log.error("log: a record could not be written (%s; %d lost)", e, self.lost)
            return
        self.bytes_written = self._bytes_done + f.size
        self._rotate_if_due()

    def open(self, context: RunContext) -> None:
        self.context = context
        self._open()  # a fault here is counted; the run goes on

    def _busy(self, report: FrameReport) -> bool:
        """Are raw frames logged at this frame (``raw_frames``)?"""
        s = self.section
        if s.raw_frames == "all":
            return True
        if report.found.objects or report.tracks:
            self._quiet_frames = 0
        else:
            self._quiet_frames += 1
        return self._quiet_frames <= s.raw_margin_frames

    def _depth(self, fr: Frame) -> Any:
        enc = self.section.depth_encoding
        if enc == "32FC1":
            return raw_image(fr.depth_m, "32FC1", fr.device_ns, fr.frame_id)
        mm = depth_to_u16_mm(fr.depth_m)
        if enc == "auto" and not whole_mm(fr.depth_m, mm):
            return raw_image(fr.depth_m, "32FC1", fr.device_ns, fr.frame_id)
        return raw_image(mm, "16UC1", fr.device_ns, fr.frame_id)

    def frame(self, report: FrameReport) -> None:
        fr = report.frame
        self._frames += 1
        self._t_ns = max(self._t_ns, fr.host_ns)
        raw = (self._frames - 1) % self.section.frame_every == 0 and self._busy(report)

        def write(f: _File) -> None:
            t = fr.host_ns
            seq = fr.counter & 0xFFFFFFFF
            if not f.tf_written:
                self._tf(f, fr)
            if raw:
                if f.intrinsics != fr.intrinsics:
                    f.proto(
                        self.topics.camera_info,
                        camera_calibration(fr.intrinsics, fr.device_ns, fr.frame_id),
                        t,
                    )
                    f.intrinsics = fr.intrinsics
                f.proto(self.topics.depth, self._depth(fr), t, seq)
                if fr.amplitude is not None:
                    f.proto(self.topics.amplitude, _amplitude(fr), t, seq)
            f.proto("/cell/scene", scene_update(report), t, seq)
            rec: dict[str, Any] = {
                "counter": fr.counter,
                "device_ns": fr.device_ns,
                "reason": report.reason.value if report.reason else None,
                "objects": [m.to_dict() for m in report.found.objects],
                # every frame (a replay uses it at the frames it has)
                "belt_speed_override_m_s": report.belt_speed_override_m_s,
            }
            if report.next_track_id is not None:
                # the loop's id counters before this frame: a replay that begins
                # mid-run numbers as the run did (docs/logging.md, "A run")
                rec["next_track_id"] = report.next_track_id
                rec["next_result_id"] = report.next_result_id
            sp = report.track_speeds_m_s
            if sp is not None and sp != f.track_speeds_m_s:
                rec["track_speeds_m_s"] = list(sp)
                f.track_speeds_m_s = sp
            f.json("/cell/objects", rec, t, seq)
            if f.frame_span:
                f.frame_span[1], f.frame_span[3] = fr.device_ns, t
            else:
                f.frame_span = [fr.device_ns, fr.device_ns, t, t]
            f.frames += 1

        self._write(write)

    def result(self, result: Result) -> None:
        t = self._t_ns

        def write(f: _File) -> None:
            f.json("/cell/results", result.to_dict(), t)
            tr = result.track
            f.results.append([result.result_id, tr.track_id, tr.t_first_ns, tr.t_last_ns, t])

        self._write(write)

    def status(self, status: Status) -> None:
        t = self._t_ns
        base = status_record(status)

        def write(f: _File) -> None:
            # after the file opened: its retention is in the record
            rec = {**base, "log_lost": self.lost, "log_faults": self.faults}
            if self.retention:
                rec["log_retention"] = dict(self.retention)
            f.json("/cell/status", rec, t)

        self._write(write)

    def _drain_records(self, f: _File | None) -> bool:
        """Write the PLC events and log records waiting into ``f`` (None: a fault, they
        are counted as lost); False if a write failed."""
        while self.plc_events:
            ev = self.plc_events.popleft()
            if f is None:
                self.lost += 1
                continue
            try:
                f.json("/cell/plc", ev, max(self._t_ns, 0))
            except OSError as e:
                self._failed(e)
                return False
        while self.records:
            r = self.records.popleft()
            if f is None:
                self.lost += 1
                continue
            msg = Log()
            ns = int(r.created * 1e9)
            msg.timestamp.seconds, msg.timestamp.nanos = ns // 1_000_000_000, ns % 1_000_000_000
            msg.level = {10: Log.DEBUG, 20: Log.INFO, 30: Log.WARNING, 40: Log.ERROR}.get(
                r.levelno, Log.FATAL if r.levelno > 40 else Log.INFO
            )
            msg.message = r.getMessage()
            msg.name = r.name
            msg.file = r.pathname
            msg.line = r.lineno
            try:
                f.proto("/log", msg, ns)
            except OSError as e:
                self._failed(e)
                return False
            f.warnings += msg.level == Log.WARNING
            f.errors += msg.level in (Log.ERROR, Log.FATAL)
        return True

    def end(self, stats: Stats) -> None:
        if self.plc_events or self.records:
            self._drain_records(self._open())

    def close(self) -> None:
        if self.plc_events or self.records:
            self._drain_records(self._open())
        self._complete()


class _RecordHandler(logging.Handler):
    """Hands the process' log records (INFO and above) to the writer's deque."""

    def __init__(self, writer: McapLogWriter) -> None:
        super().__init__(logging.INFO)
        self.writer = writer

    def emit(self, record: logging.LogRecord) -> None:
        if record.name.startswith("tofcell.log"):
            return  # the log's own messages would feed back into it
        self.writer.records.append(record)


class LogSink(ThreadedSink):
    """The MCAP log behind its own queue and thread; it also takes the process' log
    records while it is open. ``errors`` counts the events the writer could not write
    (a fault), ``dropped`` those its full queue dropped."""

    def __init__(self, section: LogSection, close_timeout_s: float = 5.0) -> None:
        self.writer = McapLogWriter(section)
        super().__init__(self.writer, section.queue_size, Overflow.DROP, close_timeout_s)
        self._handler = _RecordHandler(self.writer)

    @property
    def errors(self) -> int:
        return super().errors + self.writer.lost

    def health(self) -> SinkHealth:
        """Its queue, the bytes it wrote and its faults (read from the loop's thread:
        plain integers the writer's thread sets)."""
        return replace(
            super().health(), bytes_written=self.writer.bytes_written, faults=self.writer.faults
        )

    def take_records(self) -> None:
        """Take the process' log records from now on, before :meth:`open` (the main
        job calls it as the start-up begins: the camera absent, objects on the belt at
        the calibration are in the log's first file, the last
        ``McapLogWriter.records.maxlen`` of them; a start stopped before its loop
        writes them into a file of their own when the sink closes). Idempotent."""
        logger = logging.getLogger("tofcell")
        if self._handler not in logger.handlers:
            logger.addHandler(self._handler)

    def open(self, context: RunContext) -> None:
        super().open(context)
        self.take_records()

    def close(self) -> None:
        logging.getLogger("tofcell").removeHandler(self._handler)
        super().close()


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("tofcell")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "unknown"
