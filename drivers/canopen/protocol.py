"""The project's CANopen profile: COB-IDs, PDO layouts, the valve state machine, EMCY codes.

One module, imported by the master (:mod:`drivers.canopen.master`) and by the HIL node
simulator (:mod:`plant_sim.nodes`), so the two ends of the bus cannot disagree on a byte.
The object dictionaries themselves ship as EDS files in ``drivers/eds/``; the constants below
name the objects the cyclic path maps, and the master checks them against the node's mapping
objects (0x1600/0x1A00) over SDO at start-up.  docs/CAN_PROTOCOL.md is the prose version.

Pre-defined connection set (CiA 301, 11-bit identifiers)::

    NMT         0x000            master -> all      2 bytes: command, node id (0 = all)
    SYNC        0x080            master -> all      1 byte: counter 1..0x1019 (CiA 301 7.2.5)
    EMCY        0x080 + node     node -> master     8 bytes: code, 0x1001, 5 bytes vendor
    TPDO1       0x180 + node     node -> master     on every SYNC (transmission type 1)
    RPDO1       0x200 + node     master -> valve    applied at the next SYNC
    SDO tx/rx   0x580/0x600+node                    start-up configuration only
    heartbeat   0x700 + node     everyone           1 byte: NMT state

Everything here that runs per cycle is a pre-compiled :class:`struct.Struct`; no function in
this module allocates per call beyond the struct result.
"""

from __future__ import annotations

import enum
import struct
from pathlib import Path

from drivers import wire

EDS_DIR = Path(__file__).resolve().parent.parent / "eds"
EDS_VALVE = EDS_DIR / "valve.eds"
EDS_LVDT = EDS_DIR / "lvdt.eds"
EDS_ACCEL = EDS_DIR / "accel.eds"

# -- function codes of the pre-defined connection set (CiA 301 Table 71) ----------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY_BASE = 0x080
COB_TPDO1_BASE = 0x180
COB_RPDO1_BASE = 0x200
COB_SDO_TX_BASE = 0x580
COB_SDO_RX_BASE = 0x600
COB_HEARTBEAT_BASE = 0x700

DEFAULT_VALVE_NODE_ID = 1
DEFAULT_LVDT_NODE_ID = 2
DEFAULT_ACCEL_NODE_ID = 3
#: The master's own node id: its heartbeat is 0x700 + this, consumed by the valve (0x1016).
DEFAULT_MASTER_NODE_ID = 0x7F

#: 0x1019 synchronous counter overflow value: SYNC carries a 1-byte counter 1..240.
#: 240 is the largest value CiA 301 allows and a multiple of every PDO sync period.
SYNC_COUNTER_OVERFLOW = 240

# -- device profile numbers in the low word of 0x1000 device type ------------------------------
PROFILE_CIA404 = 404
PROFILE_CIA408 = 408


# -- NMT (CiA 301 7.2.8.3) ----------------------------------------------------------------------
class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """The state byte of a heartbeat (CiA 301 Table 57)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


# -- valve device state machine (CiA 408 as digital servo valves implement it) -----------------
# Control word 0x6040 bits: D (0) disabled, H (1) hold, M (2) device mode active, R (3) reset
# fault.  Status word 0x6041 mirrors D/H/M in bits 0..2 and reports R = "ready" (no fault) in
# bit 3.  A valve walks up DISABLED -> HOLD -> ACTIVE one transition at a time, as far as the
# control word's D/H/M pattern allows, so a control word of ACTIVE from DISABLED passes HOLD.
CW_DISABLED = 0x0001
CW_HOLD = 0x0003
CW_ACTIVE = 0x0007
CW_RESET_FAULT = 0x0008
CW_DHM_MASK = 0x0007

SW_READY = 0x0008


class ValveState(enum.Enum):
    """Device state of the CiA 408 valve, with its status word 0x6041 (bits R M H D).

    FAULT is the fault-hold state: after the fault reaction the valve controls the spool to
    the hold setpoint 0x6314 until the master resets the fault (control word bit R).
    """

    DISABLED = 0x0009
    HOLD = 0x000B
    ACTIVE = 0x000F
    FAULT = 0x0003

    @property
    def status_word(self) -> int:
        return self.value

    @classmethod
    def from_status_word(cls, sw: int) -> "ValveState":
        """The state a status word reports; ValueError for a pattern no state has."""
        return cls(sw & 0x000F)


class Transition(enum.Enum):
    """Allowed transitions, numbered as the valves' device state machine numbers them (TRn)."""

    TR3_ENABLE_HOLD = (ValveState.DISABLED, ValveState.HOLD)
    TR4_ACTIVATE = (ValveState.HOLD, ValveState.ACTIVE)
    TR5_DEACTIVATE = (ValveState.ACTIVE, ValveState.HOLD)
    TR6_DISABLE = (ValveState.HOLD, ValveState.DISABLED)
    TR8_FAULT_FROM_DISABLED = (ValveState.DISABLED, ValveState.FAULT)
    TR8_FAULT_FROM_HOLD = (ValveState.HOLD, ValveState.FAULT)
    TR8_FAULT_FROM_ACTIVE = (ValveState.ACTIVE, ValveState.FAULT)
    TR11_RESET_FAULT = (ValveState.FAULT, ValveState.DISABLED)


#: Allowed (from, to) pairs: exactly the table above, nothing else.
ALLOWED_TRANSITIONS: frozenset[tuple[ValveState, ValveState]] = frozenset(t.value for t in Transition)
#: Target state of each D/H/M pattern of the control word (no D bit = DISABLED, failsafe).
_CW_TARGET = {CW_ACTIVE: ValveState.ACTIVE, CW_HOLD: ValveState.HOLD}
_RANK = {ValveState.DISABLED: 0, ValveState.HOLD: 1, ValveState.ACTIVE: 2}


def control_word_target(cw: int) -> ValveState:
    """The state a control word asks for (its D/H/M bits; anything else means DISABLED)."""
    return _CW_TARGET.get(cw & CW_DHM_MASK, ValveState.DISABLED)


def control_word_for(state: ValveState) -> int:
    """The control word that asks for ``state`` (FAULT cannot be asked for)."""
    if state is ValveState.ACTIVE:
        return CW_ACTIVE
    if state is ValveState.HOLD:
        return CW_HOLD
    if state is ValveState.DISABLED:
        return CW_DISABLED
    raise ValueError("FAULT is entered by the valve, not commanded")


def next_state(state: ValveState, cw: int, prev_cw: int) -> ValveState:
    """One evaluation of the state machine for control word ``cw`` (previous ``prev_cw``).

    A rising edge of bit R resets FAULT (TR11) to DISABLED; otherwise FAULT stays.  Outside
    FAULT the valve walks towards the control word's target one allowed step at a time
    (TR3/TR4 up, TR5/TR6 down) and ends there.  Every step is checked against
    :data:`ALLOWED_TRANSITIONS`.
    """
    if state is ValveState.FAULT:
        if cw & CW_RESET_FAULT and not prev_cw & CW_RESET_FAULT:
            _check(state, ValveState.DISABLED)
            state = ValveState.DISABLED
        else:
            return state
    target = control_word_target(cw)
    order = (ValveState.DISABLED, ValveState.HOLD, ValveState.ACTIVE)
    while state is not target:
        step = order[_RANK[state] + (1 if _RANK[target] > _RANK[state] else -1)]
        _check(state, step)
        state = step
    return state


def fault(state: ValveState) -> ValveState:
    """The fault reaction (TR8): any state but FAULT goes to FAULT."""
    if state is not ValveState.FAULT:
        _check(state, ValveState.FAULT)
    return ValveState.FAULT


def _check(a: ValveState, b: ValveState) -> None:
    if (a, b) not in ALLOWED_TRANSITIONS:
        raise ValueError(f"valve transition {a.name} -> {b.name} is not allowed")


# -- EMCY (CiA 301 7.2.7, error codes Table 21; CiA 408 adds none we use) -----------------------
EMCY_STRUCT = struct.Struct("<HB5s")
EMCY_NO_ERROR = 0x0000
EMCY_GENERIC = 0x1000
EMCY_PDO_LENGTH = 0x8210          # PDO not processed due to length error
EMCY_RPDO_TIMEOUT = 0x8250        # RPDO deadline (0x1400.5 event timer) expired
EMCY_HEARTBEAT = 0x8130           # life guard or heartbeat error
EMCY_BUS_OFF_RECOVERED = 0x8140   # recovered from bus-off
EMCY_SYNC_LENGTH = 0x8240         # unexpected SYNC data length
EMCY_SENSOR = 0x5000              # device hardware (stuck sensor detected by the node)
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10

# -- PDO layouts (little-endian, CiA 301 7.1.1) ------------------------------------------------
#: Valve RPDO1: control word 0x6040 (UINT16), spool setpoint 0x6300.1 (INT16).
VALVE_RPDO = struct.Struct("<Hh")
VALVE_RPDO_MAPPING = (0x60400010, 0x63000110)
#: Valve TPDO1: status word 0x6041 (UINT16), spool actual 0x6301.1 (INT16), Delta-P 0x2381 (INT32).
VALVE_TPDO = struct.Struct("<Hhi")
VALVE_TPDO_MAPPING = (0x60410010, 0x63010110, 0x23810020)
#: Sensor TPDO1: AI input PV 0x9130.1 (INT32, CiA 404), value = count * 10^-0x6132.
SENSOR_TPDO = struct.Struct("<i")
SENSOR_TPDO_MAPPING = (0x91300120,)
SYNC_FRAME = struct.Struct("<B")
HEARTBEAT_FRAME = struct.Struct("<B")
NMT_FRAME = struct.Struct("<BB")

#: CiA 404 decimal digits (0x6132) the wire scaling of drivers/wire.py implies.
LVDT_DECIMAL_DIGITS = 7     # 1 count = 1e-7 m = wire.DISP_M_PER_COUNT
ACCEL_DECIMAL_DIGITS = 5    # 1 count = 1e-5 m/s^2 = wire.ACC_M_S2_PER_COUNT
assert 10.0 ** -LVDT_DECIMAL_DIGITS == wire.DISP_M_PER_COUNT
assert 10.0 ** -ACCEL_DECIMAL_DIGITS == wire.ACC_M_S2_PER_COUNT

# -- HIL-only manufacturer objects (0x2000 fault injection, 0x2100 plant truth) ----------------
OD_FAULTS = 0x2000
FAULT_SUB_DROP_PERMILLE = 1
FAULT_SUB_LATE_US = 2
FAULT_SUB_SILENT = 3
VALVE_FAULT_SUB_BUS_OFF = 4
VALVE_FAULT_SUB_STIFFNESS_PERMILLE = 5
SENSOR_FAULT_SUB_STUCK = 4
SENSOR_FAULT_SUB_NOISE_COUNTS = 5
OD_TRUTH = 0x2100
TRUTH_SUB_DISP = 1          # INT32, 0.1 um
TRUTH_SUB_VEL = 2           # INT32, um/s
TRUTH_SUB_SYNC_COUNT = 3    # UINT32
TRUTH_SUB_FREE_RUNNING = 4  # UINT8, 1 after the master was lost in lockstep mode

#: python-can error frame class bit for bus-off (linux/can/error.h CAN_ERR_BUSOFF).
CAN_ERR_BUSOFF = 0x00000040


def heartbeat_consumer_entry(producer_node_id: int, timeout_ms: int) -> int:
    """0x1016 sub-entry: bits 16..23 node id of the producer, bits 0..15 time [ms] (CiA 301 7.5.2.33)."""
    if not (0 < producer_node_id < 128 and 0 <= timeout_ms <= 0xFFFF):
        raise ValueError("heartbeat consumer entry out of range")
    return (producer_node_id << 16) | timeout_ms
