"""The result queue behind the handshake: present the head, take it on its ack.

The rules, the same in server and client mode:

- every result comes with its id (1, 2, 3, ...: :attr:`~tofcell.app.records.Result.result_id`
  from :class:`~tofcell.app.records.ResultIds`, never reused while the process lives,
  short of 2^32 - 1 results: then the ids start again at 1, after 2.7 years at 50/s);
- the oldest result not yet acknowledged is presented (the head); it leaves the queue
  only when the PLC acknowledges its id, and then the next is presented;
- an ack of the id acknowledged last is accepted again and changes nothing (a PLC
  that repeats its write because the reply was lost must not take a second result);
  any other id is refused (:class:`AckRefused`, Modbus exception 03);
- the queue holds ``capacity`` results, the head included; a result that arrives when
  it is full pushes out the oldest result *behind* the head (the head the PLC may be
  reading right now never changes under it), counted as an overrun and returned, so
  that the caller logs what was lost.

Not thread-safe: it lives on one event loop.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

from tofcell.app.records import MAX_RESULT_ID
from tofcell.hw.errors import ConfigError

T = TypeVar("T")

#: the smallest queue: the head and one behind it
MIN_CAPACITY = 2

#: the largest id (a 32-bit register pair); the one after it is 1
MAX_ID = MAX_RESULT_ID


class AckRefused(ValueError):
    """An ack that names neither the presented result nor the one acknowledged last."""


@dataclass(frozen=True)
class Queued(Generic[T]):
    """A result with its id."""

    result_id: int
    item: T


class ResultQueue(Generic[T]):
    """A bounded queue of results with ids, a head and an ack."""

    def __init__(self, capacity: int) -> None:
        if capacity < MIN_CAPACITY:
            raise ConfigError(f"result queue capacity {capacity}: need >= {MIN_CAPACITY}")
        self.capacity = capacity
        self._q: deque[Queued[T]] = deque()
        self._last_id = 0
        #: the id acknowledged last (0: none yet)
        self.acked_id = 0
        #: results pushed out by a full queue since the last reset, and ever
        self.overruns = 0
        self.overruns_total = 0
        #: results taken by the PLC
        self.delivered = 0

    def __len__(self) -> int:
        return len(self._q)

    @property
    def last_id(self) -> int:
        """The id of the newest result (0: none yet)."""
        return self._last_id

    @property
    def head(self) -> Queued[T] | None:
        return self._q[0] if self._q else None

    def push(self, item: T, result_id: int) -> tuple[Queued[T], Queued[T] | None]:
        """Queue ``item`` with its id; (it, the result lost to a full queue or None).
        ValueError for an id out of range or one already waiting."""
        if not 1 <= result_id <= MAX_ID:
            raise ValueError(f"result id {result_id}: need 1..{MAX_ID}")
        if any(q.result_id == result_id for q in self._q):
            raise ValueError(f"result id {result_id} is already queued")
        q = Queued(result_id, item)
        self._last_id = result_id
        lost = None
        if len(self._q) >= self.capacity:
            lost = self._q[1]  # the oldest behind the head
            del self._q[1]
            self.overruns += 1
            self.overruns_total += 1
        self._q.append(q)
        return q, lost

    def ack(self, result_id: int) -> bool:
        """Take the head if ``result_id`` is its id (True); a repeated ack of the last
        id changes nothing (False); anything else raises :class:`AckRefused`."""
        head = self.head
        if head is not None and result_id == head.result_id:
            self._q.popleft()
            self.acked_id = result_id
            self.delivered += 1
            return True
        if result_id == self.acked_id and result_id != 0:
            return False
        presented = f"result {head.result_id} is presented" if head else "no result is presented"
        raise AckRefused(f"ack {result_id}: {presented} (acknowledged last: {self.acked_id})")

    def reset_counters(self) -> None:
        self.overruns = 0

    def ids(self) -> list[int]:
        """The ids waiting, the head first."""
        return [q.result_id for q in self._q]
