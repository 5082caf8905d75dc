"""Where results go: a small protocol (:class:`Sink`), a threaded wrapper for sinks
that do I/O (:class:`ThreadedSink`), and the sinks of today: log lines
(:mod:`.console`), JSON lines (:mod:`.jsonl`), a progress bar (:mod:`.progress`) and
a list in memory (:mod:`.memory`)."""

from tofcell.app.sinks.base import Overflow, Sink, SinkError, ThreadedSink

__all__ = ["Overflow", "Sink", "SinkError", "ThreadedSink"]
