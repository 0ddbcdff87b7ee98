"""``shaketable plant-sim``: the hardware-in-the-loop plant simulator on a CAN transport.

A process of its own that is the rig's CAN nodes (:mod:`plant_sim.nodes`: CiA 408 valve
node 1, CiA 404 LVDT node 2 and accelerometer node 3, CiA 401 hydraulics output node 4 by
default) around :class:`plant_sim.model.TablePlant`.

Per SYNC, in **lockstep** mode (one period per SYNC; deterministic, as fast as the transport
allows), exactly the order of :class:`drivers.sim.InProcessDriver` (both run
:class:`plant_sim.sync.SyncStep`):

1. advance the plant one period with the spool command the valve's state drives (the setpoint
   made active at the previous SYNC, unless a fault reaction or NMT change acted since; not
   on the first SYNC);
2. run the valve state machine on the latest RPDO and make its setpoint the active one;
3. sample the sensors (one ``TablePlant.sample()``);
4. send the TPDOs: valve, LVDT, accelerometer.

So a lockstep run in-process and one over CAN give bit-identical samples for one seed.  In
**real-time** mode the plant advances on the simulator's own clock (absolute deadlines at
the configured rate), every step with the command the valve's present state drives, so a
fault reaction (master lost, RPDO deadline) reaches the spool at once, SYNC or no SYNC; a
SYNC does steps 2-4.  The session (plant reset, fault schedule restart) begins when the valve
enters OPERATIONAL (NMT start).

Only classical 11-bit data frames with a consistent DLC are CANopen objects
(:meth:`HilSimulator.handle_frame`); remote, 29-bit, CAN FD, error and foreign frames are
counted and ignored.

Losing the master's heartbeat (valve object 0x1016) is the valve's fault reaction to the hold
setpoint, and the hydraulics output's to its error value (supply off).  In lockstep mode,
where time only moves with SYNC, the simulator then runs the plant on its own clock for
``free_run_s`` so the table comes to rest as a real one would.

Config (TOML)::

    [transport]  interface = "remote", channel = "ws://127.0.0.1:PORT/", bitrate = 1000000
    [plant]      rate_hz = 1000, seed = 0, specimen_mass_kg = 0.0, params = "" (path)
    [hil]        mode = "lockstep" | "realtime", valve_node_id = 1, lvdt_node_id = 2,
                 accel_node_id = 3, dio_node_id = 4 (0 = none), fault_seed = 0, free_run_s = 10.0
    [[faults]]   see plant_sim.faults

Command-line options override the file.  On start the process prints one JSON line
``{"event": "ready", ...}``; on SIGTERM/SIGINT it stops, and ``--stats-out`` receives its
counters and timing figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

from drivers import wire
from drivers.base import DriverOpenError
from drivers.canopen import protocol as P
from plant_sim import faults as F
from plant_sim.model import D_T, V_T, X_Q, TablePlant
from plant_sim.nodes import DigitalOutputNode, SensorNode, Transmitter, ValveNode
from plant_sim.params import load_plant_params
from plant_sim.sync import SyncStep

_log = logging.getLogger(__name__)

MODES = ("lockstep", "realtime")
_SECTIONS = {
    "transport": {"interface": "remote", "channel": "", "bitrate": 1_000_000},
    "plant": {"rate_hz": 1000.0, "seed": 0, "specimen_mass_kg": 0.0, "params": ""},
    "hil": {"mode": "lockstep", "valve_node_id": P.DEFAULT_VALVE_NODE_ID,
            "lvdt_node_id": P.DEFAULT_LVDT_NODE_ID, "accel_node_id": P.DEFAULT_ACCEL_NODE_ID,
            "dio_node_id": P.DEFAULT_DIO_NODE_ID, "fault_seed": 0, "free_run_s": 10.0},
}


class HilConfigError(ValueError):
    """The plant-sim config is invalid; the message names the key."""


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """Defaults <- TOML file <- overrides (``{"section.key": value}``); unknown keys rejected."""
    data: dict = {}
    if path:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as exc:
            raise HilConfigError(f"{path}: cannot read ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise HilConfigError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - set(_SECTIONS) - {"faults"}
    if unknown:
        raise HilConfigError(f"unknown section(s) {sorted(unknown)}")
    cfg = {}
    for sec, defaults in _SECTIONS.items():
        given = data.get(sec, {})
        extra = set(given) - set(defaults)
        if extra:
            raise HilConfigError(f"[{sec}] unknown key(s) {sorted(extra)}")
        cfg[sec] = {**defaults, **given}
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        sec, k = key.split(".")
        cfg[sec][k] = value
    if cfg["hil"]["mode"] not in MODES:
        raise HilConfigError(f"hil.mode must be one of {MODES}, got {cfg['hil']['mode']!r}")
    if not cfg["transport"]["channel"]:
        raise HilConfigError("transport.channel is required (e.g. ws://127.0.0.1:PORT/ or vcan0)")
    try:
        cfg["faults"] = F.parse_faults(data.get("faults", []))
    except F.FaultConfigError as exc:
        raise HilConfigError(str(exc)) from None
    return cfg


class _Stats:
    """Wake latency of the real-time clock, kept in a pre-allocated ring buffer."""

    def __init__(self, n: int = 1 << 16):
        self.buf = np.zeros(n)
        self.n = 0

    def add(self, v: float) -> None:
        self.buf[self.n % self.buf.shape[0]] = v
        self.n += 1

    def summary(self) -> dict:
        k = min(self.n, self.buf.shape[0])
        if k == 0:
            return {"count": 0}
        v = self.buf[:k] * 1e6
        return {"count": int(self.n), "p50_us": float(np.percentile(v, 50)),
                "p99_us": float(np.percentile(v, 99)), "max_us": float(v.max())}


class HilSimulator(Transmitter):
    """The simulator's event loop: one thread, one bus; see the module docstring."""

    def __init__(self, bus, plant: TablePlant, mode: str = "lockstep",
                 valve_node_id: int = P.DEFAULT_VALVE_NODE_ID, lvdt_node_id: int = P.DEFAULT_LVDT_NODE_ID,
                 accel_node_id: int = P.DEFAULT_ACCEL_NODE_ID, faults: list | None = None,
                 fault_seed: int = 0, free_run_s: float = 10.0, dio_node_id: int = P.DEFAULT_DIO_NODE_ID):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.bus = bus
        self.plant = plant
        self.mode = mode
        self.period_s = plant.dt_s
        self.free_run_s = free_run_s
        self.valve = ValveNode(valve_node_id, self, serial=0x5E000000 | valve_node_id, fault_seed=fault_seed)
        self.lvdt = SensorNode("lvdt", lvdt_node_id, P.EDS_LVDT, wire.encode_disp, self,
                               serial=0x5E000000 | lvdt_node_id, fault_seed=fault_seed)
        self.accel = SensorNode("accel", accel_node_id, P.EDS_ACCEL, wire.encode_acc, self,
                                serial=0x5E000000 | accel_node_id, fault_seed=fault_seed)
        # The plant starts at its rated supply.  A hydraulics node powers up with its output off
        # (CiA 401); a session (NMT start) runs from the supply its output says, so with one on
        # the bus the supply is unloaded until a master switches it on.
        self.supply_on = True
        self.dio = DigitalOutputNode(dio_node_id, self, self._set_supply, serial=0x5E000000 | dio_node_id,
                                     fault_seed=fault_seed) if dio_node_id else None
        self.nodes = (self.valve, self.lvdt, self.accel) + ((self.dio,) if self.dio else ())
        self.schedule = F.FaultSchedule(faults or [])
        self._later: list[tuple[float, object]] = []
        self.bus_off = False
        self._stop = threading.Event()
        self._session = False
        self._sync = SyncStep(plant)
        self._sync_count = 0
        self._sync_counter_last = 0
        self._t_session = 0.0
        self._next_tick = math.inf
        self._free_run_until = 0.0
        self.wake = _Stats()
        self.counters = {"sync": 0, "sync_gap": 0, "sync_bad_dlc": 0, "ticks": 0, "ticks_skipped": 0,
                         "unknown_cob_id": 0, "frames_rx": 0, "sessions": 0, "master_lost": 0,
                         "rtr_frames": 0, "extended_frames": 0, "fd_frames": 0, "error_frames": 0,
                         "bad_dlc": 0}
        self._handlers: dict[int, object] = {P.COB_NMT: self._on_nmt, P.COB_SYNC: self._on_sync,
                                             P.COB_RPDO1_BASE + valve_node_id: self.valve.on_rpdo}
        if self.dio:
            self._handlers[P.COB_RPDO1_BASE + dio_node_id] = self.dio.on_rpdo
        for n in self.nodes:
            self._handlers[P.COB_SDO_RX_BASE + n.node_id] = (lambda node: lambda m: node.on_sdo(m.data))(n)
        v = self.valve.store
        v.on_read[(P.OD_TRUTH, P.TRUTH_SUB_DISP)] = lambda: wire.encode_disp(float(self.plant.x[D_T]))
        v.on_read[(P.OD_TRUTH, P.TRUTH_SUB_VEL)] = lambda: round(float(self.plant.x[V_T]) * 1e6)
        v.on_read[(P.OD_TRUTH, P.TRUTH_SUB_SYNC_COUNT)] = lambda: self._sync_count
        v.on_read[(P.OD_TRUTH, P.TRUTH_SUB_FREE_RUNNING)] = lambda: int(time.monotonic() < self._free_run_until)
        v.on_write[(P.OD_FAULTS, P.VALVE_FAULT_SUB_STIFFNESS_PERMILLE)] = \
            lambda pm: self.plant.set_specimen_stiffness_scale(pm / 1000.0)
        v.on_write[(P.OD_FAULTS, P.VALVE_FAULT_SUB_BUS_OFF)] = self._set_bus_off

    # -- Transmitter ---------------------------------------------------------------------
    def send(self, msg) -> None:
        if self.bus_off:
            return
        self.bus.send(msg)

    def send_later(self, msg, delay_s: float) -> None:
        self._later.append((time.monotonic() + delay_s, msg))

    def _set_bus_off(self, on: int) -> None:
        import can

        if on and not self.bus_off:
            # Tell the bus what happened (an error frame, as SocketCAN reports bus-off), then
            # fall silent: a bus-off controller takes no part in bus traffic.
            self.bus.send(can.Message(arbitration_id=P.CAN_ERR_BUSOFF, is_error_frame=True,
                                      data=bytearray(8), is_extended_id=False))
            self.bus_off = True
        elif not on:
            self.bus_off = False

    # -- run -----------------------------------------------------------------------------
    def boot(self) -> None:
        now = time.monotonic()
        for n in self.nodes:
            n.boot(now)

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Serve the bus until :meth:`stop` (or a transport failure)."""
        self.boot()
        recv = self.bus.recv
        while not self._stop.is_set():
            now = time.monotonic()
            wait = self._next_deadline(now) - now
            msg = recv(0.05 if wait > 0.05 else (wait if wait > 0 else 0.0))
            if msg is not None:
                self.handle_frame(msg)
            self._housekeeping(time.monotonic())

    def handle_frame(self, msg) -> None:
        """One received frame.  Only classical 11-bit data frames with a consistent DLC are
        CANopen objects here; everything else (remote, 29-bit, CAN FD, error frames, a DLC that
        disagrees with the data) is counted and ignored, as is a COB-ID no node consumes."""
        c = self.counters
        c["frames_rx"] += 1
        if msg.is_error_frame:
            c["error_frames"] += 1
            return
        if msg.is_remote_frame:
            c["rtr_frames"] += 1  # CiA 301 uses no RTR here: never data, never a heartbeat
            return
        if msg.is_extended_id:
            c["extended_frames"] += 1
            return
        if msg.is_fd:
            c["fd_frames"] += 1
            return
        if msg.dlc != len(msg.data):
            c["bad_dlc"] += 1
            return
        if self.bus_off:
            return  # a bus-off controller takes no part in bus traffic
        cob = msg.arbitration_id
        h = self._handlers.get(cob)
        if h is not None:
            h(msg)
        elif cob & ~0x7F == P.COB_HEARTBEAT_BASE and cob != P.COB_HEARTBEAT_BASE and len(msg.data) == 1:
            now = time.monotonic()
            for n in self.nodes:
                n.on_heartbeat(cob & 0x7F, now)
        else:
            c["unknown_cob_id"] += 1

    def _next_deadline(self, now: float) -> float:
        t = min(n.next_hb_t for n in self.nodes)
        if self._next_tick < t:
            t = self._next_tick
        if self._later:
            t = min(t, min(d for d, _ in self._later))
        return min(t, now + 0.02)  # also bounds the heartbeat-consumer check interval

    def _housekeeping(self, now: float) -> None:
        if self._later:
            due = [x for x in self._later if x[0] <= now]
            if due:
                self._later = [x for x in self._later if x[0] > now]
                for _, m in due:
                    self.send(m)
        for n in self.nodes:
            if now >= n.next_hb_t:
                n.send_heartbeat(now)
        self.valve.check_rpdo(now)
        if self.dio:
            self.dio.check_master(now)
        if self.valve.check_master(now):
            self.counters["master_lost"] += 1
            if self.mode == "lockstep" and self._session:
                self._free_run_until = now + self.free_run_s
                self._next_tick = now
        if now >= self._next_tick:
            self._tick(now)

    def _tick(self, now: float) -> None:
        """The simulator's own clock (real-time mode, or lockstep free-run after master loss)."""
        if self.mode == "lockstep" and now >= self._free_run_until:
            self._next_tick = math.inf
            return
        late = now - self._next_tick
        self.wake.add(late)
        n = 1 + int(late / self.period_s)
        if n > 10:  # more than 10 periods behind: skip the rest instead of bursting (counted)
            self.counters["ticks_skipped"] += n - 10
            n = 10
        free_running = self.mode == "lockstep"
        valve = self.valve
        for _ in range(n):
            # The valve's own state drives the spool on every step, so a fault reaction
            # (master lost, RPDO deadline) reaches the physics at once, SYNC or no SYNC.
            valve.complete_fault_reaction(now)
            self.plant.advance(wire.decode_valve(valve.spool_command_counts()))
            self.counters["ticks"] += 1
        if free_running:
            d, a, _ = self.plant.sample()
            self.lvdt.sample(d)
            self.accel.sample(a)
        self._next_tick += self.period_s * (1 + int(late / self.period_s))

    def _latch_valve_command(self) -> float:
        return wire.decode_valve(self.valve.valve_command_counts())

    # -- frames --------------------------------------------------------------------------
    def _on_nmt(self, msg) -> None:
        if msg.dlc != 2:
            self.counters["unknown_cob_id"] += 1
            return
        cmd, target = msg.data[0], msg.data[1]
        now = time.monotonic()
        for n in self.nodes:
            if target in (0, n.node_id):
                was = n.nmt_state
                n.on_nmt(cmd, now)
                if n is self.valve and n.nmt_state == P.NmtState.OPERATIONAL and was != P.NmtState.OPERATIONAL:
                    self._start_session(now)

    def _start_session(self, now: float) -> None:
        """A session is the time from the valve's NMT start: plant and fault schedule restart."""
        self.counters["sessions"] += 1
        self.plant.reset()
        for n in self.nodes:
            n.clear_hil_faults()  # clears the nodes' fault flags ...
            n.store.reset(P.OD_FAULTS, P.OD_FAULTS)  # ... and their fault objects
        if self.dio:
            self._set_supply(self.dio.output)
        self.bus_off = False
        self.schedule.restart()
        self._session = True
        self._sync.reset()
        self._sync_count = 0
        self._t_session = now
        self._free_run_until = 0.0
        self._next_tick = now + self.period_s if self.mode == "realtime" else math.inf

    def _on_sync(self, msg) -> None:
        if msg.dlc not in (0, 1):
            self.counters["sync_bad_dlc"] += 1
            return
        if not self._session:
            return
        if msg.dlc == 1:
            c = msg.data[0]
            expect = self._sync_counter_last % P.SYNC_COUNTER_OVERFLOW + 1
            if self._sync_count and c != expect:
                self.counters["sync_gap"] += 1
            self._sync_counter_last = c
        self.counters["sync"] += 1
        if self._free_run_until and self.mode == "lockstep":
            return  # the master was lost: time is the simulator's own until a new NMT start
        plant = self.plant
        valve = self.valve
        # The period that ends now ran on what the valve's state drives (the setpoint made
        # active at the last SYNC, unless a fault reaction or NMT change has acted since).
        self._sync.active_v = wire.decode_valve(valve.spool_command_counts())
        d, a, p = self._sync(self._latch_valve_command, advance=self.mode == "lockstep")
        self._sync_count += 1
        if self.schedule.specs:
            for spec in self.schedule.due(self._sync_count, time.monotonic() - self._t_session):
                self.apply_fault(spec)
        self.valve.pack_tpdo(wire.encode_valve(float(plant.x[X_Q])), wire.encode_dp(p))
        self.lvdt.sample(d)
        self.accel.sample(a)
        self.valve.send_tpdo()
        self.lvdt.send_tpdo()
        self.accel.send_tpdo()

    def apply_fault(self, spec: F.FaultSpec) -> None:
        """Write the fault's object, exactly as a run-time SDO download would."""
        role, sub, raw = spec.target()
        node = {"valve": self.valve, "lvdt": self.lvdt, "accel": self.accel}[role]
        _log.warning("HIL fault %s on %s (node %d) at SYNC %d", spec.kind, role, node.node_id, self._sync_count)
        node.store.set(P.OD_FAULTS, sub, raw)

    def _set_supply(self, output: int) -> None:
        """The hydraulics output of the DO node (bit 0: supply on) drives the power unit."""
        on = bool(output & P.DO_HYDRAULICS_ON)
        if on != self.supply_on:
            self.supply_on = on
            self.set_hydraulics(on)

    def set_hydraulics(self, on: bool) -> None:
        """The power unit behind the simulated rig: off unloads the plant's supply
        (:meth:`TablePlant.set_hydraulics`), on restores the rated supply.  Driven by the
        CiA 401 hydraulics output node; runs in the simulator's thread."""
        self.plant.set_hydraulics(on)
        _log.warning("HIL hydraulics %s at SYNC %d", "on" if on else "off", self._sync_count)

    def stats(self) -> dict:
        return {"mode": self.mode, **self.counters, "wake_latency": self.wake.summary(),
                "supply_pressure_pa": self.plant.supply_pressure_pa,
                "nodes": {n.role: dict(n.counters, nmt_state=int(n.nmt_state)) for n in self.nodes},
                "valve_state": self.valve.state.name, "valve_fault": self.valve.fault_reason,
                "supply_on": self.supply_on}


class HilProcess:
    """``python -m plant_sim.hil`` as a child process, returned once it printed ``ready``.

    For tests, the bench and the demo.  ``args`` are extra command-line options.
    """

    def __init__(self, channel: str, interface: str = "remote", mode: str = "lockstep", seed: int = 0,
                 config: str | Path | None = None, stats_out: str | Path | None = None,
                 args: tuple = (), start_timeout_s: float = 60.0):
        import subprocess
        import tempfile

        cmd = [sys.executable, "-m", "plant_sim.hil", "--interface", interface, "--channel", channel,
               "--mode", mode, "--seed", str(seed), *map(str, args)]
        if config:
            cmd += ["--config", str(config)]
        if stats_out:
            cmd += ["--stats-out", str(stats_out)]
        self.stats_out = stats_out
        # stderr to a file: a pipe nobody drains could fill and stall the simulator mid-run.
        self._stderr = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        line = [""]
        t = threading.Thread(target=lambda: line.__setitem__(0, self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(start_timeout_s)
        if '"ready"' not in line[0]:
            self.kill()
            err = self.stderr_text()
            raise DriverOpenError(f"plant-sim did not start: {line[0].strip() or 'no output'} {err[-800:]}")
        self.ready = json.loads(line[0])

    def terminate(self, timeout_s: float = 10.0) -> int:
        """SIGTERM and wait (the simulator writes its stats on the way out)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except Exception:
                self.proc.kill()
                self.proc.wait(timeout_s)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: the simulator vanishes from the bus without a word."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10.0)

    def stats(self) -> dict:
        return json.loads(Path(self.stats_out).read_text()) if self.stats_out else {}

    def stderr_text(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read()

    def close(self) -> None:
        self.terminate()
        self.proc.stdout.close()
        self._stderr.close()

    def __enter__(self) -> "HilProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- CLI ------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="plant-sim TOML file (see plant_sim.hil)")
    p.add_argument("--interface", help="python-can interface (remote, socketcan, virtual, ...)")
    p.add_argument("--channel", help="its channel, e.g. ws://127.0.0.1:PORT/ or vcan0")
    p.add_argument("--mode", choices=MODES, help="lockstep (one period per SYNC) or realtime")
    p.add_argument("--seed", type=int, help="sensor-noise seed")
    p.add_argument("--rate-hz", type=float, help="plant rate [Hz] (= the controller's SYNC rate)")
    p.add_argument("--specimen-mass-kg", type=float, help="specimen mass on the table [kg]")
    p.add_argument("--stats-out", help="write counters and timing figures here (JSON) on exit")
    p.add_argument("--log-level", default="WARNING",
                   help="log level of the simulator (DEBUG, INFO, WARNING, ERROR; default WARNING)")


def build(cfg: dict):
    """The bus and the simulator for a loaded config (the bus is the caller's to shut down)."""
    from drivers.can_transport import open_bus

    pl = cfg["plant"]
    params = load_plant_params(pl["params"] or None)
    plant = TablePlant(params, float(pl["specimen_mass_kg"]), control_rate_hz=float(pl["rate_hz"]),
                       seed=int(pl["seed"]))
    tr = cfg["transport"]
    bus = open_bus(tr["interface"], tr["channel"], tr["bitrate"])
    h = cfg["hil"]
    sim = HilSimulator(bus, plant, h["mode"], int(h["valve_node_id"]), int(h["lvdt_node_id"]),
                       int(h["accel_node_id"]), cfg["faults"], int(h["fault_seed"]), float(h["free_run_s"]),
                       int(h["dio_node_id"]))
    return bus, sim


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="plant-sim %(levelname)s %(message)s", stream=sys.stderr)
    try:
        cfg = load_config(args.config, {
            "transport.interface": args.interface, "transport.channel": args.channel,
            "hil.mode": args.mode, "plant.seed": args.seed, "plant.rate_hz": args.rate_hz,
            "plant.specimen_mass_kg": args.specimen_mass_kg})
    except HilConfigError as exc:
        raise DriverOpenError(f"plant-sim config: {exc}") from None
    bus, sim = build(cfg)
    signal.signal(signal.SIGTERM, lambda *_: sim.stop())
    signal.signal(signal.SIGINT, lambda *_: sim.stop())
    # Compile the plant kernels before announcing readiness, so the first SYNC is not slow.
    sim.plant.advance(0.0)
    sim.plant.sample()
    sim.plant.reset()
    print(json.dumps({"event": "ready", "mode": sim.mode, "channel": cfg["transport"]["channel"],
                      "nodes": {n.role: n.node_id for n in sim.nodes}}), flush=True)
    rc = 0
    try:
        sim.run()
    except Exception as exc:  # transport gone: report, and still write the stats
        _log.error("plant-sim stopped: %s", exc)
        rc = 1
    finally:
        try:
            bus.shutdown()
        except Exception:
            pass
        if args.stats_out:
            Path(args.stats_out).write_text(json.dumps(sim.stats(), indent=2))
    return rc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_sim.hil")
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
