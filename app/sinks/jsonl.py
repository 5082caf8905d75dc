"""JSON lines: one line per result (``replay --results``, ``run --results``).

The file is written through :mod:`tofcell.hw.files` (the one output discipline): a
temporary file beside the target, renamed over it when complete, so that an existing
file is only ever replaced by a complete new one; a special file (``/dev/stdout``, a
FIFO) is written in place. Two ways to complete it, for the two uses:

- ``atomic`` (a replay): renamed only when the run ended without error and every
  result was written, so that a failed replay leaves an existing file untouched;
- not atomic (a live run, which may last for months): appended to
  (:func:`~tofcell.hw.files.open_append`), every line flushed into the file as it is
  reported: ``tail -f`` sees it, a crash loses no more than the line in hand, and an
  existing file keeps what it held (an earlier run's lines stay before this run's).

A result with a non-finite number (NaN, infinity: not JSON) is not written: it is
counted (``non_finite``) and logged, and the rest of the file is kept.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from tofcell.app.records import Result, RunContext, Stats
from tofcell.app.sinks.base import Overflow, Sink, SinkError, ThreadedSink
from tofcell.hw.files import Output, OutputError, open_append, open_output

log = logging.getLogger("tofcell.sinks")


class JsonLinesSink(Sink):
    """``json.dumps(result.to_dict())`` per line, UTF-8, into ``path``."""

    name = "jsonl"

    def __init__(self, path: Path, atomic: bool = True) -> None:
        self.path = Path(path)
        self.atomic = atomic
        self._out: Output | None = None
        self._ok = False
        self._failed = 0
        #: lines written
        self.written = 0
        #: results not written because a number in them was not finite (not JSON)
        self.non_finite = 0

    def open(self, context: RunContext) -> None:
        self._ok = False
        self._failed = 0
        self.non_finite = 0
        try:
            self._out = open_output(self.path) if self.atomic else open_append(self.path)
        except OutputError as e:
            raise SinkError(str(e)) from None

    def result(self, result: Result) -> None:
        out = self._out
        assert out is not None
        try:
            line = json.dumps(result.to_dict(), allow_nan=False) + "\n"
        except ValueError as e:
            if "JSON compliant" not in str(e):  # not a NaN: a bug of ours
                self._failed += 1
                raise
            self.non_finite += 1
            log.warning(
                "%s: result %s not written: a number in it is not finite (%s)",
                self.path,
                result.to_dict().get("result_id"),
                e,
            )
            return
        except Exception:
            self._failed += 1  # whatever the cause: the file is not complete
            raise
        try:
            out.text.write(line)
            if not self.atomic:
                out.flush()
        except (OSError, OutputError):
            self._failed += 1
            raise
        self.written += 1

    def end(self, stats: Stats) -> None:
        self._ok = True

    def close(self) -> None:
        out, self._out = self._out, None
        if out is None:
            return
        if self.non_finite:
            log.warning(
                "%s: %d results with a non-finite number not written", self.path, self.non_finite
            )
        keep = (self._ok or (not self.atomic and self.written > 0)) and not (
            self.atomic and self._failed
        )
        if not keep:
            out.discard()
            if self._failed:
                raise SinkError(
                    f"{self.path}: {self._failed} results could not be written: not kept"
                )
            return
        try:
            out.commit()
        except OutputError as e:
            raise SinkError(f"cannot complete the results: {e}") from None
        if self._failed:
            raise SinkError(f"{self.path}: {self._failed} results could not be written")


def jsonl_sink(
    path: Path,
    queue_size: int,
    overflow: Overflow | str,
    atomic: bool = True,
    close_timeout_s: float = 5.0,
) -> ThreadedSink:
    """A :class:`JsonLinesSink` behind its own queue and thread."""
    return ThreadedSink(JsonLinesSink(path, atomic), queue_size, overflow, close_timeout_s)
