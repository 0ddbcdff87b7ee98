"""Scripted byte traces: the CiA 408 valve state machine, PDO encoding, the SDO server, NMT,
heartbeat consumer and EMCY of the HIL nodes, frame by frame (no bus, no threads)."""

from __future__ import annotations

import canopen
import pytest

from drivers import wire
from drivers.canopen import protocol as P
from plant_sim.nodes import SensorNode, Transmitter, ValveNode

S = P.ValveState


class Recorder(Transmitter):
    """Collects what a node transmits as (COB-ID, hex payload)."""

    def __init__(self):
        self.frames: list[tuple[int, str]] = []

    def send(self, msg) -> None:
        self.frames.append((msg.arbitration_id, bytes(msg.data).hex()))

    def send_later(self, msg, delay_s: float) -> None:
        self.frames.append((msg.arbitration_id, "late:" + bytes(msg.data).hex()))

    def take(self) -> list[tuple[int, str]]:
        out, self.frames = self.frames, []
        return out


def frame(cob: int, hexdata: str):
    import can

    return can.Message(arbitration_id=cob, data=bytes.fromhex(hexdata), is_extended_id=False)


# -- state machine (CiA 408 DSM as the valves' manuals draw it) ----------------------------------
def test_allowed_transitions_are_exactly_the_table():
    F = S.FAULT_REACTION
    assert P.ALLOWED_TRANSITIONS == {
        (S.NOT_READY, S.INIT), (S.INIT, S.DISABLED), (S.DISABLED, S.HOLD), (S.HOLD, S.ACTIVE),
        (S.ACTIVE, S.HOLD), (S.HOLD, S.DISABLED), (S.DISABLED, S.INIT),
        (S.INIT, F), (S.DISABLED, F), (S.HOLD, F), (S.ACTIVE, F), (S.FAULT_DISABLED, F), (S.FAULT_HOLD, F),
        (F, S.FAULT_HOLD), (F, S.FAULT_DISABLED), (F, S.FAULT_INIT),
        (S.FAULT_DISABLED, S.DISABLED), (S.FAULT_HOLD, S.HOLD), (S.FAULT_INIT, S.INIT),
        (S.FAULT_HOLD, S.FAULT_DISABLED), (S.FAULT_DISABLED, S.FAULT_INIT)}
    assert (S.DISABLED, S.ACTIVE) not in P.ALLOWED_TRANSITIONS
    with pytest.raises(ValueError, match="FAULT_HOLD -> ACTIVE"):
        P._check(S.FAULT_HOLD, S.ACTIVE)


R = P.CW_RESET_FAULT


@pytest.mark.parametrize("state,cw,prev,expect", [
    (S.INIT, P.CW_ACTIVE, 0, S.ACTIVE),                      # TR2, TR3, TR4 in one evaluation
    (S.INIT, 0x0000, 0, S.INIT),
    (S.DISABLED, P.CW_HOLD, P.CW_DISABLED, S.HOLD),          # TR3
    (S.DISABLED, 0x0002, P.CW_DISABLED, S.DISABLED),         # H without D raises nothing
    (S.ACTIVE, P.CW_DISABLED, P.CW_ACTIVE, S.DISABLED),      # TR5 then TR6
    (S.ACTIVE, P.CW_HOLD, P.CW_ACTIVE, S.HOLD),              # TR5
    (S.ACTIVE, 0x0000, P.CW_ACTIVE, S.INIT),                 # TR5, TR6, TR7
    (S.ACTIVE, 0x0005, P.CW_ACTIVE, S.ACTIVE),               # M still set: TR5 needs M = 0
    (S.HOLD, 0x0002, P.CW_HOLD, S.HOLD),                     # H still set: HOLD stays (TR6 needs MH = 00)
    (S.FAULT_HOLD, P.CW_ACTIVE, P.CW_ACTIVE, S.FAULT_HOLD),  # a control word never raises a fault state
    (S.FAULT_HOLD, P.CW_HOLD | R, P.CW_HOLD | R, S.FAULT_HOLD),   # level of R, not its edge
    (S.FAULT_HOLD, P.CW_HOLD | R, P.CW_HOLD, S.HOLD),        # TR11 (reset at the hold level)
    (S.FAULT_HOLD, P.CW_DISABLED, P.CW_HOLD, S.FAULT_DISABLED),   # TR15
    (S.FAULT_HOLD, P.CW_DISABLED | R, P.CW_DISABLED, S.DISABLED),  # TR15 then TR10
    (S.FAULT_DISABLED, P.CW_DISABLED | R, P.CW_DISABLED, S.DISABLED),  # TR10
    (S.FAULT_DISABLED, 0x0000, P.CW_DISABLED, S.FAULT_INIT),  # TR16
    (S.FAULT_INIT, R, 0x0000, S.INIT),                       # TR14
    (S.FAULT_REACTION, P.CW_DISABLED | R, P.CW_DISABLED, S.FAULT_REACTION),  # only the device ends it
    (S.NOT_READY, P.CW_ACTIVE, 0, S.NOT_READY),
])
def test_next_state(state, cw, prev, expect):
    assert P.next_state(state, cw, prev) is expect


def test_fault_reaction_ends_at_the_level_it_came_from():
    assert P.fault(S.ACTIVE) is S.FAULT_REACTION and P.fault(S.FAULT_HOLD) is S.FAULT_REACTION
    assert P.fault_reaction_done(S.ACTIVE) is S.FAULT_HOLD              # TR9
    assert P.fault_reaction_done(S.HOLD) is S.FAULT_HOLD
    assert P.fault_reaction_done(S.DISABLED) is S.FAULT_DISABLED        # redirected: TR12
    assert P.fault_reaction_done(S.INIT) is S.FAULT_INIT                # TR13
    assert P.fault_reaction_done(S.ACTIVE, S.FAULT_DISABLED) is S.FAULT_DISABLED


def test_status_words_are_the_valves_rmhd_patterns():
    words = {s: s.status_word for s in S}
    assert words == {S.NOT_READY: 0x0, S.INIT: 0x8, S.DISABLED: 0x9, S.HOLD: 0xB, S.ACTIVE: 0xF,
                     S.FAULT_REACTION: 0x7, S.FAULT_INIT: 0x0, S.FAULT_DISABLED: 0x1, S.FAULT_HOLD: 0x3}
    assert S.from_status_word(0x800F) is S.ACTIVE   # upper bits are other flags
    assert S.from_status_word(0x0008) is S.INIT and S.from_status_word(0x0001) is S.FAULT_DISABLED
    assert S.from_status_word(0x0007) is S.FAULT_REACTION and S.from_status_word(0x0000) is S.NOT_READY
    for bad in (0x2, 0x4, 0x5, 0x6, 0xA, 0xC, 0xD, 0xE):
        with pytest.raises(ValueError, match="no valve state"):
            S.from_status_word(bad)
    assert [s.name for s in S if s.is_fault] == ["FAULT_REACTION", "FAULT_INIT", "FAULT_DISABLED", "FAULT_HOLD"]


@pytest.mark.parametrize("code,reg,cls", [
    (0x0000, 0x00, P.EmcyClass.RESET),
    (0x8210, 0x10, P.EmcyClass.WARNING),   # one stray frame of the wrong length
    (0x8210, 0x11, P.EmcyClass.WARNING),
    (0x8140, 0x11, P.EmcyClass.WARNING),   # recovered from bus-off
    (0x4210, 0x00, P.EmcyClass.WARNING),   # temperature, no error present (register 0)
    (0x4210, 0x09, P.EmcyClass.ERROR),
    (0x8130, 0x11, P.EmcyClass.ERROR),     # heartbeat
    (0x8250, 0x11, P.EmcyClass.ERROR),     # RPDO deadline
    (0x5000, 0x01, P.EmcyClass.ERROR),
])
def test_emcy_classification(code, reg, cls):
    assert P.classify_emcy(code, reg) is cls


def test_emcy_description_names_code_and_register():
    assert P.describe_emcy(0x8130, 0x11) == "EMCY 0x8130 heartbeat/life guard error (error register 0x11)"
    assert P.describe_emcy(0x5123, 0x01) == "EMCY 0x5123 device hardware (error register 0x01)"
    assert P.describe_emcy(0xFF01, 0x81) == "EMCY 0xFF01 device specific (error register 0x81)"


# -- PDO encoding --------------------------------------------------------------------------------
def test_pdo_byte_layouts():
    assert P.VALVE_RPDO.pack(P.CW_ACTIVE, wire.encode_valve(5.0)).hex() == "07000020"
    assert P.VALVE_RPDO.pack(P.CW_HOLD, wire.encode_valve(-10.0)).hex() == "030000c0"
    assert P.VALVE_TPDO.pack(S.ACTIVE.status_word, wire.encode_valve(10.0), wire.encode_dp(-2563.0)).hex() \
        == "0f000040fdf5ffff"
    assert P.SENSOR_TPDO.pack(wire.encode_disp(-7.6e-6)).hex() == "b4ffffff"
    assert P.SENSOR_TPDO.pack(wire.encode_acc(0.00239)).hex() == "ef000000"
    assert P.heartbeat_consumer_entry(0x7F, 250) == 0x007F00FA


@pytest.mark.parametrize("name,path,profile,tpdo,rpdo", [
    ("valve", P.EDS_VALVE, 408, P.VALVE_TPDO_MAPPING, P.VALVE_RPDO_MAPPING),
    ("lvdt", P.EDS_LVDT, 404, P.SENSOR_TPDO_MAPPING, None),
    ("accel", P.EDS_ACCEL, 404, P.SENSOR_TPDO_MAPPING, None)])
def test_eds_files_parse_and_match_the_cyclic_layout(name, path, profile, tpdo, rpdo):
    od = canopen.import_od(str(path), 5)
    assert od[0x1000].default & 0xFFFF == profile
    assert od[0x1800][1].default == 0x185 and od[0x1800][2].default == 1
    assert tuple(od[0x1A00][i + 1].default for i in range(od[0x1A00][0].default)) == tpdo
    if rpdo:
        assert od[0x1400][1].default == 0x205
        assert tuple(od[0x1600][i + 1].default for i in range(od[0x1600][0].default)) == rpdo
    else:
        digits = od[0x6132][1].default
        assert digits == (P.LVDT_DECIMAL_DIGITS if name == "lvdt" else P.ACCEL_DECIMAL_DIGITS)
    # The mapped objects exist with the width the mapping entry claims.
    for entry in tpdo + (rpdo or ()):
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        var = od[index] if sub == 0 and not hasattr(od[index], "subindices") else od[index][sub]
        assert len(var) == bits and var.pdo_mappable


# -- SDO server (expedited and segmented, aborts) ------------------------------------------------
@pytest.fixture
def valve():
    rec = Recorder()
    v = ValveNode(1, rec, serial=0x1234)
    v.rec = rec
    v.boot(0.0)
    return v


def sdo(node, req_hex: str) -> str:
    node.on_sdo(bytes.fromhex(req_hex))
    (cob, data), = node.rec.take()
    assert cob == 0x581
    return data


def test_sdo_expedited_upload_identity(valve):
    valve.rec.take()
    assert sdo(valve, "4000100000000000") == "4300100098010000"   # 0x1000 = 0x00000198 (CiA 408)
    assert sdo(valve, "4018100200000000") == "4318100208040000"   # product code 0x408
    assert sdo(valve, "4018100400000000") == "4318100434120000"   # serial
    assert sdo(valve, "4017100000000000") == "4b17100064000000"   # 0x1017 UNSIGNED16 = 100 ms


def test_sdo_segmented_upload_device_name(valve):
    valve.rec.take()
    name = b"HIL servo valve (CiA 408)"
    assert sdo(valve, "4008100000000000") == "41081000" + len(name).to_bytes(4, "little").hex()
    got, toggle = b"", 0
    while True:
        resp = bytes.fromhex(sdo(valve, f"{0x60 | toggle << 4:02x}00000000000000"))
        assert resp[0] >> 5 == 0 and (resp[0] >> 4) & 1 == toggle
        n = 7 - ((resp[0] >> 1) & 7)
        got += resp[1:1 + n]
        toggle ^= 1
        if resp[0] & 1:
            break
    assert got == name
    # A segment request with no transfer open: abort 0x05040001, naming the last multiplexer.
    assert sdo(valve, "6000000000000000") == "8008100001000405"


def test_sdo_download_and_aborts(valve):
    valve.rec.take()
    assert sdo(valve, "2b17100032000000") == "6017100000000000"   # 0x1017 := 50
    assert valve.heartbeat_period_s == pytest.approx(0.05)
    assert sdo(valve, "2300100001000000") == "8000100002000106"   # read-only: 0x06010002
    assert sdo(valve, "2317100032000000") == "8017100010000706"   # 4 bytes to UNSIGNED16: 0x06070010
    assert sdo(valve, "4055550000000000") == "8055550000000206"   # no object: 0x06020000
    assert sdo(valve, "4018100900000000") == "8018100911000906"   # no sub-index: 0x06090011
    assert sdo(valve, "2b002001e9030000") == "8000200131000906"   # drop 1001 per mille: too high
    assert sdo(valve, "2100100000000000") == "8000100001000405"   # segmented download: refused


# -- valve node: NMT, RPDO at SYNC, EMCY, heartbeat consumer -------------------------------------
def test_valve_trace_enable_command_and_tpdo(valve):
    assert valve.rec.take() == [(0x701, "00")]                     # boot-up
    assert valve.state is S.INIT                                   # TR1 after power-on
    valve.on_nmt(P.NmtCommand.START, 0.0)
    assert valve.rec.take() == [(0x701, "05")]                     # heartbeat on state change
    valve.on_rpdo(frame(0x201, "07000020"))                        # ACTIVE, +5 V
    assert valve.state is S.INIT                                   # synchronous: not before SYNC
    assert valve.valve_command_counts() == 8192 and valve.state is S.ACTIVE
    valve.pack_tpdo(wire.encode_valve(2.5), wire.encode_dp(1000.0))
    valve.send_tpdo()
    assert valve.rec.take() == [(0x181, "0f000010e8030000")]
    valve.on_rpdo(frame(0x201, "03000020"))                        # HOLD: hold setpoint, not the RPDO
    valve.store.set(0x6314, 1, wire.encode_valve(-1.0))
    assert valve.valve_command_counts() == wire.encode_valve(-1.0) and valve.state is S.HOLD


def test_disabled_drives_the_failsafe_position_not_the_hold_setpoint(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.store.set(0x6314, 1, wire.encode_valve(2.0))
    valve.on_rpdo(frame(0x201, "03000020"))
    assert valve.valve_command_counts() == wire.encode_valve(2.0)          # HOLD: hold setpoint
    valve.on_rpdo(frame(0x201, "01000020"))
    assert valve.valve_command_counts() == ValveNode.failsafe_counts == 0   # DISABLED: failsafe
    valve.on_rpdo(frame(0x201, "00000020"))
    assert valve.valve_command_counts() == 0 and valve.state is S.INIT


def test_valve_rpdo_wrong_length_is_emcy_and_ignored(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.rec.take()
    valve.on_rpdo(frame(0x201, "070000"))
    assert valve.rec.take() == [(0x81, "1082100000000000")]        # EMCY 0x8210, register 0x10
    assert valve.valve_command_counts() == 0 and valve.state is S.INIT


def test_valve_no_pdo_outside_operational(valve):
    valve.rec.take()
    valve.on_rpdo(frame(0x201, "07000020"))
    assert valve.valve_command_counts() == 0 and valve.state is S.INIT
    valve.send_tpdo()
    assert valve.rec.take() == []


def test_pre_operational_sdo_cannot_drive_the_valve(valve):
    """Outside OPERATIONAL only control words up to DISABLED (and the fault reset) are taken."""
    valve.rec.take()
    assert sdo(valve, "2b40600001000000") == "6040600000000000"   # DISABLED: accepted
    assert valve.state is S.DISABLED
    assert sdo(valve, "2b40600007000000") == "8040600022000008"   # ACTIVE: abort 0x08000022
    assert sdo(valve, "2b40600003000000") == "8040600022000008"   # HOLD: likewise
    assert sdo(valve, "2b00630100200000") == "6000630100000000"   # a setpoint may be stored ...
    assert valve.valve_command_counts() == 0 and valve.state is S.DISABLED   # ... it drives nothing


def test_mode_objects_and_local_control(valve):
    valve.rec.take()
    assert sdo(valve, "4042600000000000") == "4f42600001000000"   # 0x6042 device mode 1 (bus)
    assert sdo(valve, "4043600000000000") == "4f43600002000000"   # 0x6043 spool position control
    assert sdo(valve, "2f42600003000000") == "8042600031000906"   # out of range: 0x06090031
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.on_rpdo(frame(0x201, "07000020"))
    valve.valve_command_counts()
    valve.rec.take()
    assert sdo(valve, "2f43600001000000") == "8043600022000008"   # no mode change while ACTIVE
    assert sdo(valve, "2f4f600001000000") == "604f600000000000"   # 0x604F := 1, local control
    assert sdo(valve, "4041600000000000") == "4b4160001f000000"   # status 0x001F: bit 4 = local
    valve.on_rpdo(frame(0x201, "01000000"))                        # the bus cannot disable it ...
    assert valve.valve_command_counts() == 0 and valve.state is S.ACTIVE   # ... nor set the spool


def test_master_heartbeat_loss_is_fault_reaction_to_hold(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.store.set(0x1016, 1, P.heartbeat_consumer_entry(0x7F, 200))
    valve.store.set(0x6314, 1, 1000)
    valve.on_rpdo(frame(0x201, "07000020"))
    assert valve.valve_command_counts() == 8192
    valve.rec.take()
    assert not valve.check_master(10.0)                            # monitoring starts with a heartbeat
    valve.on_heartbeat(0x7F, 10.0)
    assert not valve.check_master(10.15)
    assert valve.check_master(10.25)
    assert valve.rec.take() == [(0x81, "308111" + "7f00000000"),    # EMCY 0x8130, producer id
                                (0x701, "7f")]                     # 0x1029 = 0: to PRE-OPERATIONAL
    assert valve.state is S.FAULT_REACTION
    assert valve.spool_command_counts() == 1000                    # the reaction acts at once: hold
    valve.on_sync()                                                # no TPDO outside OPERATIONAL ...
    assert valve.state is S.FAULT_HOLD and valve.spool_command_counts() == 1000   # ... so TR9 now
    assert not valve.check_master(11.0)                            # reported once
    # Fault reset over SDO: lower to the DISABLED level, then the rising edge of bit R (TR15, TR10).
    assert sdo(valve, "2b40600001000000") == "6040600000000000"
    assert valve.state is S.FAULT_DISABLED and valve.spool_command_counts() == 0
    valve.on_sdo(bytes.fromhex("2b40600009000000"))
    assert valve.rec.take() == [(0x81, "0000000000000000"), (0x581, "6040600000000000")]
    assert valve.state is S.DISABLED
    assert sdo(valve, "4041600000000000") == "4b41600009000000"


def test_heartbeat_loss_faults_in_pre_operational_too(valve):
    valve.store.set(0x1016, 1, P.heartbeat_consumer_entry(0x7F, 200))
    valve.store.set(0x6040, 0, P.CW_DISABLED)
    valve.on_heartbeat(0x7F, 1.0)
    valve.rec.take()
    assert valve.check_master(1.3)
    assert valve.rec.take() == [(0x81, "308111" + "7f00000000")]    # EMCY; no NMT change (0x1029 acts in OPERATIONAL)
    valve.on_sync()
    assert valve.state is S.FAULT_DISABLED                          # from DISABLED: TR8, TR12


def test_fault_reaction_is_reported_once_in_a_tpdo(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.store.set(0x1400, 5, 20)
    valve.on_rpdo(frame(0x201, "07000020"))
    valve.on_sync()
    valve.rec.take()
    assert valve.check_rpdo(valve._rpdo_t + 0.021)                 # RPDO deadline
    assert valve.rec.take() == [(0x81, "5082110000000000")]         # EMCY 0x8250
    words = []
    for _ in range(3):
        valve.on_sync()
        valve.pack_tpdo(0, 0)
        valve.send_tpdo()
        words.append(valve.rec.take()[0][1][:4])
    assert words == ["0700", "0300", "0300"]                        # FAULT_REACTION once, then FAULT_HOLD


def test_sync_counter_overflow_only_while_cycle_period_is_zero(valve):
    valve.rec.take()
    assert sdo(valve, "2f191000f0000000") == "6019100000000000"    # 0x1019 := 240 (0x1006 = 0)
    assert sdo(valve, "23061000e8030000") == "6006100000000000"    # 0x1006 := 1000 us
    assert sdo(valve, "2f19100010000000") == "8019100022000008"    # CiA 301: refused now
    assert valve.store.get(0x1019) == 240


def test_nmt_reset_communication_restores_defaults(valve):
    valve.store.set(0x1017, 0, 20)
    valve.rec.take()
    valve.on_nmt(P.NmtCommand.RESET_COMMUNICATION, 0.0)
    assert valve.rec.take() == [(0x701, "00")]
    assert valve.heartbeat_period_s == pytest.approx(0.1)
    assert valve.store.get(0x1018, 4) == 0x1234


def test_sensor_stuck_and_noise_faults():
    rec = Recorder()
    s = SensorNode("lvdt", 2, P.EDS_LVDT, wire.encode_disp, rec, fault_seed=3)
    s.boot(0.0)
    s.on_nmt(P.NmtCommand.START, 0.0)
    rec.take()
    s.sample(1e-3)
    s.send_tpdo()
    assert rec.take() == [(0x182, (10000).to_bytes(4, "little", signed=True).hex())]
    s.store.set(P.OD_FAULTS, P.SENSOR_FAULT_SUB_STUCK, 1)
    s.sample(2e-3)
    s.send_tpdo()
    assert rec.take() == [(0x182, (10000).to_bytes(4, "little", signed=True).hex())]
    s.store.set(P.OD_FAULTS, P.SENSOR_FAULT_SUB_STUCK, 0)
    s.store.set(P.OD_FAULTS, P.SENSOR_FAULT_SUB_NOISE_COUNTS, 50)
    vals = []
    for _ in range(200):
        s.sample(0.0)
        vals.append(s.counts)
    assert 30 < (sum(v * v for v in vals) / len(vals)) ** 0.5 < 70
    s.store.set(P.OD_FAULTS, P.FAULT_SUB_DROP_PERMILLE, 1000)
    s.send_tpdo()
    s.store.set(P.OD_FAULTS, P.FAULT_SUB_DROP_PERMILLE, 0)
    s.store.set(P.OD_FAULTS, P.FAULT_SUB_LATE_US, 5000)
    s.send_tpdo()
    out = rec.take()
    assert len(out) == 1 and out[0][1].startswith("late:")
    assert s.counters["tpdo_dropped"] == 1 and s.counters["tpdo_late"] == 1


# -- the master's view of the valve (drivers/canopen/valve_supervision.py) -------------------
def test_valve_supervisor_reset_edge_and_failed_reset():
    from drivers import DriverIOError
    from drivers.canopen.valve_supervision import RESET_CYCLES, ValveSupervisor

    sv = ValveSupervisor("CAN node 1 (valve)")
    sv.state = S.DISABLED
    sv.request(S.ACTIVE)
    assert sv.control_word == 0x0007
    assert sv.on_status_word(0x0003) and sv.state is S.FAULT_HOLD
    with pytest.raises(DriverIOError, match=r"is in FAULT_HOLD \(status word 0x0003\)"):
        sv.check()
    with pytest.raises(DriverIOError, match="disable\\(\\) resets it first"):
        sv.request(S.HOLD)
    sv.request(S.DISABLED)
    assert sv.control_word == 0x0009                       # R rises at the DISABLED level
    for _ in range(RESET_CYCLES):
        sv.check()                                         # the reset takes a SYNC or two
    with pytest.raises(DriverIOError, match="stays in FAULT_HOLD after a fault reset"):
        sv.check()
    assert sv.control_word == 0x0001                       # R dropped: the next reset is a new edge
    sv.request(S.DISABLED)
    assert sv.control_word == 0x0009
    assert sv.on_status_word(0x0009)
    sv.check()
    assert sv.control_word == 0x0001 and sv.fault is None and sv.resets == 1
    assert not sv.on_status_word(0x0005)                   # no state has that pattern
    assert sv.on_status_word(0x0019) and sv.local
    with pytest.raises(DriverIOError, match="local control"):
        sv.check()
