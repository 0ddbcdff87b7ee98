"""Tracking metrics of a shaking-table run: desired vs measured table acceleration.

Pure numpy/scipy functions of two equally long, equally sampled acceleration histories
(``desired`` is the reference the controller was given, ``measured`` what the table did), in
m/s^2.  Each docstring gives the exact definition, and how it relates to Tsai et al. (2018):

* :func:`nrms_time_pct` -- Tables 2-3, "time domain RMS" column (a percentage, see ERRATA.md);
* :func:`nrms_strong_pct` -- the same over the strong-motion window only (5-95 % Arias
  intensity of the desired motion), so quiet lead-in and coda samples do not dilute the error;
* :func:`nrms_truth_pct` (in :func:`summarize`, when the true acceleration is given) -- the
  same against the noise-free table acceleration a simulator knows, free of sensor noise;
* :func:`freq_error` -- Tables 2-3, "frequency domain RMS (g^2/Hz)" column, whose definition
  the paper does not give; :func:`freq_error_pct` is the same normalised like the time column;
* :func:`peak_error_pct` -- error of the peak acceleration;
* :func:`transfer_function` -- Figure 7's comparison in the frequency domain (H1 estimate);
* :func:`error_ratio_curve` and :func:`convergence_s` -- Figure 10 (convergence of MRAC vs
  MRAC+TVC); the paper plots the error but does not define a convergence time.

Welch settings, shared by the spectral metrics so that they agree with each other: Hann window
of ``segment_s`` = 4 s (0.25 Hz resolution; shortened to the record if it is shorter), 50 %
overlap, mean removed per segment, one-sided density.  The evaluation band is 0.1-30 Hz, the
band :func:`controller.motion.prepare` limits the motions to.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

G_M_S2 = 9.80665
BAND_HZ = (0.1, 30.0)
SEGMENT_S = 4.0


def _pair(desired: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(desired, dtype=float)
    m = np.asarray(measured, dtype=float)
    if d.ndim != 1 or d.shape != m.shape or d.size < 2:
        raise ValueError(f"desired and measured must be 1-D arrays of the same length >= 2, "
                         f"got shapes {d.shape} and {m.shape}")
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(m))):
        raise ValueError("desired or measured acceleration holds NaN or infinite samples")
    if not np.max(np.abs(d)) > 0.0:
        raise ValueError("desired acceleration is zero everywhere; the metrics normalise by its peak")
    return d, m


def _check_dt(dt_s: float) -> float:
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"sample interval must be a finite dt_s > 0, got {dt_s!r}")
    return float(dt_s)


def nrms_time_pct(desired: np.ndarray, measured: np.ndarray) -> float:
    """Normalised RMS tracking error [%]: RMS(desired - measured) / max|desired| * 100.

    The RMS is over every sample given.  This is the "time domain RMS" of Tables 2-3: the paper
    normalises the RMS error by the peak absolute reference acceleration (ERRATA.md).
    """
    d, m = _pair(desired, measured)
    return float(np.sqrt(np.mean((d - m) ** 2)) / np.max(np.abs(d)) * 100.0)


def strong_motion_window(desired: np.ndarray, lo: float = 0.05, hi: float = 0.95) -> tuple[int, int]:
    """Sample range [i0, i1) between ``lo`` and ``hi`` of the cumulative Arias intensity.

    The Arias intensity is proportional to the running sum of desired^2 (the constant pi/2g and
    the sample interval cancel in the fractions), so the window is the one of the 5-95 %
    significant duration D_5-95 of earthquake engineering (Trifunac & Brady 1975).
    """
    d = np.asarray(desired, dtype=float)
    c = np.cumsum(d * d)
    if not c[-1] > 0.0:
        raise ValueError("desired acceleration is zero everywhere; it has no strong-motion window")
    c = c / c[-1]
    i0 = int(np.searchsorted(c, lo, side="left"))
    i1 = int(np.searchsorted(c, hi, side="left")) + 1
    return i0, max(i1, i0 + 2)


def nrms_strong_pct(desired: np.ndarray, measured: np.ndarray) -> float:
    """:func:`nrms_time_pct` over the 5-95 % Arias window of the desired motion only [%].

    The normaliser stays max|desired| of the whole record (the peak lies inside the window),
    so the two figures differ only by which samples the RMS averages.
    """
    d, m = _pair(desired, measured)
    i0, i1 = strong_motion_window(d)
    return float(np.sqrt(np.mean((d[i0:i1] - m[i0:i1]) ** 2)) / np.max(np.abs(d)) * 100.0)


def peak_error_pct(desired: np.ndarray, measured: np.ndarray) -> float:
    """Error of the peak [%]: | max|measured| - max|desired| | / max|desired| * 100.

    The peaks are compared wherever they occur (they need not be at the same sample).
    """
    d, m = _pair(desired, measured)
    pd, pm = np.max(np.abs(d)), np.max(np.abs(m))
    return float(abs(pm - pd) / pd * 100.0)


def _welch_kwargs(n: int, dt_s: float, segment_s: float) -> dict:
    nperseg = max(8, min(n, int(round(segment_s / dt_s))))
    return {"fs": 1.0 / dt_s, "window": "hann", "nperseg": nperseg, "noverlap": nperseg // 2,
            "detrend": "constant", "scaling": "density"}


def _psd_pair_g2_hz(desired: np.ndarray, measured: np.ndarray, dt_s: float, band_hz: tuple[float, float],
                    segment_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSDs [g^2/Hz] of desired and measured, restricted to the band's bins."""
    d, m = _pair(desired, measured)
    kw = _welch_kwargs(d.size, _check_dt(dt_s), segment_s)
    f, p_d = signal.welch(d / G_M_S2, **kw)
    _, p_m = signal.welch(m / G_M_S2, **kw)
    sel = (f >= band_hz[0]) & (f <= band_hz[1])
    if not np.any(sel):
        raise ValueError(f"no Welch frequency bin falls in {band_hz[0]:g}-{band_hz[1]:g} Hz "
                         f"(record of {d.size * dt_s:g} s at dt = {dt_s:g} s)")
    return p_d[sel], p_m[sel]


def freq_error(desired: np.ndarray, measured: np.ndarray, dt_s: float,
               band_hz: tuple[float, float] = BAND_HZ, segment_s: float = SEGMENT_S) -> float:
    """RMS of the PSD difference over the band [g^2/Hz].

    sqrt(mean_k (P_d(f_k) - P_m(f_k))^2) over the Welch bins f_k in ``band_hz`` (0.1-30 Hz),
    P the Welch PSDs (module docstring) of desired and measured acceleration in g.

    This is our reading of the "frequency domain RMS (g^2/Hz)" column of Tables 2-3: an RMS of
    a PSD difference, which has the column's unit; the paper gives no formula, band or Welch
    settings.  Its values (0.5-8.5) are far above what a g^2/Hz difference can be for these
    records (their prepared PSDs peak between 3e-4 and 2e-2 g^2/Hz), so the paper's column was
    most likely normalised as its time column was; :func:`freq_error_pct` gives that form.
    """
    p_d, p_m = _psd_pair_g2_hz(desired, measured, dt_s, band_hz, segment_s)
    return float(np.sqrt(np.mean((p_d - p_m) ** 2)))


def freq_error_pct(desired: np.ndarray, measured: np.ndarray, dt_s: float,
                   band_hz: tuple[float, float] = BAND_HZ, segment_s: float = SEGMENT_S) -> float:
    """:func:`freq_error` normalised by the peak of the desired PSD in the band [%].

    RMS_k(P_d - P_m) / max_k P_d * 100: the frequency-domain counterpart of
    :func:`nrms_time_pct` (RMS error over peak reference), offered for comparison with the
    magnitudes of the paper's frequency-domain column.
    """
    p_d, p_m = _psd_pair_g2_hz(desired, measured, dt_s, band_hz, segment_s)
    return float(np.sqrt(np.mean((p_d - p_m) ** 2)) / np.max(p_d) * 100.0)


def transfer_function(desired: np.ndarray, measured: np.ndarray, dt_s: float,
                      segment_s: float = SEGMENT_S) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H1 estimate of the desired -> measured transfer function, with coherence.

    H1(f) = P_dm(f) / P_dd(f) (cross spectrum over the desired auto-spectrum, Welch settings of
    the module docstring); it is unbiased by noise on the measured signal.  The coherence
    |P_dm|^2 / (P_dd P_mm) comes from the same spectra.  Returns (frequencies [Hz], complex H1,
    magnitude-squared coherence in [0, 1]).
    """
    d, m = _pair(desired, measured)
    kw = _welch_kwargs(d.size, _check_dt(dt_s), segment_s)
    f, p_dd = signal.welch(d, **kw)
    _, p_mm = signal.welch(m, **kw)
    _, p_dm = signal.csd(d, m, **kw)  # scipy: conj(D) * M, so P_dm / P_dd = M / D
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(p_dd > 0.0, p_dm / p_dd, np.nan + 0j)
        coh = np.where(p_dd * p_mm > 0.0, np.abs(p_dm) ** 2 / (p_dd * p_mm), 0.0)
    return f, h, np.clip(coh, 0.0, 1.0)


def error_ratio_curve(desired: np.ndarray, measured: np.ndarray, dt_s: float, window_s: float = 2.0,
                      hop_s: float = 0.1, active_fraction: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Sliding-window error ratio r(t) = RMS_w(desired - measured) / RMS_w(desired).

    Windows of ``window_s`` start every ``hop_s``; t is the start of each window, so r(t) is the
    ratio over [t, t + window_s).  A window is *active* when RMS_w(desired) is at least
    ``active_fraction`` of the largest window RMS of the desired motion; r is NaN elsewhere,
    because in quiet windows (the taper, the padding) the ratio measures noise over nothing.
    """
    d, m = _pair(desired, measured)
    dt = _check_dt(dt_s)
    w = max(1, int(round(window_s / dt)))
    hop = max(1, int(round(hop_s / dt)))
    if w > d.size:
        raise ValueError(f"record of {d.size * dt:g} s is shorter than the {window_s:g} s window")
    # Window sums of squares from cumulative sums: O(n) for any window length.
    c_d = np.concatenate([[0.0], np.cumsum(d * d)])
    c_e = np.concatenate([[0.0], np.cumsum((d - m) ** 2)])
    starts = np.arange(0, d.size - w + 1, hop)
    ss_d = np.maximum(c_d[starts + w] - c_d[starts], 0.0)
    ss_e = np.maximum(c_e[starts + w] - c_e[starts], 0.0)
    active = ss_d >= active_fraction ** 2 * ss_d.max()
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(active, np.sqrt(ss_e / ss_d), np.nan)
    return starts * dt, r


def convergence_s(desired: np.ndarray, measured: np.ndarray, dt_s: float, window_s: float = 2.0,
                  hop_s: float = 0.1, active_fraction: float = 0.1, factor: float = 2.0,
                  floor: float = 0.005) -> float:
    """Convergence time [s, from the first sample]: when the tracking error settles (Figure 10).

    With r(t) from :func:`error_ratio_curve` (2 s windows every 0.1 s, active windows only):

    * r_ss = median of r over the second half of the active windows (the settled error);
    * threshold = max(factor * r_ss, r_ss + floor) (2 x r_ss, but at least 0.5 % above it,
      so that a near-perfect run does not chase noise);
    * convergence time = the start t of the earliest active window such that r <= threshold in
      it and in every later active window.

    Why these numbers: even a time-invariant error makes r wander with the record's frequency
    content, because a phase lag costs more at high frequencies.  For a 0.97 gain with a 3 ms
    delay, which has converged from the start, 1 s windows, the final quarter and 1.5 x r_ss
    gave 23 s on El Centro and 33 s on Taft (their codas are poorer in high frequencies); the
    settings here give at most 1.4 s on all ten paper motions, and still find a decaying
    transient (tests/controller/test_metrics.py).

    Quiet windows are skipped, not counted as converged or unconverged.  With the motions of
    :func:`controller.motion.prepare` (no lead-in padding) t = 0 is the start of the motion.
    Returns NaN if even the last active window is above the threshold (the error never settled).
    """
    t, r = error_ratio_curve(desired, measured, dt_s, window_s, hop_s, active_fraction)
    idx = np.flatnonzero(np.isfinite(r))
    if idx.size < 8:
        raise ValueError(f"only {idx.size} active {window_s:g} s windows; the record is too short "
                         "or too quiet for a convergence time")
    ra = r[idx]
    r_ss = float(np.median(ra[idx.size // 2:]))
    threshold = max(factor * r_ss, r_ss + floor)
    above = np.flatnonzero(ra > threshold)
    if above.size == 0:
        return float(t[idx[0]])
    if above[-1] == idx.size - 1:
        return math.nan
    return float(t[idx[above[-1] + 1]])


def summarize(desired: np.ndarray, measured: np.ndarray, dt_s: float,
              truth: np.ndarray | None = None) -> dict[str, float]:
    """The headline metrics with their defaults: nrms_time_pct, nrms_strong_pct, freq_error,
    peak_error_pct, convergence_s, and nrms_truth_pct (see each function).

    ``truth`` is the noise-free table acceleration, which only a simulator knows;
    nrms_truth_pct is :func:`nrms_time_pct` of desired against it, and NaN without it.
    NaN marks a figure that does not exist; JSON writers turn it into null (:func:`json_safe`).
    """
    return {"nrms_time_pct": nrms_time_pct(desired, measured),
            "nrms_strong_pct": nrms_strong_pct(desired, measured),
            "nrms_truth_pct": math.nan if truth is None else nrms_time_pct(desired, truth),
            "freq_error": freq_error(desired, measured, dt_s),
            "peak_error_pct": peak_error_pct(desired, measured),
            "convergence_s": convergence_s(desired, measured, dt_s)}


def json_safe(obj):
    """``obj`` with NaN and infinities as None and numpy scalars as Python ones, for JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
