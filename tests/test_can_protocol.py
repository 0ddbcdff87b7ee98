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


# -- state machine -------------------------------------------------------------------------------
def test_allowed_transitions_are_exactly_the_table():
    assert P.ALLOWED_TRANSITIONS == {
        (S.DISABLED, S.HOLD), (S.HOLD, S.ACTIVE), (S.ACTIVE, S.HOLD), (S.HOLD, S.DISABLED),
        (S.DISABLED, S.FAULT), (S.HOLD, S.FAULT), (S.ACTIVE, S.FAULT), (S.FAULT, S.DISABLED)}
    assert (S.DISABLED, S.ACTIVE) not in P.ALLOWED_TRANSITIONS
    assert (S.FAULT, S.ACTIVE) not in P.ALLOWED_TRANSITIONS
    with pytest.raises(ValueError, match="FAULT -> ACTIVE"):
        P._check(S.FAULT, S.ACTIVE)


@pytest.mark.parametrize("state,cw,prev,expect", [
    (S.DISABLED, P.CW_ACTIVE, P.CW_DISABLED, S.ACTIVE),     # TR3 then TR4
    (S.DISABLED, P.CW_HOLD, P.CW_DISABLED, S.HOLD),         # TR3
    (S.ACTIVE, P.CW_DISABLED, P.CW_ACTIVE, S.DISABLED),     # TR5 then TR6
    (S.ACTIVE, P.CW_HOLD, P.CW_ACTIVE, S.HOLD),             # TR5
    (S.ACTIVE, 0x0000, P.CW_ACTIVE, S.DISABLED),            # no D bit: failsafe
    (S.ACTIVE, 0x0005, P.CW_ACTIVE, S.DISABLED),            # M without H is not a state
    (S.FAULT, P.CW_ACTIVE, P.CW_ACTIVE, S.FAULT),           # no reset edge: stays
    (S.FAULT, P.CW_ACTIVE | P.CW_RESET_FAULT, P.CW_ACTIVE | P.CW_RESET_FAULT, S.FAULT),  # level, not edge
    (S.FAULT, P.CW_DISABLED | P.CW_RESET_FAULT, P.CW_DISABLED, S.DISABLED),  # TR11
    (S.FAULT, P.CW_HOLD | P.CW_RESET_FAULT, P.CW_HOLD, S.HOLD),              # TR11 then TR3
])
def test_next_state(state, cw, prev, expect):
    assert P.next_state(state, cw, prev) is expect


def test_status_words_are_the_valves_rmhd_patterns():
    assert [s.status_word for s in (S.DISABLED, S.HOLD, S.ACTIVE, S.FAULT)] == [0x9, 0xB, 0xF, 0x3]
    assert S.from_status_word(0x800F) is S.ACTIVE  # upper bits are other flags
    with pytest.raises(ValueError):
        S.from_status_word(0x0005)
    assert P.fault(S.ACTIVE) is S.FAULT and P.fault(S.FAULT) is S.FAULT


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
    valve.on_nmt(P.NmtCommand.START, 0.0)
    assert valve.rec.take() == [(0x701, "05")]                     # heartbeat on state change
    valve.on_rpdo(frame(0x201, "07000020"))                        # ACTIVE, +5 V
    assert valve.state is S.DISABLED                               # synchronous: not before SYNC
    assert valve.valve_command_counts() == 8192 and valve.state is S.ACTIVE
    valve.pack_tpdo(wire.encode_valve(2.5), wire.encode_dp(1000.0))
    valve.send_tpdo()
    assert valve.rec.take() == [(0x181, "0f000010e8030000")]
    valve.on_rpdo(frame(0x201, "03000020"))                        # HOLD: hold setpoint, not the RPDO
    valve.store.set(0x6314, 1, wire.encode_valve(-1.0))
    assert valve.valve_command_counts() == wire.encode_valve(-1.0) and valve.state is S.HOLD


def test_valve_rpdo_wrong_length_is_emcy_and_ignored(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.rec.take()
    valve.on_rpdo(frame(0x201, "070000"))
    assert valve.rec.take() == [(0x81, "1082100000000000")]        # EMCY 0x8210, register 0x10
    assert valve.valve_command_counts() == 0 and valve.state is S.DISABLED


def test_valve_no_pdo_outside_operational(valve):
    valve.rec.take()
    valve.on_rpdo(frame(0x201, "07000020"))
    assert valve.valve_command_counts() == 0 and valve.state is S.DISABLED
    valve.send_tpdo()
    assert valve.rec.take() == []


def test_master_heartbeat_loss_is_fault_reaction_to_hold(valve):
    valve.on_nmt(P.NmtCommand.START, 0.0)
    valve.store.set(0x1016, 1, P.heartbeat_consumer_entry(0x7F, 200))
    valve.store.set(0x6314, 1, 0)
    valve.on_rpdo(frame(0x201, "07000020"))
    assert valve.valve_command_counts() == 8192
    valve.rec.take()
    assert not valve.check_master(10.0)                            # monitoring starts with a heartbeat
    valve.on_heartbeat(0x7F, 10.0)
    assert not valve.check_master(10.15)
    assert valve.check_master(10.25)
    assert valve.rec.take() == [(0x81, "308111" + "7f00000000"),    # EMCY 0x8130, producer id
                                (0x701, "7f")]                     # 0x1029 = 0: to PRE-OPERATIONAL
    assert valve.state is S.FAULT and valve.valve_command_counts() == 0
    assert not valve.check_master(11.0)                            # reported once
    # Fault reset over SDO (rising edge of bit R), as the master does at start-up.
    assert sdo(valve, "2b40600001000000") == "6040600000000000"
    assert valve.state is S.FAULT
    valve.on_sdo(bytes.fromhex("2b40600009000000"))
    assert valve.rec.take() == [(0x81, "0000000000000000"), (0x581, "6040600000000000")]
    assert valve.state is S.DISABLED
    assert sdo(valve, "4041600000000000") == "4b41600009000000"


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
