"""``shaketable bench sim``: campaign wall time, real-time factor and controller step cost.

Not a test: timings on a shared machine vary from run to run, so step costs are reported as
percentiles of many samples.  Targets (issue): campaign <= 60 s on 2 cores, ``mrac+tvc`` step
p99 <= 20 us in the process that runs the loop.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.study.executor import add_executor_arguments, executor_from_args


def step_cost_us(kind: str, n: int = 50_000, rate_hz: float = 1000.0) -> dict:
    """Per-call cost of ``controller.step`` [us], on measurements replayed from a real run."""
    from controller.api import build_controller
    from controller.motion import default_motion, prepare
    from controller.runner import run_case
    from drivers.sim import InProcessDriver

    motion = prepare(default_motion(), rate_hz)
    ctrl = build_controller(kind, 1.0 / rate_hz)
    ctrl.load(motion.acc_m_s2)
    res = run_case(ctrl, InProcessDriver(rate_hz, 2500.0, seed=7), record_signals=False)
    d, a, p = res.disp_m.tolist(), res.acc_m_s2.tolist(), res.dp_pa.tolist()
    m = len(d)
    ctrl.load(motion.acc_m_s2)
    step = ctrl.step
    clock = time.perf_counter_ns
    cost = np.empty(n)
    for i in range(n):
        j = i % m
        if j == 0:
            ctrl.reset()
        t0 = clock()
        step(d[j], a[j], p[j])
        cost[i] = clock() - t0
    cost /= 1000.0
    return {"step_us_p50": float(np.percentile(cost, 50)), "step_us_p99": float(np.percentile(cost, 99)),
            "step_us_max": float(cost.max()), "samples": n}


def realtime_factor(rate_hz: float = 1000.0) -> dict:
    """Simulated seconds per wall second for one campaign case (mrac+tvc, El Centro or NAcc1, 7500 kg)."""
    from controller.campaign import Case, run_one
    try:
        case = Case("elcentro", 7500.0, "mrac+tvc", 1.0, rate_hz)
        row = run_one(case)
    except Exception:  # the real records are optional; NAcc1 is always there
        case = Case("nacc1", 7500.0, "mrac+tvc", 1.0, rate_hz)
        row = run_one(case)
    return {"realtime_factor": row["duration_s"] / row["wall_s"], "realtime_case": case.record,
            "realtime_simulated_s": row["duration_s"], "realtime_wall_s": row["wall_s"]}


def campaign_wall(executor, records_dir: str | None) -> dict:
    """Wall time of the full campaign (no figures), on a freshly started executor."""
    from controller.campaign_cli import write_outputs
    from controller.campaign import MASSES_KG, build_cases, record_scales, run_cases
    from controller.api import CONTROLLER_KINDS
    from controller.motion import PAPER_MOTIONS

    t0 = time.perf_counter()
    scales = record_scales(PAPER_MOTIONS, 1000.0, records_dir, max(MASSES_KG))
    cases = build_cases(PAPER_MOTIONS, MASSES_KG, CONTROLLER_KINDS, scales, 1000.0, records_dir)
    rows = run_cases(cases, executor=executor)
    wall = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(rows, scales, Path(tmp), wall, figures=False)
    return {"campaign_wall_s": wall, "campaign_runs": len(rows), "campaign_jobs": executor.jobs,
            "campaign_executor": executor.describe(),
            "campaign_simulated_s": float(sum(r["duration_s"] for r in rows))}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="JSON file to write")
    add_executor_arguments(p)
    p.add_argument("--records-dir", default=None, help="ground-motion folder (default ../shared/ground_motions)")
    p.add_argument("--steps", type=int, default=50_000, help="controller steps timed per controller (default 50000)")
    p.add_argument("--skip-campaign", action="store_true", help="do not time the full campaign")


def run(args: argparse.Namespace) -> int:
    from controller.api import CONTROLLER_KINDS

    executor = executor_from_args(args)
    out: dict = {"machine": {"cpus": os.cpu_count()}}
    print("timing controller.step ...", flush=True)
    out["step_us_p50"] = {}
    out["step_us_p99"] = {}
    for kind in CONTROLLER_KINDS:
        r = step_cost_us(kind, args.steps)
        out["step_us_p50"][kind] = r["step_us_p50"]
        out["step_us_p99"][kind] = r["step_us_p99"]
        print(f"  {kind:<9s} p50 {r['step_us_p50']:6.2f} us  p99 {r['step_us_p99']:6.2f} us", flush=True)
    print("timing one run for the real-time factor ...", flush=True)
    out.update(realtime_factor())
    print(f"  real-time factor {out['realtime_factor']:.1f} ({out['realtime_case']})", flush=True)
    if not args.skip_campaign:
        print(f"timing the full campaign on {executor.describe()} ...", flush=True)
        out.update(campaign_wall(executor, args.records_dir))
        print(f"  campaign_wall_s {out['campaign_wall_s']:.1f} s (target <= 60 s)", flush=True)
    out["targets"] = {"campaign_wall_s_max": 60.0, "mrac_tvc_step_us_p99_max": 20.0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0
