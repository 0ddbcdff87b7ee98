"""The figure rules shared by the report, simulate, the campaign and the console, checked on
the drawn figures: unwrapped phase against an analytic pure delay, no offset tick labels,
limits drawn, NRMS in the title."""

from __future__ import annotations

import numpy as np
import pytest

from controller import figures as F


def test_phase_of_a_pure_delay_is_unwrapped_not_clipped():
    # H(f) = exp(-j 2 pi f tau): the phase is the straight line -360 f tau degrees.
    f = np.linspace(0.0, 30.0, 301)
    tau = 0.05
    phase = F._unwrapped_phase_deg(np.exp(-2j * np.pi * f * tau))
    np.testing.assert_allclose(phase, -360.0 * f * tau, atol=1e-9)
    assert phase.min() < -500.0                # far beyond the +-180 of a wrapped angle
    h = np.exp(-2j * np.pi * f * tau)
    h[10] = np.nan
    phase = F._unwrapped_phase_deg(h)
    assert np.isnan(phase[10]) and phase[-1] == pytest.approx(-540.0)


def test_axes_never_use_offset_tick_labels():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1, 2], [1000.001, 1000.002, 1000.003])
    fig.canvas.draw()
    assert ax.yaxis.get_offset_text().get_text() == ""
    plt.close(fig)


def test_run_overview_draws_limits_and_names_nrms(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from controller.metrics import nrms_time_pct

    kept = []
    monkeypatch.setattr(F, "_save", lambda fig, path: kept.append(fig) or path)
    t = np.arange(2000) * 1e-3
    desired = np.sin(2 * np.pi * 2 * t)
    measured = 0.9 * desired
    F.run_overview(t, desired, measured, 0.01 * desired, 0.5 * desired, "case", tmp_path / "o.png",
                   stroke_m=0.25, command_limit_v=10.0)
    fig = kept[0]
    acc, err, disp, valve = fig.axes
    assert f"NRMS {nrms_time_pct(desired, measured):.2f} %" in acc.get_title()
    assert {round(l.get_ydata()[0], 6) for l in disp.lines[1:]} == {250.0, -250.0}
    assert {round(l.get_ydata()[0], 6) for l in valve.lines[1:]} == {10.0, -10.0}
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert all("_" not in text for text in labels), labels       # physical names, no variable names
    plt.close(fig)
