"""The paper's simulation campaign: 10 motions x 5 specimen masses x 4 controllers.

Each case runs the controller object built by :func:`controller.api.build_controller` against
:class:`drivers.sim.InProcessDriver` through :func:`controller.runner.run_case`, the same
cycle the lockstep service runs.  Cases are independent and run on the study executor.

Case conventions (the same for every controller, so comparisons are fair):

* the motion is prepared by :func:`controller.motion.prepare` with its defaults;
* a record is run at full scale unless the feasibility check finds it infeasible for the
  heaviest specimen; then it runs at the largest feasible scale times ``SCALE_MARGIN`` for every
  mass and controller (a lab scales a record once for a test series);
* the sensor-noise seed depends on (record, mass) only, so the four controllers of one case
  see the same noise (``Case.seed``: CRC-32 of ``"record/mass"``); the runs of the
  identification, compensation and iteration methods each draw a fresh seed
  (:func:`controller.accuracy.seeds.run_seed`), so that no method can learn the noise;
* after the motion the table is returned to centre (:mod:`controller.recentre`); its final
  displacement and settling time are summary columns.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Iterable

import numpy as np

MASSES_KG = (0.0, 600.0, 2500.0, 7500.0, 10000.0)
#: Extra margin on the feasibility check's largest scale.  The check assumes perfect tracking
#: of the prepared motion; a real controller's table travels up to ~20 % further at low
#: frequency (the reference model and the generator are high-passes, not pure integrators),
#: and the service's supervisor stops 20 mm inside the stroke.
SCALE_MARGIN = 0.8
#: Cases whose traces feed the figures in the manner of the paper's Figures 6-10.
FIGURE_CASES = {("northridge", 7500.0), ("taft", 7500.0)}
#: Figure 10 is also run from neutral initial gains (see Case.cold_start).
COLD_START_CASE = ("northridge", 7500.0)


@dataclass(frozen=True)
class Case:
    record: str
    mass_kg: float
    controller: str
    scale: float = 1.0
    rate_hz: float = 1000.0
    records_dir: str | None = None
    keep_traces: bool = False
    noise_seed: int | None = None
    #: Start the adaptive gains from neutral values (K_p = 0, K_u = 1) instead of the tuned
    #: ones: the "inappropriate initial parameters" of the paper's Figure 10 discussion.
    cold_start: bool = False
    #: ``paper`` (the controller alone), ``comp`` (single-pass compensation identified per
    #: case) or ``iter`` (drive iteration); see controller.accuracy.methods.
    method: str = "paper"
    #: Plant variant (plant_sim/params_variants.py): ``committed`` or an ablation/perturbation.
    plant: str = "committed"
    #: ``paper`` inner loop, or ``retuned`` (K_af = K_ar raised, controller/accuracy/retune.py).
    inner: str = "paper"
    #: Online adaptive feedforward on top of the compensation (method ``comp``).
    adaptive: bool = False
    #: Specimen stiffness -40 % halfway through the record.
    damage: bool = False
    #: Amplitude of the iterations (method ``iter``); the test then runs at full level.
    iteration_scale: float = 1.0

    @property
    def seed(self) -> int:
        """Sensor-noise seed: explicit, or derived from (record, mass) only."""
        if self.noise_seed is not None:
            return self.noise_seed
        return zlib.crc32(f"{self.record}/{self.mass_kg:.0f}".encode())


@lru_cache(maxsize=32)
def _prepared(record: str, scale: float, rate_hz: float, records_dir: str | None):
    from controller.motion import prepare, resolve
    return prepare(resolve(record, records_dir), rate_hz, scale=scale)


def run_one(case: Case, motion=None) -> dict:
    """Run one case; returns its summary row (and traces when ``keep_traces``).

    ``motion`` (a PreparedMotion) overrides resolving ``case.record`` by name, for records
    that need reader options (units, dt) the case does not carry.
    """
    from controller.api import build_controller
    from controller.metrics import summarize
    from controller.runner import run_case
    from drivers.sim import InProcessDriver

    if case.method != "paper":
        from controller.accuracy.methods import run_method
        return run_method(case, motion)
    t0 = time.perf_counter()
    if motion is None:
        motion = _prepared(case.record, case.scale, case.rate_hz, case.records_dir)
    params = None
    if case.cold_start:
        import dataclasses
        from controller.params import load_controller_params
        base = load_controller_params()
        params = dataclasses.replace(base, mrac_gains=dataclasses.replace(
            base.mrac_gains, kp0_disp=0.0, kp0_vel=0.0, ku0=1.0))
    if case.inner == "retuned":
        from controller.accuracy.retune import retuned_controller_params
        params = retuned_controller_params(params)
    ctrl = build_controller(case.controller, 1.0 / case.rate_hz, params=params)
    ctrl.load(motion.acc_m_s2)
    if case.plant == "committed":
        drv = InProcessDriver(case.rate_hz, case.mass_kg, seed=case.seed)
    else:
        from controller.accuracy.methods import make_driver
        drv = make_driver(case, case.seed)
    res = run_case(ctrl, drv, record_signals=case.keep_traces)
    row = {"record": case.record, "mass_kg": case.mass_kg, "controller": case.controller,
           "method": "paper", "plant": case.plant, "inner": case.inner, "scale": case.scale, "seed": case.seed, "cold_start": case.cold_start,
           **summarize(res.desired_m_s2, res.acc_m_s2, 1.0 / case.rate_hz, res.truth_acc_m_s2),
           "peak_disp_m": float(np.max(np.abs(res.disp_m))),
           "peak_valve_cmd_v": float(np.max(np.abs(res.valve_cmd_v))),
           "duration_s": float(res.t_s[-1]), **recentre_columns(res),
           "wall_s": time.perf_counter() - t0}
    if ctrl.kind in ("mrac", "mrac+tvc") and case.keep_traces:
        row["final_gains"] = dict(zip(("kp_disp_1_s2", "kp_vel_1_s", "ku"), ctrl.adaptive_gains))
    if case.keep_traces:
        row["traces"] = {"t_s": res.t_s, "desired_m_s2": res.desired_m_s2, "acc_m_s2": res.acc_m_s2,
                         "disp_m": res.disp_m, "valve_cmd_v": res.valve_cmd_v,
                         **{n: res.signal(n) for n in ("kp_disp_1_s2", "kp_vel_1_s", "ku", "r_d_m")}}
    return row


def recentre_columns(res) -> dict:
    """The summary columns of the return to centre after the motion (controller.recentre)."""
    rc = res.meta.get("recentre")
    if rc is None:
        return {}
    return {"recentre_final_disp_m": rc["final_disp_m"], "recentre_settled_s": rc["settled_s"]}


def record_scales(records: Iterable[str], rate_hz: float, records_dir: str | None,
                  heaviest_kg: float) -> dict[str, float]:
    """Scale per record: 1.0 where feasible, else SCALE_MARGIN x the largest feasible scale."""
    from controller.motion import check_feasibility, prepare, resolve
    from controller.motion.feasibility import InfeasibleRecord
    from drivers.rig import default_rig

    rig = default_rig()
    scales = {}
    for rec in records:
        prepared = prepare(resolve(rec, records_dir), rate_hz)
        try:
            check_feasibility(prepared, rig, heaviest_kg)
            scales[rec] = 1.0
        except InfeasibleRecord as exc:
            scales[rec] = round(SCALE_MARGIN * exc.max_scale, 3)
    return scales


def build_cases(records: Iterable[str], masses: Iterable[float], controllers: Iterable[str],
                scales: dict[str, float], rate_hz: float, records_dir: str | None) -> list[Case]:
    """Every (record, mass, controller) case, plus the cold-start pair of Figure 10."""
    masses = tuple(float(m) for m in masses)
    controllers = tuple(controllers)
    cases = []
    for rec in records:
        for m in masses:
            for kind in controllers:
                keep = (rec, float(m)) in FIGURE_CASES
                cases.append(Case(rec, float(m), kind, scales[rec], rate_hz, records_dir, keep))
    rec, m = COLD_START_CASE
    if rec in scales and m in masses:
        for kind in ("mrac", "mrac+tvc"):
            if kind in controllers:
                cases.append(Case(rec, m, kind, scales[rec], rate_hz, records_dir, True, cold_start=True))
    return cases


#: The accuracy methods of ``--methods`` besides ``paper``, run with this controller.
METHOD_CONTROLLER = "mrac+tvc"
#: Robustness checks: damage at this mass, perturbed plants at this one.
DAMAGE_MASS_KG = 7500.0
PERTURBED_MASS_KG = 10000.0


def build_method_cases(records: Iterable[str], masses: Iterable[float], methods: Iterable[str],
                       scales: dict[str, float], rate_hz: float, records_dir: str | None,
                       robustness: bool = False) -> list[Case]:
    """The ``comp`` and ``iter`` cases of every record and mass (mrac+tvc), and with
    ``robustness`` the damage cases (with comp: fixed and adaptive, with and without damage,
    at 7.5 t) and the perturbed-plant cases (with iter: uncompensated and iter at 10 t)."""
    from plant_sim.params_variants import PERTURBED

    methods = [m for m in methods if m != "paper"]
    cases = [Case(rec, float(m), METHOD_CONTROLLER, scales[rec], rate_hz, records_dir, method=meth)
             for meth in methods for rec in records for m in masses]
    if robustness:
        for rec in records:
            kw = dict(scale=scales[rec], rate_hz=rate_hz, records_dir=records_dir)
            if "comp" in methods:
                cases += [Case(rec, DAMAGE_MASS_KG, METHOD_CONTROLLER, method="comp", adaptive=a, damage=d, **kw)
                          for a, d in ((False, True), (True, False), (True, True))]
                if DAMAGE_MASS_KG not in masses:
                    cases.append(Case(rec, DAMAGE_MASS_KG, METHOD_CONTROLLER, method="comp", **kw))
            if "iter" in methods:
                for v in PERTURBED:
                    cases += [Case(rec, PERTURBED_MASS_KG, METHOD_CONTROLLER, method=meth, plant=v, **kw)
                              for meth in ("paper", "iter")]
    return cases


def run_cases(cases: list[Case], jobs: int | None = None,
              progress: Callable[[int, int, dict], None] | None = None, executor=None) -> list[dict]:
    """Run cases on the study executor (controller.study.executor; default: a local Dask
    cluster of ``jobs`` workers, else a process pool), in case order.  A case that fails is
    reported by the executor and left out; the others' rows are kept."""
    from controller.study.executor import Executor
    run = (executor or Executor(jobs=jobs)).map(
        run_one, cases, labels=[f"{c.record}/{c.mass_kg:.0f} kg/{c.controller}" for c in cases],
        progress=(lambda n, total, i, row: progress(n, total, row) if isinstance(row, dict) else None)
        if progress else None)
    return run.succeeded
