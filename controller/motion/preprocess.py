"""What a laboratory does to a record before it drives a table with it.

Each step is a pure function; :func:`prepare` chains them with documented defaults.  The offline
campaign and the real-time service both call ``prepare(motion, rate_hz, scale)`` with the
defaults, so both drive the table with the same samples.

The pipeline of :func:`prepare`, in order, and why:

1. :func:`trim_arias` -- keep the strong-motion window, from 0.05 % to 99.5 % of the Arias
   intensity, plus 1 s either side.  Long quiet codas (the Kobe AT2 runs 150 s, of which the last
   90 s stay below 0.008 g) cost simulation and table time and teach the controller nothing.
2. :func:`baseline_correct` -- subtract the least-squares straight line from the acceleration,
   which removes the offset and linear drift of the digitised trace; an offset of 1 gal turns
   into metres of displacement within a minute.
3. :func:`cosine_taper` -- half-cosine ramps of 1 s at both ends, so the table starts from rest
   without a step in acceleration (the Hachinohe record starts mid-motion at -30 gal).
4. :func:`resample` -- to the control rate with ``scipy.signal.resample_poly``, exact for the
   rational ratios of practical rates (0.02 s -> 1 kHz is 20/1), with its anti-imaging filter.
5. :func:`band_limit` -- zero-phase 4th-order Butterworth band-pass, 0.1-30 Hz.  Below 0.1 Hz a
   record holds mostly drift and displacement the +/-250 mm stroke cannot follow; above
   30 Hz the valve (100 Hz, 2 ms delay) and the 14-23 Hz oil column cannot follow either, and
   what is left there is noise that the accelerometer loop would only amplify.  Zero phase
   keeps the timing of the peaks; the record is zero-padded before filtering (Boore & Bommer
   2005, "Processing of strong-motion accelerograms") so the acausal filter has room to act.
   The filtered motion is brought to rest in the displacement domain (C2-smooth 1 s ramps of
   the displacement), because cutting the pads off in the acceleration domain throws away the
   velocity the filter moved into them and makes the table drift (see :func:`band_limit`).
6. :func:`come_to_rest` -- a tiny smooth correction that makes the trapezoid-integrated velocity
   and displacement exactly zero at the end, so the table stops where it started.
7. scale, then zero padding (2 s at the end) so the loop holds the table at rest after the motion.

Done at the control rate (after step 4), steps 5-6 hold for the samples the loop will use.
On the paper's records this gives peak table displacements of 0.07-0.33 m (El Centro NS
0.10 m, as PEER's own processing of it; Northridge Sylmar 0.33 m, beyond the stroke at full
scale; see :mod:`controller.motion.feasibility`).

Velocity and displacement of a :class:`PreparedMotion` are the trapezoid integrals of its
acceleration from rest, the same integration :func:`come_to_rest` zeroes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.signal import butter, resample_poly, sosfiltfilt

from controller.motion.records import G_M_S2, GroundMotion, RecordError, SampledAcceleration


# -- the steps ---------------------------------------------------------------------------------

def integrate(acc_m_s2: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity [m/s] and displacement [m] from rest by the trapezoid rule."""
    vel = cumulative_trapezoid(acc_m_s2, dx=dt_s, initial=0.0)
    return vel, cumulative_trapezoid(vel, dx=dt_s, initial=0.0)


def baseline_correct(acc_m_s2: np.ndarray, dt_s: float, order: int = 1) -> np.ndarray:
    """Acceleration minus its least-squares polynomial of degree ``order`` in time.

    Order 0 removes the mean, order 1 (the default) the offset and a linear drift of the trace;
    both are digitisation and instrument artefacts that integrate to quadratic and cubic
    displacement drift.
    """
    a = np.asarray(acc_m_s2, dtype=float)
    t = np.arange(a.size) * dt_s
    # Polynomial.fit works on a scaled domain, so high orders stay well conditioned.
    fit = np.polynomial.Polynomial.fit(t, a, order)
    return a - fit(t)


def arias_intensity(acc_m_s2: np.ndarray, dt_s: float) -> np.ndarray:
    """Cumulative Arias intensity I_A(t) = pi / (2 g) * int_0^t a^2 dt [m/s]."""
    a = np.asarray(acc_m_s2, dtype=float)
    return math.pi / (2.0 * G_M_S2) * cumulative_trapezoid(a * a, dx=dt_s, initial=0.0)


def arias_window(acc_m_s2: np.ndarray, dt_s: float, lo: float = 0.0005, hi: float = 0.995) -> tuple[int, int]:
    """Sample indices (i_lo, i_hi) where I_A first reaches ``lo`` and ``hi`` of its final value."""
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(f"Arias fractions must satisfy 0 <= lo < hi <= 1, got {lo}, {hi}")
    cum = arias_intensity(acc_m_s2, dt_s)
    if not cum[-1] > 0.0:
        raise ValueError("record has no motion (zero Arias intensity)")
    frac = cum / cum[-1]
    return int(np.searchsorted(frac, lo)), int(np.searchsorted(frac, hi))


def trim_arias(acc_m_s2: np.ndarray, dt_s: float, lo: float = 0.0005, hi: float = 0.995,
               margin_s: float = 1.0) -> tuple[np.ndarray, float]:
    """The strong-motion window [t(lo) - margin, t(hi) + margin] (clipped to the record).

    Returns (acceleration of the window, its start time in the record [s]).
    """
    a = np.asarray(acc_m_s2, dtype=float)
    i_lo, i_hi = arias_window(a, dt_s, lo, hi)
    m = int(round(margin_s / dt_s))
    start, stop = max(0, i_lo - m), min(a.size, i_hi + m + 1)
    return a[start:stop].copy(), start * dt_s


def cosine_taper(acc_m_s2: np.ndarray, dt_s: float, taper_s: float = 1.0) -> np.ndarray:
    """Half-cosine ramps 0.5 (1 - cos(pi t / taper_s)) over ``taper_s`` at both ends.

    The first and the last sample become exactly zero and the acceleration's slope is zero
    there too, so the table starts and stops without a jerk.
    """
    a = np.array(acc_m_s2, dtype=float)
    n = int(round(taper_s / dt_s))
    if n < 1:
        return a
    if 2 * n > a.size:
        raise ValueError(f"record of {a.size * dt_s:g} s is too short for {taper_s:g} s tapers at both ends")
    ramp = 0.5 * (1.0 - np.cos(np.pi * np.arange(n) / n))
    a[:n] *= ramp
    a[-n:] *= ramp[::-1]
    return a


def _butter_sos(dt_s: float, band_hz: tuple[float | None, float | None], order: int) -> np.ndarray | None:
    """Second-order sections of the Butterworth band-pass (or high/low-pass if one edge is None)."""
    f_lo, f_hi = band_hz
    nyquist_hz = 0.5 / dt_s
    if f_hi is not None and not 0.0 < f_hi < nyquist_hz:
        raise ValueError(f"band-pass upper edge {f_hi} Hz must lie below the Nyquist frequency {nyquist_hz:g} Hz")
    if f_lo is not None and not 0.0 < f_lo < (f_hi if f_hi is not None else nyquist_hz):
        raise ValueError(f"band-pass lower edge {f_lo} Hz must be > 0 and below the upper edge")
    if f_lo is None and f_hi is None:
        return None
    if f_lo is not None and f_hi is not None:
        return butter(order, [f_lo, f_hi], btype="bandpass", fs=1.0 / dt_s, output="sos")
    if f_lo is not None:
        return butter(order, f_lo, btype="highpass", fs=1.0 / dt_s, output="sos")
    return butter(order, f_hi, btype="lowpass", fs=1.0 / dt_s, output="sos")


def _filter_padded(acc_m_s2: np.ndarray, dt_s: float, band_hz: tuple[float | None, float | None],
                   order: int) -> tuple[np.ndarray, int]:
    """Zero-phase filtered record with its zero pads kept, and the pad length in samples.

    Pads of total length 1.5 * order / f_c (Boore & Bommer 2005, Eq. 2), f_c the lower edge
    (or the upper one for a low-pass), give the acausal filter's transients room.
    """
    a = np.asarray(acc_m_s2, dtype=float)
    sos = _butter_sos(dt_s, band_hz, order)
    if sos is None:
        return a.copy(), 0
    f_c = band_hz[0] if band_hz[0] is not None else band_hz[1]
    n_pad = int(math.ceil(0.75 * order / f_c / dt_s))
    pad = np.zeros(n_pad)
    return sosfiltfilt(sos, np.concatenate([pad, a, pad]), padtype=None), n_pad


def _smooth_ramp(n: int) -> np.ndarray:
    """0 -> 1 over n samples as 6x^5 - 15x^4 + 10x^3: value, slope and curvature 0 at the start."""
    x = np.arange(n) / n
    return x ** 3 * (10.0 - 15.0 * x + 6.0 * x * x)


def band_limit(acc_m_s2: np.ndarray, dt_s: float, band_hz: tuple[float | None, float | None] = (0.1, 30.0),
               order: int = 4, ramp_s: float = 1.0) -> np.ndarray:
    """Band-pass a record and return the acceleration of a table that starts and ends at rest.

    The filter is a zero-phase Butterworth (``sosfiltfilt``) of ``order`` per pass; filtering
    forwards and backwards squares the magnitude response (-6 dB at the edges) and cancels the
    phase.  Either edge of ``band_hz`` may be None (high-pass or low-pass only).

    A high-pass filter moves part of every record into the zero pads: a long-period precursor
    and tail whose velocity and displacement are not zero where the record starts and ends.
    Cutting the pads off in the acceleration domain throws that state away, and integrating
    from rest then drifts: on the classic El Centro NS record, 0.58 m of displacement instead of
    0.10 m.  So here the displacement of the whole padded, filtered record is formed, cut to the
    record's window, brought to zero over ``ramp_s`` at both ends with a C2-smooth ramp, and
    differentiated twice (central differences) back to acceleration.
    """
    y, n_pad = _filter_padded(acc_m_s2, dt_s, band_hz, order)
    _, disp = integrate(y, dt_s)
    d = disp[n_pad:disp.size - n_pad].copy()
    n = min(int(round(ramp_s / dt_s)), d.size // 2)
    if n > 0:
        ramp = _smooth_ramp(n)
        d[:n] *= ramp
        d[-n:] *= ramp[::-1]
    d -= np.linspace(d[0], d[-1], d.size)  # exactly zero ends (a no-op with a ramp)
    acc = np.diff(d, 2, prepend=0.0, append=0.0) / (dt_s * dt_s)
    acc[0] = acc[-1] = 0.0  # the ramp's curvature is zero at both ends
    return acc


def resample(acc_m_s2: np.ndarray, dt_s: float, rate_hz: float) -> np.ndarray:
    """Resample to ``rate_hz`` with ``resample_poly`` (polyphase FIR, Kaiser window).

    The ratio rate_hz * dt_s must be a fraction p/q with p, q <= 1000 (exact to 1e-9), as it is
    for every practical pair (0.02 s -> 1000 Hz = 20/1, 0.005 s -> 1024 Hz = 128/25 ...).
    """
    a = np.asarray(acc_m_s2, dtype=float)
    ratio = rate_hz * dt_s
    frac = Fraction(ratio).limit_denominator(1000)
    # Beyond 1000 the polyphase filter grows to 10^5 taps and more: not a practical rate pair.
    if abs(float(frac) - ratio) > 1e-9 * ratio or frac.numerator > 1000:
        raise ValueError(f"cannot resample exactly from dt = {dt_s:g} s to {rate_hz:g} Hz "
                         f"(ratio {ratio:.12g} is not a simple fraction)")
    if frac == 1:
        return a.copy()
    return resample_poly(a, frac.numerator, frac.denominator)


def come_to_rest(acc_m_s2: np.ndarray, dt_s: float) -> np.ndarray:
    """Acceleration corrected so that the trapezoid velocity and displacement end at zero.

    Subtracts c1 w(t) + c2 w(t) (t - T/2)/T with w = sin^2(pi t / T), the two coefficients
    solved exactly from the end velocity and displacement.  The basis vanishes with its slope at
    both ends, so tapered ends stay tapered; after band-pass filtering the correction is a
    fraction of a milli-g, far below the motion.
    """
    a = np.asarray(acc_m_s2, dtype=float)
    n = a.size
    if n < 3:
        return a.copy()
    t = np.arange(n) * dt_s
    T = t[-1]
    w = np.sin(np.pi * t / T) ** 2
    w[0] = w[-1] = 0.0  # exactly, so the ends stay what they were
    basis = (w, w * (t - 0.5 * T) / T)

    def end_state(x: np.ndarray) -> np.ndarray:
        v, d = integrate(x, dt_s)
        return np.array([v[-1], d[-1]])

    M = np.column_stack([end_state(b) for b in basis])
    c = np.linalg.solve(M, end_state(a))
    return a - c[0] * basis[0] - c[1] * basis[1]


# -- the pipeline ------------------------------------------------------------------------------

@dataclass(frozen=True)
class PreparedMotion(SampledAcceleration):
    """A motion ready to drive the table: at the control rate, scaled, tapered, band-limited.

    Attributes:
        name: the source record's name.
        acc_m_s2: desired table acceleration [m/s^2] at 1/dt_s, read-only.
        dt_s: control period [s].
        scale: the amplitude scale applied to the record.
        provenance: the source record's provenance plus ``preprocessing`` (the settings used
            and the trimmed window).
        vel_m_s, disp_m: trapezoid integrals of acc_m_s2 from rest [m/s], [m] (derived, not
            constructor arguments).
    """

    name: str
    acc_m_s2: np.ndarray
    dt_s: float
    scale: float
    provenance: dict[str, Any] = field(default_factory=dict)
    vel_m_s: np.ndarray = field(init=False, repr=False)
    disp_m: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        a = np.array(self.acc_m_s2, dtype=float)
        if a.ndim != 1 or a.size < 2 or not np.all(np.isfinite(a)):
            raise RecordError(f"{self.name}: prepared acceleration must be a finite 1-D array of >= 2 samples")
        vel, disp = integrate(a, self.dt_s)
        for key, arr in (("acc_m_s2", a), ("vel_m_s", vel), ("disp_m", disp)):
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt_s

    @property
    def peak_vel_m_s(self) -> float:
        return float(np.max(np.abs(self.vel_m_s)))

    @property
    def peak_disp_m(self) -> float:
        return float(np.max(np.abs(self.disp_m)))


def prepare(motion: GroundMotion, rate_hz: float, scale: float = 1.0, *,
            arias_range: tuple[float, float] | None = (0.0005, 0.995), margin_s: float = 1.0,
            baseline_order: int | None = 1, taper_s: float = 1.0,
            band_hz: tuple[float | None, float | None] | None = (0.1, 30.0), filter_order: int = 4,
            rest_correction: bool = True, pre_pad_s: float = 0.0, post_pad_s: float = 2.0) -> PreparedMotion:
    """Turn a record into the desired table acceleration at ``rate_hz`` (module docstring).

    Args:
        motion: the record.
        rate_hz: control rate [Hz]; rate_hz * motion.dt_s must be a simple fraction.
        scale: amplitude scale factor (> 0) applied after processing.
        arias_range: Arias-intensity fractions bounding the kept window (None: keep all).
        margin_s: time kept before and after the Arias window [s].
        baseline_order: degree of the polynomial removed from the acceleration (None: skip).
        taper_s: length of each half-cosine end ramp [s] (0: none).
        band_hz: (f_lo, f_hi) of the zero-phase Butterworth band-pass (None: no filter).
        filter_order: Butterworth order of one pass.
        rest_correction: apply :func:`come_to_rest` (zero end velocity and displacement).
        pre_pad_s, post_pad_s: zeros added before and after the motion [s].
    """
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"control rate must be a finite rate_hz > 0, got {rate_hz!r}")
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a finite number > 0, got {scale!r}")
    if min(margin_s, taper_s, pre_pad_s, post_pad_s) < 0:
        raise ValueError("margin_s, taper_s, pre_pad_s and post_pad_s must be >= 0")
    dt_out = 1.0 / rate_hz
    a = np.asarray(motion.acc_m_s2, dtype=float)
    t_start = 0.0
    try:
        if arias_range is not None:
            a, t_start = trim_arias(a, motion.dt_s, *arias_range, margin_s=margin_s)
        if baseline_order is not None:
            a = baseline_correct(a, motion.dt_s, baseline_order)
        a = cosine_taper(a, motion.dt_s, taper_s)
        a = resample(a, motion.dt_s, rate_hz)
        if band_hz is not None:
            a = band_limit(a, dt_out, band_hz, filter_order, taper_s)
        if rest_correction:
            a = come_to_rest(a, dt_out)
    except ValueError as exc:
        raise RecordError(f"{motion.name}: cannot prepare: {exc}") from None
    a = np.concatenate([np.zeros(int(round(pre_pad_s / dt_out))), scale * a,
                        np.zeros(int(round(post_pad_s / dt_out)))])
    settings = {"rate_hz": rate_hz, "scale": scale, "arias_range": arias_range, "margin_s": margin_s,
                "baseline_order": baseline_order, "taper_s": taper_s, "band_hz": band_hz,
                "filter_order": filter_order, "rest_correction": rest_correction,
                "pre_pad_s": pre_pad_s, "post_pad_s": post_pad_s,
                "window_start_s": t_start, "source_dt_s": motion.dt_s,
                "source_duration_s": motion.duration_s}
    prov = {**motion.provenance, "source_name": motion.name, "preprocessing": settings}
    return PreparedMotion(name=motion.name, acc_m_s2=a, dt_s=dt_out, scale=float(scale), provenance=prov)
