"""The live view: the log's channels served over the Foxglove WebSocket protocol.

A technician opens Foxglove, connects to ``ws://CELL:8765`` and sees the depth
image, the belt in 3-D with each object's box and label, the results and the status.
The server is the ``foxglove-sdk`` package's (its own threads, in Rust): a message
goes to each subscribed client's bounded backlog (``live.backlog``), and a client
that stops reading loses its oldest messages, never slows the frame loop. The sink
itself runs behind its own queue and thread (the images are encoded there).

The channels and encodings are the MCAP log's (:mod:`.mcaplog`): ``/tof/depth``
(``foxglove.RawImage`` 16UC1), ``/cell/scene`` (``foxglove.SceneUpdate``), ``/tf``
(``foxglove.FrameTransform``, again every second for clients that connect later),
``/cell/results`` and ``/cell/status`` (JSON). Off by default; bound to loopback
unless configured (``[live]``).

Every channel is created before the server listens. foxglove-sdk advertises a channel
created while a client is connected before it records the channel as advertised to
that client (``ConnectedClient::advertise_channels`` in
``rust/foxglove/src/websocket/connected_client.rs``: ``send_control_msg`` first, then
``channels.insert``): a client that subscribes at once can be answered "Unknown
channel ID" and never gets that channel's messages. The channels a client finds when
it connects are advertised before its connection starts sending
(``Server::handle_connection``: ``register_client_and_advertise`` before
``client.run``), so they cannot meet that race (docs/logging.md).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap_protobuf.schema import build_file_descriptor_set

from tofcell.app.records import FrameReport, Result, RunContext, Status
from tofcell.app.sinks.base import Overflow, Sink, SinkError, ThreadedSink
from tofcell.app.sinks.mcaplog import JSON_CHANNELS, belt_transform, scene_update, status_record
from tofcell.hw.recording import depth_to_u16_mm, raw_image
from tofcell.hw.settings import Between, Checked, Ge

log = logging.getLogger("tofcell.live")

#: seconds between repeats of /tf (a client that connects later needs it)
TF_EVERY_S = 1.0
#: seconds the end of a run waits for the server to stop
STOP_WAIT_S = 2.0
#: the channels in protobuf, by topic, and in JSON (schemas: :data:`.mcaplog.JSON_CHANNELS`)
PROTO_TOPICS: dict[str, Any] = {
    "/tf": FrameTransform,
    "/tof/depth": RawImage,
    "/cell/scene": SceneUpdate,
}
JSON_TOPICS = ("/cell/results", "/cell/status")


@dataclass(frozen=True)
class LiveSection(Checked):
    """The live view for Foxglove (docs/logging.md)."""

    #: serve it (off in production unless wanted; `tofcell run --live` turns it on)
    enabled: bool = False
    #: address to listen on (loopback: only this machine; a technician's laptop on the
    #: cell network needs the interface's address)
    host: str = "127.0.0.1"
    #: WebSocket port (Foxglove's default 8765; 0: any free one, logged)
    port: Annotated[int, Between(0, 65535)] = 8765
    #: depth images of every Nth frame only (1: all)
    frame_every: Annotated[int, Ge(1)] = 1
    #: messages (not bytes) the server keeps per client before it drops the oldest (64:
    #: at most some 10 MB of 320x240 depth images held for a client that stops reading)
    backlog: Annotated[int, Ge(1)] = 64
    #: frames the sink's queue holds (a busy machine: then frames are dropped, counted)
    queue_size: Annotated[int, Ge(1)] = 4


class _Publisher(Sink):
    """Encodes and publishes (runs in :class:`LiveViewSink`'s thread)."""

    name = "live"
    wants_frames = True

    def __init__(self, section: LiveSection) -> None:
        import foxglove

        self.section = section
        self.context = foxglove.Context()
        # all channels before the server listens (see the module's docstring)
        self._channels: dict[str, Any] = {}
        for topic, cls in PROTO_TOPICS.items():
            self._channels[topic] = self._proto_channel(topic, cls)
        for topic in JSON_TOPICS:
            self._channels[topic] = self._json_channel(topic)
        try:
            self.server = foxglove.start_server(
                name="tofcell",
                host=section.host,
                port=section.port,
                context=self.context,
                message_backlog_size=section.backlog,
            )
        except Exception as e:  # noqa: BLE001 - the SDK's own error type: one line
            raise SinkError(
                f"live view: cannot listen on {section.host}:{section.port}: {e}"
            ) from None
        self.port = int(self.server.port)
        self._frames = 0
        self._tf: FrameTransform | None = None
        self._tf_at = 0.0
        self._cal: Any = None
        log.info("live view for Foxglove on ws://%s:%d", section.host, self.port)

    def _proto_channel(self, topic: str, cls: Any) -> Any:
        import foxglove

        fds = build_file_descriptor_set(cls).SerializeToString()
        schema = foxglove.Schema(name=cls.DESCRIPTOR.full_name, encoding="protobuf", data=fds)
        return foxglove.Channel(
            topic, schema=schema, message_encoding="protobuf", context=self.context
        )

    def _json_channel(self, topic: str) -> Any:
        import foxglove

        name, schema = JSON_CHANNELS[topic]
        s = foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return foxglove.Channel(topic, schema=s, message_encoding="json", context=self.context)

    def open(self, context: RunContext) -> None:
        self._cal = context.calibration

    def frame(self, report: FrameReport) -> None:
        fr = report.frame
        self._frames += 1
        t = fr.host_ns
        now = time.monotonic()
        if self._cal is not None and now - self._tf_at >= TF_EVERY_S:
            self._channels["/tf"].log(belt_transform(self._cal, fr).SerializeToString(), log_time=t)
            self._tf_at = now
        if (self._frames - 1) % self.section.frame_every == 0:
            img = raw_image(depth_to_u16_mm(fr.depth_m), "16UC1", fr.device_ns, fr.frame_id)
            self._channels["/tof/depth"].log(img.SerializeToString(), log_time=t)
        self._channels["/cell/scene"].log(scene_update(report).SerializeToString(), log_time=t)

    def result(self, result: Result) -> None:
        self._channels["/cell/results"].log(json.dumps(result.to_dict()).encode())

    def status(self, status: Status) -> None:
        self._channels["/cell/status"].log(json.dumps(status_record(status)).encode())

    def close(self) -> None:
        # foxglove-sdk's stop (python/foxglove-sdk/src/websocket.rs: stop().wait_blocking())
        # waits for every client's task, and a client's task ends only after it has sent
        # what was being written and a Close frame (websocket/connected_client/poller.rs,
        # ShutdownReason::ServerStopped), with no timeout: a client that does not read
        # never lets it. The SDK has no option for a send timeout and no call to drop a
        # client, so the wait is bounded here and the rest is left to end with the
        # process (or with the client: once it reads or goes, the task ends)
        t = threading.Thread(target=self.server.stop, name="live-stop", daemon=True)
        t.start()
        t.join(STOP_WAIT_S)
        if t.is_alive():
            log.warning(
                "live view: a client that does not read holds the server's stop; left to "
                "end with the process"
            )


class LiveViewSink(ThreadedSink):
    """The live view behind its own queue and thread; ``port`` where it listens."""

    def __init__(self, section: LiveSection, close_timeout_s: float = 5.0) -> None:
        self.publisher = _Publisher(section)
        super().__init__(self.publisher, section.queue_size, Overflow.DROP, close_timeout_s)

    @property
    def port(self) -> int:
        return self.publisher.port
