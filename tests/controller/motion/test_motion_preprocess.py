"""Preprocessing steps and the prepare() pipeline, against analytic signals."""

from __future__ import annotations

import numpy as np
import pytest

from controller import motion
from controller.motion.preprocess import (arias_window, band_limit, baseline_correct, come_to_rest,
                                          cosine_taper, integrate, prepare, resample, trim_arias)
from controller.motion.records import GroundMotion, RecordError


def _t(duration_s, dt_s):
    return np.arange(int(round(duration_s / dt_s))) * dt_s


# -- band limiting -------------------------------------------------------------------------------

def test_band_limit_leaves_an_in_band_sine_untouched():
    dt = 1e-3
    t = _t(30.0, dt)
    x = cosine_taper(np.sin(2 * np.pi * 2.0 * t), dt, 1.0)
    y = band_limit(x, dt, (0.1, 30.0))
    inner = (t > 3.0) & (t < 27.0)
    assert np.max(np.abs(y - x)[inner]) < 1e-3


@pytest.mark.parametrize("freq_hz, dt, duration_s, bound", [
    (60.0, 1e-3, 30.0, 0.01),    # Butterworth 4 each way: (30/60)^8 = 0.004
    (0.03, 1e-2, 400.0, 1e-3),   # (0.03/0.1)^8 = 7e-5
])
def test_band_limit_removes_out_of_band_sines(freq_hz, dt, duration_s, bound):
    t = _t(duration_s, dt)
    y = band_limit(np.sin(2 * np.pi * freq_hz * t), dt, (0.1, 30.0))
    inner = (t > 0.2 * duration_s) & (t < 0.8 * duration_s)
    assert np.max(np.abs(y[inner])) < bound


def test_band_limit_output_starts_and_ends_at_rest():
    dt = 1e-3
    rng = np.random.default_rng(1)
    y = band_limit(rng.standard_normal(20_000), dt, (0.1, 30.0))
    v, d = integrate(y, dt)
    assert y[0] == 0.0 and y[-1] == 0.0
    scale = np.max(np.abs(d))
    assert abs(d[0]) <= 1e-12 and abs(d[-1]) <= 1e-3 * scale and abs(v[-1]) <= 1e-3 * np.max(np.abs(v))


def test_band_limit_rejects_an_edge_above_nyquist():
    with pytest.raises(ValueError, match="Nyquist"):
        band_limit(np.zeros(1000), 0.02, (0.1, 30.0))


# -- baseline correction -------------------------------------------------------------------------

def test_baseline_correction_removes_linear_drift():
    # cos over whole cycles is orthogonal to 1 and t, so least squares recovers it exactly.
    dt = 0.01
    t = np.arange(2001) * dt  # 20 s = 30 cycles of 1.5 Hz
    clean = np.cos(2 * np.pi * 1.5 * t)
    drifting = clean + 0.05 + 0.01 * t
    fixed = baseline_correct(drifting, dt, order=1)
    assert np.max(np.abs(fixed - clean)) < 2e-3
    v_bad, _ = integrate(drifting, dt)
    v_fixed, _ = integrate(fixed, dt)
    assert abs(v_bad[-1]) > 2.9           # the drift integrates to 0.05*20 + 0.01*200 = 3 m/s
    assert abs(v_fixed[-1]) < 0.01


def test_baseline_correction_of_higher_order():
    dt = 0.01
    t = np.arange(2001) * dt
    clean = np.cos(2 * np.pi * 1.5 * t)
    fixed = baseline_correct(clean - 0.02 + 0.004 * t - 3e-4 * t * t, dt, order=2)
    assert np.max(np.abs(fixed - clean)) < 5e-3


# -- resampling, taper, trim, rest -----------------------------------------------------------------

def test_resample_preserves_a_sine():
    dt = 0.02
    t = _t(20.0, dt)
    y = resample(np.sin(2 * np.pi * 3.0 * t + 0.3), dt, 1000.0)
    assert y.size == 20 * t.size
    t_out = np.arange(y.size) * 1e-3
    inner = (t_out > 2.0) & (t_out < 18.0)
    assert np.max(np.abs(y - np.sin(2 * np.pi * 3.0 * t_out + 0.3))[inner]) < 5e-3


def test_resample_needs_a_simple_ratio():
    assert resample(np.ones(10), 0.005, 1024.0).size == 52  # 10 * 128 / 25, rounded up
    with pytest.raises(ValueError, match="cannot resample exactly"):
        resample(np.ones(10), 0.01, 1000.0 / 3.0 + 1e-3)


def test_taper_starts_and_ends_at_zero_and_leaves_the_middle():
    dt = 0.01
    x = np.ones(1000)
    y = cosine_taper(x, dt, 1.0)
    assert y[0] == 0.0 and y[-1] == 0.0
    assert np.all(np.diff(y[:100]) > 0) and np.all(np.diff(y[-100:]) < 0)
    np.testing.assert_array_equal(y[100:900], x[100:900])
    with pytest.raises(ValueError, match="too short"):
        cosine_taper(np.ones(150), dt, 1.0)


def test_arias_trim_keeps_the_strong_motion_window():
    # 5 s of uniform-energy motion from t = 10 s, in a 60 s record with a negligible coda.
    dt = 0.01
    rng = np.random.default_rng(2)
    a = 1e-5 * rng.standard_normal(6000)
    burst = slice(1000, 1500)
    a[burst] = np.where(rng.random(500) < 0.5, -1.0, 1.0)  # |a| = 1: I_A grows linearly
    i_lo, i_hi = arias_window(a, dt, 0.0005, 0.995)
    assert abs(i_lo - 1000) <= 1 and abs(i_hi - (1000 + 0.995 * 500)) <= 1
    kept, t0 = trim_arias(a, dt, margin_s=1.0)
    assert t0 == pytest.approx(9.0, abs=0.02)
    assert kept.size * dt == pytest.approx(5.0 * 0.995 + 2.0, abs=0.03)


def test_come_to_rest_zeroes_end_velocity_and_displacement():
    dt = 0.01
    a = cosine_taper(np.random.default_rng(4).standard_normal(3000), dt, 1.0)
    v0, d0 = integrate(a, dt)
    b = come_to_rest(a, dt)
    v, d = integrate(b, dt)
    assert abs(v0[-1]) > 0.01 and abs(d0[-1]) > 0.1   # there was something to correct
    assert abs(v[-1]) < 1e-12 and abs(d[-1]) < 1e-10
    assert b[0] == a[0] and b[-1] == a[-1]


# -- the pipeline ----------------------------------------------------------------------------------

def _noise_motion(duration_s=12.0, dt_s=0.01, seed=9):
    t = _t(duration_s, dt_s)
    env = np.clip(t / 2.0, 0, 1) * np.clip((duration_s - t) / 2.0, 0, 1)
    return GroundMotion("noise", env * np.random.default_rng(seed).standard_normal(t.size), dt_s,
                        provenance={"file": "none"})


def test_prepare_output_is_at_rest_at_both_ends():
    p = prepare(_noise_motion(), 1000.0, post_pad_s=2.0, pre_pad_s=0.5)
    assert p.dt_s == 1e-3 and p.rate_hz == 1000.0
    assert p.acc_m_s2[0] == 0.0 and p.acc_m_s2[-1] == 0.0
    assert np.all(p.acc_m_s2[:500] == 0.0) and np.all(p.acc_m_s2[-2000:] == 0.0)
    assert abs(p.vel_m_s[-1]) < 1e-9 and abs(p.disp_m[-1]) < 1e-9
    assert p.peak_disp_m == pytest.approx(np.max(np.abs(p.disp_m)))


def test_prepare_scales_linearly_and_records_its_settings():
    gm = _noise_motion()
    one, two = prepare(gm, 1000.0), prepare(gm, 1000.0, scale=2.0)
    np.testing.assert_allclose(two.acc_m_s2, 2.0 * one.acc_m_s2, rtol=1e-12, atol=1e-15)
    assert two.scale == 2.0 and two.peak_disp_m == pytest.approx(2.0 * one.peak_disp_m)
    settings = two.provenance["preprocessing"]
    assert settings["band_hz"] == (0.1, 30.0) and settings["scale"] == 2.0
    assert two.provenance["source_name"] == "noise" and two.provenance["file"] == "none"
    with pytest.raises(ValueError):
        two.acc_m_s2[0] = 1.0


def test_a_record_that_starts_mid_motion_does_not_drift():
    # Ground displacement A sin(wt): at t = 0 the ground already moves at A w.  A table starts
    # from rest, so naive integration drifts by A w per second; prepare() must not.
    amp_m, w, dt = 0.05, 2 * np.pi * 1.0, 0.01
    t = _t(20.0, dt)
    gm = GroundMotion("mid", -amp_m * w * w * np.sin(w * t), dt)
    _, naive_disp = integrate(gm.acc_m_s2, dt)
    assert np.max(np.abs(naive_disp)) > 5.0
    p = prepare(gm, 1000.0)
    assert p.peak_disp_m < 2.5 * amp_m
    assert p.peak_vel_m_s < 1.5 * amp_m * w


def test_prepare_rejects_bad_settings_in_one_line():
    gm = _noise_motion()
    with pytest.raises(RecordError, match="noise: cannot prepare: .*Nyquist"):
        prepare(gm, 50.0)
    with pytest.raises(RecordError, match="cannot resample exactly"):
        prepare(gm, 333.3)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            prepare(gm, 1000.0, scale=bad)
    with pytest.raises(ValueError, match="rate_hz"):
        prepare(gm, 0.0)


def test_prepare_trims_the_kobe_coda(shared_dir):
    kobe = motion.resolve("kobe", shared_dir)
    p = prepare(kobe, 1000.0)
    assert kobe.duration_s > 149.0
    assert p.duration_s < 30.0
    assert p.peak_acc_m_s2 == pytest.approx(kobe.pga_m_s2, rel=0.03)


def test_prepared_el_centro_displacement_is_physical(shared_dir):
    # PEER's own processing of El Centro NS gives ~0.10 m peak displacement; cutting the filter's
    # pads in the acceleration domain gave 0.58 m here.
    p = prepare(motion.resolve("elcentro", shared_dir), 1000.0)
    assert 0.05 < p.peak_disp_m < 0.15
