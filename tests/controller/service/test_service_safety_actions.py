"""The safety module's actions through the Driver contract, and the service's emergency path
(the loop dead or unresponsive) taking the same action: valve safe AND hydraulics off."""

from __future__ import annotations

import structlog

from controller.service.config import parse_config
from controller.service.core import ServiceCore
from controller.service.supervisor import SafetyActions, StopRamp
from drivers.base import Driver, DriverIOError, ValveMode
from drivers.sim import InProcessDriver


class RigDriver(InProcessDriver):
    """The in-process plant with a hydraulics output, logging every action in order."""

    def __init__(self, *a, fail_hold: bool = False, **kw):
        super().__init__(*a, **kw)
        self.fail_hold = fail_hold
        self.actions: list[str] = []

    def _set_mode(self, mode):
        if mode is ValveMode.HOLD and self.fail_hold:
            raise DriverIOError("valve does not answer")
        self.actions.append(mode.value)

    def _set_hydraulics(self, on):
        self.actions.append("hydraulics_on" if on else "hydraulics_off")


def opened(**kw) -> RigDriver:
    d = RigDriver(1000.0, **kw)
    d.open()
    return d


def test_make_safe_holds_then_switches_the_hydraulics_off():
    d, events = opened(), []
    SafetyActions("hold", events.append).make_safe(d)
    assert d.actions == ["hold", "hydraulics_off"] and d.hydraulics == "off" and not events


def test_make_safe_falls_back_to_disabled_and_still_switches_off():
    d, events = opened(fail_hold=True), []
    SafetyActions("hold", events.append).make_safe(d)
    assert d.actions == ["disabled", "hydraulics_off"] and d.mode is ValveMode.DISABLED
    assert [e["event"] for e in events] == ["valve_hold_failed"]


class NoHydraulicsOutput(InProcessDriver):
    _set_hydraulics = Driver._set_hydraulics  # the contract's default: refuses to switch off


def test_a_driver_without_a_hydraulics_output_is_reported_not_hidden():
    d, events = NoHydraulicsOutput(1000.0), []
    d.open()
    SafetyActions("disable", events.append).make_safe(d)
    assert d.mode is ValveMode.DISABLED
    assert [e["event"] for e in events] == ["hydraulics_off_failed"]


def test_restore_switches_on_then_disables():
    d = opened()
    SafetyActions("hold", print).restore(d)
    assert d.actions == ["hydraulics_on", "disabled"] and d.hydraulics == "on"


def test_stop_ramp_reaches_zero_in_ramp_time_then_settles():
    r = StopRamp(ramp_s=0.01, settle_s=0.005, rate_hz=1000)
    r.begin(1.0)
    steps = 0
    while not r.step():
        steps += 1
    assert r.ref_scale == 0.0 and steps == 10 + 5


def test_the_emergency_path_also_switches_the_hydraulics_off(tmp_path):
    drivers: list[RigDriver] = []

    def factory(cfg, plant, mass_kg):
        drivers.append(RigDriver(cfg.loop.rate_hz, mass_kg, params=plant))
        return drivers[-1]

    cfg = parse_config({"loop": {"clock": "lockstep"}, "recording": {"dir": str(tmp_path)}})
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg, driver_factory=factory, isolation="thread").start()
        try:
            core.handle("arm")
            drivers[-1].actions.clear()
            core._emergency_valve_safe()  # what abort does when the loop cannot act
        finally:
            core.close()
    assert drivers[-1].actions[:2] == ["hold", "hydraulics_off"]


def test_a_reader_a_whole_ring_behind_stops_the_run_and_loses_no_row(tmp_path, monkeypatch):
    import numpy as np

    from controller.service.recorder import read_recording
    from controller.service.rings import SpscRing

    # The recording ring looks full to the loop for 100 cycles from its 300th row on (the
    # dispatcher a whole ring behind).  Patched before the loop process forks, so it holds
    # there too.
    real = SpscRing.claim_quiet
    calls = {"n": 0}

    def full_for_a_while(self):
        calls["n"] += 1
        return -1 if 300 <= calls["n"] < 400 else real(self)

    monkeypatch.setattr(SpscRing, "claim_quiet", full_for_a_while)
    cfg = parse_config({"loop": {"clock": "timer", "sched_fifo_priority": 10,
                                 "max_consecutive_overruns": 10**6},
                        "safety": {"stop_ramp_s": 0.2,
                                                               "stop_settle_s": 0.0},
                        "recording": {"dir": str(tmp_path), "flush_interval_s": 0.2}})
    t = np.arange(5000) / 1000.0
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg).start()
        try:
            core.handle("load", {"desired_acc_m_s2": 0.3 * np.sin(2 * np.pi * t)})
            core.handle("arm")
            n0 = core.runs_completed
            core.handle("start")
            result = core.wait_run_finished(n0, timeout_s=30)
        finally:
            core.close()
    assert result["end_reason"] == "program_stop:recorder"
    assert [t["cause"] for t in result["trips"]] == ["recorder"]
    rec = read_recording(result["recording"])
    # every cycle of the run is in the file, in order, none twice
    assert rec["attrs"]["n_samples"] == result["n_samples"] == rec["cycle"].size
    assert np.array_equal(rec["cycle"], np.arange(rec["cycle"].size))
