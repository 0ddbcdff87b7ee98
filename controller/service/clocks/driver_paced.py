"""``driver``: the driver paces the loop; ``read`` blocks until the next hardware sample
(a DAQ card's sample clock, a CAN SYNC).

The hardware keeps sampling while a cycle runs: a cycle longer than the sample period has
missed a sample, and so does one that started more than a period after the one before.
"""

from __future__ import annotations

from typing import Any

from controller.service.clocks.base import ClockMismatch, ClockPolicy


class DriverPacedClock(ClockPolicy):
    name = "driver"
    paced_by_read = True

    def check_driver(self, driver: Any) -> None:
        if not getattr(driver, "paces_loop", False) or getattr(driver, "lockstep", False):
            raise ClockMismatch(f"clock = \"driver\" needs a driver whose read waits for the "
                                f"hardware; {type(driver).__name__} does not")

    def default_read_timeout_s(self) -> float:
        return 2.0 * self.period_ns * 1e-9

    def sampled(self, wake_ns: int) -> int:
        return self.now_ns()

    def latency_ns(self, wake_ns: int) -> int:
        late = wake_ns - self.prev_wake_ns - self.period_ns
        return late if late > 0 else 0

    def finish(self, wake_ns: int, end_ns: int) -> int:
        self.prev_wake_ns = wake_ns
        return 1 if end_ns - wake_ns > self.period_ns else 0


__all__ = ["DriverPacedClock"]
