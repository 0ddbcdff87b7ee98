"""End to end through the service: ``ServiceCore`` + ``OperatorServer`` (the wiring of
``shaketable serve``) with the CAN backend, driven over ZeroMQ on 127.0.0.1, against the HIL
simulator in its own process on the loopback CAN transport.

* a lockstep run over CAN records what the same run against the in-process plant records
  (NRMS equal within 1e-6; the samples are in fact bit-identical);
* killing the simulator mid-run trips the controller on heartbeat loss and the recording is
  intact;
* killing the controller (``shaketable serve`` in a process, SIGKILL) puts the simulated
  valve to hold and the table comes to rest;
* faults injected in the simulator trip the supervisor.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from controller.metrics import nrms_time_pct
from controller.service.client import OperatorClient
from controller.service.recorder import read_recording
from drivers.can_transport import RemoteBusServerProcess
from drivers.canopen import protocol as P
from plant_sim.hil import HilProcess
from valve_peer import assert_at_rest, valve_node, wait_fault_hold

pytestmark = pytest.mark.timeout(240)


def pulse(n: int, rate_hz: float = 1000.0, peak_m_s2: float = 0.5) -> list[float]:
    t = np.arange(n) / rate_hz
    return (peak_m_s2 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / t[-1]) ** 2).tolist()


def can_table(url: str) -> dict:
    return {"interface": "remote", "channel": url, "lockstep": True, "heartbeat_period_ms": 25,
            "heartbeat_timeout_ms": 300}


@pytest.fixture(scope="module")
def bus_server():
    with RemoteBusServerProcess(channel="test-hil-service") as srv:
        yield srv


@pytest.fixture
def service(operator_service):
    """make(driver_section, **sections) -> (client, core): a lockstep service behind the operator server."""

    def make(driver: dict, **sections):
        return operator_service({"loop": {"clock": "lockstep"}, "driver": driver, **sections},
                                timeout_s=20.0)

    return make


def wait_run_end(client: OperatorClient, run_id: str, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        last = client.check("status").get("last_run") or {}
        if last.get("run_id") == run_id:
            return last
        assert time.monotonic() < deadline, "run did not end"
        time.sleep(0.05)


def one_run(client: OperatorClient, desired: list[float]) -> tuple[dict, dict]:
    client.check("load", desired_acc_m_s2=desired, name="pulse", controller="mrac+tvc")
    client.check("arm")
    run_id = client.check("start")["run_id"]
    last = wait_run_end(client, run_id)
    return last, read_recording(last["recording"])


def test_lockstep_run_over_can_records_what_the_in_process_run_records(bus_server, service):
    desired = pulse(3000)
    c_sim, _ = service({"backend": "sim", "sim": {"seed": 21}})
    ref_last, ref = one_run(c_sim, desired)
    with HilProcess(bus_server.url, seed=21):
        c_can, core = service({"backend": "can", "can": can_table(bus_server.url)})
        last, rec = one_run(c_can, desired)
        assert core.driver.health()["backend"] == "can"
        # The valve's CiA 408 state, its fault reason and the hydraulics output reach `status`.
        drv = c_can.check("status")["driver"]
        assert drv["valve_state"] in ("DISABLED", "HOLD", "ACTIVE") and drv["valve_fault"] is None
        assert drv["valve_local"] is False and drv["hydraulics"] == "on"
    assert ref_last["end_reason"] == last["end_reason"] == "completed"
    n = len(desired)
    run = rec["state"] == rec["attrs"]["state_codes"]["RUNNING"]
    run_ref = ref["state"] == ref["attrs"]["state_codes"]["RUNNING"]
    assert run.sum() == run_ref.sum() == n
    nrms_can = nrms_time_pct(rec["desired_acc_m_s2"][run], rec["acc_m_s2"][run])
    nrms_sim = nrms_time_pct(ref["desired_acc_m_s2"][run_ref], ref["acc_m_s2"][run_ref])
    assert abs(nrms_can - nrms_sim) < 1e-6
    for ch in ("acc_m_s2", "disp_m", "dp_pa", "valve_cmd_v"):
        assert np.array_equal(rec[ch][run], ref[ch][run_ref]), ch
    assert np.all(rec["valid"][run] == 7)


def test_killing_the_simulator_mid_run_trips_on_heartbeat_loss_and_keeps_the_recording(bus_server, service):
    sim = HilProcess(bus_server.url, seed=3)
    try:
        c, core = service({"backend": "can", "can": can_table(bus_server.url)})
        c.check("load", desired_acc_m_s2=pulse(7000), name="pulse", controller="mrac+tvc")
        c.check("arm")
        run_id = c.check("start")["run_id"]
        deadline = time.monotonic() + 60
        while c.check("status").get("driver", {}).get("sync_sent", 0) < 1500:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        sim.kill()
        last = wait_run_end(c, run_id)
    finally:
        sim.close()
    assert last["end_reason"].startswith("interlock:"), last
    rec = read_recording(last["recording"])
    n_run = int(np.count_nonzero(rec["state"] == rec["attrs"]["state_codes"]["RUNNING"]))
    assert 1000 <= n_run < 7000
    assert np.all(np.isfinite(rec["acc_m_s2"][:n_run]))
    text = json.dumps(rec["events"]) + json.dumps(last)
    assert "no heartbeat" in text or "silent" in text, text[-2000:]


def test_injected_fault_trips_the_supervisor(bus_server, service, tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text(textwrap.dedent("""
        [[faults]]
        kind = "silent"
        node = "accel"
        at_sync = 800
    """))
    with HilProcess(bus_server.url, seed=4, config=cfg):
        c, core = service({"backend": "can", "can": can_table(bus_server.url)})
        c.check("load", desired_acc_m_s2=pulse(5000), name="pulse", controller="mrac+tvc")
        c.check("arm")
        last = wait_run_end(c, c.check("start")["run_id"])
        assert last["end_reason"].startswith("interlock:"), last
        assert last["trips"], last
        assert c.check("status")["state"] == "FAULT"
    rec = read_recording(last["recording"])
    n_run = int(np.count_nonzero(rec["state"] == rec["attrs"]["state_codes"]["RUNNING"]))
    assert 790 <= n_run <= 900          # tripped within the heartbeat timeout of SYNC 800


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill_mid_run(bus_server, tmp_path, kill_loop_too: bool) -> int:
    """Run a pulse on `shaketable serve` over CAN, kill the service with SIGKILL mid-run (and
    its loop process too, with ``kill_loop_too``: the control PC is gone); the loop's pid."""
    cmd_port, tel_port = _free_port(), _free_port()
    cfg = tmp_path / "serve.toml"
    table = ", ".join(f"{k} = {json.dumps(v)}" for k, v in can_table(bus_server.url).items())
    cfg.write_text(textwrap.dedent(f"""
        [loop]
        clock = "lockstep"
        [driver]
        backend = "can"
        can = {{ {table} }}
        [recording]
        dir = "{tmp_path / 'runs'}"
        [operator]
        command_endpoint = "tcp://127.0.0.1:{cmd_port}"
        telemetry_endpoint = "tcp://127.0.0.1:{tel_port}"
    """))
    serve = subprocess.Popen([sys.executable, "-m", "controller.cli", "serve", "--config", str(cfg)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    loop_pid = 0
    try:
        with OperatorClient(f"tcp://127.0.0.1:{cmd_port}", timeout_s=20.0, retries=2) as c:
            c.check("load", desired_acc_m_s2=pulse(7000, peak_m_s2=1.0), name="pulse",
                    controller="mrac+tvc")
            c.check("arm")
            c.check("start")
            deadline = time.monotonic() + 60
            while (st := c.check("status")).get("driver", {}).get("sync_sent", 0) < 2000:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            loop_pid = st["loop_pid"]
            assert st["isolation"] == "process" and loop_pid != serve.pid
    finally:
        if kill_loop_too and loop_pid:
            os.kill(loop_pid, signal.SIGKILL)
        serve.kill()
        serve.wait(10)
    return loop_pid


def _gone(pid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_killing_the_service_mid_run_lets_its_loop_process_stop_the_table_in_order(bus_server, tmp_path):
    # The loop process sees its service gone (end of the request pipe) and does what a
    # shutdown does: valve safe, run ended, driver closed, exit; it never drives on alone.
    with HilProcess(bus_server.url, seed=7):
        loop_pid = _kill_mid_run(bus_server, tmp_path, kill_loop_too=False)
        assert _gone(loop_pid, 10.0), "the loop process outlived its service"
        with valve_node(bus_server.url) as valve:
            assert valve.sdo[0x6041].raw != P.ValveState.ACTIVE.status_word
            assert_at_rest(valve)


def test_killing_the_controller_mid_run_holds_the_valve_and_the_table_comes_to_rest(bus_server, tmp_path):
    # Both processes gone at once (the control PC died): the valve's own heartbeat consumer
    # (CiA 301) notices and takes the fault reaction.
    with HilProcess(bus_server.url, seed=6) as sim:
        _kill_mid_run(bus_server, tmp_path, kill_loop_too=True)
        with valve_node(bus_server.url) as valve:
            wait_fault_hold(valve)
            assert_at_rest(valve)


def test_a_node_missing_at_start_up_is_named_and_the_service_stays_idle(bus_server, service):
    """No simulator on the bus: the driver's open fails naming the node id; the service
    stays IDLE (nothing moved, nothing to latch), says why in its status, and refuses to arm
    with the same reason until the node answers."""
    from controller.service.client import CommandRefused

    c, core = service({"backend": "can", "can": can_table(bus_server.url)})
    deadline = time.monotonic() + 60
    while not (c.check("status").get("driver") or {}).get("open_error"):
        assert time.monotonic() < deadline, "the failed open was not reported"
        time.sleep(0.1)
    st = c.check("status")
    assert st["state"] == "IDLE"
    assert "CAN node 1" in st["driver"]["open_error"]
    with pytest.raises(CommandRefused) as exc:
        c.check("arm")
    assert exc.value.code == "driver_unavailable" and "CAN node 1" in str(exc.value)
    assert c.check("status")["state"] == "IDLE"
    assert c.check("ping") is not None   # the service keeps answering
    # On a rig the operator declares the specimen mass; it sets the limits and the recording's
    # metadata and leaves the driver alone.
    driver = core.driver
    c.check("load", desired_acc_m_s2=pulse(500), name="pulse", mass_kg=7500.0)
    assert c.check("status")["specimen_mass_kg"] == 7500.0 and core.driver is driver
