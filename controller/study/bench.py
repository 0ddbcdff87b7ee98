"""``shaketable bench study``: study cases per second, local Dask cluster against the process pool.

Not a test.  The same cases (the first ``--cases`` of a study file, by default the shipped
robustness study, whose first cases use the synthetic motions) run on each back end with the
same number of workers, both open side by side.  Reported per back end: start-up time
(cluster or pool up, workers ready), cases per second on the first pass (cold: each worker
prepares the motions) and the median over ``--repeat`` warm passes, alternating between the
back ends so both see the same share of a shared host's changing load; and whether the two
back ends' results are equal (they must be: every case carries its own seed).
On a small machine the ratio of the two rates should be near 1: Dask's per-task overhead
(milliseconds) is small beside a case (about a second).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

DEFAULT_STUDY = Path(__file__).resolve().parents[2] / "deploy" / "studies" / "robustness.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="JSON file to write")
    p.add_argument("--spec", type=Path, default=DEFAULT_STUDY, help="study file (default deploy/studies/robustness.toml)")
    p.add_argument("--cases", type=int, default=40, help="cases run on each back end (default 40)")
    p.add_argument("--jobs", type=int, default=None, help="workers for both back ends (default: every core)")
    p.add_argument("--repeat", type=int, default=3, help="warm passes per back end, alternating (default 3)")


def _timed_map(ex, fn, cases) -> tuple[float, list]:
    t0 = time.perf_counter()
    run = ex.map(fn, cases)
    if run.failures:
        raise RuntimeError(f"{run.backend}: {run.failures[0]}")
    return time.perf_counter() - t0, run.results


def _compare(jobs: int, cases, fn, repeat: int, log) -> dict:
    """Both back ends open side by side; a cold pass each, then ``repeat`` warm passes
    alternating pool and Dask, so both see the same share of the host's changing load."""
    from controller.motion.synthetic import nacc
    from controller.study.cases import prepared_motion
    from controller.study.executor import Executor

    # Forked pool workers would inherit this process's cached motions, spawned Dask workers
    # would not: start both cold.
    prepared_motion.cache_clear()
    nacc.cache_clear()
    out: dict = {}
    results = {}
    t0 = time.perf_counter()
    with Executor("pool", jobs=jobs) as pool:
        list(pool._pool.map(int, range(jobs)))  # a pool starts its processes lazily
        t1 = time.perf_counter()
        with Executor("dask", jobs=jobs) as dask:
            dask._client.wait_for_workers(jobs)
            t2 = time.perf_counter()
            out["pool"] = {"startup_s": t1 - t0, "backend": pool.describe(), "warm_cases_per_s": []}
            out["dask"] = {"startup_s": t2 - t1, "backend": dask.describe(), "warm_cases_per_s": []}
            for name, ex in (("pool", pool), ("dask", dask)):
                wall, results[name] = _timed_map(ex, fn, cases)
                out[name]["cold_cases_per_s"] = len(cases) / wall
                log(f"  {name}: start-up {out[name]['startup_s']:.2f} s, cold pass {len(cases) / wall:.2f} cases/s")
            for i in range(repeat):
                for name, ex in (("pool", pool), ("dask", dask)):
                    wall, again = _timed_map(ex, fn, cases)
                    if json.dumps(again) != json.dumps(results[name]):
                        raise RuntimeError(f"{name}: a second pass of the same cases gave other results")
                    out[name]["warm_cases_per_s"].append(len(cases) / wall)
                    log(f"  {name}: warm pass {i + 1}/{repeat} {len(cases) / wall:.2f} cases/s")
    for name in ("pool", "dask"):
        out[name]["cases_per_s"] = float(np.median(out[name]["warm_cases_per_s"]))
    out["results_equal"] = json.dumps(results["dask"]) == json.dumps(results["pool"])  # NaN-safe, exact reprs
    return out


def run(args: argparse.Namespace) -> int:
    from controller.study.cases import RowFunction
    from controller.study.executor import Executor, dask_available
    from controller.study.spec import load_study
    from controller.study.sweep import build_cases

    if args.cases < 1 or args.repeat < 1:
        raise ValueError(f"--cases and --repeat must be >= 1, got {args.cases} and {args.repeat}")
    jobs = Executor(jobs=args.jobs).jobs  # validates --jobs
    if not dask_available():
        raise ValueError("bench study compares Dask with the process pool: pip install '.[dask]'")
    study = load_study(args.spec)
    cases = build_cases(study, args.cases, None, None, log=lambda m: None)
    fn = RowFunction(study.metrics)
    out: dict = {"machine": {"cpus": os.cpu_count()}, "study": str(args.spec), "cases": len(cases), "jobs": jobs}
    out.update(_compare(jobs, cases, fn, args.repeat, lambda m: print(m, flush=True)))
    out["ratio_dask_over_pool"] = out["dask"]["cases_per_s"] / out["pool"]["cases_per_s"]
    out["ratio_dask_over_pool_cold"] = out["dask"]["cold_cases_per_s"] / out["pool"]["cold_cases_per_s"]
    print(f"  dask / pool: {out['ratio_dask_over_pool']:.3f} (median of {args.repeat} warm passes each), "
          f"cold pass {out['ratio_dask_over_pool_cold']:.3f}; results equal: {out['results_equal']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0
