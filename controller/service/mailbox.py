"""Operator requests to the control loop, how the loop applies them, and the runs they start.

Commands are prepared off-loop (controllers built, motions loaded, files created) and reach
the loop as :class:`Request` objects in a ``queue.SimpleQueue``, polled non-blocking once
per cycle and applied at the cycle boundary by :class:`RequestHandling` (a part of
:class:`controller.service.loop.ControlLoop`).  The reply is the Request's ``result`` or
``error``; the caller waits on it.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.recentre import recentre_for
from controller.service import loop_status
from controller.service.cycle import compiled_controller
from controller.service.lifecycle import (MOVING, IllegalTransition, State, check_command,
                                          command_transitions)
from controller.service.supervisor import Cause, Supervisor, cause_names
from drivers.base import Driver


class Request:
    """One operator command handed to the loop; the loop sets ``result`` or ``error``."""

    __slots__ = ("op", "payload", "done", "result", "error", "cycle_posted")

    def __init__(self, op: str, payload: Any = None, cycle_posted: int = 0):
        self.op = op
        self.payload = payload
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None
        self.cycle_posted = cycle_posted

    def wait(self, timeout_s: float) -> Any:
        """Block until the loop applied the request; re-raise its error."""
        if not self.done.wait(timeout_s):
            raise TimeoutError(f"the control loop did not take {self.op!r} within {timeout_s} s")
        if self.error is not None:
            raise self.error
        return self.result


class Refused(Exception):
    """The loop refused a request without changing anything (code, message)."""

    def __init__(self, code: str, message: str):
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class RecordingTicket:
    """The loop's handle on a run's recording: its rows go into the shared ring tagged with
    ``serial``; the file itself (:class:`~controller.service.recorder.Recording`) stays with
    the service's dispatcher, which may be in another process."""

    path: Path
    serial: int


@dataclass
class Run:
    """A run prepared off-loop: a fresh controller loaded with its motion, and its recording.

    ``serial`` numbers the runs of the service (telemetry frames and recording rows carry it).
    """

    run_id: str
    controller: Any
    desired_acc_m_s2: np.ndarray
    recording: RecordingTicket | None
    meta: dict = field(default_factory=dict)
    serial: int = 0
    #: The controller steps as the compiled cycle does (controller.service.cycle).
    compiled: bool = False
    end_reason: str = ""
    start_cycle: int = 0
    rows: int = 0
    trips0: int = 0


@dataclass
class Swap:
    """A `load` prepared off-loop: optionally a new driver, and the supervisor for the mass."""

    supervisor: Supervisor
    driver: Driver | None = None


class RequestHandling:
    """The loop's side of the mailbox (mixed into ControlLoop; runs in the loop thread)."""

    def _poll(self) -> None:
        mb = self.mailbox
        while not mb.empty():
            try:
                req = mb.get_nowait()
            except queue.Empty:
                return
            self._apply(req)

    def _serve_requests(self, timeout_s: float) -> None:
        """While no cycle runs (driver closed, simulated time frozen): wait for a request."""
        try:
            self._apply(self.mailbox.get(timeout=timeout_s))
        except queue.Empty:
            pass

    def _apply(self, req: Request) -> None:
        try:
            req.result = self._dispatch(req)
        except (Refused, IllegalTransition) as exc:
            req.error = exc
        except Exception as exc:  # a bad request must never stop the loop
            req.error = Refused("internal_error", f"{type(exc).__name__}: {exc}")
        finally:
            loop_status.publish(self.status_block, self)
            req.done.set()

    def _dispatch(self, req: Request) -> Any:
        op = req.op
        state = self.lifecycle.state
        if op in command_transitions():  # the operator commands that move the lifecycle
            check_command(state, op)
        if op == "arm":
            if not self._try_open_driver():
                raise Refused("driver_unavailable", f"cannot arm: {self.driver_open_error}")
            self.driver.hold()
            self._transition(State.ARMED, "arm")
        elif op == "disarm":
            self.driver.disable()
            self._transition(State.IDLE, "disarm")
        elif op == "load":
            if state not in (State.IDLE, State.ARMED):
                raise Refused("refused_while_running", f"cannot load in {state.value}")
            swap: Swap = req.payload
            if swap.driver is not None and swap.driver is not self.driver:
                old = self.driver
                old.disable()
                old.close()
                swap.driver.open()
                if state is State.ARMED:
                    swap.driver.hold()
                self.driver = swap.driver
                rc = self.ramp.recentre
                if rc is not None:  # the return to centre uses the new rig's valve and piston
                    self.ramp.recentre = recentre_for(swap.driver, rc.dt_s, rc.params)
            self.supervisor = swap.supervisor
            self._trips_reported = 0
        elif op == "start":
            self._begin_run(req.payload)
        elif op == "stop":
            if self.run is not None:
                self.run.end_reason = "stopped"
            self._enter_stopping(self.ref_scale, "operator stop", recentre=True)
        elif op == "abort":
            sup = self.supervisor
            sup.external(Cause.OPERATOR_ABORT, sup.last_t_s, "operator abort",
                         posted_cycle=req.cycle_posted, applied_cycle=self.cycle)
            self._interlock(0, "")
            return {"state": self.lifecycle.state.value, "posted_cycle": req.cycle_posted,
                    "applied_cycle": self.cycle, "valve_mode": self.driver.mode.value}
        elif op == "heartbeat_lost":
            if state is State.RUNNING:
                sup = self.supervisor
                sup.external(Cause.HEARTBEAT, sup.last_t_s, req.payload or "operator silent")
                self._program_stop("heartbeat")
        elif op == "reset":
            if self.run is not None:
                raise Refused("refused_while_running", "the faulted run's recording is still "
                              "being completed; retry in a moment")
            self._check_cause_gone()
            self.supervisor.acknowledge()
            self._trips_reported = len(self.supervisor.trips)
            self.safety.restore(self.driver)
            self.hydraulics_off = False
            self._transition(State.IDLE, "operator reset")
        elif op == "snapshot":
            return loop_status.snapshot(self)
        elif op == "clear_timing":
            self.timing.clear()
        elif op == "shutdown":
            self._shutdown = True
            if state in MOVING:
                self._interlock(Cause.OPERATOR_ABORT, "service shutdown")
            if self.run is not None:
                self.run.end_reason = "service_shutdown"
            self._abandon_run("service_shutdown")
        else:
            raise Refused("unknown_command", f"unknown loop request {op!r}")
        return {"state": self.lifecycle.state.value}

    # -- runs: started by a request, ended by the cycle or by a request ---------------------
    def _begin_run(self, run: Run) -> None:
        if self.clock.simulated:
            # The campaign starts from a fresh driver: plant at rest, noise from its seed.
            self.driver.close()
            self.driver.open()
            self.supervisor.reset()
            self.last_sample = None
        run.compiled = self.compiled_cycle and compiled_controller(run.controller)
        self.supervisor.begin_moving()
        self.driver.enable()
        self.run = run
        self._runs += 1
        self.telemetry.new_run(run.serial, tuple(run.controller.SIGNALS))
        run.trips0 = len(self.supervisor.trips)
        run.start_cycle = self.cycle
        self.ramp.reset()
        self._post_trip_left = -1
        if run.recording is not None:
            self.rows.begin(run.serial)
        self._transition(State.RUNNING, "start", run_id=run.run_id)
        self._emit({"event": "run_started", "run_id": run.run_id, **run.meta})

    def _finish_run(self) -> None:
        run = self.run
        if run is None:
            return
        if self.rows.active and not self.rows.finish():
            run.end_reason = (run.end_reason or "ended") + ",recording_rows_lost"
        ev = {"event": "run_ended", "run_id": run.run_id, "end_reason": run.end_reason or "ended",
              "n_samples": run.rows, "cycle": self.cycle,
              "t_s": self.last_sample.t_s if self.last_sample is not None else 0.0,
              "recording": str(run.recording.path) if run.recording else None,
              "trips": [t.as_dict() for t in self.supervisor.trips[run.trips0:]]}
        self.run = None
        self._post_trip_left = -1
        loop_status.publish(self.status_block, self)
        # The dispatcher writes the event and closes the file, then publishes the event: a
        # console that opens the recording on run_ended finds it complete.
        self._emit_raw(("run_closed", run.serial, ev))

    def _abandon_run(self, reason: str) -> None:
        run = self.run
        if run is not None:
            run.end_reason = run.end_reason or reason
            self._finish_run()

    def _check_cause_gone(self) -> None:
        sup = self.supervisor
        if self.clock.simulated:
            # Simulated time is frozen in FAULT: restart the simulated plant (the equivalent of
            # the rig being made safe) and judge its first sample.
            self.driver.close()
            self.driver.open()
            sup.reset()
            sample, err = self._read()
            if err is not None:
                raise Refused("cause_present", f"driver still failing: {err}")
            sup.step(sample, 0.0, 0.0, False)
        blocking = sup.blocking_causes()
        if blocking:
            raise Refused("cause_present", "cannot reset, still present: "
                          + ", ".join(cause_names(blocking)))

    def _fail_pending(self, why: str) -> None:
        while True:
            try:
                req = self.mailbox.get_nowait()
            except queue.Empty:
                return
            req.error = Refused("loop_dead", why)
            req.done.set()


__all__ = ["Request", "Refused", "Run", "Swap", "RequestHandling"]
