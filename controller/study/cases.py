"""Running one study case: the plant variant, the motion, and a case runner per method.

:func:`run_study_case` is the function the executor maps over a sweep.  It builds the case's
plant (nominal plant_sim/params.toml with the case's values put in by ``dataclasses.replace``),
prepares its motion, and hands a :class:`CaseSetup` to the runner registered for the case's
method.  ``paper`` runs the controller as the campaign does; other methods (identification and
compensation, drive iteration) register with one line::

    register_method("comp", run_comp, metrics=("nrms_strong_pct",))

A runner returns a dict of metric values; the row keeps those the study asks for.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from controller.study.spec import MotionSpec, StudyCase

#: Metric name -> what it is.  A method may add its own when it registers.
METRICS: dict[str, str] = {
    "nrms_time_pct": "RMS error / max|desired| over the prepared record [%] (the paper's column)",
    "freq_error": "PSD error, controller.metrics.freq_error [g^2/Hz]",
    "peak_error_pct": "|peak achieved - peak desired| / peak desired [%]",
    "convergence_s": "time until the windowed error ratio settles [s]",
    "peak_disp_m": "largest table displacement [m]",
    "peak_valve_cmd_v": "largest valve command [V]",
}


@dataclass(frozen=True)
class CaseSetup:
    """What a case runner gets: the case and everything built from it."""
    case: StudyCase
    plant: object            # plant_sim.params.PlantParams
    mass_kg: float
    damage_pct: float
    desired_m_s2: np.ndarray
    params: object           # controller.params.ControllerParams
    dt_s: float


CaseRunner = Callable[[CaseSetup], dict]
METHODS: dict[str, CaseRunner] = {}


def register_method(name: str, runner: CaseRunner, metrics: dict[str, str] | tuple[str, ...] = ()) -> None:
    """Make ``name`` usable in a study file's ``methods``; ``metrics`` it adds to METRICS."""
    METHODS[name] = runner
    for m in metrics:
        METRICS.setdefault(m, metrics[m] if isinstance(metrics, dict) else m)


# -- building a case ------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def prepared_motion(motion: MotionSpec, scale: float, rate_hz: float, records_dir: str | None):
    """The study motion prepared as the desired table motion (cached per worker process)."""
    from controller.motion import prepare, resolve
    from controller.motion.synthetic import SYNTHETIC_DT_S, GB50011Spectrum, synthesize
    from controller.study.spec import _ENVELOPE_FRACTIONS

    if motion.record is not None:
        gm = resolve(motion.record, records_dir)
    else:
        d = motion.duration_s
        rise, strong, decay = _ENVELOPE_FRACTIONS
        gm = synthesize(GB50011Spectrum(*motion.spectrum), d, SYNTHETIC_DT_S, motion.seed,
                        (rise * d, strong * d, decay / d), name=motion.name)
    return prepare(gm, rate_hz, scale=scale)


def auto_scale(motion: MotionSpec, rate_hz: float, records_dir: str | None, heaviest_kg: float) -> float:
    """1 where the nominal table can follow the motion with the heaviest specimen, else the
    campaign's SCALE_MARGIN x the largest feasible scale (controller.campaign.record_scales)."""
    from controller.campaign import SCALE_MARGIN
    from controller.motion import check_feasibility
    from controller.motion.feasibility import InfeasibleRecord
    from drivers.rig import default_rig

    try:
        check_feasibility(prepared_motion(motion, 1.0, rate_hz, records_dir), default_rig(), heaviest_kg)
        return 1.0
    except InfeasibleRecord as exc:
        return round(SCALE_MARGIN * exc.max_scale, 3)


def plant_for(values: dict[str, float]):
    """(PlantParams, specimen mass kg, damage %) of a case's plant values."""
    from plant_sim.params import load_plant_params

    nominal = load_plant_params()
    changes: dict[str, dict[str, float]] = {}
    mass_kg, damage_pct, noise = 0.0, 0.0, 1.0
    for key, v in values.items():
        if key == "specimen.mass_kg":
            mass_kg = v
        elif key == "specimen.damage_pct":
            damage_pct = v
        elif key == "sensors.noise_scale":
            noise = v
        elif key == "valve.bandwidth_hz":
            changes.setdefault("valve", {})["natural_freq_rad_s"] = 2.0 * math.pi * v
        else:
            section, name = key.split(".")
            changes.setdefault(section, {})[name] = int(v) if name == "substeps" else v
    if noise != 1.0:
        s = nominal.sensors
        changes.setdefault("sensors", {}).update(lvdt_noise_m=noise * s.lvdt_noise_m,
                                                 accel_noise_m_s2=noise * s.accel_noise_m_s2,
                                                 dp_noise_pa=noise * s.dp_noise_pa)
    return nominal.with_changes(**changes), mass_kg, damage_pct


def setup_for(case: StudyCase) -> CaseSetup:
    from controller.params import load_controller_params
    plant, mass_kg, damage_pct = plant_for(dict(case.plant))  # values checked by the study file's parser
    return CaseSetup(case, plant, mass_kg, damage_pct,
                     prepared_motion(case.motion, case.scale, case.rate_hz, case.records_dir).acc_m_s2,
                     load_controller_params(tuned_path=case.tuned_path), 1.0 / case.rate_hz)


def drive(setup: CaseSetup, controller):
    """Run a loaded controller on the case's plant; with damage, the specimen loses
    ``damage_pct`` of its stiffness halfway through the record.  Returns a RunResult."""
    from controller.runner import RunResult, run_case
    from drivers.sim import InProcessDriver

    drv = InProcessDriver(setup.case.rate_hz, setup.mass_kg, seed=setup.case.seed, params=setup.plant)
    if setup.damage_pct <= 0.0:
        return run_case(controller, drv, record_signals=False)
    n = controller.n_samples
    first = run_case(controller, drv, n // 2, record_signals=False)
    drv.plant.set_specimen_stiffness_scale(1.0 - setup.damage_pct / 100.0)
    second = run_case(controller, drv, n - n // 2, record_signals=False)
    cat = lambda a, b: np.concatenate([a, b])  # noqa: E731
    return RunResult(cat(first.t_s, second.t_s), setup.desired_m_s2[:n].copy(), cat(first.disp_m, second.disp_m),
                     cat(first.acc_m_s2, second.acc_m_s2), cat(first.dp_pa, second.dp_pa),
                     cat(first.valve_cmd_v, second.valve_cmd_v), first.signals, first.signal_names)


def standard_metrics(res, dt_s: float) -> dict:
    from controller.metrics import summarize
    return {**summarize(res.desired_m_s2, res.acc_m_s2, dt_s),
            "peak_disp_m": float(np.max(np.abs(res.disp_m))),
            "peak_valve_cmd_v": float(np.max(np.abs(res.valve_cmd_v)))}


def run_paper(setup: CaseSetup) -> dict:
    """The controller as the paper and the campaign run it: tuned gains, one pass."""
    from controller.api import build_controller
    ctrl = build_controller(setup.case.controller, setup.dt_s, params=setup.params)
    ctrl.load(setup.desired_m_s2)
    return standard_metrics(drive(setup, ctrl), setup.dt_s)


register_method("paper", run_paper)


def run_study_case(case: StudyCase, metrics: tuple[str, ...] | None = None) -> dict:
    """One results row: the case's identity, its plant values and the metrics."""
    if case.method not in METHODS:
        raise ValueError(f"unknown method {case.method!r}; registered: {', '.join(METHODS)}")
    values = METHODS[case.method](setup_for(case))
    keep = metrics if metrics is not None else tuple(values)
    missing = [m for m in keep if m not in values]
    if missing:
        raise ValueError(f"method {case.method!r} does not compute {', '.join(missing)}")
    return {"case": case.index, "sample": case.sample, "motion": case.motion.name, "scale": case.scale,
            "controller": case.controller, "method": case.method, "seed": case.seed,
            **dict(case.plant), **{m: float(values[m]) for m in keep}}


@dataclass(frozen=True)
class RowFunction:
    """Picklable ``case -> row`` keeping the study's metrics, for the executor."""
    metrics: tuple[str, ...]

    def __call__(self, case: StudyCase) -> dict:
        return run_study_case(case, self.metrics)
