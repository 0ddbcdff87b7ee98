"""CiA 408 / CiA 301 conformance of the CANopen master against the HIL nodes (virtual bus,
simulator in a thread, lockstep): every power-on state of the valve, local control, device
and control mode, malformed SDO answers at start-up, EMCY classes, the fault reset, 0x1006 /
0x1019, and the hydraulics output.  The simulator's objects are read and written by the
``canopen`` library as an independent client where the bus is the way to see them."""

from __future__ import annotations

import time

import can
import canopen
import pytest

from drivers import DriverIOError, DriverOpenError
from drivers.canopen import protocol as P
from plant_sim.sdo_server import ABORT_GENERAL, SdoAbort
from test_can_master import make_sim  # noqa: F401  (the simulator fixture, shared)

S = P.ValveState


@pytest.fixture
def drivers_():
    made = []
    yield made
    for d in made:
        d.close()


def opened(s, made, **kw):
    d = s.driver(**kw)
    made.append(d)
    d.open()
    return d


@pytest.mark.parametrize("power_on", [S.INIT, S.FAULT_INIT, S.FAULT_DISABLED, S.FAULT_HOLD, S.FAULT_REACTION])
def test_open_brings_the_valve_to_disabled_from_any_power_on_state(make_sim, drivers_, power_on):
    s = make_sim()
    s.sim.valve.state = power_on
    s.sim.valve._fault_from = S.HOLD
    d = opened(s, drivers_)
    assert d.health()["valve_state"] == "DISABLED" and s.sim.valve.state is S.DISABLED
    d.enable()
    d.read(0.5)
    assert d.read(0.5).is_valid() and s.sim.valve.state is S.ACTIVE


def test_local_control_is_refused_at_start(make_sim, drivers_):
    s = make_sim()
    s.sim.valve.store.values[(P.OD_LOCAL, 0)] = 1
    with pytest.raises(DriverOpenError, match=r"CAN node 1 \(valve\) is in local control \(0x604F = 1\)"):
        opened(s, drivers_)


def test_local_control_while_running_is_a_clear_io_error(make_sim, drivers_):
    s = make_sim()
    d = opened(s, drivers_)
    d.enable()
    for _ in range(3):
        d.read(0.5)
    assert d.health()["valve_state"] == "ACTIVE"
    s.sim.valve.store.values[(P.OD_LOCAL, 0)] = 1     # someone turns the valve's local switch
    with pytest.raises(DriverIOError, match=r"valve\) is in local control \(status word bit 4\)"):
        d.read(0.5)
    assert d.health()["valve_local"] is True


def test_device_and_control_mode_are_checked_and_set_at_start(make_sim, drivers_):
    s = make_sim()
    store = s.sim.valve.store
    store.values[(P.OD_DEVICE_MODE, 0)] = 2       # setpoint from the analog input
    store.values[(P.OD_CONTROL_MODE, 0)] = 1      # open-loop spool control
    opened(s, drivers_)
    assert store.values[(P.OD_DEVICE_MODE, 0)] == P.DEVICE_MODE_BUS
    assert store.values[(P.OD_CONTROL_MODE, 0)] == P.CONTROL_MODE_SPOOL_POSITION


def test_a_valve_refusing_the_control_mode_is_an_open_error_naming_it(make_sim, drivers_):
    s = make_sim()
    store = s.sim.valve.store
    store.values[(P.OD_CONTROL_MODE, 0)] = 1

    def refuse(value):
        raise SdoAbort(ABORT_GENERAL)
    store.on_write[(P.OD_CONTROL_MODE, 0)] = refuse
    with pytest.raises(DriverOpenError, match=r"CAN node 1 \(valve\) refused writing 2 to 0x6043"):
        opened(s, drivers_)


@pytest.mark.parametrize("mangle,match", [
    (lambda r: r[:5], r"CAN node 3 \(accel\): malformed SDO answer reading 0x1018.2"),         # short frame
    (lambda r: bytes([0x4F]) + r[1:], r"CAN node 3 \(accel\).*0x1018.2"),                     # 1 byte for a UINT32
    (lambda r: bytes([0x43]) + bytes(r[1:3]) + b"\x09" + r[4:], r"CAN node 3 \(accel\).*0x1018.2"),  # another sub-index
])
def test_malformed_sdo_answers_at_start_are_open_errors_naming_node_and_object(make_sim, drivers_, mangle, match):
    s = make_sim()
    node = s.sim.accel
    handle = node.sdo.handle

    def bad(req):
        resp = handle(req)
        return mangle(resp) if req[0] == 0x40 and req[1:4] == bytes([0x18, 0x10, 0x02]) else resp
    node.sdo.handle = bad
    d = s.driver(sdo_timeout_s=0.1)
    drivers_.append(d)
    with pytest.raises(DriverOpenError, match=match):
        d.open()
    assert not d.is_open


def test_one_stray_frame_is_a_warning_not_a_fault(make_sim, drivers_):
    """A wrong-length frame on the valve's RPDO COB-ID makes the valve send EMCY 0x8210; the
    master logs it and goes on."""
    s = make_sim()
    d = opened(s, drivers_)
    d.enable()
    spy = can.Bus(interface="virtual", channel=s.channel)
    try:
        for _ in range(3):
            d.read(0.5)
            d.write(0.2)
        spy.send(can.Message(arbitration_id=0x201, data=b"\x07\x00", is_extended_id=False))
        for _ in range(5):
            d.read(0.5)
            d.write(0.2)
    finally:
        spy.shutdown()
    h = d.health()
    assert h["emcy"] == 1 and h["emcy_warnings"] == 1 and h["fault"] is None and h["valve_fault"] is None
    assert h["nodes"]["valve"]["last_emcy"] == (P.EMCY_PDO_LENGTH, P.ERROR_REGISTER_COMMUNICATION)
    assert h["valve_state"] == "ACTIVE"


def test_a_running_fault_is_shown_with_its_reason_and_reset_by_disable(make_sim, drivers_):
    s = make_sim()
    d = opened(s, drivers_)
    net = canopen.Network(can.Bus(interface="virtual", channel=s.channel))
    net.connect()
    try:
        valve = net.add_node(1, str(P.EDS_VALVE))
        d.enable()
        for _ in range(5):
            d.read(0.5)
            d.write(0.3)
        # The valve's RPDO-deadline reaction, made between two SYNCs (no clock involved).
        s.sim.valve.fault_reaction("RPDO deadline expired", P.EMCY_RPDO_TIMEOUT, 0x11)
        with pytest.raises(DriverIOError, match=r"valve\) .*EMCY 0x8250 RPDO deadline expired .*disable\(\) resets it"):
            d.read(0.5)
        h = d.health()
        assert h["valve_state"] in ("FAULT_REACTION", "FAULT_HOLD") and "0x8250" in h["valve_fault"]
        with pytest.raises(DriverIOError, match="disable\\(\\) resets it first"):
            d.enable()
        d.disable()                            # CiA 408: rising edge of bit R at the DISABLED level
        d.read(0.5)
        d.read(0.5)
        h = d.health()
        assert h["valve_state"] == "DISABLED" and h["valve_fault"] is None and h["fault_resets"] == 1
        assert valve.sdo[0x6041].raw == S.DISABLED.status_word      # as an independent client reads it
        d.enable()
        d.read(0.5)
        assert d.read(0.5).is_valid() and d.health()["valve_state"] == "ACTIVE"
    finally:
        net.disconnect()


def test_sync_counter_and_cycle_period_follow_cia301(make_sim, drivers_):
    s = make_sim()
    d = opened(s, drivers_)
    for node in (s.sim.valve, s.sim.lvdt, s.sim.accel):
        assert node.store.values[(0x1019, 0)] == 240
        assert node.store.values[(0x1006, 0)] == 0     # no SYNC-loss EMCY armed on any node
    d.close()
    s.sim.lvdt.store.values[(0x1006, 0)] = 5000         # configured by someone else
    s.sim.lvdt.store.values[(0x1019, 0)] = 16
    d.open()                                            # 0x1019 needs 0x1006 = 0 around the write
    assert s.sim.lvdt.store.values[(0x1019, 0)] == 240 and s.sim.lvdt.store.values[(0x1006, 0)] == 5000
    d.close()
    d.open()                                            # 240 already: not rewritten (it would be refused)
    assert d.read(0.5).is_valid()


def test_hydraulics_off_and_on_over_can(make_sim, drivers_):
    s = make_sim()
    d = opened(s, drivers_)
    d.read(0.5)
    assert s.sim.supply_on and d.health()["hydraulics"] == "on"
    d.set_hydraulics(False)
    d.read(0.5)                                         # frames stay in order: the output was applied
    assert not s.sim.supply_on and s.sim.dio.output == 0 and d.health()["hydraulics"] == "off"
    d.set_hydraulics(True)
    d.read(0.5)
    assert s.sim.supply_on and s.sim.dio.output == P.DO_HYDRAULICS_ON


def test_no_hydraulics_node_means_hydraulics_off_is_refused(make_sim, drivers_):
    s = make_sim(dio_node_id=0)
    d = opened(s, drivers_, hydraulics_node_id=0)
    with pytest.raises(DriverIOError, match="no hydraulics-off output"):
        d.set_hydraulics(False)


@pytest.mark.parametrize("mode,reported", [("enable", ["FAULT_REACTION", "FAULT_HOLD"]),
                                           ("disable", ["FAULT_REACTION", "FAULT_DISABLED"])])
def test_a_fault_seen_only_in_the_status_word_is_a_fault_and_reset(make_sim, drivers_, mode, reported):
    """No EMCY: the status word alone (0x0007, 0x0003, 0x0001) must stop the master."""
    s = make_sim()
    d = opened(s, drivers_)
    getattr(d, mode)()
    for _ in range(3):
        d.read(0.5)
    s.sim.valve.fault_reaction("injected")           # between two SYNCs, without an EMCY
    with pytest.raises(DriverIOError, match=r"valve\) is in FAULT_(REACTION|DISABLED|HOLD) \(status word"):
        d.read(0.5)
    assert d.health()["valve_state"] == reported[0]
    with pytest.raises(DriverIOError, match=reported[1]):
        d.read(0.5)                                   # the reaction ended at the level it came from
    assert d.health()["valve_state"] == reported[1]
    d.disable()
    d.read(0.5)
    d.read(0.5)
    assert d.health()["valve_state"] == "DISABLED" and s.sim.valve.state is S.DISABLED
