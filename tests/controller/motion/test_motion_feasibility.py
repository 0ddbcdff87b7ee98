"""Feasibility check against analytic sines.

A table acceleration A sin(wt) in steady state has displacement amplitude A / w^2 and velocity
amplitude A / w; the actuator force is |m_t - k/w^2 + m_s T(w)| A with T the SDOF specimen's
absolute-acceleration transmissibility (1 + 2 i zeta r) / (1 - r^2 + 2 i zeta r), r = w / w_s.
The sines are ramped in and out over 10 s so that they reach steady state from rest; the
stated tolerances cover what the ramps leave (at most 4 % on displacement at 0.5 Hz).
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.motion import InfeasibleRecord, check_feasibility, prepare
from controller.motion.records import GroundMotion
from drivers.rig import load_rig

PLANT = load_rig()  # the rig description the limits derive from
MARGIN = 0.9


def ramped_sine(freq_hz, amp_m_s2, scale=1.0, duration_s=60.0, dt_s=0.005, ramp_s=10.0):
    t = np.arange(int(round(duration_s / dt_s)) + 1) * dt_s
    env = 0.5 - 0.5 * np.cos(np.pi * np.clip(np.minimum(t, duration_s - t) / ramp_s, 0.0, 1.0))
    return prepare(GroundMotion(f"sine {freq_hz:g} Hz", amp_m_s2 * env * np.sin(2 * np.pi * freq_hz * t), dt_s),
                   1000.0, scale=scale)


def analytic_force_n(freq_hz, amp_m_s2, specimen_mass_kg):
    w, ws, z = 2 * np.pi * freq_hz, 2 * np.pi * PLANT.specimen.natural_freq_hz, PLANT.specimen.damping_ratio
    r = w / ws
    transmissibility = (1 + 2j * z * r) / (1 - r * r + 2j * z * r)
    t = PLANT.table
    return abs(t.mass_kg - t.centring_stiffness_n_m / w ** 2 + specimen_mass_kg * transmissibility) * amp_m_s2


def test_stroke_exceeded_names_the_limit_and_the_largest_scale():
    f, amp = 0.5, 4.0                       # A / w^2 = 0.405 m against 0.9 * 0.25 m allowed
    disp_m = amp / (2 * np.pi * f) ** 2
    prepared = ramped_sine(f, amp)
    assert prepared.peak_disp_m == pytest.approx(disp_m, rel=0.05)
    with pytest.raises(InfeasibleRecord) as info:
        check_feasibility(prepared, PLANT, 0.0, margin=MARGIN)
    exc = info.value
    report = exc.report
    assert report.governing.parameter == "table.stroke_m" and not report.feasible
    expected_scale = MARGIN * PLANT.table.stroke_m / disp_m
    assert exc.max_scale == report.max_scale == pytest.approx(expected_scale, rel=0.05)
    assert report.max_scale == pytest.approx(MARGIN * PLANT.table.stroke_m / prepared.peak_disp_m, rel=1e-12)
    msg = str(exc)
    assert "table displacement" in msg and "table.stroke_m = 0.25 m" in msg
    assert f"{prepared.peak_disp_m:.4g} m" in msg and "allowed 0.225 m" in msg
    assert f"largest scale that fits is {report.max_scale:.3g}" in msg and "\n" not in msg


def test_motion_at_the_largest_scale_fits():
    prepared = ramped_sine(0.5, 4.0)
    s = check_feasibility(prepared, PLANT, 0.0, raise_if_infeasible=False).max_scale
    report = check_feasibility(ramped_sine(0.5, 4.0, scale=0.999 * s), PLANT, 0.0)
    assert report.feasible
    # every demand is linear in the scale, so the largest scale does not depend on where we look
    assert report.max_scale == pytest.approx(s, rel=1e-9)


def test_velocity_limit_governs_a_faster_sine():
    f, amp = 1.2, 12.06                     # 1.60 m/s > 1.35; 0.212 m < 0.225; 68 kN < 139 kN
    prepared = ramped_sine(f, amp)
    assert prepared.peak_vel_m_s == pytest.approx(amp / (2 * np.pi * f), rel=0.02)
    with pytest.raises(InfeasibleRecord, match="table velocity .* table.velocity_limit_m_s") as info:
        check_feasibility(prepared, PLANT, 0.0)
    assert info.value.max_scale == pytest.approx(MARGIN * PLANT.table.velocity_limit_m_s * 2 * np.pi * f / amp,
                                                 rel=0.02)


@pytest.mark.parametrize("freq_hz, amp, mass_kg", [(5.0, 2.0, 10_000.0), (2.0, 3.0, 7_500.0), (0.5, 1.0, 0.0)])
def test_actuator_force_matches_the_steady_state_sdof(freq_hz, amp, mass_kg):
    report = check_feasibility(ramped_sine(freq_hz, amp), PLANT, mass_kg, raise_if_infeasible=False)
    force = next(c for c in report.checks if c.parameter == "table.force_limit_n")
    assert force.demand == pytest.approx(analytic_force_n(freq_hz, amp, mass_kg), rel=0.02)


def test_a_resonant_specimen_makes_force_govern():
    # At the specimen's 5 Hz the base shear is ~10x m_s A: 203 kN against 139 kN allowed.
    with pytest.raises(InfeasibleRecord, match="actuator force .* table.force_limit_n"):
        check_feasibility(ramped_sine(5.0, 2.0), PLANT, 10_000.0)
    assert check_feasibility(ramped_sine(5.0, 2.0), PLANT, 0.0).feasible


def test_bad_arguments():
    prepared = ramped_sine(1.0, 1.0, duration_s=30.0)
    with pytest.raises(ValueError, match="margin"):
        check_feasibility(prepared, PLANT, 0.0, margin=1.5)
    with pytest.raises(ValueError, match="specimen mass"):
        check_feasibility(prepared, PLANT, -1.0)
