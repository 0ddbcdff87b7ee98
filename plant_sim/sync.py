"""The per-SYNC order of the simulated rig, written once.

On every SYNC (CiA 301) a simulated rig does, in this order:

1. advance the plant one period with the command that was active (not on the first SYNC of
   a session: the plant starts at rest, from its seed);
2. make the command received since the previous SYNC active (a synchronous RPDO takes
   effect on the next SYNC), as the valve's mode gives it: the setpoint if ACTIVE, else the
   hold setpoint;
3. sample the sensors.

:class:`drivers.sim.InProcessDriver` and the HIL simulator (:mod:`plant_sim.hil`) both run
this object, so an in-process lockstep run and one over CAN give bit-identical samples for
one seed.  In real time the plant advances on the simulator's own clock instead, and a SYNC
does steps 2 and 3 only (``advance=False``).
"""

from __future__ import annotations

from typing import Callable

from plant_sim.model import TablePlant


class SyncStep:
    """One SYNC of ``plant``; :attr:`active_v` is the command the spool is following."""

    __slots__ = ("plant", "active_v", "_first")

    def __init__(self, plant: TablePlant):
        self.plant = plant
        self.reset()

    def reset(self) -> None:
        """A new session: the next SYNC samples the plant without advancing it."""
        self.active_v = 0.0
        self._first = True

    def __call__(self, latch_command_v: Callable[[], float],
                 advance: bool = True) -> tuple[float, float, float]:
        """Steps 1-3; ``latch_command_v()`` returns the command that becomes active now.
        Returns the raw sensor readings (displacement m, acceleration m/s^2, Delta-P Pa)."""
        plant = self.plant
        if advance and not self._first:
            raw = plant.advance_and_sample(self.active_v)   # 1 and 3 in one compiled call;
            self.active_v = latch_command_v()                # 2 does not change the sample
            return raw
        self._first = False
        self.active_v = latch_command_v()
        return plant.sample()


__all__ = ["SyncStep"]
