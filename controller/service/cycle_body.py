"""One cycle of the control loop: read, step, judge, act, record (a part of ControlLoop).

:meth:`CycleBody._body` is the cycle in Python, for every state and case: it reads the
sample, steps the controller or the return to centre, lets the supervisor judge the sample
and the command before anything is written, acts on the verdict (:meth:`_act`: an interlock
never writes the command), then records the row and advances the run.
:meth:`CycleBody._compiled_body` is the same cycle for the ordinary case of a run, with the
step, the checks and the row in one compiled call (:mod:`controller.service.cycle`).

Real-time path throughout (the loop's thread, in its own process or the service's).
"""

from __future__ import annotations

from typing import Any

from controller.service import loop_status
from controller.service.cycle import patch_row, running_cycle
from controller.service.lifecycle import State
from controller.service.mailbox import Run
from controller.service.recorder import VALVE_MODE_CODES
from controller.service.supervisor import Cause, Tier, cause_names
from controller.service.telemetry import write_frame
from drivers.base import DriverError, DriverTimeout


class CycleBody:
    """Mixed into :class:`~controller.service.loop.ControlLoop` (uses its attributes)."""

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
            if s is not None and self.ramp.recentring:
                # Returning to centre: the Recentre commands the valve, the reference is 0.
                u = self.ramp.recentre.step(s.disp_m)
            elif s is not None:
                ctrl = run.controller
                k = ctrl.k
                scale = self.ramp.ref_scale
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
        # Judge this cycle's sample and command before anything is written.
        sup = self.supervisor
        tier = sup.step(s, u, a_ref, moving)
        if s is not None:
            self.last_sample = s
        if err is not None:
            t_s = s.t_s if s is not None else sup.last_t_s
            tier = max(tier, sup.external(Cause.DRIVER if isinstance(err, DriverError)
                                          else Cause.LOOP_ERROR, t_s, str(err)))
        self._act(tier, u if moving else 0.0)
        self.last_u = u
        self.last_a_ref = a_ref
        if run is not None:
            self._record(run, s, a_ref, u, wake_ns)
            self._advance_run(run)
        if wake_ns >= self._next_tel_ns:
            self._telemetry(s, u, a_ref, wake_ns)

    def _compiled_body(self, run: Run, s: Any, wake_ns: int) -> None:
        """:meth:`_body` for the ordinary cycle of a run: the controller step, the checks and
        the recording row in one compiled call (:mod:`controller.service.cycle`); then the
        same write, safety actions and bookkeeping as :meth:`_body`."""
        self.cycle += 1
        ctrl = run.controller
        sup = self.supervisor
        rows = self.rows
        record = rows.active
        row = rows.claim_row() if record else self._scratch_row
        state_code = self.lifecycle.state.code
        latched = sup.latched
        u, a_ref, flags = running_cycle(
            ctrl._s, ctrl._c, ctrl._desired, ctrl.k, ctrl.preview_samples, self.ramp.ref_scale,
            s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.seq, s.valid, sup.kernel_state, sup._lim,
            sup._disp_ring, latched, row, record, run.serial, wake_ns * 1e-9, run.rows,
            state_code, VALVE_MODE_CODES[self.driver.mode.value], self.hydraulics_off)
        ctrl.k += 1
        tier = sup.judged(flags, s, u, a_ref)
        self.last_sample = s
        self._act(tier, u)
        self.last_u = u
        self.last_a_ref = a_ref
        if record:
            if sup.latched != latched or self.lifecycle.state.code != state_code:
                patch_row(row, self.lifecycle.state.code, sup.latched,
                          VALVE_MODE_CODES[self.driver.mode.value], self.hydraulics_off)
            rows.filled(row)
            self._check_backlog()
        run.rows += 1
        self._advance_run(run)
        if wake_ns >= self._next_tel_ns:
            self._telemetry(s, u, a_ref, wake_ns)

    def _act(self, tier: Tier, u: float) -> None:
        """The cycle's verdict: an interlock puts the valve safe and ``u`` is never written;
        otherwise ``u`` goes out, then a program stop begins its ramp."""
        sup = self.supervisor
        if tier is Tier.INTERLOCK:
            self._interlock(0, "")
            return
        try:
            self.driver.write(u)
        except Exception as exc:
            if sup.external(Cause.DRIVER, sup.last_t_s, f"write failed: {exc}"):
                self._interlock(0, "")
        if tier is Tier.PROGRAM_STOP:
            self._program_stop(",".join(cause_names(sup.latched)))

    def _check_backlog(self) -> None:
        rows = self.rows
        if rows.backlog:
            rows.backlog = False
            sup = self.supervisor
            if sup.external(Cause.RECORDER, sup.last_t_s, "recording reader a whole ring "
                            "behind (no row lost)", ring_rows=rows.ring.capacity):
                self._program_stop("recorder")

    def _record(self, run: Run, s: Any, a_ref: float, u: float, wake_ns: int) -> None:
        rows = self.rows
        if rows.active:
            rows.write(s, wake_ns, run.rows, a_ref, self.ramp.ref_scale, u,
                       self.lifecycle.state.code, self.supervisor, self.driver.mode.value,
                       self.hydraulics_off, run.controller)
            self._check_backlog()
        run.rows += 1

    def _advance_run(self, run: Run) -> None:
        state = self.lifecycle.state
        if state is State.RUNNING:
            if run.controller.done:
                # End of the motion: nothing left to ramp; back to centre, then hold.
                run.end_reason = run.end_reason or "completed"
                self._enter_stopping(0.0, recentre=True)
        elif state is State.STOPPING:
            s = self.last_sample
            if self.ramp.step(s.disp_m if s is not None else 0.0):
                self.safety.hold(self.driver)
                self._transition(State.ARMED, "stop complete")
                self._finish_pending = True
        elif self._post_trip_left >= 0:
            self._post_trip_left -= 1
            if self._post_trip_left < 0:
                self._finish_pending = True

    def _telemetry(self, s: Any, u: float, a_ref: float, wake_ns: int) -> None:
        # Decimated in wall time, so lockstep (faster than real time) cannot flood a console.
        nxt = self._next_tel_ns + self.telemetry_period_ns
        self._next_tel_ns = nxt if nxt > wake_ns else wake_ns + self.telemetry_period_ns
        run = self.run
        sup = self.supervisor
        nan = float("nan")
        t_s, d, a, p = (s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa) if s is not None else (nan,) * 4
        write_frame(self.telemetry, t_s, self.lifecycle.state.code, d, a, p, u, a_ref,
                    self.ramp.ref_scale, sup.flags, sup.latched, sup.velocity_m_s,
                    self.timing.overruns, self.cycle,
                    run.controller if run is not None else None,
                    run.serial if run is not None else 0)
        loop_status.publish(self.status_block, self)


__all__ = ["CycleBody"]
