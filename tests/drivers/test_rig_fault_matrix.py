"""The fault matrix: each fault injected into a lockstep run of the service (real controller,
real supervisor, the in-process plant), with the tier it triggers, the valve state reached,
and the time from the fault's onset to the valve command and to the spool's arrival.  Every
cause the supervisor knows (:class:`~controller.service.supervisor.Cause`) has a row.

Faults the loop learns of from outside the sample (operator abort, a silent console, missed
deadlines, the recording writer) are injected at a known sample too, so every time is in
simulated time and no test depends on the machine's speed: the loop's mailbox gets the
request the server or the dispatcher would post, a lockstep clock reports missed deadlines,
the recording's block pool runs dry.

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

from controller.service.clocks import LockstepClock
from controller.service.config import parse_config
from controller.service.core import ServiceCore
from controller.service.supervisor import Cause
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
    cause: str                          # the supervisor Cause this row demonstrates
    sensor: str | None = None           # a fault from ONSET_SEQ on (MatrixDriver)
    valve_cmd_v: float | None = None    # a controller that commands this from the start
    safety: dict = field(default_factory=dict)
    amp_m_s2: float = 5.0


#: What the CAN master (drivers.canopen.master) raises from ``read`` once a node has been
#: silent longer than its heartbeat timeout.
NODE_SILENT = "CAN node 2 (valve) is silent: no heartbeat for 251 ms"

FAULTS = (
    Fault("LVDT reads NaN", "displacement NaN", "sensor_nan", sensor="nan_disp"),
    Fault("accelerometer invalid", "driver flags the acceleration invalid", "sensor_invalid",
          sensor="invalid_acc"),
    Fault("Delta-P at end of range", "Delta-P reads the full range (saturated converter)",
          "sensor_range", sensor="dp_full_scale"),
    Fault("LVDT frozen", "displacement holds its value, seq and time advance", "stuck",
          sensor="stuck_disp"),
    Fault("accelerometer frozen", "acceleration holds its value, seq and time advance", "stuck",
          sensor="stuck_acc"),
    Fault("Delta-P frozen", "Delta-P holds its value, seq and time advance", "stuck",
          sensor="stuck_dp"),
    Fault("stale samples", "the same sample (seq, time, values) again and again", "stale",
          sensor="stale"),
    Fault("driver I/O error", "read raises DriverIOError (bus-off)", "driver", sensor="io_error"),
    Fault("CAN node silent", "read raises the CAN master's heartbeat-lost DriverIOError (its "
          "250 ms detection runs on the bus's wall clock and is not included)", "driver",
          sensor="node_silent"),
    Fault("controller raises", "the controller's step raises FloatingPointError", "loop_error",
          sensor="controller_raises"),
    Fault("loop overruns", "each cycle misses one deadline (a lockstep clock that reports it; "
          "simulated time)", "overrun", sensor="overrun"),
    Fault("operator abort", "`abort` posted to the loop during the cycle of the onset sample "
          "(as the server posts it)", "operator_abort", sensor="post:abort"),
    Fault("operator console silent", "`heartbeat_lost` posted to the loop as the dispatcher "
          "does after `operator.heartbeat_timeout_s` of wall time (not included)", "heartbeat",
          sensor="post:heartbeat_lost"),
    Fault("recorder backlog", "the recording ring looks full to the loop from the onset on for "
          "50 cycles (its reader a whole ring behind)", "recorder", sensor="recorder"),
    Fault("controller runaway", "constant +3 V valve command", "stroke", valve_cmd_v=3.0),
    Fault("overspeed", "constant +4 V valve command (1.8 m/s)", "velocity", valve_cmd_v=4.0),
    Fault("acceleration over the limit", "the motion's 5 m/s^2 peak against a 4 m/s^2 limit",
          "acceleration", safety={"accel_limit_m_s2": 4.0}),
    Fault("force over the limit", "the motion's Delta-P against a 2 kN force limit", "force",
          safety={"force_limit_n": 2000.0}),
    Fault("valve saturated", "saturation threshold set to 0.5 V for 20 ms", "valve_saturation",
          safety={"valve_saturation_frac": 0.05, "valve_saturation_s": 0.02}),
    Fault("tracking error", "RMS tracking-error limit set to 0.1 m/s^2", "tracking",
          safety={"tracking_error_m_s2": 0.1}),
)
FAULT_NAMES = [f.name for f in FAULTS]
#: Faults the loop is told of at the onset; their time counts from the onset sample.
AT_ONSET = {"nan_disp", "invalid_acc", "dp_full_scale", "stuck_disp", "stuck_acc", "stuck_dp",
            "io_error", "node_silent", "controller_raises", "overrun", "post:abort",
            "post:heartbeat_lost", "recorder"}


def run_dry(loop) -> None:
    """From now on the recording ring looks full to the loop for 50 cycles (the dispatcher a
    whole ring behind), and the loop does not wait for room as simulated time otherwise may."""
    rows = loop.rows
    ring = rows.ring
    real = ring.claim_quiet
    left = {"n": 50}

    def full_for_a_while():
        if left["n"] > 0:
            left["n"] -= 1
            return -1
        return real()

    rows.wait_for_writer_s = 0.0
    ring.claim_quiet = full_for_a_while


class MissedDeadlines(LockstepClock):
    """Lockstep time, except that every cycle from the onset sample on reports one missed
    deadline (as a timer or driver-paced clock does for a cycle longer than its period)."""

    def __init__(self, period_ns: int, late):
        super().__init__(period_ns)
        self.late = late

    def finish(self, wake_ns: int, end_ns: int) -> int:
        return 1 if self.late() else super().finish(wake_ns, end_ns)


class RaisesOnFlag:
    """The real controller, which raises once ``raising()`` says so."""

    def __init__(self, inner, raising):
        self._inner, self.raising = inner, raising

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, d, a, p, ref_scale=1.0):
        if self.raising():
            raise FloatingPointError("controller blew up")
        return self._inner.step(d, a, p, ref_scale)


class MatrixDriver(InProcessDriver):
    """The in-process plant with one sensor fault, logging (t_s, true spool) per SYNC and the
    simulated time of each valve-mode change."""

    def __init__(self, *a, sensor: str | None = None, **kw):
        super().__init__(*a, **kw)
        self.sensor = sensor
        self.spool: list[tuple[float, float]] = []
        self.modes: list[tuple[float, str]] = []
        self._frozen: Sample | None = None
        self.last_seq = -1
        self.loop = None     # the service's loop, for faults that reach it from outside
        self._posted = False

    def _open(self):
        super()._open()
        self.spool.clear()
        self.modes.clear()
        self._frozen = None
        self.last_seq = -1
        self._posted = False

    @property
    def faulty(self) -> bool:
        return self.sensor is not None and self.last_seq >= ONSET_SEQ

    def _set_mode(self, mode):
        super()._set_mode(mode)
        self.modes.append((self.plant.t_s, mode.value))

    def _read(self, timeout_s):
        s = super()._read(timeout_s)
        self.spool.append((s.t_s, float(self.plant.x[X_Q])))
        self.last_seq = s.seq
        if not self.faulty:
            return s
        if self.sensor.startswith("post:"):
            if not self._posted:      # applied at the next cycle boundary, as from the server
                self._posted = True
                self.loop.post(self.sensor[5:], "injected")
            return s
        if self.sensor == "recorder":
            if not self._posted:
                self._posted = True
                run_dry(self.loop)
            return s
        if self.sensor in ("controller_raises", "overrun"):
            return s   # acted on by the controller / the clock
        if self.sensor.startswith("stuck_"):
            self._frozen = self._frozen or s
            f = self._frozen
            return Sample(s.t_s, f.disp_m if self.sensor == "stuck_disp" else s.disp_m,
                          f.acc_m_s2 if self.sensor == "stuck_acc" else s.acc_m_s2,
                          f.dp_pa if self.sensor == "stuck_dp" else s.dp_pa, s.valid, s.seq)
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
        if self.sensor == "node_silent":
            raise DriverIOError(NODE_SILENT)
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
    elif fault.sensor == "controller_raises":
        def controller_factory(kind, dt_s, **kw):
            return RaisesOnFlag(build_controller(kind, dt_s, **kw), lambda: drivers[-1].faulty)

    cfg = parse_config({"loop": {"clock": "lockstep", "rate_hz": RATE_HZ},
                        "recording": {"dir": str(tmp_path / "runs"), "post_trip_s": 3.0},
                        "safety": fault.safety})
    core = ServiceCore(cfg, driver_factory=driver_factory, controller_factory=controller_factory,
                       isolation="thread")
    if fault.sensor == "overrun":   # before the loop thread starts, which binds its clock
        core.loop.clock = MissedDeadlines(core.loop.clock.period_ns, lambda: core.loop.driver.faulty)
    core.start()
    try:
        core.handle("load", {"desired_acc_m_s2": burst(4.0, fault.amp_m_s2).tolist()})
        for d in drivers:
            d.loop = core.loop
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
    elif fault.sensor in AT_ONSET:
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
    assert fault.cause in record.cause.split(" → "), f"{fault.name} did not trip {fault.cause}"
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


def test_every_supervisor_cause_has_a_row():
    assert {f.cause for f in FAULTS} == {c.name.lower() for c in Cause if c}
