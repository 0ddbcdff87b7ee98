"""``shaketable bench study``: study cases per second, local Dask cluster against the process pool.

Not a test.  The same cases (the first ``--cases`` of a study file, by default the shipped
robustness study, whose first cases use the synthetic motions) run on each back end with the
same number of workers.  Reported per back end: start-up time (cluster or pool up, workers
ready), cases per second once started, and cases per second including start-up; and whether
the two back ends' results are equal (they must be: every case carries its own seed).
On a small machine the ratio of the two rates should be near 1: Dask's per-task overhead
(milliseconds) is small beside a case (about a second).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

DEFAULT_STUDY = Path(__file__).resolve().parents[2] / "deploy" / "studies" / "robustness.toml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="JSON file to write")
    p.add_argument("--spec", type=Path, default=DEFAULT_STUDY, help="study file (default deploy/studies/robustness.toml)")
    p.add_argument("--cases", type=int, default=40, help="cases run on each back end (default 40)")
    p.add_argument("--jobs", type=int, default=None, help="workers for both back ends (default: every core)")


def _time_backend(kind: str, jobs: int, cases, fn) -> tuple[dict, list]:
    from controller.study.executor import Executor

    t0 = time.perf_counter()
    with Executor(kind, jobs=jobs) as ex:
        if kind == "dask":
            ex._client.wait_for_workers(jobs)
        else:  # a pool starts its processes lazily: make them exist before timing the cases
            list(ex._pool.map(int, range(jobs)))
        t1 = time.perf_counter()
        run = ex.map(fn, cases)
        t2 = time.perf_counter()
    if run.failures:
        raise RuntimeError(f"{kind}: {run.failures[0]}")
    return ({"startup_s": t1 - t0, "run_s": t2 - t1, "cases_per_s": len(cases) / (t2 - t1),
             "cases_per_s_with_startup": len(cases) / (t2 - t0), "backend": run.backend}, run.results)


def run(args: argparse.Namespace) -> int:
    from controller.study.cases import RowFunction
    from controller.study.executor import Executor, dask_available
    from controller.study.spec import load_study
    from controller.study.sweep import build_cases

    if args.cases < 1:
        raise ValueError(f"--cases must be >= 1, got {args.cases}")
    jobs = Executor(jobs=args.jobs).jobs  # validates --jobs
    if not dask_available():
        raise ValueError("bench study compares Dask with the process pool: pip install '.[dask]'")
    study = load_study(args.spec)
    cases = build_cases(study, args.cases, None, None, log=lambda m: None)
    fn = RowFunction(study.metrics)
    out: dict = {"machine": {"cpus": os.cpu_count()}, "study": str(args.spec), "cases": len(cases), "jobs": jobs}
    results = {}
    for kind in ("pool", "dask"):
        print(f"running {len(cases)} cases on the {kind} back end, {jobs} workers ...", flush=True)
        out[kind], results[kind] = _time_backend(kind, jobs, cases, fn)
        print(f"  start-up {out[kind]['startup_s']:.2f} s, {out[kind]['cases_per_s']:.2f} cases/s "
              f"({out[kind]['cases_per_s_with_startup']:.2f} with start-up)", flush=True)
    out["ratio_dask_over_pool"] = out["dask"]["cases_per_s"] / out["pool"]["cases_per_s"]
    out["ratio_dask_over_pool_with_startup"] = (out["dask"]["cases_per_s_with_startup"]
                                                / out["pool"]["cases_per_s_with_startup"])
    out["results_equal"] = json.dumps(results["dask"]) == json.dumps(results["pool"])  # NaN-safe, exact reprs
    print(f"  dask / pool: {out['ratio_dask_over_pool']:.3f} ({out['ratio_dask_over_pool_with_startup']:.3f} with "
          f"start-up); results equal: {out['results_equal']}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0
