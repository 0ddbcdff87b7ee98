"""The nonlinear plant (plant_sim.model) and its parameter loader (plant_sim.params).

References are independent of the code under test: scipy's DOP853 for the integrator (with the
delayed, zero-order-held command built here from the command list), the closed-form step
response of Eq. 1's second-order lag for the valve, hand-computed converter codes for the
sensor chain, and Sheppard's correction for the variance of quantised noise.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from plant_sim.model import D_T, N_STATE, P_L, V_T, X_Q, TablePlant, derivative, pack_params
from plant_sim.params import DEFAULT_PARAMS_PATH, ParamsError, load_plant_params

PARAMS = load_plant_params()
RATE_HZ = 1000.0
DT_S = 1.0 / RATE_HZ
SPECIMEN_KG = 7500.0
N_PERIODS = 400  # 0.4 s: the oil column (14 Hz with 7.5 t) and the specimen (5 Hz) both ring


# -- integrator ------------------------------------------------------------------------------

def _command(offset_v: float) -> np.ndarray:
    t = np.arange(N_PERIODS) * DT_S
    return offset_v + 1.0 * np.sin(2 * np.pi * 2.0 * t) + 0.4 * np.sin(2 * np.pi * 9.0 * t + 0.3)


def _reference(cmd: np.ndarray, specimen_kg: float) -> np.ndarray:
    """True state at every control instant, from DOP853 with the delayed ZOH command.

    The command cmd[k] is written at t_k = k dt and held for one period; the spool sees it
    from t_k + tau to t_{k+1} + tau, and 0 V before tau.  The integration is split at every
    instant where the delayed input jumps, so the reference never steps across a jump.
    """
    packed = pack_params(PARAMS, specimen_kg)
    tau = PARAMS.valve.delay_s
    n = cmd.size
    t_end = n * DT_S
    jumps = {k * DT_S + tau for k in range(n) if k * DT_S + tau < t_end}
    knots = sorted(jumps | {k * DT_S for k in range(n + 1)})
    out = np.full((n + 1, N_STATE), np.nan)
    x = np.zeros(N_STATE)
    out[0] = x
    for a, b in zip(knots[:-1], knots[1:]):
        if b - a < 1e-12:
            continue
        k_cmd = math.floor((0.5 * (a + b) - tau) / DT_S)
        u = 0.0 if k_cmd < 0 else float(cmd[k_cmd])
        sol = solve_ivp(lambda _t, y: derivative(y, u, packed), (a, b), x, method="DOP853",
                        rtol=1e-12, atol=1e-14)
        assert sol.success
        x = sol.y[:, -1]
        k = round(b / DT_S)
        if abs(b - k * DT_S) < 1e-12:
            out[k] = x
    assert np.all(np.isfinite(out))
    return out


def _rk4(cmd: np.ndarray, specimen_kg: float, substeps: int) -> np.ndarray:
    plant = TablePlant(PARAMS, specimen_kg, RATE_HZ, seed=0, substeps=substeps)
    out = np.empty((cmd.size + 1, N_STATE))
    out[0] = plant.x
    for k, u in enumerate(cmd):
        plant.advance(u)
        out[k + 1] = plant.x
    return out


def _rel_error(x: np.ndarray, ref: np.ndarray) -> float:
    """Largest error over time and states, each state relative to its own peak."""
    return float(np.max(np.abs(x - ref) / np.max(np.abs(ref), axis=0)))


@pytest.fixture(scope="module")
def two_signed_case():
    cmd = _command(offset_v=0.0)
    return cmd, _reference(cmd, SPECIMEN_KG)


def test_reference_case_exercises_the_orifice_law(two_signed_case):
    """The profile is meant to test the nonlinear flow: both spool signs, p_L well loaded."""
    _, ref = two_signed_case
    assert ref[:, X_Q].min() < -0.5 and ref[:, X_Q].max() > 0.5
    p_ratio = np.max(np.abs(ref[:, P_L])) / PARAMS.hydraulics.supply_pressure_pa
    assert 0.3 < p_ratio < 0.9  # sizeable, yet below p_s (the root's sign flip is not tested here)
    assert np.max(np.abs(ref[:, X_Q])) < PARAMS.valve.spool_limit_v  # end stop never touched


def test_rk4_agrees_with_dop853(two_signed_case):
    cmd, ref = two_signed_case
    assert _rel_error(_rk4(cmd, SPECIMEN_KG, PARAMS.simulation.substeps), ref) < 1e-5


def test_rk4_order_with_spool_sign_changes(two_signed_case):
    """Halving h divides the error by about 2^4 while the smooth truncation error dominates.

    The orifice law Q = k_q x_q sqrt(1 - sign(x_q) p_L / p_s) is continuous but has a kink in
    x_q at every spool zero crossing; that kink costs an O(h^3) local error per crossing which
    takes over once the global error is below about 1e-6 (8 substeps and finer), so the order
    is checked on the coarse substeps here and on a one-signed spool below.
    """
    cmd, ref = two_signed_case
    errs = [_rel_error(_rk4(cmd, SPECIMEN_KG, s), ref) for s in (1, 2, 4)]
    assert errs[0] / errs[1] > 8.0
    assert errs[1] / errs[2] > 8.0


def test_rk4_order_one_signed_spool():
    """With the spool kept on one side of null the right-hand side is smooth: 4th order throughout."""
    cmd = _command(offset_v=1.2) - 0.4 * np.sin(2 * np.pi * 2.0 * np.arange(N_PERIODS) * DT_S)
    ref = _reference(cmd, SPECIMEN_KG)
    assert ref[1:, X_Q].min() >= 0.0
    errs = [_rel_error(_rk4(cmd, SPECIMEN_KG, s), ref) for s in (2, 4, 8, 16)]
    for coarse, fine in zip(errs[:-1], errs[1:]):
        assert coarse / fine > 8.0, errs


def test_spool_end_stop():
    """A command far past the spool limit: the spool stops at +/- spool_limit_v and stays there."""
    lim = PARAMS.valve.spool_limit_v
    plant = TablePlant(PARAMS, 0.0, RATE_HZ, seed=0)
    xq = []
    for u in [50.0] * 30 + [-50.0] * 30:
        plant.advance(u)
        xq.append(plant.x[X_Q])
    xq = np.array(xq)
    assert np.all(np.abs(xq) <= lim)
    assert np.any(xq == lim) and np.any(xq == -lim)  # it did reach the stop, on both sides
    assert xq[25] == lim and xq[-1] == -lim           # ... and rests there while commanded


# -- transport delay ---------------------------------------------------------------------------

def _second_order_step(u: float, t: np.ndarray) -> np.ndarray:
    """Unit-gain second-order lag (Eq. 1 without the delay), step response, closed form."""
    w, z = PARAMS.valve.natural_freq_rad_s, PARAMS.valve.damping_ratio
    wd = w * math.sqrt(1 - z * z)
    return u * (1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t)))


def test_transport_delay_then_second_order_lag():
    rate = 10_000.0  # 0.1 ms periods resolve the 2 ms delay
    tau = PARAMS.valve.delay_s
    plant = TablePlant(PARAMS, 0.0, rate, seed=0)
    t, xq = [], []
    for _ in range(60):
        plant.advance(2.0)
        t.append(plant.t_s)
        xq.append(plant.x[X_Q])
    t, xq = np.array(t), np.array(xq)
    before = t <= tau + 1e-12
    assert before.sum() == 20
    assert np.all(xq[before] == 0.0)
    after = ~before
    assert np.all(xq[after] > 0.0)
    np.testing.assert_allclose(xq[after], _second_order_step(2.0, t[after] - tau), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("rate_hz, substeps, delay_s", [
    (1000.0, 1, 0.001),   # delay of exactly one substep
    (1000.0, 2, 0.001),   # two substeps
    (1000.0, 1, 0.002),
])
def test_delay_of_few_substeps(rate_hz, substeps, delay_s):
    """The spool must not move before tau, whatever the number of substeps the delay spans."""
    params = PARAMS.with_changes(valve={"delay_s": delay_s})
    plant = TablePlant(params, 0.0, rate_hz, seed=0, substeps=substeps)
    for _ in range(round(delay_s * rate_hz)):
        plant.advance(5.0)
        assert plant.x[X_Q] == 0.0, f"spool moved at t = {plant.t_s} s, before tau = {delay_s} s"
    plant.advance(5.0)
    assert plant.x[X_Q] > 0.0


def test_zero_delay_moves_at_once():
    plant = TablePlant(PARAMS.with_changes(valve={"delay_s": 0.0}), 0.0, RATE_HZ, seed=0)
    plant.advance(5.0)
    np.testing.assert_allclose(plant.x[X_Q], _second_order_step(5.0, np.array([DT_S]))[0], rtol=1e-6)


def test_non_finite_command_is_refused():
    plant = TablePlant(PARAMS, 0.0, RATE_HZ)
    with pytest.raises(ValueError):
        plant.advance(float("nan"))


# -- sensor chain ------------------------------------------------------------------------------

NOISE_FREE = PARAMS.with_changes(sensors={"lvdt_noise_m": 0.0, "accel_noise_m_s2": 0.0, "dp_noise_pa": 0.0})


def _lsb_si(range_si: float, params=PARAMS) -> float:
    """One ADC step in SI units: 2 FS / 2^bits volts, through the transducer's FS/range."""
    sn = params.sensors
    return (2.0 * sn.full_scale_v / 2 ** sn.adc_bits) * range_si / sn.full_scale_v


def _state(d_t=0.0, p_l=0.0) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[D_T] = d_t
    x[P_L] = p_l
    return x


def test_quantisation_to_the_lsb():
    sn = PARAMS.sensors
    plant = TablePlant(NOISE_FREE, 0.0, RATE_HZ)
    lsb_d, lsb_a, lsb_p = (_lsb_si(r) for r in (sn.lvdt_range_m, sn.accel_range_m_s2, sn.dp_range_pa))
    assert lsb_d == pytest.approx(0.5 / 65536)  # 7.63 um for +/-0.25 m on 16 bits
    rng = np.random.default_rng(7)
    for d_t, p_l in zip(rng.uniform(-0.2, 0.2, 50), rng.uniform(-15e6, 15e6, 50)):
        plant.x[:] = _state(d_t, p_l)
        d, a, p = plant.sample()
        a_true = (PARAMS.hydraulics.piston_area_m2 * p_l - PARAMS.table.centring_stiffness_n_m * d_t) \
            / PARAMS.table.mass_kg
        for reading, truth, lsb in ((d, d_t, lsb_d), (a, a_true, lsb_a), (p, p_l, lsb_p)):
            code = reading / lsb
            assert code == pytest.approx(round(code), abs=1e-6)     # an integer number of steps
            assert abs(reading - truth) <= 0.5 * lsb * (1 + 1e-9)   # the nearest step


def test_saturation_at_full_scale():
    sn = PARAMS.sensors
    plant = TablePlant(NOISE_FREE, 0.0, RATE_HZ)
    code_max, code_min = 2 ** (sn.adc_bits - 1) - 1, -(2 ** (sn.adc_bits - 1))
    ranges = (sn.lvdt_range_m, sn.accel_range_m_s2, sn.dp_range_pa)
    # 0.3 m is past the LVDT's 0.25 m; 30 MPa on the bare table is 55 m/s^2, past 4 g.
    plant.x[:] = _state(0.3, 30e6)
    for reading, r in zip(plant.sample(), ranges):
        assert reading == pytest.approx(code_max * _lsb_si(r), rel=1e-12)
    plant.x[:] = _state(-0.3, -30e6)
    for reading, r in zip(plant.sample(), ranges):
        assert reading == pytest.approx(code_min * _lsb_si(r), rel=1e-12)
        assert reading == pytest.approx(-r, rel=1e-12)


def _noise_samples(params, seed: int, n: int = 20_000) -> np.ndarray:
    plant = TablePlant(params, 0.0, RATE_HZ, seed=seed)
    return np.array([plant.sample() for _ in range(n)])


def test_noise_rms_fine_converter():
    """With a 24-bit converter the quantisation is negligible: the RMS is the configured one."""
    params = PARAMS.with_changes(sensors={"adc_bits": 24})
    s = _noise_samples(params, seed=11)
    sn = params.sensors
    # 20 000 samples: the standard error of an RMS estimate is 1/sqrt(2n) = 0.5 %.
    np.testing.assert_allclose(s.std(axis=0), [sn.lvdt_noise_m, sn.accel_noise_m_s2, sn.dp_noise_pa], rtol=0.03)
    np.testing.assert_allclose(s.mean(axis=0) / s.std(axis=0), 0.0, atol=0.03)
    assert abs(np.corrcoef(s.T)[0, 1]) < 0.03 and abs(np.corrcoef(s.T)[0, 2]) < 0.03


def test_noise_rms_16_bit_converter():
    """Quantised noise: variance sigma^2 + LSB^2/12 (Sheppard), valid for sigma > LSB/2."""
    s = _noise_samples(PARAMS, seed=12)
    sn = PARAMS.sensors
    sig = np.array([sn.lvdt_noise_m, sn.accel_noise_m_s2, sn.dp_noise_pa])
    lsb = np.array([_lsb_si(r) for r in (sn.lvdt_range_m, sn.accel_range_m_s2, sn.dp_range_pa)])
    np.testing.assert_allclose(s.std(axis=0), np.sqrt(sig**2 + lsb**2 / 12), rtol=0.03)


def test_noise_is_deterministic_per_seed():
    a = _noise_samples(PARAMS, seed=5, n=500)
    b = _noise_samples(PARAMS, seed=5, n=500)
    c = _noise_samples(PARAMS, seed=6, n=500)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    plant = TablePlant(PARAMS, 0.0, RATE_HZ, seed=5)
    first = [plant.sample() for _ in range(10)]
    plant.advance(1.0)
    plant.reset()
    assert [plant.sample() for _ in range(10)] == first  # reset restarts the noise stream


def test_advance_and_sample_equals_advance_then_sample():
    p1 = TablePlant(PARAMS, 2500.0, RATE_HZ, seed=3)
    p2 = TablePlant(PARAMS, 2500.0, RATE_HZ, seed=3)
    for u in np.sin(np.arange(50) * 0.2):
        s1 = p1.advance_and_sample(u)
        p2.advance(u)
        assert s1 == p2.sample()
    assert np.array_equal(p1.x, p2.x)


def test_true_acceleration_is_newtons_law():
    """table_accel_m_s2 = (A_p p_L + spring forces) / m_t, checked against the derivative."""
    plant = TablePlant(PARAMS, SPECIMEN_KG, RATE_HZ)
    for u in [3.0] * 40:
        plant.advance(u)
    dx = derivative(plant.x, 0.0, plant.packed_params)
    assert plant.table_accel_m_s2 == pytest.approx(dx[V_T], rel=1e-12)
    assert plant.actuator_force_n == pytest.approx(PARAMS.hydraulics.piston_area_m2 * plant.x[P_L])


def test_specimen_stiffness_scale_changes_the_dynamics():
    a = TablePlant(PARAMS, SPECIMEN_KG, RATE_HZ)
    b = TablePlant(PARAMS, SPECIMEN_KG, RATE_HZ)
    b.set_specimen_stiffness_scale(0.5)
    for _ in range(200):
        a.advance(1.0)
        b.advance(1.0)
    assert not np.allclose(a.x, b.x)
    with pytest.raises(ValueError):
        b.set_specimen_stiffness_scale(-1.0)
    a.reset()
    b.reset()  # reset restores the undamaged specimen
    for _ in range(200):
        a.advance(1.0)
        b.advance(1.0)
    assert np.array_equal(a.x, b.x)


# -- parameter loader --------------------------------------------------------------------------

def _edited(tmp_path, pattern: str, replacement: str):
    text = DEFAULT_PARAMS_PATH.read_text()
    new, n = re.subn(pattern, replacement, text, count=1, flags=re.MULTILINE)
    assert n == 1, pattern
    path = tmp_path / "plant.toml"
    path.write_text(new)
    return path


def test_shipped_file_loads_with_table_1_values():
    p = load_plant_params()
    assert p.hydraulics.piston_area_m2 == 0.011
    assert p.hydraulics.bulk_modulus_pa == 7.0e8  # ERRATA: printed 7e-8
    assert p.valve.flow_gain_m3_s_v == 4.9745e-3
    assert p.table.mass_kg == 6000.0
    assert isinstance(p.sensors.adc_bits, int)


@pytest.mark.parametrize("pattern, replacement, key", [
    (r"^(stroke_m\s*=.*)$", r"\1\nstroke_mm = { value = 250.0 }", "stroke_mm"),          # unknown key
    (r"^piston_area_m2\s*=.*$", "", "piston_area_m2"),                                     # missing key
    (r"value = 0\.011,", 'value = "0.011",', "piston_area_m2"),                           # non-numeric
    (r"value = 6000\.0,", "value = -6000.0,", "mass_kg"),                                 # negative
    (r"value = 6000\.0,", "value = 0.0,", "mass_kg"),                                     # zero
    (r"value = 16,", "value = 16.5,", "adc_bits"),                                        # non-integer
    (r"value = 0\.7,", "value = nan,", "damping_ratio"),                                  # not finite
    (r"value = 6000\.0,", "value = true,", "mass_kg"),                                    # bool
    (r"^(\[table\])$", r"\1\nmass_lb = 13000.0", "mass_lb"),                              # unknown, bare
    (r"unit = \"kg\",", 'unit = "kg", units = "kg",', "mass_kg"),                         # unknown field
])
def test_bad_parameter_file_names_key_and_file(tmp_path, pattern, replacement, key):
    path = _edited(tmp_path, pattern, replacement)
    with pytest.raises(ParamsError) as exc:
        load_plant_params(path)
    msg = str(exc.value)
    assert key in msg and str(path) in msg and "\n" not in msg


def test_missing_section_and_unreadable_file(tmp_path):
    path = _edited(tmp_path, r"^\[simulation\]\n.*$", "")
    with pytest.raises(ParamsError, match=r"simulation"):
        load_plant_params(path)
    with pytest.raises(ParamsError, match=re.escape(str(tmp_path / "absent.toml"))):
        load_plant_params(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[hydraulics\npiston_area_m2 = 1\n")
    with pytest.raises(ParamsError, match=re.escape(str(bad))):
        load_plant_params(bad)


# -- orifice law at loaded states (Eq. 3), against hand-computed flows ------------------------

# Table 1 and params.toml values, written out so the reference does not read the model.
_KQ, _PS, _KC, _CTC = 4.9745e-3, 21.0e6, 2.5e-11, 3.56e-11
_AP, _CP = 0.011, 4.0 * 7.0e8 / 2.662e-3


@pytest.mark.parametrize("x_q_v, p_l_pa, v_t_m_s, root", [
    # arg = 1 - sign(x_q) p_L / p_s, root = sign(arg) sqrt(|arg|), worked by hand:
    (5.0, 10.0e6, 0.1, math.sqrt(1.0 - 10.0 / 21.0)),       # loaded, flow into the pressurised side
    (-5.0, 10.0e6, -0.1, math.sqrt(1.0 + 10.0 / 21.0)),     # opposing spool: drop p_s + p_L
    (2.0, -15.0e6, 0.0, math.sqrt(1.0 + 15.0 / 21.0)),
    (5.0, 25.0e6, 0.0, -math.sqrt(25.0 / 21.0 - 1.0)),      # |p_L| > p_s: the flow reverses
    (-3.0, -30.0e6, 0.2, -math.sqrt(30.0 / 21.0 - 1.0)),    # |p_L| > p_s, other side
])
def test_pressure_derivative_is_the_square_root_orifice_law(x_q_v, p_l_pa, v_t_m_s, root):
    x = np.zeros(N_STATE)
    x[X_Q], x[P_L], x[V_T] = x_q_v, p_l_pa, v_t_m_s
    dx = derivative(x, 0.0, pack_params(PARAMS, 0.0))
    q_l = _KQ * x_q_v * root - _KC * p_l_pa
    expected = _CP * (q_l - _AP * v_t_m_s - _CTC * p_l_pa)
    assert dx[P_L] == pytest.approx(expected, rel=1e-12)
    # Without the square root the flow would be k_q x_q (1 - ...) and differ by > 5 %.
    q_lin = _KQ * x_q_v * (root * abs(root)) - _KC * p_l_pa
    assert abs(dx[P_L] - _CP * (q_lin - _AP * v_t_m_s - _CTC * p_l_pa)) > 0.05 * abs(expected)


def test_linear_orifice_variant_drops_the_square_root():
    params = PARAMS.with_changes(simulation={"linear_orifice": 1})
    x = np.zeros(N_STATE)
    x[X_Q], x[P_L] = 5.0, 10.0e6
    dx = derivative(x, 0.0, pack_params(params, 0.0))
    assert dx[P_L] == pytest.approx(_CP * (_KQ * 5.0 - _KC * 10.0e6 - _CTC * 10.0e6), rel=1e-12)
