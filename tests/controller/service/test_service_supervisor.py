"""The safety supervisor as a pure object: synthetic sample streams in, actions out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.service.config import parse_config
from controller.service.supervisor import Cause, SafetyLimits, Supervisor, Tier
from drivers.base import Sample, Valid
from drivers.rig import load_rig

RATE_HZ = 1000
DT = 1.0 / RATE_HZ
PLANT = load_rig()  # the rig description the limits derive from


def limits(**safety) -> SafetyLimits:
    cfg = parse_config({"safety": safety})
    return SafetyLimits.derive(cfg.safety, PLANT, 0.0, RATE_HZ)


class Stream:
    """Feeds a supervisor one sample per cycle with a fixed noise seed."""

    def __init__(self, sup: Supervisor, seed: int = 1):
        self.sup = sup
        self.k = 0
        self.rng = np.random.default_rng(seed)

    def sample(self, d=0.0, a=0.0, p=0.0, valid=Valid.ALL, seq=None, t=None, noise=True):
        if noise:
            d += 1e-5 * self.rng.standard_normal()
            a += 1e-2 * self.rng.standard_normal()
            p += 1e4 * self.rng.standard_normal()
        s = Sample(self.k * DT if t is None else t, d, a, p, valid, self.k if seq is None else seq)
        return s

    def step(self, s=None, u=0.0, a_ref=0.0, moving=True, **kw):
        s = self.sample(**kw) if s is None else s
        tier = self.sup.step(s, u, a_ref, moving)
        self.k += 1
        return tier


def test_defaults_come_from_the_plant():
    L = limits()
    assert L.stroke_m == PLANT.table.stroke_m
    assert L.stop_within_m == pytest.approx(PLANT.table.stroke_m - 0.02)
    assert L.velocity_limit_m_s == PLANT.table.velocity_limit_m_s
    assert L.force_limit_n == pytest.approx(0.9 * PLANT.hydraulics.supply_pressure_pa
                                            * PLANT.hydraulics.piston_area_m2)
    assert L.brake_decel_m_s2 == pytest.approx(PLANT.table.force_limit_n / PLANT.table.mass_kg)
    assert L.stale_cycles == 5  # 5 ms at 1 kHz


def test_normal_operation_raises_nothing():
    sup = Supervisor(limits())
    st = Stream(sup)
    for k in range(3000):
        a = 3.0 * math.sin(2 * math.pi * 2 * k * DT)
        d = -a / (2 * math.pi * 2) ** 2
        assert st.step(d=d, a=a, p=2e6 * math.sin(k * DT), u=2.0, a_ref=a) is Tier.NONE
    assert sup.flags == 0 and sup.latched == 0 and not sup.trips


def test_nan_is_an_immediate_interlock_with_cause_and_values():
    sup = Supervisor(limits())
    st = Stream(sup)
    for _ in range(10):
        st.step()
    assert st.step(a=math.nan) is Tier.INTERLOCK
    trip = sup.trips[-1]
    assert trip.cause == "sensor_nan" and trip.tier == "interlock"
    assert trip.t_s == pytest.approx(10 * DT) and math.isnan(trip.values["acc_m_s2"])
    # latched once: the next NaN does not raise again
    assert st.step(a=math.nan) is Tier.NONE
    assert sup.latched & Cause.SENSOR_NAN


def test_invalid_flag_and_out_of_range_are_interlocks():
    sup = Supervisor(limits())
    st = Stream(sup)
    st.step()
    # an invalid channel holds for the stale limit (5 cycles here), then trips
    n_stale = limits().stale_cycles
    for _ in range(n_stale - 1):
        assert st.step(valid=Valid.DISP | Valid.DP) is Tier.NONE
    assert st.step(valid=Valid.DISP | Valid.DP) is Tier.INTERLOCK
    assert sup.trips[-1].cause == "sensor_invalid"
    # one cycle short of it, then a valid sample: no trip, the count starts again
    sup3 = Supervisor(limits())
    st3 = Stream(sup3)
    st3.step()
    for _ in range(2):
        for _ in range(n_stale - 1):
            assert st3.step(valid=Valid.DP) is Tier.NONE
        assert st3.step() is Tier.NONE
    assert not sup3.trips
    sup2 = Supervisor(limits())
    st2 = Stream(sup2)
    st2.step()
    assert st2.step(p=PLANT.sensors.dp_range_pa, noise=False) is Tier.INTERLOCK
    assert "sensor_range" in [t.cause for t in sup2.trips]


@pytest.mark.parametrize("how", ["same_seq", "same_time", "no_sample"])
def test_stale_trips_exactly_at_the_timeout(how):
    L = limits(stale_timeout_s=0.004)
    assert L.stale_cycles == 4
    sup = Supervisor(L)
    st = Stream(sup)
    for _ in range(20):
        assert st.step() is Tier.NONE
    last = st.sample()
    sup.step(last, 0.0, 0.0, True)
    tiers = []
    for _ in range(L.stale_cycles):
        if how == "no_sample":
            tiers.append(sup.step(None, 0.0, 0.0, True))
        elif how == "same_seq":
            tiers.append(sup.step(Sample(last.t_s + 0.5, 0.0, 0.0, 0.0, Valid.ALL, last.seq), 0, 0, True))
        else:
            tiers.append(sup.step(Sample(last.t_s, 0.0, 0.0, 0.0, Valid.ALL, last.seq + 7), 0, 0, True))
    assert tiers[:-1] == [Tier.NONE] * (L.stale_cycles - 1)
    assert tiers[-1] is Tier.INTERLOCK and sup.trips[-1].cause == "stale"


def test_stuck_channel_only_while_commanded():
    L = limits(stuck_time_s=0.05)
    sup = Supervisor(L)
    st = Stream(sup)
    # frozen readings with a small command: not stuck (the table may rest)
    for _ in range(3 * L.stuck_cycles):
        assert st.step(d=0.01, a=0.0, p=1e5, noise=False, u=0.1) is Tier.NONE
    tiers = [st.step(d=0.01, a=0.0, p=1e5, noise=False, u=3.0) for _ in range(L.stuck_cycles)]
    assert tiers[-1] is Tier.INTERLOCK and Tier.INTERLOCK not in tiers[:-1]
    assert sup.trips[-1].cause == "stuck"


def test_valve_saturation_too_long_is_a_program_stop():
    L = limits(valve_saturation_s=0.1)
    sup = Supervisor(L)
    st = Stream(sup)
    tiers = [st.step(u=10.0) for _ in range(L.valve_saturation_cycles)]
    assert tiers[-1] is Tier.PROGRAM_STOP and set(tiers[:-1]) == {Tier.NONE}
    assert sup.trips[-1].cause == "valve_saturation"


def test_tracking_error_is_a_program_stop_and_off_when_zero():
    sup = Supervisor(limits(tracking_error_m_s2=1.0, tracking_window_s=0.1))
    st = Stream(sup)
    tiers = [st.step(a=0.0, a_ref=3.0, u=1.0) for _ in range(300)]
    assert Tier.PROGRAM_STOP in tiers and sup.trips[-1].cause == "tracking"
    sup0 = Supervisor(limits(tracking_error_m_s2=0.0))
    st0 = Stream(sup0)
    assert {st0.step(a=0.0, a_ref=3.0, u=1.0) for _ in range(300)} == {Tier.NONE}


def test_acceleration_and_force_limits_are_program_stops():
    sup = Supervisor(limits(accel_limit_m_s2=10.0, force_limit_n=50e3))
    st = Stream(sup)
    st.step()
    assert st.step(a=12.0) is Tier.PROGRAM_STOP
    assert st.step(p=50e3 / PLANT.hydraulics.piston_area_m2 * 1.1) is Tier.PROGRAM_STOP
    assert [t.cause for t in sup.trips] == ["acceleration", "force"]


def ramp_to(sup: Supervisor, v_m_s: float, d_end_m: float) -> list[Tier]:
    """Table moving at constant velocity until it reaches d_end."""
    st = Stream(sup)
    tiers = []
    d = d_end_m - 0.2
    while d < d_end_m:
        tiers.append(st.step(d=d, u=0.3, noise=False))  # u below the stuck threshold
        d += v_m_s * DT
    return tiers


def test_stroke_prediction_trips_early_in_proportion_to_speed():
    L = limits()
    fast = Supervisor(L)
    tiers = ramp_to(fast, 1.2, 0.2)
    k = tiers.index(Tier.INTERLOCK)
    d_trip = fast.trips[0].values["disp_m"]
    assert fast.trips[0].cause == "stroke"
    v = 1.2
    expected = L.stop_within_m - v * L.brake_latency_s - v * v / (2 * L.brake_decel_m_s2)
    assert d_trip == pytest.approx(expected, abs=3 * v * DT)
    assert d_trip < L.stop_within_m - 0.03
    slow = Supervisor(L)
    tiers = ramp_to(slow, 0.05, 0.24)
    assert slow.trips[0].cause == "stroke"
    assert slow.trips[0].values["disp_m"] > L.stop_within_m - 0.002
    assert k > 0


def test_velocity_limit_is_an_interlock():
    sup = Supervisor(limits(stroke_m=10.0))
    tiers = ramp_to(sup, 1.6, 0.1)
    assert Tier.INTERLOCK in tiers and sup.trips[0].cause == "velocity"


def test_reset_needs_the_condition_gone_but_not_the_event():
    sup = Supervisor(limits())
    st = Stream(sup)
    st.step()
    st.step(a=math.nan)
    assert sup.blocking_causes() & Cause.SENSOR_NAN
    st.step()
    assert sup.blocking_causes() == 0
    sup.external(Cause.OPERATOR_ABORT, 1.0, "abort")
    assert sup.blocking_causes() == 0 and sup.latched & Cause.OPERATOR_ABORT
    sup.acknowledge()
    assert sup.latched == 0
    assert st.step(a=math.nan) is Tier.INTERLOCK  # trips again after the reset


def test_step_allocates_no_trip_in_normal_operation():
    sup = Supervisor(limits())
    st = Stream(sup)
    for _ in range(500):
        st.step(u=1.0, a_ref=0.0)
    assert sup.trips == []


# -- counters that must restart: short, separate losses never add up to a trip ---------------

@pytest.mark.parametrize("how", ["same_seq", "same_time", "no_sample"])
def test_stale_counter_restarts_after_every_fresh_sample(how):
    L = limits(stale_timeout_s=0.004)
    sup = Supervisor(L)
    st = Stream(sup)
    st.step()
    # 50 losses of stale_cycles - 1 samples each, every one followed by a fresh sample: 150
    # stale cycles in all, none of them long enough to be a stale sensor.
    for _ in range(50):
        last = st.sample()
        assert sup.step(last, 0.0, 0.0, True) is Tier.NONE
        st.k += 1
        for _ in range(L.stale_cycles - 1):
            if how == "no_sample":
                s = None
            elif how == "same_seq":
                s = Sample(last.t_s + 0.5, 0.0, 0.0, 0.0, Valid.ALL, last.seq)
            else:
                s = Sample(last.t_s, 0.0, 0.0, 0.0, Valid.ALL, last.seq + 7)
            assert sup.step(s, 0.0, 0.0, True) is Tier.NONE
    assert sup.latched == 0 and not sup.trips
    # ... while one loss a cycle longer still trips
    st.step()
    tiers = [sup.step(None, 0.0, 0.0, True) for _ in range(L.stale_cycles)]
    assert tiers[-1] is Tier.INTERLOCK and sup.trips[-1].cause == "stale"


def test_saturation_counter_restarts_when_the_command_leaves_the_limit():
    L = limits(valve_saturation_s=0.01)
    sup = Supervisor(L)
    st = Stream(sup)
    for _ in range(30):
        for _ in range(L.valve_saturation_cycles - 1):
            assert st.step(u=10.0) is Tier.NONE
        assert st.step(u=1.0) is Tier.NONE
    assert not sup.trips


CHANNELS = ("disp_m", "acc_m_s2", "dp_pa")


class Frozen:
    """A moving table (all three channels changing every sample) on which the channels named
    in ``frozen`` repeat their last value exactly, as a dead converter does."""

    SCALE = {"disp_m": 1e-4, "acc_m_s2": 0.5, "dp_pa": 2e5}

    def __init__(self, sup: Supervisor):
        self.sup, self.k = sup, 0
        self.held = {c: 0.0 for c in CHANNELS}

    def step(self, frozen=(), u=3.0) -> Tier:
        vals = {}
        for c in CHANNELS:
            if c not in frozen:
                self.held[c] = self.SCALE[c] * math.sin(0.37 * self.k + CHANNELS.index(c))
            vals[c] = self.held[c]
        s = Sample(self.k * DT, vals["disp_m"], vals["acc_m_s2"], vals["dp_pa"], Valid.ALL, self.k)
        self.k += 1
        return self.sup.step(s, u, 0.0, True)


@pytest.mark.parametrize("channel", CHANNELS)
def test_each_frozen_channel_trips_the_stuck_check_on_its_own(channel):
    L = limits(stuck_time_s=0.02)
    sup = Supervisor(L)
    fr = Frozen(sup)
    for _ in range(10):
        assert fr.step() is Tier.NONE
    # every frozen sample repeats the one before: the stuck_cycles-th repeat trips
    tiers = [fr.step(frozen=(channel,)) for _ in range(L.stuck_cycles)]
    assert tiers[-1] is Tier.INTERLOCK and set(tiers[:-1]) == {Tier.NONE}
    assert sup.trips[-1].cause == "stuck"


@pytest.mark.parametrize("channel", CHANNELS)
def test_stuck_counter_restarts_per_channel_when_it_moves_again(channel):
    L = limits(stuck_time_s=0.02)
    sup = Supervisor(L)
    fr = Frozen(sup)
    fr.step()
    for _ in range(20):
        for _ in range(L.stuck_cycles - 1):  # one repeat short of a trip
            assert fr.step(frozen=(channel,)) is Tier.NONE
        assert fr.step() is Tier.NONE
    assert not sup.trips


def test_stuck_counters_are_separate_per_channel():
    # Three channels each frozen for one short of the limit, one after the other: no channel
    # was stuck long enough, so a counter shared between channels would be a false interlock.
    L = limits(stuck_time_s=0.02)
    sup = Supervisor(L)
    fr = Frozen(sup)
    fr.step()
    for channel in CHANNELS * 5:
        for _ in range(L.stuck_cycles - 1):
            assert fr.step(frozen=(channel,)) is Tier.NONE
    assert not sup.trips
