"""Band-limited white noise: the characterisation signal of an identification run."""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from controller.motion.preprocess import cosine_taper


def band_limited_noise(f_lo_hz: float, f_hi_hz: float, rms_m_s2: float, duration_s: float,
                       rate_hz: float, taper_s: float, seed: int) -> np.ndarray:
    """Gaussian white acceleration [m/s^2], band-passed f_lo..f_hi, faded in and out.

    Zero-phase 4th-order Butterworth band-pass of white Gaussian noise (flat spectrum inside
    the band), scaled to ``rms_m_s2`` over its untapered part, with half-cosine fades of
    ``taper_s`` at both ends so the table starts and ends at rest.
    """
    n = int(round(duration_s * rate_hz))
    if n < 4 or not 0.0 < f_lo_hz < f_hi_hz < rate_hz / 2:
        raise ValueError(f"noise needs 0 < f_lo < f_hi < rate/2 and a duration, got "
                         f"{f_lo_hz:g}-{f_hi_hz:g} Hz at {rate_hz:g} Hz for {duration_s:g} s")
    rng = np.random.default_rng(seed)
    pad = int(round(10.0 / f_lo_hz * rate_hz))  # room for the filter's low-frequency transient
    w = rng.standard_normal(n + 2 * pad)
    sos = butter(4, [f_lo_hz, f_hi_hz], btype="bandpass", fs=rate_hz, output="sos")
    x = sosfiltfilt(sos, w)[pad:pad + n]
    x *= rms_m_s2 / np.sqrt(np.mean(x * x))
    return cosine_taper(x, 1.0 / rate_hz, taper_s)
