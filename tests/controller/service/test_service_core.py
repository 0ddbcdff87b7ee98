"""ServiceCore in lockstep with the real controllers and the in-process plant: commands,
refusals, recordings, the stop ramp, parameters, events and telemetry."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import structlog

from controller.recentre import load_recentre_params
from controller.service.config import parse_config, to_dict
from controller.service.core import CommandError, ServiceCore
from controller.service.lifecycle import State
from controller.service.recorder import CHANNELS, read_recording

RATE_HZ = 1000


def motion(seconds: float, amp_m_s2: float = 1.5, f_hz: float = 2.0) -> np.ndarray:
    """A smooth burst that starts and ends at rest."""
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    return amp_m_s2 * np.sin(2 * np.pi * f_hz * t) * np.sin(np.pi * t / seconds) ** 2


@pytest.fixture
def logs():
    with structlog.testing.capture_logs() as captured:
        yield captured


@pytest.fixture
def make_core(tmp_path, logs):
    made = []

    def make(**sections):
        data = {"loop": {"clock": "lockstep"}, "recording": {"dir": str(tmp_path / "runs")},
                "driver": {"sim": {"seed": 11}}}
        for k, v in sections.items():
            data.setdefault(k, {}).update(v)
        events, telemetry = [], []
        core = ServiceCore(parse_config(data), on_event=events.append,
                           on_telemetry=telemetry.append)
        core.events, core.telemetry = events, telemetry
        made.append(core)
        return core.start()

    yield make
    for c in made:
        c.close()


def run_to_end(core: ServiceCore, desired: np.ndarray, **load) -> dict:
    core.handle("load", {"desired_acc_m_s2": desired, **load})
    if core.state is State.IDLE:
        core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    return core.wait_run_finished(n0, timeout_s=60)


def wait_progress(core: ServiceCore, k: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        run = core.status()["run"]
        if run is not None and run["k"] >= k:
            return
        assert time.monotonic() < deadline, "run made no progress"
        time.sleep(0.001)


REFUSALS: list[str] = []


def refused(core: ServiceCore, command: str, code: str, args: dict | None = None) -> None:
    REFUSALS.append(command)
    before = core.state
    with pytest.raises(CommandError) as info:
        core.handle(command, args)
    assert info.value.code == code, info.value
    assert core.state is before


def test_a_run_records_every_channel_with_units_and_provenance(make_core):
    core = make_core()
    desired = motion(3.0)
    result = run_to_end(core, desired, controller="mrac+tvc", mass_kg=2500.0, name="burst")
    assert result["end_reason"] == "completed" and result["trips"] == []
    rec = read_recording(result["recording"])
    n = desired.size
    # after the motion, the return to centre (controller/recentre.py) is recorded too
    assert rec["t_s"].size == n + round(load_recentre_params().duration_s * RATE_HZ)
    for name, unit, _dtype, _desc in CHANNELS:
        assert rec[name].size == rec["t_s"].size, name
        assert rec["units"][name] == unit, name
    assert rec["units"]["acc_m_s2"] == "m/s^2" and rec["units"]["valve_cmd_v"] == "V"
    assert set(rec["signals"]) == set(rec["attrs"]["signal_names"])
    for gain, unit in (("ku", "1"), ("kp_disp_1_s2", "1/s^2"), ("kp_vel_1_s", "1/s")):
        assert rec["units"][f"signals/{gain}"] == unit
    assert np.ptp(rec["signals"]["ku"][:n]) > 0, "the adaptive gain K_u must adapt"
    np.testing.assert_array_equal(rec["desired_acc_m_s2"][:n], desired)
    np.testing.assert_array_equal(rec["motion"]["desired_acc_m_s2"], desired)
    np.testing.assert_array_equal(rec["cycle"], np.arange(rec["t_s"].size))
    a = rec["attrs"]
    assert a["complete"] is True or a["complete"] == 1
    assert a["end_reason"] == "completed" and a["n_samples"] == rec["t_s"].size
    assert a["config"] == to_dict(core.config)
    assert a["controller_kind"] == "mrac+tvc" and "mrac_gains" in a["controller_params"]
    assert a["record_name"] == "burst" and a["record_provenance"]["source"] == "array"
    assert a["specimen_mass_kg"] == 2500.0 and a["rate_hz"] == RATE_HZ
    assert len(a["git_revision"]) == 40 or a["git_revision"] == "unknown"
    assert a["safety_limits"]["stop_within_m"] == pytest.approx(0.23)
    states = {a["state_codes"][s]: s for s in a["state_codes"]}
    assert states[int(rec["state"][0])] == "RUNNING" and states[int(rec["state"][-1])] == "STOPPING"
    assert {e["event"] for e in rec["events"]} >= {"run_started", "state_changed", "run_ended"}
    assert np.all(rec["valve_mode"][:n] == a["valve_mode_codes"]["active"])
    assert core.status()["valve_mode"] == "hold" and core.state is State.ARMED


def test_refused_commands_change_nothing(make_core, logs):
    REFUSALS.clear()
    core = make_core()
    refused(core, "start", "illegal_transition")
    for cmd in ("disarm", "stop", "reset"):
        refused(core, cmd, "illegal_transition")
    refused(core, "fly", "unknown_command")
    refused(core, "arm", "bad_args", {"now": True})
    refused(core, "load", "bad_args", {"desired_acc_m_s2": [0.0, 1.0], "scale": -1.0})
    refused(core, "load", "bad_args", {"desired_acc_m_s2": [0.0, 1.0], "controller": "pid"})
    refused(core, "load", "bad_args", {"desired_acc_m_s2": [0.0, math.nan]})
    refused(core, "load", "bad_args", {"desired_acc_m_s2": [0.0, 1.0], "mass_kg": "heavy"})
    refused(core, "load", "bad_args", {"record": "no-such-record-xyz"})
    refused(core, "load", "bad_args", {})
    refused(core, "set_params", "bad_args", {"params": {"mrac_gains.no_such": 1.0}})
    core.handle("arm")
    for cmd in ("arm", "stop", "reset"):
        refused(core, cmd, "illegal_transition")
    refused(core, "start", "not_loaded")
    core.handle("load", {"desired_acc_m_s2": motion(30.0)})
    core.handle("start")
    wait_progress(core, 100)
    for cmd in ("arm", "disarm", "start", "reset"):
        refused(core, cmd, "illegal_transition")
    refused(core, "load", "refused_while_running", {"desired_acc_m_s2": [0.0, 1.0]})
    refused(core, "set_params", "refused_while_running", {"params": {"mrac_gains.gamma_u": 1.0}})
    assert core.state is State.RUNNING
    core.handle("abort")
    assert core.state is State.FAULT
    for cmd in ("arm", "disarm", "start", "stop"):
        refused(core, cmd, "illegal_transition")
    refused(core, "load", "illegal_transition", {"desired_acc_m_s2": [0.0, 1.0]})
    assert core.loop.alive
    n_refusals = sum(1 for e in logs if e["event"] == "command_refused")
    assert n_refusals == len(REFUSALS) == 28
    # one log line per state change, trip or run; never one per cycle
    assert len(logs) < 80


def test_bad_input_never_kills_the_service(make_core):
    core = make_core()
    for command, args in ((None, None), (123, {}), ("load", "not-a-map"), ("load", {"record": 5}),
                          ("load", {"desired_acc_m_s2": [[1.0, 2.0]]}),
                          ("load", {"desired_acc_m_s2": "abc"}),
                          ("set_params", {"params": []}), ("set_params", {"params": {"x": "y"}})):
        with pytest.raises(CommandError):
            core.handle(command, args)  # type: ignore[arg-type]
    assert core.handle("ping")["pong"] is True and core.loop.alive
    result = run_to_end(core, motion(1.0))
    assert result["end_reason"] == "completed"


def test_graceful_stop_ramps_the_reference_then_holds(make_core):
    core = make_core(safety={"stop_ramp_s": 0.5, "stop_settle_s": 0.1})
    core.handle("load", {"desired_acc_m_s2": motion(20.0)})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    wait_progress(core, 3000)
    core.handle("stop")
    result = core.wait_run_finished(n0)
    assert result["end_reason"] == "stopped" and result["trips"] == []
    rec = read_recording(result["recording"])
    codes = rec["attrs"]["state_codes"]
    running = rec["state"] == codes["RUNNING"]
    stopping = rec["state"] == codes["STOPPING"]
    assert np.all(rec["ref_scale"][running] == 1.0)
    ramp = rec["ref_scale"][stopping]
    assert ramp[0] == 1.0 and np.all(np.diff(ramp) <= 0) and ramp[-1] == 0.0
    n_ramp = int(np.count_nonzero((ramp > 0) & (ramp < 1)))
    assert abs(n_ramp - 0.5 * RATE_HZ) <= 2
    # at zero reference: the settle, then the return to centre, then the hold
    assert int(np.count_nonzero(ramp == 0.0)) == pytest.approx(
        (0.1 + load_recentre_params().duration_s) * RATE_HZ, abs=2)
    # the reference given to the controller is the motion times the ramp
    k = np.flatnonzero(stopping)
    np.testing.assert_allclose(rec["desired_acc_m_s2"][k], rec["motion"]["desired_acc_m_s2"][k] * ramp)
    assert core.state is State.ARMED and core.status()["valve_mode"] == "hold"


def test_status_reports_timing_and_safety(make_core):
    core = make_core()
    run_to_end(core, motion(1.0))
    st = core.handle("status")
    assert st["state"] == "ARMED" and st["loop_alive"]
    for series in ("period", "wake_latency", "compute"):
        assert set(st["timing"][series]) == {"p50_us", "p99_us", "max_us", "n"}
    assert st["timing"]["compute"]["n"] > 1000 and st["timing"]["overruns"] == 0
    assert st["safety"]["latched"] == [] and st["last_run"]["end_reason"] == "completed"
    assert st["loaded"]["n_samples"] == 1000


def test_set_params_applies_to_the_next_run_and_rejects_bad_values(make_core):
    core = make_core()
    before = core.handle("get_params")["params"]["mrac_gains"]["gamma_u"]
    res = core.handle("set_params", {"params": {"mrac_gains.gamma_u": before * 2}})
    assert res["params"]["mrac_gains"]["gamma_u"] == before * 2
    refused(core, "set_params", "bad_args", {"params": {"mrac_gains.ku0": 1e6}})
    assert core.handle("get_params")["params"]["mrac_gains"]["gamma_u"] == before * 2
    result = run_to_end(core, motion(1.0))
    rec = read_recording(result["recording"])
    assert rec["attrs"]["controller_params"]["mrac_gains"]["gamma_u"] == before * 2


def test_events_and_decimated_telemetry_reach_the_callbacks(make_core):
    core = make_core()
    t0 = time.monotonic()
    result = run_to_end(core, motion(5.0))
    wall_s = time.monotonic() - t0
    names = [e["event"] for e in core.events]
    assert names.count("run_started") == 1 and names.count("run_ended") == 1
    ended = next(e for e in core.events if e["event"] == "run_ended")
    assert ended["recording"] == result["recording"]
    moves = [(e["from"], e["to"]) for e in core.events if e["event"] == "state_changed"]
    assert moves == [("IDLE", "ARMED"), ("ARMED", "RUNNING"), ("RUNNING", "STOPPING"),
                     ("STOPPING", "ARMED")]
    assert core.telemetry, "no telemetry"
    tel = core.telemetry[0]
    for key in ("state", "t_s", "k", "acc_des_m_s2", "acc_meas_m_s2", "disp_m", "disp_ref_m",
                "dp_pa", "valve_cmd_v", "gains"):
        assert key in tel
    assert set(tel["gains"]) == {"kp_disp_1_s2", "kp_vel_1_s", "ku"}
    # decimated in wall time: never more than the configured rate (plus the first sample)
    assert len(core.telemetry) <= core.config.operator.telemetry_rate_hz * wall_s + 2


def test_heartbeat_timeout_triggers_a_program_stop(make_core):
    # Timer clock: the run takes real time by construction, whatever the machine's speed.
    # (a generous overrun streak: the host is shared, and this test is not about overruns)
    core = make_core(loop={"clock": "timer", "max_consecutive_overruns": 1000},
                     operator={"heartbeat_timeout_s": 0.3},
                     safety={"stop_ramp_s": 0.2, "stop_settle_s": 0.05})
    core.handle("load", {"desired_acc_m_s2": motion(30.0, amp_m_s2=0.5)})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    result = core.wait_run_finished(n0, timeout_s=20)
    assert result["end_reason"] == "program_stop:heartbeat"
    assert [t["cause"] for t in result["trips"]] == ["heartbeat"]
    assert core.state is State.ARMED


def test_without_heartbeat_a_silent_console_does_not_stop_the_run(make_core):
    core = make_core(loop={"clock": "timer", "max_consecutive_overruns": 1000},
                     safety={"stop_settle_s": 0.05})
    core.handle("load", {"desired_acc_m_s2": motion(1.5, amp_m_s2=0.5)})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    result = core.wait_run_finished(n0, timeout_s=20)
    assert result["end_reason"] == "completed"
