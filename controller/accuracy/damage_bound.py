"""What an adaptive feedforward could reach at best in the campaign's damage case.

The damage case (:mod:`controller.accuracy.methods`, ``Case.damage``) lowers the specimen's
stiffness by 40 % halfway through the record.  An online scheme has to learn the changed loop
from the test's own response, which takes time.  This study replaces the learning by an
oracle: the damaged set-up is identified beforehand (the same characterisation run, with the
stiffness already lowered), and the drive switches from the undamaged set-up's inverse to the
damaged one's ``lag_s`` after the damage; the run is otherwise the campaign's fixed-inverse
damage case (same drive before the switch, same sensor-noise seed).  ``lag_s = 0`` is the perfect adaptive
feedforward; a positive lag is one that needs that long to learn the new loop.  Both drives
pass the flow linearisation, as ``comp`` does.  Not a method a lab can run (it needs the
damaged specimen identified before it is damaged): a bound for judging the online ones.

    python -m controller.accuracy.damage_bound --lags 0,1,3
"""

from __future__ import annotations

import argparse

import numpy as np

from controller.accuracy import methods as M
from controller.accuracy.flowlin import pressure_forecast
from controller.accuracy.identify import identify, pressure_response
from controller.accuracy.inverse import compensate
from controller.accuracy.params import AccuracyParams, load_accuracy_params
from controller.accuracy.seeds import run_seed


def identify_damaged(mass_kg: float, params: AccuracyParams, rate_hz: float = 1000.0):
    """(acceleration, Delta-P) responses of the set-up with the damaged specimen mounted."""
    from controller.campaign import Case
    case = Case("identify", mass_kg, "mrac+tvc", rate_hz=rate_hz)
    seed = run_seed("identify", mass_kg, "mrac+tvc:committed:paper:flowlin:damaged", "run")
    drv = M.make_driver(case, seed)
    drv.open()                                        # opening resets the plant, damage included
    drv.plant.set_specimen_stiffness_scale(M.DAMAGE_STIFFNESS_SCALE)
    frf, run = identify(M.flow_linearised(M.build_case_controller(case), params), drv,
                        params.identification, rate_hz, {"rig": "sim:committed", "damaged": True})
    return frf, pressure_response(run, params.identification, rate_hz)


def oracle_nrms_pct(record: str, lag_s: float, mass_kg: float = 7500.0,
                    params: AccuracyParams | None = None) -> float:
    """``nrms_time_pct`` of the damage case with the inverse switched ``lag_s`` after the damage."""
    from controller.campaign import Case, _prepared, record_scales
    from controller.metrics import nrms_time_pct

    params = params or load_accuracy_params()
    scale = record_scales([record], 1000.0, None, 10000.0)[record]
    d = np.asarray(_prepared(record, scale, 1000.0, None).acc_m_s2)
    before = M.identify_setup("mrac+tvc", mass_kg, "committed", "paper", 1000.0, params, True)[:2]
    after = _damaged(mass_kg, params)
    drives = [compensate(d, frf, params.inverse) for frf, _ in (before, after)]
    forecasts = [pressure_forecast(x, dp, params.inverse) for x, (_, dp) in zip(drives, (before, after))]
    switched = np.arange(d.size) >= d.size // 2 + int(round(lag_s * 1000.0))
    drive = np.where(switched, drives[1], drives[0])
    forecast = np.where(switched, forecasts[1], forecasts[0])
    case = Case(record, mass_kg, "mrac+tvc", scale, method="comp", damage=True)
    res = M.play(M.flow_linearised(M.build_case_controller(case), params, forecast), drive,
                 M.make_driver(case, run_seed(record, mass_kg, "comp-damage", "run")), True)
    return nrms_time_pct(d, res.acc_m_s2)


_DAMAGED: dict = {}


def _damaged(mass_kg: float, params: AccuracyParams):
    if mass_kg not in _DAMAGED:
        _DAMAGED[mass_kg] = identify_damaged(mass_kg, params)
    return _DAMAGED[mass_kg]


def main(argv: list[str] | None = None) -> int:
    from controller.campaign_cli import _paper_motions
    p = argparse.ArgumentParser(prog="python -m controller.accuracy.damage_bound", description=__doc__.split("\n")[0])
    p.add_argument("--lags", default="0", help="comma-separated lags after the damage [s] (default 0)")
    args = p.parse_args(argv)
    for lag in (float(x) for x in args.lags.split(",")):
        vals = {rec: oracle_nrms_pct(rec, lag) for rec in _paper_motions()}
        print(f"lag {lag:g} s: median {np.median(list(vals.values())):.3f} %  ("
              + ", ".join(f"{k} {v:.2f}" for k, v in vals.items()) + ")", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
