"""The control laws of controller.kernel / controller.controllers against independent references.

* Eq. 9 reference generator vs scipy.signal.lsim of K_g / (s^2 + 2 xi0 w0 s + w0^2) (ZOH);
* Figure 5B TVC law recomputed by hand from the exposed signals, and its saturation;
* the complementary sensor blend on consistent sinusoids (v_hat -> A w cos wt, a_hat -> a);
* MRAC: reference model, Lyapunov weight (Eq. 20), one step of the discretised Eq. 23 by hand
  (normalisation, sigma-modification, dead-zone), projection, the anti-windup pause, and the
  model-matching mechanism of Eq. 17 with an ideal inner loop;
* preview (delay compensation) and ref_scale.

Timing convention of the kernel (tested in test_generator_matches_lsim): ``step`` k uses the
generator state (r_d, rdot_d) at t_k, returns the command for t_k and then advances the
state.  ``signals()`` read after step k therefore give r_d, rdot_d at t_{k+1} (the state after
the update), while rddot_d, v_hat, a_hat, drive and the command are the values of t_k.  The
MRAC reference-model outputs ym_* are likewise the state after the update (t_{k+1}).

None of these tests uses the tuned values in controller/params/tuned.toml: the MRAC gains are
replaced with dataclasses.replace wherever a value matters.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
from scipy import signal

from controller.api import build_controller
from controller.controllers import kp_box, ideal_kp, C_OUT, lyapunov_weight, reference_model
from controller.params import MRACGains, TVCGains, load_controller_params
from plant_sim.linear import specimen_stiffness_damping, table_state_space
from plant_sim.params import load_plant_params

PLANT = load_plant_params()
PARAMS = load_controller_params()
DT = 1e-3
NAMES = ("r_d_m", "rdot_d_m_s", "rddot_d_m_s2", "drive_m_s2", "valve_cmd_v", "v_hat_m_s", "a_hat_m_s2",
         "kp_disp_1_s2", "kp_vel_1_s", "ku", "e_disp_m", "e_vel_m_s", "ym_disp_m", "ym_vel_m_s")

# Adaptation settings with every term non-zero, so that a hand computation checks them all.
GAINS = MRACGains(gamma_p_disp=200.0, gamma_p_vel=120.0, gamma_u=50.0, sigma=0.8,
                  kp0_disp=-2.0, kp0_vel=-1.0, ku0=1.1, preview_s=0.0)


def _params(mrac_gains: MRACGains = GAINS, **mrac_structure):
    return replace(PARAMS, mrac_gains=mrac_gains,
                   mrac=replace(PARAMS.mrac, **{"dead_zone": 0.0, **mrac_structure}))


def _sig(ctrl) -> dict[str, float]:
    return ctrl.signals()


def test_signal_names_are_the_documented_ones():
    assert build_controller("tvc-paper", DT, params=_params()).SIGNALS == NAMES


# -- Eq. 9 reference generator -------------------------------------------------------------

@pytest.mark.parametrize("dt", [1e-3, 5e-4])
def test_generator_matches_lsim(dt):
    g = PARAMS.generator
    n = 3000
    rng = np.random.default_rng(1)
    u = np.concatenate([np.full(n // 3, 1.5), rng.normal(0.0, 2.0, n - n // 3)])
    ctrl = build_controller("tvc-paper", dt, params=_params())
    ctrl.load(u)
    got = []
    for _ in range(n):
        ctrl.step(0.0, 0.0, 0.0)
        s = _sig(ctrl)
        got.append((s["r_d_m"], s["rdot_d_m_s"], s["rddot_d_m_s2"], s["drive_m_s2"]))
    got = np.array(got)
    den = [1.0, 2 * g.xi0 * g.omega0_rad_s, g.omega0_rad_s**2]
    t = np.arange(n + 1) * dt
    u1 = np.append(u, 0.0)
    _, r_ref, _ = signal.lsim((([g.gain], den)), u1, t, interp=False)
    _, rd_ref, _ = signal.lsim((([g.gain, 0.0], den)), u1, t, interp=False)
    _, rdd_ref, _ = signal.lsim((([g.gain, 0.0, 0.0], den)), u1, t, interp=False)
    np.testing.assert_array_equal(got[:, 3], u)                      # TVC alone: drive = desired
    # r_d, rdot_d and rddot_d read after step k are the values at t_k, the ones the command of
    # step k used (the kernel records them before advancing the generator).
    np.testing.assert_allclose(got[:, 0], r_ref[:-1], rtol=0, atol=1e-9 * np.abs(r_ref).max())
    np.testing.assert_allclose(got[:, 1], rd_ref[:-1], rtol=0, atol=1e-9 * np.abs(rd_ref).max())
    np.testing.assert_allclose(got[:, 2], rdd_ref[:-1], rtol=0, atol=1e-9 * np.abs(rdd_ref).max())


def test_generator_high_passes_at_half_a_hertz():
    """Eq. 9 at DC: a constant acceleration gives a constant r_d = K_g u / w0^2 (no drift)."""
    g = PARAMS.generator
    ctrl = build_controller("tvc-paper", DT, params=_params())
    ctrl.load(np.full(20_000, 2.0))
    for _ in range(20_000):
        ctrl.step(0.0, 0.0, 0.0)
    assert _sig(ctrl)["r_d_m"] == pytest.approx(g.gain * 2.0 / g.omega0_rad_s**2, rel=1e-6)


# -- Figure 5B TVC law ---------------------------------------------------------------------

TVC_ALL_TERMS = TVCGains(k_dr=31.0, k_vr=2.5, k_ar=2.0e-3, k_df=29.0, k_vf=0.7, k_af=1.5e-3,
                         k_pf_v_mpa=0.05, preview_s=0.0)


@pytest.mark.parametrize("gains", ["committed tvc_paper", "every term non-zero"])
def test_tvc_law_by_hand(gains):
    tvc = PARAMS.tvc_paper if gains == "committed tvc_paper" else TVC_ALL_TERMS
    ctrl = build_controller("tvc-tuned", DT, params=replace(_params(), tvc_tuned=tvc))
    rng = np.random.default_rng(3)
    n = 400
    ctrl.load(rng.normal(0.0, 2.0, n))
    x, a, dp = rng.normal(0, 2e-3, n), rng.normal(0, 1.0, n), rng.normal(0, 1e6, n)
    for k in range(n):
        u = ctrl.step(x[k], a[k], dp[k])
        now = _sig(ctrl)
        expected = (tvc.k_dr * now["r_d_m"] + tvc.k_vr * now["rdot_d_m_s"] + tvc.k_ar * now["rddot_d_m_s2"]
                    - (tvc.k_df * x[k] + tvc.k_vf * now["v_hat_m_s"] + tvc.k_af * now["a_hat_m_s2"]
                       + tvc.k_pf_v_mpa * 1e-6 * dp[k]))
        assert abs(expected) < PARAMS.mrac.command_limit_v
        assert u == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert now["valve_cmd_v"] == u


def test_tvc_command_saturates():
    lim = PARAMS.mrac.command_limit_v
    for kind in ("tvc-paper", "mrac+tvc", "mrac"):
        ctrl = build_controller(kind, DT, params=_params())
        ctrl.load(np.zeros(10))
        assert ctrl.step(-1.0, 0.0, 0.0) == lim    # 1 m behind: -K_df x = +37.5 V before the clamp
        ctrl.reset()
        assert ctrl.step(1.0, 0.0, 0.0) == -lim


# -- complementary sensor blend ------------------------------------------------------------

@pytest.mark.parametrize("f_hz", [0.3, 1.0, 5.0, 12.0])
def test_blend_reconstructs_velocity_and_acceleration(f_hz):
    """Consistent x = A sin wt, a = -A w^2 sin wt, below and above the 2 Hz / 0.5 Hz crossovers."""
    w = 2 * math.pi * f_hz
    amp = 0.01
    n = 6000
    t = np.arange(n) * DT
    x, a = amp * np.sin(w * t), -amp * w * w * np.sin(w * t)
    ctrl = build_controller("tvc-paper", DT, params=_params())
    ctrl.load(np.zeros(n))
    v_hat, a_hat = np.empty(n), np.empty(n)
    for k in range(n):
        ctrl.step(x[k], a[k], 0.0)
        s = _sig(ctrl)
        v_hat[k], a_hat[k] = s["v_hat_m_s"], s["a_hat_m_s2"]
    settled = t > 4.0  # slowest pole: the 0.5 Hz acceleration crossover, tau = 0.32 s
    np.testing.assert_allclose(v_hat[settled], amp * w * np.cos(w * t[settled]), rtol=0, atol=5e-3 * amp * w)
    np.testing.assert_allclose(a_hat[settled], a[settled], rtol=0, atol=5e-3 * amp * w * w)


def test_blend_rejects_accelerometer_offset():
    """A constant accelerometer offset must not integrate into a growing velocity."""
    ctrl = build_controller("tvc-paper", DT, params=_params())
    n = 8000
    ctrl.load(np.zeros(n))
    for _ in range(n):
        ctrl.step(0.0, 0.1, 0.0)
    wv = 2 * math.pi * PARAMS.blend.velocity_crossover_hz
    s = _sig(ctrl)
    assert s["v_hat_m_s"] == pytest.approx(0.1 / wv, rel=1e-3)  # 1/(s + w_v) at DC
    assert abs(s["a_hat_m_s2"]) < 1e-4                            # the 0.5 Hz high-pass removes it


# -- MRAC: reference model and Lyapunov weight ----------------------------------------------

def test_reference_model_is_the_tied_down_table():
    m = PARAMS.mrac
    A_m, B_m = reference_model(PLANT, m.reference_centring_hz, m.reference_centring_damping)
    assert np.all(np.linalg.eigvals(A_m).real < 0)
    w_m = 2 * math.pi * m.reference_centring_hz
    m_t, m_s = PLANT.table.mass_kg, PLANT.specimen.reference_mass_kg
    assert m_s == 6.0  # the paper's 1/1000 of the table mass
    k_s, c_s = specimen_stiffness_damping(m_s, PLANT.specimen.natural_freq_hz, PLANT.specimen.damping_ratio)
    A_ref, B_ref = table_state_space(m_t, m_s, m_t * w_m**2, k_s, c_s, c=2 * m.reference_centring_damping * w_m * m_t)
    np.testing.assert_allclose(A_m, A_ref, rtol=1e-14)
    np.testing.assert_allclose(B_m, [0.0, 1.0, 0.0, -1.0], rtol=1e-14)  # u_m is an acceleration
    assert A_m[1, 0] == pytest.approx(-w_m**2) and A_m[1, 1] == pytest.approx(-2 * m.reference_centring_damping * w_m)


def _lyapunov_by_kronecker(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    n = A.shape[0]
    eye = np.eye(n)
    # vec(A^T P + P A) = (I kron A^T + A^T kron I) vec(P), column-major vec.
    L = np.kron(eye, A.T) + np.kron(A.T, eye)
    return np.linalg.solve(L, -Q.flatten(order="F")).reshape((n, n), order="F")


def test_lyapunov_weight_solves_eq_20():
    m = PARAMS.mrac
    A_m, B_m = reference_model(PLANT, m.reference_centring_hz, m.reference_centring_damping)
    q = np.array([m.q_displacement, m.q_velocity, m.q_specimen, m.q_specimen])
    P, row = lyapunov_weight(A_m, B_m, q)
    Q = np.diag(q)
    residual = A_m.T @ P + P @ A_m + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(Q))
    np.testing.assert_allclose(P, P.T, rtol=1e-9, atol=1e-12 * np.abs(P).max())
    assert np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > 0)
    P_ref = _lyapunov_by_kronecker(A_m, Q)
    np.testing.assert_allclose(P, P_ref, rtol=1e-6, atol=1e-9 * np.abs(P_ref).max())
    b = B_m @ P_ref @ C_OUT.T
    np.testing.assert_allclose(row, b / np.linalg.norm(b), rtol=1e-6)
    assert np.linalg.norm(row) == pytest.approx(1.0)


def test_lyapunov_weight_refuses_a_non_hurwitz_model():
    """The bare table with only its centring spring (ERRATA): no positive-definite P exists."""
    from controller.base import ControllerError

    A, B = table_state_space(PLANT.table.mass_kg, 0.0, PLANT.table.centring_stiffness_n_m, 0.0, 0.0)
    with pytest.raises(ControllerError, match="Hurwitz"):
        lyapunov_weight(A, B * PLANT.table.mass_kg, np.ones(4))


# -- MRAC: the discretised adaptive law (Eq. 23) ---------------------------------------------

def _row() -> np.ndarray:
    m = PARAMS.mrac
    A_m, B_m = reference_model(PLANT, m.reference_centring_hz, m.reference_centring_damping)
    P = _lyapunov_by_kronecker(A_m, np.diag([m.q_displacement, m.q_velocity, m.q_specimen, m.q_specimen]))
    b = B_m @ P @ C_OUT.T
    return b / np.linalg.norm(b)


def _hand_update(gains, kp1, kp2, ku, e1, e2, x, v, u_m, dz=0.0):
    """One sample of K_p' = -G_p B^T P C^T e_y y^T and K_u' = G_u B^T P C^T e_y u_m (Eq. 23),
    normalised, with sigma-modification towards the initial gains, forward Euler over dt."""
    m = PARAMS.mrac
    b1, b2 = _row()
    eps = b1 * e1 + b2 * e2
    eps = 0.0 if abs(eps) <= dz else eps - math.copysign(dz, eps)
    nrm = 1 + (u_m / m.normalisation_acc_m_s2)**2 + (x / m.normalisation_disp_m)**2 + (v / m.normalisation_vel_m_s)**2
    g = eps / nrm
    s = gains.sigma
    return (kp1 + DT * (-gains.gamma_p_disp * g * x - s * (kp1 - gains.kp0_disp)),
            kp2 + DT * (-gains.gamma_p_vel * g * v - s * (kp2 - gains.kp0_vel)),
            ku + DT * (gains.gamma_u * g * u_m - s * (ku - gains.ku0)))


def test_adaptive_law_two_steps_by_hand():
    ctrl = build_controller("mrac+tvc", DT, params=_params())
    ctrl.load(np.array([0.7, -0.3, 0.5]))
    assert ctrl.adaptive_gains == (GAINS.kp0_disp, GAINS.kp0_vel, GAINS.ku0)
    # Step 1: reference model at rest, table 2 mm ahead of it, accelerometer at 0 (v_hat = 0).
    ctrl.step(0.002, 0.0, 0.0)
    s1 = _sig(ctrl)
    assert s1["v_hat_m_s"] == 0.0 and s1["e_disp_m"] == -0.002 and s1["e_vel_m_s"] == 0.0
    k1 = _hand_update(GAINS, GAINS.kp0_disp, GAINS.kp0_vel, GAINS.ku0, -0.002, 0.0, 0.002, 0.0, 0.7)
    np.testing.assert_allclose(ctrl.adaptive_gains, k1, rtol=1e-12)
    # Signs: the table is ahead of the model, so the stiffness feedback grows, the feedforward shrinks.
    assert k1[0] > GAINS.kp0_disp and k1[2] < GAINS.ku0 and k1[1] == GAINS.kp0_vel
    # Eq. 15 with the updated gains.
    assert s1["drive_m_s2"] == pytest.approx(-(k1[0] * 0.002 + k1[1] * 0.0) + k1[2] * 0.7, rel=1e-12)
    # Reference model after one ZOH sample of u_m = 0.7 (Eq. 11), computed here.
    m = PARAMS.mrac
    A_m, B_m = reference_model(PLANT, m.reference_centring_hz, m.reference_centring_damping)
    Ad, Bd, *_ = signal.cont2discrete((A_m, B_m[:, None], np.eye(4), np.zeros((4, 1))), DT, method="zoh")
    xm1 = Ad @ np.zeros(4) + Bd[:, 0] * 0.7
    assert s1["ym_disp_m"] == pytest.approx(xm1[0], rel=1e-9)
    assert s1["ym_vel_m_s"] == pytest.approx(xm1[1], rel=1e-9)
    # Step 2: every term of the law is active, the sigma term included (gains left K(0)).
    ctrl.step(0.0035, 0.4, 0.0)
    s2 = _sig(ctrl)
    v2 = s2["v_hat_m_s"]
    assert v2 != 0.0
    assert s2["e_disp_m"] == pytest.approx(xm1[0] - 0.0035, rel=1e-12)
    assert s2["e_vel_m_s"] == pytest.approx(xm1[1] - v2, rel=1e-12)
    k2 = _hand_update(GAINS, *k1, xm1[0] - 0.0035, xm1[1] - v2, 0.0035, v2, -0.3)
    np.testing.assert_allclose(ctrl.adaptive_gains, k2, rtol=1e-12)
    # The sigma term alone, isolated: the same step with sigma = 0 differs by -sigma (K - K0) dt.
    no_sigma = replace(GAINS, sigma=0.0)
    k2_ns = _hand_update(no_sigma, *k1, xm1[0] - 0.0035, xm1[1] - v2, 0.0035, v2, -0.3)
    np.testing.assert_allclose(np.subtract(k2, k2_ns),
                               [-DT * GAINS.sigma * (k1[0] - GAINS.kp0_disp), -DT * GAINS.sigma * (k1[1] - GAINS.kp0_vel),
                                -DT * GAINS.sigma * (k1[2] - GAINS.ku0)], rtol=1e-6, atol=1e-16)


def test_dead_zone():
    b1 = _row()[0]
    e1 = -0.002
    for dz, moves in ((abs(b1 * e1) * 1.5, False), (abs(b1 * e1) * 0.5, True)):
        ctrl = build_controller("mrac+tvc", DT, params=_params(replace(GAINS, sigma=0.0), dead_zone=dz))
        ctrl.load(np.array([0.7]))
        ctrl.step(-e1, 0.0, 0.0)
        expected = _hand_update(replace(GAINS, sigma=0.0), GAINS.kp0_disp, GAINS.kp0_vel, GAINS.ku0,
                                e1, 0.0, -e1, 0.0, 0.7, dz=dz)
        np.testing.assert_allclose(ctrl.adaptive_gains, expected, rtol=1e-12)
        assert (ctrl.adaptive_gains != (GAINS.kp0_disp, GAINS.kp0_vel, GAINS.ku0)) == moves


@pytest.mark.parametrize("table_ahead", [True, False])
def test_projection_bounds(table_ahead):
    m = PARAMS.mrac
    huge = replace(GAINS, gamma_p_disp=1e9, gamma_p_vel=1e9, gamma_u=1e9, sigma=0.0)
    ctrl = build_controller("mrac+tvc", DT, params=_params(huge))
    ctrl.load(np.full(50, 3.0))
    x = 0.05 if table_ahead else -0.05
    ctrl.step(x, 0.0, 0.0)
    kp1, kp2, ku = ctrl.adaptive_gains
    # One step of the huge rate lands on the box: K_u down when the table is ahead, up when
    # behind; K_p[0] up either way (e_y and y have opposite signs); K_p[1] untouched (v_hat = 0).
    assert ku == (m.ku_min if table_ahead else m.ku_max)
    (lo1, hi1), (lo2, hi2) = kp_box(PARAMS)
    assert kp1 == hi1 and kp2 == huge.kp0_vel
    for k in range(1, 50):
        ctrl.step(x * (1 + 10 * k * DT), 0.0, 0.0)  # the table runs away at 0.5 m/s: v_hat != 0
        kp1, kp2, ku = ctrl.adaptive_gains
        assert m.ku_min <= ku <= m.ku_max
        assert lo1 <= kp1 <= hi1 and lo2 <= kp2 <= hi2
    assert kp2 in (lo2, hi2)


def test_projection_box_keeps_the_outer_loop_stable():
    """The box's lower corner leaves the generator-plus-outer-loop polynomial Hurwitz, and the
    ideal gains of Eq. 17 (a generator turned into the reference model) lie inside it."""
    (lo1, hi1), (lo2, hi2) = kp_box(PARAMS)
    g = PARAMS.generator
    roots = np.roots([1.0, 2 * g.xi0 * g.omega0_rad_s + lo2, g.omega0_rad_s**2 + lo1])
    assert np.all(roots.real < 0)
    k1, k2 = ideal_kp(PARAMS)
    assert lo1 < k1 < hi1 and lo2 < k2 < hi2


def test_adaptation_pauses_while_the_command_saturates():
    gains = replace(GAINS, sigma=0.0)
    ctrl = build_controller("mrac+tvc", DT, params=_params(gains))
    ctrl.load(np.full(10, 0.5))
    lim = PARAMS.mrac.command_limit_v
    assert ctrl.step(-1.0, 0.0, 0.0) == lim     # adapts (the previous command, 0 V, was free)
    after_1 = ctrl.adaptive_gains
    assert after_1 != (gains.kp0_disp, gains.kp0_vel, gains.ku0)
    for _ in range(3):                           # the loop is open: a large error, no adaptation
        assert ctrl.step(-1.0, 0.0, 0.0) == lim
        assert ctrl.adaptive_gains == after_1
        assert abs(_sig(ctrl)["e_disp_m"]) > 0.9
    u = ctrl.step(-0.1, 0.0, 0.0)                # back inside the range; the pause decides on
    assert abs(u) < lim                          # the previous sample's command, still saturated
    assert ctrl.adaptive_gains == after_1
    ctrl.step(-0.1, 0.0, 0.0)
    assert ctrl.adaptive_gains != after_1


# -- MRAC: model matching with an ideal inner loop (Eq. 17) -----------------------------------

def _ideal_inner_loop(kp: tuple[float, float], ku: float, u_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run mrac+tvc with the table replaced by the generator itself: x := r_d, a := rddot_d.

    The measurement fed at step k is the generator state the kernel is about to use (r_d read
    after step k-1 is r_d(t_k)) and the generator acceleration of step k-1.  Adaptation is off
    (rates and sigma zero), so K_p and K_u stay at the given values.
    """
    gains = MRACGains(gamma_p_disp=0.0, gamma_p_vel=0.0, gamma_u=0.0, sigma=0.0,
                      kp0_disp=kp[0], kp0_vel=kp[1], ku0=ku)
    ctrl = build_controller("mrac+tvc", DT, params=_params(gains))
    ctrl.load(u_m)
    i_r, i_a, i_ym = NAMES.index("r_d_m"), NAMES.index("rddot_d_m_s2"), NAMES.index("ym_disp_m")
    buf = np.zeros(len(NAMES))
    r = np.empty(u_m.size)
    ym = np.empty(u_m.size)
    for k in range(u_m.size):
        ctrl.step(buf[i_r], buf[i_a], 0.0)
        ctrl.signals_into(buf)
        r[k], ym[k] = buf[i_r], buf[i_ym]
    assert ctrl.adaptive_gains == (kp[0], kp[1], ku)
    return r, ym


def test_model_matching_with_ideal_inner_loop():
    g, m = PARAMS.generator, PARAMS.mrac
    w0, xi0, kg = g.omega0_rad_s, g.xi0, g.gain
    w_m, z_m = 2 * math.pi * m.reference_centring_hz, m.reference_centring_damping
    kp_star = ((w_m**2 - w0**2) / kg, (2 * z_m * w_m - 2 * xi0 * w0) / kg)
    ku_star = 1.0 / kg
    n = 12_000
    t = np.arange(n) * DT
    taper = np.sin(np.pi * t / t[-1]) ** 2
    # Rich in low frequencies, where the 0.5 Hz generator high-pass distorts the displacement.
    u_m = taper * (0.8 * np.sin(2 * np.pi * 0.15 * t) + 0.6 * np.sin(2 * np.pi * 0.4 * t + 1.0)
                   + 0.5 * np.sin(2 * np.pi * 1.3 * t + 2.0) + 0.3 * np.sin(2 * np.pi * 4.0 * t))
    r, ym = _ideal_inner_loop(kp_star, ku_star, u_m)
    err_matched = np.sqrt(np.mean((r - ym) ** 2)) / np.max(np.abs(ym))
    r0, ym0 = _ideal_inner_loop((0.0, 0.0), 1.0, u_m)
    err_plain = np.sqrt(np.mean((r0 - ym0) ** 2)) / np.max(np.abs(ym0))
    np.testing.assert_array_equal(ym, ym0)     # the reference model does not depend on the gains
    assert err_matched < 0.01, err_matched
    assert err_plain > 0.2, err_plain


# -- preview and ref_scale ---------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["tvc-tuned", "mrac"])
def test_preview_reads_ahead(kind):
    n_prev = 7
    if kind == "tvc-tuned":
        params = replace(_params(), tvc_tuned=replace(PARAMS.tvc_paper, preview_s=n_prev * DT))
    else:
        gains = replace(GAINS, gamma_p_disp=0.0, gamma_p_vel=0.0, gamma_u=0.0, sigma=0.0,
                        kp0_disp=0.0, kp0_vel=0.0, ku0=1.0, preview_s=n_prev * DT)
        params = _params(gains)
    ctrl = build_controller(kind, DT, params=params)
    assert ctrl.preview_samples == n_prev
    desired = np.arange(1.0, 41.0)
    ctrl.load(desired)
    drives = []
    while not ctrl.done:
        ctrl.step(0.0, 0.0, 0.0)
        drives.append(_sig(ctrl)["drive_m_s2"])
    expected = np.concatenate([desired[n_prev:], np.zeros(n_prev)])
    np.testing.assert_array_equal(drives, expected)


def test_ref_scale_scales_the_desired_sample():
    ctrl = build_controller("tvc-paper", DT, params=_params())
    ctrl.load(np.array([2.0, 4.0]))
    ctrl.step(0.0, 0.0, 0.0, ref_scale=0.25)
    assert _sig(ctrl)["drive_m_s2"] == 0.5
    ctrl.step(0.0, 0.0, 0.0, ref_scale=1.0)
    assert _sig(ctrl)["drive_m_s2"] == 4.0
    assert ctrl.done
    ctrl.step(0.0, 0.0, 0.0)
    assert _sig(ctrl)["drive_m_s2"] == 0.0  # after the motion ends the desired value is 0


def test_mrac_alone_has_displacement_feedback_only():
    """'MRAC alone' (Figure 10): u = K_df (r_d - x), no velocity or acceleration terms."""
    k = PARAMS.mrac_alone.k_df
    ctrl = build_controller("mrac", DT, params=_params())
    rng = np.random.default_rng(9)
    n = 200
    ctrl.load(rng.normal(0, 1, n))
    for _ in range(n):
        x, a = rng.normal(0, 1e-3), rng.normal(0, 1)
        u = ctrl.step(x, a, 1e6)
        now = _sig(ctrl)
        assert u == pytest.approx(k * (now["r_d_m"] - x), rel=1e-12, abs=1e-15)


def test_zoh_matrix_exponential():
    """controller.controllers.zoh against scipy.signal.cont2discrete."""
    from controller.controllers import zoh

    m = PARAMS.mrac
    A_m, B_m = reference_model(PLANT, m.reference_centring_hz, m.reference_centring_damping)
    Ad, Bd = zoh(A_m, B_m, DT)
    Ad_ref, Bd_ref, *_ = signal.cont2discrete((A_m, B_m[:, None], np.eye(4), np.zeros((4, 1))), DT)
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Bd, Bd_ref[:, 0], rtol=1e-10, atol=1e-15)
    assert np.allclose(Ad, scipy.linalg.expm(A_m * DT))
