"""Linear models (plant_sim.linear) against an independent derivation and the nonlinear model.

* table_state_space vs Eqs. 5-6 written as M q'' + C q' + K q = f in q = [d_t, d_s] and solved
  with numpy, and vs the ERRATA's rows 2 and 4 taken literally;
* linearised_plant vs a central-difference Jacobian of plant_sim.model.derivative at rest;
* the oil-column frequency of linearised_plant vs sqrt(4 beta A_p^2 / (V_a m)) / (2 pi), with
  the ERRATA's derived check of about 23 Hz (bare 6 t table) and 14 Hz (rigid 10 t added).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim.linear import linearised_plant, specimen_stiffness_damping, table_state_space
from plant_sim.model import N_STATE, derivative, pack_params
from plant_sim.params import load_plant_params

PARAMS = load_plant_params()


def _accelerations_from_eqs_5_6(m_t, m_s, k, k_s, c_s, c, q, qd, force):
    """[d_t'', d_s''] from Eq. 5 and Eq. 6 (plus an optional ground damper c on the table).

    Eq. 5: m_s (d_t'' + d_s'') + c_s d_s' + k_s d_s = 0
    Eq. 6: m_t d_t'' - c_s d_s' - k_s d_s - F_a + k d_t (+ c d_t') = 0
    """
    M = np.array([[m_t, 0.0], [m_s, m_s]])
    C = np.array([[c, -c_s], [0.0, c_s]])
    K = np.array([[k, -k_s], [0.0, k_s]])
    f = np.array([force, 0.0])
    return np.linalg.solve(M, f - C @ qd - K @ q)


@pytest.mark.parametrize("m_s, c", [(600.0, 0.0), (7500.0, 0.0), (10_000.0, 0.0), (6.0, 250.0)])
def test_state_space_matches_equations_5_and_6(m_s, c):
    m_t, k = PARAMS.table.mass_kg, PARAMS.table.centring_stiffness_n_m
    k_s, c_s = specimen_stiffness_damping(m_s, 5.0, 0.05)
    A, B = table_state_space(m_t, m_s, k, k_s, c_s, c=c)
    rng = np.random.default_rng(42)
    for _ in range(20):
        x = rng.normal(size=4) * [0.1, 0.5, 0.01, 0.2]
        force = rng.normal() * 1e5
        acc = _accelerations_from_eqs_5_6(m_t, m_s, k, k_s, c_s, c, x[[0, 2]], x[[1, 3]], force)
        expected = np.array([x[1], acc[0], x[3], acc[1]])
        np.testing.assert_allclose(A @ x + B * force, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())


def test_errata_rows_2_and_4_literally():
    m_t, m_s, k, k_s, c_s = 6000.0, 2500.0, 2.0e4, 3.1e6, 1.2e4
    A, B = table_state_space(m_t, m_s, k, k_s, c_s)
    np.testing.assert_allclose(A[1], [-k / m_t, 0.0, k_s / m_t, c_s / m_t], rtol=1e-15)
    np.testing.assert_allclose(A[3], [k / m_t, 0.0, -k_s * (m_t + m_s) / (m_t * m_s),
                                      -c_s * (m_t + m_s) / (m_t * m_s)], rtol=1e-15)
    np.testing.assert_array_equal(A[0], [0, 1, 0, 0])
    np.testing.assert_array_equal(A[2], [0, 0, 0, 1])
    np.testing.assert_allclose(B, [0.0, 1 / m_t, 0.0, -1 / m_t], rtol=1e-15)


def test_massless_specimen_needs_no_stiffness():
    A, B = table_state_space(6000.0, 0.0, 2.0e4, 0.0, 0.0)
    assert A[1, 0] == -2.0e4 / 6000.0 and B[3] == 0.0
    with pytest.raises(ValueError):
        table_state_space(6000.0, 0.0, 2.0e4, 1.0e5, 0.0)


def test_specimen_stiffness_damping():
    k_s, c_s = specimen_stiffness_damping(7500.0, 5.0, 0.05)
    w = 2 * math.pi * 5.0
    assert math.sqrt(k_s / 7500.0) == pytest.approx(w, rel=1e-14)
    assert c_s / (2 * math.sqrt(k_s * 7500.0)) == pytest.approx(0.05, rel=1e-14)


# -- linearisation of the nonlinear model ---------------------------------------------------

def _numerical_jacobian(specimen_kg: float) -> tuple[np.ndarray, np.ndarray]:
    packed = pack_params(PARAMS, specimen_kg)
    x0 = np.zeros(N_STATE)
    # Steps sized to each state's scale (volts, metres, pascals) so every column is resolved.
    steps = np.array([1e-4, 1e-2, 1e-6, 1e-5, 1e-6, 1e-5, 1.0])
    J = np.empty((N_STATE, N_STATE))
    for j, h in enumerate(steps):
        e = np.zeros(N_STATE)
        e[j] = h
        J[:, j] = (derivative(x0 + e, 0.0, packed) - derivative(x0 - e, 0.0, packed)) / (2 * h)
    hu = 1e-4
    Bn = (derivative(x0, hu, packed) - derivative(x0, -hu, packed)) / (2 * hu)
    return J, Bn


@pytest.mark.parametrize("specimen_kg", [0.0, 600.0, 7500.0])
def test_linearised_plant_is_the_jacobian_at_rest(specimen_kg):
    """At null spool dQ_L/dx_q = k_q and dQ_L/dp_L = -K_c (the orifice term adds nothing)."""
    A, B, C = linearised_plant(PARAMS, specimen_kg)
    J, Bn = _numerical_jacobian(specimen_kg)
    rows = list(range(N_STATE))
    if specimen_kg == 0.0:
        rows.remove(5)  # bare table: the model freezes v_s, linear.py gives it a unit decay (documented)
    for i in rows:
        scale = max(np.abs(J[i]).max(), 1e-300)
        np.testing.assert_allclose(A[i], J[i], rtol=1e-6, atol=1e-7 * scale, err_msg=f"row {i}")
    np.testing.assert_allclose(B, Bn, rtol=1e-9)
    # The pressure row by hand: 4 beta / V_a (k_q x_q - A_p v_t - (K_c + C_tc) p_L).
    h = PARAMS.hydraulics
    c_p = 4 * h.bulk_modulus_pa / h.chamber_volume_m3
    assert A[6, 0] == pytest.approx(c_p * PARAMS.valve.flow_gain_m3_s_v, rel=1e-12)
    assert A[6, 6] == pytest.approx(-c_p * (h.null_flow_pressure_m3_s_pa + h.leakage_m3_s_pa), rel=1e-12)
    # Outputs: displacement, the table acceleration row, load pressure.
    np.testing.assert_array_equal(C[0], np.eye(N_STATE)[2])
    np.testing.assert_allclose(C[1], J[3], rtol=1e-6, atol=1e-7 * np.abs(J[3]).max())
    np.testing.assert_array_equal(C[2], np.eye(N_STATE)[6])


def _oil_column_hz(A: np.ndarray) -> float:
    """Frequency of the complex pair between 5 and 60 Hz that is not the specimen (5 Hz)."""
    ev = np.linalg.eigvals(A)
    f = np.abs(ev) / (2 * math.pi)
    cand = [fi for e, fi in zip(ev, f) if e.imag > 0 and 8.0 < fi < 60.0]
    assert len(cand) == 1, ev
    return float(cand[0])


def _analytic_hz(m: float) -> float:
    h = PARAMS.hydraulics
    return math.sqrt(4 * h.bulk_modulus_pa * h.piston_area_m2**2 / (h.chamber_volume_m3 * m)) / (2 * math.pi)


def test_oil_column_bare_table():
    f = _oil_column_hz(linearised_plant(PARAMS, 0.0)[0])
    assert f == pytest.approx(_analytic_hz(6000.0), rel=0.02)
    assert f == pytest.approx(23.0, abs=0.5)  # ERRATA's derived check
    assert PARAMS.oil_column_freq_hz(6000.0) == pytest.approx(_analytic_hz(6000.0), rel=1e-12)


@pytest.mark.parametrize("how", ["stiff specimen", "added table mass"])
def test_oil_column_with_rigid_10_t(how):
    if how == "stiff specimen":
        A = linearised_plant(PARAMS.with_changes(specimen={"natural_freq_hz": 500.0}), 10_000.0)[0]
    else:
        A = linearised_plant(PARAMS.with_changes(table={"mass_kg": 16_000.0}), 0.0)[0]
    f = _oil_column_hz(A)
    assert f == pytest.approx(_analytic_hz(16_000.0), rel=0.02)
    assert f == pytest.approx(14.0, abs=0.5)


def test_nonlinear_plant_small_signal_matches_linearisation():
    """A small command through TablePlant follows the linear model (same delay) to 1 %."""
    from scipy.linalg import expm

    from plant_sim.model import TablePlant

    params = PARAMS.with_changes(valve={"delay_s": 0.0})
    rate = 1000.0
    plant = TablePlant(params, 2500.0, rate, seed=0)
    A, B, _ = linearised_plant(params, 2500.0)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    E = expm(M / rate)
    Ad, Bd = E[:n, :n], E[:n, n]
    x = np.zeros(n)
    u = 0.01 * np.sin(2 * np.pi * 3.0 * np.arange(300) / rate)  # 10 mV: p_L stays << p_s
    xs, xl = [], []
    for uk in u:
        plant.advance(uk)
        x = Ad @ x + Bd * uk
        xs.append(plant.x.copy())
        xl.append(x.copy())
    xs, xl = np.array(xs), np.array(xl)
    scale = np.abs(xl).max(axis=0)
    assert np.max(np.abs(xs - xl) / scale) < 0.01
