"""The fixed-rate control loop: each period read -> update -> write, in its own thread.

The cycle body while RUNNING is exactly the offline campaign's (controller.runner.run_case):
``s = driver.read(); u = ctrl.step(s.disp_m, s.acc_m_s2, s.dp_pa, ref_scale); driver.write(u)``
with the same controller objects; the supervisor looks at ``s`` and ``u`` between step and
write and only changes what is written when it trips.

How the loop waits is a policy (``loop.clock``):

* ``timer``: absolute deadlines on CLOCK_MONOTONIC (``due += period``); sleep until
  ``spin_us`` before the deadline, then busy-wait the tail.  A cycle that ends past the next
  deadline skips the missed deadlines (never a catch-up burst); the valve holds the last
  command meanwhile; ``max_consecutive_overruns`` in a row trip the interlock.
  SCHED_FIFO, CPU affinity and mlockall are applied when configured and permitted, each
  falling back with a warning event.
* ``driver``: ``driver.read`` blocks until the next hardware sample.
* ``lockstep``: simulated time, as fast as the plant allows; each read advances one period.
  Time is frozen unless the table is moving (RUNNING / STOPPING) or a post-trip recording
  is being completed, and a start re-opens the driver, so the plant starts at rest from its
  seed: a lockstep run is the campaign's run, sample for sample.

Operator commands are prepared off-loop (controllers built, motions loaded, files created)
and reach the loop as :class:`Request` objects in a ``queue.SimpleQueue``, polled
non-blocking once per cycle and applied at the cycle boundary.  The loop never logs and
never touches a file; it emits events and decimated telemetry into the core's outbox queue.

Timing telemetry lives in fixed-size ring buffers (:class:`RingStats`), nothing is
allocated per cycle for it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from controller.service.lifecycle import (MOVING, IllegalTransition, Lifecycle, State,
                                          check_command)
from controller.service.recorder import COL, N_BASE, VALVE_MODE_CODES, Recording
from controller.service.supervisor import Cause, Supervisor, Tier, cause_names
from drivers.base import Driver, DriverError, DriverTimeout

_MCL_CURRENT, _MCL_FUTURE = 1, 2

# Block columns, bound once (the cycle writes them by index).
_C_T, _C_WALL, _C_CYC, _C_DES, _C_SCALE, _C_U = (COL[n] for n in (
    "t_s", "wall_time_s", "cycle", "desired_acc_m_s2", "ref_scale", "valve_cmd_v"))
_C_D, _C_A, _C_P, _C_SEQ, _C_VALID = (COL[n] for n in ("disp_m", "acc_m_s2", "dp_pa", "seq", "valid"))
_C_STATE, _C_FLAGS, _C_LATCH, _C_VMODE, _C_HYD = (COL[n] for n in (
    "state", "safety_flags", "safety_latched", "valve_mode", "hydraulics_off"))
_C_VEL, _C_STOP, _C_PER, _C_LAT, _C_CMP = (COL[n] for n in (
    "velocity_est_m_s", "predicted_stop_m", "period_us", "wake_latency_us", "compute_us"))


class RingStats:
    """A fixed-size ring of nanosecond durations with an all-time max and count.

    :meth:`add` runs in the real-time path and allocates nothing; :meth:`summary` runs off
    it (it copies the ring) and gives p50 / p99 over the ring and the all-time max, in us.
    """

    __slots__ = ("_buf", "_i", "_n", "max_ns", "count")

    def __init__(self, size: int):
        self._buf = np.zeros(int(size), dtype=np.int64)
        self.clear()

    def clear(self) -> None:
        self._i = 0
        self._n = 0
        self.max_ns = 0
        self.count = 0

    def add(self, v_ns: int) -> None:
        i = self._i
        self._buf[i] = v_ns
        i += 1
        self._i = 0 if i == self._buf.shape[0] else i
        if self._n < self._buf.shape[0]:
            self._n += 1
        if v_ns > self.max_ns:
            self.max_ns = v_ns
        self.count += 1

    def values_ns(self) -> np.ndarray:
        return self._buf[:self._n].copy()

    def summary(self) -> dict[str, float]:
        v = self.values_ns()
        if v.size == 0:
            return {"p50_us": math.nan, "p99_us": math.nan, "max_us": math.nan, "n": 0}
        p50, p99 = np.percentile(v, [50.0, 99.0])
        return {"p50_us": float(p50) / 1e3, "p99_us": float(p99) / 1e3,
                "max_us": self.max_ns / 1e3, "n": int(self.count)}


class LoopTiming:
    """Timing of the loop: period, wake latency and compute time rings, overrun counters."""

    def __init__(self, window: int):
        self.period = RingStats(window)
        self.wake_latency = RingStats(window)
        self.compute = RingStats(window)
        self.overruns = 0
        self.consecutive_overruns = 0
        self.worst_consecutive_overruns = 0
        self.cycles = 0

    def clear(self) -> None:
        for r in (self.period, self.wake_latency, self.compute):
            r.clear()
        self.overruns = self.consecutive_overruns = self.worst_consecutive_overruns = 0
        self.cycles = 0

    def summary(self) -> dict[str, Any]:
        return {"period": self.period.summary(), "wake_latency": self.wake_latency.summary(),
                "compute": self.compute.summary(), "overruns": self.overruns,
                "consecutive_overruns": self.consecutive_overruns,
                "worst_consecutive_overruns": self.worst_consecutive_overruns,
                "cycles": self.cycles}


def apply_realtime(sched_fifo_priority: int, cpu_affinity: tuple[int, ...], mlockall: bool,
                   period_s: float) -> list[str]:
    """Real-time set-up of the calling thread; returns warnings for what was not permitted.

    Off the real-time path (called once, from the loop thread before its first cycle, since
    the scheduler policy and affinity are per thread on Linux).
    """
    warnings: list[str] = []
    if cpu_affinity:
        try:
            os.sched_setaffinity(0, set(cpu_affinity))
        except (OSError, ValueError) as exc:
            warnings.append(f"cpu_affinity {list(cpu_affinity)} not applied: {exc}")
    if sched_fifo_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sched_fifo_priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {sched_fifo_priority} not applied "
                            f"(normal scheduler kept): {exc}")
    if mlockall:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                warnings.append(f"mlockall failed: {os.strerror(err)}")
        except OSError as exc:
            warnings.append(f"mlockall unavailable: {exc}")
    # Another thread holding the GIL keeps it up to the switch interval (5 ms by default)
    # after the loop thread asks for it; a quarter period bounds that wait.
    sys.setswitchinterval(min(sys.getswitchinterval(), max(period_s / 4.0, 1e-4)))
    # Objects that exist now are never collected again: the cyclic collector then scans
    # only what the run allocates, so its pauses stay short.
    gc.freeze()
    return warnings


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


@dataclass
class Run:
    """A run prepared off-loop: a fresh controller loaded with its motion, and its recording."""

    run_id: str
    controller: Any
    desired_acc_m_s2: np.ndarray
    recording: Recording | None
    meta: dict = field(default_factory=dict)
    end_reason: str = ""
    start_cycle: int = 0
    rows: int = 0
    trips0: int = 0


@dataclass
class Swap:
    """A `load` prepared off-loop: optionally a new driver, and the supervisor for the mass."""

    supervisor: Supervisor
    driver: Driver | None = None


class ControlLoop:
    """The loop thread.  Construct, then :meth:`start`; talk to it only through :meth:`post`.

    Args:
        driver: an opened-or-not driver (opened by the loop thread).
        supervisor: the safety supervisor for the current mass.
        rate_hz, clock, ...: from ``[loop]``.
        emit: called (from the loop thread) with ``("event", dict)`` and
            ``("telemetry", tuple)`` items; must not block (the core passes a queue's put).
    """

    def __init__(self, driver: Driver, supervisor: Supervisor, *, rate_hz: int, clock: str,
                 emit: Callable[[tuple], None], spin_us: float = 100.0,
                 sched_fifo_priority: int = 0, cpu_affinity: tuple[int, ...] = (),
                 mlockall: bool = False, max_consecutive_overruns: int = 10,
                 read_timeout_s: float = 0.0, stats_window: int = 16384,
                 stop_ramp_s: float = 2.0, stop_settle_s: float = 0.25,
                 post_trip_s: float = 1.0, interlock_action: str = "hold",
                 telemetry_rate_hz: float = 50.0):
        self.driver = driver
        self.supervisor = supervisor
        self.rate_hz = int(rate_hz)
        self.period_ns = int(round(1e9 / rate_hz))
        self.clock = clock
        self.spin_ns = int(spin_us * 1e3)
        self.rt = (sched_fifo_priority, tuple(cpu_affinity), mlockall)
        self.max_consecutive_overruns = int(max_consecutive_overruns)
        if read_timeout_s:
            self.read_timeout_s = read_timeout_s
        else:
            self.read_timeout_s = (2.0 if clock == "driver" else 0.5) / rate_hz
        self.ramp_step = 1.0 / (stop_ramp_s * rate_hz)
        self.settle_cycles = int(round(stop_settle_s * rate_hz))
        self.post_trip_cycles = int(round(post_trip_s * rate_hz))
        self.interlock_action = interlock_action
        self.telemetry_period_ns = int(1e9 / telemetry_rate_hz)
        self._emit_raw = emit
        self.lifecycle = Lifecycle()
        self.timing = LoopTiming(stats_window)
        self.mailbox: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self.cycle = 0
        self.ref_scale = 1.0
        self.hydraulics_off = False
        self.run: Run | None = None
        self.last_sample: Any = None
        self.last_u = 0.0
        self.last_a_ref = 0.0
        self.rt_warnings: list[str] = []
        self.thread: threading.Thread | None = None
        self.crashed: str | None = None
        self.driver_open_error: str | None = None
        self._settle_left = 0
        self._post_trip_left = -1
        self._shutdown = False
        self._blk: np.ndarray | None = None
        self._blk_i = 0
        self._blk_t0 = 0
        self._row_i = -1
        self._finish_pending = False
        self._next_tel_ns = 0
        self._handover_ns = 0

    # -- control from other threads (off the real-time path) -------------------------------
    def start(self) -> None:
        self.thread = threading.Thread(target=self._thread_main, name="control-loop", daemon=True)
        self.thread.start()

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

    # -- the thread -----------------------------------------------------------------------
    def _thread_main(self) -> None:
        switch_interval_s = sys.getswitchinterval()
        if self.clock != "lockstep":
            self.rt_warnings = apply_realtime(*self.rt, period_s=self.period_ns / 1e9)
        for w in self.rt_warnings:
            self._emit({"event": "rt_setup_warning", "message": w})
        # A driver that cannot open (a CAN node missing at start-up, an absent DAQ card)
        # leaves the service IDLE with the reason on record: nothing moved, so there is no
        # fault to latch.  The loop idles without reading until `arm` opens the driver.
        self._try_open_driver()
        try:
            if self.clock == "timer":
                self._run_timer()
            elif self.clock == "driver":
                self._run_driver_paced()
            else:
                self._run_lockstep()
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

    def _idle_without_driver(self) -> bool:
        """While the driver is closed only requests are served (no read, no supervision)."""
        if self.driver.is_open:
            return False
        try:
            self._apply(self.mailbox.get(timeout=0.05))
        except queue.Empty:
            pass
        return True

    def _run_timer(self) -> None:
        period = self.period_ns
        spin = self.spin_ns
        mono = time.monotonic_ns
        sleep = time.sleep
        timing = self.timing
        due = mono() + period
        prev_wake = due - period
        while not self._shutdown:
            if self._idle_without_driver():
                due = mono() + period
                prev_wake = due - period
                continue
            rem = due - mono()
            if rem > spin:
                sleep((rem - spin) * 1e-9)
            while mono() < due:
                pass
            wake = mono()
            self._cycle(wake)
            end = mono()
            self._account(wake, wake - prev_wake, wake - due, end - wake)
            prev_wake = wake
            due += period
            if end > due:
                # Skip every deadline already missed: a burst of late cycles would drive the
                # valve with stale arithmetic.  The valve keeps the last command meanwhile.
                missed = (end - due) // period + 1
                due += missed * period
                self._overrun(missed)
            else:
                timing.consecutive_overruns = 0
            self._after_cycle()

    def _run_driver_paced(self) -> None:
        period = self.period_ns
        mono = time.monotonic_ns
        prev_wake = mono()
        while not self._shutdown:
            if self._idle_without_driver():
                prev_wake = mono()
                continue
            self._poll()
            sample, err = self._read()
            wake = mono()
            self._body(sample, err, wake)
            end = mono()
            per = wake - prev_wake
            self._account(wake, per, max(0, per - period), end - wake)
            prev_wake = wake
            if end - wake > period:
                self._overrun(1)
            else:
                self.timing.consecutive_overruns = 0
            self._after_cycle()

    def _run_lockstep(self) -> None:
        mono = time.monotonic_ns
        prev_wake = mono()
        while not self._shutdown:
            if not (self.lifecycle.state in MOVING or self._post_trip_left >= 0):
                # Simulated time stands still until something moves the table.
                try:
                    req = self.mailbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                self._apply(req)
                prev_wake = mono()
                continue
            wake = mono()
            self._cycle(wake)
            end = mono()
            self._account(wake, wake - prev_wake, 0, end - wake)
            prev_wake = wake
            self._after_cycle()

    # -- one cycle (real-time path) ------------------------------------------------------------
    def _cycle(self, wake_ns: int) -> None:
        self._poll()
        sample, err = self._read()
        self._body(sample, err, wake_ns)

    def _poll(self) -> None:
        mb = self.mailbox
        while not mb.empty():
            try:
                req = mb.get_nowait()
            except queue.Empty:
                return
            self._apply(req)

    def _read(self) -> tuple[Any, BaseException | None]:
        try:
            return self.driver.read(self.read_timeout_s), None
        except DriverTimeout:
            return None, None
        except Exception as exc:  # DriverIOError, or a driver bug: both are an interlock
            return None, exc

    def _body(self, s: Any, err: BaseException | None, wake_ns: int) -> None:
        self.cycle += 1
        state = self.lifecycle.state
        moving = state is State.RUNNING or state is State.STOPPING
        run = self.run
        u = 0.0
        a_ref = 0.0
        if moving:
            if s is not None:
                ctrl = run.controller
                k = ctrl.k
                scale = self.ref_scale
                des = run.desired_acc_m_s2
                a_ref = des[k] * scale if k < des.shape[0] else 0.0
                try:
                    u = ctrl.step(s.disp_m, s.acc_m_s2, s.dp_pa, scale)
                except Exception as exc:
                    err = err or exc
            else:
                # No sample this period: the valve keeps the last command (the supervisor
                # counts the stale cycles).
                u = self.last_u
                a_ref = self.last_a_ref
        sup = self.supervisor
        tier = sup.step(s, u, a_ref, moving)
        if s is not None:
            self.last_sample = s
        if err is not None:
            t_s = s.t_s if s is not None else sup.last_t_s
            tier = max(tier, sup.external(Cause.DRIVER if isinstance(err, DriverError)
                                          else Cause.LOOP_ERROR, t_s, str(err)))
        if tier is Tier.INTERLOCK:
            self._interlock(0, "")
        else:
            try:
                self.driver.write(u if moving else 0.0)
            except Exception as exc:
                if sup.external(Cause.DRIVER, sup.last_t_s, f"write failed: {exc}"):
                    self._interlock(0, "")
            if tier is Tier.PROGRAM_STOP:
                self._program_stop(",".join(cause_names(sup.latched)))
        self.last_u = u
        self.last_a_ref = a_ref
        if run is not None:
            self._record(run, s, a_ref, u, wake_ns)
            self._advance_run(run)
        if wake_ns >= self._next_tel_ns:
            self._telemetry(s, u, a_ref, wake_ns)

    def _advance_run(self, run: Run) -> None:
        state = self.lifecycle.state
        if state is State.RUNNING:
            if run.controller.done:
                # End of the motion: nothing left to ramp, settle at zero reference then hold.
                run.end_reason = run.end_reason or "completed"
                self._enter_stopping(0.0)
        elif state is State.STOPPING:
            if self.ref_scale > 0.0:
                r = self.ref_scale - self.ramp_step
                self.ref_scale = r if r > 1e-12 else 0.0
            elif self._settle_left > 0:
                self._settle_left -= 1
            else:
                self._hold_valve()
                self._transition(State.ARMED, "stop complete")
                self._finish_pending = True
        elif self._post_trip_left >= 0:
            self._post_trip_left -= 1
            if self._post_trip_left < 0:
                self._finish_pending = True

    def _record(self, run: Run, s: Any, a_ref: float, u: float, wake_ns: int) -> None:
        rec = run.recording
        if rec is None:
            run.rows += 1
            return
        blk = self._blk
        i = self._blk_i
        if i >= blk.shape[0] or wake_ns - self._blk_t0 >= self._handover_ns:
            rec.submit(blk, i)
            blk = self._blk = rec.take_block()
            i = 0
            self._blk_t0 = wake_ns
        row = blk[i]
        sup = self.supervisor
        if s is not None:
            row[_C_T] = s.t_s
            row[_C_D] = s.disp_m
            row[_C_A] = s.acc_m_s2
            row[_C_P] = s.dp_pa
            row[_C_SEQ] = s.seq
            row[_C_VALID] = s.valid
        else:
            row[_C_T] = math.nan
            row[_C_D] = row[_C_A] = row[_C_P] = math.nan
            row[_C_SEQ] = -1
            row[_C_VALID] = 0
        row[_C_WALL] = wake_ns * 1e-9
        row[_C_CYC] = run.rows
        row[_C_DES] = a_ref
        row[_C_SCALE] = self.ref_scale
        row[_C_U] = u
        row[_C_STATE] = _STATE_CODE[self.lifecycle.state]
        row[_C_FLAGS] = sup.flags
        row[_C_LATCH] = sup.latched
        row[_C_VMODE] = VALVE_MODE_CODES[self.driver.mode.value]
        row[_C_HYD] = self.hydraulics_off
        row[_C_VEL] = sup.velocity_m_s
        row[_C_STOP] = sup.predicted_stop_m
        row[_C_PER] = row[_C_LAT] = row[_C_CMP] = 0.0
        run.controller.signals_into(row[N_BASE:])
        self._row_i = i
        self._blk_i = i + 1
        run.rows += 1

    def _account(self, wake: int, period_ns: int, latency_ns: int, compute_ns: int) -> None:
        t = self.timing
        t.cycles += 1
        t.period.add(period_ns)
        t.wake_latency.add(latency_ns)
        t.compute.add(compute_ns)
        if self._row_i >= 0:
            row = self._blk[self._row_i]
            row[_C_PER] = period_ns * 1e-3
            row[_C_LAT] = latency_ns * 1e-3
            row[_C_CMP] = compute_ns * 1e-3
            self._row_i = -1

    def _overrun(self, missed: int) -> None:
        t = self.timing
        t.overruns += missed
        t.consecutive_overruns += 1
        if t.consecutive_overruns > t.worst_consecutive_overruns:
            t.worst_consecutive_overruns = t.consecutive_overruns
        if t.consecutive_overruns >= self.max_consecutive_overruns:
            sup = self.supervisor
            if sup.external(Cause.OVERRUN, sup.last_t_s,
                            f"{t.consecutive_overruns} consecutive overruns",
                            consecutive=t.consecutive_overruns) is Tier.INTERLOCK:
                self._interlock(0, "")

    def _after_cycle(self) -> None:
        if self._finish_pending:
            self._finish_pending = False
            self._finish_run()

    def _telemetry(self, s: Any, u: float, a_ref: float, wake_ns: int) -> None:
        # Decimated in wall time, so lockstep (faster than real time) cannot flood a console.
        nxt = self._next_tel_ns + self.telemetry_period_ns
        self._next_tel_ns = nxt if nxt > wake_ns else wake_ns + self.telemetry_period_ns
        run = self.run
        sup = self.supervisor
        if s is not None:
            t_s, d, a, p = s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa
        else:
            t_s = d = a = p = math.nan
        self._emit_raw(("telemetry", (
            t_s, self.lifecycle.state.value, d, a, p, u, a_ref, self.ref_scale,
            sup.flags, sup.latched, sup.velocity_m_s,
            run.controller.k if run is not None else 0,
            run.controller.n_samples if run is not None else 0,
            self.timing.overruns, self.cycle,
            run.controller.signals() if run is not None else None)))

    # -- state changes (loop thread, at cycle boundaries) -----------------------------------
    def _emit(self, event: dict) -> None:
        event.setdefault("cycle", self.cycle)
        s = self.last_sample
        event.setdefault("t_s", s.t_s if s is not None else 0.0)
        self._emit_raw(("event", event))
        run = self.run
        if run is not None and run.recording is not None:
            run.recording.event(event)

    def _transition(self, to: State, why: str, **extra: Any) -> None:
        prev = self.lifecycle.transition(to)
        self._emit({"event": "state_changed", "from": prev.value, "to": to.value, "why": why,
                    **extra})

    def _hold_valve(self) -> None:
        try:
            self.driver.hold()
        except Exception as exc:
            self._emit({"event": "valve_hold_failed", "message": str(exc)})

    def _safe_valve(self) -> None:
        """Valve to the interlock position; if HOLD fails, try DISABLED."""
        drv = self.driver
        try:
            if self.interlock_action == "disable":
                drv.disable()
            else:
                drv.hold()
        except Exception as exc:
            self._emit({"event": "valve_hold_failed", "message": str(exc)})
            try:
                drv.disable()
            except Exception:
                pass
        self.hydraulics_off = True
        hpu = getattr(drv, "set_hydraulics", None)
        if callable(hpu):
            try:
                hpu(False)
            except Exception as exc:
                self._emit({"event": "hydraulics_off_failed", "message": str(exc)})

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

    _trips_reported = 0

    def _program_stop(self, fallback: str = "") -> None:
        causes = self._report_trips("program_stop") or fallback
        if self.lifecycle.state is State.RUNNING:
            reason = "program_stop:" + causes
            if self.run is not None:
                self.run.end_reason = reason
            self._enter_stopping(self.ref_scale, reason)

    def _enter_stopping(self, from_scale: float, why: str = "end of motion") -> None:
        self.ref_scale = from_scale
        self._settle_left = self.settle_cycles
        self._transition(State.STOPPING, why)

    def _begin_run(self, run: Run) -> None:
        if self.clock == "lockstep":
            # The campaign starts from a fresh driver: plant at rest, noise from its seed.
            self.driver.close()
            self.driver.open()
            self.supervisor.reset()
            self.last_sample = None
        self.supervisor.begin_moving()
        self.driver.enable()
        self.run = run
        run.trips0 = len(self.supervisor.trips)
        run.start_cycle = self.cycle
        self.ref_scale = 1.0
        self._post_trip_left = -1
        self._row_i = -1
        if run.recording is not None:
            self._blk = run.recording.take_block()
            self._blk_i = 0
            self._blk_t0 = time.monotonic_ns()
            self._handover_ns = int(run.recording.handover_s * 1e9)
        self._transition(State.RUNNING, "start", run_id=run.run_id)
        self._emit({"event": "run_started", "run_id": run.run_id, **run.meta})

    def _finish_run(self) -> None:
        run = self.run
        if run is None:
            return
        if run.recording is not None and self._blk is not None:
            run.recording.submit(self._blk, self._blk_i)
            self._blk = None
            self._blk_i = 0
        ev = {"event": "run_ended", "run_id": run.run_id, "end_reason": run.end_reason or "ended",
              "n_samples": run.rows, "cycle": self.cycle,
              "t_s": self.last_sample.t_s if self.last_sample is not None else 0.0,
              "recording": str(run.recording.path) if run.recording else None,
              "trips": [t.as_dict() for t in self.supervisor.trips[run.trips0:]]}
        if run.recording is not None:
            run.recording.event(ev)
        self.run = None
        self._post_trip_left = -1
        # The core closes the file, then publishes the event: a console that opens the
        # recording on run_ended finds it complete.
        self._emit_raw(("run_closed", run, ev))

    def _abandon_run(self, reason: str) -> None:
        run = self.run
        if run is not None:
            run.end_reason = run.end_reason or reason
            self._finish_run()

    # -- requests ----------------------------------------------------------------------------
    def _apply(self, req: Request) -> None:
        try:
            req.result = self._dispatch(req)
        except (Refused, IllegalTransition) as exc:
            req.error = exc
        except Exception as exc:  # a bad request must never stop the loop
            req.error = Refused("internal_error", f"{type(exc).__name__}: {exc}")
        finally:
            req.done.set()

    def _dispatch(self, req: Request) -> Any:
        op = req.op
        state = self.lifecycle.state
        if op in ("arm", "disarm", "start", "stop", "reset"):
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
            self.supervisor = swap.supervisor
            self._trips_reported = 0
        elif op == "start":
            self._begin_run(req.payload)
        elif op == "stop":
            if self.run is not None:
                self.run.end_reason = "stopped"
            self._enter_stopping(self.ref_scale, "operator stop")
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
            self.hydraulics_off = False
            hpu = getattr(self.driver, "set_hydraulics", None)
            if callable(hpu):
                hpu(True)
            self.driver.disable()
            self._transition(State.IDLE, "operator reset")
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

    def _check_cause_gone(self) -> None:
        sup = self.supervisor
        if self.clock == "lockstep":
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

    def _close_driver(self) -> None:
        try:
            self.driver.disable()
            self.driver.close()
        except Exception:
            pass


_STATE_CODE = {s: s.code for s in State}

__all__ = ["ControlLoop", "LoopTiming", "RingStats", "Request", "Refused", "Run", "Swap",
           "apply_realtime"]
