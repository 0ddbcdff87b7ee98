"""The loop in a process of its own, and its compiled cycle.

* The compiled cycle (controller/service/cycle.py) records exactly what the Python body
  records, through a trip: the two paths of the same loop are run on the same lockstep plant
  and their HDF5 recordings compared column by column.
* A loop process killed with SIGKILL mid-run: the service says so, keeps answering, and
  closes the run's recording with the rows the loop had published, readable.
* The shared figures (timing rings) read by another process are the loop's.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import structlog

from controller.service.config import parse_config
from controller.service.core import ServiceCore
from controller.service.lifecycle import State
from controller.service.recorder import CHANNELS, read_recording
from controller.service.timing import RingStats


def _motion(seconds: float, peak_m_s2: float = 2.0) -> np.ndarray:
    t = np.arange(int(seconds * 1000)) / 1000.0
    return peak_m_s2 * np.sin(2 * np.pi * 1.5 * t) * np.minimum(t, 1.0)


def _record_one(tmp_path, isolation: str, compiled: bool, desired: np.ndarray, **safety) -> dict:
    cfg = parse_config({"loop": {"clock": "lockstep"},
                        "driver": {"sim": {"specimen_mass_kg": 2500.0, "seed": 3}},
                        "recording": {"dir": str(tmp_path / f"{isolation}{int(compiled)}")},
                        "safety": safety})
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg, isolation=isolation)
        inner = core.loop._loop if isolation == "process" else core.loop
        inner.compiled_cycle = compiled   # set before the fork: the loop process inherits it
        core.start()
        try:
            core.handle("load", {"desired_acc_m_s2": desired, "controller": "mrac+tvc"})
            core.handle("arm")
            n0 = core.runs_completed
            core.handle("start")
            last = core.wait_run_finished(n0, timeout_s=120)
        finally:
            core.close()
    return {"last": last, "rec": read_recording(last["recording"])}


CYCLE_INDEPENDENT = {"wall_time_s", "period_us", "wake_latency_us", "compute_us"}


@pytest.mark.parametrize("safety", [{}, {"accel_limit_m_s2": 1.5}], ids=["completed", "tripped"])
def test_the_compiled_cycle_records_what_the_python_body_records(tmp_path, safety):
    desired = _motion(6.0)
    python = _record_one(tmp_path, "thread", False, desired, **safety)
    compiled = _record_one(tmp_path, "process", True, desired, **safety)
    assert python["last"]["end_reason"] == compiled["last"]["end_reason"]
    if safety:
        assert python["last"]["end_reason"] == "program_stop:acceleration"
    a, b = python["rec"], compiled["rec"]
    assert a["t_s"].size == b["t_s"].size > desired.size // 2
    for name, *_ in CHANNELS:
        if name not in CYCLE_INDEPENDENT:
            assert np.array_equal(a[name], b[name], equal_nan=True), name
    for name in a["signals"]:
        assert np.array_equal(a["signals"][name], b["signals"][name], equal_nan=True), name
    assert [t["cause"] for t in python["last"]["trips"]] == [t["cause"] for t in compiled["last"]["trips"]]


def test_a_killed_loop_process_is_reported_and_its_recording_kept(tmp_path):
    cfg = parse_config({"loop": {"clock": "timer"},
                        "recording": {"dir": str(tmp_path), "flush_interval_s": 0.2}})
    events: list[dict] = []
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg, on_event=events.append).start()
        try:
            assert core.status()["loop_pid"] != os.getpid()
            core.handle("load", {"desired_acc_m_s2": _motion(20.0, 0.5)})
            core.handle("arm")
            n0 = core.runs_completed
            core.handle("start")
            deadline = time.monotonic() + 20
            while (core.status()["run"] or {}).get("k", 0) < 1000:
                assert time.monotonic() < deadline, "no progress"
                time.sleep(0.01)
            os.kill(core.status()["loop_pid"], signal.SIGKILL)
            last = core.wait_run_finished(n0, timeout_s=20)
            st = core.status()        # the service still answers
            with pytest.raises(Exception, match="loop_dead"):
                core.handle("arm")
        finally:
            core.close()
    assert last["end_reason"] == "loop_process_died"
    assert st["loop_alive"] is False and "loop process" in st["loop_crashed"]
    assert any(e.get("event") == "loop_crashed" for e in events)
    rec = read_recording(last["recording"])
    # every row up to the kill, in order, none twice: at least the 1000 seen, and the ring
    # was drained into the file before it was closed
    assert rec["cycle"].size >= 1000
    assert np.array_equal(rec["cycle"], np.arange(rec["cycle"].size))
    assert rec["attrs"]["end_reason"] == "loop_process_died"
    assert rec["state"][0] == rec["attrs"]["state_codes"]["RUNNING"]


def test_timing_rings_keep_the_last_window_oldest_first():
    r = RingStats(4)
    for v in range(1, 7):
        r.add(v)
    assert r.values_ns().tolist() == [3, 4, 5, 6] and r.count == 6 and r.max_ns == 6


def test_the_loops_figures_are_read_from_the_other_process(tmp_path):
    cfg = parse_config({"loop": {"clock": "lockstep"}, "recording": {"enabled": False}})
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg).start()
        try:
            core.handle("load", {"desired_acc_m_s2": _motion(2.0)})
            core.handle("arm")
            n0 = core.runs_completed
            core.handle("start")
            last = core.wait_run_finished(n0, timeout_s=60)
            st = core.status()
        finally:
            core.close()
    assert core.state is State.ARMED or core.state is State.IDLE
    # the loop ran its cycles in the other process; this side sees every one of them
    assert st["timing"]["cycles"] >= last["n_samples"] >= 2000
    assert st["sample"] is not None and np.isfinite(st["sample"]["disp_m"])


def test_a_service_that_exits_without_closing_takes_its_loop_process_with_it(tmp_path):
    # No close(): at interpreter exit the loop process is asked to stop (SIGTERM) and stops
    # in order; the service's exit neither hangs nor leaves the loop running.
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import structlog, sys
        from controller.service.config import parse_config
        from controller.service.core import ServiceCore
        structlog.configure(logger_factory=structlog.PrintLoggerFactory(open("/dev/null", "w")))
        core = ServiceCore(parse_config({{"loop": {{"clock": "timer"}},
                                          "recording": {{"dir": {str(tmp_path)!r}}}}})).start()
        core.handle("arm")
        print(core.status()["loop_pid"], flush=True)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    loop_pid = int(proc.stdout.split()[-1])
    deadline = time.monotonic() + 10
    while True:
        try:
            os.kill(loop_pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "the loop process outlived its service"
        time.sleep(0.05)
