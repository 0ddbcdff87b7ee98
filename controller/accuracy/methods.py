"""The campaign's accuracy methods, one case at a time: ``comp`` and ``iter``.

:func:`run_method` takes one :class:`controller.campaign.Case` (a plain, picklable value) and
returns its summary row, so any executor can map it.  Per case, as a lab would do it:

1. identify the closed loop with the case's own specimen mounted, on the case's plant
   variant (:mod:`controller.accuracy.identify`), with a fresh sensor-noise seed;
2. ``comp``: play the regularised-inverse drive once (:mod:`controller.accuracy.inverse`),
   or, with ``Case.adaptive``, the same drive corrected online for a changing specimen
   (:mod:`controller.accuracy.tracking`); the valve command passes the flow linearisation
   (:mod:`controller.accuracy.flowlin`), in the identification run as in the test, and its
   load-pressure forecast comes from that identification;
   ``iter``: iterate the drive (:mod:`controller.accuracy.iterate`), each run with a fresh
   seed; the row's metrics are those of the best run, ``iteration_nrms_pct`` every run's.

Nothing is fitted to the test record: the identification signal is band-limited noise, and
every parameter comes from ``controller/accuracy/params.toml``.  ``Case.damage`` lowers the
specimen stiffness by 40 % halfway through the record.
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np

from controller.accuracy.flowlin import FlowLinearised, pressure_forecast
from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.identify import identify, pressure_response
from controller.accuracy.inverse import compensate
from controller.accuracy.iterate import iterate
from controller.accuracy.params import AccuracyParams, load_accuracy_params
from controller.accuracy.seeds import run_seed
from controller.runner import RunResult, run_case
from drivers.sim import InProcessDriver
from plant_sim.params_variants import variant

#: Stiffness left after the damage of ``Case.damage`` (-40 %), applied at half the record.
DAMAGE_STIFFNESS_SCALE = 0.6


class NoComputationDelayDriver(InProcessDriver):
    """The lockstep simulator with the command acting from the sample it was computed on.

    For the ablation study only: a sampled controller cannot do this (it needs the sample
    before it can compute), which is why the committed driver applies it one period later.
    """

    def _read(self, timeout_s):
        # Latch the command written since the last sample before the SYNC advances the plant
        # (on the first SYNC the plant does not advance, so this changes nothing there).
        self.sync.active_v = self._spool_command()
        return super()._read(timeout_s)


def make_driver(case, seed: int) -> InProcessDriver:
    """The simulated rig of ``case`` (its plant variant and specimen) with sensor seed ``seed``."""
    v = variant(case.plant)
    cls = InProcessDriver if v.computation_delay else NoComputationDelayDriver
    return cls(case.rate_hz, case.mass_kg, seed=seed, params=v.params())


def build_case_controller(case, params: AccuracyParams | None = None):
    from controller.api import build_controller
    from controller.accuracy.retune import retuned_controller_params
    ctrl_params = retuned_controller_params() if case.inner == "retuned" else None
    return build_controller(case.controller, 1.0 / case.rate_hz, params=ctrl_params)


def play(ctrl, drive: np.ndarray, driver, damage: bool) -> RunResult:
    """Load ``drive`` and run it; with ``damage`` the specimen loses 40 % of its stiffness at
    half the record."""
    ctrl.load(drive)
    if not damage:
        return run_case(ctrl, driver, record_signals=False)
    n = ctrl.n_samples
    first = run_case(ctrl, driver, n_samples=n // 2, record_signals=False, recentre=False)
    driver.plant.set_specimen_stiffness_scale(DAMAGE_STIFFNESS_SCALE)
    return concat(first, run_case(ctrl, driver, record_signals=False))


def concat(a: RunResult, b: RunResult) -> RunResult:
    cat = np.concatenate
    return RunResult(cat([a.t_s, b.t_s]), cat([a.desired_m_s2, b.desired_m_s2]), cat([a.disp_m, b.disp_m]),
                     cat([a.acc_m_s2, b.acc_m_s2]), cat([a.dp_pa, b.dp_pa]), cat([a.valve_cmd_v, b.valve_cmd_v]),
                     cat([a.signals, b.signals]), a.signal_names, {**a.meta, **b.meta},
                     None if a.truth_acc_m_s2 is None else cat([a.truth_acc_m_s2, b.truth_acc_m_s2]))


def flow_linearised(ctrl, params: AccuracyParams, dp_forecast_pa: np.ndarray | None = None) -> FlowLinearised:
    """``ctrl`` behind the flow linearisation, with the rig's rated supply pressure."""
    from drivers.rig import default_rig
    f = params.flow_linearisation
    return FlowLinearised(ctrl, default_rig().hydraulics.supply_pressure_pa, f.min_root, f.lead_s,
                          dp_forecast_pa)


def identify_case(case, params: AccuracyParams) -> FrequencyResponse:
    """The case's rig identified with its specimen mounted (see :func:`identify_specimen`)."""
    return identify_specimen(case.controller, case.mass_kg, case.plant, case.inner, case.rate_hz, params)


def identify_specimen(controller: str, mass_kg: float, plant: str, inner: str, rate_hz: float,
                      params: AccuracyParams) -> FrequencyResponse:
    """Identify one rig set-up: controller, specimen, plant variant, inner loop.

    As in a lab, a set-up is identified once and its response used for every record run on
    it; the result depends on the set-up only (its seed is ``"identify/mass/<set-up>/run"``),
    so it is the same whichever worker process computes it first.
    """
    return identify_setup(controller, mass_kg, plant, inner, rate_hz, params, False)[0]


@lru_cache(maxsize=16)
def identify_setup(controller: str, mass_kg: float, plant: str, inner: str, rate_hz: float,
                   params: AccuracyParams, flow_lin: bool
                   ) -> tuple[FrequencyResponse, FrequencyResponse, np.ndarray | None]:
    """:func:`identify_specimen`, optionally with the flow linearisation in the command path
    (then its own seed, ``<set-up>:flowlin``); returns the responses from the drive to the
    table acceleration and to the load pressure, both from the one characterisation run, and
    the specimen fitted to that run (:func:`controller.accuracy.specimen_estimate.fit_specimen`,
    for comp's adaptive feedforward; None on the bare table and without ``flow_lin``)."""
    from controller.campaign import Case
    case = Case("identify", mass_kg, controller, rate_hz=rate_hz, plant=plant, inner=inner)
    ctrl = build_case_controller(case)
    label = f"{controller}:{plant}:{inner}" + (":flowlin" if flow_lin else "")
    seed = run_seed("identify", mass_kg, label, "run")
    prov = {"rig": f"sim:{plant}", "specimen_mass_kg": mass_kg, "inner": inner, "sensor_seed": seed,
            "flow_linearised": flow_lin}
    frf, res = identify(flow_linearised(ctrl, params) if flow_lin else ctrl, make_driver(case, seed),
                        params.identification, rate_hz, prov)
    theta0 = specimen_of_run(ctrl, mass_kg, res, rate_hz, params) if flow_lin else None
    return frf, pressure_response(res, params.identification, rate_hz, frf.provenance), theta0


def loop_model(ctrl, mass_kg: float):
    """The two-port model (:mod:`controller.accuracy.loop_model`) of ``ctrl`` on the shipped rig."""
    from controller.accuracy.loop_model import LoopModel
    from drivers.rig import default_rig
    return LoopModel.from_rig(default_rig(), ctrl.tvc_gains, mass_kg, ctrl.dt_s)


def specimen_of_run(ctrl, mass_kg: float, res: RunResult, rate_hz: float, params: AccuracyParams):
    """theta of the specimen fitted to the run ``res`` of ``ctrl`` (None on the bare table)."""
    from controller.accuracy.specimen_estimate import fit_specimen
    from controller.accuracy.tracking import estimator_settings
    if mass_kg <= 0.0:
        return None
    return fit_specimen(loop_model(ctrl, mass_kg), res.disp_m, res.acc_m_s2, res.dp_pa, rate_hz,
                        estimator_settings(params.tracking))


def adaptive_controller(ctrl, case, frf: FrequencyResponse, theta0, params: AccuracyParams):
    """``ctrl`` behind the specimen-tracking feedforward (:mod:`controller.accuracy.tracking`),
    starting from the inverse of ``frf`` and the specimen ``theta0`` fitted to its
    identification run (its drive is then computed online from the desired motion)."""
    from controller.accuracy.tracking import SpecimenTrackingFeedforward
    if theta0 is None:
        raise ValueError("the specimen-tracking feedforward needs a specimen on the table (mass > 0 kg)")
    return SpecimenTrackingFeedforward(ctrl, frf, params.inverse, params.tracking,
                                       loop_model(ctrl, case.mass_kg), theta0)


def run_label(case) -> str:
    """The method part of a run's seed label: ``comp``, ``comp-adaptive-damage``, ``iter``..."""
    return case.method + ("-adaptive" if case.adaptive else "") + ("-damage" if case.damage else "")


def play_comp(case, desired: np.ndarray, params: AccuracyParams):
    """One comp run of ``case``: (result, the controller before the flow linearisation, seed,
    the identified response the drive inverts).

    The fixed inverse's drive, or with ``case.adaptive`` the specimen-tracking feedforward
    started from the same drive; both behind the flow linearisation with the identified
    load-pressure forecast."""
    frf, dp_frf, theta0 = identify_setup(case.controller, case.mass_kg, case.plant, case.inner,
                                         case.rate_hz, params, True)
    ctrl = build_case_controller(case)
    seed = run_seed(case.record, case.mass_kg, run_label(case), "run")
    drive = compensate(desired, frf, params.inverse)
    forecast = pressure_forecast(drive, dp_frf, params.inverse)
    if case.adaptive:
        # Its drive starts from this same inverse drive, so the forecast holds for it too.
        ctrl = adaptive_controller(ctrl, case, frf, theta0, params)
        drive = desired
    res = play(flow_linearised(ctrl, params, forecast), drive, make_driver(case, seed), case.damage)
    return res, ctrl, seed, frf


def damage_trace(record: str, scale: float, mass_kg: float, records_dir: str | None = None,
                 params: AccuracyParams | None = None) -> dict:
    """The time histories behind :func:`controller.accuracy.figures.damage`: the campaign's
    damaged comp run of ``record``, with the fixed inverse and with specimen tracking."""
    from controller.campaign import Case, _prepared
    params = params or load_accuracy_params()
    desired = np.asarray(_prepared(record, scale, 1000.0, records_dir).acc_m_s2)
    out: dict = {"record": record, "desired_m_s2": desired, "t_s": np.arange(desired.size) / 1000.0,
                 "damage_s": (desired.size // 2) / 1000.0}
    for adaptive, key in ((False, "fixed_m_s2"), (True, "tracking_m_s2")):
        case = Case(record, mass_kg, "mrac+tvc", scale, method="comp", adaptive=adaptive, damage=True,
                    records_dir=records_dir)
        res, ctrl, _, _ = play_comp(case, desired, params)
        out[key] = res.acc_m_s2[:desired.size]
        if adaptive:
            out["theta_log"] = ctrl.theta_log
            out["f0_hz"] = float(np.sqrt(ctrl.estimator.theta0[1]) / (2.0 * np.pi))
    return out


def run_method(case, motion=None, params: AccuracyParams | None = None) -> dict:
    """One comp or iter case (module docstring); returns its summary row."""
    from controller.campaign import _prepared, recentre_columns
    from controller.metrics import summarize

    t0 = time.perf_counter()
    params = params or load_accuracy_params()
    if motion is None:
        motion = _prepared(case.record, case.scale, case.rate_hz, case.records_dir)
    desired = np.asarray(motion.acc_m_s2)
    label = run_label(case)
    extra: dict = {}
    if case.method == "comp":
        res, _, seed, frf = play_comp(case, desired, params)
    elif case.method == "iter":
        frf = identify_case(case, params)
        ctrl = build_case_controller(case)
        runs: dict[int, RunResult] = {}

        def run_drive(drive, k):
            runs[k] = play(ctrl, drive, make_driver(case, run_seed(case.record, case.mass_kg, label, k)),
                           case.damage)
            return runs[k].acc_m_s2

        out = iterate(desired, frf, run_drive, params.inverse, params.iteration, scale=case.iteration_scale)
        seed = run_seed(case.record, case.mass_kg, label, out.best_iteration)
        res = runs[out.best_iteration]
        if case.iteration_scale < 1.0:
            seed = run_seed(case.record, case.mass_kg, label, "full")
            res = play(ctrl, out.full_level_drive_m_s2, make_driver(case, seed), case.damage)
        extra = {"iteration_nrms_pct": out.nrms_pct, "iteration_stopped": out.stopped,
                 "best_iteration": out.best_iteration, "iteration_scale": case.iteration_scale}
    else:
        raise ValueError(f"unknown method {case.method!r}; choose paper, comp or iter")
    dt = 1.0 / case.rate_hz
    return {"record": case.record, "mass_kg": case.mass_kg, "controller": case.controller,
            "method": case.method, "plant": case.plant, "inner": case.inner, "adaptive": case.adaptive,
            "damage": case.damage, "scale": case.scale, "seed": seed, "cold_start": False,
            **summarize(desired, res.acc_m_s2, dt, res.truth_acc_m_s2), **extra,
            "frf_gain_1hz": frf.gain_at(1.0), "frf_gain_5hz": frf.gain_at(5.0),
            "frf_peak_gain": float(np.max(np.abs(frf.h[(frf.f_hz > 10.0) & (frf.f_hz < 35.0)]))),
            "peak_disp_m": float(np.max(np.abs(res.disp_m))),
            "peak_valve_cmd_v": float(np.max(np.abs(res.valve_cmd_v))),
            "duration_s": float(res.t_s[-1]), **recentre_columns(res), "wall_s": time.perf_counter() - t0}
