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
  see the same noise.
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
    ctrl = build_controller(case.controller, 1.0 / case.rate_hz, params=params)
    ctrl.load(motion.acc_m_s2)
    drv = InProcessDriver(case.rate_hz, case.mass_kg, seed=case.seed)
    res = run_case(ctrl, drv, record_signals=case.keep_traces)
    row = {"record": case.record, "mass_kg": case.mass_kg, "controller": case.controller,
           "scale": case.scale, "seed": case.seed, "cold_start": case.cold_start,
           **summarize(res.desired_m_s2, res.acc_m_s2, 1.0 / case.rate_hz),
           "peak_disp_m": float(np.max(np.abs(res.disp_m))),
           "peak_valve_cmd_v": float(np.max(np.abs(res.valve_cmd_v))),
           "duration_s": float(res.t_s[-1]), "wall_s": time.perf_counter() - t0}
    if ctrl.kind in ("mrac", "mrac+tvc") and case.keep_traces:
        row["final_gains"] = dict(zip(("kp_disp_1_s2", "kp_vel_1_s", "ku"), ctrl.adaptive_gains))
    if case.keep_traces:
        row["traces"] = {"t_s": res.t_s, "desired_m_s2": res.desired_m_s2, "acc_m_s2": res.acc_m_s2,
                         "disp_m": res.disp_m, "valve_cmd_v": res.valve_cmd_v,
                         **{n: res.signal(n) for n in ("kp_disp_1_s2", "kp_vel_1_s", "ku", "r_d_m")}}
    return row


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
