"""The SDOF response and response spectrum against independent references.

References: scipy.signal.lsim (matrix-exponential first-order hold, i.e. the same piecewise-linear
input, computed a different way), scipy.integrate.solve_ivp (adaptive LSODA on the ODE),
and closed-form limits (rigid oscillator, steady-state resonance).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, signal

from controller.motion.spectrum import response_spectrum, sdof_response
from controller.motion.synthetic import GB50011_TG_S, GB50011Spectrum, gb50011_alpha

ZETA = 0.05


def _noise(n=1500, seed=3):
    return np.random.default_rng(seed).standard_normal(n)


def _lsim_reference(acc, dt, freq_hz, zeta):
    w = 2 * np.pi * freq_hz
    sys = signal.StateSpace([[0, 1], [-w * w, -2 * zeta * w]], [[0], [-1]], np.eye(2), np.zeros((2, 1)))
    # The module's convention: at rest, with a = 0 one sample before the record.
    t = np.arange(acc.size + 1) * dt
    _, y, _ = signal.lsim(sys, np.r_[0.0, acc], t, interp=True)
    return y[1:, 0], y[1:, 1]


@pytest.mark.parametrize("freq_hz", [0.1, 0.7, 5.0, 25.0, 90.0])  # up to w*dt = 5.7: beyond Newmark's comfort
def test_sdof_response_matches_lsim(freq_hz):
    acc, dt = _noise(), 0.01
    u, v = sdof_response(acc, dt, freq_hz, ZETA)
    u_ref, v_ref = _lsim_reference(acc, dt, freq_hz, ZETA)
    assert np.max(np.abs(u - u_ref)) <= 1e-8 * np.max(np.abs(u_ref))
    assert np.max(np.abs(v - v_ref)) <= 1e-8 * np.max(np.abs(v_ref))


def test_sdof_response_matches_solve_ivp():
    acc, dt, f, zeta = _noise(300, seed=5), 0.01, 2.0, 0.02
    w = 2 * np.pi * f
    t_in = np.arange(-1, acc.size) * dt
    a_in = np.r_[0.0, acc]

    def rhs(t, x):
        return [x[1], -np.interp(t, t_in, a_in) - 2 * zeta * w * x[1] - w * w * x[0]]

    sol = integrate.solve_ivp(rhs, (t_in[0], t_in[-1]), [0.0, 0.0], t_eval=t_in[1:], method="LSODA",
                              rtol=1e-10, atol=1e-12)
    u, _ = sdof_response(acc, dt, f, zeta)
    assert np.max(np.abs(u - sol.y[0])) <= 1e-6 * np.max(np.abs(sol.y[0]))


def test_rigid_oscillator_psa_equals_pga():
    acc, dt = _noise(), 0.01
    psa = response_spectrum(acc, dt, [1e-3])[0]
    assert psa == pytest.approx(np.max(np.abs(acc)), rel=1e-3)


def test_resonant_sine_psa_is_amplitude_over_two_zeta():
    # Steady state at resonance: |u| = A / (2 zeta w^2), so PSA = w^2 |u| = A / (2 zeta) = 10 A.
    f, amp, dt = 2.0, 0.3, 0.005
    t = np.arange(0, 60.0, dt)  # 60 s >> the 1.6 s build-up time 1/(zeta w)
    psa = response_spectrum(amp * np.sin(2 * np.pi * f * t), dt, [1.0 / f])[0]
    assert psa == pytest.approx(amp / (2 * ZETA), rel=5e-3)


def test_response_spectrum_rejects_non_positive_periods():
    with pytest.raises(ValueError, match="periods"):
        response_spectrum(_noise(), 0.01, [0.0, 1.0])


# -- GB 50011-2010 design spectrum ------------------------------------------------------------------

def test_gb50011_table_values_used_by_the_records():
    # Table 5.1.4-2 (+0.05 s for rare earthquakes) and Table 5.1.4-1 (rare).
    assert GB50011Spectrum("7", "II", 1).tg_s == pytest.approx(0.40)
    assert GB50011Spectrum("7(0.15g)", "I1", 1).tg_s == pytest.approx(0.30)
    assert GB50011Spectrum("7", "IV", 3).tg_s == pytest.approx(0.95)
    assert GB50011Spectrum("7", "II", 1, level="frequent").tg_s == pytest.approx(0.35)
    assert GB50011Spectrum("7", "II", 1).alpha_max == 0.50
    assert GB50011Spectrum("7(0.15g)", "II", 1).alpha_max == 0.72
    assert GB50011Spectrum("8", "II", 1, level="frequent").alpha_max == 0.16
    # T_g grows with design group and softer site
    for g in (1, 2, 3):
        vals = [GB50011_TG_S[g][s] for s in ("I0", "I1", "II", "III", "IV")]
        assert vals == sorted(vals)


def test_gb50011_curve_shape_at_5_percent():
    a_max, tg = 0.5, 0.4
    T = np.array([0.0, 0.05, 0.1, 0.3, tg, 2 * tg, 5 * tg, 3.0, 6.0])
    a = gb50011_alpha(T, a_max, tg)
    expected = [0.45 * a_max, (0.45 + 0.55 * 0.5) * a_max, a_max, a_max, a_max,
                0.5 ** 0.9 * a_max, 0.2 ** 0.9 * a_max,
                (0.2 ** 0.9 - 0.02 * (3.0 - 5 * tg)) * a_max, (0.2 ** 0.9 - 0.02 * (6.0 - 5 * tg)) * a_max]
    np.testing.assert_allclose(a, expected, rtol=1e-12)
    # continuous at every corner
    for corner in (0.1, tg, 5 * tg):
        lo, hi = gb50011_alpha(np.array([corner - 1e-9, corner + 1e-9]), a_max, tg)
        assert lo == pytest.approx(hi, rel=1e-6)


def test_gb50011_damping_correction():
    # Sec. 5.1.5: at 2 % damping eta2 = 1 + 0.03 / 0.112 = 1.268.
    assert gb50011_alpha(np.array([0.3]), 1.0, 0.4, damping=0.02)[0] == pytest.approx(1 + 0.03 / 0.112)
