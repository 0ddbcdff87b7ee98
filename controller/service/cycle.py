"""The RUNNING cycle compiled as one function: controller step, safety checks, recording row.

A cycle of a run is, in the loop's Python body (:meth:`ControlLoop._body`): read the
desired sample, step the controller (:func:`controller.kernel.two_loop_step`, Figure 4 of
Tsai et al. 2018, Eqs. 9-23), judge the sample and the command
(:func:`controller.service.supervisor._check`), and fill the recording row
(:func:`controller.service.recording_rows._fill_row`).  :func:`running_cycle` calls the
same three compiled functions, in the same order and on the same arrays, from one compiled
entry point, so the interpreter is entered once per cycle instead of a dozen times; the
results are bit for bit those of the Python body (the lockstep tests compare the two paths'
recordings).

It applies when the run's controller is a plain :class:`~controller.controllers.TwoLoopController`
(every paper kind) and the cycle is the ordinary one: RUNNING, a fresh sample, no driver
error.  Everything else (return to centre, a missing sample, a wrapped controller such as
the adaptive feedforward, the first cycle of a trip) takes the Python body, which the
supervisor's rules and actions were written for.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from controller import kernel as K
from controller.base import Controller
from controller.controllers import TwoLoopController
from controller.service.recorder import N_BASE
from controller.service.recording_rows import _C_HYD, _C_LATCH, _C_STATE, _C_VMODE, _R, _fill_row
from controller.service.supervisor import _check

_SIG = _R + N_BASE                      # first signal column of a ring slot


# Not cached on disk: numba keys a cache on this file alone, so a cached copy would keep
# the inlined checks and controller of an older supervisor.py or kernel.py.  Compiled once
# per process instead, when the loop is built (warm_up), never in a cycle.
@njit(cache=False)
def running_cycle(cs, cc, desired, k, preview, scale, t_s, x, a, dp, seq, valid, sup_st,
                  sup_lim, sup_ring, latched, row, record, serial, wall_s, row_no, state_code,
                  valve_mode, hyd_off):
    """One ordinary RUNNING cycle.  Returns (valve command [V], a_ref [m/s^2], flags).

    ``cs``/``cc``: the controller's kernel state and constants; ``desired``: its motion;
    ``k``: its sample index (the caller advances it); ``preview``: its preview samples.
    ``sup_*``: the supervisor's kernel state, limits and displacement ring; ``latched`` its
    latched causes.  ``row``: the ring slot to fill when ``record``.
    """
    n = desired.shape[0]
    a_ref = desired[k] * scale if k < n else 0.0
    j = k + preview
    a_des = desired[j] * scale if j < n else 0.0
    u = K.two_loop_step(cs, cc, a_des, x, a, dp)
    flags = _check(sup_st, sup_lim, sup_ring, True, t_s, seq, valid, x, a, dp, u, a_ref, True)
    if record:
        _fill_row(row, serial, sup_st, True, t_s, x, a, dp, seq, valid, wall_s, row_no, a_ref,
                  scale, u, state_code, latched, valve_mode, hyd_off)
        K.copy_signals(cs, row[_SIG:])
    return u, a_ref, flags


@njit(cache=True)
def patch_row(row, state_code, latched, valve_mode, hyd_off):
    """The row of a cycle whose checks tripped: the state, latches, valve mode and
    hydraulics as they are after the safety action (as the Python body records them)."""
    row[_C_STATE] = state_code
    row[_C_LATCH] = latched
    row[_C_VMODE] = valve_mode
    row[_C_HYD] = hyd_off


def compiled_controller(ctrl: Any) -> bool:
    """True if ``ctrl`` steps exactly as :func:`running_cycle` does (a plain two-loop
    controller, nothing overridden)."""
    t = type(ctrl)
    return (isinstance(ctrl, TwoLoopController) and t.step is Controller.step
            and t._step is TwoLoopController._step
            and t.signals_into is TwoLoopController.signals_into)


def warm_up(supervisor: Any) -> None:
    """Compile (or load from the cache) now, never inside the first real-time cycle; on
    copies of ``supervisor``'s arrays, so nothing of it changes."""
    row = np.zeros(_SIG + len(K.SIGNAL_INDEX))
    running_cycle(np.zeros(K.N_S), np.zeros(K.N_C), np.zeros(4), 0, 0, 1.0, 0.0, 0.0, 0.0,
                  0.0, 0, 7, supervisor.kernel_state.copy(), supervisor._lim.copy(),
                  supervisor._disp_ring.copy(), 0, row, True, 1, 0.0, 0, 2, 2, False)
    patch_row(row, 3, 0, 1, True)


__all__ = ["running_cycle", "patch_row", "compiled_controller", "warm_up"]
