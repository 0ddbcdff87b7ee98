"""Linear SDOF response to base acceleration and the 5 %-damped response spectrum.

The oscillator is  u'' + 2 zeta w u' + w^2 u = -a_g(t),  u the displacement relative to the base.
Between samples a_g is taken as linear (the usual reading of a digitised accelerogram); for that
input the response is known in closed form, which gives the exact two-step recurrence of
Nigam & Jennings (1969), "Calculation of response spectra from strong-motion earthquake
records", BSSA 59(2):909-922:

    [u, u']_{i+1} = A [u, u']_i + B [a_g,i, a_g,i+1]

It is exact for any dt (no stability or accuracy limit in w dt, unlike Newmark or central
differences), which matters because short periods are evaluated at the record's own dt.

The recurrence is linear and time-invariant, so it equals a second-order IIR filter acting on
a_g; :func:`sdof_response` runs it through ``scipy.signal.lfilter`` (compiled) instead of a
Python loop.  The oscillator starts at rest with a_g = 0 one sample before the record (the
record is preceded by rest and ramps linearly to its first sample).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter


def _nigam_jennings(w_rad_s: float, zeta: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A (2x2) and B (2x2) of the exact recurrence, for 0 <= zeta < 1 (Nigam & Jennings 1969, Eq. 9)."""
    if not 0.0 <= zeta < 1.0:
        raise ValueError(f"damping ratio must be in [0, 1), got {zeta}")
    wd = w_rad_s * np.sqrt(1.0 - zeta * zeta)
    e = np.exp(-zeta * w_rad_s * dt_s)
    s, c = np.sin(wd * dt_s), np.cos(wd * dt_s)
    zr = zeta / np.sqrt(1.0 - zeta * zeta)
    A = np.array([[e * (zr * s + c), e * s / wd],
                  [-w_rad_s / np.sqrt(1.0 - zeta * zeta) * e * s, e * (c - zr * s)]])
    w2, w3 = w_rad_s ** 2, w_rad_s ** 3
    k1 = (2.0 * zeta * zeta - 1.0) / (w2 * dt_s)
    k2 = 2.0 * zeta / (w3 * dt_s)
    ds = wd * s + zeta * w_rad_s * c  # d/dt of e^{-zeta w t} cos(wd t), up to sign, at dt
    cz = c - zr * s
    B = np.array([
        [e * ((k1 + zeta / w_rad_s) * s / wd + (k2 + 1.0 / w2) * c) - k2,
         -e * (k1 * s / wd + k2 * c) - 1.0 / w2 + k2],
        [e * ((k1 + zeta / w_rad_s) * cz - (k2 + 1.0 / w2) * ds) + 1.0 / (w2 * dt_s),
         -e * (k1 * cz - k2 * ds) - 1.0 / (w2 * dt_s)],
    ])
    return A, B


def sdof_response(acc_m_s2: np.ndarray, dt_s: float, freq_hz: float,
                  damping: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Relative displacement u [m] and velocity u' [m/s] of an SDOF under base acceleration.

    Exact for piecewise-linear a_g (module docstring).  The absolute acceleration of the mass
    is  -(2 zeta w u' + w^2 u).
    """
    a = np.asarray(acc_m_s2, dtype=float)
    w = 2.0 * np.pi * float(freq_hz)
    A, B = _nigam_jennings(w, float(damping), float(dt_s))
    # z-domain form of x_{k} = A x_{k-1} + Bp a_{k-1} + Bn a_k: X = (zI - A)^{-1} (Bp + Bn z) Ag.
    bp, bn = B[:, 0], B[:, 1]
    den = [1.0, -(A[0, 0] + A[1, 1]), A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]]
    num_u = [bn[0], bp[0] - A[1, 1] * bn[0] + A[0, 1] * bn[1], -A[1, 1] * bp[0] + A[0, 1] * bp[1]]
    num_v = [bn[1], A[1, 0] * bn[0] + bp[1] - A[0, 0] * bn[1], A[1, 0] * bp[0] - A[0, 0] * bp[1]]
    return lfilter(num_u, den, a), lfilter(num_v, den, a)


def response_spectrum(acc_m_s2: np.ndarray, dt_s: float, periods_s: np.ndarray,
                      damping: float = 0.05) -> np.ndarray:
    """Pseudo-spectral acceleration PSA(T) = w^2 max|u| [m/s^2] at each period in ``periods_s``.

    The 5 %-damped PSA is what design spectra (GB 50011-2010, ASCE 7, EC8) specify.  The peak is
    taken over the record's samples only (no free-vibration tail), the usual convention.
    """
    periods = np.atleast_1d(np.asarray(periods_s, dtype=float))
    if np.any(periods <= 0):
        raise ValueError("periods must be > 0 s")
    out = np.empty(periods.size)
    for i, T in enumerate(periods):
        u, _ = sdof_response(acc_m_s2, dt_s, 1.0 / T, damping)
        out[i] = (2.0 * np.pi / T) ** 2 * np.max(np.abs(u))
    return out
