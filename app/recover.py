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

import io
import logging
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, cast

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from tofcell.hw.errors import RecordingError
from tofcell.hw.files import open_output

#: the first bytes of every MCAP file
MCAP_MAGIC = b"\x89MCAP0\r\n"

log = logging.getLogger("tofcell.recover")


@dataclass(frozen=True)
class Recovered:
    messages: int
    attachments: int
    #: why reading stopped before the end of a complete file (None: it was complete)
    stopped: str | None


def recover(src: Path, dst: Path) -> Recovered:
    """Copy what is intact in ``src`` into a new complete file ``dst``.

    ``src`` must start with the MCAP magic (checked before ``dst`` is touched) and hold
    at least one complete message or attachment (else ``dst`` is not written);
    ``dst`` is written through :mod:`tofcell.hw.files`, so an existing file there is
    replaced only by the complete recovered one (a full disk leaves it as it was)."""
    try:
        f_in = src.open("rb")
    except OSError as e:
        raise RecordingError(f"{src}: cannot read ({e.strerror or e})") from None
    with f_in:
        try:
            head = f_in.read(len(MCAP_MAGIC))
        except OSError as e:
            raise RecordingError(f"{src}: cannot read ({e.strerror or e})") from None
        if head != MCAP_MAGIC:  # nothing to recover: the output is not touched
            raise RecordingError(f"{src}: not an MCAP file (no MCAP magic at its start)")
        f_in.seek(0)
        with open_output(dst) as out:
            sink = _Sink(out.file)
            try:
                n_msg, n_att, stopped = _copy(f_in, sink)
            except _WriteFailed as e:
                raise out.error(e.cause) from None
            if n_msg == 0 and n_att == 0:  # discarded: an existing --out stays as it was
                why = f" ({stopped})" if stopped else ""
                raise RecordingError(
                    f"{src}: nothing to recover: no complete chunk, message or attachment"
                    f"{why}; {dst} not written"
                )
    log.info("%s: %d messages, %d attachments recovered -> %s", src, n_msg, n_att, dst)
    return Recovered(n_msg, n_att, stopped)


class _WriteFailed(Exception):
    """A write of the output failed (not the input's cut, which ends the copy)."""

    def __init__(self, cause: OSError) -> None:
        super().__init__(str(cause))
        self.cause = cause


class _Sink(io.RawIOBase):
    """The output stream for the MCAP writer: its write errors as :class:`_WriteFailed`,
    so that the copy loop, which ends at the input's first unreadable record, cannot
    take a full disk for the end of the input."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        try:
            return self._f.write(b)
        except OSError as e:
            raise _WriteFailed(e) from None

    def tell(self) -> int:
        return self._f.tell()


def _copy(f_in: IO[bytes], f_out: _Sink) -> tuple[int, int, str | None]:
    """Every intact record of ``f_in`` into a new MCAP file on ``f_out``: (messages,
    attachments, why reading stopped before the end of a complete file, or None)."""
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n_msg = n_att = 0
    stopped: str | None = None
    w = McapWriter(cast(IO[bytes], f_out), compression=CompressionType.ZSTD)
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
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                n_att += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
    except (
        McapError,
        EOFError,
        ValueError,
        OSError,
        struct.error,
    ) as e:  # the cut: the end of what is intact
        stopped = f"{type(e).__name__}: {e}"
    w.finish()
    return n_msg, n_att, stopped
