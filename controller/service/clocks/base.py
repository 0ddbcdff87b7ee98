"""The clock policy interface (see :mod:`controller.service.clocks`)."""

from __future__ import annotations

import time
from typing import Any, Callable


class ClockMismatch(ValueError):
    """The driver cannot run under this clock (message names both)."""


class ClockPolicy:
    """Base of the clock policies.

    Attributes:
        name: the ``[loop] clock`` value.
        realtime: the loop thread gets SCHED_FIFO, affinity and mlockall (wall-time clocks).
        simulated: time is simulated; a start (and a reset) restarts the plant from its seed,
            so a run is the campaign's run sample for sample.
        paced_by_read: the cycle starts when ``driver.read`` returns, not at a deadline.
    """

    name = ""
    realtime = True
    simulated = False
    paced_by_read = False

    def __init__(self, period_ns: int, spin_ns: int = 100_000,
                 now_ns: Callable[[], int] = time.monotonic_ns):
        self.period_ns = int(period_ns)
        self.spin_ns = int(spin_ns)
        self.now_ns = now_ns
        self.prev_wake_ns = 0

    def check_driver(self, driver: Any) -> None:
        """Raise :class:`ClockMismatch` when ``driver`` cannot run under this clock."""

    def default_read_timeout_s(self) -> float:
        """How long a read may wait before the cycle counts as sample-less."""
        return 0.5 * self.period_ns * 1e-9

    def ticking(self, table_moving: bool) -> bool:
        """Whether time moves now (only the lockstep clock ever stands still)."""
        return True

    def restart(self) -> None:
        """The loop was idle (driver closed, time frozen): the next cycle starts afresh."""
        self.prev_wake_ns = self.now_ns()

    def wait(self) -> int:
        """Block until the next cycle is due; the cycle's wake time [ns]."""
        return self.now_ns()

    def sampled(self, wake_ns: int) -> int:
        """Called after the read: the wake time the cycle is accounted from."""
        return wake_ns

    def latency_ns(self, wake_ns: int) -> int:
        """How late the cycle started."""
        return 0

    def finish(self, wake_ns: int, end_ns: int) -> int:
        """End of a cycle: the number of deadlines (or samples) it missed, 0 if on time."""
        self.prev_wake_ns = wake_ns
        return 0


__all__ = ["ClockPolicy", "ClockMismatch"]
