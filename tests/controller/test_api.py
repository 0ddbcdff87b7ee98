"""Public API (controller.api), the shared run cycle (controller.runner) and the in-process driver.

The driver tests check its documented semantics against a twin TablePlant driven by hand:
the command written after sample k acts on the plant from SYNC k+1 (one period of delay, a
synchronous RPDO), HOLD and DISABLED command the hold setpoint whatever is written, and every
value crosses drivers.wire's integer scaling (checked here with the scaling written out).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.api import CONTROLLER_KINDS, ControllerError, build_controller
from controller.params import load_controller_params
from controller.runner import run_case
from drivers.base import ValveMode
from drivers.sim import InProcessDriver
from plant_sim.model import X_Q, TablePlant
from plant_sim.params import load_plant_params

PLANT = load_plant_params()
PARAMS = load_controller_params()
# Adaptation switched on with rates large enough that the gains visibly move in a short run.
ADAPTIVE = replace(PARAMS, mrac_gains=replace(PARAMS.mrac_gains, gamma_p_disp=50.0, gamma_p_vel=50.0,
                                              gamma_u=20.0, sigma=0.1))


def _motion(n: int = 2000, dt: float = 1e-3) -> np.ndarray:
    """A short tapered multi-sine desired acceleration, about 0.2 g peak."""
    t = np.arange(n) * dt
    return np.sin(np.pi * t / t[-1]) ** 2 * (1.2 * np.sin(2 * np.pi * 1.1 * t)
                                             + 0.8 * np.sin(2 * np.pi * 3.7 * t + 0.5))


# -- build_controller ------------------------------------------------------------------------

@pytest.mark.parametrize("dt", [1e-3, 5e-4])
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_build_every_kind(kind, dt):
    ctrl = build_controller(kind, dt)
    assert ctrl.kind == kind and ctrl.dt_s == dt
    ctrl.load(_motion(100, dt))
    u = [ctrl.step(0.0, 0.0, 0.0) for _ in range(100)]
    assert ctrl.done and all(math.isfinite(v) for v in u)
    assert ctrl.has_mrac == (kind in ("mrac", "mrac+tvc"))


def test_kinds_are_the_documented_four():
    assert CONTROLLER_KINDS == ("tvc-paper", "tvc-tuned", "mrac", "mrac+tvc")


def test_unknown_kind_names_the_choices():
    with pytest.raises(ControllerError) as exc:
        build_controller("pid")
    msg = str(exc.value)
    assert "'pid'" in msg and all(k in msg for k in CONTROLLER_KINDS)


@pytest.mark.parametrize("dt", [0.0, -1e-3])
def test_non_positive_dt_is_refused(dt):
    with pytest.raises(ControllerError):
        build_controller("tvc-paper", dt)


@pytest.mark.parametrize("bad", [np.array([]), np.array([0.1, np.nan]), np.array([0.0, np.inf]),
                                 np.zeros((10, 2)), np.zeros((1, 5))])
def test_load_rejects_bad_motion(bad):
    ctrl = build_controller("mrac+tvc")
    with pytest.raises(ControllerError):
        ctrl.load(bad)


def test_load_resets_the_sample_index():
    ctrl = build_controller("tvc-paper")
    a = _motion(50)
    ctrl.load(a)
    for _ in range(10):
        ctrl.step(0.0, 0.0, 0.0)
    ctrl.load(a)
    assert ctrl.k == 0 and ctrl.n_samples == 50 and not ctrl.done


def _drive(ctrl, n: int, seed: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(ctrl.step(rng.normal(0, 1e-3), rng.normal(0, 0.5), rng.normal(0, 1e5)))
        out.extend(ctrl.signals().values())
    return np.array(out)


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_reset_restores_the_initial_state(kind):
    ctrl = build_controller(kind, params=ADAPTIVE)
    ctrl.load(_motion(500))
    initial = ctrl.adaptive_gains
    first = _drive(ctrl, 500)
    if ctrl.has_mrac:
        g = ADAPTIVE.mrac_gains
        assert initial == (g.kp0_disp, g.kp0_vel, g.ku0)
        assert ctrl.adaptive_gains != initial  # the run adapted the gains
    ctrl.reset()
    assert ctrl.k == 0 and ctrl.adaptive_gains == initial
    assert np.array_equal(_drive(ctrl, 500), first)  # the same as a fresh controller


def _run(kind: str, seed: int, mass: float = 2500.0):
    ctrl = build_controller(kind, params=ADAPTIVE)
    ctrl.load(_motion())
    return ctrl, run_case(ctrl, InProcessDriver(1000.0, mass, seed=seed))


@pytest.mark.parametrize("kind", ["tvc-paper", "mrac+tvc"])
def test_identical_runs_are_bit_identical(kind):
    _, a = _run(kind, seed=21)
    _, b = _run(kind, seed=21)
    _, c = _run(kind, seed=22)
    for name in ("t_s", "desired_m_s2", "disp_m", "acc_m_s2", "dp_pa", "valve_cmd_v", "signals"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.acc_m_s2, c.acc_m_s2)  # the seed does reach the sensor noise


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_stepping_by_hand_equals_run_case(kind):
    ctrl, res = _run(kind, seed=8)
    ctrl2 = build_controller(kind, params=ADAPTIVE)
    ctrl2.load(_motion())
    drv = InProcessDriver(1000.0, 2500.0, seed=8)
    drv.open()
    drv.enable()
    rows = []
    for _ in range(ctrl2.n_samples):
        s = drv.read()
        u = ctrl2.step(s.disp_m, s.acc_m_s2, s.dp_pa)
        drv.write(u)
        rows.append((s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, u))
    rows = np.array(rows)
    for i, name in enumerate(("t_s", "disp_m", "acc_m_s2", "dp_pa", "valve_cmd_v")):
        assert np.array_equal(rows[:, i], getattr(res, name)), name
    assert np.array_equal(res.desired_m_s2, _motion())
    assert res.signal("valve_cmd_v").tolist() == res.valve_cmd_v.tolist()
    assert np.max(np.abs(res.acc_m_s2)) > 0.5  # the table did move
    assert ctrl.adaptive_gains == ctrl2.adaptive_gains


def test_run_case_timebase():
    _, res = _run("tvc-paper", seed=1)
    np.testing.assert_allclose(np.diff(res.t_s), 1e-3, rtol=1e-9)
    assert res.t_s[0] == 0.0


# -- in-process driver -----------------------------------------------------------------------

NO_DELAY = PLANT.with_changes(valve={"delay_s": 0.0})


def _valve_wire(u: float) -> float:
    """INT16, 16384 counts = 100 % = 10 V (drivers.wire docstring), written out by hand."""
    return round(u / 10.0 * 16384) * 10.0 / 16384


def _sample_wire(d: float, a: float, p: float) -> tuple[float, float, float]:
    """INT32 counts of 0.1 um, 1e-5 m/s^2 and 1 Pa."""
    return round(d / 1e-7) * 1e-7, round(a / 1e-5) * 1e-5, round(p / 1.0) * 1.0


def test_command_acts_from_the_next_sync():
    drv = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY)
    drv.open()
    drv.enable()
    drv.read()                 # SYNC 0
    drv.write(5.0)             # written after sample 0
    drv.read()                 # SYNC 1: the period 0..1 ran with the previous command (0 V)
    assert drv.plant.x[X_Q] == 0.0
    drv.write(5.0)
    drv.read()                 # SYNC 2: 5 V has acted over one period, from SYNC 1
    w, z = PLANT.valve.natural_freq_rad_s, PLANT.valve.damping_ratio
    wd, t = w * math.sqrt(1 - z * z), 1e-3
    step = 5.0 * (1 - math.exp(-z * w * t) * (math.cos(wd * t) + z / math.sqrt(1 - z * z) * math.sin(wd * t)))
    assert drv.plant.x[X_Q] == pytest.approx(step, rel=1e-6)


def test_open_loop_script_against_a_twin_plant():
    """Every read's sample and plant state equal a twin plant stepped by hand: the period that
    ends at SYNC k runs with the command written after sample k-2 (the one after sample k-1
    only becomes active at SYNC k), passed through the wire scaling."""
    rng = np.random.default_rng(5)
    cmds = rng.uniform(-3.0, 3.0, 300)
    drv = InProcessDriver(1000.0, 7500.0, seed=13)
    twin = TablePlant(PLANT, 7500.0, 1000.0, seed=13)
    drv.open()
    drv.enable()
    peak_spool = 0.0
    for k, u in enumerate(cmds):
        s = drv.read()
        if k == 0:
            raw = twin.sample()
        else:
            raw = twin.advance_and_sample(_valve_wire(cmds[k - 2]) if k >= 2 else 0.0)
        assert (s.disp_m, s.acc_m_s2, s.dp_pa) == _sample_wire(*raw)
        assert np.array_equal(drv.plant.x, twin.x)
        assert s.seq == k and s.t_s == pytest.approx(k * 1e-3, abs=1e-12)
        drv.write(u)
        peak_spool = max(peak_spool, abs(twin.x[X_Q]))
    assert peak_spool > 0.5  # the script did move the spool


def test_valve_command_is_quantised_on_the_wire():
    u = 1.2345678
    assert _valve_wire(u) != u
    runs = {}
    for name, applied in (("wire", _valve_wire(u)), ("raw", u)):
        twin = TablePlant(NO_DELAY, 0.0, 1000.0, seed=0)
        twin.advance(0.0)
        twin.advance(applied)
        runs[name] = twin.x.copy()
    drv = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY)
    drv.open()
    drv.enable()
    drv.read()
    drv.write(u)
    drv.read()
    drv.read()
    assert np.array_equal(drv.plant.x, runs["wire"])
    assert not np.array_equal(drv.plant.x, runs["raw"])


@pytest.mark.parametrize("written, applied", [(25.0, 10.0), (-25.0, -10.0), (float("nan"), 0.0)])
def test_write_clamps_and_refuses_nan(written, applied):
    a = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY)
    b = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY)
    for drv, u in ((a, written), (b, applied)):
        drv.open()
        drv.enable()
        for _ in range(5):
            drv.read()
            drv.write(u)
    assert np.array_equal(a.plant.x, b.plant.x)


@pytest.mark.parametrize("mode", ["hold", "disabled"])
def test_hold_and_disabled_ignore_the_command(mode):
    drv = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY)
    drv.open()
    if mode == "hold":
        drv.enable()
        drv.hold()
        assert drv.mode is ValveMode.HOLD
    else:
        assert drv.mode is ValveMode.DISABLED
    for _ in range(20):
        drv.read()
        drv.write(7.0)
    assert np.all(drv.plant.x == 0.0)
    drv.enable()                 # from now the written command moves the spool ...
    drv.read()                   # ... from the SYNC after this one
    assert drv.plant.x[X_Q] == 0.0
    drv.read()
    assert drv.plant.x[X_Q] > 0.0


def test_hold_commands_the_hold_setpoint():
    drv = InProcessDriver(1000.0, 0.0, seed=0, params=NO_DELAY, hold_setpoint_v=0.3)
    twin = TablePlant(NO_DELAY, 0.0, 1000.0, seed=0)
    drv.open()
    drv.enable()
    drv.hold()
    drv.read()
    for _ in range(30):
        drv.write(-8.0)
        drv.read()
        twin.advance(_valve_wire(0.3))
    assert np.array_equal(drv.plant.x, twin.x)
    assert drv.plant.x[X_Q] > 0.0


def test_reopen_restarts_the_plant():
    drv = InProcessDriver(1000.0, 0.0, seed=3)
    runs = []
    for _ in range(2):
        with drv:
            drv.enable()
            acc = []
            for _ in range(50):
                acc.append(drv.read().acc_m_s2)
                drv.write(2.0)
            runs.append(acc)
        assert not drv.is_open and drv.mode is ValveMode.DISABLED
    assert runs[0] == runs[1]
