"""The loop's side of a recording: one row per cycle into a block, blocks handed to the
recording's writer thread.

The loop fills rows of a preallocated block (from the recording's pool) and hands the block
over when it is full or ``handover_s`` old, so a crash loses less than the recording's flush
interval.  Nothing here touches a file.  When the writer has fallen behind so far that the
pool is empty, :meth:`Recording.take_block` still returns a block (no sample is lost) and
the handover says so (``backlog``): the loop then raises a program stop.  Under a
simulated clock the loop instead waits for the writer (``wait_for_writer_s``): simulated
time costs nothing to hold, and a lockstep run must not end for want of disk speed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from controller.service.recorder import COL, N_BASE, VALVE_MODE_CODES, Recording
from controller.service.supervisor import S_FLAGS, S_STOP, S_VEL

# Block columns, bound once (rows are written by index).
_C_T, _C_WALL, _C_CYC, _C_DES, _C_SCALE, _C_U = (COL[n] for n in (
    "t_s", "wall_time_s", "cycle", "desired_acc_m_s2", "ref_scale", "valve_cmd_v"))
_C_D, _C_A, _C_P, _C_SEQ, _C_VALID = (COL[n] for n in ("disp_m", "acc_m_s2", "dp_pa", "seq", "valid"))
_C_STATE, _C_FLAGS, _C_LATCH, _C_VMODE, _C_HYD = (COL[n] for n in (
    "state", "safety_flags", "safety_latched", "valve_mode", "hydraulics_off"))
_C_VEL, _C_STOP, _C_PER, _C_LAT, _C_CMP = (COL[n] for n in (
    "velocity_est_m_s", "predicted_stop_m", "period_us", "wake_latency_us", "compute_us"))


@njit(cache=True)
def _fill_row(row, sup_st, have, t_s, d, a, p, seq, valid, wall_s, row_no, a_ref, scale, u,
              state_code, latched, valve_mode, hydraulics_off):
    """One recording row from the cycle's values and the supervisor's state (compiled)."""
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
    """Rows of the current run's recording (loop thread only)."""

    def __init__(self, wait_for_writer_s: float = 0.0) -> None:
        self.wait_for_writer_s = wait_for_writer_s
        self.rec: Recording | None = None
        self.blk: np.ndarray | None = None
        self.i = 0
        self.t0_ns = 0
        self.handover_ns = 0
        self.row_i = -1
        self.backlog = False

    def begin(self, rec: Recording | None, now_ns: int) -> None:
        self.rec = rec
        self.row_i = -1
        self.backlog = False
        if rec is not None:
            self.blk = self._take()
            self.i = 0
            self.t0_ns = now_ns
            self.handover_ns = int(rec.handover_s * 1e9)

    def _take(self) -> np.ndarray:
        blk, spare = self.rec.take_block_checked(self.wait_for_writer_s)
        if not spare:
            self.backlog = True
        return blk

    def write(self, s: Any, wall_ns: int, row_no: int, a_ref: float, scale: float, u: float,
              state_code: int, sup: Any, valve_mode: str, hydraulics_off: bool,
              controller: Any) -> None:
        blk = self.blk
        i = self.i
        if i >= blk.shape[0] or wall_ns - self.t0_ns >= self.handover_ns:
            self.rec.submit(blk, i)
            blk = self.blk = self._take()
            i = 0
            self.t0_ns = wall_ns
        row = blk[i]
        if s is not None:
            _fill_row(row, sup.kernel_state, True, s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.seq, s.valid,
                      wall_ns * 1e-9, row_no, a_ref, scale, u, state_code, sup.latched,
                      VALVE_MODE_CODES[valve_mode], hydraulics_off)
        else:
            _fill_row(row, sup.kernel_state, False, 0.0, 0.0, 0.0, 0.0, 0, 0, wall_ns * 1e-9, row_no,
                      a_ref, scale, u, state_code, sup.latched, VALVE_MODE_CODES[valve_mode],
                      hydraulics_off)
        controller.signals_into(row[N_BASE:])
        self.row_i = i
        self.i = i + 1

    def timing(self, period_ns: int, latency_ns: int, compute_ns: int) -> None:
        """The timing of the cycle whose row was written last (known only after it)."""
        if self.row_i >= 0:
            row = self.blk[self.row_i]
            row[_C_PER] = period_ns * 1e-3
            row[_C_LAT] = latency_ns * 1e-3
            row[_C_CMP] = compute_ns * 1e-3
            self.row_i = -1

    def finish(self) -> None:
        if self.rec is not None and self.blk is not None:
            self.rec.submit(self.blk, self.i)
        self.rec = None
        self.blk = None
        self.i = 0


__all__ = ["RowWriter"]
