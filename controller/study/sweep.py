"""``shaketable sweep --spec STUDY.toml --out DIR``: a robustness or comparison study.

The study file (controller.study.spec) names the plant parameters to vary, the motions, the
controllers and methods, and the metrics.  The cases run on the study executor (a local Dask
cluster by default, ``--scheduler`` for an existing one, ``--executor pool`` without Dask).

Writes ``OUT/results.csv`` (one row per case, failed cases included with their cause),
``OUT/summary.json`` (per controller and method: count, mean, median, 90th percentile and
worst of the primary metric) and three figures: the primary metric against each varied
parameter, the worst cases, and the distribution per controller and method.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from controller.study.executor import add_executor_arguments, executor_from_args

FIGURES = ("fig_error_vs_parameters.png", "fig_worst_cases.png", "fig_distributions.png")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--spec", type=Path, required=True, help="study file (TOML), e.g. deploy/studies/robustness.toml")
    p.add_argument("--out", type=Path, required=True, help="output folder for results.csv, summary.json, figures")
    p.add_argument("--limit", type=int, default=None, help="run only the first N cases")
    p.add_argument("--records-dir", default=None, help="folder of the real records (default ../shared/ground_motions)")
    p.add_argument("--tuned", type=Path, default=None,
                   help="tuned-gain file for the controllers (default the committed controller/params/tuned.toml)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    add_executor_arguments(p)


def build_cases(study, limit: int | None, records_dir: str | None, tuned: Path | None, log=print):
    """The study's cases (the first ``limit``), with motion scales fixed as the campaign fixes
    them; only the motions those cases use are read, so --limit needs no other record."""
    from controller.study.cases import auto_scale, prepared_motion

    cases = study.cases({m.name: 1.0 for m in study.motions}, records_dir, str(tuned) if tuned else None)
    cases = cases[:limit] if limit is not None else cases
    scales = {}
    for m in study.motions:
        if not any(c.motion == m for c in cases):
            continue
        if study.scale is not None:
            prepared_motion(m, study.scale, study.rate_hz, records_dir)  # an unreadable motion fails here
            scales[m.name] = study.scale
        else:
            scales[m.name] = auto_scale(m, study.rate_hz, records_dir, study.heaviest_mass_kg())
            if scales[m.name] < 1.0:
                log(f"  {m.name}: infeasible at full scale for {study.heaviest_mass_kg():.0f} kg; "
                    f"runs at scale {scales[m.name]:g}")
    return [dataclasses.replace(c, scale=scales[c.motion.name]) for c in cases]


def run_study(study, cases, executor, log=print):
    """Run the cases; returns (rows for every case in order, StudyRun)."""
    from controller.study.cases import RowFunction

    def progress(done, total, i, outcome):
        if isinstance(outcome, dict):
            log(f"  [{done:4d}/{total}] {cases[i].label}: {study.primary} {outcome[study.primary]:.4g}")

    run = executor.map(RowFunction(study.metrics), cases, [c.label for c in cases], progress)
    failed = {f.index: f for f in run.failures}
    rows = []
    for i, case in enumerate(cases):
        if i in failed:
            rows.append({"case": case.index, "sample": case.sample, "motion": case.motion.name,
                         "scale": case.scale, "controller": case.controller, "method": case.method,
                         "seed": case.seed, **dict(case.plant), "status": "failed", "error": failed[i].error})
        else:
            rows.append({**run.results[i], "status": "ok", "error": ""})
    return rows, run


def write_csv(rows: list[dict], columns: list[str], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def read_csv(path: Path) -> list[dict]:
    """results.csv back as rows (numbers as floats), for tests and notebooks."""
    out = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                try:
                    row[k] = float(v) if k not in ("motion", "controller", "method", "status", "error") else v
                except ValueError:
                    row[k] = v
            out.append(row)
    return out


def summarize_rows(rows: list[dict], metric: str) -> dict:
    """Per ``controller/method``: count, mean, median, p90 and worst of ``metric`` (finite values)."""
    groups: dict[str, list[float]] = {}
    for r in rows:
        if r["status"] == "ok" and np.isfinite(r[metric]):
            groups.setdefault(f"{r['controller']}/{r['method']}", []).append(r[metric])
    return {k: {"cases": len(v), "mean": float(np.mean(v)), "median": float(np.median(v)),
                "p90": float(np.quantile(v, 0.9)), "worst": float(np.max(v))} for k, v in groups.items()}


def columns_for(study) -> list[str]:
    return (["case", "sample", "motion", "scale", "controller", "method", "seed"]
            + [p.key for p in study.parameters] + list(study.metrics) + ["status", "error"])


def run(args: argparse.Namespace) -> int:
    from controller.campaign_cli import _ensure_out_dir
    from controller.study.spec import load_study

    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    study = load_study(args.spec)
    executor = executor_from_args(args)
    if args.tuned is not None:
        from controller.params import load_controller_params
        load_controller_params(tuned_path=args.tuned)  # a bad file fails before any case runs
    _ensure_out_dir(args.out)
    t0 = time.perf_counter()
    log = lambda m: print(m, flush=True)  # noqa: E731
    cases = build_cases(study, args.limit, args.records_dir, args.tuned, log)
    print(f"sweep {study.name}: {len(cases)} cases ({study.design}, {len(study.plant_samples())} plants x "
          f"{len(study.motions)} motions x {len(study.controllers)} controllers x {len(study.methods)} methods"
          f"{f', first {args.limit}' if args.limit else ''}) on {executor.describe()}", flush=True)
    rows, result = run_study(study, cases, executor, log)
    wall = time.perf_counter() - t0
    write_csv(rows, columns_for(study), args.out / "results.csv")
    summary = {"study": study.name, "spec": str(args.spec), "cases": len(rows), "failed": len(result.failures),
               "wall_s": wall, "cases_per_s": len(rows) / wall, "executor": result.backend,
               "primary_metric": study.primary, "by_controller_method": summarize_rows(rows, study.primary)}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    made = []
    if not args.no_figures and any(r["status"] == "ok" for r in rows):
        from controller.study import plots
        made = plots.all_figures(rows, study, args.out)
    print(f"sweep done: {len(rows) - len(result.failures)} of {len(rows)} cases in {wall:.1f} s; wrote "
          + ", ".join(str(args.out / n) for n in ["results.csv", "summary.json"] + [p.name for p in made]))
    if result.failures:
        print(f"sweep: {len(result.failures)} cases failed (causes above and in results.csv)", flush=True)
        return 1
    return 0
