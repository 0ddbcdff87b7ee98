"""Interoperability with an independent CANopen implementation, the ``canopen`` library:

* ``canopen`` as master (Network + RemoteNode from the shipped EDS) drives the HIL
  simulator's nodes in another process: SDO identity and parameters, NMT, SYNC, PDOs;
* the project's master runs against ``canopen`` LocalNodes (canopen implementing the nodes).
"""

from __future__ import annotations

import itertools
import time

import canopen
import pytest

from drivers import Valid, wire
from drivers.can_transport import RemoteBusServerProcess, open_bus
from drivers.canopen import protocol as P
from drivers.canopen.master import CanOpenDriver
from plant_sim.hil import HilProcess


@pytest.fixture(scope="module")
def sim():
    with RemoteBusServerProcess(channel="test-can-interop") as srv, HilProcess(srv.url, seed=4) as hil:
        yield srv.url, hil


@pytest.fixture
def network(sim):
    net = canopen.Network(open_bus("remote", sim[0]))
    net.connect()
    nodes = {"valve": net.add_node(1, str(P.EDS_VALVE)), "lvdt": net.add_node(2, str(P.EDS_LVDT)),
             "accel": net.add_node(3, str(P.EDS_ACCEL)), "dio": net.add_node(4, str(P.EDS_DIO))}
    yield net, nodes
    for n in nodes.values():
        n.nmt.state = "PRE-OPERATIONAL"
    net.disconnect()


def test_sdo_identity_and_parameters(network):
    _, n = network
    assert n["valve"].sdo[0x1000].raw == 0x198
    assert n["lvdt"].sdo[0x1000].raw == 0x194
    assert [n["valve"].sdo[0x1018][i].raw for i in (1, 2, 3, 4)] == [0, 0x408, 0x00010000, 0x5E000001]
    assert n["accel"].sdo[0x1018][2].raw == 0x00020404
    assert n["valve"].sdo[0x1008].raw == "HIL servo valve (CiA 408)"      # segmented upload
    assert n["lvdt"].sdo[0x6132][1].raw == 7 and n["accel"].sdo[0x6132][1].raw == 5
    assert n["valve"].sdo[0x1400][1].raw == 0x201 and n["valve"].sdo[0x1800][1].raw == 0x181
    n["lvdt"].sdo[0x1017].raw = 40
    assert n["lvdt"].sdo[0x1017].raw == 40
    with pytest.raises(canopen.SdoAbortedError) as exc:
        n["lvdt"].sdo[0x1018][2].raw = 1
    assert exc.value.code == 0x06010002


def test_nmt_sync_and_pdos_with_canopen_as_master(network):
    net, n = network
    valve, lvdt = n["valve"], n["lvdt"]
    # The hydraulics output powers up off (CiA 401): a master switches the supply on.
    n["dio"].sdo[0x6200][1].raw = P.DO_HYDRAULICS_ON
    pdo_nodes = {role: node for role, node in n.items() if role != "dio"}
    for node in pdo_nodes.values():
        node.tpdo.read()            # PDO configuration over SDO, as canopen does it
    valve.rpdo.read()
    for node in n.values():
        node.nmt.state = "OPERATIONAL"
    valve.nmt.wait_for_heartbeat(2.0)
    assert valve.nmt.state == "OPERATIONAL"
    counter = itertools.count(1)
    received = {role: 0 for role in pdo_nodes}
    for role, node in pdo_nodes.items():
        node.tpdo[1].add_callback(lambda _map, role=role: received.__setitem__(role, received[role] + 1))

    def sync():
        # wait_for_reception() waits for the *next* frame, which races a TPDO that already came;
        # count receptions in callbacks instead and wait until every node has answered.
        want = {role: c + 1 for role, c in received.items()}
        net.sync.transmit(next(counter))
        deadline = time.monotonic() + 2.0
        while any(received[r] < want[r] for r in received):
            assert time.monotonic() < deadline, f"no TPDO after SYNC: {received} vs {want}"
            time.sleep(0.0005)

    sync()
    # Power-on leaves the valve in INIT (or DISABLED if another test left it there).
    assert valve.tpdo[1]["Status word"].raw in (P.ValveState.INIT.status_word, P.ValveState.DISABLED.status_word)
    valve.rpdo[1]["Control word"].raw = P.CW_ACTIVE
    valve.rpdo[1]["Spool position setpoint.Setpoint"].raw = wire.encode_valve(1.0)
    valve.rpdo[1].transmit()
    disp = []
    for _ in range(60):
        sync()
        disp.append(lvdt.tpdo[1]["AI input PV.AI input PV 1"].raw)
    assert valve.tpdo[1]["Status word"].raw == P.ValveState.ACTIVE.status_word
    assert valve.tpdo[1]["Spool position actual value.Actual value"].raw > wire.encode_valve(0.9)
    assert disp[-1] * wire.DISP_M_PER_COUNT > 1e-3          # +1 V moved the table > 1 mm in 60 ms
    assert abs(valve.tpdo[1]["Delta-P actual value Pa"].raw) < 21_000_000


def test_canopen_master_walks_the_valve_through_init_to_fault_and_reset(network):
    """INIT -> DISABLED -> HOLD -> ACTIVE -> FAULT (RPDO deadline) -> reset, driven by canopen."""
    net, n = network
    valve = n["valve"]
    valve.nmt.state = "RESET"                                     # power-on again (frames stay in order,
    status = valve.sdo[0x6041]                                    # so the next SDO sees the new node)
    assert status.raw == 0x0008                                   # INIT
    with pytest.raises(canopen.SdoAbortedError) as exc:
        valve.sdo[0x6040].raw = P.CW_ACTIVE                       # not OPERATIONAL: refused
    assert exc.value.code == 0x08000022
    valve.sdo[0x6040].raw = P.CW_DISABLED
    assert status.raw == 0x0009                                   # DISABLED (TR2)
    assert valve.sdo[0x6042].raw == 1 and valve.sdo[0x6043].raw == 2   # bus setpoint, spool position
    valve.sdo[0x1400][5].raw = 150                                # RPDO deadline 150 ms
    valve.tpdo.read()
    valve.rpdo.read()
    valve.nmt.state = "OPERATIONAL"
    got = []
    valve.tpdo[1].add_callback(lambda m: got.append(m["Status word"].raw))
    counter = itertools.count(1)

    def sync() -> int:
        k = len(got)
        net.sync.transmit(next(counter))
        deadline = time.monotonic() + 2.0
        while len(got) == k:
            assert time.monotonic() < deadline, "no valve TPDO after SYNC"
            time.sleep(0.0005)
        return got[-1]

    def command(cw: int, volts: float = 0.0) -> int:
        valve.rpdo[1]["Control word"].raw = cw
        valve.rpdo[1]["Spool position setpoint.Setpoint"].raw = wire.encode_valve(volts)
        valve.rpdo[1].transmit()
        return sync()

    assert command(P.CW_HOLD) == 0x000B                           # HOLD (TR3)
    assert command(P.CW_ACTIVE, 0.5) == 0x000F                    # ACTIVE (TR4)
    time.sleep(0.6)                                               # no RPDO for 600 ms > 150 ms
    assert [sync(), sync()] == [0x0007, 0x0003]                   # FAULT_REACTION once, then FAULT_HOLD
    assert [e.code for e in valve.emcy.log][-1:] == [0x8250]      # with its reason
    assert command(P.CW_ACTIVE, 0.5) == 0x0003                    # a control word cannot leave it
    assert command(P.CW_DISABLED) == 0x0001                       # TR15: FAULT_DISABLED
    assert command(P.CW_DISABLED | P.CW_RESET_FAULT) == 0x0009    # rising edge of R: DISABLED (TR10)
    deadline = time.monotonic() + 2.0
    while valve.emcy.log[-1].code != 0x0000:                      # error reset EMCY
        assert time.monotonic() < deadline
        time.sleep(0.001)
    valve.sdo[0x1400][5].raw = 0


# -- the project's master against canopen's LocalNode -----------------------------------------
class LocalRig:
    """Three canopen LocalNodes from the shipped EDS on a virtual bus, answering SYNC with
    their TPDOs; the valve's status follows the CiA 408 state machine of the RPDO's control word."""

    def __init__(self, channel: str):
        self.net = canopen.Network(open_bus("virtual", channel))
        self.net.connect()
        self.valve = self.net.create_node(1, str(P.EDS_VALVE))
        self.lvdt = self.net.create_node(2, str(P.EDS_LVDT))
        self.accel = self.net.create_node(3, str(P.EDS_ACCEL))
        for node in (self.valve, self.lvdt, self.accel):
            node.tpdo.read(from_od=True)
            node.nmt.state = "PRE-OPERATIONAL"
        self.valve.rpdo.read(from_od=True)
        self.valve.rpdo.subscribe()
        self.dio = self.net.create_node(4, str(P.EDS_DIO))
        self.dio.rpdo.read(from_od=True)
        self.dio.rpdo.subscribe()
        self.dio.nmt.state = "PRE-OPERATIONAL"
        self.state, self.cw_prev = P.ValveState.INIT, P.CW_INIT
        self.valve.add_read_callback(self.on_read)
        self.valve.add_write_callback(self.on_write)
        self.k = 0
        self.net.subscribe(0x080, self.on_sync)

    def on_read(self, index, subindex, od):
        return self.state.status_word if index == 0x6041 else None

    def on_write(self, index, subindex, od, data):
        if index == 0x6040:  # SDO control word: the state machine runs at once
            cw = od.decode_raw(data)
            self.state = P.next_state(self.state, cw, self.cw_prev)
            self.cw_prev = cw

    def on_sync(self, can_id, data, timestamp):
        if self.valve.nmt.state != "OPERATIONAL":
            return
        cw = self.valve.rpdo[1]["Control word"].raw
        self.state = P.next_state(self.state, cw, self.cw_prev)
        self.cw_prev = cw
        self.k += 1
        self.valve.tpdo[1]["Status word"].raw = self.state.status_word
        self.valve.tpdo[1]["Delta-P actual value Pa"].raw = 1000 * self.k
        self.lvdt.tpdo[1]["AI input PV.AI input PV 1"].raw = 10 * self.k
        self.accel.tpdo[1]["AI input PV.AI input PV 1"].raw = -5 * self.k
        for node in (self.valve, self.lvdt, self.accel):
            node.tpdo[1].transmit()

    def close(self):
        self.net.disconnect()


def test_project_master_against_canopen_local_nodes():
    rig = LocalRig("test-can-interop-local")
    d = CanOpenDriver(interface="virtual", channel="test-can-interop-local", heartbeat_period_ms=20,
                      heartbeat_timeout_ms=500, lockstep_timeout_s=1.0, lockstep=True)
    try:
        d.open()
        assert d.health()["nodes"]["valve"]["product_code"] == 0x408
        assert rig.valve.sdo[0x1017].raw == 20                           # the master configured it
        assert rig.valve.sdo[0x1016][1].raw == P.heartbeat_consumer_entry(0x7F, 500)
        assert rig.valve.sdo[0x1019].raw == 240 and rig.valve.sdo[0x1006].raw == 0   # 0x1006 not armed
        assert rig.lvdt.sdo[0x1006].raw == 0
        assert rig.dio.sdo[0x6206][1].raw == 1 and rig.dio.sdo[0x6207][1].raw == 0
        time.sleep(0.05)
        assert rig.dio.rpdo[1]["Write output 8-bit.Write output 1"].raw == 1   # supply on at start-up
        d.set_hydraulics(False)
        time.sleep(0.05)
        assert rig.dio.rpdo[1]["Write output 8-bit.Write output 1"].raw == 0   # hydraulics off
        assert d.health()["hydraulics"] == "off"
        d.enable()
        samples = [d.read(0.5) for _ in range(5)]
        assert all(s.valid == Valid.ALL for s in samples)
        k0 = rig.k - 4
        assert [s.disp_m for s in samples] == [wire.decode_disp(10 * (k0 + i)) for i in range(5)]
        assert [s.acc_m_s2 for s in samples] == [wire.decode_acc(-5 * (k0 + i)) for i in range(5)]
        assert [s.dp_pa for s in samples] == [1000.0 * (k0 + i) for i in range(5)]
        assert d.health()["valve_state"] == "ACTIVE" and rig.state is P.ValveState.ACTIVE
        d.write(2.5)
        time.sleep(0.05)
        assert rig.valve.rpdo[1]["Spool position setpoint.Setpoint"].raw == wire.encode_valve(2.5)
    finally:
        d.close()
        rig.close()
