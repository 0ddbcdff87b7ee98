"""Load every compiled function the loop's Python body calls before the loop runs.

A numba dispatcher compiles (or loads from its disk cache) on its first call for each
combination of argument types.  :func:`controller.service.cycle.warm_up` prepares the
compiled RUNNING cycle, but the Python body (:meth:`CycleBody._body`: a cycle without a
sample, the return to centre, a ramp-down, a cycle outside a run) calls the kernels
through their own dispatchers, with other argument types: a cycle with no sample passes
``seq`` as ``0.0`` and ``have=False``.  Left to the first such cycle, the dispatcher runs
inside the real-time path: a cache load costs 2-6 ms there, a compile (a cache written for
another source, a signature never cached) 100-400 ms, longer than a valve's RPDO deadline.
In the service's loop process the dispatchers are the child's own copies: what the parent
loads after the fork (a controller built at ``load``) does not help it.

:func:`warm_python_paths` calls the same Python entry points the body calls, with each
argument-type variant the body passes, on scratch objects (a copy of the supervisor, a
scratch ring, block and timing), so nothing of the loop's state changes.  It runs where
:func:`~controller.service.cycle.warm_up` runs: in the loop's constructor, before the
fork, off the real-time path.
"""

from __future__ import annotations

import copy
from types import SimpleNamespace
from typing import Any

import numpy as np

from controller import kernel as K
from controller.service import loop_status
from controller.service.cycle import warm_up
from controller.service.lifecycle import State
from controller.service.recorder import VALVE_MODE_CODES
from controller.service.recording_rows import SLOT_WIDTH, RowWriter
from controller.service.rings import SpscRing
from controller.service.telemetry import TelemetryChannel, write_frame
from controller.service.timing import LoopTiming
from drivers.base import Sample


def warm_loop(supervisor: Any, driver: Any) -> None:
    """Everything a loop built with ``supervisor`` and ``driver`` would load in a cycle: the
    compiled run cycle, the Python body's kernels, and the driver's own (its ``warm_up``,
    e.g. the in-process plant's step)."""
    warm_up(supervisor)
    warm_python_paths(supervisor)
    warm_driver = getattr(driver, "warm_up", None)
    if warm_driver is not None:
        warm_driver()


def warm_python_paths(supervisor: Any) -> None:
    """Compile or load, now, what the Python body of a cycle calls (module docstring)."""
    sup = copy.deepcopy(supervisor)
    sample = Sample(1e-3, 0.0, 0.0, 0.0, seq=1)
    no_signals = SimpleNamespace(SIGNALS=(), k=0, n_samples=1)
    # Supervisor checks: with and without a sample, moving or not (supervisor.step).
    for s in (sample, None):
        for moving in (False, True):
            sup.step(s, 0.0, 0.0, moving)
    # Recording rows with and without a sample (RowWriter.write).
    rows = RowWriter(SpscRing(4, SLOT_WIDTH))
    rows.begin(1)
    for s in (sample, None):
        rows.write(s, 0, 0, 0.0, 1.0, 0.0, State.RUNNING.code, sup,
                   next(iter(VALVE_MODE_CODES)), False, no_signals)
        rows.timing(1, 1, 1)
    # The status block with and without a sample, in a run and outside (loop_status.publish).
    run = SimpleNamespace(serial=1, controller=no_signals, rows=0)
    for s, r in ((sample, run), (None, None)):
        loop_status.publish(loop_status.new_block(), SimpleNamespace(
            supervisor=sup, last_sample=s, run=r, lifecycle=SimpleNamespace(state=State.IDLE),
            cycle=0, hydraulics_off=False, last_u=0.0, ramp=SimpleNamespace(ref_scale=1.0),
            driver=SimpleNamespace(is_open=True)))
    # Telemetry frames outside a run and in one (telemetry.write_frame).
    tel = TelemetryChannel(capacity=4)
    nan = float("nan")
    for ctrl, serial in ((None, 0), (no_signals, 1)):
        write_frame(tel, nan, 0, nan, nan, nan, 0.0, 0.0, 1.0, 0, 0, 0.0, 0, 0, ctrl, serial)
    LoopTiming(64).account(1, 1, 1, 1)
    # The controller's own step and signals, as TwoLoopController calls them on a Python
    # cycle (a ramp-down, a wrapped controller); the child never built a controller itself.
    s_state = np.zeros(K.N_S)
    K.two_loop_step(s_state, np.zeros(K.N_C), 0.0, 0.0, 0.0, 0.0)
    K.copy_signals(s_state, np.zeros(len(K.SIGNAL_INDEX)))


__all__ = ["warm_loop", "warm_python_paths"]
