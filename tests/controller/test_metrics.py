"""Tracking metrics against analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controller import metrics, motion
from controller.motion.preprocess import prepare

G = 9.80665
DT = 1e-3


def _sine(freq_hz=2.0, duration_s=10.0, phase_s=0.0):
    t = np.arange(int(round(duration_s / DT))) * DT
    return np.sin(2 * np.pi * freq_hz * (t - phase_s))


# -- time domain ---------------------------------------------------------------------------------

def test_nrms_of_a_pure_gain_error():
    d = np.random.default_rng(0).standard_normal(5000)
    g = 0.93
    expected = (1 - g) * np.sqrt(np.mean(d ** 2)) / np.max(np.abs(d)) * 100
    assert metrics.nrms_time_pct(d, g * d) == pytest.approx(expected, rel=1e-12)


def test_nrms_of_a_known_delay():
    # sin(wt) - sin(w(t - tau)) = 2 sin(w tau / 2) cos(wt - w tau / 2): RMS = sqrt(2) sin(w tau / 2).
    f, k = 2.0, 7                            # 7 ms delay, 20 whole cycles, peak sampled exactly
    d = _sine(f)
    m = _sine(f, phase_s=k * DT)
    expected = math.sqrt(2) * math.sin(2 * np.pi * f * k * DT / 2) * 100
    assert metrics.nrms_time_pct(d, m) == pytest.approx(expected, rel=1e-9)


def test_peak_error():
    d = np.random.default_rng(1).standard_normal(2000)
    assert metrics.peak_error_pct(d, 0.9 * d) == pytest.approx(10.0)
    m = d.copy()
    m[100] = 1.5 * np.max(np.abs(d))          # the peaks need not coincide
    assert metrics.peak_error_pct(d, m) == pytest.approx(50.0)


@pytest.mark.parametrize("d, m, match", [
    (np.ones(10), np.ones(9), "same length"),
    (np.ones(10), np.r_[np.ones(9), np.nan], "NaN"),
    (np.zeros(10), np.ones(10), "zero everywhere"),
])
def test_bad_inputs_are_refused(d, m, match):
    with pytest.raises(ValueError, match=match):
        metrics.nrms_time_pct(d, m)


# -- frequency domain ----------------------------------------------------------------------------

def _welch_in_band(x_g):
    # The documented settings: Hann, 4 s segments, 50 % overlap, 0.1-30 Hz.
    f, p = signal.welch(x_g, fs=1 / DT, window="hann", nperseg=4000, noverlap=2000)
    return p[(f >= 0.1) & (f <= 30.0)]


def test_freq_error_of_a_gain_error():
    d = np.random.default_rng(2).standard_normal(20_000) * 0.1 * G
    g = 0.9
    p_d = _welch_in_band(d / G)
    assert metrics.freq_error(d, d, DT) == 0.0
    # PSD(g d) = g^2 PSD(d), so the difference is (1 - g^2) PSD(d) at every bin.
    assert metrics.freq_error(d, g * d, DT) == pytest.approx((1 - g * g) * np.sqrt(np.mean(p_d ** 2)), rel=1e-12)
    assert metrics.freq_error_pct(d, g * d, DT) == pytest.approx(
        (1 - g * g) * np.sqrt(np.mean(p_d ** 2)) / p_d.max() * 100, rel=1e-12)


def test_freq_error_is_in_g2_per_hz():
    # White noise of RMS sigma [g] at 1 kHz has a flat one-sided PSD of 2 sigma^2 dt [g^2/Hz].
    sigma_g = 0.05
    d = sigma_g * G * np.random.default_rng(3).standard_normal(60_000)
    assert metrics.freq_error(d, np.zeros_like(d), DT) == pytest.approx(2 * sigma_g ** 2 * DT, rel=0.05)


def test_transfer_function_of_a_known_fir_filter():
    h = [0.5, 0.3, 0.2]
    d = np.random.default_rng(4).standard_normal(40_000)
    m = signal.lfilter(h, [1.0], d)
    f, H, coh = metrics.transfer_function(d, m, DT)
    _, H_true = signal.freqz(h, worN=f, fs=1 / DT)
    assert np.max(np.abs(H - H_true)) < 0.01
    assert np.min(coh[1:]) > 0.99


def test_transfer_function_of_a_delay_and_noise():
    # 200 s in 4 s segments: ~99 averages, so at coherence 0.96 the H1 scatter per bin is
    # sqrt((1 - c) / (2 * 99 * c)) = 1.4 %; the bounds below are about 5 of those.
    k = 5
    rng = np.random.default_rng(5)
    d = rng.standard_normal(200_000)
    m = np.r_[np.zeros(k), d[:-k]] + 0.2 * rng.standard_normal(d.size)   # independent noise on the output
    f, H, coh = metrics.transfer_function(d, m, DT)
    sel = (f > 0.5) & (f < 30.0)
    phase_err = np.angle(H[sel] * np.exp(2j * np.pi * f[sel] * k * DT))
    assert np.max(np.abs(phase_err)) < np.radians(5)
    assert np.max(np.abs(np.abs(H[sel]) - 1.0)) < 0.08   # H1 is not biased by output noise
    assert np.median(coh[sel]) == pytest.approx(1 / 1.04, abs=0.01)  # Sdd / (Sdd + Snn)


# -- convergence -----------------------------------------------------------------------------------

EPS_SS, EPS_0, TAU_S = 0.02, 0.4, 2.0


def _converging_pair(lead_s=0.0, tail_s=0.0, duration_s=30.0):
    """Desired 10 Hz sine of constant amplitude; relative error eps(t) = eps_ss + eps_0 e^(-t/tau).

    Quiet lead-in and tail (desired = 0) carry measurement noise only.
    """
    d = _sine(10.0, duration_s)
    t = np.arange(d.size) * DT
    m = d * (1.0 - (EPS_SS + EPS_0 * np.exp(-t / TAU_S)))
    rng = np.random.default_rng(6)
    lead, tail = int(lead_s / DT), int(tail_s / DT)
    d_all = np.r_[np.zeros(lead), d, np.zeros(tail)]
    m_all = np.r_[1e-3 * rng.standard_normal(lead), m, 1e-3 * rng.standard_normal(tail)]
    return d_all, m_all


def _analytic_convergence_s(window_s=2.0, factor=2.0):
    # With 20 cycles per window the window ratio is sqrt(mean over the window of eps^2).
    s = np.linspace(0.0, 40.0, 400_001)
    eps2 = (EPS_SS + EPS_0 * np.exp(-s / TAU_S)) ** 2
    c = np.r_[0.0, np.cumsum(0.5 * (eps2[1:] + eps2[:-1]) * np.diff(s))]
    n_w = int(round(window_s / (s[1] - s[0])))
    r = np.sqrt((c[n_w:] - c[:-n_w]) / window_s)
    threshold = factor * EPS_SS       # r_ss = eps_ss to 1e-4: the transient is gone by mid-record
    return s[np.argmax(r <= threshold)]


def test_convergence_time_of_a_decaying_transient():
    d, m = _converging_pair()
    expected = _analytic_convergence_s()
    assert 3.0 < expected < 8.0
    assert metrics.convergence_s(d, m, DT) == pytest.approx(expected, abs=0.1 + 1e-9)


def test_convergence_time_ignores_quiet_windows():
    d, m = _converging_pair(lead_s=3.0, tail_s=4.0)
    assert metrics.convergence_s(d, m, DT) == pytest.approx(3.0 + _analytic_convergence_s(), abs=0.1 + 1e-9)
    # A window is active with 1 % of the peak window energy (10 % RMS): 0.02 s of the motion.
    t, r = metrics.error_ratio_curve(d, m, DT)
    assert np.all(np.isnan(r[t < 1.0])) and np.all(np.isnan(r[t > 33.0]))
    assert np.all(np.isfinite(r[(t > 1.05) & (t < 32.95)]))


def test_an_error_that_never_settles_gives_nan():
    d = _sine(10.0, 20.0)
    t = np.arange(d.size) * DT
    m = d * (1.0 - 0.02 - 0.3 * (t > 19.0))   # a burst of error at the very end
    assert math.isnan(metrics.convergence_s(d, m, DT))


def _first_active_s(d, m, dt_s=DT):
    t, r = metrics.error_ratio_curve(d, m, dt_s)
    return t[np.isfinite(r)][0]


def test_perfect_tracking_converges_at_the_first_active_window():
    d = np.r_[np.zeros(5000), _sine(3.0, 10.0)]
    assert _first_active_s(d, d) == pytest.approx(3.0 + 0.02, abs=0.1)
    assert metrics.convergence_s(d, d.copy(), DT) == _first_active_s(d, d)


@pytest.mark.parametrize("name", motion.PAPER_MOTIONS)
def test_a_time_invariant_error_has_converged_from_the_start(request, name):
    # A 0.97 gain with a 3 ms delay never changes, so it should count as converged at once even
    # though its window ratio wanders with each record's frequency content.
    records_dir = request.getfixturevalue("shared_dir") if name in motion.RECORDED_MOTIONS else None
    p = prepare(motion.resolve(name, records_dir), 1000.0)
    d = p.acc_m_s2
    m = 0.97 * np.r_[np.zeros(3), d[:-3]]
    assert metrics.convergence_s(d, m, p.dt_s) - _first_active_s(d, m, p.dt_s) <= 1.5


def test_summarize_has_the_headline_metrics():
    d, m = _converging_pair()
    out = metrics.summarize(d, m, DT)
    assert set(out) == {"nrms_time_pct", "nrms_strong_pct", "nrms_truth_pct", "freq_error",
                        "peak_error_pct", "convergence_s"}
    assert out["nrms_time_pct"] == metrics.nrms_time_pct(d, m)
    assert out["convergence_s"] == metrics.convergence_s(d, m, DT)
    assert math.isnan(out["nrms_truth_pct"])            # no truth given
    assert all(isinstance(v, float) for v in out.values())
    truth = 0.5 * (d + m)
    assert metrics.summarize(d, m, DT, truth)["nrms_truth_pct"] == metrics.nrms_time_pct(d, truth)


def test_strong_motion_window_is_the_5_95_percent_arias_window():
    # Unit burst in the middle of a quiet record: energy fractions are exact sample counts.
    d = np.zeros(1000)
    d[300:700] = 1.0                       # cumulative energy reaches 5 % at 320, 95 % at 680
    i0, i1 = metrics.strong_motion_window(d)
    assert (i0, i1) == (319, 680)
    m = d.copy()
    m[:300] = 0.3                          # error outside the window only
    assert metrics.nrms_strong_pct(d, m) == 0.0
    assert metrics.nrms_time_pct(d, m) > 0.0
    m2 = d.copy()
    m2[400:500] = 0.0                      # error of 1 on 100 of the 361 window samples
    assert metrics.nrms_strong_pct(d, m2) == pytest.approx(100.0 * math.sqrt(100 / 361))


def test_json_safe_turns_nan_and_inf_into_null():
    import json
    out = json.dumps(metrics.json_safe({"a": math.nan, "b": [np.float64(math.inf), np.int64(3)],
                                        "c": np.array([1.0, math.nan]), "d": np.bool_(True)}),
                     allow_nan=False)
    assert json.loads(out) == {"a": None, "b": [None, 3], "c": [1.0, None], "d": True}
