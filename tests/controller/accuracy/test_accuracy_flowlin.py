"""The valve-flow linearisation against the plant's own orifice law.

The reference is the compiled right-hand side of the plant (plant_sim.model.derivative, Eqs.
1-6): with the spool held at the linearised command and the table at rest, the load-pressure
rate it returns gives the orifice flow, which must be k_q times the controller's command at
every load pressure.  In closed loop the reference is the same plant with the orifice law
replaced by a linear one (the ablation's ``linear_orifice``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.accuracy.flowlin import FlowLinearised, flow_root, linearise_command
from controller.api import build_controller
from controller.base import ControllerError
from controller.runner import run_case
from drivers.sim import InProcessDriver
from plant_sim.model import N_STATE, P_L, X_Q, derivative, pack_params
from plant_sim.params import load_plant_params

PLANT = load_plant_params()
PS = PLANT.hydraulics.supply_pressure_pa
MIN_ROOT = 0.5


def orifice_flow(x_q_v: float, p_l_pa: float) -> float:
    """Q = k_q x_q sqrt(...) recovered from the plant's dp_L/dt at rest (Eq. 4 solved for Q)."""
    packed = pack_params(PLANT, 0.0)
    h = PLANT.hydraulics
    x = np.zeros(N_STATE)
    x[X_Q], x[P_L] = x_q_v, p_l_pa
    dp_dt = derivative(x, x_q_v, packed)[P_L]
    q_l = dp_dt * h.chamber_volume_m3 / (4.0 * h.bulk_modulus_pa) + h.leakage_m3_s_pa * p_l_pa
    return q_l + h.null_flow_pressure_m3_s_pa * p_l_pa   # the linear null-spool term is not the orifice's


@pytest.mark.parametrize("p_ratio", [-0.7, -0.4, -0.1, 0.0, 0.2, 0.5, 0.7])
def test_linearised_command_makes_the_orifice_flow_linear_in_the_command(p_ratio):
    k_q = PLANT.valve.flow_gain_m3_s_v
    p_l = p_ratio * PS
    for u in (-3.0, -1.0, -0.2, 0.2, 1.0, 3.0):
        raw = orifice_flow(u, p_l)
        lin = orifice_flow(linearise_command(u, p_l, PS, MIN_ROOT, 10.0), p_l)
        assert lin == pytest.approx(k_q * u, rel=1e-9)
        # Without it the flow is off by the root: the check above can fail.
        if abs(p_ratio) >= 0.2:
            assert abs(raw / (k_q * u) - 1.0) > 0.09


def test_boost_is_clamped_and_the_command_saturates():
    # p_L = 0.9 p_s against the flow: the root would be 0.32, the clamp holds it at 0.5.
    assert flow_root(1.0, 0.9 * PS, PS, MIN_ROOT) == pytest.approx(MIN_ROOT)
    assert linearise_command(1.0, 0.9 * PS, PS, MIN_ROOT, 10.0) == pytest.approx(2.0)
    # A reading beyond the supply aiding the flow: the root stays at most sqrt(2).
    assert flow_root(-1.0, 1.5 * PS, PS, MIN_ROOT) == pytest.approx(math.sqrt(2.0))
    assert linearise_command(9.0, 0.7 * PS, PS, MIN_ROOT, 10.0) == 10.0


def test_forecast_moves_the_pressure_by_the_forecast_change_over_the_lead():
    ctrl = FlowLinearised(build_controller("tvc-paper"), PS, MIN_ROOT, 0.0057,
                          dp_forecast_pa=np.arange(100.0) * 1e3)      # +1 kPa per sample
    ctrl.load(np.zeros(100))
    # 5.7 samples ahead on a ramp: +5.7 kPa on the measured value, interpolated.
    assert ctrl.dp_at_valve(10, 2.0e6) == pytest.approx(2.0e6 + 5.7e3)
    assert ctrl.dp_at_valve(99, 2.0e6) == pytest.approx(2.0e6)   # held past the end
    with pytest.raises(ControllerError, match="forecast holds 100 samples, the motion 50"):
        ctrl.load(np.zeros(50))


def _run(kind, linear_orifice, flow_lin, forecast=None):
    plant = PLANT.with_changes(simulation={"linear_orifice": int(linear_orifice)})
    t = np.arange(0, 4.0, 1e-3)
    # 2 Hz at 6 m/s^2 on the table with 10 t mounted: the load pressure swings to ~0.4 p_s.
    desired = 6.0 * np.sin(2 * np.pi * 2.0 * t) * np.minimum(1.0, t / 0.5)
    ctrl = build_controller(kind)
    if flow_lin:
        ctrl = FlowLinearised(ctrl, PS, MIN_ROOT, 0.0057, forecast)
    ctrl.load(desired)
    drv = InProcessDriver(1000.0, 10000.0, seed=5, params=plant)
    return run_case(ctrl, drv, record_signals=False, recentre=False)


def test_flow_linearised_loop_behaves_as_the_loop_on_a_linear_orifice():
    """With the compensation, the nonlinear plant's table acceleration follows the linear
    orifice plant's (its theory); with a forecast of the load pressure (here the linear
    plant's own), the remaining difference from the valve's lag shrinks further."""
    ref = _run("mrac+tvc", True, False)
    assert np.max(np.abs(ref.dp_pa)) > 0.3 * PS
    raw = _run("mrac+tvc", False, False)
    lin = _run("mrac+tvc", False, True)
    fc = _run("mrac+tvc", False, True, forecast=ref.dp_pa)

    def diff(res):
        return float(np.sqrt(np.mean((res.truth_acc_m_s2 - ref.truth_acc_m_s2) ** 2)))

    assert diff(lin) < 0.5 * diff(raw)
    assert diff(fc) < 0.5 * diff(lin)


def test_damage_bound_without_a_switch_is_the_campaigns_fixed_inverse_damage_case():
    """The oracle study shares the campaign's damage set-up: switched never, it is that run."""
    from controller.accuracy.damage_bound import oracle_nrms_pct
    from controller.campaign import Case, record_scales, run_one

    scale = record_scales(["nacc1"], 1000.0, None, 10000.0)["nacc1"]
    row = run_one(Case("nacc1", 7500.0, "mrac+tvc", scale, method="comp", damage=True))
    assert oracle_nrms_pct("nacc1", lag_s=1e3) == pytest.approx(row["nrms_time_pct"], rel=1e-12)
