"""The specimen-tracking feedforward behind the CANopen master, against the plant-simulator
process over the loopback CAN transport (lockstep, fixed seeds).

The same controller object that runs offline runs here: the identification is offline
(in-process), the test over CAN.  References: the in-process run of the same object, plant
and seed (bit for bit), and, for a stiffness drop that the simulator process schedules by
itself (``[[faults]] kind = "stiffness"``), the plant's own damaged specimen.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest

from controller.accuracy import methods as M
from controller.accuracy.flowlin import pressure_forecast
from controller.accuracy.inverse import compensate
from controller.accuracy.params import load_accuracy_params
from controller.campaign import Case, _prepared
from controller.runner import run_case
from drivers.can_transport import RemoteBusServerProcess
from drivers.canopen.master import CanOpenDriver
from drivers.sim import InProcessDriver
from plant_sim.hil import HilProcess
from plant_sim.params import load_plant_params

PARAMS = load_accuracy_params()
MASS_KG = 7500.0
SEED = 31
W0 = 2.0 * math.pi * load_plant_params().specimen.natural_freq_hz


@pytest.fixture(scope="module")
def server():
    with RemoteBusServerProcess(channel="test-tracking-hil") as srv:
        yield srv


def master(url: str) -> CanOpenDriver:
    # A roomy heartbeat timeout: these tests are about the controller, and heartbeats run on
    # the wall clock even in lockstep, which a loaded machine can delay.
    return CanOpenDriver(interface="remote", channel=url, lockstep=True, heartbeat_period_ms=25,
                         heartbeat_timeout_ms=2000)


def desired() -> np.ndarray:
    return np.asarray(_prepared("default", 1.0, 1000.0, None).acc_m_s2)


def tracking():
    """(the loaded controller to run, the tracking feedforward inside it)."""
    frf, dp_frf, theta0 = M.identify_setup("mrac+tvc", MASS_KG, "committed", "paper", 1000.0, PARAMS, True)
    case = Case("default", MASS_KG, "mrac+tvc", 1.0, method="comp", adaptive=True)
    ff = M.adaptive_controller(M.build_case_controller(case), case, frf, theta0, PARAMS)
    d = desired()
    outer = M.flow_linearised(ff, PARAMS, pressure_forecast(compensate(d, frf, PARAMS.inverse), dp_frf,
                                                             PARAMS.inverse))
    outer.load(d)
    return outer, ff


def test_tracking_over_can_is_the_in_process_run_bit_for_bit(server):
    outer, ff = tracking()
    ref = run_case(outer, InProcessDriver(1000.0, MASS_KG, seed=SEED), record_signals=False)
    ref_drive, ref_log = ff.drive_m_s2.copy(), list(ff.theta_log)
    outer, ff = tracking()
    with HilProcess(server.url, seed=SEED, args=("--specimen-mass-kg", MASS_KG)):
        driver = master(server.url)
        try:
            got = run_case(outer, driver, record_signals=False)
        finally:
            driver.close()
    assert np.array_equal(got.acc_m_s2, ref.acc_m_s2)
    assert np.array_equal(got.valve_cmd_v, ref.valve_cmd_v)
    assert np.array_equal(ff.drive_m_s2, ref_drive) and ff.theta_log == ref_log
    assert ff.estimator.resets == 0


def test_a_stiffness_drop_scheduled_in_the_simulator_is_followed_over_can(server, tmp_path):
    d = desired()
    half = d.size // 2
    cfg = tmp_path / "sim.toml"
    cfg.write_text(textwrap.dedent(f"""
        [plant]
        specimen_mass_kg = {MASS_KG}
        [[faults]]
        kind = "stiffness"
        at_sync = {half}
        value = {M.DAMAGE_STIFFNESS_SCALE}
    """))
    outer, ff = tracking()
    with HilProcess(server.url, seed=SEED, config=cfg):
        driver = master(server.url)
        try:
            got = run_case(outer, driver, record_signals=False)
        finally:
            driver.close()
    assert ff.estimator.resets >= 1
    # The simulator's damaged specimen: k_s x 0.6, c_s unchanged.
    t_s, c_m, k_m = ff.theta_log[-1]
    assert half / 1000.0 < t_s and k_m == pytest.approx(M.DAMAGE_STIFFNESS_SCALE * W0 * W0, rel=0.02)
    assert c_m == pytest.approx(2.0 * load_plant_params().specimen.damping_ratio * W0, rel=0.25)
    # Once it has settled the error is back near the undamaged run's (in-process, same seed) ...
    calm_outer, _ = tracking()
    calm = run_case(calm_outer, InProcessDriver(1000.0, MASS_KG, seed=SEED), record_signals=False)
    after = slice(half + 1000, d.size)

    def rms(acc):
        return float(np.sqrt(np.mean((d[after] - acc[:d.size][after]) ** 2)))

    assert rms(got.acc_m_s2) < 1.3 * rms(calm.acc_m_s2)
    # ... where the fixed inverse, on the same damaged simulator, is several times off.
    fixed_case = Case("default", MASS_KG, "mrac+tvc", 1.0, method="comp", damage=True)
    fixed = M.play_comp(fixed_case, d, PARAMS)[0]
    assert rms(fixed.acc_m_s2) > 3.0 * rms(got.acc_m_s2)
