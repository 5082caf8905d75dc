"""Results kept in a list (teaching, benchmarks, tests)."""

from __future__ import annotations

from tofcell.app.records import Result
from tofcell.app.sinks.base import Sink


class ListSink(Sink):
    """Appends every result to :attr:`results`."""

    name = "list"

    def __init__(self) -> None:
        self.results: list[Result] = []

    def result(self, result: Result) -> None:
        self.results.append(result)
