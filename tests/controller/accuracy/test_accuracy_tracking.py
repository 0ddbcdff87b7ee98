"""The specimen-tracking feedforward: its two-port model, its estimator and its closed loop.

References, each independent of the code under test:
* the two-port model's prediction of how the loop moves when the specimen loses stiffness,
  against the simulator identified twice (before and after), by the H1 estimator;
* the estimator's specimen, against the simulated plant's own k_s / m_s and c_s / m_s
  (plant_sim/params.toml, Eqs. 5-6);
* the correction FIR, against the model's frequency response evaluated analytically;
* the closed loop, against the fixed inverse on the same damaged plant and noise seed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.accuracy import methods as M
from controller.accuracy.loop_model import LoopModel, correction_taps
from controller.accuracy.params import ParamsError, load_accuracy_params
from controller.accuracy.specimen_estimate import SpecimenEstimator, fit_specimen
from controller.accuracy.tracking import estimator_settings
from controller.api import build_controller
from controller.campaign import Case
from drivers.rig import RigError, default_rig, parse_rig
from plant_sim.params import load_plant_params, read_toml

PARAMS = load_accuracy_params()
PLANT = load_plant_params()
MASS_KG = 7500.0
W0 = 2.0 * math.pi * PLANT.specimen.natural_freq_hz
ZETA0 = PLANT.specimen.damping_ratio
#: The plant's specimen before and after the campaign's damage (k_s x 0.6, c_s unchanged).
THETA_TRUE = np.array([2.0 * ZETA0 * W0, W0 * W0])
THETA_DAMAGED = np.array([2.0 * ZETA0 * W0, M.DAMAGE_STIFFNESS_SCALE * W0 * W0])


def model() -> LoopModel:
    return M.loop_model(build_controller("mrac+tvc", 1e-3), MASS_KG)


@pytest.fixture(scope="module")
def identified():
    """(H, Delta-P response, theta_0) of 7.5 t, then the same set-up with the damaged specimen."""
    from controller.accuracy.damage_bound import identify_damaged
    before = M.identify_setup("mrac+tvc", MASS_KG, "committed", "paper", 1000.0, PARAMS, True)
    return before, identify_damaged(MASS_KG, PARAMS)


def test_two_port_model_predicts_how_the_identified_loop_moves_with_the_specimen(identified):
    (h0, _, _), (h1, _) = identified
    f = np.linspace(2.0, 25.0, 47)
    measured = h1.at(f) / h0.at(f)
    predicted = 1.0 / (1.0 + model().correction(f, THETA_TRUE, THETA_DAMAGED))   # H1/H0 = 1/K
    err = np.abs(predicted - measured) / np.abs(measured)
    assert err.max() < 0.10, f"worst {err.max():.3f} at {f[err.argmax()]:.1f} Hz"
    # The change itself is large (the notch moves from 5 to 3.9 Hz), so the check can fail:
    assert np.abs(measured - 1.0).max() > 0.5
    # ... and the actuator side matters: without P_a the prediction is M_0 / M, far off.
    m = model()
    no_pa = m.dynamic_mass(f, THETA_TRUE) / m.dynamic_mass(f, THETA_DAMAGED)
    assert (np.abs(no_pa - measured) / np.abs(measured)).max() > 1.0


def test_specimen_fitted_to_the_identification_run_is_the_plants(identified):
    (_, _, theta0), _ = identified
    assert math.sqrt(theta0[1]) == pytest.approx(W0, rel=2e-3)
    assert theta0[0] / (2.0 * math.sqrt(theta0[1])) == pytest.approx(ZETA0, rel=0.03)


def test_correction_fir_has_the_models_frequency_response():
    m = model()
    p = PARAMS.tracking
    g = correction_taps(m, THETA_TRUE, THETA_DAMAGED, 1000.0, p.taps, p.ahead, PARAMS.inverse.f_lo_hz,
                        PARAMS.inverse.f_hi_hz, PARAMS.inverse.blend_ratio)
    t = np.arange(20000) / 1000.0
    for f_hz in (2.0, 3.9, 5.0, 8.0):
        x = np.sin(2.0 * math.pi * f_hz * t)
        # tap i multiplies x(j - i + ahead)
        y = np.convolve(x, g)[p.ahead:p.ahead + t.size]
        k = m.correction(np.array([f_hz]), THETA_TRUE, THETA_DAMAGED)[0]
        want = abs(k) * np.sin(2.0 * math.pi * f_hz * t + np.angle(k))
        steady = slice(6000, 14000)
        assert np.max(np.abs(y[steady] - want[steady])) < 0.01 * max(abs(k), 0.1), f_hz


def _run_with_estimator(damage: bool):
    """The campaign's fixed-inverse comp run of the synthetic default motion at 7.5 t, the
    estimator fed the run's own sensor signals afterwards."""
    d, res, _ = _play_comp(False, damage)
    theta0 = M.identify_setup("mrac+tvc", MASS_KG, "committed", "paper", 1000.0, PARAMS, True)[2]
    est = SpecimenEstimator(model(), theta0, 1000.0, estimator_settings(PARAMS.tracking))
    thetas, settled = [], []
    for x, a, p in zip(res.disp_m, res.acc_m_s2, res.dp_pa):
        est.update(x, a, p)
        thetas.append(est.theta.copy())
        settled.append(est.settled)
    return d.size, np.array(thetas), np.array(settled), est.resets


def test_estimator_holds_an_unchanged_specimen_and_follows_a_stiffness_loss():
    n, th, settled, resets = _run_with_estimator(damage=False)
    assert resets == 0 and settled.all()
    f = np.sqrt(th[:, 1]) / W0
    assert np.abs(f[:n] - 1.0).max() < 0.01

    n, th, settled, resets = _run_with_estimator(damage=True)
    half = n // 2
    assert np.abs(np.sqrt(th[:half, 1]) / W0 - 1.0).max() < 0.01       # nothing before the damage
    assert resets >= 1
    # Within 0.6 s of the damage the estimate has settled on the damaged specimen, and stays.
    after = slice(half + 600, n)
    assert settled[after].all()
    assert np.abs(th[after, 1] / THETA_DAMAGED[1] - 1.0).max() < 0.02
    assert np.abs(th[after, 0] / THETA_DAMAGED[0] - 1.0).max() < 0.25


def _play_comp(adaptive: bool, damage: bool):
    """The campaign's comp run of the default motion at 7.5 t (fixed or tracking feedforward):
    (desired, result, the feedforward or controller)."""
    from controller.campaign import _prepared
    case = Case("default", MASS_KG, "mrac+tvc", 1.0, method="comp", adaptive=adaptive, damage=damage)
    d = np.asarray(_prepared("default", 1.0, 1000.0, None).acc_m_s2)
    res, ctrl, _, _ = M.play_comp(case, d, PARAMS)
    return d, res, ctrl


def test_tracking_feedforward_keeps_the_error_after_damage_where_the_fixed_inverse_loses_it():
    runs = {(a, dm): _play_comp(a, dm)[:2] for a in (False, True) for dm in (False, True)}
    d = runs[(False, False)][0]
    half = d.size // 2
    before, after = slice(500, half), slice(half + 1000, d.size)   # after: from 1 s past the damage

    def rms(key, window):
        dd, res = runs[key]
        return float(np.sqrt(np.mean((dd[window] - res.acc_m_s2[window]) ** 2)))

    # Undamaged, the tracking drive is the fixed inverse's up to the estimate's noise.
    assert rms((True, False), before) == pytest.approx(rms((False, False), before), rel=0.1)
    assert rms((True, False), after) == pytest.approx(rms((False, False), after), rel=0.1)
    # After the damage the fixed inverse's error grows several times ...
    assert rms((False, True), after) > 3.0 * rms((False, False), after)
    # ... and once the estimate has settled, the tracking one's is back near the undamaged.
    assert rms((True, True), after) < 1.3 * rms((True, False), after)
    assert rms((True, True), after) < 0.4 * rms((False, True), after)


def test_rig_without_actuator_model_is_refused_by_name():
    from drivers.rig import DEFAULT_RIG_PATH
    data = read_toml(DEFAULT_RIG_PATH, RigError, "the rig file")
    data.pop("actuator")
    rig = parse_rig(data, "rig-without-actuator.toml")       # the section is optional ...
    with pytest.raises(RigError, match=r"rig-without-actuator.toml: .*\[actuator\]"):
        LoopModel.from_rig(rig, build_controller("mrac+tvc", 1e-3).tvc_gains, MASS_KG, 1e-3)
    assert default_rig().actuator is not None


def test_tracking_needs_a_specimen_and_sane_settings(tmp_path):
    with pytest.raises(ValueError, match="no specimen"):
        SpecimenEstimator(M.loop_model(build_controller("mrac+tvc", 1e-3), 0.0), THETA_TRUE, 1000.0,
                          estimator_settings(PARAMS.tracking))
    with pytest.raises(ValueError, match="no specimen"):
        fit_specimen(M.loop_model(build_controller("mrac+tvc", 1e-3), 0.0), np.zeros(10), np.zeros(10),
                     np.zeros(10), 1000.0, estimator_settings(PARAMS.tracking))
    from controller.accuracy.params import ACCURACY_PATH
    text = ACCURACY_PATH.read_text()
    for old, new, words in (('ahead            = { value = 256,', 'ahead            = { value = 5000,',
                             "tracking.ahead must be below tracking.taps"),
                            ('freq_ratio_max   = { value = 1.5,', 'freq_ratio_max   = { value = 0.9,',
                             "tracking bounds must bracket")):
        assert old in text
        bad = tmp_path / "accuracy.toml"
        bad.write_text(text.replace(old, new))
        with pytest.raises(ParamsError, match=words):
            load_accuracy_params(bad)
