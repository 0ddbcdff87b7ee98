"""Specimen-tracking feedforward: the fixed inverse, corrected online for a changing specimen.

A fixed inverse (:mod:`controller.accuracy.inverse`) cancels the loop identified before the
test.  When the specimen changes during it (damage, yielding) the loop moves.  A filter that
learns the change from the tracking error (filtered-x NLMS, this feedforward's first
version) is too slow for it: the change is narrow-band, at the specimen's few hertz, and the
error reaches the update a loop lag late, which bounds the step size (README, "Damage").
This one learns the specimen instead, whose model has two numbers:

1. :class:`controller.accuracy.specimen_estimate.SpecimenEstimator` follows theta = (c_s/m_s,
   k_s/m_s) from the table's own displacement, acceleration and Delta-P (Eqs. 5-6), from
   the value fitted to the identification run (:func:`fit_specimen`);
2. :mod:`controller.accuracy.loop_model` turns a change of theta into the drive's correction
   K = H_0 / H = 1 + (M - M_0) / (M_0 + P_a), through the rig's nominal actuator model;
3. every ``update_s`` the FIR of K - 1 is recomputed when theta has moved, and each drive
   sample is

       drive(j) = x(j) + sum_i g_i x(j - i + n_ahead),

   x the fixed inverse's drive, computed before the test.  While theta stays at theta_0
   the taps are zero and the drive is the fixed inverse's.

The drive sample a cycle computes is the one the inner controller reads in the same cycle
(``j = k + preview``), so a correction reaches the valve in the cycle the estimate moved.

Real-time note: ``step`` costs one estimator update and one ``n_taps`` dot product (a few
microseconds compiled); recomputing the taps is M(theta) and an inverse FFT of 2 ``n_taps``
points (about 0.1 ms on this machine, the rest of K is computed once) every ``update_s`` at
most: fine offline and in lockstep; in the live loop it would be a 0.1 ms spike in a cycle,
better on a helper thread (not built: the service does not run this feedforward).  A form
without the recomputation (a fixed FIR of m_s / (M_0 + P_a) after two biquads, D(theta) -
D(theta_0), retuned in place) was tried: it moves to the new correction only as its filters'
memories turn over, and gave 1.31 % on NAcc1's damage case against 1.01 % with the swap.
"""

from __future__ import annotations

import numba
import numpy as np

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.inverse import compensate
from controller.accuracy.loop_model import CorrectionFir, LoopModel
from controller.accuracy.params import InverseParams, TrackingParams
from controller.accuracy.specimen_estimate import EstimatorSettings, SpecimenEstimator
from controller.base import Controller, ControllerError


@numba.njit(cache=True)
def _corrected(x_pad, g, n_ahead, j):
    """x(j) + sum_i g_i x(j - i + n_ahead); x_pad is x with len(g) - n_ahead zeros in front
    and n_ahead behind, so x(m) is x_pad[m + len(g) - n_ahead]."""
    n_taps = g.shape[0]
    acc = x_pad[j + n_taps - n_ahead]
    base = j + n_taps
    for i in range(n_taps):
        acc += g[i] * x_pad[base - i]
    return acc


def estimator_settings(p: TrackingParams) -> EstimatorSettings:
    """The estimator's part of ``params.toml [tracking]``."""
    return EstimatorSettings(p.highpass_hz, p.lowpass_hz, p.memory_s, p.min_rms_m_s2,
                             (p.freq_ratio_min, p.freq_ratio_max), (p.damping_min, p.damping_max),
                             p.detect_window_s, p.detect_ratio, p.detect_min_rms_m_s2, p.detect_floor_m_s2,
                             p.detect_holdoff_s, p.reset_covariance, p.start_covariance, p.settle_covariance)


class SpecimenTrackingFeedforward(Controller):
    """Any two-loop controller with the specimen-tracking drive in front (module docstring).

    ``model`` is the loop's two-port model with the specimen's mass; ``theta0`` the specimen
    fitted to the identification run of ``frf``.  The inner controller is loaded with a zero
    motion whose buffer this wrapper fills, one sample per cycle: the sample the inner
    controller reads in that cycle (``j = k + preview``).
    """

    def __init__(self, inner: Controller, frf: FrequencyResponse, inverse: InverseParams,
                 params: TrackingParams, model: LoopModel, theta0: np.ndarray):
        super().__init__(inner.kind, inner.dt_s, inner.command_limit_v)
        self.inner = inner
        self.SIGNALS = inner.SIGNALS
        if abs(frf.rate_hz * inner.dt_s - 1.0) > 1e-9:
            raise ControllerError(f"the response was identified at {frf.rate_hz:g} Hz, the controller runs at "
                                  f"{1.0 / inner.dt_s:g} Hz")
        self.frf = frf
        self.inverse = inverse
        self.params = params
        self.model = model
        self.estimator = SpecimenEstimator(model, theta0, 1.0 / inner.dt_s, estimator_settings(params))
        self._fir = CorrectionFir(model, self.estimator.theta0, 1.0 / inner.dt_s, params.taps, params.ahead,
                                  inverse.f_lo_hz, inverse.f_hi_hz, inverse.blend_ratio)
        self._g = np.zeros(params.taps)
        self._update_every = max(1, int(round(params.update_s / inner.dt_s)))
        self._theta_used = self.estimator.theta0.copy()
        #: (t_s, c_s/m_s, k_s/m_s) of every retune: when the correction changed, and to what.
        self.theta_log: list[tuple[float, float, float]] = []

    def load(self, desired_acc_m_s2: np.ndarray) -> None:
        Controller.load(self, desired_acc_m_s2)
        n_taps, ahead = self.params.taps, self.params.ahead
        self._x = compensate(self._desired, self.frf, self.inverse)
        self._x_pad = np.concatenate([np.zeros(n_taps - ahead), self._x, np.zeros(ahead)])
        self.inner.load(np.zeros(self._x.size))
        self._drive = self.inner._desired      # filled online, read by the inner controller
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        self._g[:] = 0.0
        self._theta_used = self.estimator.theta0.copy()
        self.theta_log = []
        self.k = 0
        if self.inner.n_samples:
            self.inner.reset()
            self._drive[:] = 0.0

    @property
    def drive_m_s2(self) -> np.ndarray:
        """The drive computed so far (the samples the inner controller has used)."""
        return self._drive

    def _retune(self) -> None:
        if not self.estimator.settled:
            return                  # after a detected change: keep the last correction until the estimate settles
        th = self.estimator.theta
        moved = np.abs(th - self._theta_used) / np.abs(self._theta_used)
        if np.max(moved) < self.params.retune_tolerance:
            return
        self._g[:] = self._fir.taps(th)
        self._theta_used = th.copy()
        self.theta_log.append((self.k * self.dt_s, float(th[0]), float(th[1])))

    def step(self, disp_m: float, acc_m_s2: float, dp_pa: float, ref_scale: float = 1.0) -> float:
        k = self.k
        self.estimator.update(disp_m, acc_m_s2, dp_pa)
        if k % self._update_every == 0:
            self._retune()
        j = self.inner.k + self.inner.preview_samples      # the sample inner.step reads now
        if j < self._x.size:
            self._drive[j] = _corrected(self._x_pad, self._g, self.params.ahead, j)
        self.k = k + 1
        return self.inner.step(disp_m, acc_m_s2, dp_pa, ref_scale)

    def _step(self, a_des_m_s2, disp_m, acc_m_s2, dp_pa):  # pragma: no cover - step is overridden
        raise NotImplementedError

    def signals_into(self, out: np.ndarray) -> None:
        self.inner.signals_into(out)
