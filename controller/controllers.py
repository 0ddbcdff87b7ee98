"""The four controllers of the study, as plain objects over the compiled kernel.

* ``tvc-paper``: TVC (Figure 5) with the gains of Table 1 as reconstructed.
* ``tvc-tuned``: the same TVC with gains tuned by ``shaketable tune``.
* ``mrac+tvc``: Figure 4, MRAC (Eqs. 10-23) outside the ``tvc-paper`` TVC.
* ``mrac``: MRAC alone, around the minimal stabilising displacement loop (Figure 10).

Construction (off the real-time path) discretises the continuous models, solves the
Lyapunov equation (Eq. 20) and packs everything into the constants vector of
:mod:`controller.kernel`.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from controller import kernel as K
from controller.base import Controller, ControllerError
from controller.params import ControllerParams, MRACGains, TVCGains
from plant_sim.linear import specimen_stiffness_damping, table_state_space
from plant_sim.params import PlantParams

#: Smallest decay rate accepted for the reference model's slowest mode [rad/s].
HURWITZ_MARGIN_RAD_S = 1e-3

#: C of Eq. 12: the outputs are table displacement and velocity.
C_OUT = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (exact for inputs held over the sample)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = scipy.linalg.expm(M * dt_s)
    return E[:n, :n], E[:n, n]


def generator_matrices(omega0_rad_s: float, xi0: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 9 as a state space in [r_d, rdot_d] with input K_g u (d_0 = w0^2, v_0 = 2 xi0 w0)."""
    A = np.array([[0.0, 1.0], [-omega0_rad_s**2, -2.0 * xi0 * omega0_rad_s]])
    B = np.array([0.0, 1.0])
    return A, B


def reference_model(plant: PlantParams, centring_hz: float, centring_damping: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A_m, B_m of Eq. 11: the table with the 6 kg reference specimen (Eq. 8 as corrected).

    The bare table has only the centring spring k and no damping, so its A is not Hurwitz
    (ERRATA.md) and Eq. 20 would have no positive-definite solution.  The reference model
    therefore ties the table to ground with a weak virtual spring and damper
    (m_t w_m^2, 2 zeta_m w_m m_t) in place of k: A_m is then Hurwitz (a passive two-mass chain
    with damping on both masses).  The input u_m is the desired acceleration, entering as a
    force per table mass: B_m = [0, 1, 0, -1]^T.

    Because the inner TVC's generator (Eq. 9) high-passes its input at 0.5 Hz, the ideal gains
    of Eq. 17 are not zero: with the inner loop tracking r_d, K_p* = [w_m^2 - w0^2,
    2 zeta_m w_m - 2 xi0 w0] and K_u* = K_g^-1 turn the generator into the reference model.
    This is how the outer loop corrects the low-frequency distortion of TVC.
    """
    m_t = plant.table.mass_kg
    m_s = plant.specimen.reference_mass_kg
    k_s, c_s = specimen_stiffness_damping(m_s, plant.specimen.natural_freq_hz,
                                          plant.specimen.damping_ratio)
    w_m = 2.0 * math.pi * centring_hz
    A, B = table_state_space(m_t, m_s, k=m_t * w_m**2, k_s=k_s, c_s=c_s,
                             c=2.0 * centring_damping * w_m * m_t)
    return A, B * m_t


def lyapunov_weight(A_m: np.ndarray, B_m: np.ndarray, q_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P of Eq. 20 (A_m^T P + P A_m = -Q) and the row B_m^T P C^T used by Eq. 23 (unit length)."""
    eig = np.linalg.eigvals(A_m)
    # A margin, not just < 0: an eigenvalue at -1e-8 rad/s passes "< 0" but leaves P so
    # ill-conditioned that Eq. 23 adapts on rounding noise.
    if not np.all(eig.real < -HURWITZ_MARGIN_RAD_S):
        raise ControllerError(f"reference model is not Hurwitz with margin {HURWITZ_MARGIN_RAD_S} rad/s "
                              f"(eigenvalues {eig})")
    Q = np.diag(q_diag)
    P = scipy.linalg.solve_continuous_lyapunov(A_m.T, -Q)
    b = B_m @ P @ C_OUT.T
    # P scales with Q and the scale is absorbed by the rates Gamma of Eq. 23, so the row is
    # normalised to unit length: Gamma then multiplies an error in (m, m/s) directly.
    return P, b / np.linalg.norm(b)


def kp_box(params: ControllerParams) -> tuple[tuple[float, float], tuple[float, float]]:
    """Projection box ((lo, hi) for K_p[0] [1/s^2], (lo, hi) for K_p[1] [1/s]).

    With the inner loop tracking r_d, the outer loop (Eq. 15) turns the generator of Eq. 9
    into r'' + (2 xi0 w0 + K_p[1]) r' + (w0^2 + K_p[0]) r = K_g K_u u_m.  The lower bounds keep
    that stiffness and damping at least ``outer_loop_min_fraction`` of the reference model's
    (w_m^2, 2 zeta_m w_m), so no gain the adaptation reaches can destabilise the slow mode;
    the ideal K_p* of Eq. 17 lies inside the box.
    """
    g, m = params.generator, params.mrac
    w_m = 2.0 * math.pi * m.reference_centring_hz
    f = m.outer_loop_min_fraction
    lo1 = -g.omega0_rad_s**2 + f * w_m**2
    lo2 = -2.0 * g.xi0 * g.omega0_rad_s + f * 2.0 * m.reference_centring_damping * w_m
    return (lo1, m.kp_disp_max), (lo2, m.kp_vel_max)


def ideal_kp(params: ControllerParams) -> tuple[float, float]:
    """K_p* of Eq. 17 for an ideal inner loop: the generator becomes the reference model."""
    g, m = params.generator, params.mrac
    w_m = 2.0 * math.pi * m.reference_centring_hz
    return (w_m**2 - g.omega0_rad_s**2,
            2.0 * m.reference_centring_damping * w_m - 2.0 * g.xi0 * g.omega0_rad_s)


class TwoLoopController(Controller):
    """Figure 4 with the outer loop on or off; see module docstring for the four kinds."""

    SIGNALS = ("r_d_m", "rdot_d_m_s", "rddot_d_m_s2", "drive_m_s2", "valve_cmd_v", "v_hat_m_s",
               "a_hat_m_s2", "kp_disp_1_s2", "kp_vel_1_s", "ku", "e_disp_m", "e_vel_m_s",
               "ym_disp_m", "ym_vel_m_s")

    def __init__(self, kind: str, dt_s: float, params: ControllerParams, plant: PlantParams,
                 tvc: TVCGains, mrac: MRACGains | None):
        super().__init__(kind, dt_s, params.mrac.command_limit_v)
        # Delay compensation: the desired motion is known in advance, so the controller may
        # read it ahead by the loop's known delay (see Controller.step).
        preview_s = mrac.preview_s if mrac is not None else tvc.preview_s
        self.preview_samples = int(round(preview_s / dt_s))
        self.params = params
        self.tvc_gains = tvc
        self.mrac_gains = mrac
        self._c = self._pack(dt_s, params, plant, tvc, mrac)
        self._s = np.zeros(K.N_S)
        self.reset()
        # Compile (or load from cache) now, never inside the first real-time cycle.
        K.two_loop_step(np.zeros(K.N_S), self._c, 0.0, 0.0, 0.0, 0.0)

    @staticmethod
    def _pack(dt_s: float, p: ControllerParams, plant: PlantParams, tvc: TVCGains,
              mrac: MRACGains | None) -> np.ndarray:
        c = np.zeros(K.N_C)
        g = p.generator
        Ag, Bg = zoh(*generator_matrices(g.omega0_rad_s, g.xi0), dt_s)
        c[[K.C_GA00, K.C_GA01, K.C_GA10, K.C_GA11]] = Ag.ravel()
        c[[K.C_GB0, K.C_GB1]] = Bg
        c[K.C_W0SQ] = g.omega0_rad_s**2
        c[K.C_2XW] = 2.0 * g.xi0 * g.omega0_rad_s
        c[K.C_KG] = g.gain
        c[[K.C_KDR, K.C_KVR, K.C_KAR, K.C_KDF, K.C_KVF, K.C_KAF]] = (
            tvc.k_dr, tvc.k_vr, tvc.k_ar, tvc.k_df, tvc.k_vf, tvc.k_af)
        c[K.C_KPF] = tvc.k_pf_v_mpa * 1e-6
        two_t = 2.0 / dt_s
        wv = 2.0 * math.pi * p.blend.velocity_crossover_hz
        wa = 2.0 * math.pi * p.blend.acceleration_crossover_hz
        c[K.C_VB_A] = (two_t - wv) / (two_t + wv)
        c[K.C_VB_X] = wv * two_t / (two_t + wv)
        c[K.C_VB_U] = 1.0 / (two_t + wv)
        c[K.C_AB_A] = (two_t - wa) / (two_t + wa)
        c[K.C_AB_G] = two_t / (two_t + wa)
        c[K.C_AB_V] = wa * two_t / (two_t + wa)
        c[K.C_ULIM] = p.mrac.command_limit_v
        c[K.C_DT] = dt_s
        if mrac is not None:
            m = p.mrac
            A_m, B_m = reference_model(plant, m.reference_centring_hz, m.reference_centring_damping)
            _, b = lyapunov_weight(A_m, B_m, np.array([m.q_displacement, m.q_velocity,
                                                        m.q_specimen, m.q_specimen]))
            Ad, Bd = zoh(A_m, B_m, dt_s)
            c[K.C_MRAC] = 1.0
            c[K.C_AM:K.C_AM + 16] = Ad.ravel()
            c[K.C_BM:K.C_BM + 4] = Bd
            c[K.C_B1], c[K.C_B2] = b
            c[K.C_GP1], c[K.C_GP2], c[K.C_GU] = mrac.gamma_p_disp, mrac.gamma_p_vel, mrac.gamma_u
            c[K.C_SIGMA] = mrac.sigma
            c[K.C_KP01], c[K.C_KP02], c[K.C_KU0] = mrac.kp0_disp, mrac.kp0_vel, mrac.ku0
            c[K.C_KUMIN], c[K.C_KUMAX] = m.ku_min, m.ku_max
            (lo1, hi1), (lo2, hi2) = kp_box(p)
            c[K.C_KPMIN1], c[K.C_KPMAX1], c[K.C_KPMIN2], c[K.C_KPMAX2] = lo1, hi1, lo2, hi2
            if not (lo1 <= mrac.kp0_disp <= hi1 and lo2 <= mrac.kp0_vel <= hi2):
                raise ControllerError(f"initial K_p ({mrac.kp0_disp}, {mrac.kp0_vel}) outside the projection "
                                      f"box [{lo1:.4g}, {hi1:.4g}] x [{lo2:.4g}, {hi2:.4g}]")
            c[K.C_NA] = 1.0 / m.normalisation_acc_m_s2**2
            c[K.C_ND] = 1.0 / m.normalisation_disp_m**2
            c[K.C_NV] = 1.0 / m.normalisation_vel_m_s**2
            c[K.C_DZ] = m.dead_zone
            if not (m.ku_min <= mrac.ku0 <= m.ku_max):
                raise ControllerError(f"initial K_u {mrac.ku0} outside the projection box "
                                      f"[{m.ku_min}, {m.ku_max}]")
        return c

    @property
    def has_mrac(self) -> bool:
        return self._c[K.C_MRAC] != 0.0

    def reset(self) -> None:
        self._s[:] = 0.0
        if self.mrac_gains is not None:
            self._s[K.S_KP1] = self.mrac_gains.kp0_disp
            self._s[K.S_KP2] = self.mrac_gains.kp0_vel
            self._s[K.S_KU] = self.mrac_gains.ku0
        else:
            self._s[K.S_KU] = 1.0
        self.k = 0

    def _step(self, a_des_m_s2: float, disp_m: float, acc_m_s2: float, dp_pa: float) -> float:
        return K.two_loop_step(self._s, self._c, a_des_m_s2, disp_m, acc_m_s2, dp_pa)

    def signals_into(self, out: np.ndarray) -> None:
        K.copy_signals(self._s, out)

    @property
    def adaptive_gains(self) -> tuple[float, float, float]:
        """(K_p displacement [1/s^2], K_p velocity [1/s], K_u) now."""
        return float(self._s[K.S_KP1]), float(self._s[K.S_KP2]), float(self._s[K.S_KU])
