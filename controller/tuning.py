"""``shaketable tune``: tune the MRAC and the TVC baseline as the paper tunes its MRAC.

Tsai et al. (2018), Numerical Simulations: the MRAC parameters were optimised by a genetic
algorithm on the bare table (m_s = 0) driven by the synthetic motion NAcc1, minimising the
time-domain RMS tracking error, and then used unchanged for every record and mass.  Here
scipy's differential evolution plays the GA.  ``tvc-tuned`` gets the same optimiser, the
same budget (function evaluations), the same case and the same objective, so the comparison
between an adaptive outer loop and a better-tuned fixed-gain loop is fair.

The result is written to ``controller/params/tuned.toml`` (or ``--out``) and committed.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from pathlib import Path

import numpy as np

from controller.params import TUNED_PATH, ControllerParams, MRACGains, TVCGains, load_controller_params
from controller.study.executor import Executor, add_executor_arguments, executor_from_args

#: Search spaces: name, lower, upper, and whether the search runs on log10 of the value.
MRAC_SPACE = (
    ("gamma_p_disp", -2.0, 3.0, True),
    ("gamma_p_vel", -2.0, 3.0, True),
    ("gamma_u", -2.0, 3.0, True),
    ("sigma", -3.0, 0.0, True),
    ("kp0_disp", -15.0, 5.0, False),
    ("kp0_vel", -6.0, 3.0, False),
    ("ku0", 0.5, 1.5, False),
    ("preview_s", 0.0, 0.020, False),
)
TVC_SPACE = (
    ("k_df", 1.0, 150.0, False),
    ("k_dr", 1.0, 150.0, False),
    ("k_vr", 0.0, 6.0, False),
    ("k_vf", 0.0, 6.0, False),
    ("k_ar", 0.0, 0.03, False),
    ("k_af", 0.0, 0.03, False),
    ("k_pf_v_mpa", 0.0, 0.5, False),
    ("preview_s", 0.0, 0.020, False),
)
TUNE_CASE = {"record": "nacc1", "mass_kg": 0.0}
#: An evaluation that goes unstable or leaves the stroke scores this (NRMS in %).
PENALTY_PCT = 1000.0


def mrac_space(params: ControllerParams):
    """MRAC_SPACE with the initial K_p kept inside the projection box (controllers.kp_box)."""
    from controller.controllers import kp_box
    (lo1, hi1), (lo2, hi2) = kp_box(params)
    box = {"kp0_disp": (lo1, hi1), "kp0_vel": (lo2, hi2)}
    out = []
    for name, lo, hi, log in MRAC_SPACE:
        if name in box:
            lo, hi = max(lo, box[name][0]), min(hi, box[name][1])
        out.append((name, lo, hi, log))
    return tuple(out)


def space_for(which: str, params: ControllerParams):
    return mrac_space(params) if which == "mrac" else TVC_SPACE


def decode(space, x) -> dict[str, float]:
    return {name: (10.0 ** v if log else float(v)) for (name, _, _, log), v in zip(space, x)}


def _with_candidate(params: ControllerParams, which: str, values: dict[str, float]) -> ControllerParams:
    if which == "mrac":
        return dataclasses.replace(params, mrac_gains=dataclasses.replace(params.mrac_gains, **values))
    return dataclasses.replace(params, tvc_tuned=dataclasses.replace(params.tvc_tuned, **values))


@functools.lru_cache(maxsize=4)
def _worker_state(records_dir: str | None, rate_hz: float) -> dict:
    """The prepared motion and the base parameters, loaded once per worker process."""
    from controller.motion import prepare, resolve
    motion = prepare(resolve(TUNE_CASE["record"], records_dir), rate_hz)
    return {"desired": motion.acc_m_s2, "rate_hz": rate_hz, "params": load_controller_params()}


def evaluate(which: str, x: np.ndarray, records_dir: str | None = None, rate_hz: float = 1000.0) -> float:
    """Objective: time-domain NRMS [%] of the candidate on the bare table with NAcc1."""
    from controller.api import build_controller
    from controller.metrics import nrms_time_pct
    from controller.runner import run_case
    from drivers.sim import InProcessDriver

    state = _worker_state(records_dir, rate_hz)
    space = space_for(which, state["params"])
    params = _with_candidate(state["params"], which, decode(space, x))
    kind = "mrac+tvc" if which == "mrac" else "tvc-tuned"
    ctrl = build_controller(kind, 1.0 / rate_hz, params=params)
    ctrl.load(state["desired"])
    drv = InProcessDriver(rate_hz, TUNE_CASE["mass_kg"], seed=tune_seed())
    res = run_case(ctrl, drv, record_signals=False)
    stroke = drv.params.table.stroke_m
    if not np.all(np.isfinite(res.acc_m_s2)) or np.max(np.abs(res.disp_m)) >= 0.98 * stroke:
        return PENALTY_PCT
    return float(min(nrms_time_pct(res.desired_m_s2, res.acc_m_s2), PENALTY_PCT))


def tune_seed() -> int:
    """Sensor-noise seed of the tuning case (fixed, so the objective is deterministic)."""
    return 12345


class _Objective:
    """Picklable objective for the study executor's workers."""

    def __init__(self, which: str, records_dir: str | None, rate_hz: float):
        self.which, self.records_dir, self.rate_hz = which, records_dir, rate_hz

    def __call__(self, x):
        return evaluate(self.which, np.asarray(x), self.records_dir, self.rate_hz)


def executor_map(executor: Executor, penalty: float = PENALTY_PCT):
    """A ``workers=`` map for differential evolution on the study executor: one case per
    candidate, and a candidate whose evaluation failed scores ``penalty``."""
    def map_(func, population):
        run = executor.map(func, list(population))
        return [penalty if r is None else r for r in run.results]
    return map_


def tune_one(which: str, budget: int, seed: int, executor: Executor | int, records_dir: str | None,
             rate_hz: float, log=print, objective=None, workers=None) -> tuple[dict[str, float], float, int]:
    """Differential evolution with ``budget`` objective evaluations; returns (values, NRMS, evals).

    ``objective`` and ``workers`` (a map over a population) replace the paper-protocol
    objective and its executor map; robust tuning (controller.study.robust) uses them.
    """
    from scipy.optimize import differential_evolution

    space = space_for(which, load_controller_params())
    bounds = [(lo, hi) for _, lo, hi, _ in space]
    dim = len(space)
    popsize = 5
    pop = popsize * dim
    maxiter = max(1, budget // pop - 1)
    t0 = time.perf_counter()
    gen = [0]

    def progress(xk, convergence=None):
        gen[0] += 1
        log(f"  {which}: generation {gen[0]}/{maxiter}, {time.perf_counter() - t0:.0f} s elapsed")
        return False

    if isinstance(executor, int):
        executor = Executor(jobs=executor)
    with executor:
        result = differential_evolution(
            objective or _Objective(which, records_dir, rate_hz), bounds, maxiter=maxiter, popsize=popsize,
            seed=seed, tol=0.0, mutation=(0.5, 1.0), recombination=0.7, polish=False, init="latinhypercube",
            updating="deferred", workers=workers or executor_map(executor), callback=progress)
    return decode(space, result.x), float(result.fun), int(result.nfev)


def _fmt(v: float) -> str:
    return repr(float(v))


PAPER_PROTOCOL_HEADER = ("# Written by `shaketable tune` (controller/tuning.py).  Tuned once on the bare table",
                         "# with NAcc1 (time-domain NRMS), then used unchanged for every record and mass.")


def write_tuned(path: Path, tvc: dict[str, float], mrac: dict[str, float], meta: dict,
                header: tuple[str, ...] = PAPER_PROTOCOL_HEADER) -> None:
    lines = [*header,
             f"# {meta['when']}: differential evolution, budget {meta['budget']} evaluations each,",
             f"# seed {meta['seed']}, {meta['rate_hz']:.0f} Hz.", "", "[tvc_tuned]"]
    lines += [f"{k} = {_fmt(v)}" for k, v in tvc.items()]
    lines += ["", "[mrac_gains]"]
    lines += [f"{k} = {_fmt(v)}" for k, v in mrac.items()]
    lines += ["", "[tuning]", f"budget_evaluations = {meta['budget']}", f"seed = {meta['seed']}",
              f"nrms_tvc_tuned_pct = {_fmt(meta['nrms_tvc'])}", f"nrms_mrac_tvc_pct = {_fmt(meta['nrms_mrac'])}", ""]
    path.write_text("\n".join(lines))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budget", type=int, default=400,
                   help="objective evaluations for EACH of the two tunings (default 400)")
    p.add_argument("--seed", type=int, default=2018, help="optimiser seed (default 2018)")
    add_executor_arguments(p)
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default 1000)")
    p.add_argument("--records-dir", default=None,
                   help="ground-motion folder (not needed: NAcc1 is synthetic)")
    p.add_argument("--only", choices=("mrac", "tvc"), default=None,
                   help="tune only one of the two (the other keeps its current values)")
    p.add_argument("--out", type=Path, default=None,
                   help=f"parameter file to write (default {TUNED_PATH}; with --robust, tuned_robust.toml beside it)")
    p.add_argument("--robust", action="store_true",
                   help="robust mode: minimise a statistic of NRMS over a family of plants and training motions "
                        "(controller/study/robust.py); writes a separate file")
    p.add_argument("--family", type=Path, default=None,
                   help="with --robust: the family, a study file (default deploy/studies/robust_tune.toml)")
    p.add_argument("--statistic", default="q90",
                   help="with --robust: mean, or a quantile qNN such as q90 (default q90)")


def run(args: argparse.Namespace) -> int:
    if args.budget < 20:
        raise ValueError("--budget must be at least 20 evaluations")
    if args.robust:
        from controller.study import robust
        return robust.run(args)
    if args.family is not None:
        raise ValueError("--family needs --robust")
    args.out = args.out or TUNED_PATH
    current = load_controller_params()
    tvc = {f.name: getattr(current.tvc_tuned, f.name) for f in dataclasses.fields(TVCGains)}
    mrac = {f.name: getattr(current.mrac_gains, f.name) for f in dataclasses.fields(MRACGains)}
    meta = {"budget": args.budget, "seed": args.seed, "rate_hz": args.rate_hz,
            "when": time.strftime("%Y-%m-%d"),
            "nrms_tvc": current.tuning.nrms_tvc_tuned_pct if current.tuning else 0.0,
            "nrms_mrac": current.tuning.nrms_mrac_tvc_pct if current.tuning else 0.0}
    executor = executor_from_args(args)
    for which in ("tvc", "mrac"):
        if args.only and args.only != which:
            continue
        print(f"tuning {'tvc-tuned' if which == 'tvc' else 'mrac (inside mrac+tvc)'} on the bare table "
              f"with NAcc1: budget {args.budget} evaluations, {executor.describe()}", flush=True)
        values, nrms, nfev = tune_one(which, args.budget, args.seed, executor, args.records_dir,
                                      args.rate_hz, log=lambda m: print(m, flush=True))
        print(f"  best NRMS {nrms:.3f} % after {nfev} evaluations: "
              + ", ".join(f"{k}={v:.4g}" for k, v in values.items()), flush=True)
        if which == "tvc":
            tvc.update(values)
            meta["nrms_tvc"] = nrms
        else:
            mrac.update(values)
            meta["nrms_mrac"] = nrms
    write_tuned(args.out, tvc, mrac, meta)
    print(f"wrote {args.out}")
    return 0


