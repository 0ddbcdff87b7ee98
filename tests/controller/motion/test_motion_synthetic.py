"""Synthetic NAcc1-5 and the default motion: spectrum compatibility, determinism, content.

Acceptance band: over the matched periods 0.05-4 s, on a 300-point grid independent of the
100-point matching grid, every 5 %-damped PSA ordinate is within +/-20 % of the GB 50011 target
(the code's own Sec. 5.1.2 criterion for time histories) and the mean |ln(PSA/target)| is below
0.05 (about 5 %).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.fft import rfft, rfftfreq

from controller import motion
from controller.motion import synthetic as syn
from controller.motion.spectrum import response_spectrum
from plant_sim.params import load_plant_params

CHECK_PERIODS_S = np.geomspace(0.05, 4.0, 300)
CASES = [(name, target) for name, (target, _) in syn.NACC_CASES.items()] + [("default", syn.DEFAULT_TARGET)]


def _get(name):
    return syn.default_motion() if name == "default" else syn.nacc(name)


@pytest.mark.parametrize("name, target", CASES)
def test_matches_gb50011_target_spectrum(name, target):
    gm = _get(name)
    ratio = response_spectrum(gm.acc_m_s2, gm.dt_s, CHECK_PERIODS_S) / target.psa_m_s2(CHECK_PERIODS_S)
    assert ratio.min() >= 0.80 and ratio.max() <= 1.20, (ratio.min(), ratio.max())
    assert np.mean(np.abs(np.log(ratio))) <= 0.05


@pytest.mark.parametrize("name", list(syn.NACC_CASES) + ["default"])
def test_amplitude_duration_and_sampling(name):
    gm = _get(name)
    assert 0.2 <= gm.pga_g <= 0.4
    assert gm.dt_s == 0.01
    assert gm.duration_s == pytest.approx(16.0 if name == "default" else 25.0)
    assert gm.name == name and gm.provenance["target_spectrum"]["code"].startswith("GB 50011-2010")


def test_same_seed_same_record_other_seed_other_record():
    target = syn.GB50011Spectrum("7", "II", 1)
    args = (target, 10.0, 0.01)
    env = (1.0, 5.0, 0.5)
    a = syn.synthesize(*args, seed=7, envelope_s=env, name="a", iterations=5)
    b = syn.synthesize(*args, seed=7, envelope_s=env, name="b", iterations=5)
    c = syn.synthesize(*args, seed=8, envelope_s=env, name="c", iterations=5)
    assert np.array_equal(a.acc_m_s2, b.acc_m_s2)
    assert not np.allclose(a.acc_m_s2, c.acc_m_s2)


def test_resolve_gives_the_cached_synthetic_records():
    assert motion.resolve("NAcc3") is syn.nacc("nacc3")
    assert motion.resolve("default") is syn.default_motion()


def test_records_differ_in_frequency_content_in_the_order_of_their_tg():
    # Mean period T_m (Rathje et al. 1998) of the Fourier amplitudes over 0.25-20 Hz, a measure
    # of frequency content that does not use the response spectrum the records were matched to.
    def mean_period_s(gm):
        c2 = np.abs(rfft(gm.acc_m_s2)) ** 2
        f = rfftfreq(gm.n_samples, gm.dt_s)
        sel = (f >= 0.25) & (f <= 20.0)
        return np.sum(c2[sel] / f[sel]) / np.sum(c2[sel])

    by_tg = sorted(syn.NACC_CASES, key=lambda n: syn.NACC_CASES[n][0].tg_s)
    tm = [mean_period_s(syn.nacc(n)) for n in by_tg]
    assert tm == sorted(tm)
    assert tm[-1] > 1.5 * tm[0]


@pytest.mark.parametrize("name", list(syn.NACC_CASES) + ["default"])
def test_synthetic_records_fit_the_table_at_full_scale(name):
    # The roll-off below the matched band exists so that these motions need no scaling on the
    # +/-250 mm table, bare or with the paper's heaviest (10 t) specimen.
    prepared = motion.prepare(_get(name), 1000.0)
    plant = load_plant_params()
    for mass in (0.0, 10_000.0):
        assert motion.check_feasibility(prepared, plant, mass).feasible
