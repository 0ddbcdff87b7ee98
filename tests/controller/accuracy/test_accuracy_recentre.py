"""Return to centre after a run: the quintic path, and the table within 1 mm within 5 s."""

from __future__ import annotations

import numpy as np
import pytest

from controller.api import build_controller
from controller.recentre import load_recentre_params, quintic_path
from controller.runner import run_case
from drivers.sim import InProcessDriver


def test_quintic_path_ends_at_rest_at_centre():
    x0, T = 0.065, 3.0
    assert quintic_path(x0, 0.0, T) == (pytest.approx(x0), pytest.approx(0.0))
    assert quintic_path(x0, T, T) == (0.0, 0.0)
    # Minimum-jerk path: peak speed 15/8 x0 / T at mid-time (closed form).
    r, v = quintic_path(x0, T / 2, T)
    assert r == pytest.approx(x0 / 2) and v == pytest.approx(-15.0 / 8.0 * x0 / T)


def test_run_ends_with_the_table_at_centre_within_5_s():
    t = np.arange(0, 6.0, 1e-3)
    # A 1 Hz burst whose displacement ends 20 mm off centre (it is not brought to rest).
    a = np.where(t < 4.0, 2.0 * np.sin(2 * np.pi * 1.0 * t) * np.sin(np.pi * t / 4.0) ** 2, 0.0)
    a[:500] = np.linspace(0, 1, 500) * a[:500]
    a[(t > 4.0) & (t < 4.5)] = 0.25
    ctrl = build_controller("mrac+tvc", 1e-3)
    ctrl.load(a)
    res = run_case(ctrl, InProcessDriver(1000.0, 7500.0, seed=4), record_signals=False)
    rc = res.meta["recentre"]
    assert abs(rc["start_disp_m"]) > 5e-3                    # the motion left it off centre
    assert abs(rc["final_disp_m"]) < 1e-3
    assert rc["settled_s"] is not None and rc["settled_s"] <= 5.0
    assert rc["duration_s"] == pytest.approx(load_recentre_params().duration_s)
