"""The operator path under hostile and careless use: commands that must never wait, record
files that must never be read, parameters outside their ranges, values that are not JSON,
counters that share a name, a stale state in `ctl watch`, start-up problems in `status`."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading

import numpy as np
import pytest
import structlog

from controller.service import commands as C
from controller.service.client import OperatorClient
from controller.service.config import parse_config
from controller.service.core import CommandError, ServiceCore
from controller.service.lifecycle import State
from controller.service.server import OperatorServer
from test_service_core import logs, make_core, motion, run_to_end  # noqa: F401 -- fixtures

ANY_PORT = "tcp://127.0.0.1:*"


def refused(core: ServiceCore, cmd: str, args: dict) -> CommandError:
    with pytest.raises(CommandError) as info:
        core.handle(cmd, args)
    return info.value


# -- abort, stop and ping never wait behind another command --------------------------------
@pytest.fixture
def slow_load_service(tmp_path):
    """A lockstep core behind a real server whose `load` blocks in the controller build until
    the test releases it: the stand-in for a slow record read."""
    from controller.service.prepare import default_controller_factory

    entered, release = threading.Event(), threading.Event()

    builds = []

    def factory(kind, dt_s, **kw):
        if threading.current_thread().name == "operator-worker":
            builds.append(kind)
            if not release.is_set():
                entered.set()
                release.wait(30.0)
        return default_controller_factory(kind, dt_s, **kw)

    cfg = parse_config({"loop": {"clock": "lockstep"}, "recording": {"dir": str(tmp_path / "runs")},
                        "operator": {"command_endpoint": ANY_PORT, "telemetry_endpoint": ANY_PORT}})
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg, controller_factory=factory)
        core.worker_builds = builds
        server = OperatorServer(core, dataclasses.replace(cfg.operator))
        core.on_event, core.on_telemetry = server.on_event, server.on_telemetry
        core.start()
        server.start()
        try:
            yield server, core, entered, release
        finally:
            release.set()
            server.stop()
            core.close()


def test_abort_ping_and_status_are_answered_while_a_load_is_busy(slow_load_service):
    server, core, entered, release = slow_load_service
    loader = OperatorClient(server.command_endpoint, timeout_s=30.0, retries=0)
    result = {}
    t = threading.Thread(target=lambda: result.setdefault(
        "load", loader.call("load", desired_acc_m_s2=[0.0, 0.1, 0.0], name="pulse")))
    t.start()
    assert entered.wait(10.0), "load never reached the controller build"
    with OperatorClient(server.command_endpoint, timeout_s=2.0, retries=0) as c:
        assert c.call("ping").ok
        assert c.call("status").result["state"] == "IDLE"
        reply = c.call("abort")
        assert reply.ok and reply.state == "FAULT", reply
        # Taken at the next cycle boundary after it was posted.
        assert reply.result["applied_cycle"] - reply.result["posted_cycle"] <= 1
    assert t.is_alive(), "the load finished early; the test proved nothing"
    release.set()
    t.join(30.0)
    loader.close()
    assert "load" in result          # the slow command still got its answer
    assert core.state is State.FAULT


def _dealer(server):
    import zmq

    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(server.command_endpoint)
    return sock


def _send(sock, rid: str, cmd: str, args: dict | None = None) -> None:
    from controller.service import protocol as P
    sock.send_multipart([b"", P.encode_request(rid, cmd, args or {})])


def _recv(sock, timeout_ms: int = 10_000):
    from controller.service import protocol as P
    assert sock.poll(timeout_ms), "no reply"
    return P.decode_reply(sock.recv_multipart()[-1])


def test_a_retry_of_a_command_in_the_worker_runs_once_and_both_get_the_reply(slow_load_service):
    server, core, entered, release = slow_load_service
    a, b = _dealer(server), _dealer(server)
    args = {"desired_acc_m_s2": [0.0, 0.1, 0.0], "name": "pulse"}
    _send(a, "console:1", "load", args)
    assert entered.wait(10.0)
    _send(b, "console:1", "load", args)          # the Lazy Pirate retry, from a new socket
    release.set()
    ra, rb = _recv(a), _recv(b)
    assert ra.ok and rb == ra
    assert core.loaded is not None and core.loaded.name == "pulse"
    assert len(core.worker_builds) == 1          # executed once
    a.close(0)
    b.close(0)


def test_a_full_worker_queue_answers_busy_and_executes_nothing(slow_load_service):
    from controller.service.server import MAX_QUEUED_COMMANDS

    server, core, entered, release = slow_load_service
    sock = _dealer(server)
    _send(sock, "console:1", "load", {"desired_acc_m_s2": [0.0, 0.1, 0.0], "name": "pulse"})
    assert entered.wait(10.0)
    for i in range(2, MAX_QUEUED_COMMANDS + 1):
        _send(sock, f"console:{i}", "get_params")
    _send(sock, "console:999", "set_params", {"params": {"mrac_gains.ku0": 0.9}})
    busy = _recv(sock)
    assert not busy.ok and busy.error_code == "busy" and busy.id == "console:999"
    release.set()
    replies = [_recv(sock) for _ in range(MAX_QUEUED_COMMANDS)]
    assert all(r.ok for r in replies)
    assert core.handle("get_params")["params"]["mrac_gains"]["ku0"] != 0.9
    sock.close(0)


def test_every_reply_has_the_fields_the_table_declares(make_core):  # noqa: F811
    core = make_core()
    script = [("ping", {}), ("status", {}), ("get_params", {}),
              ("set_params", {"params": {"mrac_gains.ku0": 0.9}}),
              ("load", {"desired_acc_m_s2": motion(0.3), "name": "burst"}), ("arm", {}),
              ("disarm", {}), ("arm", {}), ("start", {}), ("abort", {})]
    for cmd, args in script:
        result = core.handle(cmd, args)
        assert set(result) == set(C.COMMANDS[cmd].reply), (cmd, sorted(result))
    core.wait_run_finished(0, timeout_s=60)
    assert set(core.handle("reset", {})) == set(C.COMMANDS["reset"].reply)


def test_the_json_schema_carries_the_tables_ranges():
    schema = C.json_schema()
    scale = schema["$defs"]["LoadArgs"]["properties"]["scale"]
    assert (scale["exclusiveMinimum"], scale["maximum"]) == (0.0, 10.0)
    assert schema["$defs"]["LoadArgs"]["additionalProperties"] is False
    assert schema["commands"]["abort"]["allowed"] == sorted(s.value for s in State)
    json.dumps(schema)


def test_every_immediate_command_is_named_in_the_table():
    assert {c.name for c in C.COMMANDS.values() if c.immediate} == {"ping", "status", "stop", "abort"}


# -- record files ----------------------------------------------------------------------------
@pytest.fixture
def records(tmp_path):
    d = tmp_path / "records"
    d.mkdir()
    t = np.arange(0.0, 3.0, 0.01)
    np.savetxt(d / "burst.txt", 0.05 * np.sin(2 * np.pi * 1.5 * t) * np.sin(np.pi * t / 3.0) ** 2)
    return d


@pytest.fixture
def rcore(make_core, records):  # noqa: F811
    return make_core(controller={"records_dir": str(records), "max_record_bytes": 64 * 1024})


def test_a_text_record_in_the_records_directory_loads(rcore):
    r = rcore.handle("load", {"record": "burst.txt", "units": "g", "dt_s": 0.01})
    assert r["n_samples"] > 0


@pytest.mark.parametrize("path", ["/dev/zero", "/etc/shadow", "/etc/passwd", "/proc/self/mem",
                                  "/no/such/file.txt", "../outside.txt"])
def test_paths_outside_the_records_directory_are_refused_alike(rcore, records, path):
    (records.parent / "outside.txt").write_text("secret-outside-content 1 2 3\n")
    err = refused(rcore, "load", {"record": path, "units": "g", "dt_s": 0.01})
    assert err.code == "bad_args"
    assert "not a motion name and not a file under the records directory" in err.message
    # The same words for a path that exists and one that does not: nothing is revealed.
    assert "no such" not in err.message and "secret" not in err.message and "root:" not in err.message


def test_a_symlink_out_of_the_records_directory_is_refused(rcore, records):
    os.symlink("/etc/passwd", records / "link.txt")
    err = refused(rcore, "load", {"record": "link.txt", "units": "g", "dt_s": 0.01})
    assert "not a file under the records directory" in err.message and "root:" not in err.message


def test_a_fifo_in_the_records_directory_is_refused_without_blocking(rcore, records):
    os.mkfifo(records / "pipe.txt")
    err = refused(rcore, "load", {"record": "pipe.txt", "units": "g", "dt_s": 0.01})
    assert err.code == "bad_args" and "not a regular file" in err.message


def test_a_record_file_above_the_size_limit_is_refused_before_reading(rcore, records):
    (records / "big.txt").write_text("0.01\n" * 20000)    # 100 kB > the 64 KiB configured
    err = refused(rcore, "load", {"record": "big.txt", "units": "g", "dt_s": 0.01})
    assert "max_record_bytes" in err.message


def test_a_content_error_never_quotes_the_content(rcore, records):
    (records / "bad.txt").write_text("0.01\n0.02\nhunter2-password\n")
    err = refused(rcore, "load", {"record": "bad.txt", "units": "g", "dt_s": 0.01})
    assert "line 3" in err.message and "hunter2" not in err.message


@pytest.mark.parametrize("extra", [{"units": "g"}, {"dt_s": 0.01}, {"column": 1}])
def test_reader_options_for_a_named_motion_are_refused(rcore, extra):
    err = refused(rcore, "load", {"record": "nacc1", **extra})
    assert err.code == "bad_args" and "manifest does not name" in err.message


# -- set_params ranges --------------------------------------------------------------------------
def test_every_settable_parameter_has_a_range():
    from controller.params import load_controller_params
    from controller.service.param_ranges import RANGES, check_value

    p = load_controller_params()
    for section in ("generator", "tvc_paper", "blend", "mrac", "mrac_alone", "tvc_tuned", "mrac_gains"):
        fields = {f.name for f in dataclasses.fields(getattr(p, section))}
        assert fields == set(RANGES[section]), section
        for name in fields:      # the shipped values are inside their ranges
            check_value(f"{section}.{name}", getattr(getattr(p, section), name))


def _bad_values():
    from controller.service.param_ranges import RANGES

    for section, keys in RANGES.items():
        for name, (lo, hi, _, lo_open) in keys.items():
            yield f"{section}.{name}", 1e30
            yield f"{section}.{name}", -1e30
            if lo_open:
                yield f"{section}.{name}", lo
            if lo >= 0:
                yield f"{section}.{name}", -1.0


def test_values_outside_a_range_are_refused(make_core):  # noqa: F811
    """1e30, -1e30, 0 where zero is excluded and a negative value where the range starts at 0,
    for every settable key: each refused, naming the key, and nothing changed."""
    core = make_core()
    before = core.handle("get_params")["params"]
    cases = list(_bad_values())
    assert len(cases) > 100
    for key, value in cases:
        err = refused(core, "set_params", {"params": {key: value}})
        assert err.code == "bad_args" and key in err.message, (key, value, err)
    assert core.handle("get_params")["params"] == before


def test_get_params_shows_the_ranges(make_core):  # noqa: F811
    ranges = make_core().handle("get_params")["ranges"]
    assert ranges["mrac.command_limit_v"] == "> 0 and <= 10 [V]"


# -- NaN, infinity and the counters ---------------------------------------------------------------
def test_telemetry_events_and_status_hold_no_nan_and_distinct_counters(make_core):  # noqa: F811
    core = make_core()
    run_to_end(core, motion(0.5))
    assert core.telemetry and core.events
    for msg in core.telemetry + core.events + [core.status()]:
        json.dumps(msg, allow_nan=False)     # raises on NaN or inf
    assert all("loop_cycle" in t and "cycle" not in t for t in core.telemetry)
    changes = [e for e in core.events if e["event"] == "state_changed"]
    assert changes and all("loop_cycle" in e and "cycle" not in e for e in changes)
    assert core.telemetry[0]["disp_ref_m"] is None or math.isfinite(core.telemetry[0]["disp_ref_m"])


def test_a_trip_names_its_counter_supervisor_cycle(make_core):  # noqa: F811
    core = make_core()
    core.handle("arm")
    core.handle("abort")
    trip = core.status()["safety"]["trips"][-1]
    assert "supervisor_cycle" in trip and "cycle" not in trip


def test_json_log_lines_write_nan_as_null(capsys):
    from controller.service.config import LoggingConfig, configure_logging

    configure_logging(LoggingConfig(format="json"))
    try:
        structlog.get_logger("t").info("probe", x=math.nan, y=[-math.inf, 1.0])
    finally:
        structlog.reset_defaults()
    line = capsys.readouterr().err.strip().splitlines()[-1]
    rec = json.loads(line, parse_constant=lambda c: pytest.fail(f"log line holds {c}"))
    assert rec["x"] is None and rec["y"] == [None, 1.0]


# -- status for an operator console, and start-up problems -----------------------------------------
def test_status_has_the_console_block(make_core):  # noqa: F811
    core = make_core()
    st = core.status()
    assert st["valve_mode"] == "disabled" and st["hydraulics"] == {"output": "on", "off_output": False}
    assert st["limits"]["stroke_m"] == pytest.approx(core.limits.stroke_m)
    assert st["problems"] == []
    core.handle("arm")
    assert core.status()["valve_mode"] == "hold"


def test_an_unwritable_recording_directory_is_reported_at_start(make_core, tmp_path, logs):  # noqa: F811
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    core = make_core(recording={"dir": str(blocker / "runs")})
    problems = core.status()["problems"]
    assert any("recording directory" in p and "a-file" in p for p in problems)
    assert any(e["event"] == "startup_problem" for e in logs)


def test_a_daq_backend_without_nidaqmx_is_reported_at_start(tmp_path, logs):  # noqa: F811
    import importlib.util
    if importlib.util.find_spec("nidaqmx") is not None:
        pytest.skip("nidaqmx is installed here")
    from drivers.rig import DEFAULT_RIG_PATH

    cfg = parse_config({"loop": {"clock": "driver"}, "driver": {"backend": "daq"},
                        "rig": {"path": str(DEFAULT_RIG_PATH)},
                        "recording": {"dir": str(tmp_path / "runs")}})
    core = ServiceCore(cfg).start()
    try:
        assert any("nidaqmx" in p for p in core.status()["problems"])
        assert any(e["event"] == "startup_problem" and "nidaqmx" in e["problem"] for e in logs)
    finally:
        core.close()


# -- ctl watch: the state comes from events as well as telemetry -------------------------------------
def test_watch_shows_the_state_of_the_last_event_not_of_a_stale_sample():
    from controller.service.ctl import StateTracker, format_watch

    tr = StateTracker("ARMED")
    tr.on_telemetry({"state": "RUNNING", "loop_cycle": 4000})
    tr.on_event({"event": "state_changed", "from": "RUNNING", "to": "STOPPING", "loop_cycle": 5000})
    tr.on_event({"event": "state_changed", "from": "STOPPING", "to": "ARMED", "loop_cycle": 7250})
    # A sample taken before the end, published after the events (lockstep sends no later one).
    stale = {"state": "RUNNING", "loop_cycle": 7200, "t_s": 7.2}
    tr.on_telemetry(stale)
    assert tr.state == "ARMED"
    assert format_watch(stale, tr.state, 0.1)[0].split() == ["state", "ARMED"]
    tr.on_telemetry({"state": "RUNNING", "loop_cycle": 9000})   # a new run: telemetry counts again
    assert tr.state == "RUNNING"


def test_ctl_status_shows_the_valve_and_the_problems():
    from controller.service import protocol as P
    from controller.service.ctl import format_status

    reply = P.Reply("c:1", True, "IDLE", 0, result={
        "state": "IDLE", "valve_mode": "disabled", "hydraulics": {"output": "on", "off_output": False},
        "problems": ["recording: recording directory /x is not writable; start will be refused"]})
    lines = format_status(reply).splitlines()
    assert "valve        disabled" in lines and "hydraulics   on" in lines
    assert any(line.startswith("PROBLEM") and "/x is not writable" in line for line in lines)
