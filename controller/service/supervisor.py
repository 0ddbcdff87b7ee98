"""Safety supervisor, independent of the control algorithm.

A pure object: stepped once per cycle with the sample, the command the controller just
computed and the reference it was tracking, it returns the action the loop must take.  It
never reads a clock, a file or the controller's internals, so it can be tested sample by
sample and cannot be weakened by a controller bug.

Two tiers (:class:`Tier`):

* PROGRAM_STOP: the loop ramps ``ref_scale`` to zero over ``safety.stop_ramp_s``, keeps
  controlling at zero reference, then puts the valve in HOLD.  For conditions where
  controlled motion is still the safest way down: acceleration or force over the limit,
  valve saturated too long, tracking error too large, operator heartbeat lost.
* INTERLOCK: the valve goes to HOLD (or DISABLED, ``safety.interlock_action``) within one
  period and the hydraulics-off output is raised.  For conditions where the controller can
  no longer be trusted or the table is about to leave its stroke: stroke prediction,
  velocity, sensor NaN / invalid / stale / stuck / out of range, loop overruns, driver
  errors, operator abort.

Stroke protection is predictive: the position the table would stop at if the valve were
closed now, ``d + sign(v) (|v| t_latency + v^2 / (2 a_brake))``, must stay inside
``stroke - margin``.  An acceleration-tracking controller cannot be trusted to brake (a
zero acceleration reference keeps the velocity), so this trip closes the valve.

Every trip is latched once, with its cause, time, cycle and the values that caused it
(:class:`Trip`).  :meth:`Supervisor.step` runs in the real-time path and allocates nothing
unless a new trip is raised.
"""

from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


class Tier(enum.IntEnum):
    """What the loop must do; higher wins."""

    NONE = 0
    PROGRAM_STOP = 1
    INTERLOCK = 2


class Cause(enum.IntFlag):
    """One bit per check: the ``safety_flags`` channel of a recording is their OR."""

    NONE = 0
    STROKE = 1 << 0            # predicted stop position beyond stroke - margin
    VELOCITY = 1 << 1          # |v| from the LVDT over the velocity limit
    ACCELERATION = 1 << 2      # |a| over the acceleration limit
    FORCE = 1 << 3             # A_p |delta-P| over the force limit
    VALVE_SATURATION = 1 << 4  # |u| at the command limit for too long
    TRACKING = 1 << 5          # RMS acceleration tracking error too large
    STALE = 1 << 6             # no fresh sample (seq / timestamp not advancing) for too long
    STUCK = 1 << 7             # a channel frozen while the valve is commanded
    SENSOR_NAN = 1 << 8        # a non-finite measurement
    SENSOR_INVALID = 1 << 9    # a channel flagged invalid by the driver
    SENSOR_RANGE = 1 << 10     # a reading at its converter's end of range
    OVERRUN = 1 << 11          # too many consecutive missed deadlines
    DRIVER = 1 << 12           # the driver raised an I/O error
    OPERATOR_ABORT = 1 << 13   # the operator pressed abort
    HEARTBEAT = 1 << 14        # the operator console went silent (if configured)
    LOOP_ERROR = 1 << 15       # an unexpected exception inside the loop


TIER_OF: dict[Cause, Tier] = {
    Cause.STROKE: Tier.INTERLOCK,
    Cause.VELOCITY: Tier.INTERLOCK,
    Cause.ACCELERATION: Tier.PROGRAM_STOP,
    Cause.FORCE: Tier.PROGRAM_STOP,
    Cause.VALVE_SATURATION: Tier.PROGRAM_STOP,
    Cause.TRACKING: Tier.PROGRAM_STOP,
    Cause.STALE: Tier.INTERLOCK,
    Cause.STUCK: Tier.INTERLOCK,
    Cause.SENSOR_NAN: Tier.INTERLOCK,
    Cause.SENSOR_INVALID: Tier.INTERLOCK,
    Cause.SENSOR_RANGE: Tier.INTERLOCK,
    Cause.OVERRUN: Tier.INTERLOCK,
    Cause.DRIVER: Tier.INTERLOCK,
    Cause.OPERATOR_ABORT: Tier.INTERLOCK,
    Cause.HEARTBEAT: Tier.PROGRAM_STOP,
    Cause.LOOP_ERROR: Tier.INTERLOCK,
}

#: Causes that are events, not conditions: gone as soon as the operator resets.
EVENT_CAUSES = (Cause.OVERRUN | Cause.DRIVER | Cause.OPERATOR_ABORT | Cause.HEARTBEAT
                | Cause.LOOP_ERROR | Cause.TRACKING | Cause.VALVE_SATURATION | Cause.STUCK)


def cause_names(flags: int) -> list[str]:
    """Lower-case names of the bits set in ``flags`` (off the real-time path)."""
    return [c.name.lower() for c in Cause if c and flags & c]


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds in SI units and in cycles, derived once from the config and the rig."""

    dt_s: float
    stroke_m: float
    stop_within_m: float
    brake_decel_m_s2: float
    brake_latency_s: float
    velocity_limit_m_s: float
    velocity_window_cycles: int
    accel_limit_m_s2: float
    force_limit_n: float
    piston_area_m2: float
    valve_saturation_v: float
    valve_saturation_cycles: int
    tracking_rms_m_s2: float
    tracking_alpha: float
    stale_cycles: int
    stuck_cycles: int
    stuck_min_cmd_v: float
    disp_range_m: float
    acc_range_m_s2: float
    dp_range_pa: float

    @classmethod
    def derive(cls, safety: Any, rig: Any, specimen_mass_kg: float, rate_hz: float,
               command_limit_v: float | None = None) -> "SafetyLimits":
        """Limits from ``[safety]`` (a SafetyConfig) where set, else from the rig description
        (a :class:`drivers.rig.Rig`: the table's ratings, never the simulator's truth).

        Derived defaults: stroke = table.stroke_m; braking deceleration = the rated force
        over the table mass (the simulated table, valve closed at 1.3 m/s, stops at about
        twice that, through the oil column); velocity = the rated table velocity;
        acceleration = 90 % of the accelerometer range; force = 90 % of p_s A_p; command
        limit = valve.command_limit_v.
        """
        dt = 1.0 / rate_hz
        t, h, sn = rig.table, rig.hydraulics, rig.sensors
        if command_limit_v is None:
            command_limit_v = rig.valve.command_limit_v
        stroke = safety.stroke_m or t.stroke_m
        if safety.stroke_margin_m >= stroke:
            raise ValueError(f"safety.stroke_margin_m ({safety.stroke_margin_m} m) must be below "
                             f"the stroke ({stroke} m)")
        # A closed valve brakes the table through the oil column; the specimen rides on its
        # spring, so over the ~10 ms of a stop only the table mass is braked directly.
        brake = safety.brake_decel_m_s2 or t.force_limit_n / t.mass_kg

        def cycles(seconds: float) -> int:
            # "Within the configured time": the largest whole number of periods that fits.
            return max(1, int(math.floor(seconds * rate_hz + 1e-9)))

        frac = safety.sensor_range_frac
        return cls(
            dt_s=dt, stroke_m=stroke, stop_within_m=stroke - safety.stroke_margin_m,
            brake_decel_m_s2=brake, brake_latency_s=safety.brake_latency_s,
            velocity_limit_m_s=safety.velocity_limit_m_s or t.velocity_limit_m_s,
            velocity_window_cycles=max(1, int(round(safety.velocity_window_s * rate_hz))),
            accel_limit_m_s2=safety.accel_limit_m_s2 or 0.9 * sn.accel_range_m_s2,
            force_limit_n=safety.force_limit_n or 0.9 * h.supply_pressure_pa * h.piston_area_m2,
            piston_area_m2=h.piston_area_m2,
            valve_saturation_v=safety.valve_saturation_frac * command_limit_v,
            valve_saturation_cycles=cycles(safety.valve_saturation_s),
            tracking_rms_m_s2=safety.tracking_error_m_s2,
            tracking_alpha=min(1.0, dt / safety.tracking_window_s),
            stale_cycles=cycles(safety.stale_timeout_s),
            stuck_cycles=cycles(safety.stuck_time_s),
            stuck_min_cmd_v=safety.stuck_min_cmd_v,
            disp_range_m=frac * sn.lvdt_range_m, acc_range_m_s2=frac * sn.accel_range_m_s2,
            dp_range_pa=frac * sn.dp_range_pa)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Trip:
    """One latched trip: what, which tier, when (sample time and cycle) and the values."""

    cause: str
    tier: str
    t_s: float
    cycle: int
    message: str
    values: dict

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class Supervisor:
    """Limits and sensor plausibility, stepped once per cycle.

    Attributes readable from other threads (plain references, updated in place):
    ``flags`` (causes whose condition holds this cycle), ``latched`` (causes that tripped
    since the last reset), ``trips`` (list of :class:`Trip`), ``velocity_m_s``,
    ``predicted_stop_m``.
    """

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self._disp_ring = np.zeros(limits.velocity_window_cycles + 1)
        self.trips: list[Trip] = []
        self.latched = 0
        self.reset()

    # -- off the real-time path ------------------------------------------------------------
    def reset(self, keep_latched: bool = True) -> None:
        """Forget the signal history (start of a run, re-opened plant); latches stay unless
        ``keep_latched`` is False."""
        self.flags = 0
        self.velocity_m_s = 0.0
        self.predicted_stop_m = 0.0
        self.tracking_rms_m_s2 = 0.0
        self._ms_err = 0.0
        self._ring_i = 0
        self._ring_n = 0
        self._last_seq = None
        self._last_t_s = -math.inf
        self._stale_n = 0
        self._sat_n = 0
        self._stuck_n = [0, 0, 0]
        self._last_vals = [math.nan, math.nan, math.nan]
        self._cycle = 0
        if not keep_latched:
            self.latched = 0

    @property
    def last_t_s(self) -> float:
        """Time stamp of the last fresh sample [s] (-inf before the first)."""
        return self._last_t_s

    def begin_moving(self) -> None:
        """Start of a run: restart the command-related checks (saturation, tracking, stuck)."""
        self._ms_err = 0.0
        self.tracking_rms_m_s2 = 0.0
        self._sat_n = 0
        self._stuck_n = [0, 0, 0]

    def blocking_causes(self) -> int:
        """Causes that still hold now and so forbid a reset (conditions, not events)."""
        return self.flags & ~int(EVENT_CAUSES)

    def acknowledge(self) -> None:
        """Operator reset: clear the latches (the caller checked blocking_causes() first)."""
        self.latched = 0

    def external(self, cause: Cause, t_s: float, message: str, **values: float) -> Tier:
        """A trip raised outside the sensor checks (abort, overrun, driver error, heartbeat)."""
        return self._trip(cause, t_s, message, values)

    # -- real-time path --------------------------------------------------------------------
    def step(self, sample: Any, valve_cmd_v: float, a_ref_m_s2: float, moving: bool) -> Tier:
        """Check one cycle; returns the highest tier among the causes that newly tripped.

        ``sample`` is the :class:`drivers.base.Sample` read this cycle, or None when no
        sample arrived (read timeout).  ``valve_cmd_v`` is the command about to be written,
        ``a_ref_m_s2`` the reference acceleration it tracks (desired x ref_scale);
        ``moving`` says the controller drives the valve (RUNNING / STOPPING), which enables
        the tracking, saturation and stuck checks.
        """
        L = self.limits
        self._cycle += 1
        flags = 0
        t_s = self._last_t_s
        fresh = sample is not None
        if fresh:
            t_s = sample.t_s
            if sample.seq == self._last_seq or not t_s > self._last_t_s:
                fresh = False
        if not fresh:
            self._stale_n += 1
            if self._stale_n >= L.stale_cycles:
                flags |= Cause.STALE
            # No new information on the other conditions: they keep their last value.
            self.flags = flags | (self.flags & ~Cause.STALE)
            return self._raise(self.flags, t_s, valve_cmd_v, a_ref_m_s2, sample)
        self._stale_n = 0
        self._last_seq = sample.seq
        self._last_t_s = t_s
        d, a, p = sample.disp_m, sample.acc_m_s2, sample.dp_pa
        if not (math.isfinite(d) and math.isfinite(a) and math.isfinite(p)):
            flags |= Cause.SENSOR_NAN
        elif (sample.valid & 7) != 7:
            flags |= Cause.SENSOR_INVALID
        else:
            if abs(d) >= L.disp_range_m or abs(a) >= L.acc_range_m_s2 or abs(p) >= L.dp_range_pa:
                flags |= Cause.SENSOR_RANGE
            flags |= self._motion_checks(d, a, p)
            if moving:
                flags |= self._command_checks(d, a, p, valve_cmd_v, a_ref_m_s2)
            else:
                self._sat_n = 0
                self._stuck_n[0] = self._stuck_n[1] = self._stuck_n[2] = 0
        self.flags = flags
        return self._raise(flags, t_s, valve_cmd_v, a_ref_m_s2, sample)

    def _motion_checks(self, d: float, a: float, p: float) -> int:
        L = self.limits
        flags = 0
        ring = self._disp_ring
        n = ring.shape[0]
        i = self._ring_i
        ring[i] = d
        self._ring_i = (i + 1) % n
        if self._ring_n < n:
            self._ring_n += 1
        m = self._ring_n - 1
        # Velocity from the LVDT over a short window: noise / (m dt) stays small, lag m dt / 2.
        v = (d - ring[(i - m) % n]) / (m * L.dt_s) if m > 0 else 0.0
        self.velocity_m_s = v
        speed = abs(v)
        stop = d + math.copysign(speed * L.brake_latency_s
                                 + speed * speed / (2.0 * L.brake_decel_m_s2), v)
        self.predicted_stop_m = stop
        if abs(stop) > L.stop_within_m or abs(d) > L.stop_within_m:
            flags |= Cause.STROKE
        if speed > L.velocity_limit_m_s:
            flags |= Cause.VELOCITY
        if abs(a) > L.accel_limit_m_s2:
            flags |= Cause.ACCELERATION
        if abs(p) * L.piston_area_m2 > L.force_limit_n:
            flags |= Cause.FORCE
        return flags

    def _command_checks(self, d: float, a: float, p: float, u: float, a_ref: float) -> int:
        L = self.limits
        flags = 0
        if abs(u) >= L.valve_saturation_v:
            self._sat_n += 1
            if self._sat_n >= L.valve_saturation_cycles:
                flags |= Cause.VALVE_SATURATION
        else:
            self._sat_n = 0
        if L.tracking_rms_m_s2 > 0.0:
            e = a_ref - a
            self._ms_err += L.tracking_alpha * (e * e - self._ms_err)
            self.tracking_rms_m_s2 = math.sqrt(self._ms_err)
            if self.tracking_rms_m_s2 > L.tracking_rms_m_s2:
                flags |= Cause.TRACKING
        # A live sensor on a moving table never repeats exactly for long; a dead one does.
        commanded = abs(u) >= L.stuck_min_cmd_v
        last = self._last_vals
        stuck = self._stuck_n
        for j, x in ((0, d), (1, a), (2, p)):
            if commanded and x == last[j]:
                stuck[j] += 1
                if stuck[j] >= L.stuck_cycles:
                    flags |= Cause.STUCK
            else:
                stuck[j] = 0
            last[j] = x
        return flags

    def _raise(self, flags: int, t_s: float, u: float, a_ref: float, sample: Any) -> Tier:
        new = flags & ~self.latched
        if not new:
            return Tier.NONE
        tier = Tier.NONE
        for c in Cause:
            if c and new & c:
                values = self._values(u, a_ref, sample)
                tier = max(tier, self._trip(c, t_s, _MESSAGES[c], values))
        return tier

    def _values(self, u: float, a_ref: float, sample: Any) -> dict:
        out = {"valve_cmd_v": u, "a_ref_m_s2": a_ref, "velocity_m_s": self.velocity_m_s,
               "predicted_stop_m": self.predicted_stop_m,
               "tracking_rms_m_s2": self.tracking_rms_m_s2, "stale_cycles": self._stale_n}
        if sample is not None:
            out.update(disp_m=sample.disp_m, acc_m_s2=sample.acc_m_s2, dp_pa=sample.dp_pa,
                       seq=sample.seq, valid=sample.valid)
        return out

    def _trip(self, cause: Cause, t_s: float, message: str, values: dict) -> Tier:
        tier = TIER_OF[cause]
        if self.latched & cause:
            return Tier.NONE
        self.latched |= cause
        self.trips.append(Trip(cause.name.lower(), tier.name.lower(), float(t_s), self._cycle,
                               message, {k: float(v) for k, v in values.items()}))
        return tier


_MESSAGES = {
    Cause.STROKE: "predicted stop position beyond stroke - margin",
    Cause.VELOCITY: "table velocity over the limit",
    Cause.ACCELERATION: "table acceleration over the limit",
    Cause.FORCE: "actuator force over the limit",
    Cause.VALVE_SATURATION: "valve command saturated too long",
    Cause.TRACKING: "acceleration tracking error too large",
    Cause.STALE: "no fresh sample within the stale timeout",
    Cause.STUCK: "a sensor channel is frozen while the valve is commanded",
    Cause.SENSOR_NAN: "a measurement is not finite",
    Cause.SENSOR_INVALID: "the driver flagged a channel invalid",
    Cause.SENSOR_RANGE: "a reading is at its sensor's end of range",
}


__all__ = ["Tier", "Cause", "TIER_OF", "EVENT_CAUSES", "SafetyLimits", "Trip", "Supervisor",
           "cause_names"]
