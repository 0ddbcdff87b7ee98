"""Master and HIL simulator in two real processes over the loopback CAN transport
(python-can-remote server in a third process on 127.0.0.1, OS-chosen port).

Deterministic: lockstep mode and fixed seeds; no assertion depends on how fast this machine is.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import canopen
import pytest

from drivers import DriverIOError, Valid
from drivers.can_transport import RemoteBusServerProcess, open_bus
from drivers.canopen import protocol as P
from drivers.canopen.master import CanOpenDriver
from drivers.sim import InProcessDriver
from plant_sim.hil import HilProcess
from valve_peer import valve_node, wait_fault_hold


@pytest.fixture(scope="module")
def server():
    with RemoteBusServerProcess(channel="test-hil-process") as srv:
        yield srv


def master(url: str, **kw) -> CanOpenDriver:
    kw.setdefault("lockstep", True)
    kw.setdefault("heartbeat_timeout_ms", 300)
    return CanOpenDriver(interface="remote", channel=url, heartbeat_period_ms=25, **kw)


#: For the tests of determinism, not of heartbeats: heartbeats run on the wall clock even in
#: lockstep, and a loaded machine has delayed one past 300 ms (a spurious "silent node").
ROOMY_HB = {"heartbeat_timeout_ms": 2000}


def script(n: int) -> list[float]:
    """An open-loop command sequence: steps, a ramp and a sine-like wiggle [V]."""
    out = []
    for k in range(n):
        if k < n // 3:
            out.append(0.6 if (k // 150) % 2 else -0.6)
        elif k < 2 * n // 3:
            out.append(-1.0 + 2.0 * (k - n // 3) / (n // 3))
        else:
            out.append(0.4 * ((k % 40) - 20) / 20)
    return out


def run(driver, cmds):
    rows = []
    driver.open()
    try:
        driver.enable()
        for c in cmds:
            s = driver.read(0.5)
            rows.append((s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.valid, s.seq))
            driver.write(c)
    finally:
        driver.close()
    return rows


def test_lockstep_over_can_is_bit_identical_to_in_process(server):
    cmds = script(1500)
    ref = run(InProcessDriver(seed=42, specimen_mass_kg=500.0), cmds)
    with HilProcess(server.url, seed=42, args=("--specimen-mass-kg", 500.0)) as sim:
        got = run(master(server.url, **ROOMY_HB), cmds)
        again = run(master(server.url, **ROOMY_HB), cmds)   # a second session on the same simulator process
    assert len(got) == len(ref) == 1500
    assert got == ref            # exact float equality, sample by sample
    assert again == ref          # NMT start restarts the plant and its noise stream
    assert max(abs(r[1]) for r in ref) > 5e-3 and len({r[1] for r in ref}) > 500


def test_scheduled_stiffness_drop_changes_the_response_from_that_sync(server, tmp_path):
    cfg = tmp_path / "sim.toml"
    cfg.write_text(textwrap.dedent("""
        [plant]
        specimen_mass_kg = 2000.0
        [[faults]]
        kind = "stiffness"
        at_sync = 400
        value = 0.1
    """))
    cmds = script(900)
    ref = run(InProcessDriver(seed=5, specimen_mass_kg=2000.0), cmds)
    with HilProcess(server.url, seed=5, config=cfg) as sim:
        got = run(master(server.url, **ROOMY_HB), cmds)
    assert got[:400] == ref[:400]       # identical until the damage ...
    assert got[401:] != ref[401:]       # ... and different after it
    assert all(g[4] == Valid.ALL for g in got)


def test_killing_the_simulator_mid_run_is_heartbeat_loss(server):
    sim = HilProcess(server.url, seed=1)
    d = master(server.url)
    try:
        d.open()
        d.enable()
        for _ in range(200):
            d.read(0.5)
            d.write(0.2)
        sim.kill()
        t0 = time.monotonic()
        with pytest.raises(DriverIOError, match=r"CAN node \d \((valve|lvdt|accel)\) is silent: no heartbeat"):
            for _ in range(100):
                d.read(0.5)
        assert time.monotonic() - t0 < 5.0     # the lockstep read timeout (2 s) was not waited out
        assert d.health()["fault"]
    finally:
        d.close()
        sim.close()


_CONTROLLER = """
import sys, time
from drivers.canopen.master import CanOpenDriver
d = CanOpenDriver(interface="remote", channel=sys.argv[1], lockstep=True,
                  heartbeat_period_ms=25, heartbeat_timeout_ms=300)
d.open(); d.enable()
k = 0
while True:
    d.read(0.5); d.write(0.5); k += 1
    if k == 300:
        print("running", flush=True)
"""


def test_killing_the_controller_mid_run_holds_the_valve_and_the_table_comes_to_rest(server):
    with HilProcess(server.url, seed=2) as sim:
        ctl = subprocess.Popen([sys.executable, "-c", _CONTROLLER, server.url], stdout=subprocess.PIPE, text=True)
        try:
            assert ctl.stdout.readline().strip() == "running"
        finally:
            ctl.kill()
            ctl.wait(10)
            ctl.stdout.close()
        with valve_node(server.url) as valve:
            wait_fault_hold(valve)
            time.sleep(0.5)   # the simulator's own clock runs the plant on, at the hold setpoint
            v1 = valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_VEL].raw
            d1 = valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_DISP].raw
            time.sleep(0.3)
            d2 = valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_DISP].raw
            assert abs(v1) < 2000                           # < 2 mm/s: at rest
            # At hold the centring spring still loads the closed valve, and leakage
            # (C_tc + K_c) lets the table creep home at well under 1 mm/s from where it was
            # when the controller died (0.66 mm/s from 66 mm): at rest, not frozen.
            assert abs(d2 - d1) < 5000                      # < 0.5 mm in 0.3 s
            assert d1 > 10_000                              # it had moved > 1 mm under the controller


def test_runtime_fault_injection_over_sdo(server):
    """A third party writes a node's fault object while the master runs: the LVDT sticks."""
    with HilProcess(server.url, seed=9) as sim:
        d = master(server.url)
        net = canopen.Network(open_bus("remote", server.url))
        net.connect()
        try:
            d.open()
            d.enable()
            lvdt = net.add_node(2, str(P.EDS_LVDT))
            before = []
            for _ in range(200):
                before.append(d.read(0.5).disp_m)
                d.write(0.5)
            lvdt.sdo[P.OD_FAULTS][P.SENSOR_FAULT_SUB_STUCK].raw = 1
            after = []
            for _ in range(200):
                after.append(d.read(0.5).disp_m)
                d.write(0.5)
            assert len(set(before)) > 50
            assert len(set(after)) == 1       # stuck: the same count every SYNC
        finally:
            d.close()
            net.disconnect()


def test_realtime_mode_sync_driven(server):
    """Real-time mode: the simulator's clock advances the plant; SYNC only samples."""
    with HilProcess(server.url, mode="realtime", seed=3) as sim:
        # A loaded machine may leave a gap of tens of ms between RPDOs; this test is not about
        # the valve's RPDO deadline (the next one is), so give it room.
        d = master(server.url, lockstep=False, rpdo_timeout_ms=500, **ROOMY_HB)
        d.open()
        try:
            d.enable()
            period = 1e-3
            due = time.monotonic()
            rows = []
            for k in range(500):
                due += period
                s = d.read(0.2)     # a loaded machine may be slow; the figures are in bench
                rows.append(s)
                d.write(0.5)
                left = due - time.monotonic()
                if left > 0:
                    time.sleep(left)
        finally:
            d.close()
    assert all(r.valid == Valid.ALL for r in rows)
    assert not d.lockstep and not d.paces_loop
    assert rows[-1].disp_m > rows[0].disp_m + 1e-3     # +0.5 V drives the table positive
    assert rows[-1].t_s > rows[0].t_s


def test_a_hung_loop_in_real_time_is_caught_by_the_valves_rpdo_deadline(server):
    """The heartbeat comes from the bus's periodic task and outlives a hung loop; the valve's
    RPDO deadline monitoring (0x1400.5) is what holds the table then."""
    with HilProcess(server.url, mode="realtime", seed=8) as sim:
        # Roomy, for a loaded machine: the RPDO deadline is 500 ms and the hang 1.5 s; the
        # heartbeat timeout 2 s (the nodes' consumers run on the wall clock, and a late
        # heartbeat task once made the DIO node's heartbeat EMCY come first).  The hang starts
        # when the loop below stops writing, so the checks of the running valve that follow
        # must take well under the deadline: the SDO client's node (and its EDS) is made first.
        d = master(server.url, lockstep=False, rpdo_timeout_ms=500, **ROOMY_HB)
        with valve_node(server.url) as valve:
            try:
                d.open()
                d.enable()
                for _ in range(200):
                    d.read(0.2)
                    d.write(0.2)     # 0.09 m/s: the 0.5 s deadline adds 45 mm, far from the stroke
                    time.sleep(0.001)
                hung_at = time.monotonic()
                assert valve.sdo[0x6041].raw == P.ValveState.ACTIVE.status_word, \
                    f"checked {1e3 * (time.monotonic() - hung_at):.0f} ms after the last command"
                moving_um_s = valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_VEL].raw
                time.sleep(1.5)                      # the loop hangs: no SYNC, no RPDO; heartbeat goes on
                assert valve.sdo[0x6041].raw == P.ValveState.FAULT_HOLD.status_word
                assert valve.sdo[0x1400][5].raw == 500
                # The fault reaction reached the physics without a SYNC: hold setpoint 0 V, table at rest.
                assert moving_um_s > 2000 and abs(valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_VEL].raw) < 0.02 * moving_um_s
                deadline = time.monotonic() + 2.0
                while "0x8250" not in str(d.health()["valve_fault"]):
                    assert time.monotonic() < deadline, d.health()
                    time.sleep(0.05)
                with pytest.raises(DriverIOError, match="EMCY 0x8250"):
                    d.read(0.2)
            finally:
                d.close()
