"""Start-up configuration of the rig's CANopen nodes over SDO (off the loop, ``canopen`` library).

One job: bring every node from whatever state it powered up in to a known, checked
configuration, or refuse with a :class:`DriverOpenError` that names the node and the object.
Every SDO access goes through :class:`NodeSdo`, which turns each kind of failure (no answer,
abort, a short or malformed response that makes ``canopen`` raise ``struct.error`` or
``ValueError``) into that one error type, so ``open()`` never lets anything else escape.

Per node (CiA 301): device type 0x1000 (profile), identity 0x1018 (product code = EDS), PDO
communication and mapping objects, producer heartbeat 0x1017; 0x1019 only if it differs from
240, and then only with 0x1006 = 0 around the write (CiA 301 refuses 0x1019 otherwise).  0x1006
itself is never armed: the master is the only SYNC producer, and a SYNC-loss EMCY from a
consumer would trip a lockstep run, where SYNCs are not periodic.

Valve (CiA 408): local 0x604F must be 0 (local control is refused, not worked around); the
device state is brought to DISABLED from any state (INIT, NOT_READY, FAULT_REACTION,
FAULT_HOLD, FAULT_DISABLED: the fault reset is the rising edge of control word bit R at the
DISABLED level); device mode 0x6042 = 1 (setpoint via bus) and control mode 0x6043 = 2
(spool position) are checked and set with the actuator off; then consumer heartbeat 0x1016,
hold setpoint 0x6314, RPDO deadline 0x1400.5.

Digital output (CiA 401, hydraulics): RPDO1 checked (transmission type 255), consumer heartbeat
0x1016, error mode 0x6206.1 bit 0 = 1 and error value 0x6207.1 bit 0 = 0, so a lost master
unloads the supply.
"""

from __future__ import annotations

import time

from drivers import wire
from drivers.base import DriverOpenError
from drivers.canopen import protocol as P

#: How long a valve may take to finish NOT_READY or FAULT_REACTION by itself [s].
_SETTLE_S = 1.0


class NodeSdo:
    """SDO access to one node that fails only with :class:`DriverOpenError` naming the object."""

    def __init__(self, label: str, rn, where: str):
        self.label = label
        self.rn = rn
        self.where = where

    def _var(self, index: int, sub: int | None):
        return self.rn.sdo[index] if sub is None else self.rn.sdo[index][sub]

    def _fail(self, exc: Exception, verb: str, index: int, sub: int | None) -> DriverOpenError:
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        obj = f"0x{index:04X}" + ("" if sub is None else f".{sub}")
        if isinstance(exc, SdoCommunicationError):
            return DriverOpenError(f"{self.label} did not answer on {self.where} ({verb} {obj}: {exc}); "
                                   f"is it powered and is its node id {self.rn.id}?")
        if isinstance(exc, SdoAbortedError):
            return DriverOpenError(f"{self.label} refused {verb} {obj}: {exc}")
        return DriverOpenError(f"{self.label}: malformed SDO answer {verb} {obj} "
                               f"({type(exc).__name__}: {exc})")

    def _access(self, verb: str, index: int, sub: int | None, *value):
        try:
            var = self._var(index, sub)
            if value:
                var.raw = value[0]
                return None
            return var.raw
        except Exception as exc:  # noqa: BLE001 - whatever a bad answer makes canopen raise
            raise self._fail(exc, verb, index, sub) from None

    def read(self, index: int, sub: int | None = None) -> int:
        value = self._access("reading", index, sub)
        if not isinstance(value, int):
            raise DriverOpenError(f"{self.label}: 0x{index:04X} is {value!r}, expected an integer")
        return value

    def write(self, index: int, sub: int | None, value: int) -> None:
        self._access(f"writing {value} to", index, sub, value)


def configure_node(drv, n, rn) -> None:
    """Check and configure one node (``n`` is the driver's record of it, ``rn`` canopen's)."""
    sdo = NodeSdo(n.label(), rn, f"{drv.interface}:{drv.channel}")
    device_type = sdo.read(0x1000)
    if device_type & 0xFFFF != n.profile:
        raise DriverOpenError(f"{n.label()}: device type 0x{device_type:08X} is not a CiA {n.profile} device")
    ident = {"vendor_id": sdo.read(0x1018, 1), "product_code": sdo.read(0x1018, 2),
             "revision": sdo.read(0x1018, 3), "serial": sdo.read(0x1018, 4)}
    want_product, source = rn.object_dictionary[0x1018][2].default, n.eds.name
    if n.role == "valve":  # the rig file names the valve it was rated with
        rv = drv.rig.valve
        want_product, source = rv.product_code, f"the rig file's valve ({rv.model})"
        if ident["vendor_id"] != rv.vendor_id:
            raise DriverOpenError(f"{n.label()}: 0x1018:1 vendor-ID 0x{ident['vendor_id']:08X}, expected "
                                  f"0x{rv.vendor_id:08X} from {source}")
    if ident["product_code"] != want_product:
        raise DriverOpenError(f"{n.label()}: product code 0x{ident['product_code']:08X}, expected "
                              f"0x{want_product:08X} from {source}")
    n.identity = ident
    # The cyclic path assumes these layouts; a node configured otherwise would be decoded wrong.
    if n.role == "dio":
        check_pdo(n, sdo, 0x1400, 0x1600, P.COB_RPDO1_BASE + n.node_id, P.DIO_RPDO_MAPPING,
                  P.DIO_TRANSMISSION_TYPE)
    else:
        mapping = P.VALVE_TPDO_MAPPING if n.role == "valve" else P.SENSOR_TPDO_MAPPING
        check_pdo(n, sdo, 0x1800, 0x1A00, P.COB_TPDO1_BASE + n.node_id, mapping, 1)
        set_sync_overflow(sdo)
    if n.role == "valve":
        check_pdo(n, sdo, 0x1400, 0x1600, P.COB_RPDO1_BASE + n.node_id, P.VALVE_RPDO_MAPPING, 1)
    elif n.role in ("lvdt", "accel"):
        digits = sdo.read(0x6132, 1)
        want = P.LVDT_DECIMAL_DIGITS if n.role == "lvdt" else P.ACCEL_DECIMAL_DIGITS
        if digits != want:
            raise DriverOpenError(f"{n.label()}: 0x6132 decimal digits {digits}, drivers/wire.py needs {want}")
    sdo.write(0x1017, None, drv.heartbeat_period_ms)
    if n.role in ("valve", "dio"):
        sdo.write(0x1016, 1, P.heartbeat_consumer_entry(drv.master_node_id, drv.heartbeat_timeout_ms))
    if n.role == "valve":
        configure_valve(drv, n, sdo)
    elif n.role == "dio":
        sdo.write(P.OD_DO_ERROR_MODE, 1, P.DO_HYDRAULICS_ON)
        sdo.write(P.OD_DO_ERROR_VALUE, 1, 0)


def set_sync_overflow(sdo: NodeSdo) -> None:
    """0x1019 = 240, written only when it differs, with 0x1006 = 0 around it (CiA 301 7.5.2.22)."""
    if sdo.read(0x1019) == P.SYNC_COUNTER_OVERFLOW:
        return
    period = sdo.read(0x1006)
    if period:
        sdo.write(0x1006, None, 0)
    sdo.write(0x1019, None, P.SYNC_COUNTER_OVERFLOW)
    if period:
        sdo.write(0x1006, None, period)


def check_pdo(n, sdo: NodeSdo, comm: int, mapping_index: int, cob: int, mapping: tuple, ttype: int) -> None:
    cob_id = sdo.read(comm, 1)
    if cob_id & 0x8000_0000 or cob_id & 0x7FF != cob:
        raise DriverOpenError(f"{n.label()}: PDO 0x{comm:04X} COB-ID 0x{cob_id:08X}, expected 0x{cob:03X} valid")
    got_type = sdo.read(comm, 2)
    if got_type != ttype:
        raise DriverOpenError(f"{n.label()}: PDO 0x{comm:04X} transmission type {got_type}, expected {ttype}")
    got = tuple(sdo.read(mapping_index, i + 1) for i in range(sdo.read(mapping_index, 0)))
    if got != mapping:
        raise DriverOpenError(f"{n.label()}: PDO mapping 0x{mapping_index:04X} is "
                              f"{[hex(m) for m in got]}, expected {[hex(m) for m in mapping]}")


def valve_state(n, sdo: NodeSdo) -> P.ValveState:
    """The valve's state from 0x6041; local control (bit 4) and unknown patterns refused."""
    sw = sdo.read(0x6041)
    if sw & P.SW_LOCAL:
        raise DriverOpenError(f"{n.label()} is in local control (status word 0x{sw:04X} bit 4): it ignores "
                              "the bus; switch it to bus control (0x604F = 0) at the valve")
    try:
        return P.ValveState.from_status_word(sw)
    except ValueError as exc:
        raise DriverOpenError(f"{n.label()}: {exc}") from None


def _settle(n, sdo: NodeSdo, leaving: P.ValveState) -> P.ValveState:
    """Wait (bounded) while the valve leaves a state only it can leave (NOT_READY, FAULT_REACTION)."""
    deadline = time.monotonic() + _SETTLE_S
    state = valve_state(n, sdo)
    while state is leaving and time.monotonic() < deadline:
        time.sleep(0.02)
        state = valve_state(n, sdo)
    return state


def configure_valve(drv, n, sdo: NodeSdo) -> None:
    local = sdo.read(P.OD_LOCAL)
    if local != 0:
        raise DriverOpenError(f"{n.label()} is in local control (0x604F = {local}): it ignores the bus; "
                              "switch it to bus control at the valve")
    state = valve_state(n, sdo)
    if state is P.ValveState.NOT_READY:
        # Still initialising (TR1 comes by itself), or FAULT_INIT (same pattern): reset at INIT (TR14).
        sdo.write(0x6040, None, P.CW_INIT)
        sdo.write(0x6040, None, P.CW_INIT | P.CW_RESET_FAULT)
        state = _settle(n, sdo, P.ValveState.NOT_READY)
    if state is P.ValveState.FAULT_REACTION:
        state = _settle(n, sdo, P.ValveState.FAULT_REACTION)
    if state.is_fault:
        # TR15 lowers FAULT_HOLD to FAULT_DISABLED; the rising edge of R then resets it (TR10).
        for cw in P.reset_control_word(state, P.ValveState.DISABLED):
            sdo.write(0x6040, None, cw)
    sdo.write(0x6040, None, P.CW_DISABLED)
    state = valve_state(n, sdo)
    if state is not P.ValveState.DISABLED:
        raise DriverOpenError(f"{n.label()} is {state.name} after control word 0x{P.CW_DISABLED:04X} "
                              "and a fault reset; expected DISABLED")
    # Setpoint path, with the actuator off: the bus setpoint 0x6300 in spool position control.
    for index, want, what in ((P.OD_DEVICE_MODE, P.DEVICE_MODE_BUS, "device mode (setpoint via bus)"),
                              (P.OD_CONTROL_MODE, P.CONTROL_MODE_SPOOL_POSITION, "control mode (spool position)")):
        if sdo.read(index) != want:
            sdo.write(index, None, want)
            got = sdo.read(index)
            if got != want:
                raise DriverOpenError(f"{n.label()}: 0x{index:04X} {what} is {got} after writing {want}")
    sdo.write(0x6314, 1, wire.encode_valve(drv.hold_setpoint_v, drv.rig.valve.full_scale_v))
    sdo.write(0x1400, 5, 0 if drv.lockstep else drv.rpdo_timeout_ms)
    drv.set_valve_state(state)
