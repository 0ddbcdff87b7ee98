"""Real-time set-up of the loop thread: SCHED_FIFO, CPU affinity, mlockall, GIL switch
interval, frozen garbage collector.  Used by the clock policies that run in wall time."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys

_MCL_CURRENT, _MCL_FUTURE = 1, 2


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


__all__ = ["apply_realtime"]
