"""``timer``: absolute deadlines on CLOCK_MONOTONIC.

``due += period``; sleep until ``spin`` before the deadline, then busy-wait the tail.  A
cycle that ends past the next deadline skips the deadlines it missed (never a catch-up
burst, which would drive the valve with stale arithmetic); the valve keeps the last command
meanwhile, and the loop counts the skipped deadlines as overruns.
"""

from __future__ import annotations

import time

from controller.service.clocks.base import ClockPolicy


class TimerClock(ClockPolicy):
    name = "timer"

    def __init__(self, period_ns: int, spin_ns: int = 100_000, now_ns=time.monotonic_ns,
                 sleep_s=time.sleep):
        super().__init__(period_ns, spin_ns, now_ns)
        self.sleep_s = sleep_s
        self.due_ns = 0
        self.restart()

    def restart(self) -> None:
        self.due_ns = self.now_ns() + self.period_ns
        self.prev_wake_ns = self.due_ns - self.period_ns

    def wait(self) -> int:
        now = self.now_ns
        due = self.due_ns
        rem = due - now()
        if rem > self.spin_ns:
            self.sleep_s((rem - self.spin_ns) * 1e-9)
        while now() < due:
            pass
        return now()

    def latency_ns(self, wake_ns: int) -> int:
        return wake_ns - self.due_ns

    def finish(self, wake_ns: int, end_ns: int) -> int:
        self.prev_wake_ns = wake_ns
        period = self.period_ns
        due = self.due_ns + period
        missed = 0
        if end_ns > due:
            missed = (end_ns - due) // period + 1
            due += missed * period
        self.due_ns = due
        return int(missed)


__all__ = ["TimerClock"]
