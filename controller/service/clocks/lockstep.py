"""``lockstep``: simulated time, as fast as the plant allows; each read advances one period.

Time is frozen unless the table is moving (RUNNING / STOPPING) or a post-trip recording is
being completed, and a start (or a reset) re-opens the driver, so the plant starts at rest
from its seed: a lockstep run is the campaign's run, sample for sample.  Nothing here is
late: a cycle takes as long as it takes, and no real-time scheduling is applied.
"""

from __future__ import annotations

from typing import Any

from controller.service.clocks.base import ClockMismatch, ClockPolicy


class LockstepClock(ClockPolicy):
    name = "lockstep"
    realtime = False
    simulated = True

    def check_driver(self, driver: Any) -> None:
        if not getattr(driver, "lockstep", False):
            raise ClockMismatch(f"lockstep needs a lockstep driver; {type(driver).__name__} "
                                f"is not")

    def ticking(self, table_moving: bool) -> bool:
        return table_moving


__all__ = ["LockstepClock"]
