"""The fixed-rate control loop: each period read -> update -> judge -> write, in its own thread.

The cycle body while RUNNING is exactly the offline campaign's (controller.runner.run_case):
``s = driver.read(); u = ctrl.step(s.disp_m, s.acc_m_s2, s.dp_pa, ref_scale); driver.write(u)``
with the same controller objects.  The supervisor judges ``s`` and ``u`` between step and
write, and on an interlock ``u`` is never written: the safety module's actions put the valve
safe instead (:mod:`controller.service.supervisor`).

How the loop waits is a clock policy object (:mod:`controller.service.clocks`: timer,
driver-paced, lockstep); the body below is the same for all three.

Operator commands reach the loop as :class:`~controller.service.mailbox.Request` objects,
applied at the cycle boundary; runs begin and end there too (:mod:`controller.service.mailbox`).  The loop never logs and
never touches a file: it emits events through ``emit``, and everything per cycle goes into
shared memory without a lock: typed telemetry frames and recording rows into single-producer
rings (:mod:`controller.service.telemetry`, :mod:`controller.service.recording_rows`), timing
into fixed-size rings (:mod:`controller.service.timing`), and its figures into a seqlocked
block (:mod:`controller.service.loop_status`).  So the loop can run in a thread of the
service or in a process of its own (:mod:`controller.service.loop_process`) unchanged.
"""

from __future__ import annotations

import queue
import sys

import numpy as np
import threading
import time
from typing import Any, Callable

from controller.recentre import recentre_for
from controller.service.clocks import ClockPolicy, make_clock
from controller.service.clocks.realtime import apply_realtime
from controller.service import loop_status
from controller.service.lifecycle import MOVING, Lifecycle, State
from controller.service.mailbox import Refused, Request, RequestHandling, Run, Swap
from controller.service.warm_paths import warm_loop
from controller.service.cycle_body import CycleBody
from controller.service.recording_rows import SLOT_WIDTH, RowWriter
from controller.service.stall_probe import probe_from_env
from controller.service.rings import SpscRing
from controller.service.supervisor import (Cause, SafetyActions, StopRamp, Supervisor, Tier,
                                           cause_names)
from controller.service.telemetry import TelemetryChannel
from controller.service.timing import LoopTiming, RingStats
from drivers.base import Driver, DriverError

#: Seconds of recording rows the shared ring holds before the loop has to stop a run.
RECORD_RING_S = 8.0


class ControlLoop(RequestHandling, CycleBody):
    """The loop thread.  Construct, then :meth:`start`; talk to it only through :meth:`post`.

    Args:
        driver: an opened-or-not driver (opened by the loop thread).
        supervisor: the safety supervisor for the current mass.
        rate_hz, clock, ...: from ``[loop]``; ``clock`` is a policy name or object.
        emit: called (from the loop thread) with ``("event", dict, run_serial)`` and
            ``("run_closed", run_serial, event)`` items; must not block (the core passes a
            queue's put, or the loop process's pipe).  Telemetry, recording rows, timing and
            the status block are read from shared memory instead.
    """

    def __init__(self, driver: Driver, supervisor: Supervisor, *, rate_hz: int,
                 clock: str | ClockPolicy, emit: Callable[[tuple], None],
                 spin_us: float = 100.0, sched_fifo_priority: int = 0,
                 cpu_affinity: tuple[int, ...] = (), mlockall: bool = False,
                 max_consecutive_overruns: int = 10, read_timeout_s: float = 0.0,
                 stats_window: int = 16384, stop_ramp_s: float = 2.0,
                 stop_settle_s: float = 0.25, post_trip_s: float = 1.0,
                 interlock_action: str = "hold", telemetry_rate_hz: float = 50.0,
                 compiled_cycle: bool = True):
        self.driver = driver
        self.supervisor = supervisor
        #: Ordinary run cycles take the compiled path (controller.service.cycle); False runs
        #: every cycle through the Python body (the reference it is compared with).
        self.compiled_cycle = compiled_cycle
        self.rate_hz = int(rate_hz)
        self.clock = clock if isinstance(clock, ClockPolicy) else make_clock(clock, rate_hz, spin_us)
        self.rt = (sched_fifo_priority, tuple(cpu_affinity), mlockall)
        self.max_consecutive_overruns = int(max_consecutive_overruns)
        self.read_timeout_s = read_timeout_s or self.clock.default_read_timeout_s()
        # The return to centre after a run (end of motion, operator stop): the offline
        # runner's object, built here off the real-time path.
        self.ramp = StopRamp(stop_ramp_s, stop_settle_s, rate_hz,
                             recentre_for(driver, 1.0 / self.rate_hz))
        self.post_trip_cycles = int(round(post_trip_s * rate_hz))
        self.safety = SafetyActions(interlock_action, self._emit)
        self.telemetry_period_ns = int(1e9 / telemetry_rate_hz)
        self.telemetry = TelemetryChannel()
        self._emit_raw = emit
        self.lifecycle = Lifecycle()
        self.timing = LoopTiming(stats_window)
        self.status_block = loop_status.new_block()
        self.mailbox: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self.record_ring = SpscRing(max(4096, int(RECORD_RING_S * self.rate_hz)), SLOT_WIDTH)
        self.rows = RowWriter(self.record_ring,
                              wait_for_writer_s=60.0 if self.clock.simulated else 0.0)
        self._scratch_row = np.empty(SLOT_WIDTH)
        warm_loop(supervisor, driver)  # nothing compiles or loads inside a cycle
        self.cycle = 0
        self.hydraulics_off = False
        self.run: Run | None = None
        self.last_sample: Any = None
        self.last_u = 0.0
        self.last_a_ref = 0.0
        self.rt_warnings: list[str] = []
        self.thread: threading.Thread | None = None
        self.crashed: str | None = None
        self.driver_open_error: str | None = None
        self._runs = 0
        self._trips_reported = 0
        self._post_trip_left = -1
        self._shutdown = False
        self._finish_pending = False
        self._next_tel_ns = 0
        #: Opt-in diagnosis of slow cycles (None unless the environment asks for it).
        self.stall_probe = probe_from_env()

    # -- control from other threads (off the real-time path) -------------------------------
    def start(self) -> None:
        self.thread = threading.Thread(target=self._thread_main, name="control-loop", daemon=True)
        self.thread.start()

    def join(self, timeout_s: float) -> None:
        if self.thread is not None:
            self.thread.join(timeout_s)

    def post(self, op: str, payload: Any = None) -> Request:
        """Queue a request for the next cycle boundary; wait on the returned Request."""
        req = Request(op, payload, self.cycle)
        self.mailbox.put(req)
        return req

    @property
    def state(self) -> State:
        return self.lifecycle.state

    @property
    def alive(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    @property
    def ref_scale(self) -> float:
        return self.ramp.ref_scale

    def snapshot(self) -> dict[str, Any]:
        """Trips, driver health, warnings (:func:`loop_status.snapshot`), from any thread."""
        return loop_status.snapshot(self)

    # -- the thread -----------------------------------------------------------------------
    def _thread_main(self) -> None:
        switch_interval_s = sys.getswitchinterval()
        if self.clock.realtime:
            self.rt_warnings = apply_realtime(*self.rt, period_s=self.clock.period_ns / 1e9)
        for w in self.rt_warnings:
            self._emit({"event": "rt_setup_warning", "message": w})
        # A driver that cannot open (a CAN node missing at start-up, an absent DAQ card)
        # leaves the service IDLE with the reason on record: nothing moved, so there is no
        # fault to latch.  The loop idles without reading until `arm` opens the driver.
        self._try_open_driver()
        try:
            self._run_cycles()
        except BaseException as exc:  # the last line of defence: valve safe, then report
            self.crashed = f"{type(exc).__name__}: {exc}"
            self._safe_valve()
            self._emit({"event": "loop_crashed", "message": self.crashed})
            self._abandon_run("loop_crashed")
            self._fail_pending(self.crashed)
            raise
        finally:
            self._close_driver()
            sys.setswitchinterval(switch_interval_s)
            if self.stall_probe is not None:
                self.stall_probe.write()

    def _try_open_driver(self) -> bool:
        """Open the driver if it is closed; on failure keep the reason and say so once."""
        if self.driver.is_open:
            return True
        try:
            self.driver.open()
        except DriverError as exc:
            msg = str(exc)
            if msg != self.driver_open_error:
                self._emit({"event": "driver_open_failed", "message": msg})
            self.driver_open_error = msg
            return False
        self.driver_open_error = None
        return True

    def _run_cycles(self) -> None:
        clock = self.clock
        timing = self.timing
        mono = time.monotonic_ns
        probe = self.stall_probe
        clock.restart()
        while not self._shutdown:
            if not self.driver.is_open:
                # While the driver is closed only requests are served (no read, no checks).
                self._serve_requests(0.05)
                clock.restart()
                continue
            if not clock.ticking(self.lifecycle.state in MOVING or self._post_trip_left >= 0):
                self._serve_requests(0.1)  # simulated time stands still
                clock.restart()
                continue
            wake = clock.wait()
            if probe is not None:
                probe.begin(self.cycle + 1, clock.period_ns, self.lifecycle.state.value)
            self._poll()
            r0 = mono()
            sample, err = self._read()
            read_ns = mono() - r0
            if probe is not None:
                probe.read_done()
            wake = clock.sampled(wake)
            run = self.run
            if (err is None and sample is not None and run is not None and run.compiled
                    and self.lifecycle.state in MOVING and not self.ramp.recentring):
                self._compiled_body(run, sample, wake)
            else:
                self._body(sample, err, wake)
            end = mono()
            if probe is not None:
                probe.end(self.cycle, wake, r0, end, self.lifecycle.state.value)
            self._account(wake - clock.prev_wake_ns, clock.latency_ns(wake), end - wake,
                          0 if clock.paced_by_read else read_ns)
            missed = clock.finish(wake, end)
            if missed:
                self._overrun(missed)
            else:
                timing.on_time()
            if self._finish_pending:
                self._finish_pending = False
                self._finish_run()

    def _account(self, period_ns: int, latency_ns: int, compute_ns: int, read_ns: int) -> None:
        self.timing.account(period_ns, latency_ns, compute_ns, read_ns)
        self.rows.timing(period_ns, latency_ns, compute_ns)

    def _overrun(self, missed: int) -> None:
        streak = self.timing.missed(missed)
        if streak >= self.max_consecutive_overruns:
            sup = self.supervisor
            if sup.external(Cause.OVERRUN, sup.last_t_s, f"{streak} consecutive overruns",
                            consecutive=streak) is Tier.INTERLOCK:
                self._interlock(0, "")

    # -- state changes (loop thread, at cycle boundaries) -----------------------------------
    def _emit(self, event: dict) -> None:
        event.setdefault("cycle", self.cycle)
        s = self.last_sample
        event.setdefault("t_s", s.t_s if s is not None else 0.0)
        run = self.run
        self._emit_raw(("event", event, run.serial if run is not None else 0))

    def _transition(self, to: State, why: str, **extra: Any) -> None:
        prev = self.lifecycle.transition(to)
        loop_status.publish(self.status_block, self)
        self._emit({"event": "state_changed", "from": prev.value, "to": to.value, "why": why,
                    **extra})

    def _safe_valve(self) -> None:
        self.hydraulics_off = True
        self.safety.make_safe(self.driver)

    def _report_trips(self, tier: str) -> str:
        """Emit the trips not yet reported; returns the causes of those of ``tier``, first
        first (the reason a run ends with)."""
        sup = self.supervisor
        new = sup.trips[self._trips_reported:]
        for trip in new:
            self._emit({"event": "safety_trip", **trip.as_dict()})
        self._trips_reported = len(sup.trips)
        return ",".join(t.cause for t in new if t.tier == tier)

    def _interlock(self, cause: int, message: str) -> None:
        """Valve safe within this period, then FAULT.  ``cause`` nonzero: an external trip."""
        sup = self.supervisor
        if cause:
            sup.external(Cause(cause), sup.last_t_s, message)
        self._safe_valve()
        causes = self._report_trips("interlock") or ",".join(cause_names(sup.latched))
        if self.lifecycle.state is not State.FAULT:
            self._transition(State.FAULT, "interlock: " + causes, causes=causes.split(","))
            run = self.run
            if run is not None and self._post_trip_left < 0:
                run.end_reason = "interlock:" + causes
                self._post_trip_left = self.post_trip_cycles

    def _program_stop(self, fallback: str = "") -> None:
        causes = self._report_trips("program_stop") or fallback
        if self.lifecycle.state is State.RUNNING:
            reason = "program_stop:" + causes
            if self.run is not None:
                self.run.end_reason = reason
            self._enter_stopping(self.ramp.ref_scale, reason)

    def _enter_stopping(self, from_scale: float, why: str = "end of motion",
                        recentre: bool = False) -> None:
        """Ramp the reference down from ``from_scale``, settle, then hold; with
        ``recentre`` (end of motion, operator stop, not a safety program stop) the table
        is brought back to centre before the hold (:class:`StopRamp`)."""
        s = self.last_sample
        self.ramp.begin(from_scale, recentre, s.disp_m if s is not None else 0.0)
        self._transition(State.STOPPING, why)

    def _close_driver(self) -> None:
        try:
            self.driver.disable()
            self.driver.close()
        except Exception:
            pass


__all__ = ["ControlLoop", "LoopTiming", "RingStats", "Request", "Refused", "Run", "Swap",
           "apply_realtime"]
