"""Online adaptive feedforward: filtered-x NLMS on the drive, warm-started from the inverse.

A fixed inverse (:mod:`controller.accuracy.inverse`) is only as good as the identification;
when the specimen changes during a test (damage, yielding), the loop's response moves away
from it.  :class:`AdaptiveFeedforward` wraps any controller and computes its drive online,

    drive(n) = (C d)(n) + sum_i w_i d(n + L - i),   i = 0..N-1   (L taps of lookahead),

the single-pass inverse drive C d (computed before the test, exact) plus a FIR correction w
that starts at zero and adapts by normalised filtered-x LMS (Widrow & Stearns, "Adaptive
Signal Processing", 1985, Ch. 11; the filtered-x form of Morgan 1980).  Starting from the
inverse is the warm start: with w = 0 the drive is the fixed inverse's.  The inverse itself
is not put into the FIR because the loop's 0.15 Hz slow mode gives it an impulse response
of tens of seconds, which no affordable filter length holds.  The update:

    e(n) = d(n) - y(n),   x_f = H_id * d,   w_i += mu e(n) x_f(n + L - i) / (eps + |x_f|^2)

with H_id the identified closed loop; because d is known ahead, x_f is computed once, before
the test, by FFT.  The update converges as long as the true loop's phase stays within 90
degrees of H_id's at each frequency, which a stiffness change of the specimen respects away
from a narrow band around its old and new frequencies.

The per-sample work is one compiled function (:func:`_fxnlms_step`): O(N), no allocation.
"""

from __future__ import annotations

import numba
import numpy as np

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.inverse import apply_filter, band_weight, compensate, trusted_response
from controller.accuracy.params import AdaptiveParams, InverseParams
from controller.base import Controller


@numba.njit(cache=True)
def _fxnlms_step(w, d_pad, xf_pad, k, lookahead, mu, e, drive_at):
    """Update w with the error e of sample k, then return the drive of sample ``drive_at``.

    d_pad and xf_pad are the desired and filtered-x signals with N - 1 - L zeros in front
    and L + N zeros behind, so index j + off addresses sample j for every tap.
    """
    n_taps = w.shape[0]
    off = n_taps - 1 - lookahead
    if e != 0.0:
        base = k + lookahead + off
        power = 1e-12
        for i in range(n_taps):
            x = xf_pad[base - i]
            power += x * x
        g = mu * e / power
        for i in range(n_taps):
            w[i] += g * xf_pad[base - i]
    base = drive_at + lookahead + off
    acc = 0.0
    for i in range(n_taps):
        acc += w[i] * d_pad[base - i]
    return acc


class AdaptiveFeedforward(Controller):
    """Any controller with an adaptive feedforward drive in front of it (module docstring).

    ``step`` and ``signals_into`` are real-time safe after :meth:`load`.
    """

    def __init__(self, inner: Controller, frf: FrequencyResponse, inverse: InverseParams,
                 params: AdaptiveParams):
        super().__init__(inner.kind, inner.dt_s, inner.command_limit_v)
        self.inner = inner
        self.SIGNALS = inner.SIGNALS
        self.frf = frf
        self.inverse = inverse
        self.params = params
        self.w = np.zeros(params.taps)

    def load(self, desired_acc_m_s2: np.ndarray) -> None:
        super().load(desired_acc_m_s2)
        d = self._desired
        p = self.params
        front, back = p.taps - 1 - p.lookahead, p.lookahead + p.taps
        # The model is blended to 0 (not 1) where H is not trusted: the update then never acts
        # on frequencies whose loop phase is unknown, where it could be 90 degrees off and
        # make the filter diverge.
        h = trusted_response(self.frf, self.inverse, outside=0.0)
        p_ = self.params
        xf = apply_filter(d, lambda f: h(f) * band_weight(f, p_.f_lo_hz, p_.f_hi_hz, self.inverse.blend_ratio),
                          self.frf.rate_hz, self.inverse.pad_s)
        self._base = compensate(d, self.frf, self.inverse)
        self._d_pad = np.concatenate([np.zeros(front), d, np.zeros(back)])
        self._xf_pad = np.concatenate([np.zeros(front), xf, np.zeros(back)])
        self.inner.load(np.zeros(d.size))
        self._drive = self.inner._desired      # filled online, read by the inner controller
        self.reset()

    def reset(self) -> None:
        self.w[:] = 0.0
        self.k = 0
        if self.inner.n_samples:
            self.inner.reset()
            self._drive[:] = 0.0

    @property
    def drive_m_s2(self) -> np.ndarray:
        """The drive computed so far (the samples the inner controller has used)."""
        return self._drive

    def step(self, disp_m: float, acc_m_s2: float, dp_pa: float, ref_scale: float = 1.0) -> float:
        k = self.k
        n = self._desired.size
        e = (self._desired[k] - acc_m_s2) if (k < n and k > 0) else 0.0
        j = self.inner.k + self.inner.preview_samples
        if j < n:
            self._drive[j] = self._base[j] + _fxnlms_step(self.w, self._d_pad, self._xf_pad, min(k, n - 1),
                                          self.params.lookahead, self.params.step_size, e, j)
        self.k = k + 1
        return self.inner.step(disp_m, acc_m_s2, dp_pa, ref_scale)

    def _step(self, a_des_m_s2, disp_m, acc_m_s2, dp_pa):  # pragma: no cover - step is overridden
        raise NotImplementedError

    def signals_into(self, out: np.ndarray) -> None:
        self.inner.signals_into(out)
