"""Identification, compensation and iteration against a linear plant with a known response.

The plant is an LTI system behind the Driver contract (a second-order resonance, discretised
by scipy's ZOH), driven by a pass-through controller, so the closed loop from drive to
measured acceleration is exactly G(z) = C (zI - A)^-1 B, which scipy evaluates independently.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.identify import identify
from controller.accuracy.inverse import apply_filter, compensate, compensator, regularised_inverse
from controller.accuracy.iterate import iterate
from controller.accuracy.params import load_accuracy_params
from controller.base import Controller
from controller.metrics import nrms_time_pct
from controller.runner import run_case
from drivers.base import Driver, Sample, Valid

RATE_HZ = 1000.0
PARAMS = load_accuracy_params()


class PassThrough(Controller):
    """Valve command = drive sample (1 V per m/s^2): the loop is the plant alone."""

    SIGNALS = ()

    def reset(self) -> None:
        self.k = 0

    def _step(self, a_des_m_s2, disp_m, acc_m_s2, dp_pa):
        return a_des_m_s2

    def signals_into(self, out) -> None:
        pass


class LinearDriver(Driver):
    """x_{k+1} = A x_k + B u_k, acceleration y_k = C x_k (+ white noise); lockstep."""

    paces_loop = True
    lockstep = True

    def __init__(self, f_hz=8.0, zeta=0.2, gain=0.8, noise=0.0, seed=0):
        super().__init__(RATE_HZ, command_limit_v=1e9)
        w = 2 * math.pi * f_hz
        # H(s) = gain (w^2 + s 2 zeta w / 4) / (s^2 + 2 zeta w s + w^2): a resonance with a zero.
        ss = signal.tf2ss([gain * 0.5 * zeta * w, gain * w * w], [1.0, 2 * zeta * w, w * w])
        self.A, self.B, self.C, _, _ = signal.cont2discrete((*ss[:2], ss[2], np.zeros((1, 1))), 1 / RATE_HZ, "zoh")
        self.noise, self.seed = noise, seed

    def response(self, f_hz):
        z = np.exp(2j * np.pi * np.asarray(f_hz) / RATE_HZ)
        eye = np.eye(self.A.shape[0])
        return np.array([(self.C @ np.linalg.solve(zz * eye - self.A, self.B))[0, 0] for zz in z])

    def _open(self):
        self.x = np.zeros(self.A.shape[0])
        self.u = 0.0
        self.k = 0
        self.first = True
        self.rng = np.random.default_rng(self.seed)

    def _close(self):
        pass

    def _read(self, timeout_s):
        if not self.first:
            self.x = self.A @ self.x + self.B[:, 0] * self.u
        self.first = False
        self.k += 1
        y = float(self.C[0] @ self.x) + self.noise * self.rng.standard_normal()
        return Sample(self.k / RATE_HZ, 0.0, y, 0.0, Valid.ALL, self.k)

    def _write(self, u):
        self.u = u

    def _set_mode(self, mode):
        pass


def _exact_frf(drv) -> FrequencyResponse:
    f = np.linspace(0.0, 500.0, 20001)
    return FrequencyResponse(f, drv.response(f), np.ones_like(f), RATE_HZ, {"rig": "linear"})


def _motion(seed=3, seconds=30.0):
    """A test motion in 0.3-12 Hz, where this plant's |H| >= 0.6 (C within its gain limit)."""
    from controller.accuracy.noise import band_limited_noise
    return band_limited_noise(0.3, 12.0, 1.0, seconds, RATE_HZ, 1.0, seed)


def test_identification_matches_the_analytic_response():
    ident = dataclasses.replace(PARAMS.identification, duration_s=120.0, segment_s=10.0)
    drv = LinearDriver(noise=0.002)
    frf, res = identify(PassThrough("pass", 1 / RATE_HZ), drv, ident, RATE_HZ, {"rig": "linear"})
    band = (frf.f_hz >= 0.5) & (frf.f_hz <= 30.0)
    exact = drv.response(frf.f_hz[band])
    err = np.abs(frf.h[band] - exact) / np.abs(exact)
    assert np.max(err) < 0.03
    assert np.min(frf.coherence[band]) > 0.99
    assert frf.f_hz[1] - frf.f_hz[0] == pytest.approx(0.1)          # resolved to 0.1 Hz
    assert frf.provenance["controller"] == "pass" and frf.provenance["rig"] == "linear"


def test_regularised_inverse_is_the_inverse_where_the_loop_has_gain_and_is_bounded():
    h = np.array([2.0, 1.0, 0.5j, 0.1, 1e-4])
    c = regularised_inverse(h, beta=0.01, max_gain=4.0)
    assert c[0] == pytest.approx(2.0 / 4.01)
    assert c[2] == pytest.approx(-0.5j / 0.26)
    assert np.all(np.abs(c) <= 4.0 + 1e-12)
    assert abs(c[4]) < 0.02                                          # no gain -> no drive


def test_single_pass_compensation_removes_the_linear_distortion():
    drv = LinearDriver()
    d = _motion()
    ctrl = PassThrough("pass", 1 / RATE_HZ)
    ctrl.load(d)
    plain = nrms_time_pct(d, run_case(ctrl, drv, record_signals=False).acc_m_s2)
    ctrl.load(compensate(d, _exact_frf(drv), PARAMS.inverse))
    comp = nrms_time_pct(d, run_case(ctrl, drv, record_signals=False).acc_m_s2)
    # What the theory leaves: the regularisation error (1 - H C) of the band, computed apart.
    c_of_f = compensator(_exact_frf(drv), PARAMS.inverse)
    predicted = apply_filter(d, lambda f: drv.response(f) * c_of_f(f), RATE_HZ, PARAMS.inverse.pad_s)
    assert plain > 10.0
    assert comp == pytest.approx(nrms_time_pct(d, predicted), abs=0.05)
    assert comp < 0.5


def test_iteration_converges_at_the_theoretical_rate():
    """With C = 1/H, e_k = (1 - alpha)^k e_0: each iteration leaves 30 % of the error."""
    drv = LinearDriver()
    d = _motion()
    ctrl = PassThrough("pass", 1 / RATE_HZ)
    # Start from the plain motion (not the inverse), so the error has room to shrink.
    exact = _exact_frf(drv)
    inv = dataclasses.replace(PARAMS.inverse, regularisation=1e-6, max_gain=100.0, f_lo_hz=0.05, f_hi_hz=100.0)

    def run_drive(u, k):
        ctrl.load(u)
        return run_case(ctrl, drv, record_signals=False).acc_m_s2

    out = iterate(d, exact, run_drive, inv, dataclasses.replace(PARAMS.iteration, iterations=4),
                  initial_drive_m_s2=d)
    e = np.array(out.nrms_pct)
    ratios = e[1:] / e[:-1]
    assert out.stopped == "completed"
    assert np.allclose(ratios, 1.0 - PARAMS.iteration.alpha, atol=0.03), ratios


def test_diverging_iteration_stops_safely_with_the_best_drive():
    drv = LinearDriver()
    d = _motion()
    ctrl = PassThrough("pass", 1 / RATE_HZ)
    exact = _exact_frf(drv)
    wrong = FrequencyResponse(exact.f_hz, -exact.h, exact.coherence, RATE_HZ, {})   # 180 degrees off
    runs = []

    def run_drive(u, k):
        runs.append(u.copy())
        ctrl.load(u)
        return run_case(ctrl, drv, record_signals=False).acc_m_s2

    out = iterate(d, wrong, run_drive, PARAMS.inverse, PARAMS.iteration, initial_drive_m_s2=d)
    assert out.stopped in ("diverged", "drive limit")
    assert len(out.nrms_pct) < PARAMS.iteration.iterations + 1
    assert out.best_iteration == int(np.argmin(out.nrms_pct))
    np.testing.assert_array_equal(out.best_drive_m_s2, runs[out.best_iteration])
