"""Timing figures of the control loop: fixed-size rings of durations and overrun counters.

:meth:`RingStats.add` and the counters run in the real-time path and allocate nothing; the
summaries run off it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


class RingStats:
    """A fixed-size ring of nanosecond durations with an all-time max and count.

    :meth:`add` runs in the real-time path and allocates nothing; :meth:`summary` runs off
    it (it copies the ring) and gives p50 / p99 over the ring and the all-time max, in us.
    """

    __slots__ = ("_buf", "_i", "_n", "max_ns", "count")

    def __init__(self, size: int):
        self._buf = np.zeros(int(size), dtype=np.int64)
        self.clear()

    def clear(self) -> None:
        self._i = 0
        self._n = 0
        self.max_ns = 0
        self.count = 0

    def add(self, v_ns: int) -> None:
        i = self._i
        self._buf[i] = v_ns
        i += 1
        self._i = 0 if i == self._buf.shape[0] else i
        if self._n < self._buf.shape[0]:
            self._n += 1
        if v_ns > self.max_ns:
            self.max_ns = v_ns
        self.count += 1

    def values_ns(self) -> np.ndarray:
        return self._buf[:self._n].copy()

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
        self.overruns = 0
        self.consecutive_overruns = 0
        self.worst_consecutive_overruns = 0
        self.cycles = 0

    def missed(self, n: int) -> int:
        """A cycle that missed ``n`` deadlines (samples): the streak of such cycles so far."""
        self.overruns += n
        self.consecutive_overruns += 1
        if self.consecutive_overruns > self.worst_consecutive_overruns:
            self.worst_consecutive_overruns = self.consecutive_overruns
        return self.consecutive_overruns

    def on_time(self) -> None:
        """A cycle that met its deadline ends the streak."""
        self.consecutive_overruns = 0

    def clear(self) -> None:
        for r in (self.period, self.wake_latency, self.compute, self.read):
            r.clear()
        self.overruns = self.consecutive_overruns = self.worst_consecutive_overruns = 0
        self.cycles = 0

    def summary(self) -> dict[str, Any]:
        return {"period": self.period.summary(), "wake_latency": self.wake_latency.summary(),
                "compute": self.compute.summary(), "read": self.read.summary(),
                "overruns": self.overruns,
                "consecutive_overruns": self.consecutive_overruns,
                "worst_consecutive_overruns": self.worst_consecutive_overruns,
                "cycles": self.cycles}


__all__ = ["RingStats", "LoopTiming"]
