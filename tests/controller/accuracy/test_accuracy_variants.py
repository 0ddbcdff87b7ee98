"""Plant variants of the ablation: the delay-free driver applies a command one sample earlier."""

from __future__ import annotations

import numpy as np
import pytest

from controller.accuracy.methods import NoComputationDelayDriver
from drivers.sim import InProcessDriver
from plant_sim.params_variants import VARIANTS, variant


def _disp(cls, n=60):
    params = VARIANTS["ideal-sensors"].params()          # noise-free, so samples are comparable
    drv = cls(1000.0, 0.0, seed=1, params=params)
    drv.open()
    drv.enable()
    out = []
    for _ in range(n):
        out.append(drv.read().disp_m)
        drv.write(1.0)
    return np.array(out)


def test_without_computation_delay_the_command_acts_one_sample_earlier():
    normal, early = _disp(InProcessDriver), _disp(NoComputationDelayDriver)
    assert np.max(np.abs(early[10:])) > 1e-4                     # the table moved
    np.testing.assert_allclose(early[:-1], normal[1:], atol=2e-7)


def test_variants_change_what_they_say():
    assert variant("bulk-70pct").params().hydraulics.bulk_modulus_pa == pytest.approx(0.7 * 7.0e8)
    assert variant("valve-60hz-3ms").params().valve.delay_s == 0.003
    assert variant("linear-orifice").params().simulation.linear_orifice == 1
    with pytest.raises(ValueError, match="unknown plant variant"):
        variant("nope")
