"""A real-time recording with cycles that got no fresh sample (NaN) still gets its metrics:
the gaps are bridged linearly for the spectral figures and counted."""

from __future__ import annotations

import numpy as np

from controller.report import bridge_missing


def test_gaps_are_bridged_linearly_and_counted():
    t = np.arange(100) * 1e-3
    acc = 2.0 * t + 0.5                       # a line: linear bridging must give it back exactly
    rec = acc.copy()
    rec[[3, 40, 41, 42, 99]] = np.nan         # the last one has no right neighbour: held
    got, n = bridge_missing(rec)
    assert n == 5
    np.testing.assert_allclose(got[:99], acc[:99], rtol=0, atol=1e-12)
    assert got[99] == acc[98]
    assert np.isnan(rec[3])                   # the recording itself is not touched


def test_a_complete_or_an_empty_series_is_left_as_it_is():
    full = np.linspace(-1.0, 1.0, 10)
    got, n = bridge_missing(full)
    assert n == 0 and np.array_equal(got, full)
    none = np.full(5, np.nan)
    got, n = bridge_missing(none)
    assert n == 5 and np.all(np.isnan(got))
