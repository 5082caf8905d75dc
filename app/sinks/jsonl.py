"""JSON lines: one line per result (``replay --results``, ``run --results``).

Two ways to write, for the two uses:

- ``atomic`` (a replay): to a temporary file beside the target, synced to disk and
  renamed over it only when the run ended without error and every result was
  written, so that a failed replay leaves an existing file untouched;
- not atomic (a live run, which may last for days): straight into the target, one
  flushed line per result, so that what was reported is on disk as it happens and a
  crash loses no more than the line in hand.
"""

from __future__ import annotations

import contextlib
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

    def __init__(self, path: Path, atomic: bool = True) -> None:
        self.path = Path(path)
        self.atomic = atomic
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
        self._ok = False
        self._failed = 0
        if not self.atomic:
            try:
                self._f = self.path.open("w", encoding="utf-8")
            except OSError as e:
                raise SinkError(f"{self.path}: cannot write: {e.strerror}") from None
            return
        tmp = folder / f".{self.path.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except OSError as e:
            raise SinkError(f"{self.path}: cannot write in {folder}: {e.strerror}") from None
        self._tmp = tmp
        self._f = os.fdopen(fd, "w", encoding="utf-8")

    def result(self, result: Result) -> None:
        assert self._f is not None
        try:
            self._f.write(json.dumps(result.to_dict()) + "\n")
            if not self.atomic:
                self._f.flush()
        except Exception:
            self._failed += 1  # whatever the cause: the file is not complete
            raise
        self.written += 1

    def end(self, stats: Stats) -> None:
        self._ok = True

    def close(self) -> None:
        if self._f is None:
            return
        if self._tmp is None:  # not atomic: the lines are where they belong
            f, self._f = self._f, None
            try:
                f.close()
            except OSError as e:
                raise SinkError(f"{self.path}: cannot complete the results: {e.strerror}") from None
            if self._failed:
                raise SinkError(f"{self.path}: {self._failed} results could not be written")
            return
        tmp, self._tmp = self._tmp, None
        f, self._f = self._f, None
        try:
            if self._ok and not self._failed:
                f.flush()
                os.fsync(f.fileno())  # the data on disk before the name points at it
                f.close()
                os.replace(tmp, self.path)
                _fsync_folder(self.path.parent)
                return
            f.close()
        except OSError as e:
            with contextlib.suppress(OSError):
                f.close()
            tmp.unlink(missing_ok=True)
            raise SinkError(f"{self.path}: cannot complete the results: {e.strerror}") from None
        tmp.unlink(missing_ok=True)
        if self._failed:
            raise SinkError(f"{self.path}: {self._failed} results could not be written: not kept")


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (where the platform allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def jsonl_sink(
    path: Path,
    queue_size: int,
    overflow: Overflow | str,
    atomic: bool = True,
    close_timeout_s: float = 5.0,
) -> ThreadedSink:
    """A :class:`JsonLinesSink` behind its own queue and thread."""
    return ThreadedSink(JsonLinesSink(path, atomic), queue_size, overflow, close_timeout_s)
