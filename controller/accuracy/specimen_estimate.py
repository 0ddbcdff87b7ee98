"""The specimen's stiffness and damping, estimated online from the table's own sensors.

The table's equation of motion (Eq. 6) gives the force the specimen puts on the table, and
with it the specimen's absolute acceleration, from the three signals every cycle reads:

    a_s = (A_p p_L - k x - m_t a) / m_s                       (Eqs. 5-6)

and the SDOF specimen (Eq. 5) relates a_s to its motion relative to the table, rho, whose
acceleration is a_s - a:

    a_s = -(theta_1 rho' + theta_2 rho),   theta = (c_s / m_s, k_s / m_s).

rho itself is never measured, so both sides are passed through one state-variable filter
Q(s) = w_l^2 / ((s + w_f)^2 (s + w_l)^2) (Young 1981; the standard way to fit a
continuous-time model without differentiating or integrating raw data):

    Q s^2 [a_s] = -theta_1 Q s [a_s - a] - theta_2 Q [a_s - a],

every filter proper; w_f removes the drift that integration would bring, w_l the sensor
noise.  theta follows by recursive least squares with exponential forgetting (memory
``memory_s``, long: the estimate of an unchanged specimen then carries little noise).  A
change is met by covariance resetting (Goodwin & Sin, "Adaptive Filtering, Prediction and
Control", 1984, Sec. 3.3): when the a-priori fit error carries more than ``detect_ratio`` of
the target's energy (and more than a noise floor), the covariance is reset to a wide prior
and the data since decide.  The filters still hold pre-change data for about
``detect_holdoff_s``, which biases that first estimate, so the covariance is reset a second
time when it has flushed; :attr:`SpecimenEstimator.settled` is False until the second
estimate has converged, and the feedforward keeps its last correction meanwhile.  The
relation is exact and the signals strong while the table moves, so a -40 % stiffness loss
is followed within about 0.3 s.  The estimate is held where the table is quiet (the regressor
carries too little power to tell theta apart) and kept inside bounds around the identified
value.

:func:`fit_specimen` is the batch form over a whole run (the identification run, with the
specimen mounted): the starting point theta_0.  :class:`SpecimenEstimator` is the online
form, one compiled call per sample, no allocation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import signal

from controller.accuracy.loop_model import LoopModel


def _filters(rate_hz: float, highpass_hz: float, lowpass_hz: float) -> np.ndarray:
    """(3, 2, 5) discrete coefficients of Q s^2, Q s and Q (bilinear, b then a, order 4)."""
    wf, wl = 2.0 * np.pi * highpass_hz, 2.0 * np.pi * lowpass_hz
    den = np.polymul(np.polymul([1.0, wf], [1.0, wf]), np.polymul([1.0, wl], [1.0, wl]))
    out = np.zeros((3, 2, 5))
    for i, num in enumerate(([1.0, 0.0, 0.0], [1.0, 0.0], [1.0])):
        b, a = signal.bilinear(np.polymul(num, [wl * wl]), den, rate_hz)
        out[i, 0, :] = np.pad(b, (5 - b.size, 0))
        out[i, 1, :] = a
    return out


@numba.njit(cache=True)
def _iir(coef, state, x):
    """One sample of a 4th-order direct-form-II-transposed filter; state (4,) updated."""
    b = coef[0]
    a = coef[1]
    y = b[0] * x + state[0]
    state[0] = b[1] * x - a[1] * y + state[1]
    state[1] = b[2] * x - a[2] * y + state[2]
    state[2] = b[3] * x - a[3] * y + state[3]
    state[3] = b[4] * x - a[4] * y
    return y


@numba.njit(cache=True)
def _regressors(coefs, states, a_s, rel_acc, scale, out):
    """Filtered target and scaled regressors of one sample: out = (y, phi_1, phi_2)."""
    out[0] = _iir(coefs[0], states[0], a_s)
    out[1] = -_iir(coefs[1], states[1], rel_acc) * scale[0]
    out[2] = -_iir(coefs[2], states[2], rel_acc) * scale[1]


@numba.njit(cache=True)
def _prior_error(reg, th):
    """The a-priori fit error y - phi . theta of this sample (before the update)."""
    return reg[0] - (reg[1] * th[0] + reg[2] * th[1])


@numba.njit(cache=True)
def _detect_change(reg, e, p, det, cfg):
    """Covariance resets when the specimen no longer fits (module docstring); ``e`` is the
    sample's a-priori fit error.

    det = [EMA of e^2, EMA of y^2, hold-off samples left, resets, second reset pending];
    cfg = [EMA weight, ratio threshold, min y^2, hold-off samples, reset covariance, e^2 floor].
    """
    y = reg[0]
    w = cfg[0]
    det[0] += w * (e * e - det[0])
    det[1] += w * (y * y - det[1])
    if det[2] > 0.0:
        det[2] -= 1.0
        if det[2] > 0.0 or det[4] == 0.0:
            return
        # The filters have flushed what they held from before the change: start again on
        # data of the changed specimen alone.
        det[4] = 0.0
    elif det[1] > cfg[2] and det[0] > cfg[1] * det[1] + cfg[5]:
        det[3] += 1.0
        det[4] = 1.0
    else:
        return
    p[0, 0] = cfg[4]
    p[1, 1] = cfg[4]
    p[0, 1] = 0.0
    p[1, 0] = 0.0
    det[2] = cfg[3]


@numba.njit(cache=True)
def _rls_step(th, p, reg, e, lam, min_power, p_max, lo, hi):
    """One forgetting-factor RLS update of the scaled theta (2,) with covariance p (2, 2);
    ``e`` is the sample's a-priori fit error."""
    f1 = reg[1]
    f2 = reg[2]
    if f1 * f1 + f2 * f2 < min_power:
        return                      # no excitation: hold the estimate, do not inflate p
    pf1 = p[0, 0] * f1 + p[0, 1] * f2
    pf2 = p[1, 0] * f1 + p[1, 1] * f2
    den = lam + f1 * pf1 + f2 * pf2
    g1 = pf1 / den
    g2 = pf2 / den
    th[0] += g1 * e
    th[1] += g2 * e
    p00 = (p[0, 0] - g1 * pf1) / lam
    p01 = (p[0, 1] - g1 * pf2) / lam
    p11 = (p[1, 1] - g2 * pf2) / lam
    tr = p00 + p11
    if tr > p_max:                  # bounded covariance: forgetting cannot wind it up
        k = p_max / tr
        p00 *= k
        p01 *= k
        p11 *= k
    p[0, 0] = p00
    p[0, 1] = p01
    p[1, 0] = p01
    p[1, 1] = p11
    for i in range(2):
        if th[i] < lo[i]:
            th[i] = lo[i]
        elif th[i] > hi[i]:
            th[i] = hi[i]


@dataclass(frozen=True)
class EstimatorSettings:
    highpass_hz: float
    lowpass_hz: float
    memory_s: float
    min_rms_m_s2: float          # the filtered relative acceleration below which theta is held
    freq_ratio_bounds: tuple[float, float]
    damping_bounds: tuple[float, float]
    detect_window_s: float       # change detection: EMA time constant of the fit error
    detect_ratio: float          # relative fit-error energy that means the specimen changed
    detect_min_rms_m_s2: float   # no detection below this filtered specimen acceleration
    detect_floor_m_s2: float     # fit error (RMS) that is noise, whatever the signal
    detect_holdoff_s: float      # time after a reset before the next
    reset_covariance: float      # scaled covariance after a reset (a weak prior)
    start_covariance: float      # scaled covariance of the identified theta_0 at the start
    settle_covariance: float     # trace below which an estimate after a reset is used


def _specimen_accel(model: LoopModel, disp_m, acc_m_s2, dp_pa):
    """(a_s, a_s - a) from the three sensor signals (module docstring)."""
    a_s = (model.piston_area_m2 * dp_pa - model.centring_stiffness_n_m * disp_m
           - model.table_mass_kg * acc_m_s2) / model.specimen_mass_kg
    return a_s, a_s - acc_m_s2


def fit_specimen(model: LoopModel, disp_m: np.ndarray, acc_m_s2: np.ndarray, dp_pa: np.ndarray,
                 rate_hz: float, settings: EstimatorSettings, skip_s: float = 1.0) -> np.ndarray:
    """theta = (c_s/m_s [1/s], k_s/m_s [1/s^2]) by least squares over a whole run."""
    if model.specimen_mass_kg <= 0.0:
        raise ValueError("no specimen mounted (mass 0 kg): there is no specimen to estimate")
    a_s, rel = _specimen_accel(model, np.asarray(disp_m, float), np.asarray(acc_m_s2, float),
                               np.asarray(dp_pa, float))
    co = _filters(rate_hz, settings.highpass_hz, settings.lowpass_hz)
    y = signal.lfilter(co[0, 0], co[0, 1], a_s)
    phi = -np.column_stack([signal.lfilter(co[1, 0], co[1, 1], rel), signal.lfilter(co[2, 0], co[2, 1], rel)])
    k0 = int(skip_s * rate_hz)
    theta, *_ = np.linalg.lstsq(phi[k0:], y[k0:], rcond=None)
    if not (theta[1] > 0.0 and theta[0] > 0.0 and np.all(np.isfinite(theta))):
        raise ValueError(f"the run does not show a specimen on the table (fitted c/m = {theta[0]:.3g} 1/s, "
                         f"k/m = {theta[1]:.3g} 1/s^2)")
    return theta


class SpecimenEstimator:
    """Online theta (module docstring), starting from ``theta0``; :meth:`update` per sample."""

    def __init__(self, model: LoopModel, theta0: np.ndarray, rate_hz: float, settings: EstimatorSettings):
        if model.specimen_mass_kg <= 0.0:
            raise ValueError("no specimen mounted (mass 0 kg): there is no specimen to track")
        self.model = model
        self.theta0 = np.asarray(theta0, dtype=float).copy()
        w0 = float(np.sqrt(self.theta0[1]))
        # Scaled so that both components of theta are about 1: the RLS is well conditioned.
        self._scale = np.array([w0, w0 * w0])
        r_lo, r_hi = settings.freq_ratio_bounds
        z_lo, z_hi = settings.damping_bounds
        self._lo = np.array([2.0 * z_lo * r_lo, r_lo * r_lo])
        self._hi = np.array([2.0 * z_hi * r_hi, r_hi * r_hi])
        self._coefs = _filters(rate_hz, settings.highpass_hz, settings.lowpass_hz)
        self._lam = 1.0 - 1.0 / (settings.memory_s * rate_hz)
        # Power threshold on the scaled regressor: its Q-filtered relative acceleration times w0^2.
        self._min_power = (settings.min_rms_m_s2) ** 2
        self._p_max = 10.0
        self._det_cfg = np.array([1.0 / (settings.detect_window_s * rate_hz), settings.detect_ratio,
                                  settings.detect_min_rms_m_s2 ** 2, round(settings.detect_holdoff_s * rate_hz),
                                  settings.reset_covariance, settings.detect_floor_m_s2 ** 2])
        self._det = np.zeros(5)
        self._start_covariance = settings.start_covariance
        self._settle_covariance = settings.settle_covariance
        self._states = np.zeros((3, 4))
        self._reg = np.zeros(3)
        self._th = np.zeros(2)
        self._p = np.zeros((2, 2))
        self.reset()

    def reset(self) -> None:
        self._states[:] = 0.0
        self._det[:] = 0.0
        self._th[:] = self.theta0 / self._scale
        self._p[:] = 0.0
        self._p[0, 0] = self._p[1, 1] = self._start_covariance

    @property
    def resets(self) -> int:
        """How many times a change of the specimen was detected since :meth:`reset`."""
        return int(self._det[3])

    @property
    def settled(self) -> bool:
        """True while the estimate may be used: no reset pending, covariance back below
        ``settle_covariance`` after the last one."""
        return self._det[4] == 0.0 and self._p[0, 0] + self._p[1, 1] < self._settle_covariance

    @property
    def theta(self) -> np.ndarray:
        """The current estimate (c_s/m_s [1/s], k_s/m_s [1/s^2])."""
        return self._th * self._scale

    def update(self, disp_m: float, acc_m_s2: float, dp_pa: float) -> None:
        a_s, rel = _specimen_accel(self.model, disp_m, acc_m_s2, dp_pa)
        _regressors(self._coefs, self._states, a_s, rel, self._scale, self._reg)
        e = _prior_error(self._reg, self._th)
        _detect_change(self._reg, e, self._p, self._det, self._det_cfg)
        _rls_step(self._th, self._p, self._reg, e, self._lam, self._min_power, self._p_max, self._lo, self._hi)
