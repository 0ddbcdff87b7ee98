"""Opt-in diagnosis of slow control cycles: where the time of a stalled cycle went.

Off unless the environment names a file: ``SHAKETABLE_STALL_PROBE=/tmp/stalls.jsonl``
(optionally ``SHAKETABLE_STALL_PROBE_US=2000``, the cycle length [us] from which a cycle is
kept; default 2000).  When off, the loop holds ``None`` and pays one ``is None`` test per
mark.  When on, every cycle reads the loop thread's own counters at its start and at its
end -- ``getrusage(RUSAGE_THREAD)`` and ``/proc/thread-self/schedstat`` -- and a cycle longer
than the threshold is kept with the differences:

* ``cpu_us``: the thread's CPU time in the cycle (``CLOCK_THREAD_CPUTIME_ID``; on a virtual
  machine without steal accounting it includes time the host took the vCPU away);
* ``runq_us``: time it was runnable but not running (``schedstat`` field 2: preempted by a
  higher priority, throttled, or queued on a vCPU the host had stopped);
* the rest of the cycle (``compute_us - cpu_us - runq_us``) it slept: blocked on a lock,
  the GIL, a pipe, or a major page fault's disk read;
* ``nvcsw`` / ``nivcsw``: voluntary (blocked) and involuntary (preempted) switches;
* ``minflt`` / ``majflt``: page faults (a major one reads from disk);
* ``poll_us`` / ``read_us`` / ``body_us``: the requests applied, the driver's read, the
  body (step, checks, write, row).

A ``"what": "period"`` line is a whole period (the wait included) longer than a period plus
the threshold, with the same counters; a ``numba_lock`` line is a hold of numba's compiler
lock in this process (a compile or a cache load), with the project's frames that called it.
The kept lines are written as JSON lines to ``<file>.<pid>`` when the loop ends (the loop
never touches a file while it cycles).  Costs a few microseconds per cycle when on.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from typing import Any

ENV_PATH = "SHAKETABLE_STALL_PROBE"
ENV_THRESHOLD_US = "SHAKETABLE_STALL_PROBE_US"
#: Kept cycles at most (the first ones; a storm of stalls is told by the count).
MAX_KEPT = 2000


class StallProbe:
    """Per-cycle counters of the loop thread; keeps the cycles longer than ``threshold_ns``.

    Real-time path (the loop thread) except :meth:`write`, called after the last cycle.
    """

    def __init__(self, path: str, threshold_ns: int):
        self.path = path
        self.threshold_ns = int(threshold_ns)
        self.kept: list[dict[str, Any]] = []
        self.cycles = 0
        self.slow = 0
        self._fd = -1
        self._at_wake: tuple | None = None
        self._prev_wake: tuple | None = None
        self._read_end_ns = 0
        self.numba: list[dict[str, Any]] = []

    def _counters(self) -> tuple:
        ru = resource.getrusage(resource.RUSAGE_THREAD)
        _, wait_ns, _ = os.pread(self._fd, 96, 0).split()
        # CPU time from the thread's clock: schedstat's own figure is only brought up to date
        # when the thread is switched or ticked, so it reads short within a running stretch.
        return (time.monotonic_ns(), time.thread_time_ns(), int(wait_ns), ru.ru_nvcsw,
                ru.ru_nivcsw, ru.ru_minflt, ru.ru_majflt)

    def _keep(self, what: str, cycle: int, state: str, a: tuple, b: tuple, **extra: Any) -> None:
        self.slow += 1
        if len(self.kept) < MAX_KEPT:
            self.kept.append({
                "what": what, "cycle": cycle, "state": state, "t0_monotonic_s": a[0] * 1e-9,
                "wall_us": (b[0] - a[0]) / 1e3, "cpu_us": (b[1] - a[1]) / 1e3,
                "runq_us": (b[2] - a[2]) / 1e3, "nvcsw": b[3] - a[3], "nivcsw": b[4] - a[4],
                "minflt": b[5] - a[5], "majflt": b[6] - a[6], **extra})

    def begin(self, cycle: int, period_ns: int, state: str) -> None:
        """The cycle woke: snapshot the thread's counters; keep the whole last period (wait
        included) when it was longer than a period plus the threshold."""
        if self._fd < 0:  # opened in the loop thread: thread-self is that thread
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
            self._listen_numba()
        now = self._counters()
        prev = self._prev_wake
        if prev is not None and now[0] - prev[0] > period_ns + self.threshold_ns:
            self._keep("period", cycle, state, prev, now)
        self._prev_wake = self._at_wake = now

    def _listen_numba(self) -> None:
        """Record numba's compiler-lock holds (compiles and cache loads) in this process."""
        from numba.core import event

        probe = self

        class _Lock(event.Listener):
            def on_start(self, ev: Any) -> None:
                self.t0 = time.monotonic_ns()

            def on_end(self, ev: Any) -> None:
                probe.numba.append({"what": "numba_lock", "t0_monotonic_s": self.t0 * 1e-9,
                                    "wall_us": (time.monotonic_ns() - self.t0) / 1e3,
                                    "called_from": _project_frames()})

        class _Compile(event.Listener):
            def on_start(self, ev: Any) -> None:
                d = ev.data["dispatcher"]
                probe.numba.append({"what": "numba_compile", "t0_monotonic_s": time.monotonic_ns() * 1e-9,
                                    "function": getattr(d, "__qualname__", str(d)),
                                    "args": str(ev.data["args"])})

            def on_end(self, ev: Any) -> None:
                pass

        event.register("numba:compiler_lock", _Lock())
        event.register("numba:compile", _Compile())

    def read_done(self) -> None:
        self._read_end_ns = time.monotonic_ns()

    def end(self, cycle: int, wake_ns: int, poll_end_ns: int, end_ns: int, state: str) -> None:
        """The cycle's work is done: keep it when it took longer than the threshold."""
        self.cycles += 1
        a = self._at_wake
        if a is None or end_ns - wake_ns < self.threshold_ns:
            return
        self._keep("cycle", cycle, state, a, self._counters(), compute_us=(end_ns - wake_ns) / 1e3,
                   poll_us=(poll_end_ns - wake_ns) / 1e3,
                   read_us=(self._read_end_ns - poll_end_ns) / 1e3,
                   body_us=(end_ns - self._read_end_ns) / 1e3)

    def write(self) -> None:
        """After the loop's last cycle: the kept cycles, then one summary line."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        with open(f"{self.path}.{os.getpid()}", "w", encoding="utf-8") as f:
            for row in self.kept + self.numba:
                f.write(json.dumps(row) + "\n")
            f.write(json.dumps({"summary": True, "cycles": self.cycles, "slow": self.slow,
                                "threshold_us": self.threshold_ns / 1e3}) + "\n")


def _project_frames() -> list[str]:
    """The project's frames of the calling stack, innermost first (who asked numba)."""
    out = []
    f = sys._getframe(2)
    while f is not None and len(out) < 4:
        name = f.f_code.co_filename
        if "site-packages" not in name and "/lib/python" not in name:
            out.append(f"{os.path.basename(name)}:{f.f_lineno} {f.f_code.co_name}")
        f = f.f_back
    return out


def probe_from_env() -> StallProbe | None:
    """The probe the environment asks for, or None (the default)."""
    path = os.environ.get(ENV_PATH, "")
    if not path:
        return None
    return StallProbe(path, int(float(os.environ.get(ENV_THRESHOLD_US, "2000")) * 1e3))


__all__ = ["StallProbe", "probe_from_env", "ENV_PATH", "ENV_THRESHOLD_US"]
