"""How the control loop waits for its next cycle: one policy object per clock.

In the manner of ros2_control's sleep policies, the loop's body is the same whatever paces
it; a policy decides when the next cycle starts and what counts as late:

* :class:`TimerClock` (``timer``): absolute deadlines on CLOCK_MONOTONIC;
* :class:`DriverPacedClock` (``driver``): ``driver.read`` blocks until the next hardware
  sample (DAQ sample clock, CAN SYNC);
* :class:`LockstepClock` (``lockstep``): simulated time, one period per read, frozen while
  nothing moves the table.

The loop asks a policy, once per cycle, in this order: :meth:`ClockPolicy.wait` (returns the
cycle's wake time), then (after the read) :meth:`ClockPolicy.sampled`, then
:meth:`ClockPolicy.finish` (returns the deadlines or samples the cycle missed).  Which
drivers a clock can run, whether the loop applies real-time scheduling and whether a start
restarts the simulated plant are properties of the policy, not string comparisons spread
over the service.
"""

from __future__ import annotations

from controller.service.clocks.base import ClockPolicy, ClockMismatch
from controller.service.clocks.driver_paced import DriverPacedClock
from controller.service.clocks.lockstep import LockstepClock
from controller.service.clocks.timer import TimerClock

CLOCKS: dict[str, type[ClockPolicy]] = {
    c.name: c for c in (TimerClock, DriverPacedClock, LockstepClock)}


def make_clock(name: str, rate_hz: float, spin_us: float = 100.0) -> ClockPolicy:
    """The policy called ``name`` (``[loop] clock``) for a loop at ``rate_hz``."""
    try:
        cls = CLOCKS[name]
    except KeyError:
        raise ValueError(f"unknown clock {name!r} (one of {', '.join(CLOCKS)})") from None
    return cls(int(round(1e9 / rate_hz)), spin_ns=int(spin_us * 1e3))


__all__ = ["ClockPolicy", "ClockMismatch", "TimerClock", "DriverPacedClock", "LockstepClock",
           "CLOCKS", "make_clock"]
