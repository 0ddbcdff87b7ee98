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
                                 master -> DO node  applied on reception (hydraulics on/off)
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
EDS_DIO = EDS_DIR / "dio.eds"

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
#: The hydraulic power unit's digital-output node (CiA 401): bit 0 of output 0x6200.1 = supply on.
DEFAULT_DIO_NODE_ID = 4
#: The master's own node id: its heartbeat is 0x700 + this, consumed by the valve (0x1016).
DEFAULT_MASTER_NODE_ID = 0x7F

#: 0x1019 synchronous counter overflow value: SYNC carries a 1-byte counter 1..240.
#: 240 is the largest value CiA 301 allows and a multiple of every PDO sync period.
SYNC_COUNTER_OVERFLOW = 240

# -- device profile numbers in the low word of 0x1000 device type ------------------------------
PROFILE_CIA401 = 401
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


# -- valve device state machine (CiA 408, as digital servo valves implement it) -----------------
# Control word 0x6040 bits: D (0) disabled, H (1) hold, M (2) device mode active, R (3) reset
# fault (rising edge).  Status word 0x6041 bits 0..3 report D, H, M and R = ready (no fault);
# bit 4 reports local control (0x604F = 1: the valve obeys its local control word, not the
# bus).  Every transition the control word allows from the present state is taken within one
# evaluation, so a control word of ACTIVE from INIT passes DISABLED and HOLD.
CW_D = 0x0001
CW_H = 0x0002
CW_M = 0x0004
CW_RESET_FAULT = 0x0008
CW_DHM_MASK = 0x0007
CW_INIT = 0x0000
CW_DISABLED = CW_D
CW_HOLD = CW_D | CW_H
CW_ACTIVE = CW_D | CW_H | CW_M

SW_STATE_MASK = 0x000F
SW_READY = 0x0008
SW_LOCAL = 0x0010

#: 0x6042 device mode (INT8): where the setpoints come from.  1 = setpoint input via the bus.
OD_DEVICE_MODE = 0x6042
DEVICE_MODE_BUS = 1
#: 0x6043 control mode (INT8): which loop the valve closes.  2 = spool position control
#: (closed loop), the mode whose setpoint 0x6300 and hold setpoint 0x6314 the cyclic path uses.
OD_CONTROL_MODE = 0x6043
CONTROL_MODE_SPOOL_POSITION = 2
#: 0x604F local (INT8): 0 = control word from the bus, 1 = local control word (bus ignored).
OD_LOCAL = 0x604F


class ValveState(enum.Enum):
    """Device state of the CiA 408 valve.  ``status_word`` is its RMHD pattern (0x6041 bits 0..3).

    NOT_READY and FAULT_INIT share the pattern 0000, so a master reading 0000 sees NOT_READY;
    both mean "not commandable".  Spool: failsafe position in NOT_READY, INIT, DISABLED,
    FAULT_INIT and FAULT_DISABLED (the actuator is off); hold setpoint 0x6314 in HOLD and
    FAULT_HOLD and during FAULT_REACTION (reaction to hold); setpoint 0x6300 only in ACTIVE.
    """

    NOT_READY = "not_ready"
    INIT = "init"
    DISABLED = "disabled"
    HOLD = "hold"
    ACTIVE = "active"
    FAULT_REACTION = "fault_reaction"
    FAULT_INIT = "fault_init"
    FAULT_DISABLED = "fault_disabled"
    FAULT_HOLD = "fault_hold"

    @property
    def status_word(self) -> int:
        return _STATUS_WORD[self]

    @property
    def is_fault(self) -> bool:
        return self in _FAULT_TWIN.values() or self is ValveState.FAULT_REACTION

    @classmethod
    def from_status_word(cls, sw: int) -> "ValveState":
        """The state a status word reports (bits 0..3); ValueError for a pattern no state has."""
        try:
            return _FROM_STATUS_WORD[sw & SW_STATE_MASK]
        except KeyError:
            raise ValueError(f"status word 0x{sw:04X}: RMHD pattern {sw & SW_STATE_MASK:04b} is no valve state") from None


S = ValveState
_STATUS_WORD = {S.NOT_READY: 0x0, S.INIT: 0x8, S.DISABLED: 0x9, S.HOLD: 0xB, S.ACTIVE: 0xF,
                S.FAULT_REACTION: 0x7, S.FAULT_INIT: 0x0, S.FAULT_DISABLED: 0x1, S.FAULT_HOLD: 0x3}
_FROM_STATUS_WORD = {sw: s for s, sw in _STATUS_WORD.items() if s is not S.FAULT_INIT}
#: The fault state of each operating level, and back (a reset returns to the same level).
_FAULT_TWIN = {S.INIT: S.FAULT_INIT, S.DISABLED: S.FAULT_DISABLED, S.HOLD: S.FAULT_HOLD}
_RESET_TO = {f: s for s, f in _FAULT_TWIN.items()}
FAILSAFE_STATES = frozenset({S.NOT_READY, S.INIT, S.DISABLED, S.FAULT_INIT, S.FAULT_DISABLED})
HOLD_STATES = frozenset({S.HOLD, S.FAULT_HOLD, S.FAULT_REACTION})


class Transition(enum.Enum):
    """Allowed transitions, numbered as the valves' device state machine numbers them (TRn)."""

    TR1_INIT_DONE = (S.NOT_READY, S.INIT)
    TR2_ACTIVATE_DISABLED = (S.INIT, S.DISABLED)
    TR3_ACTIVATE_HOLD = (S.DISABLED, S.HOLD)
    TR4_ACTIVATE_ACTIVE = (S.HOLD, S.ACTIVE)
    TR5_DEACTIVATE_ACTIVE = (S.ACTIVE, S.HOLD)
    TR6_DEACTIVATE_HOLD = (S.HOLD, S.DISABLED)
    TR7_DEACTIVATE_DISABLED = (S.DISABLED, S.INIT)
    TR8_FAULT_FROM_INIT = (S.INIT, S.FAULT_REACTION)
    TR8_FAULT_FROM_DISABLED = (S.DISABLED, S.FAULT_REACTION)
    TR8_FAULT_FROM_HOLD = (S.HOLD, S.FAULT_REACTION)
    TR8_FAULT_FROM_ACTIVE = (S.ACTIVE, S.FAULT_REACTION)
    TR8_FAULT_FROM_FAULT_DISABLED = (S.FAULT_DISABLED, S.FAULT_REACTION)
    TR8_FAULT_FROM_FAULT_HOLD = (S.FAULT_HOLD, S.FAULT_REACTION)
    TR9_REACTION_TO_HOLD = (S.FAULT_REACTION, S.FAULT_HOLD)
    TR12_REACTION_TO_DISABLED = (S.FAULT_REACTION, S.FAULT_DISABLED)
    TR13_REACTION_TO_INIT = (S.FAULT_REACTION, S.FAULT_INIT)
    TR10_RESET_FAULT_DISABLED = (S.FAULT_DISABLED, S.DISABLED)
    TR11_RESET_FAULT_HOLD = (S.FAULT_HOLD, S.HOLD)
    TR14_RESET_FAULT_INIT = (S.FAULT_INIT, S.INIT)
    TR15_FAULT_HOLD_TO_DISABLED = (S.FAULT_HOLD, S.FAULT_DISABLED)
    TR16_FAULT_DISABLED_TO_INIT = (S.FAULT_DISABLED, S.FAULT_INIT)


#: Allowed (from, to) pairs: exactly the table above, nothing else.
ALLOWED_TRANSITIONS: frozenset[tuple[ValveState, ValveState]] = frozenset(t.value for t in Transition)


def _step(state: ValveState, cw: int, reset_edge: bool) -> ValveState | None:
    """The one transition control word ``cw`` asks for in ``state``, or None."""
    d, h, m = cw & CW_D, cw & CW_H, cw & CW_M
    if state is S.INIT:
        return S.DISABLED if d else None
    if state is S.DISABLED:
        return S.HOLD if d and h else S.INIT if not (d or h or m) else None
    if state is S.HOLD:
        return S.ACTIVE if d and h and m else S.DISABLED if not (h or m) else None
    if state is S.ACTIVE:
        return S.HOLD if not m else None
    # Fault states: the control word can lower the level (TR15, TR16) but never raise it; the
    # rising edge of R leaves the fault at the level reached (TR10, TR11, TR14).
    if state is S.FAULT_HOLD and not (h or m):
        return S.FAULT_DISABLED
    if state is S.FAULT_DISABLED and not (d or h or m):
        return S.FAULT_INIT
    if reset_edge and state in _RESET_TO:
        return _RESET_TO[state]
    return None


def next_state(state: ValveState, cw: int, prev_cw: int) -> ValveState:
    """One evaluation of the state machine for control word ``cw`` (previous ``prev_cw``).

    Takes every transition the control word allows, one allowed step at a time, and ends
    where none applies.  The rising edge of bit R is consumed by the first reset it makes.
    NOT_READY and FAULT_REACTION are left only by the device itself (:func:`fault_reaction_done`).
    """
    edge = bool(cw & CW_RESET_FAULT and not prev_cw & CW_RESET_FAULT)
    for _ in range(len(ValveState)):
        nxt = _step(state, cw, edge)
        if nxt is None:
            return state
        _check(state, nxt)
        if nxt is _RESET_TO.get(state):
            edge = False
        state = nxt
    return state


def fault(state: ValveState) -> ValveState:
    """TR8: a fault was detected; the valve enters FAULT_REACTION (and sends its EMCY)."""
    if state is S.FAULT_REACTION:
        return state
    if state is S.NOT_READY or state is S.FAULT_INIT:
        return state  # nothing is driven: the fault is recorded, the state stays
    _check(state, S.FAULT_REACTION)
    return S.FAULT_REACTION


def fault_reaction_done(before: ValveState, reaction: ValveState = S.FAULT_HOLD) -> ValveState:
    """Where FAULT_REACTION ends (TR9/TR12/TR13): the reaction's state (FAULT_HOLD or
    FAULT_DISABLED), never above the level of the state the fault came from ``before``."""
    level = {S.INIT: S.FAULT_INIT, S.FAULT_INIT: S.FAULT_INIT, S.NOT_READY: S.FAULT_INIT,
             S.DISABLED: S.FAULT_DISABLED, S.FAULT_DISABLED: S.FAULT_DISABLED}.get(before)
    if level is S.FAULT_INIT or (level is S.FAULT_DISABLED and reaction is S.FAULT_HOLD):
        reaction = level
    _check(S.FAULT_REACTION, reaction)
    return reaction


def reset_control_word(state: ValveState, target: ValveState = S.DISABLED) -> tuple[int, int]:
    """The two control words (level, then level with R) that reset a fault to ``target``."""
    cw = control_word_for(target)
    return cw, cw | CW_RESET_FAULT


def control_word_target(cw: int) -> ValveState:
    """The operating state a control word's D/H/M bits ask for (INIT when none is set)."""
    d, h, m = cw & CW_D, cw & CW_H, cw & CW_M
    if d and h and m:
        return S.ACTIVE
    if d and h:
        return S.HOLD
    return S.DISABLED if d else S.INIT


def control_word_for(state: ValveState) -> int:
    """The control word that asks for ``state`` (fault states are entered, not commanded)."""
    try:
        return {S.ACTIVE: CW_ACTIVE, S.HOLD: CW_HOLD, S.DISABLED: CW_DISABLED, S.INIT: CW_INIT}[state]
    except KeyError:
        raise ValueError(f"{state.name} is entered by the valve, not commanded") from None


def _check(a: ValveState, b: ValveState) -> None:
    if (a, b) not in ALLOWED_TRANSITIONS:
        raise ValueError(f"valve transition {a.name} -> {b.name} is not allowed")


# -- EMCY (CiA 301 7.2.7, error codes Table 21; CiA 408 adds none we use) -----------------------
EMCY_STRUCT = struct.Struct("<HB5s")
EMCY_NO_ERROR = 0x0000
EMCY_GENERIC = 0x1000
EMCY_COMMUNICATION = 0x8100       # communication, generic (used for SYNC loss, 0x1006)
EMCY_CAN_OVERRUN = 0x8110         # CAN overrun (objects lost)
EMCY_ERROR_PASSIVE = 0x8120       # CAN in error passive mode
EMCY_HEARTBEAT = 0x8130           # life guard or heartbeat error
EMCY_BUS_OFF_RECOVERED = 0x8140   # recovered from bus-off
EMCY_PDO_LENGTH = 0x8210          # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220 # PDO length exceeded
EMCY_SYNC_LENGTH = 0x8240         # unexpected SYNC data length
EMCY_RPDO_TIMEOUT = 0x8250        # RPDO deadline (0x1400.5 event timer) expired
EMCY_SENSOR = 0x5000              # device hardware (stuck sensor detected by the node)
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_COMMUNICATION = 0x10

#: Codes a node reports about a frame it dropped or a bus condition it recovered from by
#: itself: the device keeps working, so they are warnings (one stray frame must not stop a
#: test).  A lasting problem shows up as an error anyway (RPDO deadline, heartbeat, status word).
EMCY_WARNING_CODES = frozenset({EMCY_CAN_OVERRUN, EMCY_ERROR_PASSIVE, EMCY_BUS_OFF_RECOVERED,
                                EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED, EMCY_SYNC_LENGTH})

_EMCY_CLASSES = ((0x0000, "error reset"), (0x1000, "generic error"), (0x2000, "current"),
                 (0x3000, "voltage"), (0x4000, "temperature"), (0x5000, "device hardware"),
                 (0x6000, "device software"), (0x7000, "additional modules"), (0x8000, "monitoring"),
                 (0x9000, "external error"), (0xF000, "additional functions"), (0xFF00, "device specific"))
_EMCY_NAMES = {EMCY_COMMUNICATION: "communication", EMCY_CAN_OVERRUN: "CAN overrun",
               EMCY_ERROR_PASSIVE: "CAN error passive", EMCY_HEARTBEAT: "heartbeat/life guard error",
               EMCY_BUS_OFF_RECOVERED: "recovered from bus-off", EMCY_PDO_LENGTH: "PDO length error",
               EMCY_PDO_LENGTH_EXCEEDED: "PDO length exceeded", EMCY_SYNC_LENGTH: "unexpected SYNC length",
               EMCY_RPDO_TIMEOUT: "RPDO deadline expired"}


class EmcyClass(enum.Enum):
    RESET = "reset"       # 0x0000: the node's errors are gone
    WARNING = "warning"   # logged and counted
    ERROR = "error"       # trips the driver


def classify_emcy(code: int, error_register: int) -> EmcyClass:
    """Class of an EMCY by its error code and error register 0x1001 (CiA 301 7.2.7.1).

    0x0000 is the error reset.  A code from :data:`EMCY_WARNING_CODES`, or any code sent with
    an error register of 0 (no error present in the device), is a warning.  Everything else
    is an error: the device reports a present error with bit 0 (generic) set.
    """
    if code == EMCY_NO_ERROR:
        return EmcyClass.RESET
    if code in EMCY_WARNING_CODES or error_register == 0:
        return EmcyClass.WARNING
    return EmcyClass.ERROR


def describe_emcy(code: int, error_register: int) -> str:
    """One-line text of an EMCY, e.g. ``EMCY 0x8130 heartbeat/life guard error (error register 0x11)``."""
    name = _EMCY_NAMES.get(code)
    if name is None:
        name = next(n for base, n in reversed(_EMCY_CLASSES) if code >= base)
    return f"EMCY 0x{code:04X} {name} (error register 0x{error_register:02X})"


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
#: Digital-output RPDO1: write output 8-bit 0x6200.1 (UINT8), transmission type 255: applied
#: on reception (CiA 401 outputs are event-driven, not synchronous).
DIO_RPDO = struct.Struct("<B")
DIO_RPDO_MAPPING = (0x62000108,)
DIO_TRANSMISSION_TYPE = 0xFF
OD_DO_WRITE = 0x6200
OD_DO_ERROR_MODE = 0x6206     # 1 per bit: on a device fault the output takes its error value
OD_DO_ERROR_VALUE = 0x6207    # the value it takes
DO_HYDRAULICS_ON = 0x01       # bit 0: hydraulic supply on (pump loaded); 0 = unloaded, no pressure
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
