"""JSON lines: one line per result (``replay --results``, ``run --results``).

Written to a temporary file beside the target and renamed over it only when the
run ended without error, so that a failed run leaves an existing file untouched.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
from pathlib import Path
from typing import IO

from tofcell.app.records import Result, RunContext, Stats
from tofcell.app.sinks.base import Overflow, Sink, SinkError, ThreadedSink

log = logging.getLogger("tofcell.sinks")


class JsonLinesSink(Sink):
    """``json.dumps(result.to_dict())`` per line, UTF-8, into ``path`` at the end."""

    name = "jsonl"

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tmp: Path | None = None
        self._f: IO[str] | None = None
        self._ok = False
        self._failed = 0
        #: lines written
        self.written = 0

    def open(self, context: RunContext) -> None:
        folder = self.path.parent
        if not folder.is_dir():
            raise SinkError(f"{self.path}: the folder {folder} does not exist")
        if self.path.is_dir():
            raise SinkError(f"{self.path}: is a folder")
        tmp = folder / f".{self.path.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as e:
            raise SinkError(f"{self.path}: cannot write in {folder}: {e.strerror}") from None
        self._tmp = tmp
        self._f = os.fdopen(fd, "w", encoding="utf-8")
        self._ok = False

    def result(self, result: Result) -> None:
        assert self._f is not None
        try:
            self._f.write(json.dumps(result.to_dict()) + "\n")
        except OSError:
            self._failed += 1
            raise
        self.written += 1

    def end(self, stats: Stats) -> None:
        self._ok = True

    def close(self) -> None:
        if self._f is None or self._tmp is None:
            return
        tmp, self._tmp = self._tmp, None
        try:
            self._f.close()
            if self._ok and not self._failed:
                os.replace(tmp, self.path)
                return
        except OSError as e:
            tmp.unlink(missing_ok=True)
            raise SinkError(f"{self.path}: cannot complete the results: {e.strerror}") from None
        finally:
            self._f = None
        tmp.unlink(missing_ok=True)
        if self._failed:
            raise SinkError(f"{self.path}: {self._failed} results could not be written: not kept")


def jsonl_sink(path: Path, queue_size: int, overflow: Overflow | str) -> ThreadedSink:
    """A :class:`JsonLinesSink` behind its own queue and thread."""
    return ThreadedSink(JsonLinesSink(path), queue_size, overflow)
