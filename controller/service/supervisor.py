"""Safety: the supervisor's rules and the actions they trigger, in one module.

The rules (:class:`Supervisor`) are a pure object: stepped once per cycle with the sample,
the command the controller just computed and the reference it was tracking, it returns the
tier the loop must act on.  It never reads a clock, a file or the controller's internals, so
it can be tested sample by sample and cannot be weakened by a controller bug.

The actions (:class:`SafetyActions`, :class:`StopRamp`) are the only code that puts the
valve safe, switches the hydraulics off or on, and ramps the reference down; the loop, and
the service when the loop cannot act, call them.  The loop's order within a cycle is part
of the contract: the sample is judged *before* the cycle's command is written, and on an
interlock the command is never written (the valve is made safe instead).

Two tiers (:class:`Tier`):

* PROGRAM_STOP: the loop ramps ``ref_scale`` to zero over ``safety.stop_ramp_s``, keeps
  controlling at zero reference, then puts the valve in HOLD.  For conditions where
  controlled motion is still the safest way down: acceleration or force over the limit,
  valve saturated too long, tracking error too large, operator heartbeat lost, recording
  reader a whole ring behind (no sample is lost; the run stops before memory grows).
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
from typing import Any, Callable

import numpy as np
from numba import njit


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
    RECORDER = 1 << 16         # the recording ring's reader fell a whole ring behind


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
    Cause.RECORDER: Tier.PROGRAM_STOP,
}

#: Causes that are events, not conditions: gone as soon as the operator resets.
EVENT_CAUSES = (Cause.OVERRUN | Cause.DRIVER | Cause.OPERATOR_ABORT | Cause.HEARTBEAT
                | Cause.LOOP_ERROR | Cause.RECORDER | Cause.TRACKING | Cause.VALVE_SATURATION | Cause.STUCK)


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


# -- the rules, compiled ----------------------------------------------------------------------
# The per-cycle checks run as one numba-compiled call over preallocated state (``st``), the
# limits as a vector (``lim``) and the LVDT ring: nothing is allocated, no Python object is
# touched.  Only a *new* trip returns to Python (to record its cause and values).

(S_LAST_SEQ, S_HAVE_SEQ, S_LAST_T, S_STALE_N, S_SAT_N, S_STUCK0, S_STUCK1, S_STUCK2,
 S_LAST0, S_LAST1, S_LAST2, S_RING_I, S_RING_N, S_MS_ERR, S_VEL, S_STOP, S_TRACK,
 S_FLAGS, S_INVALID_N) = range(19)
N_STATE = 19
(L_DT, L_STOP_WITHIN, L_BRAKE, L_LATENCY, L_VLIM, L_ALIM, L_FLIM, L_AREA, L_SAT_V,
 L_SAT_CYC, L_TRACK, L_ALPHA, L_STALE_CYC, L_STUCK_CYC, L_STUCK_MIN, L_DISP_RANGE,
 L_ACC_RANGE, L_DP_RANGE) = range(18)

_STROKE, _VELOCITY, _ACCELERATION, _FORCE = (int(Cause.STROKE), int(Cause.VELOCITY),
                                             int(Cause.ACCELERATION), int(Cause.FORCE))
_SATURATION, _TRACKING, _STALE, _STUCK = (int(Cause.VALVE_SATURATION), int(Cause.TRACKING),
                                          int(Cause.STALE), int(Cause.STUCK))
_NAN, _INVALID, _RANGE = int(Cause.SENSOR_NAN), int(Cause.SENSOR_INVALID), int(Cause.SENSOR_RANGE)


def _limits_vector(L: SafetyLimits) -> np.ndarray:
    return np.array([L.dt_s, L.stop_within_m, L.brake_decel_m_s2, L.brake_latency_s,
                     L.velocity_limit_m_s, L.accel_limit_m_s2, L.force_limit_n,
                     L.piston_area_m2, L.valve_saturation_v, L.valve_saturation_cycles,
                     L.tracking_rms_m_s2, L.tracking_alpha, L.stale_cycles, L.stuck_cycles,
                     L.stuck_min_cmd_v, L.disp_range_m, L.acc_range_m_s2, L.dp_range_pa],
                    dtype=np.float64)


@njit(cache=True)
def _check(st, lim, ring, have, t_s, seq, valid, d, a, p, u, a_ref, moving):
    """The conditions holding this cycle (a Cause bit set); updates ``st`` in place."""
    flags = 0
    fresh = have
    if have and ((st[S_HAVE_SEQ] != 0.0 and seq == st[S_LAST_SEQ]) or not t_s > st[S_LAST_T]):
        fresh = False
    if not fresh:
        st[S_STALE_N] += 1.0
        if st[S_STALE_N] >= lim[L_STALE_CYC]:
            flags |= _STALE
        # No new information on the other conditions: they keep their last value.
        flags |= int(st[S_FLAGS]) & ~_STALE
        st[S_FLAGS] = flags
        return flags
    st[S_STALE_N] = 0.0
    st[S_LAST_SEQ] = seq
    st[S_HAVE_SEQ] = 1.0
    st[S_LAST_T] = t_s
    if not (math.isfinite(d) and math.isfinite(a) and math.isfinite(p)):
        flags |= _NAN
    elif (valid & 7) != 7:
        # A channel without a valid value this cycle (a late or lost frame, a sensor that
        # flags itself) holds its last one, as a missing sample does, for up to the stale
        # limit; the other conditions keep their last value meanwhile.  One late frame on a
        # busy bus is no reason to jolt the specimen; a channel that stays invalid is.
        st[S_INVALID_N] += 1.0
        if st[S_INVALID_N] >= lim[L_STALE_CYC]:
            flags |= _INVALID
        flags |= int(st[S_FLAGS]) & ~_INVALID
        st[S_FLAGS] = flags
        return flags
    else:
        st[S_INVALID_N] = 0.0
        if abs(d) >= lim[L_DISP_RANGE] or abs(a) >= lim[L_ACC_RANGE] or abs(p) >= lim[L_DP_RANGE]:
            flags |= _RANGE
        # Velocity from the LVDT over a short window: noise / (m dt) stays small, lag m dt / 2.
        n = ring.shape[0]
        i = int(st[S_RING_I])
        ring[i] = d
        st[S_RING_I] = (i + 1) % n
        if st[S_RING_N] < n:
            st[S_RING_N] += 1.0
        m = int(st[S_RING_N]) - 1
        v = (d - ring[(i - m + n) % n]) / (m * lim[L_DT]) if m > 0 else 0.0
        speed = abs(v)
        stop = d + math.copysign(speed * lim[L_LATENCY]
                                 + speed * speed / (2.0 * lim[L_BRAKE]), v)
        st[S_VEL] = v
        st[S_STOP] = stop
        if abs(stop) > lim[L_STOP_WITHIN] or abs(d) > lim[L_STOP_WITHIN]:
            flags |= _STROKE
        if speed > lim[L_VLIM]:
            flags |= _VELOCITY
        if abs(a) > lim[L_ALIM]:
            flags |= _ACCELERATION
        if abs(p) * lim[L_AREA] > lim[L_FLIM]:
            flags |= _FORCE
        if moving:
            if abs(u) >= lim[L_SAT_V]:
                st[S_SAT_N] += 1.0
                if st[S_SAT_N] >= lim[L_SAT_CYC]:
                    flags |= _SATURATION
            else:
                st[S_SAT_N] = 0.0
            if lim[L_TRACK] > 0.0:
                e = a_ref - a
                st[S_MS_ERR] += lim[L_ALPHA] * (e * e - st[S_MS_ERR])
                st[S_TRACK] = math.sqrt(st[S_MS_ERR])
                if st[S_TRACK] > lim[L_TRACK]:
                    flags |= _TRACKING
            # A live sensor on a moving table never repeats exactly for long; a dead one
            # does.  Each channel has its own count, restarted whenever it changes.
            commanded = abs(u) >= lim[L_STUCK_MIN]
            for j in range(3):
                x = d if j == 0 else (a if j == 1 else p)
                if commanded and x == st[S_LAST0 + j]:
                    st[S_STUCK0 + j] += 1.0
                    if st[S_STUCK0 + j] >= lim[L_STUCK_CYC]:
                        flags |= _STUCK
                else:
                    st[S_STUCK0 + j] = 0.0
                st[S_LAST0 + j] = x
        else:
            st[S_SAT_N] = 0.0
            st[S_STUCK0] = st[S_STUCK1] = st[S_STUCK2] = 0.0
    st[S_FLAGS] = flags
    return flags


class Supervisor:
    """Limits and sensor plausibility, stepped once per cycle.

    Attributes readable from other threads (plain references, updated in place):
    ``flags`` (causes whose condition holds this cycle), ``latched`` (causes that tripped
    since the last reset), ``trips`` (list of :class:`Trip`), ``velocity_m_s``,
    ``predicted_stop_m``.
    """

    def __init__(self, limits: SafetyLimits):
        self.limits = limits
        self._lim = _limits_vector(limits)
        #: The compiled checks' state (S_* indices); the recording row reads it directly.
        self.kernel_state = np.zeros(N_STATE)
        self._disp_ring = np.zeros(limits.velocity_window_cycles + 1)
        self.trips: list[Trip] = []
        self.latched = 0
        self.reset()

    # -- off the real-time path ------------------------------------------------------------
    def reset(self, keep_latched: bool = True) -> None:
        """Forget the signal history (start of a run, re-opened plant); latches stay unless
        ``keep_latched`` is False."""
        st = self.kernel_state
        st[:] = 0.0
        st[S_LAST_T] = -math.inf
        st[S_LAST0:S_LAST2 + 1] = math.nan
        self.flags = 0
        self._cycle = 0
        if not keep_latched:
            self.latched = 0

    @property
    def last_t_s(self) -> float:
        """Time stamp of the last fresh sample [s] (-inf before the first)."""
        return float(self.kernel_state[S_LAST_T])

    @property
    def velocity_m_s(self) -> float:
        return float(self.kernel_state[S_VEL])

    @property
    def predicted_stop_m(self) -> float:
        return float(self.kernel_state[S_STOP])

    @property
    def tracking_rms_m_s2(self) -> float:
        return float(self.kernel_state[S_TRACK])

    def begin_moving(self) -> None:
        """Start of a run: restart the command-related checks (saturation, tracking, stuck)."""
        st = self.kernel_state
        st[S_MS_ERR] = st[S_TRACK] = st[S_SAT_N] = 0.0
        st[S_STUCK0] = st[S_STUCK1] = st[S_STUCK2] = 0.0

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
        self._cycle += 1
        if sample is None:
            t_s = self.kernel_state[S_LAST_T]
            flags = _check(self.kernel_state, self._lim, self._disp_ring, False, 0.0, 0.0, 7, 0.0,
                           0.0, 0.0, valve_cmd_v, a_ref_m_s2, moving)
        else:
            t_s = sample.t_s
            flags = _check(self.kernel_state, self._lim, self._disp_ring, True, t_s, sample.seq,
                           sample.valid, sample.disp_m, sample.acc_m_s2, sample.dp_pa,
                           valve_cmd_v, a_ref_m_s2, moving)
        return self._verdict(flags, t_s, valve_cmd_v, a_ref_m_s2, sample)

    def judged(self, flags: int, sample: Any, valve_cmd_v: float, a_ref_m_s2: float) -> Tier:
        """:meth:`step` for a cycle whose checks the compiled cycle already ran
        (:mod:`controller.service.cycle`): ``flags`` are what they returned."""
        self._cycle += 1
        return self._verdict(flags, sample.t_s, valve_cmd_v, a_ref_m_s2, sample)

    def _verdict(self, flags: int, t_s: float, u: float, a_ref: float, sample: Any) -> Tier:
        self.flags = flags
        if not flags & ~self.latched:
            return Tier.NONE
        return self._raise(flags, t_s, u, a_ref, sample)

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
               "tracking_rms_m_s2": self.tracking_rms_m_s2,
               "stale_cycles": float(self.kernel_state[S_STALE_N])}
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
    Cause.SENSOR_INVALID: "a channel without a valid value for the stale limit (the driver "
                          "flagged it invalid: lost or late frame, sensor error)",
    Cause.SENSOR_RANGE: "a reading is at its sensor's end of range",
}


# -- the actions ---------------------------------------------------------------------------

INTERLOCK_ACTIONS = ("hold", "disable")


class SafetyActions:
    """What a tier does to the rig, through the :class:`drivers.base.Driver` contract.

    ``report(event_dict)`` receives one event per action that failed (it must not block:
    the loop passes its event emitter).  Every method may run in the loop thread; only
    :meth:`make_safe` is also called from another thread, when the loop cannot act.
    """

    def __init__(self, interlock_action: str, report: Callable[[dict], None]):
        if interlock_action not in INTERLOCK_ACTIONS:
            raise ValueError(f"interlock_action must be one of {INTERLOCK_ACTIONS}, "
                             f"got {interlock_action!r}")
        self.interlock_action = interlock_action
        self.report = report

    def make_safe(self, driver: Any) -> None:
        """INTERLOCK: valve to HOLD (or DISABLED); if that fails, DISABLED; then the
        hydraulics off.  Never raises: every step is tried, failures are reported."""
        try:
            if self.interlock_action == "disable":
                driver.disable()
            else:
                driver.hold()
        except Exception as exc:
            self.report({"event": "valve_hold_failed", "message": str(exc)})
            try:
                driver.disable()
            except Exception as exc2:
                self.report({"event": "valve_disable_failed", "message": str(exc2)})
        try:
            driver.set_hydraulics(False)
        except Exception as exc:
            self.report({"event": "hydraulics_off_failed", "message": str(exc)})

    def hold(self, driver: Any) -> None:
        """End of a program stop (the ramp has settled): valve to HOLD, hydraulics stay on."""
        try:
            driver.hold()
        except Exception as exc:
            self.report({"event": "valve_hold_failed", "message": str(exc)})

    def restore(self, driver: Any) -> None:
        """Operator reset after the causes are gone: hydraulics on, valve DISABLED (the
        operator arms again).  Raises if the supply cannot be switched on."""
        driver.set_hydraulics(True)
        driver.disable()


class StopRamp:
    """PROGRAM_STOP: the reference scale ramps from where it is to zero over ``ramp_s``, the
    controller keeps controlling at zero reference for ``settle_s``, then the valve holds.

    With a ``recentre`` object (:class:`controller.recentre.Recentre`) and ``begin(...,
    recentre=True)`` (end of motion, operator stop), the table is first brought back to
    centre: after the ramp and the settle, :attr:`recentring` is True for the Recentre's
    ``n_samples`` cycles, during which the loop commands the Recentre instead of the
    controller.  At the end of a motion the reference is already zero and the prepared
    motion ends at rest, so the return starts at once, as after an offline run
    (:func:`controller.runner.run_case`).

    :meth:`step` runs once per STOPPING cycle, with that cycle's displacement, and returns
    True on the cycle the valve must go to HOLD (the loop then calls
    :meth:`SafetyActions.hold`).
    """

    __slots__ = ("ramp_step", "settle_cycles", "ref_scale", "recentre", "recentring",
                 "_settle_left", "_recentre_next")

    def __init__(self, ramp_s: float, settle_s: float, rate_hz: float, recentre: Any = None):
        self.ramp_step = 1.0 / (ramp_s * rate_hz)
        self.settle_cycles = int(round(settle_s * rate_hz))
        self.ref_scale = 1.0
        self.recentre = recentre
        self.recentring = False
        self._settle_left = 0
        self._recentre_next = False

    def begin(self, from_scale: float, recentre: bool = False, disp_m: float = 0.0) -> None:
        """Start a stop from ``from_scale``; ``disp_m`` is where the table is now."""
        self.ref_scale = from_scale
        self.recentring = False
        self._recentre_next = recentre and self.recentre is not None
        self._settle_left = self.settle_cycles
        if self._recentre_next and from_scale <= 0.0:
            # Nothing to ramp (end of motion): the return starts on the next cycle.
            self._start_recentre(disp_m)

    def _start_recentre(self, disp_m: float) -> None:
        self._recentre_next = False
        self.recentre.start(disp_m)
        self.recentring = True

    def reset(self) -> None:
        """A new run: full reference, no stop in progress."""
        self.ref_scale = 1.0
        self.recentring = False
        self._recentre_next = False

    def step(self, disp_m: float = 0.0) -> bool:
        if self.ref_scale > 0.0:
            r = self.ref_scale - self.ramp_step
            self.ref_scale = r if r > 1e-12 else 0.0
            return False
        if self._settle_left > 0 and not self.recentring:
            self._settle_left -= 1
            return False
        if self._recentre_next:
            self._start_recentre(disp_m)
            return False
        if self.recentring and not self.recentre.done:
            return False
        self.recentring = False
        return True


__all__ = ["Tier", "Cause", "TIER_OF", "EVENT_CAUSES", "SafetyLimits", "Trip", "Supervisor",
           "cause_names", "SafetyActions", "StopRamp", "INTERLOCK_ACTIONS"]
