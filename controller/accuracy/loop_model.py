"""How the closed loop's response moves when the specimen changes: a two-port model.

Split the loop at the table.  The actuator with its inner loop (valve, oil column, TVC) turns
the drive r into a force F = A_p p_L, and the motion it sees feeds back into that force:

    F = P_r(s) r - P_a(s) a                       (actuator side, Eqs. 1-4 and Figure 5B)
    F = M(s) a                                    (table side, Eqs. 5-6)

so the response from drive to table acceleration is H = P_r / (M + P_a).  The specimen lives
in the table's dynamic mass alone,

    M(s) = m_t + k / s^2 + m_s (theta_1 s + theta_2) / (s^2 + theta_1 s + theta_2),

with theta = (c_s / m_s, k_s / m_s) of the SDOF specimen (theta_2 = omega_s^2,
theta_1 = 2 zeta_s omega_s).  When the specimen changes from theta_0 to theta, P_r and P_a do
not, and the identified response H_0 becomes

    H = H_0 (M_0 + P_a) / (M + P_a),

so the drive that made H_0 reproduce the motion is corrected by K = H_0 / H = 1 + (M - M_0) /
(M_0 + P_a): nothing in it but the rig's nominal actuator model (``[actuator]`` of the rig
file) and the inner loop's gains, which are not the parts that changed.

P_a from the linearised Eqs. 1-4 behind the flow linearisation (which makes the orifice flow
k_q u whatever the load pressure), the valve's lag G_q(s) and delay, one control period of
computation plus half a period of zero-order hold, and the TVC feedback of Figure 5B
u = u_ff(r) - (K_df x + K_vf v + K_af a + K_pf p_L):

    P_a = A_p [k_q G (K_df / s^2 + K_vf / s + K_af) + A_p / s] / (C + s V_a / 4 beta + k_q G K_pf)

with C = K_c + C_tc the flow lost per pascal.  The MRAC's own correction of the reference is
left out: it acts slowly, and on the identified response, not on this change.  Checked against
the simulator: the ratio of the responses identified with the 7.5 t specimen before and after
a 40 % stiffness loss agrees with the prediction to within 9 % from 2 to 25 Hz, the worst
between the old and the new notch, at 4.5 Hz; 2 % or better below 3 and above 6 Hz
(``tests/controller/accuracy/test_accuracy_tracking.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.accuracy.inverse import band_weight
from controller.params import TVCGains
from drivers.rig import Rig, RigError


@dataclass(frozen=True)
class LoopModel:
    """The parts of the two-port model that a specimen change leaves alone (module docstring)."""

    table_mass_kg: float
    centring_stiffness_n_m: float
    specimen_mass_kg: float
    piston_area_m2: float
    flow_gain_m3_s_v: float
    valve_omega_rad_s: float
    valve_damping: float
    delay_s: float                 # the valve's transport delay plus 1.5 control periods
    compliance_m3_pa: float        # V_a / (4 beta)
    leakage_m3_s_pa: float
    k_df_v_m: float
    k_vf_v_m_s: float
    k_af_v_m_s2: float
    k_pf_v_pa: float

    @classmethod
    def from_rig(cls, rig: Rig, gains: TVCGains, specimen_mass_kg: float, dt_s: float) -> "LoopModel":
        act = rig.actuator
        if act is None:
            raise RigError(f"{rig.origin}: the specimen-tracking feedforward needs the nominal actuator "
                           f"model, section [actuator] (see drivers/rig.toml)")
        return cls(rig.table.mass_kg, rig.table.centring_stiffness_n_m, float(specimen_mass_kg),
                   rig.hydraulics.piston_area_m2, act.flow_gain_m3_s_v, 2.0 * np.pi * act.valve_natural_freq_hz,
                   act.valve_damping_ratio, act.valve_delay_s + 1.5 * dt_s,
                   act.chamber_volume_m3 / (4.0 * act.bulk_modulus_pa), act.leakage_m3_s_pa,
                   gains.k_df, gains.k_vf, gains.k_af, gains.k_pf_v_mpa * 1e-6)

    def actuator_admittance(self, f_hz: np.ndarray) -> np.ndarray:
        """P_a(j 2 pi f) [kg]: the force the actuator side loses per unit table acceleration."""
        s = 2j * np.pi * np.maximum(np.asarray(f_hz, dtype=float), 1e-3)
        w = self.valve_omega_rad_s
        g = w * w / (s * s + 2.0 * self.valve_damping * w * s + w * w) * np.exp(-s * self.delay_s)
        kq, ap = self.flow_gain_m3_s_v, self.piston_area_m2
        fb = self.k_df_v_m / (s * s) + self.k_vf_v_m_s / s + self.k_af_v_m_s2
        return ap * (kq * g * fb + ap / s) / (self.leakage_m3_s_pa + s * self.compliance_m3_pa
                                              + kq * g * self.k_pf_v_pa)

    def dynamic_mass(self, f_hz: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """M(j 2 pi f) [kg] of the table carrying the specimen theta = (c_s/m_s, k_s/m_s)."""
        s = 2j * np.pi * np.maximum(np.asarray(f_hz, dtype=float), 1e-3)
        t1, t2 = float(theta[0]), float(theta[1])
        return (self.table_mass_kg + self.centring_stiffness_n_m / (s * s)
                + self.specimen_mass_kg * (t1 * s + t2) / (s * s + t1 * s + t2))

    def correction(self, f_hz: np.ndarray, theta0: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """K - 1 = (M - M_0) / (M_0 + P_a): the relative drive change for specimen theta."""
        m0 = self.dynamic_mass(f_hz, theta0)
        return (self.dynamic_mass(f_hz, theta) - m0) / (m0 + self.actuator_admittance(f_hz))


class CorrectionFir:
    """FIR of K - 1 (:meth:`LoopModel.correction`), band-limited to f_lo..f_hi, as ``n_taps``
    taps of which the first ``n_ahead`` act on future samples: tap i multiplies
    x(j - i + n_ahead).

    K - 1 is causal (its poles are the changed loop's), so almost all of it lies in the
    causal taps; the few ahead carry the band limit's spread.  Everything but the changed
    specimen's M is computed once, here: :meth:`taps` evaluates M(theta) and one inverse FFT.
    """

    def __init__(self, model: LoopModel, theta0: np.ndarray, rate_hz: float, n_taps: int, n_ahead: int,
                 f_lo_hz: float, f_hi_hz: float, blend_ratio: float):
        self.model = model
        self.n_taps, self.n_ahead = int(n_taps), int(n_ahead)
        self._n_fft = 2 * self.n_taps
        self._f = np.fft.rfftfreq(self._n_fft, 1.0 / rate_hz)
        self._m0 = model.dynamic_mass(self._f, theta0)
        self._weight = (band_weight(self._f, f_lo_hz, f_hi_hz, blend_ratio)
                        / (self._m0 + model.actuator_admittance(self._f)))

    def taps(self, theta: np.ndarray) -> np.ndarray:
        k = (self.model.dynamic_mass(self._f, theta) - self._m0) * self._weight
        g = np.fft.irfft(k, self._n_fft)
        return np.concatenate([g[self._n_fft - self.n_ahead:], g[:self.n_taps - self.n_ahead]])


def correction_taps(model: LoopModel, theta0: np.ndarray, theta: np.ndarray, rate_hz: float,
                    n_taps: int, n_ahead: int, f_lo_hz: float, f_hi_hz: float, blend_ratio: float) -> np.ndarray:
    """The taps of :class:`CorrectionFir` for one specimen theta."""
    return CorrectionFir(model, theta0, rate_hz, n_taps, n_ahead, f_lo_hz, f_hi_hz, blend_ratio).taps(theta)
