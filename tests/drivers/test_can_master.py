"""The CANopen master against the HIL nodes on python-can's in-process ``virtual`` bus.

The simulator runs in a thread of the test process here (the two-process tests over the
loopback transport are in test_hil_process.py); faults come from its config schedule, so
every run is the same.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest

from drivers import BACKENDS, DriverIOError, DriverOpenError, Valid, get_driver_class
from drivers.can_transport import open_bus
from drivers.canopen import protocol as P
from drivers.canopen.master import CanOpenDriver
from drivers.sim import InProcessDriver
from plant_sim import faults as F
from plant_sim.hil import HilSimulator
from plant_sim.model import TablePlant
from plant_sim.params import load_plant_params

_channels = itertools.count()


class SimThread:
    def __init__(self, faults=(), seed=0, **node_ids):
        self.channel = f"test-can-master-{next(_channels)}"
        self.bus = open_bus("virtual", self.channel)
        plant = TablePlant(load_plant_params(), 0.0, control_rate_hz=1000.0, seed=seed)
        plant.advance(0.0)  # load the compiled kernels now: that holds the GIL for a while
        plant.sample()
        self.sim = HilSimulator(self.bus, plant, "lockstep", faults=F.parse_faults(list(faults)), **node_ids)
        self.thread = threading.Thread(target=self.sim.run, daemon=True)
        self.thread.start()

    def driver(self, **kw) -> CanOpenDriver:
        kw.setdefault("heartbeat_period_ms", 20)
        kw.setdefault("heartbeat_timeout_ms", 400)
        return CanOpenDriver(interface="virtual", channel=self.channel, lockstep=True, **kw)

    def close(self):
        self.sim.stop()
        self.thread.join(5)
        self.bus.shutdown()
        assert not self.thread.is_alive()


@pytest.fixture
def make_sim():
    made = []

    def make(*a, **kw):
        s = SimThread(*a, **kw)
        made.append(s)
        return s
    yield make
    for s in made:
        s.close()


@pytest.fixture
def open_drivers(request):
    """Closes every driver a test opened, and fails a passing test that left one open."""
    made: list[CanOpenDriver] = []
    failed_before = request.session.testsfailed
    yield made
    leaked = [d for d in made if d.is_open]
    for d in made:
        d.close()
    if request.session.testsfailed == failed_before:
        assert not leaked, "test left a CAN driver open"


def commands(n):
    return [0.8 * (1 if (k // 100) % 2 else -1) for k in range(n)]


def run_open_loop(d, cmds):
    out = []
    d.open()
    try:
        d.enable()
        for c in cmds:
            s = d.read(0.5)
            out.append((s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.valid))
            d.write(c)
    finally:
        d.close()
    return out


def test_registry_and_constructor_checks():
    assert BACKENDS["can"] == ("drivers.canopen.master", "CanOpenDriver")
    assert get_driver_class("can") is CanOpenDriver
    with pytest.raises(DriverOpenError, match="distinct"):
        CanOpenDriver(valve_node_id=2, lvdt_node_id=2)
    with pytest.raises(DriverOpenError, match="heartbeat"):
        CanOpenDriver(heartbeat_period_ms=300, heartbeat_timeout_ms=200)


def test_lockstep_over_virtual_bus_is_bit_identical_to_in_process(make_sim):
    cmds = commands(600)
    ref = run_open_loop(InProcessDriver(seed=11), cmds)
    got = run_open_loop(make_sim(seed=11).driver(), cmds)
    assert got == ref
    assert max(abs(r[1]) for r in ref) > 1e-3  # the table moved: the comparison means something


def test_master_frames_trace(make_sim):
    """What the master puts on the bus, byte for byte: NMT, SYNC counter, RPDO, heartbeat."""
    s = make_sim()
    spy = open_bus("virtual", s.channel)
    try:
        d = s.driver()
        d.open()
        d.enable()
        for k in range(P.SYNC_COUNTER_OVERFLOW + 2):
            d.read(0.5)
        d.write(5.0)
        d.hold()
        d.close()
        frames = []
        # The virtual bus queues a frame when it is sent, so everything sent so far is here now
        # (recv(0) stops at the end; the nodes' heartbeats go on for ever).
        while (m := spy.recv(0.0)) is not None:
            frames.append((m.arbitration_id, bytes(m.data).hex()))
    finally:
        spy.shutdown()
    assert frames[0] == (0x000, "8000")                        # all nodes to PRE-OPERATIONAL
    assert (0x000, "0101") in frames and (0x000, "0102") in frames and (0x000, "0103") in frames
    syncs = [int(data, 16) for cob, data in frames if cob == 0x080]
    assert syncs[:3] == [1, 2, 3] and syncs[239:242] == [240, 1, 2]   # 0x1019 counter wraps at 240
    rpdos = [data for cob, data in frames if cob == 0x201]
    assert "07000000" in rpdos                                   # enable: ACTIVE, setpoint 0
    assert rpdos[-3:] == ["07000020", "03000020", "01000020"]   # +5 V, then HOLD, then DISABLED (close)
    assert (0x07F, "") not in frames and any(cob == 0x77F and data == "05" for cob, data in frames)


def test_missing_node_is_open_error_naming_its_id(make_sim, open_drivers):
    s = make_sim(lvdt_node_id=5)  # the rig's LVDT answers as node 5; the master expects 2
    d = s.driver(sdo_timeout_s=0.1)
    open_drivers.append(d)
    with pytest.raises(DriverOpenError, match=r"CAN node 2 \(lvdt\) did not answer"):
        d.open()
    assert not d.is_open


def test_wrong_device_at_node_id_is_open_error(make_sim, open_drivers):
    s = make_sim(lvdt_node_id=3, accel_node_id=2)  # LVDT and accelerometer swapped on the bus
    d = s.driver()
    open_drivers.append(d)
    with pytest.raises(DriverOpenError, match=r"CAN node 2 \(lvdt\): product code 0x00020404, expected 0x00010404"):
        d.open()


def test_silent_node_is_io_error_naming_it(make_sim, open_drivers):
    s = make_sim([{"kind": "silent", "node": "lvdt", "at_sync": 30}])
    d = s.driver()
    open_drivers.append(d)
    d.open()
    d.enable()
    for _ in range(29):
        assert d.read(0.5).is_valid()
    with pytest.raises(DriverIOError, match=r"CAN node 2 \(lvdt\) is silent: no heartbeat"):
        for _ in range(200):
            d.read(0.5)
    assert d.health()["nodes"]["lvdt"]["missed_tpdo"] >= 1
    with pytest.raises(DriverIOError):  # latched: the loop cannot carry on by accident
        d.read(0.5)
    d.close()


def test_bus_off_is_io_error(make_sim, open_drivers):
    s = make_sim([{"kind": "bus_off", "at_sync": 10}])
    d = s.driver(lockstep_timeout_s=0.2)
    open_drivers.append(d)
    d.open()
    with pytest.raises(DriverIOError, match="bus-off"):
        for _ in range(50):
            d.read(0.5)
    assert d.health()["error_frames"] == 1
    d.close()


def test_dropped_and_late_frames_are_invalid_channels_not_crashes(make_sim, open_drivers):
    s = make_sim([{"kind": "drop", "node": "accel", "at_sync": 5, "value": 1000},
                  {"kind": "late", "node": "lvdt", "at_sync": 5, "value": 60000}])
    d = s.driver(lockstep_timeout_s=0.03, heartbeat_timeout_ms=2000, heartbeat_period_ms=50)
    open_drivers.append(d)
    d.open()
    samples = []
    for _ in range(8):
        samples.append(d.read(0.01))  # lockstep: the wait is max(this, lockstep_timeout_s) = 30 ms
        # A TPDO carries no SYNC number: one late enough to land in the next cycle's window
        # would pass for that cycle's.  Pausing past the delay makes every late frame arrive
        # between cycles, where the master can tell (and counts it).
        time.sleep(0.1)
    assert [x.valid for x in samples] == [Valid.ALL] * 4 + [Valid.DP] * 4, d.health()
    assert not samples[-1].is_valid()
    h = d.health()
    assert h["nodes"]["accel"]["missed_tpdo"] == 4 and h["nodes"]["lvdt"]["missed_tpdo"] == 4
    assert h["late_tpdo"] >= 3
    assert s.sim.stats()["nodes"]["accel"]["tpdo_dropped"] >= 3
    d.close()


def test_malformed_and_unexpected_frames_are_counted(make_sim, open_drivers):
    """Wrong DLC, unknown COB-ID, out-of-range value, bad status word: counted, no exception."""
    s = make_sim([{"kind": "drop", "node": "accel", "at_sync": 1, "value": 1000},
                  {"kind": "drop", "node": "valve", "at_sync": 1, "value": 1000}])
    d = s.driver(lockstep_timeout_s=0.05, heartbeat_timeout_ms=2000, heartbeat_period_ms=50)
    open_drivers.append(d)
    inj = open_bus("virtual", s.channel)
    stop = threading.Event()

    def on_sync():
        # Answers every SYNC in the same window as the real TPDOs (which are dropped for these nodes).
        while not stop.is_set():
            m = inj.recv(0.05)
            if m is not None and m.arbitration_id == 0x080:
                for cob, data in ((0x182, "010203"),                 # LVDT PV with DLC 3
                                  (0x3FF, "00"),                     # nobody's COB-ID
                                  (0x183, "ffffff7f"),               # 21475 m/s^2: out of range
                                  (0x181, "0500000000000000"),       # status word 0x0005: no state
                                  (0x702, "0505"),                   # heartbeat with DLC 2
                                  (0x083, "0010")):                  # EMCY with DLC 2
                    inj.send(can.Message(arbitration_id=cob, data=bytes.fromhex(data), is_extended_id=False))
    try:
        d.open()
        t = threading.Thread(target=on_sync, daemon=True)
        t.start()
        samples = [d.read(0.01) for _ in range(5)]
    finally:
        stop.set()
        t.join(2)
        inj.shutdown()
    h = d.health()
    assert h["bad_dlc"] >= 3 * 4 and h["unknown_cob_id"] >= 4 and h["out_of_range"] >= 4
    assert h["bad_status_word"] >= 4 and h["emcy"] == 0
    assert all(x.valid == Valid.DISP for x in samples[1:])   # only the real LVDT TPDO was good
    assert h["fault"] is None
    d.close()


def test_master_heartbeat_loss_faults_valve_and_reopen_resets_it(make_sim, open_drivers):
    s = make_sim()
    d = s.driver()
    open_drivers.append(d)
    d.open()
    d.enable()
    for _ in range(20):
        d.read(0.5)
        d.write(1.0)
    d._stop_heartbeat()  # the controller hangs: its heartbeat stops
    t_end = time.monotonic() + 5.0
    with pytest.raises(DriverIOError, match=r"EMCY 0x8130"):
        while time.monotonic() < t_end:
            d.read(0.5)
    assert s.sim.valve.state in (P.ValveState.FAULT_REACTION, P.ValveState.FAULT_HOLD)
    assert s.sim.valve.spool_command_counts() == 0     # fault reaction: hold setpoint
    assert not s.sim.supply_on                          # the hydraulics node unloaded the supply
    with pytest.raises(DriverIOError, match="EMCY 0x8130.*reopen"):
        d.enable()
    d.close()
    d.open()                                           # start-up resets the fault over SDO (TR15, TR10)
    assert d.health()["valve_state"] == "DISABLED"
    d.enable()
    assert d.read(0.5).is_valid() and d.health()["valve_state"] == "ACTIVE"
    assert s.sim.supply_on                             # switched on at start-up (frames are in order)
    d.close()


def test_transport_rules():
    with pytest.raises(DriverOpenError, match="only 127.0.0.1"):
        open_bus("remote", "ws://192.168.1.20:54701/")
    with pytest.raises(DriverOpenError, match="not allowed"):
        open_bus("udp_multicast", "239.0.0.1")
    with pytest.raises(DriverOpenError, match="unknown python-can interface"):
        open_bus("no-such-interface", "x")
    with pytest.raises(DriverOpenError, match="cannot open"):
        open_bus("remote", "ws://127.0.0.1:1/")    # nothing listens on port 1
