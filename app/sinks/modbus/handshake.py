"""The result queue behind the handshake: present the head, take it on its ack.

The rules, the same in server and client mode:

- every result gets the next id (1, 2, 3, ...; never reused while the queue lives,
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

from tofcell.hw.errors import ConfigError

T = TypeVar("T")

#: the smallest queue: the head and one behind it
MIN_CAPACITY = 2

#: the largest id (a 32-bit register pair); the one after it is 1
MAX_ID = 0xFFFFFFFF


class AckRefused(ValueError):
    """An ack that names neither the presented result nor the one acknowledged last."""


@dataclass(frozen=True)
class Queued(Generic[T]):
    """A result with its id."""

    result_id: int
    item: T


class ResultQueue(Generic[T]):
    """A bounded queue of results with ids, a head and an ack."""

    def __init__(self, capacity: int, first_id: int = 1) -> None:
        if capacity < MIN_CAPACITY:
            raise ConfigError(f"result queue capacity {capacity}: need >= {MIN_CAPACITY}")
        self.capacity = capacity
        self._q: deque[Queued[T]] = deque()
        self._next_id = first_id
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

    def push(self, item: T) -> tuple[Queued[T], Queued[T] | None]:
        """Queue ``item`` with the next id; (it, the result lost to a full queue or None)."""
        q = Queued(self._next_id, item)
        self._last_id = self._next_id
        self._next_id = self._next_id % MAX_ID + 1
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
