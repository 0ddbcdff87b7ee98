"""ServiceCore: the real-time controller service without its network front end.

It owns the configuration, the driver, the controller, the safety supervisor, the control
loop (in a process of its own, or a thread: ``[loop] isolation``) and the recordings, and implements the operator commands behind one method,
:meth:`ServiceCore.handle`, which the ZeroMQ server (``controller.service.server``) calls::

    core = ServiceCore(load_config("service.toml"), on_event=srv.on_event,
                       on_telemetry=srv.on_telemetry)
    core.start()
    core.handle("load", {"record": "elcentro", "scale": 0.5, "mass_kg": 6000.0})
    core.handle("arm"); core.handle("start")

The commands are the table of :mod:`~controller.service.commands`.  Threads: an *immediate*
command (``ping``, ``status``, ``stop``, ``abort``) takes no lock and only posts to the loop,
so it runs even while another thread is inside a slow one; every other command runs one at a
time under the core's lock (the server's command worker), and prepares there what is slow
(:mod:`~controller.service.run_commands`, :mod:`~controller.service.prepare`: records,
controllers, recordings) so the loop gets a ready object to apply at a cycle boundary.  The :mod:`~controller.service.dispatch` thread
delivers what the loop emits to ``on_event(dict)`` / ``on_telemetry(dict)``, never on the
loop thread.

Refusals raise :class:`CommandError` (``code``, ``message``) and change nothing.

When the operator console disappears mid-run, the run goes on to its end (or to a safety
trip): a console is not a dead-man switch.  Set ``operator.heartbeat_timeout_s`` > 0 to make
it one: no operator traffic for that long while RUNNING triggers a program stop (cause
``heartbeat``), never an interlock, since losing a console is no reason to jolt the specimen.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any, Callable, Mapping

import structlog

from controller.service import views
from controller.service.dispatch import Dispatcher
from controller.service.commands import COMMANDS, ArgumentError
from controller.service.config import ConfigError, ServiceConfig, to_dict
from controller.service.lifecycle import MOVING, IllegalTransition, State
from controller.service.clocks import ClockMismatch
from controller.service.loop import ControlLoop, Refused
from controller.service.loop_process import LoopProcess
from controller.service.prepare import (Loaded, build_driver, default_controller_factory,
                                        load_service_rig, safety_limits, startup_problems)
from controller.service.recorder import git_revision
from controller.service.errors import CommandError
from controller.service.run_commands import RunCommands
from controller.service.supervisor import SafetyActions, Supervisor

log = structlog.get_logger("controller.service")

#: Operator commands and the arguments each accepts (derived from the command table).
COMMAND_ARGS: dict[str, frozenset[str]] = {c.name: frozenset(c.arg_names) for c in COMMANDS.values()}



ControllerFactory = Callable[..., Any]
DriverFactory = Callable[[ServiceConfig, Any, float], Any]


class ServiceCore(RunCommands):
    """The service: config, driver, controller, supervisor, loop thread, recorder.

    Args:
        config: the validated configuration.
        on_event, on_telemetry: callbacks (also settable as attributes before start()).
        driver_factory: ``f(config, plant_params, specimen_mass_kg) -> Driver``; default
            :func:`build_driver`.  Tests inject fault-injecting drivers here.
        controller_factory: ``f(kind, dt_s, params=..., rig=...) -> Controller``;
            default ``controller.api.build_controller``.
        command_timeout_s: longest wait for the loop to apply a command.
        isolation: ``"process"`` or ``"thread"``; default ``[loop] isolation``.  A test that
            reaches into the driver object from its own thread needs ``"thread"``.

    Off the real-time path throughout.
    """

    def __init__(self, config: ServiceConfig, *, on_event: Callable[[dict], None] | None = None,
                 on_telemetry: Callable[[dict], None] | None = None,
                 driver_factory: DriverFactory | None = None,
                 controller_factory: ControllerFactory | None = None,
                 command_timeout_s: float = 5.0, isolation: str | None = None):
        from controller.params import load_controller_params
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
        c = config.controller
        self._controller_params = load_controller_params(c.fixed_path or None, c.tuned_path or None)
        self.specimen_mass_kg = config.driver.sim.specimen_mass_kg if config.driver.backend == "sim" else 0.0
        self.loaded: Loaded | None = None
        self._sim_seed = config.driver.sim.seed if config.driver.backend == "sim" else None
        self._lock = threading.RLock()
        self._dispatcher = Dispatcher(self)
        self._run_ids = itertools.count(1)
        self.last_traffic_mono = time.monotonic()
        self._started_mono = 0.0
        self._startup_problems: list[str] = []
        self.git_revision = git_revision()
        self.driver = self._driver_factory(config, self.plant_params, self.specimen_mass_kg)
        self.limits = safety_limits(config, self.rig, self.specimen_mass_kg)
        lc = config.loop
        self.isolation = isolation or lc.isolation
        if self.isolation not in ("process", "thread"):
            raise ConfigError("loop.isolation", f"unknown isolation {self.isolation!r}")
        loop = ControlLoop(
            self.driver, Supervisor(self.limits), rate_hz=lc.rate_hz, clock=lc.clock,
            emit=self._dispatcher.outbox.put, spin_us=lc.spin_us, sched_fifo_priority=lc.sched_fifo_priority,
            cpu_affinity=lc.cpu_affinity, mlockall=lc.mlockall,
            max_consecutive_overruns=lc.max_consecutive_overruns,
            read_timeout_s=lc.read_timeout_s, stats_window=lc.stats_window,
            stop_ramp_s=config.safety.stop_ramp_s, stop_settle_s=config.safety.stop_settle_s,
            post_trip_s=config.recording.post_trip_s,
            interlock_action=config.safety.interlock_action,
            telemetry_rate_hz=config.operator.telemetry_rate_hz)
        self.loop: Any = (LoopProcess(loop, self._dispatcher.outbox.put)
                          if self.isolation == "process" else loop)
        self._check_clock(self.driver)

    # -- lifecycle of the service ---------------------------------------------------------------
    def start(self) -> "ServiceCore":
        """Start the loop (its process or thread opens the driver), then the dispatcher; what
        would make ``arm`` or ``start`` fail later is logged now and kept for ``status``."""
        log.info("service_config", config=to_dict(self.config), origin=self.config.origin,
                 git_revision=self.git_revision, safety_limits=self.limits.as_dict())
        self._startup_problems = startup_problems(self.config)
        for problem in self._startup_problems:
            log.warning("startup_problem", problem=problem)
        self._started_mono = time.monotonic()
        # The loop process is forked before this side starts threads of its own.
        self.loop.start()
        self._dispatcher.start()
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Valve safe, run (if any) ended and its recording closed, threads joined."""
        if self.loop.alive:
            req = self.loop.post("shutdown")
            try:
                req.wait(timeout_s)
            except Exception:
                self._emergency_valve_safe()
            self.loop.join(timeout_s)
        self._dispatcher.stop(timeout_s)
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
        self.last_traffic_mono = time.monotonic()

    @property
    def last_run(self) -> dict[str, Any] | None:
        """The last finished run: run_id, end_reason, n_samples, recording, trips."""
        return self._dispatcher.last_run

    def uptime_s(self) -> float:
        return time.monotonic() - self._started_mono if self._started_mono else 0.0

    def problems(self, snapshot: dict | None = None) -> list[str]:
        """What stops the table from running now: start-up findings, the driver's open error
        (from ``snapshot``, the loop's, if the caller has one)."""
        out = list(self._startup_problems)
        err = (snapshot or self.loop.snapshot())["driver_open_error"]
        if err and err not in out:
            out.append(f"driver: {err}")
        return out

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
        d = self._dispatcher
        with d.runs_finished:
            if not d.runs_finished.wait_for(lambda: d.n_runs_finished > n_before, timeout_s):
                raise TimeoutError("run did not finish in time")
            return dict(d.last_run or {})

    @property
    def runs_completed(self) -> int:
        return self._dispatcher.n_runs_finished

    # -- the command entry point -------------------------------------------------------------------
    def handle(self, command: str, args: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Execute one operator command; returns its result or raises CommandError.

        Arguments are checked against the command table first.  Never raises anything else:
        an unexpected error is logged and reported as ``internal_error``.
        """
        self.touch()
        cmd = COMMANDS.get(command) if isinstance(command, str) else None
        if cmd is None:
            raise self._refuse(str(command)[:40], CommandError(
                "unknown_command", f"unknown command {str(command)[:40]!r}; known: {', '.join(COMMANDS)}"))
        try:
            if args is not None and not isinstance(args, Mapping):
                raise CommandError("bad_args", "args must be a map")
            checked = cmd.check_args(args or {})
            run = getattr(self, f"_cmd_{command}")
            if cmd.immediate:
                return run(checked)
            with self._lock:
                state = self.state
                if cmd.target is None and state not in cmd.allowed:
                    code = "refused_while_running" if state in MOVING else "illegal_transition"
                    raise CommandError(code, f"{command} is possible in "
                                             f"{', '.join(s.value for s in State if s in cmd.allowed)} "
                                             f"(state is {state.value})")
                return run(checked)
        except ArgumentError as exc:
            raise self._refuse(command, CommandError("bad_args", str(exc))) from None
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
        return {"pong": True, "state": self.state.value, "uptime_s": self.uptime_s()}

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

    def status(self) -> dict[str, Any]:
        """A snapshot for the console (:func:`views.status_view`): the one place status is made."""
        return views.status_view(self)

    # -- preparation (command worker) --------------------------------------------------------------
    def _check_clock(self, driver: Any) -> None:
        try:
            self.loop.clock.check_driver(driver)
        except ClockMismatch as exc:
            raise ConfigError("loop.clock", str(exc)) from None

    def _emergency_valve_safe(self) -> None:
        """Valve safe and hydraulics off from the caller's thread: only when the loop cannot
        do it (the safety module's interlock action, the same the loop takes).  A loop
        process that no longer answers is killed first, so that it cannot drive the valve
        again; this side's driver then reaches the valve on its own (opened if need be)."""
        if self.isolation == "process":
            self.loop.kill()
            try:
                if not self.driver.is_open:
                    self.driver.open()
            except Exception as exc:  # noqa: BLE001 -- make_safe below still tries
                log.error("emergency_driver_open_failed", message=str(exc))
        SafetyActions(self.config.safety.interlock_action,
                      lambda ev: log.error(ev["event"], message=ev["message"])
                      ).make_safe(self.driver)
        log.warning("emergency_valve_safe", state=self.state.value)


__all__ = ["ServiceCore", "CommandError", "COMMAND_ARGS", "build_driver", "Loaded"]
