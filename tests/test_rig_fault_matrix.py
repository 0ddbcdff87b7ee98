"""The fault matrix: each fault injected into a lockstep run of the service (real controller,
real supervisor, the in-process plant), with the tier it triggers, the valve state reached,
and the time from the fault's onset to the valve command and to the spool's arrival.

The README's table is generated from these measurements (tests/fault_matrix.py); each test
fails if its README row differs from what it measured.  Set SHAKETABLE_FAULT_RECORDS to a
file to collect the records the generator reads.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pytest

from controller.service.config import parse_config
from controller.service.core import ServiceCore
from drivers.base import DriverIOError, Sample, Valid
from drivers.sim import InProcessDriver
from fault_matrix import FaultRecord, append_record, readme_rows, render_row
from plant_sim.model import X_Q
from test_service_faults import RunawayController  # the real controller, output replaced

RATE_HZ = 1000
#: Faults start at 1.333 s, where the 1.5 Hz motion's velocity peaks: the spool is open.
ONSET_SEQ = 1333
#: The spool is at its hold position once within 0.2 % of its stroke of the hold set-point.
SPOOL_TOL_V = 0.02
TIERS = ("program_stop", "interlock")


@dataclass(frozen=True)
class Fault:
    name: str
    injected_as: str
    sensor: str | None = None           # a sensor fault from ONSET_SEQ on (MatrixDriver)
    valve_cmd_v: float | None = None    # a controller that commands this from the start
    safety: dict = field(default_factory=dict)
    amp_m_s2: float = 5.0


FAULTS = (
    Fault("LVDT reads NaN", "displacement NaN", sensor="nan_disp"),
    Fault("accelerometer invalid", "driver flags the acceleration invalid", sensor="invalid_acc"),
    Fault("Delta-P at end of range", "Delta-P reads the full range (saturated converter)",
          sensor="dp_full_scale"),
    Fault("stale samples", "the same sample (seq, time, values) again and again", sensor="stale"),
    Fault("driver I/O error", "read raises DriverIOError (bus-off)", sensor="io_error"),
    Fault("controller runaway", "constant +3 V valve command", valve_cmd_v=3.0),
    Fault("overspeed", "constant +4 V valve command (1.8 m/s)", valve_cmd_v=4.0),
    Fault("acceleration over the limit", "the motion's 5 m/s^2 peak against a 4 m/s^2 limit",
          safety={"accel_limit_m_s2": 4.0}),
    Fault("tracking error", "RMS tracking-error limit set to 0.1 m/s^2",
          safety={"tracking_error_m_s2": 0.1}),
)
FAULT_NAMES = [f.name for f in FAULTS]


class MatrixDriver(InProcessDriver):
    """The in-process plant with one sensor fault, logging (t_s, true spool) per SYNC and the
    simulated time of each valve-mode change."""

    def __init__(self, *a, sensor: str | None = None, **kw):
        super().__init__(*a, **kw)
        self.sensor = sensor
        self.spool: list[tuple[float, float]] = []
        self.modes: list[tuple[float, str]] = []
        self._frozen: Sample | None = None

    def _open(self):
        super()._open()
        self.spool.clear()
        self.modes.clear()
        self._frozen = None

    def _set_mode(self, mode):
        super()._set_mode(mode)
        self.modes.append((self.plant.t_s, mode.value))

    def _read(self, timeout_s):
        s = super()._read(timeout_s)
        self.spool.append((s.t_s, float(self.plant.x[X_Q])))
        if self.sensor is None or s.seq < ONSET_SEQ:
            return s
        if self.sensor == "nan_disp":
            return Sample(s.t_s, math.nan, s.acc_m_s2, s.dp_pa, s.valid, s.seq)
        if self.sensor == "invalid_acc":
            return Sample(s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.valid & ~Valid.ACC, s.seq)
        if self.sensor == "dp_full_scale":
            return Sample(s.t_s, s.disp_m, s.acc_m_s2, self.rig.sensors.dp_range_pa, s.valid, s.seq)
        if self.sensor == "stale":
            self._frozen = self._frozen or s
            return self._frozen
        if self.sensor == "io_error":
            raise DriverIOError("injected bus-off")
        raise AssertionError(self.sensor)


def burst(seconds: float, amp_m_s2: float, f_hz: float = 1.5) -> np.ndarray:
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    return amp_m_s2 * np.sin(2 * np.pi * f_hz * t) * np.sin(np.pi * t / seconds) ** 2


def measure(fault: Fault, tmp_path) -> FaultRecord:
    from controller.api import build_controller

    drivers: list[MatrixDriver] = []

    def driver_factory(cfg, plant, mass_kg):
        drivers.append(MatrixDriver(cfg.loop.rate_hz, mass_kg, seed=5, params=plant, sensor=fault.sensor))
        return drivers[-1]

    controller_factory = None
    if fault.valve_cmd_v is not None:
        def controller_factory(kind, dt_s, **kw):
            return RunawayController(build_controller(kind, dt_s, **kw), fault.valve_cmd_v)

    cfg = parse_config({"loop": {"clock": "lockstep", "rate_hz": RATE_HZ},
                        "recording": {"dir": str(tmp_path / "runs"), "post_trip_s": 3.0},
                        "safety": fault.safety})
    core = ServiceCore(cfg, driver_factory=driver_factory, controller_factory=controller_factory).start()
    try:
        core.handle("load", {"desired_acc_m_s2": burst(4.0, fault.amp_m_s2).tolist()})
        core.handle("arm")
        n0 = core.runs_completed
        core.handle("start")
        result = core.wait_run_finished(n0, timeout_s=120)
        trips = result["trips"]
        drv = drivers[-1]
        # A program stop ends the run (and lockstep time) as the valve reaches HOLD: simulate
        # the held plant on for 100 ms to see the spool arrive (the sensors do not matter now).
        drv.sensor = None
        for _ in range(100):
            drv.read()
        final_mode = drv.mode.value
        hydraulics = "off" if core.status()["hydraulics"]["output"] == "off" else "on"
    finally:
        core.close()

    if fault.sensor == "stale":
        t_onset = (ONSET_SEQ + 1) / RATE_HZ           # the first sample that is not fresh
    elif fault.sensor is not None:
        t_onset = ONSET_SEQ / RATE_HZ
    elif fault.valve_cmd_v is not None:
        t_onset = drv.spool[0][0]                     # commanded from the first cycle
    else:
        t_onset = trips[0]["t_s"]                     # the condition's first cycle
    t_mode = next(t for t, m in drv.modes if m == final_mode and t >= t_onset - 1e-9)
    t_spool = next(t for t, x in drv.spool if t > t_mode and abs(x - drv.hold_setpoint_v) < SPOOL_TOL_V
                   and all(abs(x2 - drv.hold_setpoint_v) < SPOOL_TOL_V for t2, x2 in drv.spool if t2 >= t))
    causes = " → ".join(dict.fromkeys(t["cause"] for t in trips))   # in order, once each
    tier = max((t["tier"] for t in trips), key=TIERS.index)
    return FaultRecord(fault.name, fault.injected_as, causes, tier, final_mode,
                       round((t_mode - t_onset) * 1e3, 3), round((t_spool - t_onset) * 1e3, 3), hydraulics)


@pytest.mark.parametrize("fault", FAULTS, ids=lambda f: f.name.replace(" ", "_"))
def test_fault_row_is_the_readme_row(fault, tmp_path):
    record = measure(fault, tmp_path)
    out = os.environ.get("SHAKETABLE_FAULT_RECORDS")
    if out:
        append_record(out, record)
    # behaviour the matrix rests on, independent of the README
    assert record.tier in ("interlock", "program_stop")
    assert (record.hydraulics == "off") == (record.tier == "interlock")
    assert record.valve_mode == "hold" and record.spool_at_hold_ms > record.valve_commanded_ms
    if record.tier == "program_stop":   # the ramp (2 s) and the settle (0.25 s) come first
        assert record.valve_commanded_ms >= 2250.0
    rows = readme_rows()
    assert fault.name in rows, f"README fault matrix has no row for {fault.name!r} (tests/fault_matrix.py)"
    assert rows[fault.name] == render_row(record), (
        "README fault matrix is out of date: regenerate it (tests/fault_matrix.py)")


def test_the_readme_matrix_has_exactly_the_tested_faults():
    assert list(readme_rows()) == FAULT_NAMES
