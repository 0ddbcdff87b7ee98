"""ServiceCore: the real-time controller service without its network front end.

It owns the configuration, the driver, the controller, the safety supervisor, the loop
thread and the recordings, and implements the operator commands behind one method,
:meth:`ServiceCore.handle`, which the ZeroMQ server (``controller.service.server``) calls::

    core = ServiceCore(load_config("service.toml"), on_event=srv.on_event,
                       on_telemetry=srv.on_telemetry)
    core.start()
    core.handle("load", {"record": "elcentro", "scale": 0.5, "mass_kg": 6000.0})
    core.handle("arm"); core.handle("start")

Threads: ``handle`` runs on the caller's thread (the operator thread), one command at a
time.  It prepares everything slow there (controllers built and loaded, motions read and
checked, recording files created) and hands the loop a ready object; the loop applies it at
a cycle boundary and answers.  A dispatcher thread drains the loop's outbox: it logs (one
line per state change, trip or run; never per cycle), closes finished recordings and calls
``on_event(dict)`` / ``on_telemetry(dict)``.  The callbacks therefore never run on the loop
thread; they must not block for long.

Refusals raise :class:`CommandError` (``code``, ``message``) and change nothing.  Codes:
``unknown_command``, ``bad_args``, ``illegal_transition``, ``not_loaded``,
``refused_while_running``, ``infeasible``, ``cause_present``, ``loop_unresponsive``,
``loop_dead``, ``recording_failed``, ``internal_error``.

When the operator console disappears mid-run, the run goes on to its end (or to a safety
trip): a console is not a dead-man switch.  Set ``operator.heartbeat_timeout_s`` > 0 to make
it one: no command (any command, ``ping`` included, or :meth:`ServiceCore.touch` from the
server on any traffic) for that long while RUNNING triggers a program stop (cause
``heartbeat``), never an interlock, since losing a console is no reason to jolt the specimen.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import queue
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np
import structlog

from controller.service.config import CONTROLLER_KINDS, ConfigError, ServiceConfig, to_dict
from controller.service.lifecycle import (MOVING, STATE_CODES, IllegalTransition, State,
                                          check_command)
from controller.service.clocks import ClockMismatch
from controller.service.loop import ControlLoop, Refused, Run, Swap
from controller.service.recorder import (Recording, RecordingError, VALVE_MODE_CODES,
                                         git_revision, recording_path)
from controller.service.supervisor import (Cause, SafetyActions, SafetyLimits, Supervisor,
                                           cause_names)

log = structlog.get_logger("controller.service")

#: Operator commands and the arguments each accepts.
COMMAND_ARGS: dict[str, frozenset[str]] = {
    "ping": frozenset(),
    "status": frozenset(),
    "arm": frozenset(),
    "disarm": frozenset(),
    "load": frozenset({"record", "scale", "controller", "mass_kg", "desired_acc_m_s2", "name",
                       "units", "dt_s", "column", "time_column"}),
    "start": frozenset(),
    "stop": frozenset(),
    "abort": frozenset(),
    "reset": frozenset(),
    "get_params": frozenset(),
    "set_params": frozenset({"params"}),
}


class CommandError(Exception):
    """An operator command was refused; nothing changed.  ``code`` is machine-readable."""

    def __init__(self, code: str, message: str):
        super().__init__(code, message)
        self.code = code
        self.message = message

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def as_dict(self) -> dict[str, str]:
        return {"code": self.code, "message": self.message}


@dataclasses.dataclass(frozen=True)
class Loaded:
    """What a successful ``load`` left ready to start."""

    name: str
    kind: str
    desired_acc_m_s2: np.ndarray
    scale: float
    mass_kg: float
    provenance: dict

    def summary(self) -> dict[str, Any]:
        n = int(self.desired_acc_m_s2.size)
        return {"record": self.name, "controller": self.kind, "scale": self.scale,
                "mass_kg": self.mass_kg, "n_samples": n,
                "peak_acc_m_s2": float(np.max(np.abs(self.desired_acc_m_s2)))}


ControllerFactory = Callable[..., Any]
DriverFactory = Callable[[ServiceConfig, Any, float], Any]


def load_service_rig(config: ServiceConfig) -> Any:
    """The rig description ``[rig] path`` names (drivers/rig.toml if empty); a bad file is a
    ConfigError on ``rig.path``."""
    from drivers.rig import RigError, load_rig, resolve_rig_path

    try:
        return load_rig(resolve_rig_path(config.rig.path, config.origin))
    except RigError as exc:
        raise ConfigError("rig.path", str(exc)) from None


def build_driver(config: ServiceConfig, plant_params: Any, specimen_mass_kg: float,
                 rig: Any = None) -> Any:
    """The configured driver (not opened), scaled by the rig description (``rig``, else the
    one the config names).  Backend options are checked against the driver's constructor so
    an unknown key is a ConfigError naming it."""
    from drivers import get_driver_class

    backend = config.driver.backend
    cls = get_driver_class(backend)
    rate = config.loop.rate_hz
    rig = rig or load_service_rig(config)
    if backend == "sim":
        sim = config.driver.sim
        return cls(rate_hz=rate, specimen_mass_kg=specimen_mass_kg, seed=sim.seed,
                   params=plant_params, hold_setpoint_v=sim.hold_setpoint_v, rig=rig)
    options = dict(getattr(config.driver, backend))
    params = inspect.signature(cls).parameters
    if "rig" in options:
        raise ConfigError(f"driver.{backend}.rig", "the rig file is named in [rig] path")
    takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
    if not takes_any:
        for k in options:
            if k not in params or k == "self":
                raise ConfigError(f"driver.{backend}.{k}", f"unknown option for {cls.__name__} "
                                  f"(accepted: {', '.join(n for n in params if n != 'rate_hz')})")
    if "rate_hz" in params or takes_any:
        options.setdefault("rate_hz", rate)
    if "rig" in params or takes_any:
        options["rig"] = rig
    return cls(**options)


def default_controller_factory(kind: str, dt_s: float, *, params: Any = None,
                               rig: Any = None) -> Any:
    from controller.api import build_controller

    return build_controller(kind, dt_s, params=params, rig=rig)


class ServiceCore:
    """The service: config, driver, controller, supervisor, loop thread, recorder.

    Args:
        config: the validated configuration.
        on_event, on_telemetry: callbacks (also settable as attributes before start()).
        driver_factory: ``f(config, plant_params, specimen_mass_kg) -> Driver``; default
            :func:`build_driver`.  Tests inject fault-injecting drivers here.
        controller_factory: ``f(kind, dt_s, params=..., rig=...) -> Controller``;
            default ``controller.api.build_controller``.
        command_timeout_s: longest wait for the loop to apply a command.

    Off the real-time path throughout.
    """

    def __init__(self, config: ServiceConfig, *, on_event: Callable[[dict], None] | None = None,
                 on_telemetry: Callable[[dict], None] | None = None,
                 driver_factory: DriverFactory | None = None,
                 controller_factory: ControllerFactory | None = None,
                 command_timeout_s: float = 5.0):
        from plant_sim.params import load_plant_params

        self.config = config
        self.on_event = on_event
        self.on_telemetry = on_telemetry
        self._driver_factory = driver_factory or build_driver
        self._controller_factory = controller_factory or default_controller_factory
        self.command_timeout_s = command_timeout_s
        self.plant_params = load_plant_params(config.plant.params_path or None)
        self.rig = load_service_rig(config)  # the limits, feasibility and design read this
        self.dt_s = 1.0 / config.loop.rate_hz
        self._controller_params = self._load_controller_params()
        self._mass_kg = config.driver.sim.specimen_mass_kg if config.driver.backend == "sim" else 0.0
        self._loaded: Loaded | None = None
        self._lock = threading.RLock()
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._run_ids = itertools.count(1)
        self._last_command_mono = time.monotonic()
        self._heartbeat_fired_for: str | None = None
        self._started_mono = 0.0
        self._stop_dispatch = threading.Event()
        self._dispatcher: threading.Thread | None = None
        self._current_run: Run | None = None
        self.last_run: dict[str, Any] | None = None
        self.runs_finished = threading.Condition()
        self._n_runs_finished = 0
        self.git_revision = git_revision()
        self.driver = self._driver_factory(config, self.plant_params, self._mass_kg)
        self.limits = self._limits(self._mass_kg)
        self.loop = ControlLoop(
            self.driver, Supervisor(self.limits), rate_hz=config.loop.rate_hz,
            clock=config.loop.clock, emit=self._outbox.put, spin_us=config.loop.spin_us,
            sched_fifo_priority=config.loop.sched_fifo_priority,
            cpu_affinity=config.loop.cpu_affinity, mlockall=config.loop.mlockall,
            max_consecutive_overruns=config.loop.max_consecutive_overruns,
            read_timeout_s=config.loop.read_timeout_s, stats_window=config.loop.stats_window,
            stop_ramp_s=config.safety.stop_ramp_s, stop_settle_s=config.safety.stop_settle_s,
            post_trip_s=config.recording.post_trip_s,
            interlock_action=config.safety.interlock_action,
            telemetry_rate_hz=config.operator.telemetry_rate_hz)
        self._check_clock(self.driver)

    # -- lifecycle of the service ---------------------------------------------------------------
    def start(self) -> "ServiceCore":
        """Start the dispatcher and the loop thread (which opens the driver)."""
        log.info("service_config", config=to_dict(self.config), origin=self.config.origin,
                 git_revision=self.git_revision, safety_limits=self.limits.as_dict())
        self._started_mono = time.monotonic()
        self._dispatcher = threading.Thread(target=self._dispatch_main, name="core-dispatch",
                                            daemon=True)
        self._dispatcher.start()
        self.loop.start()
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Valve safe, run (if any) ended and its recording closed, threads joined."""
        if self.loop.alive:
            req = self.loop.post("shutdown")
            try:
                req.wait(timeout_s)
            except Exception:
                self._emergency_valve_safe()
            self.loop.thread.join(timeout_s)
        self._stop_dispatch.set()
        if self._dispatcher is not None:
            self._dispatcher.join(timeout_s)
        log.info("service_stopped")

    def __enter__(self) -> "ServiceCore":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def state(self) -> State:
        return self.loop.state

    def touch(self) -> None:
        """Operator traffic seen (counts as a heartbeat).  Any thread."""
        self._last_command_mono = time.monotonic()

    def wait_for_state(self, states: State | tuple[State, ...], timeout_s: float = 10.0) -> State:
        """Block until the state is one of ``states`` (tests, scripts); TimeoutError otherwise."""
        want = (states,) if isinstance(states, State) else tuple(states)
        deadline = time.monotonic() + timeout_s
        while self.loop.state not in want:
            if time.monotonic() > deadline:
                raise TimeoutError(f"state is {self.loop.state.value}, waited for "
                                   f"{[s.value for s in want]}")
            time.sleep(0.002)
        return self.loop.state

    def wait_run_finished(self, n_before: int, timeout_s: float = 60.0) -> dict[str, Any]:
        """Block until more than ``n_before`` runs have ended and their recordings closed."""
        with self.runs_finished:
            if not self.runs_finished.wait_for(lambda: self._n_runs_finished > n_before, timeout_s):
                raise TimeoutError("run did not finish in time")
            return dict(self.last_run or {})

    @property
    def runs_completed(self) -> int:
        return self._n_runs_finished

    # -- the command entry point -------------------------------------------------------------------
    def handle(self, command: str, args: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Execute one operator command; returns its result or raises CommandError.

        Never raises anything else: an unexpected error is logged and reported as
        ``internal_error``, and the service goes on.
        """
        self.touch()
        if not isinstance(command, str) or command not in COMMAND_ARGS:
            raise self._refuse(str(command)[:40], CommandError(
                "unknown_command", f"unknown command {str(command)[:40]!r}; known: "
                                   f"{', '.join(COMMAND_ARGS)}"))
        if args is None:
            args = {}
        if not isinstance(args, Mapping):
            raise self._refuse(command, CommandError("bad_args", "args must be a map"))
        unknown = sorted(set(args) - COMMAND_ARGS[command])
        if unknown:
            raise self._refuse(command, CommandError(
                "bad_args", f"{command}: unknown argument(s) {', '.join(map(repr, unknown))}"))
        with self._lock:
            try:
                return getattr(self, f"_cmd_{command}")(dict(args))
            except CommandError as exc:
                raise self._refuse(command, exc) from None
            except Exception as exc:
                log.exception("command_failed", command=command)
                raise CommandError("internal_error", f"{type(exc).__name__}: {exc}") from None

    def _refuse(self, command: str, exc: CommandError) -> CommandError:
        log.info("command_refused", command=command, code=exc.code, message=exc.message,
                 state=self.loop.state.value)
        return exc

    def _post(self, op: str, payload: Any = None) -> dict[str, Any]:
        if not self.loop.alive:
            raise CommandError("loop_dead", f"the control loop is not running ({self.loop.crashed})")
        req = self.loop.post(op, payload)
        try:
            return req.wait(self.command_timeout_s)
        except IllegalTransition as exc:
            raise CommandError("illegal_transition", str(exc)) from None
        except Refused as exc:
            raise CommandError(exc.code, str(exc)) from None
        except TimeoutError as exc:
            raise CommandError("loop_unresponsive", str(exc)) from None

    # -- commands ------------------------------------------------------------------------------
    def _cmd_ping(self, args: dict) -> dict:
        return {"pong": True, "state": self.state.value, "uptime_s": self._uptime()}

    def _cmd_status(self, args: dict) -> dict:
        return self.status()

    def _cmd_arm(self, args: dict) -> dict:
        return self._post("arm")

    def _cmd_disarm(self, args: dict) -> dict:
        return self._post("disarm")

    def _cmd_stop(self, args: dict) -> dict:
        return self._post("stop")

    def _cmd_reset(self, args: dict) -> dict:
        return self._post("reset")

    def _cmd_abort(self, args: dict) -> dict:
        try:
            return self._post("abort")
        except CommandError as exc:
            if exc.code in ("loop_unresponsive", "loop_dead"):
                # The loop cannot act: put the valve safe from here rather than not at all.
                self._emergency_valve_safe()
                return {"state": self.state.value, "emergency": True, "message": exc.message}
            raise

    def _cmd_load(self, args: dict) -> dict:
        state = self.state
        if state in MOVING:
            raise CommandError("refused_while_running", f"cannot load while {state.value}")
        if state not in (State.IDLE, State.ARMED):
            raise CommandError("illegal_transition", f"load is possible in IDLE or ARMED "
                                                     f"(state is {state.value})")
        kind = args.get("controller", self.config.controller.kind)
        if kind not in CONTROLLER_KINDS:
            raise CommandError("bad_args", f"controller: unknown kind {kind!r}; choose one of "
                                           f"{', '.join(CONTROLLER_KINDS)}")
        scale = _number(args, "scale", 1.0, gt=0.0, le=10.0)
        mass = self._mass_kg
        if "mass_kg" in args:
            # With the sim driver the mass changes the simulated plant; on a rig (can, daq)
            # the specimen is what it is, and mass_kg declares it for the feasibility check,
            # the safety limits and the recording.
            mass = _number(args, "mass_kg", 0.0, ge=0.0, le=1.0e5)
        name, desired, provenance = self._motion(args, scale, mass)
        ctrl = self._new_controller(kind, desired)  # proves the pair loads before anything changes
        new_driver = None
        if mass != self._mass_kg and self.config.driver.backend == "sim":
            new_driver = self._driver_factory(self.config, self.plant_params, mass)
            self._check_clock(new_driver)
        limits = self._limits(mass, ctrl.command_limit_v)
        self._post("load", Swap(Supervisor(limits), new_driver))
        if new_driver is not None:
            self.driver = new_driver
        self._mass_kg = mass
        self.limits = limits
        self._loaded = Loaded(name, kind, desired, scale, mass, provenance)
        log.info("motion_loaded", **self._loaded.summary())
        return {"state": self.state.value, **self._loaded.summary(),
                "duration_s": desired.size * self.dt_s}

    def _cmd_start(self, args: dict) -> dict:
        if self._loaded is None and self.state is State.ARMED:
            raise CommandError("not_loaded", "load a record before start")
        check = self.state
        try:
            check_command(check, "start")
        except IllegalTransition as exc:
            raise CommandError("illegal_transition", str(exc)) from None
        ld = self._loaded
        ctrl = self._new_controller(ld.kind, ld.desired_acc_m_s2)
        run_id = f"run{next(self._run_ids):04d}"
        rec = self._open_recording(ld, ctrl, run_id)
        meta = {"record": ld.name, "controller": ld.kind, "scale": ld.scale,
                "mass_kg": ld.mass_kg, "n_samples": int(ld.desired_acc_m_s2.size),
                "recording": str(rec.path) if rec else None}
        run = Run(run_id, ctrl, np.asarray(ld.desired_acc_m_s2, float), rec, meta)
        try:
            self._post("start", run)
        except CommandError:
            if rec is not None:
                rec.close(end_reason="not_started")
                try:
                    rec.path.unlink()
                except OSError:
                    pass
            raise
        self._current_run = run
        self._heartbeat_fired_for = None
        return {"state": self.state.value, "run_id": run_id, "recording": meta["recording"]}

    def _cmd_get_params(self, args: dict) -> dict:
        p = self._controller_params
        return {"controller": self.config.controller.kind,
                "loaded_controller": self._loaded.kind if self._loaded else None,
                "params": _params_dict(p), "rate_hz": self.config.loop.rate_hz,
                "safety_limits": self.limits.as_dict()}

    def _cmd_set_params(self, args: dict) -> dict:
        if self.state in MOVING:
            raise CommandError("refused_while_running",
                               f"parameters cannot change while {self.state.value}")
        changes = args.get("params")
        if not isinstance(changes, Mapping) or not changes:
            raise CommandError("bad_args", "params must be a non-empty map of "
                                           "'section.key' -> number")
        new = _apply_param_changes(self._controller_params, changes)
        # Build every kind once with the new values: a value that breaks a controller
        # (e.g. K_u outside its projection box) is refused here, not at start.
        for kind in CONTROLLER_KINDS:
            try:
                self._controller_factory(kind, self.dt_s, params=new, rig=self.rig)
            except Exception as exc:
                raise CommandError("bad_args", f"params rejected by {kind}: {exc}") from None
        self._controller_params = new
        log.info("params_changed", changes=dict(changes))
        self._publish_event({"event": "params_changed", "changes": dict(changes)})
        return {"state": self.state.value, "params": _params_dict(new)}

    # -- status ------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """A snapshot for the console: state, loaded motion, run progress, timing, safety."""
        lp = self.loop
        sup = lp.supervisor
        run = lp.run
        s = lp.last_sample
        out: dict[str, Any] = {
            "state": lp.state.value, "uptime_s": self._uptime(), "rate_hz": self.config.loop.rate_hz,
            "clock": self.config.loop.clock, "loop_alive": lp.alive, "loop_crashed": lp.crashed,
            "loaded": self._loaded.summary() if self._loaded else None,
            "run": None, "last_run": self.last_run,
            "timing": lp.timing.summary(), "rt_warnings": list(lp.rt_warnings),
            "safety": {"flags": cause_names(sup.flags), "latched": cause_names(sup.latched),
                       "hydraulics_off": lp.hydraulics_off,
                       "trips": [t.as_dict() for t in sup.trips[-10:]],
                       "velocity_m_s": sup.velocity_m_s, "predicted_stop_m": sup.predicted_stop_m},
            "sample": None if s is None else {"t_s": s.t_s, "disp_m": s.disp_m,
                                              "acc_m_s2": s.acc_m_s2, "dp_pa": s.dp_pa,
                                              "seq": s.seq},
            "valve_cmd_v": lp.last_u, "ref_scale": lp.ref_scale,
            "heartbeat_timeout_s": self.config.operator.heartbeat_timeout_s,
            "specimen_mass_kg": self._mass_kg,
        }
        try:
            out["driver"] = self.driver.health()
        except Exception as exc:
            out["driver"] = {"error": str(exc)}
        if lp.driver_open_error:
            out["driver"]["open_error"] = lp.driver_open_error
        if run is not None:
            out["run"] = {"run_id": run.run_id, "k": run.controller.k,
                          "n_samples": run.controller.n_samples, "rows": run.rows,
                          "recording": str(run.recording.path) if run.recording else None,
                          "progress": run.controller.k / max(1, run.controller.n_samples)}
        out.update(self._console_status(out["driver"]))
        return out

    def _console_status(self, health: Mapping[str, Any]) -> dict[str, Any]:
        """What a live operator display needs beside the snapshot: the valve mode, the
        hydraulics, every limit with its value (a load may change them, so they are read here,
        not from the config), the table's ratings that the feasibility check uses (the rig
        file's), and where the records, the recordings, the rig file and the plant parameters
        are on this host."""
        from pathlib import Path

        lim = self.limits
        t = self.rig.table
        return {
            "valve_mode": health.get("mode"),
            # output: the hydraulics output as the driver last drove it ("on"/"off");
            # off_output: the loop raised hydraulics-off (an interlock), until a reset.
            "hydraulics": {"output": health.get("hydraulics", "unknown"),
                           "off_output": self.loop.hydraulics_off},
            "limits": {"stroke_m": lim.stroke_m, "stop_within_m": lim.stop_within_m,
                       "velocity_limit_m_s": lim.velocity_limit_m_s,
                       "accel_limit_m_s2": lim.accel_limit_m_s2,
                       "force_limit_n": lim.force_limit_n, "piston_area_m2": lim.piston_area_m2,
                       "command_limit_v": lim.valve_saturation_v / self.config.safety.valve_saturation_frac,
                       "valve_saturation_v": lim.valve_saturation_v,
                       "tracking_rms_m_s2": lim.tracking_rms_m_s2,
                       "max_consecutive_overruns": self.config.loop.max_consecutive_overruns},
            "ratings": {"stroke_m": t.stroke_m, "velocity_limit_m_s": t.velocity_limit_m_s,
                        "force_limit_n": t.force_limit_n},
            "paths": {"records_dir": self.config.controller.records_dir,
                      "recording_dir": str(Path(self.config.recording.dir).resolve()),
                      "plant_params_path": self.config.plant.params_path,
                      "rig_path": str(Path(self.rig.origin).resolve()),
                      "check_feasibility": self.config.controller.check_feasibility},
        }

    # -- preparation (operator thread) -------------------------------------------------------------
    def _load_controller_params(self) -> Any:
        from controller.params import load_controller_params

        c = self.config.controller
        return load_controller_params(c.fixed_path or None, c.tuned_path or None)

    def _limits(self, mass_kg: float, command_limit_v: float | None = None) -> SafetyLimits:
        try:
            return SafetyLimits.derive(self.config.safety, self.rig, mass_kg,
                                       self.config.loop.rate_hz, command_limit_v)
        except ValueError as exc:
            raise ConfigError("safety", str(exc)) from None

    def _check_clock(self, driver: Any) -> None:
        try:
            self.loop.clock.check_driver(driver)
        except ClockMismatch as exc:
            raise ConfigError("loop.clock", str(exc)) from None

    def _new_controller(self, kind: str, desired: np.ndarray) -> Any:
        try:
            ctrl = self._controller_factory(kind, self.dt_s, params=self._controller_params,
                                            rig=self.rig)
            ctrl.load(desired)
        except Exception as exc:
            raise CommandError("bad_args", f"controller {kind}: {exc}") from None
        return ctrl

    def _motion(self, args: dict, scale: float, mass_kg: float) -> tuple[str, np.ndarray, dict]:
        if ("record" in args) == ("desired_acc_m_s2" in args):
            raise CommandError("bad_args", "give exactly one of record (manifest name or file) "
                                           "or desired_acc_m_s2")
        if "desired_acc_m_s2" in args:
            try:
                acc = np.asarray(args["desired_acc_m_s2"], dtype=float) * scale
            except (TypeError, ValueError):
                raise CommandError("bad_args", "desired_acc_m_s2 must be a list of numbers") from None
            if acc.ndim != 1 or acc.size < 2 or not np.all(np.isfinite(acc)):
                raise CommandError("bad_args", "desired_acc_m_s2 must be a finite 1-D array "
                                               "of >= 2 samples")
            name = str(args.get("name", "array"))
            return name, acc, {"source": "array", "name": name, "scale": scale,
                               "rate_hz": self.config.loop.rate_hz}
        record = args["record"]
        if not isinstance(record, str) or not record:
            raise CommandError("bad_args", "record must be a manifest name or a file path")
        try:
            import controller.motion as motion
            resolve, prepare = motion.resolve, motion.prepare
        except (ImportError, AttributeError):
            raise CommandError("bad_args", "ground-motion records are not available in this "
                                           "build (controller.motion.resolve/prepare)") from None
        records_dir = self.config.controller.records_dir or None
        reader = {k: args[k] for k in ("units", "dt_s", "column", "time_column") if k in args}
        try:
            gm = resolve(record, records_dir=records_dir, **reader)
            prepared = prepare(gm, self.config.loop.rate_hz, scale=scale)
        except (ValueError, OSError) as exc:  # RecordError is a ValueError
            raise CommandError("bad_args", f"record {record!r}: {exc}") from None
        if self.config.controller.check_feasibility:
            check = getattr(motion, "check_feasibility", None)
            if check is not None:
                try:
                    check(prepared, self.rig, mass_kg)
                except ValueError as exc:
                    raise CommandError("infeasible", str(exc)) from None
        prov = dict(getattr(prepared, "provenance", {}) or {})
        return prepared.name, np.array(prepared.acc_m_s2, dtype=float), prov

    def _open_recording(self, ld: Loaded, ctrl: Any, run_id: str) -> Recording | None:
        rc = self.config.recording
        if not rc.enabled:
            return None
        path = recording_path(rc.dir, ld.name, ld.kind)
        attrs = {
            "config_json": to_dict(self.config), "config_origin": self.config.origin,
            "git_revision": self.git_revision, "run_id": run_id,
            "controller_kind": ld.kind, "controller_params_json": _params_dict(self._controller_params),
            "record_name": ld.name, "record_provenance_json": ld.provenance,
            "rate_hz": self.config.loop.rate_hz, "dt_s": self.dt_s,
            "clock": self.config.loop.clock, "driver_backend": self.config.driver.backend,
            "specimen_mass_kg": ld.mass_kg, "scale": ld.scale,
            "seed": self.config.driver.sim.seed,
            "safety_limits_json": self.limits.as_dict(),
            "state_codes_json": {s.value: c for s, c in STATE_CODES.items()},
            "safety_bits_json": {c.name.lower(): int(c) for c in Cause if c},
            "valve_mode_codes_json": VALVE_MODE_CODES,
        }
        try:
            return Recording(path, tuple(ctrl.SIGNALS), attrs, ld.desired_acc_m_s2,
                             self.config.loop.rate_hz, rc.flush_interval_s)
        except (RecordingError, OSError) as exc:
            raise CommandError("recording_failed", str(exc)) from None

    def _emergency_valve_safe(self) -> None:
        """Valve safe and hydraulics off from the caller's thread: only when the loop cannot
        do it (the safety module's interlock action, the same the loop takes)."""
        SafetyActions(self.config.safety.interlock_action,
                      lambda ev: log.error(ev["event"], message=ev["message"])
                      ).make_safe(self.driver)
        log.warning("emergency_valve_safe", state=self.state.value)

    def _uptime(self) -> float:
        return time.monotonic() - self._started_mono if self._started_mono else 0.0

    # -- dispatcher thread -------------------------------------------------------------------------
    def _dispatch_main(self) -> None:
        get = self._outbox.get
        while True:
            try:
                item = get(timeout=0.05)
            except queue.Empty:
                if self._stop_dispatch.is_set():
                    return
                self._check_heartbeat()
                continue
            try:
                kind = item[0]
                if kind == "telemetry":
                    self._publish_telemetry()
                elif kind == "event":
                    self._log_event(item[1])
                    self._publish_event(item[1])
                elif kind == "run_closed":
                    self._close_run(item[1], item[2])
            except Exception:  # a callback bug must not stop event delivery
                log.exception("dispatch_failed")
            self._check_heartbeat()

    def _log_event(self, ev: dict) -> None:
        name = ev.get("event", "event")
        fields = {k: v for k, v in ev.items() if k != "event"}
        if name in ("safety_trip", "loop_crashed", "driver_open_failed", "valve_hold_failed",
                    "hydraulics_off_failed"):
            log.error(name, **fields)
        elif name == "rt_setup_warning":
            log.warning(name, **fields)
        else:
            log.info(name, **fields)

    def _publish_event(self, ev: dict) -> None:
        cb = self.on_event
        if cb is not None:
            cb(dict(ev))

    def _publish_telemetry(self) -> None:
        frames = self.loop.telemetry.frames()  # typed frames from the loop's ring
        cb = self.on_telemetry
        if cb is not None:
            for frame in frames:
                cb(frame.to_message())

    def _close_run(self, run: Run, ev: dict) -> None:
        rec = run.recording
        if rec is not None:
            rec.close(end_reason=ev.get("end_reason", ""), trips_json=ev.get("trips", []),
                      run_id=run.run_id)
            if rec.error:
                ev = {**ev, "recording_error": rec.error}
        self._log_event(ev)
        self._publish_event(ev)
        with self.runs_finished:
            self.last_run = {k: ev.get(k) for k in ("run_id", "end_reason", "n_samples",
                                                    "recording", "trips")}
            self._n_runs_finished += 1
            self.runs_finished.notify_all()

    def _check_heartbeat(self) -> None:
        timeout = self.config.operator.heartbeat_timeout_s
        run = self.loop.run
        if not timeout or run is None or self.loop.state is not State.RUNNING:
            return
        if self._heartbeat_fired_for == run.run_id:
            return
        silent = time.monotonic() - self._last_command_mono
        if silent > timeout:
            self._heartbeat_fired_for = run.run_id
            self.loop.post("heartbeat_lost", f"no operator traffic for {silent:.1f} s")


def _number(args: Mapping[str, Any], key: str, default: float, *, gt: float | None = None,
            ge: float | None = None, le: float | None = None) -> float:
    if key not in args:
        return default
    v = args[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CommandError("bad_args", f"{key}: must be a finite number, got {v!r}")
    v = float(v)
    if (gt is not None and not v > gt) or (ge is not None and not v >= ge) or (
            le is not None and not v <= le):
        rng = " and ".join(f"{op} {b:g}" for op, b in ((">", gt), (">=", ge), ("<=", le))
                           if b is not None)
        raise CommandError("bad_args", f"{key}: must be {rng}, got {v:g}")
    return v


def _params_dict(p: Any) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(p):
        v = getattr(p, f.name)
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


def _apply_param_changes(p: Any, changes: Mapping[str, Any]) -> Any:
    """ControllerParams with ``{"section.key": value}`` (or ``{"section": {"key": value}}``)
    applied; CommandError naming the key otherwise."""
    flat: dict[str, Any] = {}
    for k, v in changes.items():
        if isinstance(v, Mapping):
            for kk, vv in v.items():
                flat[f"{k}.{kk}"] = vv
        else:
            flat[str(k)] = v
    by_section: dict[str, dict[str, float]] = {}
    for key, v in flat.items():
        section, _, name = key.partition(".")
        sec = getattr(p, section, None) if section else None
        if sec is None or not dataclasses.is_dataclass(sec):
            raise CommandError("bad_args", f"{key}: unknown parameter section {section!r}")
        names = {f.name for f in dataclasses.fields(sec)}
        if name not in names:
            raise CommandError("bad_args", f"{key}: unknown parameter (known in {section}: "
                                           f"{', '.join(sorted(names))})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CommandError("bad_args", f"{key}: must be a finite number, got {v!r}")
        old = getattr(sec, name)
        by_section.setdefault(section, {})[name] = int(v) if isinstance(old, int) else float(v)
    return dataclasses.replace(p, **{s: dataclasses.replace(getattr(p, s), **kv)
                                     for s, kv in by_section.items()})


__all__ = ["ServiceCore", "CommandError", "COMMAND_ARGS", "build_driver", "Loaded"]
