"""``tofcell recover``: a valid MCAP file from one whose writer never finished it.

A log file the process could not complete (SIGKILL, power loss) ends in the middle
of a chunk and has no summary, index or footer: readers that seek refuse it. Its
completed chunks are intact: this reads the file front to back with the mcap
library's streaming reader (which decompresses each chunk and checks its CRC),
keeps every schema, channel, message, attachment and metadata record up to the first
incomplete or damaged record, and writes them into a new, complete file. What is
lost: the chunk being written when the process died (``log.chunk_kb`` at most).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from tofcell.hw.errors import RecordingError

log = logging.getLogger("tofcell.recover")


@dataclass(frozen=True)
class Recovered:
    messages: int
    attachments: int
    #: why reading stopped before the end of a complete file (None: it was complete)
    stopped: str | None


def recover(src: Path, dst: Path) -> Recovered:
    """Copy what is intact in ``src`` into a new complete file ``dst``."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n_msg = n_att = 0
    stopped: str | None = None
    try:
        f_in = src.open("rb")
    except OSError as e:
        raise RecordingError(f"{src}: cannot read ({e.strerror or e})") from None
    with f_in, dst.open("wb") as f_out:
        w = McapWriter(f_out, compression=CompressionType.ZSTD)
        w.start(profile="", library="tofcell recover")
        try:
            for rec in StreamReader(f_in, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channels[rec.id] = w.register_channel(
                        rec.topic,
                        rec.message_encoding,
                        schemas.get(rec.schema_id, 0),
                        dict(rec.metadata),
                    )
                elif isinstance(rec, Message):
                    if rec.channel_id not in channels:
                        continue
                    w.add_message(
                        channels[rec.channel_id],
                        rec.log_time,
                        rec.data,
                        rec.publish_time,
                        rec.sequence,
                    )
                    n_msg += 1
                elif isinstance(rec, Attachment):
                    w.add_attachment(
                        rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                    )
                    n_att += 1
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
        except (
            McapError,
            EOFError,
            ValueError,
            OSError,
        ) as e:  # the cut: the end of what is intact
            stopped = f"{type(e).__name__}: {e}"
        w.finish()
    log.info("%s: %d messages, %d attachments recovered -> %s", src, n_msg, n_att, dst)
    return Recovered(n_msg, n_att, stopped)
