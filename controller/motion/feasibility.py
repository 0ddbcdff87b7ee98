"""Can the table follow this motion?  Stroke, velocity and actuator-force demands vs the limits.

The demands of a prepared motion (:class:`~controller.motion.preprocess.PreparedMotion`) at its
scale, against the table's rated limits (``rig.table`` of the rig description,
:mod:`drivers.rig` -- the ratings of the table, never the simulator's physical truth):

* stroke: max |d_t|, d_t the double integral of the desired acceleration, vs ``stroke_m``;
* velocity: max |v_t| vs ``velocity_limit_m_s``;
* force: max |F_a| vs ``force_limit_n``, with the actuator force from Eq. 6 of Tsai et al.
  (2018) rearranged, m_t a_t = F_a + c_s v_s + k_s d_s - k d_t, and the specimen's own
  equation (Eq. 5) m_s (a_t + a_s) = -(c_s v_s + k_s d_s):

      F_a = m_t a_t + m_s (a_t + a_s) + k d_t

  where a_t + a_s is the absolute acceleration of the specimen, taken from the linear SDOF
  response of the specimen (``rig.specimen`` frequency and damping, the given mass)
  to the desired table motion.  This is the force a perfect controller would need; the oil
  column, friction and tracking error are left out, which is one reason for the margin.

Every demand is linear in the record's scale, so the largest scale that fits is
scale * min(allowed / demand) over the three limits.  Each limit may be used up to ``margin``
(default 0.9) of its rating, keeping a reserve for tracking error and for what the linear
estimate leaves out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.motion.preprocess import PreparedMotion
from controller.motion.spectrum import sdof_response
from drivers.rig import Rig
from plant_sim.linear import specimen_stiffness_damping


@dataclass(frozen=True)
class LimitCheck:
    """One demand against one rated limit."""

    quantity: str    # "table displacement", "table velocity", "actuator force"
    parameter: str   # the rig file's key, e.g. "table.stroke_m"
    unit: str
    demand: float    # peak demand at the prepared motion's scale
    limit: float     # rated value
    allowed: float   # margin * limit

    @property
    def ok(self) -> bool:
        return self.demand <= self.allowed

    @property
    def scale_factor(self) -> float:
        """Factor by which the motion's amplitude may grow before this limit is reached."""
        return math.inf if self.demand == 0.0 else self.allowed / self.demand


@dataclass(frozen=True)
class FeasibilityReport:
    """The three checks of one prepared motion on one table with one specimen."""

    name: str
    scale: float
    specimen_mass_kg: float
    margin: float
    checks: tuple[LimitCheck, ...]

    @property
    def feasible(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def governing(self) -> LimitCheck:
        """The limit that would be reached first as the scale grows."""
        return min(self.checks, key=lambda c: c.scale_factor)

    @property
    def max_scale(self) -> float:
        """The largest record scale (same meaning as ``PreparedMotion.scale``) within every limit."""
        return self.scale * self.governing.scale_factor

    def message(self) -> str:
        """One line: the governing limit, demand vs allowed, and the largest scale that fits."""
        g = self.governing
        verb = "exceeds" if not g.ok else "is within"
        line = (f"{self.name} at scale {self.scale:g} with a {self.specimen_mass_kg:g} kg specimen: "
                f"peak {g.quantity} {g.demand:.4g} {g.unit} {verb} the allowed {g.allowed:.4g} {g.unit} "
                f"({self.margin:.0%} of {g.parameter} = {g.limit:g} {g.unit}); "
                f"the largest scale that fits is {self.max_scale:.3g}")
        others = [c.quantity for c in self.checks if not c.ok and c is not g]
        return line + (f" (also exceeded: {', '.join(others)})" if others else "")


class InfeasibleRecord(ValueError):
    """The table cannot follow a motion at the requested scale; ``report`` holds the details."""

    def __init__(self, report: FeasibilityReport):
        super().__init__(report.message())
        self.report = report

    @property
    def max_scale(self) -> float:
        """The largest record scale that fits (``report.max_scale``)."""
        return self.report.max_scale


def actuator_force_n(prepared: PreparedMotion, rig: Rig, specimen_mass_kg: float) -> np.ndarray:
    """Actuator force history F_a [N] a perfect controller needs for the motion (module docstring)."""
    t, s = rig.table, rig.specimen
    force = t.mass_kg * prepared.acc_m_s2 + t.centring_stiffness_n_m * prepared.disp_m
    if specimen_mass_kg > 0.0:
        u, v = sdof_response(prepared.acc_m_s2, prepared.dt_s, s.natural_freq_hz, s.damping_ratio)
        k_s, c_s = specimen_stiffness_damping(specimen_mass_kg, s.natural_freq_hz, s.damping_ratio)
        force = force - (k_s * u + c_s * v)  # = + m_s * (absolute specimen acceleration)
    return force


def check_feasibility(prepared: PreparedMotion, rig: Rig, specimen_mass_kg: float,
                      margin: float = 0.9, raise_if_infeasible: bool = True) -> FeasibilityReport:
    """Check a prepared motion against the table's stroke, velocity and force limits.

    Raises :class:`InfeasibleRecord` (message: the limit exceeded, demand vs allowed, the largest
    scale that fits) unless ``raise_if_infeasible`` is False; the report is returned either way
    (and attached to the exception), with ``max_scale`` for the campaign's use.
    """
    if not (math.isfinite(specimen_mass_kg) and specimen_mass_kg >= 0.0):
        raise ValueError(f"specimen mass must be a finite value >= 0 kg, got {specimen_mass_kg!r}")
    if not 0.0 < margin <= 1.0:
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    t = rig.table
    demands = (
        ("table displacement", "table.stroke_m", "m", prepared.peak_disp_m, t.stroke_m),
        ("table velocity", "table.velocity_limit_m_s", "m/s", prepared.peak_vel_m_s, t.velocity_limit_m_s),
        ("actuator force", "table.force_limit_n", "N",
         float(np.max(np.abs(actuator_force_n(prepared, rig, specimen_mass_kg)))), t.force_limit_n),
    )
    checks = tuple(LimitCheck(q, p, u, float(d), float(lim), margin * float(lim)) for q, p, u, d, lim in demands)
    report = FeasibilityReport(prepared.name, prepared.scale, float(specimen_mass_kg), float(margin), checks)
    if raise_if_infeasible and not report.feasible:
        raise InfeasibleRecord(report)
    return report
