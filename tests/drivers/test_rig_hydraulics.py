"""Hydraulics off as a real output: the plant's supply unloads, and the actuator loses its force.

The references are hand computations of the orifice law in its un-normalised form,
Q = k_q x sqrt((p_s - sign(x) p_L) / p_r) with p_r the rated supply (Eq. 3 with Table 1's
k_q measured at p_r), and the bound it implies: from a supply at p_s the load pressure of an
actuator driven by an open valve cannot pass p_s, so the force cannot pass A_p p_s.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from drivers import DriverIOError
from drivers.base import Driver, Sample
from drivers.sim import InProcessDriver
from plant_sim.model import N_STATE, P_L, V_T, X_Q, TablePlant, derivative, pack_params
from plant_sim.params import load_plant_params

PLANT = load_plant_params()
H, V = PLANT.hydraulics, PLANT.valve
P_OFF = TablePlant.UNLOADED_SUPPLY_PA
CP = 4.0 * H.bulk_modulus_pa / H.chamber_volume_m3


def hand_dpl(x_v: float, p_l: float, v_t: float, supply_pa: float) -> float:
    """dp_L/dt of Eq. 4 with the orifice law written from the physics, not from the code's
    normalised form: the metering edge sees p_s - sign(x) p_L; flow reverses past zero."""
    drop = supply_pa - math.copysign(1.0, x_v) * p_l
    q_orifice = V.flow_gain_m3_s_v * x_v * math.copysign(math.sqrt(abs(drop) / H.supply_pressure_pa), drop)
    q_l = q_orifice - H.null_flow_pressure_m3_s_pa * p_l
    return CP * (q_l - H.piston_area_m2 * v_t - H.leakage_m3_s_pa * p_l)


@pytest.mark.parametrize("x_v,p_l,v_t", [
    (5.0, 0.2e6, 0.0),      # open valve, load pressure below the unloaded supply
    (5.0, 2.0e6, 0.1),      # load pressure above it: flow runs back into the supply line
    (-3.0, -4.0e6, -0.2),   # the other metering edge
    (-3.0, 1.0e6, 0.0),     # |p_L| > p_s (unloaded) on the retracting edge
])
def test_derivative_off_equals_the_hand_computed_orifice_law(x_v, p_l, v_t):
    plant = TablePlant(PLANT)
    plant.set_hydraulics(False)
    x = np.zeros(N_STATE)
    x[X_Q], x[P_L], x[V_T] = x_v, p_l, v_t
    dx = derivative(x, x_v, plant.packed_params)
    assert dx[P_L] == pytest.approx(hand_dpl(x_v, p_l, v_t, P_OFF), rel=1e-12)
    # and at the rated supply the same hand law is the plant's on-state derivative
    dx_on = derivative(x, x_v, pack_params(PLANT, 0.0))
    assert dx_on[P_L] == pytest.approx(hand_dpl(x_v, p_l, v_t, H.supply_pressure_pa), rel=1e-12)


def _peak_force_n(on: bool, cmd_v: float = 5.0, seconds: float = 0.5) -> tuple[float, float]:
    plant = TablePlant(PLANT, 0.0, control_rate_hz=1000.0)
    plant.set_hydraulics(on)
    force, acc = [], []
    for _ in range(int(seconds * 1000)):
        plant.advance(cmd_v)
        force.append(plant.actuator_force_n)
        acc.append(plant.table_accel_m_s2)
    return max(force), max(acc)


def test_an_open_valve_gets_no_more_than_a_p_times_the_unloaded_supply():
    bound_n = H.piston_area_m2 * P_OFF                       # 5.5 kN
    off_n, off_acc = _peak_force_n(False)
    on_n, _ = _peak_force_n(True)
    assert off_n <= bound_n * (1 + 1e-9)
    assert off_n >= 0.8 * bound_n                            # the residual supply is reached
    # table acceleration from that force (the centring spring only subtracts)
    assert off_acc <= bound_n / PLANT.table.mass_kg * (1 + 1e-9)
    assert on_n > 10.0 * bound_n                             # with the supply on, far more


def test_supply_on_again_restores_the_rated_plant_exactly():
    plant = TablePlant(PLANT, 2500.0)
    plant.set_hydraulics(False)
    assert plant.supply_pressure_pa == P_OFF
    plant.set_hydraulics(True)
    np.testing.assert_array_equal(plant.packed_params, pack_params(PLANT, 2500.0))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="supply pressure"):
            plant.set_supply_pressure(bad)


def test_in_process_driver_switches_the_plant_supply():
    with InProcessDriver(rate_hz=1000.0, seed=3) as drv:
        drv.enable()
        drv.set_hydraulics(False)
        assert drv.health()["hydraulics"] == "off" and drv.plant.supply_pressure_pa == P_OFF
        dp = []
        for _ in range(400):
            s = drv.read()
            dp.append(s.dp_pa)
            drv.write(5.0)
        # what the Delta-P transducer reads stays within the unloaded supply (plus its noise)
        assert max(dp) <= P_OFF + 5 * PLANT.sensors.dp_noise_pa
        drv.set_hydraulics(True)
        assert drv.health()["hydraulics"] == "on"
        assert drv.plant.supply_pressure_pa == H.supply_pressure_pa
        dp_on = []
        for _ in range(400):
            dp_on.append(drv.read().dp_pa)
            drv.write(5.0)
        assert max(dp_on) > 3 * P_OFF       # the supply drives the table again


def test_base_driver_without_an_output_refuses_to_pretend():
    class NoOutput(InProcessDriver):
        _set_hydraulics = Driver._set_hydraulics

    with NoOutput() as drv:
        with pytest.raises(DriverIOError, match="no hydraulics-off output"):
            drv.set_hydraulics(False)
        assert drv.health()["hydraulics"] == "on"


class NanAfter(InProcessDriver):
    """The in-process plant whose LVDT reads NaN from sample ``from_seq`` on."""

    def __init__(self, *a, from_seq: int = 300, **kw):
        super().__init__(*a, **kw)
        self.from_seq = from_seq

    def _read(self, timeout_s):
        s = super()._read(timeout_s)
        if s.seq < self.from_seq:
            return s
        return Sample(s.t_s, math.nan, s.acc_m_s2, s.dp_pa, s.valid, s.seq)


def test_an_interlock_unloads_the_supply_and_status_shows_it(tmp_path):
    from controller.service.config import parse_config
    from controller.service.core import ServiceCore
    from controller.service.ctl import format_status
    from controller.service.lifecycle import State
    from controller.service.protocol import Reply

    drivers = []

    def factory(cfg, plant, mass_kg):
        drivers.append(NanAfter(cfg.loop.rate_hz, mass_kg, seed=1, params=plant))
        return drivers[-1]

    cfg = parse_config({"loop": {"clock": "lockstep"}, "recording": {"dir": str(tmp_path)}})
    core = ServiceCore(cfg, driver_factory=factory, isolation="thread").start()
    try:
        assert core.status()["hydraulics"]["output"] == "on"
        t = np.arange(2000) / 1000.0
        core.handle("load", {"desired_acc_m_s2": (np.sin(2 * np.pi * t) * np.sin(np.pi * t / 2) ** 2).tolist()})
        core.handle("arm")
        n0 = core.runs_completed
        core.handle("start")
        result = core.wait_run_finished(n0, timeout_s=60)
        assert result["end_reason"] == "interlock:sensor_nan"
        st = core.status()
        assert st["hydraulics"]["output"] == "off" and st["safety"]["hydraulics_off"]
        shown = format_status(Reply("1", True, core.state.value, 0, st))
        assert re.search(r"^hydraulics\s+off$", shown, re.M), shown
        assert drivers[-1].plant.supply_pressure_pa == P_OFF
        drivers[-1].from_seq = 10 ** 9       # the sensor is repaired
        core.handle("reset")
        assert core.state is State.IDLE and core.status()["hydraulics"]["output"] == "on"
        assert drivers[-1].plant.supply_pressure_pa == H.supply_pressure_pa
    finally:
        core.close()


def test_plant_sim_exposes_the_supply_to_its_can_side():
    """The HIL simulator's hook for the CAN object that models the hydraulics output (a
    digital-output node or the valve's NMT stop): it unloads the plant, and its stats say so."""
    from plant_sim.hil import HilSimulator

    sim = HilSimulator(None, TablePlant(PLANT))
    assert sim.stats()["supply_pressure_pa"] == H.supply_pressure_pa
    sim.set_hydraulics(False)
    assert sim.plant.supply_pressure_pa == P_OFF and sim.stats()["supply_pressure_pa"] == P_OFF
    sim.set_hydraulics(True)
    np.testing.assert_array_equal(sim.plant.packed_params, pack_params(PLANT, 0.0))
