"""Lock-free single-producer / single-consumer rings of fixed-width float64 records, in an
anonymous shared mapping.

The control loop is the only producer and one consumer thread (or a forked process: the
mapping is ``MAP_SHARED``) the only consumer.  Each side writes only its own counter:
the producer fills slot ``head % capacity``, then advances ``head``; the consumer copies
slots up to ``head``, then advances ``tail``.  Aligned 8-byte stores are atomic on the
machines this runs on and x86-64 keeps stores in program order, so the consumer never sees
``head`` before the slot it covers; no lock is taken on either side, and neither side ever
waits for the other.

Overflow is explicit: a producer that finds the ring full does not overwrite unread records,
it counts the record in ``dropped`` and tells its caller (who decides: telemetry drops a
frame, a full recording ring raises a program stop).
"""

from __future__ import annotations

import numpy as np

from controller.service.shm import shared_array

_HEAD, _TAIL, _DROPPED = 0, 1, 2


class SpscRing:
    """``capacity`` records of ``width`` float64 each."""

    def __init__(self, capacity: int, width: int):
        if capacity < 1 or width < 1:
            raise ValueError(f"ring needs capacity >= 1 and width >= 1, got {capacity}, {width}")
        self.capacity = int(capacity)
        self.width = int(width)
        # Counters and slots in separate mappings: the counters never share a cache line
        # with the slots (each mapping starts on its own page).
        self._ctr = shared_array(3, np.int64)
        self.slots = shared_array((self.capacity, self.width))

    # -- producer (real-time path: allocates nothing) -------------------------------------------
    def claim(self) -> int:
        """Index of the slot to fill next, or -1 (counted in ``dropped``) when full."""
        ctr = self._ctr
        head = int(ctr[_HEAD])
        if head - int(ctr[_TAIL]) >= self.capacity:
            ctr[_DROPPED] += 1
            return -1
        return head % self.capacity

    def claim_quiet(self) -> int:
        """:meth:`claim` without counting a full ring as dropped (a producer that retries)."""
        ctr = self._ctr
        head = int(ctr[_HEAD])
        if head - int(ctr[_TAIL]) >= self.capacity:
            return -1
        return head % self.capacity

    def publish(self) -> None:
        """The claimed slot is filled: make it visible to the consumer."""
        self._ctr[_HEAD] += 1

    # -- consumer ---------------------------------------------------------------------------
    def drain(self) -> np.ndarray:
        """A copy of every published, unread record (oldest first); frees their slots."""
        ctr = self._ctr
        tail = int(ctr[_TAIL])
        n = int(ctr[_HEAD]) - tail
        if n <= 0:
            return self.slots[:0].copy()
        idx = (tail + np.arange(n)) % self.capacity
        out = self.slots[idx]  # fancy indexing copies
        ctr[_TAIL] = tail + n
        return out

    @property
    def dropped(self) -> int:
        return int(self._ctr[_DROPPED])

    @property
    def pending(self) -> int:
        return int(self._ctr[_HEAD] - self._ctr[_TAIL])


__all__ = ["SpscRing"]
