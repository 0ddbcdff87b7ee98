"""End to end: the real ServiceCore (sim driver) behind the OperatorServer, driven by the
OperatorClient and ``shaketable ctl`` over 127.0.0.1 -- the wiring ``shaketable serve`` uses."""

from __future__ import annotations

import dataclasses
import random
import time

import numpy as np
import pytest
import structlog
import zmq

from controller import cli
from controller.service import protocol as P
from controller.service.client import OperatorClient
from controller.service.config import ConfigError, parse_config
from controller.service.core import ServiceCore
from controller.service.lifecycle import State
from controller.service.server import OperatorSecurityError, OperatorServer

pytestmark = pytest.mark.timeout(180)


def pulse(n: int = 2000, rate_hz: float = 1000.0, peak_m_s2: float = 0.5) -> list[float]:
    """A short smooth 2 Hz burst: a desired acceleration small enough for any controller."""
    t = np.arange(n) / rate_hz
    return (peak_m_s2 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / t[-1]) ** 2).tolist()


@pytest.fixture(autouse=True)
def logs():
    with structlog.testing.capture_logs() as captured:
        yield captured


class Service:
    """ServiceCore + OperatorServer wired as in controller.service.main, on loopback ports."""

    def __init__(self, tmp_path, **sections):
        sections.setdefault("loop", {"clock": "lockstep"})
        sections.setdefault("recording", {"dir": str(tmp_path / "runs")})
        cfg = parse_config(sections)
        self.core = ServiceCore(cfg)
        op = dataclasses.replace(cfg.operator, command_endpoint="tcp://127.0.0.1:*",
                                 telemetry_endpoint="tcp://127.0.0.1:*")
        self.server = OperatorServer(self.core, op)
        self.core.on_event = self.server.on_event
        self.core.on_telemetry = self.server.on_telemetry
        self.core.start()
        self.server.start()

    def client(self, **kw) -> OperatorClient:
        kw.setdefault("timeout_s", 10.0)
        return OperatorClient(self.server.command_endpoint, **kw)

    def close(self):
        try:
            self.server.stop()           # raises if an operator socket leaked
        finally:
            self.core.close()


@pytest.fixture
def service(tmp_path):
    s = Service(tmp_path)
    yield s
    s.close()


def wait_event(sub, name: str, timeout_s: float = 30.0) -> tuple[dict, list]:
    """The first ``event.<name>`` message, and the telemetry samples seen meanwhile."""
    deadline = time.monotonic() + timeout_s
    samples = []
    while time.monotonic() < deadline:
        m = sub.recv(0.5)
        if m is None:
            continue
        if m.topic == P.TOPIC_TELEMETRY:
            samples.append(m.data)
        elif m.topic == P.TOPIC_EVENT + b"." + name.encode():
            return m.data, samples
    raise AssertionError(f"no {name} event within {timeout_s} s")


def test_a_run_through_the_operator_interface(service):
    with service.client() as c, c.subscribe(service.server.telemetry_endpoint) as sub:
        assert sub.snapshot.ok and sub.snapshot.state == "IDLE"
        assert c.check("ping")["pong"] is True
        loaded = c.check("load", desired_acc_m_s2=pulse(), name="pulse", controller="mrac+tvc")
        assert (loaded["record"], loaded["n_samples"]) == ("pulse", 2000)
        assert c.call("arm").state == "ARMED"
        started = c.call("start")
        assert started.ok and started.state == "RUNNING" and started.result["run_id"]
        ended, samples = wait_event(sub, "run_ended")
        assert ended["end_reason"] == "completed" and ended["run_id"] == started.result["run_id"]
        assert samples, "no telemetry during the run"
        for key in ("t_s", "state", "acc_des_m_s2", "acc_meas_m_s2", "disp_m", "valve_cmd_v", "gains"):
            assert key in samples[-1], key
        service.core.wait_for_state(State.ARMED, 10)
        status = c.call("status")
        assert status.state == "ARMED" and status.result["last_run"]["end_reason"] == "completed"
        assert c.call("disarm").state == "IDLE"


def test_core_refusals_come_back_with_their_codes_and_change_nothing(service):
    with service.client() as c:
        assert c.call("disarm").error_code == "illegal_transition"
        assert c.call("reset").error_code == "illegal_transition"
        assert c.call("load", record="kobe", desired_acc_m_s2=pulse(100)).error_code == "bad_args"
        assert c.call("load", desired_acc_m_s2=pulse(), controller="pid").error_code == "bad_args"
        assert c.call("set_params", params={"nosuch.key": 1.0}).error_code == "bad_args"
        c.check("arm")
        r = c.call("start")
        assert (r.ok, r.error_code, r.state) == (False, "not_loaded", "ARMED")
    assert service.core.state.value == "ARMED"


def test_a_repeated_arm_is_executed_once_by_the_real_core(service):
    frame = P.encode_request("console:1", "arm")
    ctx = zmq.Context()
    replies = []
    try:
        for _ in range(2):
            s = ctx.socket(zmq.REQ)
            s.linger = 0
            s.connect(service.server.command_endpoint)
            s.send(frame)
            assert s.poll(10_000, zmq.POLLIN)
            replies.append(P.decode_reply(s.recv()))
            s.close()
    finally:
        ctx.term()
    # executed twice, the second arm would have been refused (already ARMED)
    assert replies[0] == replies[1] and replies[0].ok and replies[0].state == "ARMED"


def test_junk_does_not_disturb_the_real_core(service):
    rng = random.Random(7)
    with service.client() as c:
        c.check("arm")
        ctx = zmq.Context()
        s = ctx.socket(zmq.DEALER)
        s.linger = 0
        try:
            s.connect(service.server.command_endpoint)
            for _ in range(200):
                s.send_multipart([b"", rng.randbytes(rng.randint(1, 200))])
                assert s.poll(5000, zmq.POLLIN)
                assert not P.decode_reply(s.recv_multipart()[1]).ok
        finally:
            s.close()
            ctx.term()
        assert c.call("status").state == "ARMED" and service.core.loop.alive


def test_ctl_status_against_the_real_core(service, capsys):
    with service.client() as c:
        c.check("load", desired_acc_m_s2=pulse(), name="pulse", mass_kg=1000.0)
    assert cli.main(["ctl", "status", "--endpoint", service.server.command_endpoint]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("state        IDLE, up ") and "1000 Hz, clock lockstep" in lines[0]
    peak = max(abs(a) for a in pulse())
    assert lines[1] == ("loaded       pulse x1, controller mrac+tvc, specimen 1000 kg, 2000 samples, "
                        f"peak {peak:.4g} m/s^2")
    assert any(line.startswith("timing       period p50 ") for line in lines)
    assert "safety       flags none; latched none" in lines
    assert lines[-1] == "last trip    none"


def test_get_and_set_params_through_ctl(service, capsys):
    ep = ("--endpoint", service.server.command_endpoint)
    assert cli.main(["ctl", "get-params", *ep, "tvc_paper.k_dr"]) == 0
    assert capsys.readouterr().out.split() == ["tvc_paper.k_dr", "37.5"]
    assert cli.main(["ctl", "set-params", *ep, "tvc_paper.k_dr=30"]) == 0
    assert capsys.readouterr().out.splitlines() == ["set_params: ok; state IDLE", "  tvc_paper.k_dr  30"]
    assert cli.main(["ctl", "set-params", *ep, "tvc_paper.nope=1"]) == 1
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "bad_args" in err


# -- the console disappears mid-run ----------------------------------------------------------
def test_a_vanished_console_does_not_stop_the_run_by_default(tmp_path):
    svc = Service(tmp_path, loop={"clock": "timer"})
    try:
        with svc.client() as c:
            c.check("load", desired_acc_m_s2=pulse(1500), name="pulse")
            c.check("arm")
            c.check("start")
        # the console is gone (socket and context closed); the run goes on to its end
        ended = svc.core.wait_run_finished(0, timeout_s=30)
        assert ended["end_reason"] == "completed"
    finally:
        svc.close()


def test_with_an_operator_heartbeat_a_silent_console_stops_the_run_and_pings_keep_it(tmp_path):
    svc = Service(tmp_path, loop={"clock": "timer"}, operator={"heartbeat_timeout_s": 0.5})
    try:
        with svc.client() as c:
            c.check("load", desired_acc_m_s2=pulse(2000), name="pulse")
            c.check("arm")
            c.check("start")
            t_end = time.monotonic() + 30
            while svc.core.runs_completed == 0 and time.monotonic() < t_end:
                c.check("ping")                       # what `ctl watch` does every second
                time.sleep(0.1)
            assert svc.core.last_run["end_reason"] == "completed"
            svc.core.wait_for_state(State.ARMED, 10)
            c.check("start")
        ended = svc.core.wait_run_finished(1, timeout_s=30)    # now silent: program stop
        assert ended["end_reason"] != "completed"
        assert "heartbeat" in str(ended).lower()
    finally:
        svc.close()


def test_startup_errors_are_config_errors_for_a_one_line_report(service):
    assert issubclass(OperatorSecurityError, ConfigError)
    with pytest.raises(ConfigError, match="operator.command_endpoint"):
        OperatorServer(service.core, dataclasses.replace(
            service.core.config.operator, command_endpoint=service.server.command_endpoint)).start()
