"""``shaketable bench loop``: timing of the timer clock policy beside Linux's cyclictest.

For each rate (1 kHz and 2 kHz by default) the bench runs, in the same invocation and at the
same period and priority, interleaved in ``--repeat`` slices (alternating which goes first, so
both see the same noise of a shared host) whose samples are pooled:

1. the service's loop (``clock = "timer"``, SCHED_FIFO at ``--priority`` where permitted)
   driving the real ``mrac+tvc`` controller against the in-process plant for ``--seconds``;
   the wake latency, period and compute time of every RUNNING cycle go into its ring buffers;
2. ``cyclictest -m -p PRIO -i PERIOD_US -l LOOPS -q -h 10000`` (Debian package rt-tests),
   whose histogram gives its p50 / p99 / max wake latency.

The JSON written to ``--out`` has ``rates -> {"1000": {...}, "2000": {...}}`` with
``wake_p50_us``, ``wake_p99_us``, ``wake_max_us``, ``compute_p50_us``, ``compute_p99_us``,
``compute_max_us`` (the cycle's own work: checks, controller, command, recording row,
telemetry), ``plant_step_p99_us`` (the in-process plant's step inside the driver read,
reported apart), ``cycle_compute_p99_us`` (both together), ``compute_back_to_back_p50_us``
/ ``compute_back_to_back_p99_us`` (the same cycles run back to back on the lockstep clock:
the cost of the work itself with warm caches, beside its cost after each timer sleep on a
shared host), ``period_p99_us``, ``overruns``,
``cycles``, ``overruns_per_10k``, ``cyclictest_p50_us``, ``cyclictest_p99_us``,
``cyclictest_max_us`` and ``ratio_p99`` (ours / cyclictest's; the target is <= 1.5).

``--operator-load`` runs the same while a separate process keeps 20 clients polling
``status`` and 5 telemetry subscribers that never read (:mod:`controller.service.bench_load`)
against a real operator server on 127.0.0.1.  Without cyclictest the bench fails with a
message: it never writes a result without the reference.  The host is a shared VM: figures
are percentiles of one run, to be read as such, and nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

TARGET_RATIO = 1.5
TARGET_COMPUTE_P99_US = 20.0
TARGET_OVERRUNS_PER_10K = 1.0
HIST_BINS_US = 10000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="FILE.json", help="where to write the results")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement time per rate and tool [s]")
    parser.add_argument("--rates", default="1000,2000", help="comma-separated loop rates [Hz]")
    parser.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (0: normal scheduler)")
    parser.add_argument("--controller", default="mrac+tvc", help="controller kind to run")
    parser.add_argument("--mass-kg", type=float, default=2500.0, help="specimen mass of the sim plant [kg]")
    parser.add_argument("--cpu", type=int, default=None, help="pin the loop thread and cyclictest to this CPU")
    parser.add_argument("--record", action="store_true", help="also write the HDF5 recording while measuring")
    parser.add_argument("--repeat", type=int, default=4,
                        help="interleaved slices per rate (ours and cyclictest alternate)")
    parser.add_argument("--operator-load", action="store_true",
                        help="20 clients poll status and 5 subscribers never read meanwhile")


def _percentiles_us(values_ns: np.ndarray) -> tuple[float, float, float]:
    if values_ns.size == 0:
        return (float("nan"),) * 3
    p50, p99 = np.percentile(values_ns, [50.0, 99.0])
    return float(p50) / 1e3, float(p99) / 1e3, float(values_ns.max()) / 1e3


def measure_loop(rate_hz: int, seconds: float, priority: int, controller: str, mass_kg: float,
                 cpu: int | None, record: bool, out_dir: Path,
                 operator_load: bool = False, clock: str = "timer") -> dict[str, Any]:
    """Run the service loop (timer clock, or ``lockstep``: the same cycles back to back, no
    wait between them) with the real controller; the raw timing samples [ns] of its RUNNING
    cycles and its counters."""
    lockstep = clock == "lockstep"
    import structlog

    from controller.service.config import parse_config
    from controller.service.core import ServiceCore
    from controller.service.server import OperatorServer

    n = int(seconds * rate_hz)
    cfg = parse_config({
        "loop": {"rate_hz": rate_hz, "clock": clock,
                 "sched_fifo_priority": 0 if lockstep else priority,
                 "cpu_affinity": [cpu] if cpu is not None else [], "mlockall": True,
                 "stats_window": max(64, n + rate_hz), "max_consecutive_overruns": 1000},
        "driver": {"backend": "sim", "sim": {"specimen_mass_kg": mass_kg}},
        "controller": {"kind": controller},
        "recording": {"enabled": record, "dir": str(out_dir)},
        "safety": {"stop_settle_s": 0.0},
        "operator": {"command_endpoint": "tcp://127.0.0.1:*",
                     "telemetry_endpoint": "tcp://127.0.0.1:*"},
    })
    t = np.arange(n + 2 * rate_hz) / rate_hz
    desired = 0.5 * np.sin(2 * np.pi * 1.0 * t) * np.minimum(t, 1.0)
    load = None
    with structlog.testing.capture_logs():
        core = ServiceCore(cfg)
        server = OperatorServer(core, cfg.operator)
        core.on_event, core.on_telemetry = server.on_event, server.on_telemetry
        core.start()
        server.start()
        try:
            core.handle("load", {"desired_acc_m_s2": desired, "controller": controller})
            core.handle("arm")
            if operator_load:
                load = subprocess.Popen(
                    [sys.executable, "-m", "controller.service.bench_load",
                     server.command_endpoint, server.telemetry_endpoint, str(seconds + 1.0)],
                    stdout=subprocess.PIPE, text=True)
                time.sleep(0.5)  # clients connected and polling before the measurement
            core.handle("start")
            timing = core.loop.timing
            core.loop.post("clear_timing").wait(5.0)  # only RUNNING cycles count
            if lockstep:
                deadline = time.monotonic() + 60.0 + 20 * seconds
                while timing.cycles < n and time.monotonic() < deadline:
                    time.sleep(0.01)
            else:
                time.sleep(seconds)
            # The loop keeps cycling while the rings are copied: cut them to the cycles all
            # of them hold (the window is longer than the run, so index i is cycle i in each).
            rings = [r.values_ns() for r in (timing.wake_latency, timing.compute, timing.read,
                                             timing.period)]
            m = min(min(r.size for r in rings), n) if lockstep else min(r.size for r in rings)
            wake_ns, compute_ns, read_ns, period_ns = (r[:m] for r in rings)
            out = {"wake_ns": wake_ns, "compute_ns": compute_ns, "read_ns": read_ns,
                   "period_ns": period_ns, "overruns": timing.overruns,
                   "cycles": timing.cycles, "expected_cycles": n,
                   "telemetry_dropped": core.loop.telemetry.dropped,
                   "rt_warnings": list(core.loop.rt_warnings), "state_during": core.state.value}
            core.handle("abort")
            if load is not None:
                text, _ = load.communicate(timeout=30)
                out["operator_load"] = json.loads(text.strip().splitlines()[-1])
        finally:
            if load is not None and load.poll() is None:
                load.kill()
            server.stop()
            core.close()
    return out


def parse_cyclictest_histogram(text: str) -> dict[str, Any]:
    """Histogram (us -> count), overflows and max [us] from ``cyclictest -h`` output (one
    thread), with its p50 / p99."""
    counts: dict[int, int] = {}
    overflows = 0
    max_us = float("nan")
    for line in text.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m and not line.startswith("#"):
            counts[int(m.group(1))] = counts.get(int(m.group(1)), 0) + int(m.group(2))
        elif line.startswith("# Max Latencies"):
            max_us = float(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
    if sum(counts.values()) + overflows == 0:
        raise ValueError("cyclictest printed no histogram")
    return {"counts": counts, "overflows": overflows, "max_us": max_us,
            **histogram_percentiles(counts, overflows)}


def histogram_percentiles(counts: dict[int, int], overflows: int) -> dict[str, Any]:
    total = sum(counts.values()) + overflows
    bins = np.array(sorted(counts))
    cum = np.cumsum([counts[b] for b in bins])

    def pct(q: float) -> float:
        i = int(np.searchsorted(cum, q * total))
        return float(bins[i]) if i < bins.size else float(HIST_BINS_US)

    return {"p50_us": pct(0.50), "p99_us": pct(0.99), "samples": int(total)}


class BenchError(RuntimeError):
    """The bench cannot produce its figures (one line, names the problem)."""


def require_cyclictest() -> str:
    exe = shutil.which("cyclictest")
    if exe is None:
        raise BenchError("cyclictest not found on PATH (Debian package rt-tests): the bench "
                         "compares against it and writes nothing without it")
    return exe


def measure_cyclictest(rate_hz: int, seconds: float, priority: int, cpu: int | None) -> dict[str, Any]:
    exe = require_cyclictest()
    period_us = int(round(1e6 / rate_hz))
    loops = int(seconds * rate_hz)
    cmd = [exe, "-m", "-p", str(priority), "-i", str(period_us), "-l", str(loops), "-q",
           "-h", str(HIST_BINS_US)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 3 + 30)
    except subprocess.TimeoutExpired:
        return {"error": "cyclictest timed out", "command": " ".join(cmd)}
    if out.returncode != 0:
        return {"error": f"cyclictest exit {out.returncode}: {out.stderr.strip()[:300]}",
                "command": " ".join(cmd)}
    try:
        res = parse_cyclictest_histogram(out.stdout)
    except ValueError as exc:
        return {"error": str(exc), "command": " ".join(cmd)}
    res["command"] = " ".join(cmd)
    return res


def measure_rate(rate_hz: int, args: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    """Ours and cyclictest's, interleaved in ``--repeat`` slices (alternating which goes
    first) so both see the same noise of a shared host; the samples of the slices are pooled."""
    repeat = max(1, int(args.repeat))
    slice_s = args.seconds / repeat
    ours: list[dict] = []
    ct_counts: dict[int, int] = {}
    ct_overflows, ct_max, ct_cmd = 0, 0.0, None
    for i in range(repeat):
        for what in (("loop", "cyclictest") if i % 2 == 0 else ("cyclictest", "loop")):
            print(f"bench loop: {rate_hz} Hz, {what} slice {i + 1}/{repeat} ({slice_s:g} s) ...",
                  file=sys.stderr)
            if what == "loop":
                ours.append(measure_loop(rate_hz, slice_s, args.priority, args.controller,
                                         args.mass_kg, args.cpu, args.record, out_dir,
                                         getattr(args, "operator_load", False)))
                continue
            ct = measure_cyclictest(rate_hz, slice_s, args.priority, args.cpu)
            if "error" in ct:
                raise BenchError(f"cyclictest failed at {rate_hz} Hz: {ct['error']}")
            for b, c in ct["counts"].items():
                ct_counts[b] = ct_counts.get(b, 0) + c
            ct_overflows += ct["overflows"]
            ct_max = max(ct_max, ct["max_us"])
            ct_cmd = ct["command"]
    wake = np.concatenate([o["wake_ns"] for o in ours])
    cycle_comp = np.concatenate([o["compute_ns"] for o in ours])
    read = np.concatenate([o["read_ns"] for o in ours])
    comp = cycle_comp - read  # the rings are filled together, one entry per cycle each
    per = np.concatenate([o["period_ns"] for o in ours])
    w50, w99, wmax = _percentiles_us(wake)
    c50, c99, cmax = _percentiles_us(comp)
    _, cc99, _ = _percentiles_us(cycle_comp)
    _, r99, _ = _percentiles_us(read)
    _, p99, pmax = _percentiles_us(per)
    print(f"bench loop: {rate_hz} Hz, the same cycles back to back (lockstep clock) ...",
          file=sys.stderr)
    b2b = measure_loop(rate_hz, min(args.seconds, 5.0), 0, args.controller, args.mass_kg,
                       args.cpu, args.record, out_dir, clock="lockstep")
    b50, b99, _ = _percentiles_us(b2b["compute_ns"] - b2b["read_ns"])
    warnings = sorted({w for o in ours for w in o["rt_warnings"]})
    row: dict[str, Any] = {
        "wake_p50_us": w50, "wake_p99_us": w99, "wake_max_us": wmax,
        "compute_p50_us": c50, "compute_p99_us": c99, "compute_max_us": cmax,
        "plant_step_p99_us": r99, "cycle_compute_p99_us": cc99,
        # The same work with no wait between cycles (warm caches, no wake-up): what the
        # cycle costs by itself, beside what it costs after the timer's sleep on this host.
        "compute_back_to_back_p50_us": b50, "compute_back_to_back_p99_us": b99,
        "period_p99_us": p99, "period_max_us": pmax,
        "overruns": int(sum(o["overruns"] for o in ours)),
        "cycles": int(sum(o["cycles"] for o in ours)),
        "telemetry_dropped": int(sum(o["telemetry_dropped"] for o in ours)),
        "expected_cycles": int(sum(o["expected_cycles"] for o in ours)),
        "state_during": ours[-1]["state_during"], "slices": repeat, "rt_warnings": warnings,
        "sched_fifo": args.priority > 0 and not any("SCHED_FIFO" in w for w in warnings)}
    if ours and "operator_load" in ours[-1]:
        row["operator_load"] = [o["operator_load"] for o in ours]
    row["overruns_per_10k"] = 1e4 * row["overruns"] / max(1, row["cycles"])
    stats = histogram_percentiles(ct_counts, ct_overflows)
    row.update(cyclictest_p50_us=stats["p50_us"], cyclictest_p99_us=stats["p99_us"],
               cyclictest_max_us=ct_max, cyclictest_samples=stats["samples"],
               cyclictest_command=ct_cmd)
    row["ratio_p99"] = w99 / stats["p99_us"] if stats["p99_us"] > 0 else None
    row["meets_target"] = row["ratio_p99"] is not None and row["ratio_p99"] <= TARGET_RATIO
    row["meets_compute_target"] = c99 <= TARGET_COMPUTE_P99_US
    row["meets_overrun_target"] = row["overruns_per_10k"] <= TARGET_OVERRUNS_PER_10K
    return row


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except BenchError as exc:
        print(f"shaketable bench loop: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    require_cyclictest()
    rates = [int(r) for r in str(args.rates).split(",") if r.strip()]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "tool": "shaketable bench loop", "seconds_per_tool_and_rate": args.seconds,
        "priority": args.priority, "controller": args.controller, "specimen_mass_kg": args.mass_kg,
        "cpu": args.cpu, "recording": bool(args.record), "target_ratio_p99": TARGET_RATIO,
        "operator_load": bool(getattr(args, "operator_load", False)),
        "target_compute_p99_us": TARGET_COMPUTE_P99_US,
        "target_overruns_per_10k": TARGET_OVERRUNS_PER_10K,
        "host": {"machine": platform.machine(), "kernel": platform.release(),
                 "python": platform.python_version(), "cpus": os.cpu_count(),
                 "loadavg": list(os.getloadavg())},
        "method": "service loop (timer clock, real controller vs in-process plant) and "
                  "cyclictest at the same period and priority, interleaved in slices, pooled",
        "rates": {},
    }
    for rate in rates:
        results["rates"][str(rate)] = measure_rate(rate, args, out.parent / "bench-runs")
    out.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    for rate, row in results["rates"].items():
        ratio = row["ratio_p99"]
        print(f"{rate} Hz: wake p99 {row['wake_p99_us']:.1f} us (cyclictest "
              f"{row.get('cyclictest_p99_us', float('nan')):.1f} us, ratio "
              f"{'n/a' if ratio is None else format(ratio, '.2f')}), compute p99 "
              f"{row['compute_p99_us']:.1f} us (plant step p99 {row['plant_step_p99_us']:.1f} us "
              f"apart; back to back p99 {row['compute_back_to_back_p99_us']:.1f} us), "
              f"overruns {row['overruns']} of {row['cycles']}")
    print(f"wrote {out}")
    return 0
