"""``shaketable tune --robust``: gains that do well over a family of plants, not one plant.

The paper tunes on one case (bare table, NAcc1; controller/tuning.py) and that committed
tuning stays as it is.  Robust tuning runs the same differential evolution, budget and search
spaces, but a candidate's score is a statistic (``mean`` or a quantile such as ``q90``) of its
time-domain NRMS over a *family*: a study file (controller.study.spec) whose plant samples and
training motions are crossed.  The training motions must not be the campaign's records, so
the campaign stays a test on motions the gains never saw (deploy/studies/robust_tune.toml
uses synthetic motions with other seeds).

Each generation's population x family cases run as one map on the study executor.  The result
goes to a separate file (default controller/params/tuned_robust.toml), used only when asked
for: ``shaketable sweep --tuned controller/params/tuned_robust.toml`` or
``load_controller_params(tuned_path=...)``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.params import PARAMS_DIR, TUNED_PATH, MRACGains, TVCGains, load_controller_params
from controller.study.executor import Executor
from controller.study.spec import StudyCase, Study

ROBUST_PATH = PARAMS_DIR / "tuned_robust.toml"
DEFAULT_FAMILY = Path(__file__).resolve().parents[2] / "deploy" / "studies" / "robust_tune.toml"
_STATISTIC = re.compile(r"^(mean|q(\d{1,2}))$")


def check_statistic(text: str) -> str:
    m = _STATISTIC.match(text)
    if not m or (m.group(2) and not 0 < int(m.group(2)) < 100):
        raise ValueError(f"--statistic: expected mean or qNN (a quantile, e.g. q90), got {text!r}")
    return text


def statistic(values, which: str) -> float:
    """``mean`` or the quantile ``qNN`` (numpy's default linear interpolation) of the values."""
    v = np.asarray(values, dtype=float)
    return float(np.mean(v)) if which == "mean" else float(np.quantile(v, int(which[1:]) / 100.0))


def training_cases(family: Study, records_dir: str | None, tuned_path: str | None) -> list[StudyCase]:
    """One case per plant sample x training motion (the family's controllers/methods do not
    matter: the tuner sets the controller).  Refuses the campaign's records."""
    from controller.motion import PAPER_MOTIONS
    from controller.motion.synthetic import NACC_CASES, NACC_DURATION_S
    from controller.study.cases import auto_scale

    for m in family.motions:
        nacc_like = m.spectrum is not None and any(
            m.seed == seed and tuple(m.spectrum) == (sp.intensity, sp.site_class, sp.design_group)
            and m.duration_s == NACC_DURATION_S for sp, seed in NACC_CASES.values())
        if (m.record or "").lower() in PAPER_MOTIONS or nacc_like:
            raise ValueError(f"{family.origin}: motions: {m.name} is one of the campaign's records; "
                             "robust tuning must train on other motions")
    scales = {m.name: family.scale or auto_scale(m, family.rate_hz, records_dir, family.heaviest_mass_kg())
              for m in family.motions}
    one = dataclasses.replace(family, controllers=family.controllers[:1], methods=("paper",))
    return one.cases(scales, records_dir, tuned_path)


@dataclass(frozen=True)
class Task:
    """One candidate on one family case (picklable, for the executor)."""
    which: str
    x: tuple[float, ...]
    case: StudyCase


def evaluate_task(task: Task) -> float:
    """NRMS [%] of the candidate on the case's plant and motion (PENALTY_PCT if it fails)."""
    from controller.api import build_controller
    from controller.metrics import nrms_time_pct
    from controller.study.cases import drive, setup_for
    from controller.tuning import PENALTY_PCT, _with_candidate, decode, space_for

    setup = setup_for(task.case)
    params = _with_candidate(setup.params, task.which, decode(space_for(task.which, setup.params), task.x))
    kind = "mrac+tvc" if task.which == "mrac" else "tvc-tuned"
    ctrl = build_controller(kind, setup.dt_s, params=params)
    ctrl.load(setup.desired_m_s2)
    res = drive(setup, ctrl)
    if not np.all(np.isfinite(res.acc_m_s2)) or np.max(np.abs(res.disp_m)) >= 0.98 * setup.plant.table.stroke_m:
        return PENALTY_PCT
    return float(min(nrms_time_pct(res.desired_m_s2, res.acc_m_s2), PENALTY_PCT))


@dataclass(frozen=True)
class FamilyObjective:
    """x -> statistic of NRMS over the family, run in this process (DE's own fallback)."""
    which: str
    cases: tuple[StudyCase, ...]
    stat: str

    def __call__(self, x) -> float:
        return statistic([evaluate_task(Task(self.which, tuple(map(float, x)), c)) for c in self.cases], self.stat)


def population_map(executor: Executor, objective: FamilyObjective):
    """A ``workers=`` map for differential evolution: every candidate x every family case in
    one executor map; a failed task scores the penalty."""
    from controller.tuning import PENALTY_PCT

    def map_(_func, population):
        xs = [tuple(map(float, x)) for x in population]
        tasks = [Task(objective.which, x, c) for x in xs for c in objective.cases]
        run = executor.map(evaluate_task, tasks, [f"candidate {i // len(objective.cases)}, {t.case.label}"
                                                  for i, t in enumerate(tasks)])
        nrms = np.array([PENALTY_PCT if r is None else r for r in run.results]).reshape(len(xs), -1)
        return [statistic(row, objective.stat) for row in nrms]
    return map_


def run(args) -> int:
    """The ``--robust`` mode of ``shaketable tune``."""
    import time
    from controller.study.executor import executor_from_args
    from controller.study.spec import load_study
    from controller.tuning import write_tuned, tune_one

    out = Path(args.out) if args.out else ROBUST_PATH
    if out.resolve() == TUNED_PATH.resolve():
        raise ValueError(f"--out: {TUNED_PATH} holds the paper-protocol tuning; robust tuning writes elsewhere")
    stat = check_statistic(args.statistic)
    family_path = Path(args.family) if args.family else DEFAULT_FAMILY
    family = load_study(family_path)
    executor = executor_from_args(args)
    cases = tuple(training_cases(family, args.records_dir, None))
    current = load_controller_params()
    tvc = {f.name: getattr(current.tvc_tuned, f.name) for f in dataclasses.fields(TVCGains)}
    mrac = {f.name: getattr(current.mrac_gains, f.name) for f in dataclasses.fields(MRACGains)}
    meta = {"budget": args.budget, "seed": args.seed, "rate_hz": family.rate_hz, "when": time.strftime("%Y-%m-%d"),
            "nrms_tvc": float("nan"), "nrms_mrac": float("nan")}
    with executor:
        for which in ("tvc", "mrac"):
            if args.only and args.only != which:
                continue
            print(f"robust tuning of {'tvc-tuned' if which == 'tvc' else 'mrac (inside mrac+tvc)'}: {stat} of NRMS "
                  f"over {len(cases)} family cases ({family_path.name}), budget {args.budget} evaluations, "
                  f"{executor.describe()}", flush=True)
            objective = FamilyObjective(which, cases, stat)
            values, score, nfev = tune_one(which, args.budget, args.seed, executor, args.records_dir, family.rate_hz,
                                           log=lambda m: print(m, flush=True), objective=objective,
                                           workers=population_map(executor, objective))
            print(f"  best {stat} NRMS {score:.3f} % after {nfev} evaluations: "
                  + ", ".join(f"{k}={v:.4g}" for k, v in values.items()), flush=True)
            (tvc if which == "tvc" else mrac).update(values)
            meta["nrms_tvc" if which == "tvc" else "nrms_mrac"] = score
    for key, which in (("nrms_tvc", "tvc"), ("nrms_mrac", "mrac")):
        if not np.isfinite(meta[key]):  # the one not tuned: score the committed values on the family
            meta[key] = FamilyObjective(which, cases, stat)(_current_x(which, current))
    header = ("# Written by `shaketable tune --robust` (controller/study/robust.py): robust gains, used only",
              "# when asked for (sweep --tuned, load_controller_params(tuned_path=...)).  Objective:",
              f"# {stat} of time-domain NRMS over {len(cases)} cases of {family_path.name}"
              f" ({len(family.plant_samples())} plants x {len(family.motions)} training motions);",
              "# the [tuning] nrms_* values below are that statistic, not a single-case NRMS.")
    write_tuned(out, tvc, mrac, meta, header=header)
    print(f"wrote {out}")
    return 0


def _current_x(which: str, params) -> np.ndarray:
    """The committed values as a point of the search space (log10 where the space is log)."""
    from controller.tuning import space_for
    gains = params.mrac_gains if which == "mrac" else params.tvc_tuned
    return np.array([np.log10(getattr(gains, n)) if log else getattr(gains, n)
                     for n, _, _, log in space_for(which, params)])
