"""The loop's side of a recording: one row per cycle into a shared-memory ring.

The loop fills one ring slot per cycle (:class:`RowWriter`); the service's dispatcher drains
the ring off the real-time path, in the loop's process or another one (the ring is shared
memory), and hands the rows to the recording's writer thread
(:class:`controller.service.recorder.Recording`).  Slot column 0 holds the run's serial, so
rows of a run that has just ended never land in the next run's file.

A full ring loses no sample: the row goes to an overflow list (the one allocation of this
path, only when the reader has fallen a whole ring behind), the writer reports ``backlog``
and the loop raises a program stop; the overflow is moved into the ring as room appears,
and the run's end waits for it.  Under a simulated clock the loop instead waits for room
(``wait_for_writer_s``): simulated time costs nothing to hold, and a lockstep run must not
end for want of disk speed.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numba import njit

from controller.service.recorder import COL, N_BASE, VALVE_MODE_CODES
from controller.service.rings import SpscRing
from controller.service.supervisor import S_FLAGS, S_STOP, S_VEL
from controller.service.telemetry import MAX_SIGNALS

#: Ring slot layout: [run serial, row (N_BASE channels, then up to MAX_SIGNALS signals)].
SLOT_WIDTH = 1 + N_BASE + MAX_SIGNALS
_R = 1  # first row column in a slot

# Row columns, bound once (rows are written by index).
_C_T, _C_WALL, _C_CYC, _C_DES, _C_SCALE, _C_U = (_R + COL[n] for n in (
    "t_s", "wall_time_s", "cycle", "desired_acc_m_s2", "ref_scale", "valve_cmd_v"))
_C_D, _C_A, _C_P, _C_SEQ, _C_VALID = (_R + COL[n] for n in ("disp_m", "acc_m_s2", "dp_pa", "seq", "valid"))
_C_STATE, _C_FLAGS, _C_LATCH, _C_VMODE, _C_HYD = (_R + COL[n] for n in (
    "state", "safety_flags", "safety_latched", "valve_mode", "hydraulics_off"))
_C_VEL, _C_STOP, _C_PER, _C_LAT, _C_CMP = (_R + COL[n] for n in (
    "velocity_est_m_s", "predicted_stop_m", "period_us", "wake_latency_us", "compute_us"))


@njit(cache=True)
def _fill_row(row, serial, sup_st, have, t_s, d, a, p, seq, valid, wall_s, row_no, a_ref,
              scale, u, state_code, latched, valve_mode, hydraulics_off):
    """One ring slot from the cycle's values and the supervisor's state (compiled)."""
    row[0] = serial
    if have:
        row[_C_T] = t_s
        row[_C_D] = d
        row[_C_A] = a
        row[_C_P] = p
        row[_C_SEQ] = seq
        row[_C_VALID] = valid
    else:
        row[_C_T] = row[_C_D] = row[_C_A] = row[_C_P] = math.nan
        row[_C_SEQ] = -1.0
        row[_C_VALID] = 0.0
    row[_C_WALL] = wall_s
    row[_C_CYC] = row_no
    row[_C_DES] = a_ref
    row[_C_SCALE] = scale
    row[_C_U] = u
    row[_C_STATE] = state_code
    row[_C_FLAGS] = sup_st[S_FLAGS]
    row[_C_LATCH] = latched
    row[_C_VMODE] = valve_mode
    row[_C_HYD] = hydraulics_off
    row[_C_VEL] = sup_st[S_VEL]
    row[_C_STOP] = sup_st[S_STOP]
    row[_C_PER] = row[_C_LAT] = row[_C_CMP] = 0.0


class RowWriter:
    """Rows of the current run into the shared ring (loop thread only).

    A row is filled in its slot at once and published after :meth:`timing` adds the cycle's
    durations (known only at its end), or by the next row, whichever comes first.
    """

    def __init__(self, ring: SpscRing, wait_for_writer_s: float = 0.0) -> None:
        self.ring = ring
        self.wait_for_writer_s = wait_for_writer_s
        self.serial = 0
        self.backlog = False
        self.overflowed = 0           # rows that found the ring full (all kept)
        self._overflow: list[np.ndarray] = []
        self._row: np.ndarray | None = None
        self._claimed = False
        self._spill = np.empty(SLOT_WIDTH)

    @property
    def active(self) -> bool:
        return self.serial != 0

    def begin(self, serial: int) -> None:
        self.serial = int(serial)
        self.backlog = False
        self.overflowed = 0

    def claim_row(self) -> np.ndarray:
        """The slot for this cycle's row (the previous row is published first); the caller
        fills it and hands it back with :meth:`filled`."""
        if self._claimed or self._row is not None:
            self._publish()
        return self._slot()

    def filled(self, row: np.ndarray) -> None:
        self._row = row

    def write(self, s: Any, wall_ns: int, row_no: int, a_ref: float, scale: float, u: float,
              state_code: int, sup: Any, valve_mode: str, hydraulics_off: bool,
              controller: Any) -> None:
        row = self.claim_row()
        if s is not None:
            _fill_row(row, self.serial, sup.kernel_state, True, s.t_s, s.disp_m, s.acc_m_s2,
                      s.dp_pa, s.seq, s.valid, wall_ns * 1e-9, row_no, a_ref, scale, u,
                      state_code, sup.latched, VALVE_MODE_CODES[valve_mode], hydraulics_off)
        else:
            _fill_row(row, self.serial, sup.kernel_state, False, 0.0, 0.0, 0.0, 0.0, 0, 0,
                      wall_ns * 1e-9, row_no, a_ref, scale, u, state_code, sup.latched,
                      VALVE_MODE_CODES[valve_mode], hydraulics_off)
        n = len(controller.SIGNALS)
        if n:
            controller.signals_into(row[_R + N_BASE:_R + N_BASE + min(n, MAX_SIGNALS)])
        self._row = row

    def timing(self, period_ns: int, latency_ns: int, compute_ns: int) -> None:
        """The timing of the cycle whose row was written last; publishes that row."""
        row = self._row
        if row is not None:
            row[_C_PER] = period_ns * 1e-3
            row[_C_LAT] = latency_ns * 1e-3
            row[_C_CMP] = compute_ns * 1e-3
            self._publish()

    def finish(self, wait_s: float = 5.0) -> bool:
        """End of the run: publish the last row and move the overflow into the ring (waiting
        up to ``wait_s`` for room).  False if rows are still waiting (the reader is stuck)."""
        if self._row is not None:
            self._publish()
        deadline = time.monotonic() + wait_s
        while self._overflow and not self._drain_overflow():
            if time.monotonic() > deadline:
                self._overflow.clear()
                self.serial = 0
                return False
            time.sleep(0.001)
        self.serial = 0
        return True

    # -- the ring ------------------------------------------------------------------------------
    def _slot(self) -> np.ndarray:
        ring = self.ring
        if self._overflow and not self._drain_overflow():
            return self._spill
        j = ring.claim_quiet()
        if j < 0 and self.wait_for_writer_s > 0:
            deadline = time.monotonic() + self.wait_for_writer_s
            while j < 0 and time.monotonic() < deadline:
                time.sleep(0.0002)
                j = ring.claim_quiet()
        if j < 0:
            return self._spill
        self._claimed = True
        return ring.slots[j]

    def _publish(self) -> None:
        if self._claimed:
            self.ring.publish()
            self._claimed = False
        elif self._row is not None:
            # The ring was full when this row was written: keep it, and say so once per run.
            self._overflow.append(self._row.copy())
            self.overflowed += 1
            if self.overflowed == 1:
                self.backlog = True
        self._row = None

    def _drain_overflow(self) -> bool:
        ring = self.ring
        while self._overflow:
            j = ring.claim_quiet()
            if j < 0:
                return False
            ring.slots[j] = self._overflow.pop(0)
            ring.publish()
        return True


def split_rows(slots: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Drained slots grouped by run serial, in order: ``[(serial, rows), ...]`` (rows are
    the slot columns after the serial)."""
    if slots.shape[0] == 0:
        return []
    serial = slots[:, 0].astype(np.int64)
    cuts = np.flatnonzero(np.diff(serial)) + 1
    out = []
    for part in np.split(np.arange(serial.size), cuts):
        out.append((int(serial[part[0]]), slots[part, _R:]))
    return out


__all__ = ["RowWriter", "SLOT_WIDTH", "split_rows"]
