"""Fault tests: each injects one fault into a lockstep run of the real controller and plant and
checks the supervisor's action in the recording (and in the plant's true state).  The kill -9
test runs `shaketable serve` as a real subprocess: tests/controller/service/test_service_main.py."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import structlog

from controller.service.config import parse_config
from controller.service.core import CommandError, ServiceCore
from controller.service.lifecycle import State
from controller.service.recorder import read_recording
from drivers.base import Sample
from drivers.sim import InProcessDriver
from plant_sim.model import D_T

RATE_HZ = 1000


class FaultyDriver(InProcessDriver):
    """The in-process plant with one injected sensor fault from sample ``from_seq`` on, and a
    log of the truth: true table displacement and the spool command each period used."""

    def __init__(self, *a, fault: str | None = None, from_seq: int = 0, **kw):
        super().__init__(*a, **kw)
        self.fault = fault
        self.from_seq = from_seq
        self.true_disp_m: list[float] = []
        self.spool_v: list[float] = []
        self._frozen: Sample | None = None

    def _open(self):
        # A lockstep start re-opens the plant: the truth log restarts with it, row for row
        # with the recording.
        super()._open()
        self.true_disp_m.clear()
        self.spool_v.clear()
        self._frozen = None

    def _read(self, timeout_s):
        s = super()._read(timeout_s)
        self.true_disp_m.append(float(self.plant.x[D_T]))
        self.spool_v.append(self._active_v)
        if self.fault is None or s.seq < self.from_seq:
            return s
        if self.fault == "nan_acc":
            return Sample(s.t_s, s.disp_m, math.nan, s.dp_pa, s.valid, s.seq)
        if self.fault == "stale":
            # The node stops updating: the same sample, same seq and time stamp, again and again.
            if self._frozen is None:
                self._frozen = s
            return self._frozen
        raise AssertionError(self.fault)


@pytest.fixture
def logs():
    with structlog.testing.capture_logs() as captured:
        yield captured


@pytest.fixture
def rig(tmp_path, logs):
    """make(fault=..., from_seq=..., **config sections) -> started core with a FaultyDriver."""
    made = []

    def make(fault=None, from_seq=0, controller_factory=None, **sections):
        data = {"loop": {"clock": "lockstep"}, "recording": {"dir": str(tmp_path / "runs"),
                                                           "post_trip_s": 0.5},
                "driver": {"sim": {"seed": 5}}}
        for k, v in sections.items():
            data.setdefault(k, {}).update(v)
        drivers = []

        def factory(cfg, plant, mass_kg):
            d = FaultyDriver(cfg.loop.rate_hz, mass_kg, seed=cfg.driver.sim.seed, params=plant,
                             fault=fault, from_seq=from_seq)
            drivers.append(d)
            return d

        core = ServiceCore(parse_config(data), driver_factory=factory, isolation="thread",
                           controller_factory=controller_factory)
        core.drivers = drivers
        made.append(core)
        return core.start()

    yield make
    for c in made:
        c.close()


def burst(seconds: float, amp_m_s2: float = 2.0, f_hz: float = 1.5) -> np.ndarray:
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    return amp_m_s2 * np.sin(2 * np.pi * f_hz * t) * np.sin(np.pi * t / seconds) ** 2


def run(core: ServiceCore, desired: np.ndarray, **load) -> tuple[dict, dict]:
    core.handle("load", {"desired_acc_m_s2": desired, **load})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    result = core.wait_run_finished(n0, timeout_s=60)
    return result, read_recording(result["recording"])


def first(mask: np.ndarray) -> int:
    idx = np.flatnonzero(mask)
    assert idx.size, "never happened"
    return int(idx[0])


def test_stale_sensor_trips_within_the_configured_time(rig):
    core = rig(fault="stale", from_seq=1500, safety={"stale_timeout_s": 0.01})
    result, rec = run(core, burst(4.0))
    assert result["end_reason"] == "interlock:stale"
    codes = rec["attrs"]["state_codes"]
    k_fault = first(rec["state"] == codes["FAULT"])
    # the last fresh sample is seq 1500; the trip comes within 10 ms = 10 cycles of it
    last_fresh = first(rec["seq"] == 1500)
    assert 1 <= k_fault - last_fresh <= 10
    assert np.all(rec["seq"][last_fresh:k_fault + 1] == 1500)
    trip = result["trips"][0]
    assert trip["cause"] == "stale" and trip["tier"] == "interlock"
    assert rec["valve_mode"][k_fault] == rec["attrs"]["valve_mode_codes"]["hold"]
    assert rec["hydraulics_off"][k_fault] == 1
    assert core.state is State.FAULT and core.driver.mode.value == "hold"


def test_nan_measurement_interlocks_in_the_same_cycle(rig):
    core = rig(fault="nan_acc", from_seq=2000)
    result, rec = run(core, burst(4.0))
    assert result["end_reason"] == "interlock:sensor_nan"
    k_nan = first(np.isnan(rec["acc_m_s2"]))
    codes = rec["attrs"]["state_codes"]
    assert rec["seq"][k_nan] == 2000
    assert rec["state"][k_nan - 1] == codes["RUNNING"]
    assert rec["state"][k_nan] == codes["FAULT"]
    assert rec["valve_mode"][k_nan] == rec["attrs"]["valve_mode_codes"]["hold"]
    trip = result["trips"][0]
    # NaN reaches the operator as nil (JSON null), never as NaN.
    assert trip["cause"] == "sensor_nan" and trip["values"]["acc_m_s2"] is None
    # From the next SYNC on the spool is commanded to the hold set-point, whatever the controller said.
    drv = core.drivers[-1]
    assert all(v == 0.0 for v in drv.spool_v[k_nan + 1:])
    # The cause is still there after a reset attempt?  The lockstep plant restarts, the fault
    # (from seq 2000) is gone, so the reset succeeds; a new run can start.
    core.handle("reset")
    assert core.state is State.IDLE and not core.status()["safety"]["hydraulics_off"]


def test_reset_is_refused_while_the_cause_is_present(rig):
    core = rig(fault="nan_acc", from_seq=0)
    core.handle("load", {"desired_acc_m_s2": burst(1.0)})
    core.handle("arm")
    core.handle("start")
    core.wait_for_state(State.FAULT)
    time.sleep(0.05)
    deadline = time.monotonic() + 10
    while True:
        try:
            core.handle("reset")
        except CommandError as exc:
            if exc.code == "refused_while_running":  # post-trip recording still closing
                assert time.monotonic() < deadline
                time.sleep(0.01)
                continue
            assert exc.code == "cause_present" and "sensor_nan" in exc.message
            break
        raise AssertionError("reset accepted with the NaN still present")
    assert core.state is State.FAULT
    core.drivers[-1].fault = None
    core.handle("reset")
    assert core.state is State.IDLE


class RunawayController:
    """A controller fault: the real controller object is stepped as usual, but the valve gets
    a constant opening, so the table runs at a steady speed towards its end stop (a speed set
    by the valve, not by any controller tuning)."""

    def __init__(self, inner, valve_cmd_v: float):
        self._inner, self.valve_cmd_v = inner, valve_cmd_v

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, d, a, p, ref_scale=1.0):
        self._inner.step(d, a, p, ref_scale)
        return self.valve_cmd_v


def runaway(valve_cmd_v: float):
    from controller.api import build_controller

    return lambda kind, dt_s, **kw: RunawayController(build_controller(kind, dt_s, **kw),
                                                      valve_cmd_v)


def push_to_the_end(rig, valve_cmd_v: float, **safety) -> tuple[ServiceCore, dict, dict]:
    core = rig(controller_factory=runaway(valve_cmd_v), recording={"post_trip_s": 1.0},
               safety=safety)
    result, rec = run(core, np.zeros(6 * RATE_HZ))
    return core, result, rec


@pytest.mark.parametrize("valve_cmd_v", [0.3, 3.2])  # about 0.14 and 1.4 m/s
def test_stroke_approach_stops_without_exceeding_the_stroke(rig, valve_cmd_v):
    core, result, rec = push_to_the_end(rig, valve_cmd_v)
    assert result["end_reason"] == "interlock:stroke"
    truth = np.abs(core.drivers[-1].true_disp_m)
    stroke = core.limits.stroke_m
    assert truth.max() < stroke - 0.01, f"table reached {truth.max():.4f} m of {stroke} m"
    assert np.max(np.abs(rec["disp_m"])) < stroke - 0.01
    # ... and it came to rest: the last 0.2 s of the post-trip record hardly move
    assert np.ptp(rec["disp_m"][-200:]) < 2e-3
    # (a valve step to 3.2 V also trips the acceleration limit first: a program stop, which a
    # runaway valve ignores; the stroke interlock is what stops it)
    trip = next(t for t in result["trips"] if t["cause"] == "stroke")
    assert trip["tier"] == "interlock"
    assert trip["values"]["predicted_stop_m"] > core.limits.stop_within_m
    # the stop begins a braking distance early: the faster, the earlier
    L, v = core.limits, abs(trip["values"]["velocity_m_s"])
    early_m = v * L.brake_latency_s + v * v / (2 * L.brake_decel_m_s2)
    assert trip["values"]["disp_m"] == pytest.approx(L.stop_within_m - early_m, abs=3e-3)


def test_without_the_velocity_prediction_the_same_push_overruns_the_stroke(rig):
    # The counter-example that shows the prediction is what keeps the table inside: a plain
    # position limit (no braking distance, no latency) trips too late at 1.4 m/s.
    core, result, _rec = push_to_the_end(rig, 3.2, brake_decel_m_s2=1e9, brake_latency_s=0.0,
                                         velocity_limit_m_s=5.0)
    assert result["end_reason"] == "interlock:stroke"
    truth = np.abs(core.drivers[-1].true_disp_m)
    assert truth.max() > core.limits.stop_within_m + 0.01


def test_operator_abort_mid_run_holds_the_valve_within_one_period(rig):
    core = rig()
    core.handle("load", {"desired_acc_m_s2": burst(30.0)})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    while core.loop.run is None or core.loop.run.controller.k < 2000:
        time.sleep(0.001)
    reply = core.handle("abort")
    assert reply["state"] == "FAULT" and reply["valve_mode"] == "hold"
    # applied at the first cycle boundary after it was posted
    assert reply["applied_cycle"] - reply["posted_cycle"] <= 1
    result = core.wait_run_finished(n0)
    assert result["end_reason"] == "interlock:operator_abort"
    rec = read_recording(result["recording"])
    codes = rec["attrs"]["state_codes"]
    k = first(rec["state"] == codes["FAULT"])
    hold = rec["attrs"]["valve_mode_codes"]["hold"]
    assert rec["valve_mode"][k - 1] == rec["attrs"]["valve_mode_codes"]["active"]
    assert np.all(rec["valve_mode"][k:] == hold)
    # the plant's spool command is the hold set-point from the very next period on
    drv = core.drivers[-1]
    assert any(v != 0.0 for v in drv.spool_v[k - 50:k])
    assert all(v == 0.0 for v in drv.spool_v[k + 1:])


# -- check, then write: on a tripping cycle the bad command never crosses the driver ---------

BAD_V = 7.25  # a command no controller of this test computes by itself


class LoggedDriver(FaultyDriver):
    """Logs, in order, what crosses the driver boundary: ("read", seq), ("write", volts) and
    ("mode", name).  A valve applies a written command on the next SYNC whatever mode change
    follows the write on a real bus, so the order at this boundary is what matters."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.calls: list[tuple[str, object]] = []

    def _open(self):
        super()._open()
        self.calls.clear()

    def _read(self, timeout_s):
        s = super()._read(timeout_s)
        self.calls.append(("read", s.seq))
        return s

    def _write(self, valve_cmd_v):
        self.calls.append(("write", valve_cmd_v))
        super()._write(valve_cmd_v)

    def _set_mode(self, mode):
        self.calls.append(("mode", mode.value))
        super()._set_mode(mode)


class BadOnSeq:
    """The real controller, except on the cycle of sample ``seq``: it then returns BAD_V
    (``how="command"``) or raises (``how="raise"``)."""

    def __init__(self, inner, driver_log: list, seq: int, how: str):
        self._inner, self._log, self.seq, self.how = inner, driver_log, seq, how

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, d, a, p, ref_scale=1.0):
        u = self._inner.step(d, a, p, ref_scale)
        reads = [v for kind, v in self._log() if kind == "read"]
        if reads and reads[-1] == self.seq:
            if self.how == "raise":
                raise FloatingPointError("controller blew up")
            return BAD_V
        return u


@pytest.mark.parametrize("fault,how,cause", [
    ("nan_acc", "command", "sensor_nan"),   # the sensor check trips on this cycle's sample
    ("stale", "command", "stale"),          # ... or the stale count reaches its limit
    (None, "raise", "loop_error"),          # the controller itself fails on this cycle
])
def test_a_tripping_cycle_never_writes_its_command(tmp_path, logs, fault, how, cause):
    seq = 1200
    holder: list[LoggedDriver] = []

    def drivers(cfg, plant, mass_kg):
        d = LoggedDriver(cfg.loop.rate_hz, mass_kg, seed=5, params=plant, fault=fault,
                         from_seq=seq)
        holder.append(d)
        return d

    def controllers(kind, dt_s, **kw):
        from controller.api import build_controller

        return BadOnSeq(build_controller(kind, dt_s, **kw), lambda: holder[-1].calls, seq, how)

    cfg = parse_config({"loop": {"clock": "lockstep"}, "safety": {"stale_timeout_s": 0.004},
                        "recording": {"dir": str(tmp_path), "post_trip_s": 0.1}})
    core = ServiceCore(cfg, driver_factory=drivers, controller_factory=controllers, isolation="thread").start()
    try:
        result, _rec = run(core, burst(3.0))
    finally:
        core.close()
    assert result["end_reason"] == f"interlock:{cause}"
    calls = holder[-1].calls
    reads = [i for i, c in enumerate(calls) if c == ("read", seq)]
    # A stale sample repeats its seq: the controller returns BAD_V on every repeat and the
    # 4th repeat (stale_timeout_s = 4 periods) trips; the earlier repeats' commands may pass
    # (nothing is known yet).  Otherwise the trip comes on the first read of ``seq``.
    i = reads[4] if fault == "stale" else reads[0]
    j = next((k for k in range(i + 1, len(calls)) if calls[k][0] == "read"), len(calls))
    tripping = calls[i + 1:j]
    assert ("write", BAD_V) not in tripping
    assert tripping and tripping[0] == ("mode", "hold"), tripping
    # and nothing but the hold set-point is ever written again
    assert all(v == 0.0 for kind, v in calls[i:] if kind == "write")
