"""``shaketable ablate --out DIR``: where the tracking error comes from.

Runs ``mrac+tvc`` and ``tvc-paper`` over the campaign's motions and masses on each plant
variant of :data:`plant_sim.params_variants.ABLATION` (committed; no computation delay;
ideal sensors; both; then valve delay 0; then a linear orifice), and measures the closed-loop
frequency response of ``mrac+tvc`` (identification, bare and 10 t) on the committed plant and
on the last variant.  It also lists the modes of the linearised open-loop plant (Eqs. 1-6
about rest), to check what the oil column's frequency and damping really are.

Writes ``ablation.json``, ``ablation.md``, ``fig_ablation.png`` and ``fig_closed_loop_frf.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

KINDS = ("mrac+tvc", "tvc-paper")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from controller.study.executor import add_executor_arguments
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--records-dir", default=None, help="ground-motion folder (default ../shared/ground_motions)")
    p.add_argument("--records", default=None, help="comma-separated subset of motions (default: all ten)")
    p.add_argument("--masses", default=None, help="comma-separated masses in kg (default: 0,600,2500,7500,10000)")
    p.add_argument("--variants", default=None, help="comma-separated plant variants (default: the ablation sequence)")
    add_executor_arguments(p)
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate [Hz] (default 1000)")


def open_loop_modes(masses_kg) -> dict:
    """Frequency [Hz] and damping ratio of each oscillatory mode of the linearised plant."""
    from plant_sim.linear import linearised_plant
    from plant_sim.params import load_plant_params
    plant = load_plant_params()
    out = {}
    for m in masses_kg:
        A, _, _ = linearised_plant(plant, m)
        ev = np.linalg.eigvals(A)
        ev = ev[ev.imag > 1e-6]
        modes = sorted((float(abs(e) / (2 * np.pi)), float(-e.real / abs(e))) for e in ev)
        out[f"{m:.0f}"] = [{"freq_hz": f, "damping_ratio": z} for f, z in modes]
    return out


def run(args: argparse.Namespace) -> int:
    from controller.accuracy import figures as AF
    from controller.accuracy.acceptance import _medians
    from controller.accuracy.cli import _frf_summary
    from controller.accuracy.methods import identify_specimen
    from controller.accuracy.params import load_accuracy_params
    from controller.campaign import MASSES_KG, Case, record_scales, run_cases
    from controller.campaign_cli import _ensure_out_dir, _paper_motions, _parse_list
    from controller.metrics import json_safe
    from plant_sim.params_variants import ABLATION, VARIANTS

    records = _parse_list(args.records, _paper_motions(), "--records", allowed=_paper_motions())
    masses = _parse_list(args.masses, MASSES_KG, "--masses", float)
    variants = _parse_list(args.variants, ABLATION, "--variants", allowed=tuple(VARIANTS))
    from controller.study.executor import executor_from_args
    executor = executor_from_args(args)
    _ensure_out_dir(args.out)
    t0 = time.perf_counter()
    scales = record_scales(records, args.rate_hz, args.records_dir, max(masses))
    cases = [Case(rec, m, kind, scales[rec], args.rate_hz, args.records_dir, plant=v)
             for v in variants for rec in records for m in masses for kind in KINDS]
    print(f"ablate: {len(variants)} variants x {len(records)} motions x {len(masses)} masses x {len(KINDS)} "
          f"controllers = {len(cases)} runs on {executor.describe()}", flush=True)
    rows = run_cases(cases, executor=executor)
    medians = {v: {k: _medians([r for r in rows if r["plant"] == v and r["controller"] == k]) for k in KINDS}
               for v in variants}
    params = load_accuracy_params()
    frf_masses = [m for m in (0.0, 10000.0) if m in masses] or [masses[0]]
    frfs, frf_table = {}, {}
    for v in dict.fromkeys((variants[0], variants[-1])):
        for m in frf_masses:
            frf = identify_specimen("mrac+tvc", m, v, "paper", args.rate_hz, params)
            frfs[f"{v}, {m:.0f} kg"] = frf
            s = _frf_summary(frf)
            s.pop("provenance")
            frf_table[f"{v}/{m:.0f}"] = s
    summary = {"variants": {v: VARIANTS[v].description for v in variants}, "median_nrms_pct": medians,
               "closed_loop_frf": frf_table, "open_loop_modes": open_loop_modes(frf_masses),
               "runs": rows, "wall_s": time.perf_counter() - t0}
    (args.out / "ablation.json").write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False))
    AF.ablation(medians, args.out / "fig_ablation.png")
    AF.frequency_response(frfs, "closed loop of mrac+tvc, drive -> table acceleration", args.out / "fig_closed_loop_frf.png")
    (args.out / "ablation.md").write_text(ablation_md(summary) + "\n")
    print(f"ablate done in {summary['wall_s']:.0f} s; wrote {args.out}/ablation.json, ablation.md, figures")
    return 0


def ablation_md(summary: dict) -> str:
    med = summary["median_nrms_pct"]
    variants = list(med)
    masses = list(next(iter(next(iter(med.values())).values())))
    lines = ["# Ablation: median time-domain NRMS [%] over the motions", "",
             "| variant | " + " | ".join(f"{k} {m} kg" for k in KINDS for m in masses) + " |",
             "|---|" + "---|" * (len(KINDS) * len(masses))]
    for v in variants:
        lines.append(f"| {v}: {summary['variants'][v]} | "
                     + " | ".join(f"{med[v][k][m]:.3f}" for k in KINDS for m in masses) + " |")
    lines += ["", "## Closed-loop frequency response of mrac+tvc (identified)", "",
              "| set-up | gain 1 Hz | gain 2 Hz | gain 5 Hz | peak gain | at Hz | resolution Hz |", "|---|---|---|---|---|---|---|"]
    for k, s in summary["closed_loop_frf"].items():
        lines.append(f"| {k} | {s['gain_1hz']:.3f} | {s['gain_2hz']:.3f} | {s['gain_5hz']:.3f} | {s['peak_gain']:.3f} "
                     f"| {s['peak_hz']:.2f} | {s['resolution_hz']:.3f} |")
    lines += ["", "## Modes of the linearised open-loop plant (about rest)", ""]
    for m, modes in summary["open_loop_modes"].items():
        lines.append(f"- {m} kg: " + ", ".join(f"{x['freq_hz']:.2f} Hz (zeta {x['damping_ratio']:.3f})" for x in modes))
    return "\n".join(lines)
