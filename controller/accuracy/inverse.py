"""Single-pass compensation: a regularised inverse of the identified closed loop.

The motion is known before the test, so the drive can be computed ahead of time and the
filter need not be causal (it may advance the drive by the loop's delay).  With H the
identified response from drive to measured acceleration (:mod:`controller.accuracy.frf`):

* C_inv(f) = conj(H) / (|H|^2 + beta)  -- Tikhonov-regularised inverse: ~1/H where the loop
  has gain, -> 0 where it has none, largest 1/(2 sqrt(beta));
* |C| clipped to ``max_gain`` (phase kept);
* blended to 1 (no compensation) outside f_lo..f_hi and where the coherence is below
  ``min_coherence``, by raised-cosine weights w(f): C = w C_inv + (1 - w).

:func:`apply_filter` filters a signal with any C(f) by FFT, zero-padded on both sides.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.params import InverseParams


def band_weight(f_hz: np.ndarray, f_lo_hz: float, f_hi_hz: float, ratio: float) -> np.ndarray:
    """1 inside f_lo..f_hi, 0 below f_lo / ratio and above f_hi * ratio, raised cosine (in
    log frequency) between."""
    f = np.maximum(np.asarray(f_hz, dtype=float), 1e-12)
    lf, lr = np.log(f), np.log(ratio)

    def ramp(z):  # 0 for z <= 0, 1 for z >= 1
        z = np.clip(z, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(np.pi * z))

    return ramp((lf - np.log(f_lo_hz / ratio)) / lr) * ramp((np.log(f_hi_hz * ratio) - lf) / lr)


def regularised_inverse(h: np.ndarray, beta: float, max_gain: float) -> np.ndarray:
    """conj(H) / (|H|^2 + beta), magnitude clipped to ``max_gain``."""
    h = np.asarray(h, dtype=complex)
    c = np.conj(h) / (np.abs(h) ** 2 + beta)
    mag = np.abs(c)
    return np.where(mag > max_gain, c * (max_gain / np.maximum(mag, 1e-300)), c)


def trust_weight(frf: FrequencyResponse, params: InverseParams, f_hz: np.ndarray) -> np.ndarray:
    """w(f): 1 where H is used, 0 where it is not (outside the band, low coherence)."""
    w = band_weight(f_hz, params.f_lo_hz, params.f_hi_hz, params.blend_ratio)
    return w * (frf.coherence_at(f_hz) >= params.min_coherence)


def trusted_response(frf: FrequencyResponse, params: InverseParams,
                     outside: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """H(f) where it is trusted, blended to ``outside`` elsewhere."""

    def h_of_f(f_hz: np.ndarray) -> np.ndarray:
        w = trust_weight(frf, params, f_hz)
        return w * frf.at(f_hz) + (1.0 - w) * outside

    return h_of_f


def compensator(frf: FrequencyResponse, params: InverseParams,
                outside: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """C(f) of the module docstring, as a function of frequency [Hz].

    ``outside`` is what C blends to where H is not trusted: 1 for a drive (pass the motion
    unchanged), 0 for an iteration's correction (do not correct where the loop's phase is
    unknown: with C = 1 and a loop phase beyond 90 degrees the update would grow the error).
    """

    def c_of_f(f_hz: np.ndarray) -> np.ndarray:
        c_inv = regularised_inverse(frf.at(f_hz), params.regularisation, params.max_gain)
        w = trust_weight(frf, params, f_hz)
        return w * c_inv + (1.0 - w) * outside

    return c_of_f


def apply_filter(x: np.ndarray, c_of_f: Callable[[np.ndarray], np.ndarray], rate_hz: float,
                 pad_s: float) -> np.ndarray:
    """x filtered by C(f) (zero-padded FFT, non-causal); same length as x."""
    x = np.asarray(x, dtype=float)
    pad = int(round(pad_s * rate_hz))
    n = x.size + 2 * pad
    n_fft = 1 << int(np.ceil(np.log2(n)))
    buf = np.zeros(n_fft)
    buf[pad:pad + x.size] = x
    f = np.fft.rfftfreq(n_fft, 1.0 / rate_hz)
    y = np.fft.irfft(np.fft.rfft(buf) * c_of_f(f), n_fft)
    return y[pad:pad + x.size]


def compensate(desired_m_s2: np.ndarray, frf: FrequencyResponse, params: InverseParams) -> np.ndarray:
    """The drive that makes the identified loop reproduce ``desired_m_s2``: C applied to it."""
    return apply_filter(desired_m_s2, compensator(frf, params), frf.rate_hz, params.pad_s)
