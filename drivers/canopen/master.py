"""CANopen master driver: CiA 408 servo valve + CiA 404 LVDT and accelerometer over python-can.

Two paths, kept apart as CiA 301 keeps SDO apart from PDO:

* **start-up (off the loop)**: :mod:`drivers.canopen.startup` with the ``canopen`` library
  checks and configures every node over SDO (identity, PDO layouts, CiA 404 digits, the
  valve's state, local bit, device and control mode); every failure is a
  :class:`DriverOpenError` naming the node and the object.  Then NMT start.
* **cyclic (the loop)**: python-can directly, with pre-built ``can.Message`` objects and
  :class:`struct.Struct` packers.  ``read`` sends SYNC (with the 0x1019 counter) and collects
  the three TPDOs; ``write`` sends the valve RPDO (control word 0x6040 + setpoint 0x6300),
  which the valve applies at the next SYNC.

The valve's CiA 408 state, its fault reason and the control word (with the fault reset) are
:class:`drivers.canopen.valve_supervision.ValveSupervisor`'s.

Supervision: the master produces its heartbeat (0x700 + master id) as a periodic task; it
consumes the nodes' heartbeats and EMCYs.  A node whose heartbeat stops, a node that leaves
OPERATIONAL, an EMCY of class error (:func:`protocol.classify_emcy`; warnings are logged and
counted), a valve in any fault state (with the reason: its EMCY) or in local control, a
bus-off error frame or a failing transport is a :class:`DriverIOError` from the next
``read``.  A valve fault is reset by ``disable()``: the rising edge of control word bit R at
the DISABLED level, as CiA 408 resets it.

Hydraulics: ``set_hydraulics`` writes bit 0 of the CiA 401 digital-output node's output
0x6200.1 in its RPDO (applied on reception); that node unloads the supply by itself when the
master's heartbeat stops (error mode 0x6206/0x6207).  A malformed or unexpected frame
(wrong DLC, unknown COB-ID, value out of range) is counted in ``health()`` and logged on its
first occurrence; it never raises.

Real-time notes: ``read``/``write``/``health`` are the real-time path and allocate only the
returned Sample/dict; everything else runs off the loop.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from drivers import wire
from drivers.base import (Driver, DriverIOError, DriverOpenError, DriverTimeout, Sample, Valid,
                          ValveMode)
from drivers.canopen import protocol as P
from drivers.canopen import startup
from drivers.canopen.valve_supervision import ValveSupervisor
from drivers.can_transport import open_bus
from drivers.rig import Rig, default_rig

_log = logging.getLogger(__name__)

_MODE_TO_STATE = {ValveMode.DISABLED: P.ValveState.DISABLED, ValveMode.HOLD: P.ValveState.HOLD,
                  ValveMode.ACTIVE: P.ValveState.ACTIVE}
_BIT_VALVE, _BIT_LVDT, _BIT_ACCEL = 1, 2, 4
_ALL_BITS = 7
#: How often a waiting read re-checks heartbeats of nodes whose TPDO is missing [s].
_HB_POLL_S = 0.02


class _NodeInfo:
    """What the master knows about one node (cyclic bookkeeping; slots, no dict per cycle)."""

    __slots__ = ("node_id", "role", "eds", "profile", "bit", "hb_t", "nmt_state", "identity",
                 "missed", "emcy_count", "last_emcy")

    def __init__(self, node_id: int, role: str, eds, profile: int, bit: int):
        self.node_id = node_id
        self.role = role
        self.eds = eds
        self.profile = profile
        self.bit = bit
        self.hb_t = 0.0
        self.nmt_state = -1
        self.identity: dict = {}
        self.missed = 0
        self.emcy_count = 0
        self.last_emcy: tuple | None = None

    def label(self) -> str:
        return f"CAN node {self.node_id} ({self.role})"


class CanOpenDriver(Driver):
    """The rig (or the HIL simulator) over CANopen; see the module docstring.

    Keyword arguments are the ``[driver.can]`` config table:

    interface, channel, bitrate
        python-can interface (``socketcan``, ``remote``, ``virtual``, a vendor's), its channel
        and bit rate [bit/s].  ``remote`` must point at ws://127.0.0.1:PORT/.
    valve_node_id, lvdt_node_id, accel_node_id, master_node_id
        CANopen node ids (1..127).
    heartbeat_period_ms, heartbeat_timeout_ms
        producer time written to every node's 0x1017 and used by the master itself; the
        consumer time after which a silent node (or, in the valve's 0x1016, a silent master)
        is a fault.
    lockstep, lockstep_timeout_s
        HIL lockstep: each read advances the simulated plant one period (``paces_loop`` and
        ``lockstep`` become True).  A lockstep sample is late only when the simulator is gone,
        so a read waits at least ``lockstep_timeout_s`` however short the loop's timeout is.
    sdo_timeout_s
        per SDO request at start-up (one retry).
    hold_setpoint_v
        written to the valve's 0x6314 hold setpoint.
    hydraulics_node_id
        node id of the CiA 401 digital output that switches the hydraulic supply (bit 0 of
        0x6200.1); 0 = none, and then ``set_hydraulics(False)`` is refused.
    rpdo_timeout_ms
        the valve's RPDO deadline monitoring (0x1400.5 event timer) in real time: an ACTIVE
        valve that gets no setpoint for this long (a hung loop) holds.  Off (0) in lockstep,
        where time stands still between SYNCs.
    rig
        the rig description (:mod:`drivers.rig`; default drivers/rig.toml): the command limit,
        the valve's volts per percent, and the sensor ranges beyond which a decoded process
        value is a corrupt frame (counted, channel invalid).
    bus_options
        extra keyword arguments for the python-can bus.
    """

    def __init__(self, rate_hz: float = 1000.0, interface: str = "socketcan", channel: str = "can0",
                 bitrate: int = 1_000_000, valve_node_id: int = P.DEFAULT_VALVE_NODE_ID,
                 lvdt_node_id: int = P.DEFAULT_LVDT_NODE_ID, accel_node_id: int = P.DEFAULT_ACCEL_NODE_ID,
                 master_node_id: int = P.DEFAULT_MASTER_NODE_ID, heartbeat_period_ms: int = 50,
                 heartbeat_timeout_ms: int = 250, lockstep: bool = False,
                 lockstep_timeout_s: float = 2.0, sdo_timeout_s: float = 0.3,
                 hold_setpoint_v: float = 0.0, rig: Rig | None = None, rpdo_timeout_ms: int = 20,
                 hydraulics_node_id: int = P.DEFAULT_DIO_NODE_ID, bus_options: dict | None = None):
        self.rig = rig = rig or default_rig()
        super().__init__(rate_hz, rig.valve.command_limit_v)
        ids = (valve_node_id, lvdt_node_id, accel_node_id, master_node_id) + \
            ((hydraulics_node_id,) if hydraulics_node_id else ())
        if len(set(ids)) != len(ids) or not all(1 <= i <= 127 for i in ids):
            raise DriverOpenError(f"CAN node ids must be distinct and in 1..127, got {ids}")
        if not 0 < heartbeat_period_ms < heartbeat_timeout_ms <= 0xFFFF:
            raise DriverOpenError("need 0 < heartbeat_period_ms < heartbeat_timeout_ms <= 65535, got "
                                  f"{heartbeat_period_ms}, {heartbeat_timeout_ms}")
        self.interface = interface
        self.channel = channel
        self.bitrate = int(bitrate)
        self.master_node_id = master_node_id
        self.heartbeat_period_ms = int(heartbeat_period_ms)
        self.heartbeat_timeout_ms = int(heartbeat_timeout_ms)
        self.lockstep = bool(lockstep)
        self.paces_loop = bool(lockstep)
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.sdo_timeout_s = float(sdo_timeout_s)
        self.hold_setpoint_v = float(hold_setpoint_v)
        if not 0 <= rpdo_timeout_ms <= 0xFFFF:
            raise DriverOpenError(f"rpdo_timeout_ms must be in 0..65535, got {rpdo_timeout_ms}")
        self.rpdo_timeout_ms = int(rpdo_timeout_ms)
        self.bus_options = dict(bus_options or {})
        self.period_s = 1.0 / self.rate_hz
        self.valve = _NodeInfo(valve_node_id, "valve", P.EDS_VALVE, P.PROFILE_CIA408, _BIT_VALVE)
        self.lvdt = _NodeInfo(lvdt_node_id, "lvdt", P.EDS_LVDT, P.PROFILE_CIA404, _BIT_LVDT)
        self.accel = _NodeInfo(accel_node_id, "accel", P.EDS_ACCEL, P.PROFILE_CIA404, _BIT_ACCEL)
        self.nodes = (self.valve, self.lvdt, self.accel)
        self.dio = _NodeInfo(hydraulics_node_id, "dio", P.EDS_DIO, P.PROFILE_CIA401, 0) \
            if hydraulics_node_id else None
        #: Every node start-up configures and supervises (the cyclic ones, then the DO node).
        self.all_nodes = self.nodes + ((self.dio,) if self.dio else ())
        sn = rig.sensors
        self._disp_limit_counts = math.ceil(sn.lvdt_range_m / wire.DISP_M_PER_COUNT)
        self._acc_limit_counts = math.ceil(sn.accel_range_m_s2 / wire.ACC_M_S2_PER_COUNT)
        self._dp_limit_counts = math.ceil(sn.dp_range_pa / wire.DP_PA_PER_COUNT)
        self._bus = None
        self._rx_lock = threading.Lock()
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self._hb_task = None
        self._reset_cyclic_state()

    # -- state ---------------------------------------------------------------------------
    def _reset_cyclic_state(self) -> None:
        self._seq = 0
        self._sync_counter = 0
        self.valve_sv = ValveSupervisor(self.valve.label())
        self._setpoint_counts = 0
        self._cycle_mask = 0
        self._draining = False
        self._pv = [0.0, 0.0]  # last displacement [m], acceleration [m/s^2]
        self._dp_pa = 0.0
        self._spool_counts = 0
        self._fault: str | None = None
        self._t_open = time.monotonic()
        self._last_read_t = 0.0
        self.counters = {"sync_sent": 0, "rpdo_sent": 0, "tpdo_rx": 0, "late_tpdo": 0,
                         "duplicate_tpdo": 0, "missed_tpdo": 0, "bad_dlc": 0, "unknown_cob_id": 0,
                         "out_of_range": 0, "bad_status_word": 0, "foreign_sync": 0, "emcy": 0,
                         "heartbeats": 0, "error_frames": 0, "timeouts": 0, "other_frames": 0,
                         "emcy_warnings": 0, "rtr_frames": 0, "extended_frames": 0,
                         "fd_frames": 0}
        self._logged: set = set()

    # -- open / close (off the loop) -------------------------------------------------------
    def _open(self) -> None:
        self._reset_cyclic_state()
        bus = open_bus(self.interface, self.channel, self.bitrate, **self.bus_options)
        try:
            self._bus = bus
            self._build_frames()
            self._configure_nodes(bus)
            self._start_nodes()
        except BaseException:
            self._stop_heartbeat()
            self._bus = None
            bus.shutdown()
            raise

    def _build_frames(self) -> None:
        import can

        def frame(cob: int, dlc: int) -> "can.Message":
            return can.Message(arbitration_id=cob, data=bytearray(dlc), is_extended_id=False)

        self._sync_msg = frame(P.COB_SYNC, 1)
        self._rpdo_msg = frame(P.COB_RPDO1_BASE + self.valve.node_id, P.VALVE_RPDO.size)
        self._hb_msg = frame(P.COB_HEARTBEAT_BASE + self.master_node_id, 1)
        self._hb_msg.data[0] = P.NmtState.OPERATIONAL
        self._nmt_msg = frame(P.COB_NMT, 2)
        self._dio_msg = frame(P.COB_RPDO1_BASE + self.dio.node_id, P.DIO_RPDO.size) if self.dio else None
        h = {}
        h[P.COB_TPDO1_BASE + self.valve.node_id] = self._on_valve_tpdo
        h[P.COB_TPDO1_BASE + self.lvdt.node_id] = self._sensor_handler(
            _BIT_LVDT, self._disp_limit_counts, wire.decode_disp, 0, "displacement")
        h[P.COB_TPDO1_BASE + self.accel.node_id] = self._sensor_handler(
            _BIT_ACCEL, self._acc_limit_counts, wire.decode_acc, 1, "acceleration")
        for n in self.all_nodes:
            h[P.COB_HEARTBEAT_BASE + n.node_id] = self._heartbeat_handler(n)
            h[P.COB_EMCY_BASE + n.node_id] = self._emcy_handler(n)
            h[P.COB_SDO_TX_BASE + n.node_id] = self._ignore
        h[P.COB_SYNC] = self._on_foreign_sync
        h[P.COB_NMT] = self._ignore
        self._handlers = h

    def _configure_nodes(self, bus) -> None:
        """SDO start-up path with the ``canopen`` library (CiA 301 SDO; CiA 302-style boot)."""
        import canopen

        net = canopen.Network(bus)
        net.NOTIFIER_CYCLE = 0.05  # so stopping the notifier returns promptly
        net.connect()
        try:
            self._nmt(P.NmtCommand.ENTER_PRE_OPERATIONAL, 0)
            for n in self.all_nodes:
                rn = canopen.RemoteNode(n.node_id, str(n.eds))
                rn.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
                rn.sdo.MAX_RETRIES = 2
                net.add_node(rn)
                startup.configure_node(self, n, rn)
        finally:
            if net.notifier is not None:
                net.notifier.stop(2.0)
            for node_id in list(net.nodes):
                del net[node_id]

    def set_valve_state(self, state: P.ValveState) -> None:
        """The valve's state as start-up left it (read back over SDO)."""
        self.valve_sv.state = state

    def _start_nodes(self) -> None:
        with self._rx_lock:
            self._drain()
        self._start_heartbeat()
        t0 = time.monotonic()
        for n in self.all_nodes:
            n.nmt_state = -1
            self._nmt(P.NmtCommand.START, n.node_id)
        deadline = t0 + max(1.0, 4 * self.heartbeat_period_ms * 1e-3)
        with self._rx_lock:
            while any(n.nmt_state != P.NmtState.OPERATIONAL for n in self.all_nodes):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [n.label() for n in self.all_nodes if n.nmt_state != P.NmtState.OPERATIONAL]
                    raise DriverOpenError(f"{', '.join(missing)}: no OPERATIONAL heartbeat after NMT start")
                msg = self._recv(left)
                if msg is not None:
                    self._dispatch(msg)
        self._fault = None
        self._send_rpdo()
        if self.dio:  # the supply as the driver starts: on (Driver.hydraulics), until switched off
            self._send_dio(True)

    def _close(self) -> None:
        bus = self._bus
        try:
            if bus is not None:
                with self._rx_lock:
                    self.valve_sv.cw = P.CW_DISABLED
                    try:
                        self._send_rpdo()
                        self._nmt(P.NmtCommand.ENTER_PRE_OPERATIONAL, 0)
                    except DriverIOError:
                        pass
        finally:
            self._stop_heartbeat()
            self._bus = None
            if bus is not None:
                bus.shutdown()

    # -- heartbeat producer ----------------------------------------------------------------
    # The heartbeat is a periodic transmit task of the bus (SocketCAN: the kernel's broadcast
    # manager; remote: the server), so a GIL stall in this process (a numba compile, a long
    # command) cannot starve it; it stops when the process or its bus connection dies.  A hung
    # *loop* is caught elsewhere: no SYNC, no motion in lockstep, and the valve's RPDO deadline
    # monitoring in real time.  A small thread processes incoming heartbeats/EMCYs while the
    # loop is idle, so node loss is noticed between runs too.
    def _start_heartbeat(self) -> None:
        period = self.heartbeat_period_ms * 1e-3
        try:
            self._hb_task = self._bus.send_periodic(self._hb_msg, period)
        except Exception as exc:
            raise DriverOpenError(f"cannot start the master heartbeat on {self.channel}: {exc}") from exc
        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=self._idle_rx_loop, name="canopen-idle-rx", daemon=True)
        self._hb_thread.start()

    def _stop_heartbeat(self) -> None:
        task, self._hb_task = getattr(self, "_hb_task", None), None
        if task is not None:
            try:
                task.stop()
            except Exception:
                pass
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(2.0)
            self._hb_thread = None

    def _idle_rx_loop(self) -> None:
        period = self.heartbeat_period_ms * 1e-3
        while not self._hb_stop.wait(period):
            # Never contend with a running loop (non-blocking acquire, only when reads stopped).
            if time.monotonic() - self._last_read_t > 2 * period and self._rx_lock.acquire(blocking=False):
                try:
                    self._drain()
                except DriverIOError as exc:
                    self._fault = self._fault or str(exc)
                finally:
                    self._rx_lock.release()

    # -- cyclic path ------------------------------------------------------------------------
    def _recv(self, timeout_s: float):
        try:
            return self._bus.recv(timeout_s)
        except Exception as exc:
            raise DriverIOError(f"CAN transport failed on {self.interface}:{self.channel}: "
                                f"{exc or type(exc).__name__}") from exc

    def _send(self, msg) -> None:
        try:
            self._bus.send(msg)
        except Exception as exc:
            raise DriverIOError(f"CAN transport failed sending 0x{msg.arbitration_id:03X}: "
                                f"{exc or type(exc).__name__}") from exc

    def _nmt(self, cmd: P.NmtCommand, node_id: int) -> None:
        P.NMT_FRAME.pack_into(self._nmt_msg.data, 0, cmd, node_id)
        self._send(self._nmt_msg)

    def _send_rpdo(self) -> None:
        P.VALVE_RPDO.pack_into(self._rpdo_msg.data, 0, self.valve_sv.control_word, self._setpoint_counts)
        self._send(self._rpdo_msg)
        self.counters["rpdo_sent"] += 1

    def _drain(self) -> None:
        """Process everything queued before this cycle's SYNC (TPDOs here are late)."""
        self._draining = True  # any TPDO now belongs to an earlier cycle
        try:
            while True:
                msg = self._recv(0.0)
                if msg is None:
                    return
                self._dispatch(msg)
        finally:
            self._draining = False

    def _dispatch(self, msg) -> None:
        if msg.is_error_frame:
            self.counters["error_frames"] += 1
            if msg.arbitration_id & P.CAN_ERR_BUSOFF:
                self._fault = self._fault or f"CAN controller bus-off reported on {self.channel}"
            return
        # Only classical 11-bit data frames whose DLC matches their data are CANopen objects here.
        if msg.is_remote_frame:
            self._diag("rtr_frames", msg)
            return
        if msg.is_extended_id:
            self._diag("extended_frames", msg)
            return
        if msg.is_fd:
            self._diag("fd_frames", msg)
            return
        if msg.dlc != len(msg.data):
            self._diag("bad_dlc", msg)
            return
        handler = self._handlers.get(msg.arbitration_id)
        if handler is None:
            self._diag("unknown_cob_id", msg)
            return
        handler(msg)

    def _diag_text(self, key, text: str) -> None:
        if key not in self._logged:  # one log line per kind and COB-ID, the counter for the rest
            self._logged.add(key)
            _log.warning("%s", text)

    def _diag(self, counter: str, msg, detail: str = "") -> None:
        self.counters[counter] += 1
        key = (counter, msg.arbitration_id)
        if key not in self._logged:  # one log line per kind and COB-ID, the counter for the rest
            self._logged.add(key)
            _log.warning("CAN %s: COB-ID 0x%03X DLC %d data %s %s", counter, msg.arbitration_id,
                         msg.dlc, bytes(msg.data).hex(), detail)

    def _take(self, bit: int, msg) -> bool:
        """Whether a TPDO is this cycle's first from its node (else counted, dropped)."""
        if self._draining:
            self._diag("late_tpdo", msg)
            return False
        if self._cycle_mask & bit:
            self._diag("duplicate_tpdo", msg)
            return False
        return True

    def _on_valve_tpdo(self, msg) -> None:
        if msg.dlc != P.VALVE_TPDO.size:
            self._diag("bad_dlc", msg)
            return
        if not self._take(_BIT_VALVE, msg):
            return
        sw, spool, dp = P.VALVE_TPDO.unpack_from(msg.data)
        if not self.valve_sv.on_status_word(sw):
            self._diag("bad_status_word", msg)
            return
        if -self._dp_limit_counts <= dp <= self._dp_limit_counts:
            self._dp_pa = wire.decode_dp(dp)
            self._cycle_mask |= _BIT_VALVE
        else:
            self._diag("out_of_range", msg, "delta-P")
        self._spool_counts = spool
        self.counters["tpdo_rx"] += 1

    def _sensor_handler(self, bit: int, limit_counts: int, decode, slot: int, what: str):
        """TPDO handler of a CiA 404 sensor: INT32 process value 0x9130.1 into ``self._pv[slot]``."""
        pv = self._pv

        def on_tpdo(msg) -> None:
            if msg.dlc != P.SENSOR_TPDO.size:
                self._diag("bad_dlc", msg)
                return
            if not self._take(bit, msg):
                return
            (c,) = P.SENSOR_TPDO.unpack_from(msg.data)
            if -limit_counts <= c <= limit_counts:
                pv[slot] = decode(c)
                self._cycle_mask |= bit
                self.counters["tpdo_rx"] += 1
            else:
                self._diag("out_of_range", msg, what)
        return on_tpdo

    def _heartbeat_handler(self, n: _NodeInfo):
        def on_heartbeat(msg) -> None:
            if msg.dlc != 1:
                self._diag("bad_dlc", msg)
                return
            self.counters["heartbeats"] += 1
            state = msg.data[0] & 0x7F
            was = n.nmt_state
            n.nmt_state = state
            n.hb_t = time.monotonic()
            if was == P.NmtState.OPERATIONAL and state != P.NmtState.OPERATIONAL:
                self._fault = self._fault or f"{n.label()} left OPERATIONAL (heartbeat state 0x{state:02X})"
        return on_heartbeat

    def _emcy_handler(self, n: _NodeInfo):
        def on_emcy(msg) -> None:
            if msg.dlc != P.EMCY_STRUCT.size:
                self._diag("bad_dlc", msg)
                return
            code, reg, vendor = P.EMCY_STRUCT.unpack_from(msg.data)
            self.counters["emcy"] += 1
            n.emcy_count += 1
            n.last_emcy = (code, reg)
            kind = P.classify_emcy(code, reg)
            what = f"{n.label()} {P.describe_emcy(code, reg)}"
            if kind is P.EmcyClass.WARNING:
                self.counters["emcy_warnings"] += 1
                self._diag_text(("emcy_warning", msg.arbitration_id, code), f"CAN warning: {what}")
            elif kind is P.EmcyClass.RESET:
                _log.info("%s", what)
            elif n is self.valve:
                # The valve's own fault: shown with this reason, reset by disable() (bit R).
                self.valve_sv.on_error(what)
                _log.warning("CAN fault: %s vendor %s", what, vendor.hex())
            else:
                self._fault = self._fault or what
                _log.warning("CAN fault: %s vendor %s", what, vendor.hex())
        return on_emcy

    def _on_foreign_sync(self, msg) -> None:
        # Exactly one SYNC producer per network (CiA 301): another one is a configuration error.
        self._diag("foreign_sync", msg)

    def _ignore(self, msg) -> None:
        self.counters["other_frames"] += 1

    def _silent_nodes(self, missing: int, now: float) -> str | None:
        limit = self.heartbeat_timeout_ms * 1e-3
        for n in self.nodes:
            if missing & n.bit and now - n.hb_t > limit:
                return f"{n.label()} is silent: no heartbeat for {1e3 * (now - n.hb_t):.0f} ms"
        return None

    def _read(self, timeout_s: float | None) -> Sample:
        if timeout_s is None or self.lockstep:
            timeout_s = max(timeout_s or 0.0, self.lockstep_timeout_s) if self.lockstep else 2 * self.period_s
        with self._rx_lock:
            self._drain()
            if self._fault:
                raise DriverIOError(self._fault)
            self._sync_counter = self._sync_counter % P.SYNC_COUNTER_OVERFLOW + 1
            self._sync_msg.data[0] = self._sync_counter
            self._cycle_mask = 0
            t_sync = time.monotonic()
            self._send(self._sync_msg)
            self.counters["sync_sent"] += 1
            deadline = t_sync + timeout_s
            while self._cycle_mask != _ALL_BITS:
                left = deadline - time.monotonic()
                # Past the deadline, still take what has already arrived: this thread may have
                # been the late one (preempted), not the nodes.
                msg = self._recv(min(left, _HB_POLL_S) if left > 0 else 0.0)
                if msg is None and left <= 0:
                    break
                if msg is None:
                    # Waiting for a node whose heartbeat has stopped is waiting for nothing.
                    if self._silent_nodes(_ALL_BITS & ~self._cycle_mask, time.monotonic()):
                        break
                    continue
                self._dispatch(msg)
                if self._fault:
                    break
            self._last_read_t = time.monotonic()
            mask = self._cycle_mask
            if self._fault:  # the root cause (bus-off, EMCY, NMT) before its symptoms
                raise DriverIOError(self._fault)
            if mask != _ALL_BITS:
                for n in self.nodes:
                    if not mask & n.bit:
                        n.missed += 1
                        self.counters["missed_tpdo"] += 1
                silent = self._silent_nodes(_ALL_BITS & ~mask, self._last_read_t)
                if silent:
                    self._fault = silent
                    raise DriverIOError(silent)
                if mask == 0:
                    self.counters["timeouts"] += 1
                    self.valve_sv.check()  # a known valve fault is the cause to report, not the timeout
                    raise DriverTimeout(f"no TPDO within {timeout_s * 1e3:.1f} ms of SYNC {self._sync_counter}")
            self.valve_sv.check()
            dio = self.dio
            # Supervised once it reported OPERATIONAL: without it the supply cannot be cut.
            if dio is not None and dio.nmt_state == P.NmtState.OPERATIONAL and \
                    self._last_read_t - dio.hb_t > self.heartbeat_timeout_ms * 1e-3:
                self._fault = (f"{dio.label()} is silent: no heartbeat for "
                               f"{1e3 * (self._last_read_t - dio.hb_t):.0f} ms (hydraulics cannot be switched off)")
                raise DriverIOError(self._fault)
        valid = (Valid.DISP if mask & _BIT_LVDT else 0) | (Valid.ACC if mask & _BIT_ACCEL else 0) | \
                (Valid.DP if mask & _BIT_VALVE else 0)
        t_s = self._seq * self.period_s if self.lockstep else t_sync - self._t_open
        s = Sample(t_s, self._pv[0], self._pv[1], self._dp_pa, valid, self._seq)
        self._seq += 1
        return s

    def _write(self, valve_cmd_v: float) -> None:
        self._setpoint_counts = wire.encode_valve(valve_cmd_v, self.rig.valve.full_scale_v)
        self._send_rpdo()

    def _set_mode(self, mode: ValveMode) -> None:
        target = _MODE_TO_STATE[mode]
        with self._rx_lock:
            if self._fault and target is not P.ValveState.DISABLED:
                raise DriverIOError(f"{self._fault}; close and reopen the driver")
            self.valve_sv.request(target)
            if self._bus is not None:
                self._send_rpdo()

    def _send_dio(self, on: bool) -> None:
        P.DIO_RPDO.pack_into(self._dio_msg.data, 0, P.DO_HYDRAULICS_ON if on else 0)
        self._send(self._dio_msg)

    def _set_hydraulics(self, on: bool) -> None:
        """Bit 0 of the hydraulics node's output 0x6200.1 by its RPDO (one frame, no wait)."""
        dio = self.dio
        if dio is None:
            super()._set_hydraulics(on)
            return
        self._send_dio(on)
        age_s = time.monotonic() - dio.hb_t
        if dio.nmt_state != P.NmtState.OPERATIONAL or age_s > self.heartbeat_timeout_ms * 1e-3:
            raise DriverIOError(f"hydraulics {'on' if on else 'off'} sent, but {dio.label()} is not "
                                f"OPERATIONAL (state 0x{dio.nmt_state & 0xFF:02X}, heartbeat {1e3 * age_s:.0f} ms ago)")

    def _health(self) -> dict:
        now = time.monotonic()
        return {
            "backend": "can",
            "interface": self.interface,
            "channel": str(self.channel),
            "lockstep": self.lockstep,
            "sync_counter": self._sync_counter,
            **self.valve_sv.health(),
            "fault": self._fault,
            **self.counters,
            "fault_resets": self.valve_sv.resets,
            "nodes": {n.role: {"node_id": n.node_id, "nmt_state": n.nmt_state,
                               "heartbeat_age_ms": round(1e3 * (now - n.hb_t), 1) if n.hb_t else None,
                               "missed_tpdo": n.missed, "emcy": n.emcy_count,
                               "last_emcy": n.last_emcy, **n.identity} for n in self.all_nodes},
        }
