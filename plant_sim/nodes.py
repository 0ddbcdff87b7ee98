"""The HIL simulator's CAN nodes: a CiA 408 servo valve and two CiA 404 sensors.

Each node has the object dictionary of its shipped EDS (``drivers/eds/*.eds``, parsed by the
``canopen`` library, so the schema is the master's), an SDO server, the CiA 301 NMT slave
state machine and a heartbeat producer.  The valve also runs the CiA 408 device state machine
of :mod:`drivers.canopen.protocol` and consumes the master's heartbeat (0x1016).

The nodes do not own the bus: they hand frames to a transmitter (the simulator), which may
drop or delay them (fault injection) or suppress everything (silent node, bus-off).  The SDO
server here is written from CiA 301 rather than borrowed from ``canopen``, so the interop
tests, which drive these nodes with the ``canopen`` client, compare two implementations
(:mod:`plant_sim.sdo_server`).

Per-SYNC methods (``valve_command_counts``, ``tpdo``) use pre-built messages and
:class:`struct.Struct` packers; SDO and NMT handling is off the cyclic path.
"""

from __future__ import annotations

import logging
import random
import struct
import time
from typing import Callable

from drivers.canopen import protocol as P
from plant_sim.sdo_server import ABORT_STATE, ObjectStore, SdoAbort, SdoServer

_log = logging.getLogger(__name__)

class Transmitter:
    """What a node needs from the simulator: send now, or send after a delay (late-frame fault)."""

    def send(self, msg) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def send_later(self, msg, delay_s: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError


def _frame(cob: int, dlc: int):
    import can

    return can.Message(arbitration_id=cob, data=bytearray(dlc), is_extended_id=False)


class CanNode:
    """CiA 301 slave: object dictionary, SDO server, NMT state, heartbeat, EMCY, one TPDO."""

    role = "node"

    def __init__(self, node_id: int, eds_path, tx: Transmitter, tpdo_struct: struct.Struct,
                 serial: int, fault_seed: int = 0):
        self.node_id = node_id
        self.tx = tx
        self.store = ObjectStore(eds_path, node_id)
        self.sdo = SdoServer(self.store)
        self.serial = serial
        self.store.values[(0x1018, 4)] = serial
        self.nmt_state = P.NmtState.BOOT_UP
        self._hb_msg = _frame(P.COB_HEARTBEAT_BASE + node_id, 1)
        self._emcy_msg = _frame(P.COB_EMCY_BASE + node_id, P.EMCY_STRUCT.size)
        self._sdo_msg = _frame(P.COB_SDO_TX_BASE + node_id, 8)
        self.tpdo_msg = _frame(P.COB_TPDO1_BASE + node_id, tpdo_struct.size) if tpdo_struct else None
        self.tpdo_struct = tpdo_struct
        self.next_hb_t = 0.0
        self._hb_producer = 0
        self._hb_timeout_s = 0.0
        self._hb_last_t = 0.0
        self._hb_monitoring = False
        self.lost_master = False
        self._rng = random.Random((fault_seed << 8) ^ node_id)
        self.drop_permille = 0
        self.late_s = 0.0
        self.silent = False
        self.counters = {"tpdo_sent": 0, "tpdo_dropped": 0, "tpdo_late": 0, "sdo": 0, "emcy_sent": 0,
                         "bad_frames": 0}
        f = P.OD_FAULTS
        self.store.on_write[(f, P.FAULT_SUB_DROP_PERMILLE)] = self._set_drop
        self.store.on_write[(f, P.FAULT_SUB_LATE_US)] = lambda v: setattr(self, "late_s", v * 1e-6)
        self.store.on_write[(f, P.FAULT_SUB_SILENT)] = lambda v: setattr(self, "silent", bool(v))
        self.store.on_write[(0x1019, 0)] = self._set_sync_overflow
        if (0x1016, 1) in self.store.vars:
            self.store.on_write[(0x1016, 1)] = self._set_consumer

    def _set_sync_overflow(self, value: int) -> None:
        # CiA 301 7.5.2.22: 0x1019 may be changed only while 0x1006 is 0.
        if self.store.values[(0x1006, 0)] != 0:
            raise SdoAbort(ABORT_STATE, "0x1019 while 0x1006 is not 0")

    def _set_drop(self, v) -> None:
        self.drop_permille = int(v)

    # -- NMT ---------------------------------------------------------------------------------
    @property
    def heartbeat_period_s(self) -> float:
        return self.store.values[(0x1017, 0)] * 1e-3

    def boot(self, now: float) -> None:
        """Power-on: boot-up message (heartbeat state 0), then PRE-OPERATIONAL (CiA 301 7.2.8.2)."""
        self.nmt_state = P.NmtState.BOOT_UP
        self.send_heartbeat(now)
        self.nmt_state = P.NmtState.PRE_OPERATIONAL

    def on_nmt(self, cmd: int, now: float) -> None:
        old = self.nmt_state
        if cmd == P.NmtCommand.START:
            self.nmt_state = P.NmtState.OPERATIONAL
        elif cmd == P.NmtCommand.STOP:
            self.nmt_state = P.NmtState.STOPPED
        elif cmd == P.NmtCommand.ENTER_PRE_OPERATIONAL:
            self.nmt_state = P.NmtState.PRE_OPERATIONAL
        elif cmd == P.NmtCommand.RESET_COMMUNICATION:
            self.store.reset(0x1000, 0x1FFF)
            self.store.values[(0x1018, 4)] = self.serial
            self.reset_communication()
            self.boot(now)
        elif cmd == P.NmtCommand.RESET_NODE:
            self.store.reset(0x0000, 0xFFFF)
            self.store.values[(0x1018, 4)] = self.serial
            self.reset_application()
            self.reset_communication()
            self.boot(now)
        else:
            self.counters["bad_frames"] += 1
            return
        if self.nmt_state != old:
            self.on_state_change(old, self.nmt_state, now)
            # A heartbeat at once on a state change, so the master need not wait a period.
            self.send_heartbeat(now)

    def on_state_change(self, old: int, new: int, now: float) -> None:
        pass

    def reset_communication(self) -> None:
        if (0x1016, 1) in self.store.vars:
            self._set_consumer(self.store.values[(0x1016, 1)])

    def reset_application(self) -> None:
        self.clear_hil_faults()
        self.lost_master = False

    def clear_hil_faults(self) -> None:
        """Switch off the HIL fault injection of this node (objects 0x2000)."""
        self.drop_permille, self.late_s, self.silent = 0, 0.0, False

    # -- heartbeat consumer (CiA 301 7.2.8.3.2.2), one entry: the master ----------------------
    def _set_consumer(self, entry: int) -> None:
        self._hb_producer = (entry >> 16) & 0x7F
        self._hb_timeout_s = (entry & 0xFFFF) * 1e-3
        self._hb_monitoring = False  # CiA 301: monitoring starts with the first heartbeat

    def on_heartbeat(self, producer: int, now: float) -> None:
        if producer == self._hb_producer and self._hb_timeout_s > 0:
            self._hb_last_t = now
            self._hb_monitoring = True

    def check_master(self, now: float) -> bool:
        """True once when the master's heartbeat times out (in any NMT state but STOPPED):
        the device's own reaction (:meth:`on_master_lost`), EMCY 0x8130, then 0x1029."""
        if not self._hb_monitoring or now - self._hb_last_t <= self._hb_timeout_s:
            return False
        self._hb_monitoring = False
        if self.nmt_state == P.NmtState.STOPPED:
            return False
        _log.warning("%s node %d: master heartbeat lost", self.role, self.node_id)
        self.lost_master = True
        self.on_master_lost(now)
        self.emcy(P.EMCY_HEARTBEAT, P.ERROR_REGISTER_GENERIC | P.ERROR_REGISTER_COMMUNICATION,
                  bytes([self._hb_producer]))
        behaviour = self.store.values[(0x1029, 1)]
        old = self.nmt_state
        if old == P.NmtState.OPERATIONAL:  # 0x1029 acts on a communication error in OPERATIONAL
            if behaviour == 0:
                self.nmt_state = P.NmtState.PRE_OPERATIONAL
            elif behaviour == 2:
                self.nmt_state = P.NmtState.STOPPED
        if self.nmt_state != old:
            self.on_state_change(old, self.nmt_state, now)
            self.send_heartbeat(now)
        return True

    def on_master_lost(self, now: float) -> None:
        pass

    def send_heartbeat(self, now: float) -> None:
        self._hb_msg.data[0] = self.nmt_state
        self.send(self._hb_msg)
        period = self.heartbeat_period_s
        self.next_hb_t = now + period if period > 0 else float("inf")

    def send(self, msg) -> None:
        if not self.silent:
            self.tx.send(msg)

    def emcy(self, code: int, register: int, vendor: bytes = b"") -> None:
        self.store.values[(0x1001, 0)] = register
        P.EMCY_STRUCT.pack_into(self._emcy_msg.data, 0, code, register, vendor[:5].ljust(5, b"\0"))
        self.counters["emcy_sent"] += 1
        self.send(self._emcy_msg)

    # -- SDO ---------------------------------------------------------------------------------
    def on_sdo(self, data: bytes) -> None:
        if self.nmt_state == P.NmtState.STOPPED:
            return  # CiA 301: only NMT and heartbeat in STOPPED
        self.counters["sdo"] += 1
        resp = self.sdo.handle(bytes(data))
        if resp:
            self._sdo_msg.data[:] = resp
            self.send(self._sdo_msg)

    # -- TPDO --------------------------------------------------------------------------------
    def send_tpdo(self) -> None:
        """Send the TPDO just packed into ``tpdo_msg`` (only OPERATIONAL; faults may drop/delay it)."""
        if self.nmt_state != P.NmtState.OPERATIONAL or self.silent:
            return
        if self.drop_permille and self._rng.random() * 1000.0 < self.drop_permille:
            self.counters["tpdo_dropped"] += 1
            return
        if self.late_s > 0.0:
            self.counters["tpdo_late"] += 1
            self.tx.send_later(_copy(self.tpdo_msg), self.late_s)
            return
        self.counters["tpdo_sent"] += 1
        self.tx.send(self.tpdo_msg)


def _copy(msg):
    import can

    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False)


class ValveNode(CanNode):
    """CiA 408 servo valve: control word 0x6040 / status word 0x6041, spool setpoint 0x6300,
    hold setpoint 0x6314, device mode 0x6042, control mode 0x6043, local 0x604F; RPDO1 =
    control word + setpoint applied at the next SYNC; TPDO1 = status + spool actual 0x6301 +
    Delta-P 0x2381; consumer of the master's heartbeat (0x1016).

    The full device state machine of :mod:`drivers.canopen.protocol`: power-on to INIT; a
    fault (master heartbeat lost, RPDO deadline) is FAULT_REACTION at once, with its EMCY,
    and then FAULT_HOLD (FAULT_DISABLED or FAULT_INIT from a lower level) once the reaction
    was reported in a TPDO.  Outside NMT OPERATIONAL the valve is not under bus control: it
    refuses control words above DISABLED (SDO abort 0x08000022), so nothing but a fault
    reset can be commanded there.
    """

    role = "valve"
    #: Spool position the valve's spring/failsafe function takes with the actuator off
    #: (NOT_READY, INIT, DISABLED, FAULT_INIT, FAULT_DISABLED).  0 = centred (closed, zero-lap).
    failsafe_counts = 0
    #: How long the fault reaction (spool to the hold setpoint) takes before FAULT_HOLD [s].
    reaction_time_s = 0.01

    def __init__(self, node_id: int, tx: Transmitter, serial: int = 1, fault_seed: int = 0):
        super().__init__(node_id, P.EDS_VALVE, tx, P.VALVE_TPDO, serial, fault_seed)
        self.state = P.ValveState.NOT_READY
        self._cw_rx = P.CW_INIT          # latest received control word (RPDO or SDO)
        self._sp_rx = 0                  # latest received spool setpoint [counts]
        self._sp_active = 0              # setpoint made active at the last SYNC [counts]
        self._cw_prev = P.CW_INIT        # control word at the previous evaluation (edge of bit R)
        self._fault_from = P.ValveState.NOT_READY
        self._reaction_reported = False
        self._reaction_t = 0.0
        self.fault_reason = ""
        self._rpdo_deadline_s = 0.0
        self._rpdo_t = 0.0
        self._rpdo_seen = False
        s = self.store
        s.on_write[(0x1400, 5)] = self._set_rpdo_deadline
        s.on_read[(0x6041, 0)] = self._read_status_word
        s.on_write[(0x6040, 0)] = self._sdo_control_word
        s.on_write[(0x6300, 1)] = lambda v: setattr(self, "_sp_rx", v)
        s.on_read[(0x6300, 1)] = lambda: self._sp_rx
        s.on_write[(P.OD_DEVICE_MODE, 0)] = self._check_mode_write
        s.on_write[(P.OD_CONTROL_MODE, 0)] = self._check_mode_write

    @property
    def status_word(self) -> int:
        return self.state.status_word | (P.SW_LOCAL if self.local else 0)

    def _read_status_word(self) -> int:
        self.complete_fault_reaction()  # a reaction outside OPERATIONAL has ended by the time it is read
        return self.status_word

    @property
    def local(self) -> bool:
        return self.store.values[(P.OD_LOCAL, 0)] == 1

    def _check_mode_write(self, value: int) -> None:
        # Device and control mode select the setpoint path: they change only with the actuator off.
        if self.state not in (P.ValveState.INIT, P.ValveState.DISABLED):
            raise SdoAbort(ABORT_STATE, f"mode change in {self.state.name}")

    def _set_rpdo_deadline(self, ms: int) -> None:
        self._rpdo_deadline_s = ms * 1e-3
        self._rpdo_seen = False  # monitoring starts with the next RPDO

    def boot(self, now: float) -> None:
        super().boot(now)
        if self.state is P.ValveState.NOT_READY:
            self.state = P.ValveState.INIT  # TR1: initialisation done

    def reset_communication(self) -> None:
        super().reset_communication()
        self._set_rpdo_deadline(self.store.values[(0x1400, 5)])

    def reset_application(self) -> None:
        super().reset_application()
        self.state = P.ValveState.NOT_READY
        self._cw_rx = self._cw_prev = P.CW_INIT
        self._sp_rx = self._sp_active = 0
        self.fault_reason = ""

    def _sdo_control_word(self, cw: int) -> None:
        # An SDO write is not synchronous: the state machine runs at once (start-up, fault reset).
        if self.nmt_state != P.NmtState.OPERATIONAL and P.control_word_target(cw) not in (
                P.ValveState.INIT, P.ValveState.DISABLED):
            raise SdoAbort(ABORT_STATE, "HOLD/ACTIVE need NMT OPERATIONAL")
        if self.local:
            raise SdoAbort(ABORT_STATE, "valve is in local control (0x604F = 1)")
        self._cw_rx = cw
        self._evaluate()

    def _evaluate(self) -> None:
        self.complete_fault_reaction()
        old = self.state
        if not self.local:  # in local control the bus control word has no influence
            self.state = P.next_state(self.state, self._cw_rx, self._cw_prev)
            self._cw_prev = self._cw_rx
        if self.state is P.ValveState.ACTIVE and old is not P.ValveState.ACTIVE:
            self._rpdo_t = time.monotonic()  # the deadline runs from activation at the earliest
        if old.is_fault and not self.state.is_fault:
            self.lost_master = False
            self.fault_reason = ""
            self.emcy(P.EMCY_NO_ERROR, 0)  # error reset (CiA 301 7.2.7.1)

    def on_state_change(self, old: int, new: int, now: float) -> None:
        if old == P.NmtState.OPERATIONAL and self.state in (P.ValveState.HOLD, P.ValveState.ACTIVE):
            # Without PDO communication the valve cannot be commanded: back to DISABLED.
            self.state = P.ValveState.DISABLED
            self._cw_rx = self._cw_prev = P.CW_DISABLED

    # -- faults ------------------------------------------------------------------------------
    def fault_reaction(self, why: str, code: int | None = None, register: int = 0) -> None:
        """TR8: enter FAULT_REACTION (spool to the hold setpoint at once), send the EMCY ``code``."""
        if self.state is not P.ValveState.FAULT_REACTION:
            self._fault_from = self.state
        self.state = P.fault(self.state)
        self._reaction_reported = False
        self._reaction_t = time.monotonic()
        self.fault_reason = why
        if code is not None:
            self.emcy(code, register)

    def complete_fault_reaction(self, now: float | None = None) -> None:
        """FAULT_REACTION ends (TR9/TR12/TR13) once a TPDO reported it, at once where no TPDO
        can (NMT not OPERATIONAL), and on the simulator's own clock (``now``, real-time mode)
        after :attr:`reaction_time_s` even without SYNC."""
        if self.state is P.ValveState.FAULT_REACTION and (
                self._reaction_reported or self.nmt_state != P.NmtState.OPERATIONAL
                or (now is not None and now - self._reaction_t >= self.reaction_time_s)):
            self.state = P.fault_reaction_done(self._fault_from)

    def on_master_lost(self, now: float) -> None:
        self.fault_reaction("master heartbeat lost")  # CanNode.check_master sends the EMCY 0x8130

    # -- cyclic ------------------------------------------------------------------------------
    def on_rpdo(self, msg) -> None:
        if self.nmt_state != P.NmtState.OPERATIONAL:
            return
        if len(msg.data) != P.VALVE_RPDO.size:
            self.counters["bad_frames"] += 1
            self.emcy(P.EMCY_PDO_LENGTH, P.ERROR_REGISTER_COMMUNICATION)
            return
        self._cw_rx, self._sp_rx = P.VALVE_RPDO.unpack_from(msg.data)
        self._rpdo_t = time.monotonic()
        self._rpdo_seen = True

    def check_rpdo(self, now: float) -> bool:
        """RPDO deadline monitoring (CiA 301 event timer 0x1400.5): an ACTIVE valve whose
        master stopped sending setpoints (a hung loop) makes its fault reaction to hold."""
        if not (self._rpdo_seen and self._rpdo_deadline_s > 0 and self.state is P.ValveState.ACTIVE
                and self.nmt_state == P.NmtState.OPERATIONAL and now - self._rpdo_t > self._rpdo_deadline_s):
            return False
        self._rpdo_seen = False
        _log.warning("valve node %d: no RPDO for %.0f ms, fault reaction to hold", self.node_id,
                     1e3 * (now - self._rpdo_t))
        self.fault_reaction("RPDO deadline expired", P.EMCY_RPDO_TIMEOUT,
                            P.ERROR_REGISTER_GENERIC | P.ERROR_REGISTER_COMMUNICATION)
        return True

    def on_sync(self) -> None:
        """At SYNC: run the state machine on the latest control word and make the latest
        RPDO setpoint the active one."""
        self._evaluate()
        self._sp_active = self._sp_rx

    def spool_command_counts(self) -> int:
        """The spool command the present state drives [counts]: the active setpoint in ACTIVE
        (0 from the local/analog input when 0x6042 is not bus), the hold setpoint 0x6314 in
        HOLD, FAULT_HOLD and FAULT_REACTION, the failsafe position otherwise."""
        state = self.state
        if state is P.ValveState.ACTIVE:
            return self._sp_active if self.store.values[(P.OD_DEVICE_MODE, 0)] == P.DEVICE_MODE_BUS \
                and not self.local else 0
        if state in P.HOLD_STATES:
            return self.store.values[(0x6314, 1)]
        return self.failsafe_counts

    def valve_command_counts(self) -> int:
        """:meth:`on_sync` then :meth:`spool_command_counts` (one SYNC of the valve)."""
        self.on_sync()
        return self.spool_command_counts()

    def pack_tpdo(self, spool_counts: int, dp_counts: int) -> None:
        P.VALVE_TPDO.pack_into(self.tpdo_msg.data, 0, self.status_word, spool_counts, dp_counts)

    def send_tpdo(self) -> None:
        sent = self.counters["tpdo_sent"] + self.counters["tpdo_late"]
        super().send_tpdo()
        if self.counters["tpdo_sent"] + self.counters["tpdo_late"] > sent:
            self._reaction_reported = True


class DigitalOutputNode(CanNode):
    """CiA 401 digital-output module of the hydraulic power unit: output 0x6200.1 (RPDO1,
    transmission type 255, applied on reception), bit 0 = hydraulic supply on.  On a device
    fault (master heartbeat lost) every output whose error-mode bit 0x6206.1 is set takes its
    error value 0x6207.1: by default the supply unloads, so a lost controller leaves no pressure."""

    role = "dio"

    def __init__(self, node_id: int, tx: Transmitter, on_output: Callable[[int], None],
                 serial: int = 1, fault_seed: int = 0):
        super().__init__(node_id, P.EDS_DIO, tx, None, serial, fault_seed)
        self._on_output = on_output
        self.store.on_write[(P.OD_DO_WRITE, 1)] = self._apply

    @property
    def output(self) -> int:
        return self.store.values[(P.OD_DO_WRITE, 1)]

    def _apply(self, value: int) -> None:
        self._on_output(int(value))

    def on_rpdo(self, msg) -> None:
        if self.nmt_state != P.NmtState.OPERATIONAL:
            return
        if len(msg.data) != P.DIO_RPDO.size:
            self.counters["bad_frames"] += 1
            self.emcy(P.EMCY_PDO_LENGTH, P.ERROR_REGISTER_COMMUNICATION)
            return
        (value,) = P.DIO_RPDO.unpack_from(msg.data)
        self.store.set(P.OD_DO_WRITE, 1, value, check=False)

    def on_master_lost(self, now: float) -> None:
        mode = self.store.values[(P.OD_DO_ERROR_MODE, 1)]
        error_value = self.store.values[(P.OD_DO_ERROR_VALUE, 1)]
        self.store.set(P.OD_DO_WRITE, 1, (self.output & ~mode) | (error_value & mode), check=False)

    def reset_application(self) -> None:
        super().reset_application()
        self._on_output(self.output)


class SensorNode(CanNode):
    """CiA 404 measuring device, one AI channel: process value 0x9130.1 (INT32) in TPDO1 on
    every SYNC, value = count * 10^-0x6132.  Fault objects: stuck value, extra noise."""

    def __init__(self, role: str, node_id: int, eds_path, encode: Callable[[float], int],
                 tx: Transmitter, serial: int = 1, fault_seed: int = 0):
        super().__init__(node_id, eds_path, tx, P.SENSOR_TPDO, serial, fault_seed)
        self.role = role
        self._encode = encode
        self.counts = 0
        self.stuck = False
        self.noise_counts = 0
        s = self.store
        s.on_read[(0x9130, 1)] = lambda: self.counts
        s.on_write[(P.OD_FAULTS, P.SENSOR_FAULT_SUB_STUCK)] = lambda v: setattr(self, "stuck", bool(v))
        s.on_write[(P.OD_FAULTS, P.SENSOR_FAULT_SUB_NOISE_COUNTS)] = lambda v: setattr(self, "noise_counts", int(v))

    def clear_hil_faults(self) -> None:
        super().clear_hil_faults()
        self.stuck, self.noise_counts = False, 0

    def sample(self, value_si: float) -> None:
        """Latch this SYNC's process value (the converter reading crossed into counts)."""
        if self.stuck:
            return  # a stuck converter keeps reporting its last value
        c = self._encode(value_si)
        if self.noise_counts:
            c += round(self._rng.gauss(0.0, self.noise_counts))
            c = max(P_INT32_MIN, min(P_INT32_MAX, c))
        self.counts = c
        P.SENSOR_TPDO.pack_into(self.tpdo_msg.data, 0, c)


P_INT32_MIN, P_INT32_MAX = -(1 << 31), (1 << 31) - 1
