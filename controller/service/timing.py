"""Timing figures of the control loop: fixed-size rings of durations and overrun counters.

Rings and counters live in shared memory (:mod:`controller.service.shm`), so the service
process reads the figures of a loop running in its own process without asking it.
:meth:`RingStats.add` and the counters run in the real-time path (compiled, allocating
nothing); the summaries run off it, in whichever process asks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from controller.service.shm import shared_array

_I, _N, _MAX, _COUNT = 0, 1, 2, 3                 # RingStats counters
_OVERRUNS, _CONSECUTIVE, _WORST, _CYCLES = 0, 1, 2, 3  # LoopTiming counters


@njit(cache=True)
def _ring_add(buf, ctr, v_ns):
    i = ctr[_I]
    buf[i] = v_ns
    i += 1
    ctr[_I] = 0 if i == buf.shape[0] else i
    if ctr[_N] < buf.shape[0]:
        ctr[_N] += 1
    if v_ns > ctr[_MAX]:
        ctr[_MAX] = v_ns
    ctr[_COUNT] += 1


@njit(cache=True)
def _account(pb, pc, lb, lc, cb, cc, rb, rc, ctr, period_ns, latency_ns, compute_ns, read_ns):
    ctr[_CYCLES] += 1
    _ring_add(pb, pc, period_ns)
    _ring_add(lb, lc, latency_ns)
    _ring_add(cb, cc, compute_ns)
    _ring_add(rb, rc, read_ns)


class RingStats:
    """A fixed-size ring of nanosecond durations with an all-time max and count.

    :meth:`add` runs in the real-time path and allocates nothing; :meth:`summary` runs off
    it (it copies the ring) and gives p50 / p99 over the ring and the all-time max, in us.
    """

    __slots__ = ("_buf", "_ctr")

    def __init__(self, size: int):
        self._buf = shared_array(int(size), np.int64)
        self._ctr = shared_array(4, np.int64)

    def clear(self) -> None:
        self._ctr[:] = 0

    def add(self, v_ns: int) -> None:
        _ring_add(self._buf, self._ctr, v_ns)

    @property
    def max_ns(self) -> int:
        return int(self._ctr[_MAX])

    @property
    def count(self) -> int:
        return int(self._ctr[_COUNT])

    def values_ns(self) -> np.ndarray:
        """The ring's values, oldest first."""
        n, i = int(self._ctr[_N]), int(self._ctr[_I])
        if n < self._buf.shape[0]:
            return self._buf[:n].copy()
        return np.concatenate((self._buf[i:], self._buf[:i]))

    def summary(self) -> dict[str, float]:
        v = self.values_ns()
        if v.size == 0:
            return {"p50_us": math.nan, "p99_us": math.nan, "max_us": math.nan, "n": 0}
        p50, p99 = np.percentile(v, [50.0, 99.0])
        return {"p50_us": float(p50) / 1e3, "p99_us": float(p99) / 1e3,
                "max_us": self.max_ns / 1e3, "n": int(self.count)}


class LoopTiming:
    """Timing of the loop: period, wake latency, compute and driver-read rings, overrun counters."""

    def __init__(self, window: int):
        self.period = RingStats(window)
        self.wake_latency = RingStats(window)
        self.compute = RingStats(window)
        #: The driver read inside the compute time (the in-process plant's step, a bus
        #: exchange); 0 when the read is the wait for the sample (driver-paced clock).
        self.read = RingStats(window)
        self._ctr = shared_array(4, np.int64)

    overruns = property(lambda self: int(self._ctr[_OVERRUNS]))
    consecutive_overruns = property(lambda self: int(self._ctr[_CONSECUTIVE]))
    worst_consecutive_overruns = property(lambda self: int(self._ctr[_WORST]))
    cycles = property(lambda self: int(self._ctr[_CYCLES]))

    def account(self, period_ns: int, latency_ns: int, compute_ns: int, read_ns: int) -> None:
        """One cycle's durations (real-time path)."""
        p, w, c, r = self.period, self.wake_latency, self.compute, self.read
        _account(p._buf, p._ctr, w._buf, w._ctr, c._buf, c._ctr, r._buf, r._ctr, self._ctr,
                 period_ns, latency_ns, compute_ns, read_ns)

    def missed(self, n: int) -> int:
        """A cycle that missed ``n`` deadlines (samples): the streak of such cycles so far."""
        c = self._ctr
        c[_OVERRUNS] += n
        c[_CONSECUTIVE] += 1
        if c[_CONSECUTIVE] > c[_WORST]:
            c[_WORST] = c[_CONSECUTIVE]
        return int(c[_CONSECUTIVE])

    def on_time(self) -> None:
        """A cycle that met its deadline ends the streak."""
        self._ctr[_CONSECUTIVE] = 0

    def clear(self) -> None:
        for r in (self.period, self.wake_latency, self.compute, self.read):
            r.clear()
        self._ctr[:] = 0

    def summary(self) -> dict[str, Any]:
        return {"period": self.period.summary(), "wake_latency": self.wake_latency.summary(),
                "compute": self.compute.summary(), "read": self.read.summary(),
                "overruns": self.overruns,
                "consecutive_overruns": self.consecutive_overruns,
                "worst_consecutive_overruns": self.worst_consecutive_overruns,
                "cycles": self.cycles}


__all__ = ["RingStats", "LoopTiming"]
