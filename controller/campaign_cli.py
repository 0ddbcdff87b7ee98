"""``shaketable simulate`` (one case) and ``shaketable campaign`` (the paper's Tables 2-3, Figs 6-10)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from controller import paper_results as paper
from controller.metrics import json_safe
from controller.campaign import (MASSES_KG, Case, build_cases, build_method_cases, record_scales,
                                 run_cases, run_one)
from controller.study.executor import add_executor_arguments, executor_from_args

DT_CONTROL_S = 1e-3


# -- shared ---------------------------------------------------------------------------------
def _controllers():
    from controller.api import CONTROLLER_KINDS
    return CONTROLLER_KINDS


def _paper_motions():
    from controller.motion import PAPER_MOTIONS
    return PAPER_MOTIONS


def _median(rows, **match) -> float:
    vals = [r["nrms_time_pct"] for r in rows if all(r[k] == v for k, v in match.items())]
    return float(np.median(vals)) if vals else float("nan")


# -- simulate -----------------------------------------------------------------------------
def _add_simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--record", default="default",
                   help="manifest name (elcentro, taft, kobe, northridge, hachinohe, nacc1..nacc5, "
                        "default) or a record file (.AT2, .csv, text) (default: default)")
    p.add_argument("--mass", type=float, default=0.0, help="specimen mass [kg] (default 0)")
    p.add_argument("--controller", default="mrac+tvc",
                   help="tvc-paper | tvc-tuned | mrac | mrac+tvc (default mrac+tvc)")
    p.add_argument("--scale", type=float, default=1.0, help="record scale factor (default 1)")
    p.add_argument("--records-dir", default=None, help="ground-motion folder (default ../shared/ground_motions)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate [Hz] (default 1000)")
    p.add_argument("--seed", type=int, default=None, help="sensor-noise seed (default: the campaign's)")
    p.add_argument("--units", default=None,
                   help="units of a text record not in the manifest: g, m/s2 or gal (cm/s2)")
    p.add_argument("--dt", type=float, default=None, dest="dt_s",
                   help="sample interval [s] of a text record without a time column")
    p.add_argument("--column", type=int, default=None, help="acceleration column of a multi-column text record (0-based)")
    p.add_argument("--time-column", type=int, default=None, help="time column of a text record (0-based)")
    p.add_argument("--out", type=Path, default=None, help="write metrics JSON and PNG figures here")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")


def _simulate(args: argparse.Namespace) -> int:
    from controller.api import CONTROLLER_KINDS
    from controller.motion import check_feasibility, prepare, resolve
    from controller.base import ControllerError
    from drivers.rig import default_rig

    if args.controller not in CONTROLLER_KINDS:
        raise ControllerError(f"unknown controller {args.controller!r}; choose one of {', '.join(CONTROLLER_KINDS)}")
    if not args.scale > 0:
        raise ValueError("--scale must be > 0")
    if args.mass < 0:
        raise ValueError("--mass must be >= 0 kg")
    if not args.record:
        raise ValueError("--record is empty")
    if args.out:
        _ensure_out_dir(args.out)
    motion = prepare(resolve(args.record, args.records_dir, dt_s=args.dt_s, units=args.units,
                             column=args.column, time_column=args.time_column),
                     args.rate_hz, scale=args.scale)
    check_feasibility(motion, default_rig(), args.mass)
    case = Case(args.record, args.mass, args.controller, args.scale, args.rate_hz, args.records_dir,
                keep_traces=True, noise_seed=args.seed)
    row = run_one(case, motion)
    traces = row.pop("traces")
    summary = {k: v for k, v in row.items()}
    if args.json:
        print(json.dumps(json_safe(summary), indent=2, allow_nan=False))
    else:
        print(f"{motion.name} x {args.mass:.0f} kg x {args.controller} (scale {args.scale:g}, "
              f"{row['duration_s']:.1f} s simulated in {row['wall_s']:.1f} s)")
        print(f"  time-domain NRMS   {row['nrms_time_pct']:7.3f} %")
        print(f"  frequency error    {row['freq_error']:7.4f} g^2/Hz")
        print(f"  peak error         {row['peak_error_pct']:7.3f} %")
        print(f"  convergence time   {row['convergence_s']:7.2f} s")
        print(f"  peak displacement  {1000 * row['peak_disp_m']:7.1f} mm")
    if args.out:
        from controller import figures
        (args.out / "metrics.json").write_text(json.dumps(json_safe(summary), indent=2, allow_nan=False))
        title = f"{motion.name}, {args.mass:.0f} kg, {args.controller}"
        gains = ({k: traces[k] for k in ("kp_disp_1_s2", "kp_vel_1_s", "ku")}
                 if args.controller in ("mrac", "mrac+tvc") else None)
        from controller.params import load_controller_params
        figures.run_overview(traces["t_s"], traces["desired_m_s2"], traces["acc_m_s2"], traces["disp_m"],
                             traces["valve_cmd_v"], title, args.out / "overview.png", gains,
                             stroke_m=default_rig().table.stroke_m,
                             command_limit_v=load_controller_params().mrac.command_limit_v)
        figures.spectra({args.controller: traces}, 1.0 / args.rate_hz, title, args.out / "spectra.png")
        print(f"  wrote {args.out}/metrics.json, overview.png, spectra.png")
    return 0


# -- campaign -----------------------------------------------------------------------------
def _add_campaign(p: argparse.ArgumentParser) -> None:
    p.add_argument("--records-dir", default=None,
                   help="folder of the real records (default ../shared/ground_motions or $SHAKETABLE_RECORDS_DIR)")
    p.add_argument("--out", type=Path, required=True, help="output folder for summary.json, tables.md and figures")
    add_executor_arguments(p)
    p.add_argument("--records", default=None, help="comma-separated subset of motions (default: all ten)")
    p.add_argument("--masses", default=None, help="comma-separated subset of masses in kg (default: 0,600,2500,7500,10000)")
    p.add_argument("--controllers", default=None, help="comma-separated subset of controllers (default: all four)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate [Hz] (default 1000)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--methods", default="paper",
                   help="comma-separated methods: paper (the controllers alone), comp (single-pass "
                        "compensation identified per specimen), iter (drive iteration); comp and iter run "
                        "mrac+tvc (default: paper)")
    p.add_argument("--inner", default="paper",
                   help="comma-separated inner loops: paper (Table 1's TVC gains), retuned (K_af = K_ar "
                        "raised, controller/accuracy/params.toml [inner_retune]); the retuned runs repeat "
                        "the main cases (committed plant, no damage, no cold start) and are reported apart "
                        "(default: paper)")
    p.add_argument("--robustness", action="store_true",
                   help="with comp/iter: add specimen damage at 7.5 t (fixed and adaptive feedforward) and "
                        "the perturbed plants at 10 t (8 Hz specimen, bulk modulus -30 %%, 60 Hz valve with 3 ms)")
    p.add_argument("--update", action="store_true",
                   help="keep the runs of OUT/summary.json that this campaign does not repeat, replace those "
                        "it does (same record, mass, controller, method and set-up), and recompute the tables")


def _inner_md(rows: list[dict]) -> str:
    """Median nrms_time_pct of the main cases by method, controller and mass, per inner loop."""
    main = [r for r in rows if r.get("plant", "committed") == "committed" and not (r.get("damage") or r.get("adaptive"))]
    inners = sorted({r.get("inner", "paper") for r in main})
    keys = sorted({(r.get("method", "paper"), r["controller"], r["mass_kg"]) for r in main})
    lines = ["## Inner loop: median nrms_time_pct [%]", "",
             "| method | controller | mass [kg] | " + " | ".join(inners) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in inners) + " |"]
    for meth, kind, mass in keys:
        cells = []
        for inner in inners:
            vals = [r["nrms_time_pct"] for r in main if (r.get("method", "paper"), r["controller"], r["mass_kg"],
                                                         r.get("inner", "paper")) == (meth, kind, mass, inner)]
            cells.append(f"{np.median(vals):.2f}" if vals else "—")
        lines.append(f"| {meth} | {kind} | {mass:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def with_inner_loops(cases: list, inners: tuple[str, ...]) -> list:
    """The cases with the paper inner loop (if ``inners`` names it), then, for every other inner
    loop, the main cases again with it: committed plant, no damage, no adaptation, no cold start
    (the robustness and Figure 10 cases stay the paper loop's)."""
    import dataclasses

    out = list(cases) if "paper" in inners else []
    for inner in inners:
        if inner != "paper":
            out += [dataclasses.replace(c, inner=inner) for c in cases
                    if c.plant == "committed" and not (c.damage or c.adaptive or c.cold_start)]
    return out


def _ensure_out_dir(out: Path) -> None:
    """Create the output folder before any work, so an unusable one fails at once."""
    from controller.cli import UserError
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"{out}: cannot use as output folder ({exc.strerror or exc})") from None


def _parse_list(text: str | None, default, option: str, cast=str, allowed=None):
    """A comma-separated option value as a tuple; errors name the option."""
    if text is None:
        return tuple(default)
    try:
        items = tuple(cast(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{option}: cannot read {text!r} as a comma-separated list") from None
    if not items:
        # An empty selection would run nothing and overwrite earlier results with "0 runs".
        raise ValueError(f"{option}: empty selection; name at least one")
    if allowed is not None:
        bad = [x for x in items if x not in allowed]
        if bad:
            raise ValueError(f"{option}: unknown {', '.join(map(str, bad))}; "
                             f"choose from {', '.join(map(str, allowed))}")
    return items


def _campaign(args: argparse.Namespace) -> int:
    records = _parse_list(args.records, _paper_motions(), "--records", allowed=_paper_motions())
    masses = _parse_list(args.masses, MASSES_KG, "--masses", float)
    if any(m < 0 for m in masses):
        raise ValueError("--masses: a specimen mass must be >= 0 kg")
    _ensure_out_dir(args.out)
    if args.update and not (args.out / "summary.json").exists():
        raise ValueError(f"--update: {args.out / 'summary.json'} does not exist")
    kinds = _parse_list(args.controllers, _controllers(), "--controllers", allowed=_controllers())
    executor = executor_from_args(args)
    t0 = time.perf_counter()
    print(f"campaign: {len(records)} motions x {len(masses)} masses x {len(kinds)} controllers "
          f"= {len(records) * len(masses) * len(kinds)} runs on {executor.describe()}", flush=True)
    scales = record_scales(records, args.rate_hz, args.records_dir, max(masses))
    for rec, s in scales.items():
        if s < 1.0:
            print(f"  {rec}: infeasible at full scale for {max(masses):.0f} kg; runs at scale {s:g}", flush=True)
    methods = _parse_list(args.methods, ("paper",), "--methods", allowed=("paper", "comp", "iter"))
    cases = build_cases(records, masses, kinds, scales, args.rate_hz, args.records_dir) if "paper" in methods else []
    cases += build_method_cases(records, masses, methods, scales, args.rate_hz, args.records_dir,
                                robustness=args.robustness)
    cases = with_inner_loops(cases, _parse_list(args.inner, ("paper",), "--inner", allowed=("paper", "retuned")))

    def progress(n, total, row):
        tag = (row.get("method", "paper") + ("+adaptive" if row.get("adaptive") else "") + ("+damage" if row.get("damage") else "")
               + ("" if row.get("inner", "paper") == "paper" else f"+{row['inner']}")
               + ("" if row.get("plant", "committed") == "committed" else f"@{row['plant']}"))
        print(f"  [{n:3d}/{total}] {row['record']:<10s} {row['mass_kg']:6.0f} kg {row['controller']:<9s} "
              f"{tag:<22s} NRMS {row['nrms_time_pct']:6.2f} %  ({row['wall_s']:.1f} s)", flush=True)

    rows = run_cases(cases, progress=progress, executor=executor)
    wall = time.perf_counter() - t0
    if not rows:
        raise ValueError(f"every one of the {len(cases)} runs failed (causes above); {args.out} left as it was")
    n_ok = len(rows)
    if args.update:
        rows, scales, wall_before = merge_runs(args.out / "summary.json", rows, scales)
        wall += wall_before
    write_outputs(rows, scales, args.out, wall, figures=not args.no_figures, rate_hz=args.rate_hz,
                  keep_figures=args.update, records_dir=args.records_dir)
    print(f"campaign done in {time.perf_counter() - t0:.1f} s; wrote {args.out}/summary.json, {args.out}/tables.md")
    if n_ok < len(cases):
        print(f"campaign: {len(cases) - n_ok} of {len(cases)} runs failed (causes above)", flush=True)
        return 1
    return 0


def run_key(r: dict) -> tuple:
    """What makes two summary rows runs of the same case."""
    return (r["record"], r["mass_kg"], r["controller"], r.get("method", "paper"), r.get("plant", "committed"),
            r.get("inner", "paper"), bool(r.get("adaptive")), bool(r.get("damage")), bool(r.get("cold_start")))


def merge_runs(summary_path: Path, rows: list[dict], scales: dict) -> tuple[list[dict], dict, float]:
    """The rows of an earlier ``summary.json`` that ``rows`` do not repeat, then ``rows``;
    the merged record scales; and the earlier file's ``campaign_wall_s``, which the merged
    file adds this run's to."""
    if not summary_path.exists():
        raise ValueError(f"--update: {summary_path} does not exist")
    try:
        old = json.loads(summary_path.read_text())
        kept = old["runs"] + old.get("cold_start_runs", [])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--update: {summary_path} is not a campaign summary ({exc})") from None
    new = {run_key(r) for r in rows}
    # The file holds null where a figure is NaN (json_safe); the tables expect NaN back.
    kept = [{k: float("nan") if v is None else v for k, v in r.items()} for r in kept if run_key(r) not in new]
    return kept + rows, {**old.get("scales", {}), **scales}, float(old.get("campaign_wall_s") or 0.0)


def acceptance(all_rows: list[dict]) -> dict:
    """The issue's acceptance figures, computed from the runs."""
    rows = [r for r in all_rows if not r.get("cold_start")]
    cold = {r["controller"]: r for r in all_rows if r.get("cold_start")}
    masses = sorted({r["mass_kg"] for r in rows})
    records = sorted({r["record"] for r in rows})
    out: dict = {}
    by = {(r["record"], r["mass_kg"], r["controller"]): r for r in rows}
    worse = [f"{rec}/{m:.0f}" for rec in records for m in masses
             if (rec, m, "mrac+tvc") in by and (rec, m, "tvc-paper") in by
             and by[(rec, m, "mrac+tvc")]["nrms_time_pct"] >= by[(rec, m, "tvc-paper")]["nrms_time_pct"]]
    out["mrac_tvc_below_tvc_paper_everywhere"] = not worse
    out["mrac_tvc_not_below_tvc_paper"] = worse
    out["median_nrms_pct"] = {k: {f"{m:.0f}": _median(rows, controller=k, mass_kg=m) for m in masses}
                              for k in sorted({r["controller"] for r in rows})}
    mt = out["median_nrms_pct"].get("mrac+tvc", {})
    out["mrac_tvc_median_le_2_3_pct_every_mass"] = bool(mt) and all(v <= 2.3 for v in mt.values())
    if masses and masses[0] == 0.0 and masses[-1] == 10000.0:
        out["growth_bare_to_10t_pct"] = {
            k: 100.0 * (v[f"{10000:.0f}"] / v["0"] - 1.0) for k, v in out["median_nrms_pct"].items()}
        out["growth_paper_pct"] = paper.GROWTH_PCT
    conv = {}
    for k in ("mrac", "mrac+tvc"):
        vals = [r["convergence_s"] for r in rows if r["controller"] == k and np.isfinite(r["convergence_s"])]
        conv[k] = float(np.median(vals)) if vals else float("nan")
    out["median_convergence_s"] = conv
    if conv.get("mrac") and np.isfinite(conv.get("mrac", np.nan)) and conv["mrac"] > 0:
        out["convergence_ratio_mrac_tvc_over_mrac"] = conv["mrac+tvc"] / conv["mrac"]
    nr = by.get(("northridge", 7500.0, "mrac")), by.get(("northridge", 7500.0, "mrac+tvc"))
    if all(nr):
        out["northridge_7500_convergence_s"] = {"mrac": nr[0]["convergence_s"], "mrac+tvc": nr[1]["convergence_s"]}
    if cold:
        out["cold_start_northridge_7500"] = {k: {"convergence_s": v["convergence_s"],
                                                 "nrms_time_pct": v["nrms_time_pct"]} for k, v in cold.items()}
        cm, ct = cold.get("mrac"), cold.get("mrac+tvc")
        if cm and ct and np.isfinite(cm["convergence_s"]) and cm["convergence_s"] > 0:
            out["cold_start_convergence_ratio"] = ct["convergence_s"] / cm["convergence_s"]
    tt = out["median_nrms_pct"].get("tvc-tuned", {})
    if mt and tt:
        out["mrac_tvc_minus_tvc_tuned_median_pct"] = {m: mt[m] - tt[m] for m in mt if m in tt}
    return out


def _table2(rows: list[dict]) -> str:
    by = {(r["record"], r["mass_kg"], r["controller"]): r for r in rows}
    kinds = [k for k in _controllers() if any(r["controller"] == k for r in rows)]
    head = ("| record | " + " | ".join(f"{k} time %" for k in kinds) + " | paper TVC | paper MRAC+TVC | "
            + " | ".join(f"{k} freq" for k in kinds) + " | paper TVC freq | paper MRAC+TVC freq |")
    lines = ["### Table 2: payload 10 000 kg (ours beside the paper)", "",
             "Time domain: RMS error / max|desired| in %.  Frequency domain: `freq_error` "
             "(see README, Metrics) beside the paper's g^2/Hz column.", "", head,
             "|" + "---|" * (2 * len(kinds) + 5)]
    for rec in paper.TABLE2_10T:
        if not any((rec, 10000.0, k) in by for k in kinds):
            continue
        p = paper.TABLE2_10T[rec]
        t = [f"{by[(rec, 10000.0, k)]['nrms_time_pct']:.3f}" if (rec, 10000.0, k) in by else "–" for k in kinds]
        f = [f"{by[(rec, 10000.0, k)]['freq_error']:.3g}" if (rec, 10000.0, k) in by else "–" for k in kinds]
        lines.append(f"| {rec} | " + " | ".join(t) + f" | {p[0]:.3f} | {p[1]:.3f} | " + " | ".join(f)
                     + f" | {p[2]:.3f} | {p[3]:.3f} |")
    return "\n".join(lines)


def _table3(rows: list[dict]) -> str:
    kinds = [k for k in _controllers() if any(r["controller"] == k for r in rows)]
    masses = sorted({r["mass_kg"] for r in rows})
    lines = ["### Table 3: median and standard deviation over the motions, time-domain NRMS %", "",
             "| mass kg | statistic | " + " | ".join(kinds) + " | paper TVC | paper MRAC+TVC |",
             "|" + "---|" * (len(kinds) + 4)]
    for m in masses:
        for stat, fn in (("median", np.median), ("std", np.std)):
            vals = []
            for k in kinds:
                v = [r["nrms_time_pct"] for r in rows if r["controller"] == k and r["mass_kg"] == m]
                vals.append(f"{fn(v):.3f}" if v else "–")
            p = paper.TABLE3.get(m)
            pv = f" | {p[stat][0]:.3f} | {p[stat][1]:.3f} |" if p else " | – | – |"
            lines.append(f"| {m:.0f} | {stat} | " + " | ".join(vals) + pv)
    return "\n".join(lines)


def _acceptance_md(acc: dict) -> str:
    lines = ["### Acceptance figures", ""]
    lines.append(f"- mrac+tvc below tvc-paper on every record and mass: "
                 f"**{acc['mrac_tvc_below_tvc_paper_everywhere']}**"
                 + (f" (not below: {', '.join(acc['mrac_tvc_not_below_tvc_paper'])})"
                    if acc["mrac_tvc_not_below_tvc_paper"] else ""))
    lines.append(f"- mrac+tvc median NRMS <= 2.3 % at every mass: **{acc['mrac_tvc_median_le_2_3_pct_every_mass']}** "
                 f"({', '.join(f'{m} kg: {v:.2f} %' for m, v in acc['median_nrms_pct'].get('mrac+tvc', {}).items())}; "
                 f"paper 1.85-2.26 %)")
    if "growth_bare_to_10t_pct" in acc:
        g = acc["growth_bare_to_10t_pct"]
        lines.append("- growth of the median from bare table to 10 t: "
                     + ", ".join(f"{k} {v:+.1f} %" for k, v in g.items())
                     + " (paper: TVC +15 %, MRAC+TVC +7 %)")
    c = acc["median_convergence_s"]
    lines.append(f"- median convergence time: mrac {c.get('mrac', float('nan')):.2f} s, "
                 f"mrac+tvc {c.get('mrac+tvc', float('nan')):.2f} s"
                 + (f" (ratio {acc['convergence_ratio_mrac_tvc_over_mrac']:.2f}; paper about 0.5)"
                    if "convergence_ratio_mrac_tvc_over_mrac" in acc else ""))
    if "northridge_7500_convergence_s" in acc:
        n = acc["northridge_7500_convergence_s"]
        lines.append(f"- Northridge, 7500 kg (Figure 10): mrac {n['mrac']:.2f} s, mrac+tvc {n['mrac+tvc']:.2f} s")
    if "cold_start_northridge_7500" in acc:
        c0 = acc["cold_start_northridge_7500"]
        lines.append("- from neutral initial gains (K_p = 0, K_u = 1), Northridge, 7500 kg: "
                     + ", ".join(f"{k} converges in {v['convergence_s']:.2f} s (NRMS {v['nrms_time_pct']:.2f} %)"
                                 for k, v in c0.items())
                     + (f"; ratio {acc['cold_start_convergence_ratio']:.2f} (paper about 0.5)"
                        if "cold_start_convergence_ratio" in acc else ""))
    if "mrac_tvc_minus_tvc_tuned_median_pct" in acc:
        lines.append("- mrac+tvc minus tvc-tuned, median NRMS: "
                     + ", ".join(f"{m} kg {v:+.2f} %" for m, v in acc["mrac_tvc_minus_tvc_tuned_median_pct"].items()))
    return "\n".join(lines)


def write_outputs(rows: list[dict], scales: dict, out: Path, wall_s: float, figures: bool = True,
                  rate_hz: float = 1000.0, keep_figures: bool = False, records_dir: str | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    from controller.accuracy.acceptance import accuracy_acceptance, accuracy_md, is_main
    traces = {(r["record"], r["mass_kg"], r["controller"], r.get("cold_start", False)): r.pop("traces")
              for r in rows if "traces" in r}
    # The paper's tables and acceptance figures are over the paper runs of the committed plant.
    paper_rows = [r for r in rows if r.get("method", "paper") == "paper" and r.get("plant", "committed") == "committed"
                  and r.get("inner", "paper") == "paper"]
    acc = acceptance(paper_rows) if paper_rows else {}
    acc_methods = accuracy_acceptance(rows)
    if any(k.startswith(("comp_", "iter_")) for k in acc_methods):
        acc["accuracy"] = acc_methods
    cold_rows = [r for r in rows if r.get("cold_start")]
    rows = [r for r in rows if not r.get("cold_start")]
    paper_rows = [r for r in paper_rows if not r.get("cold_start")]
    summary = {"runs": rows, "cold_start_runs": cold_rows, "scales": scales, "acceptance": acc,
               "campaign_wall_s": wall_s, "rate_hz": rate_hz}
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False))
    md = ["# Campaign results", "", f"{len(rows)} runs in {wall_s:.1f} s.  Record scales: "
          + ", ".join(f"{k} {v:g}" for k, v in scales.items()), ""]
    if paper_rows:
        md += [_acceptance_md(acc), "", _table2(paper_rows), "", _table3(paper_rows), ""]
    if "accuracy" in acc:
        md += [accuracy_md(acc["accuracy"]), ""]
    if any(r.get("inner", "paper") != "paper" for r in rows):
        md += [_inner_md(rows), ""]
    if figures:
        made = _figures(paper_rows + cold_rows, traces, out, 1.0 / rate_hz) if paper_rows else []
        made += _method_figures(rows, out, is_main, records_dir)
        if keep_figures:   # --update: the figures of the runs it kept (no traces in summary.json) stay
            made = _listed_figures(out / "tables.md", made + sorted(p for p in out.glob("fig*.png") if p not in made))
        md += ["### Figures", ""] + [f"![{p.stem}]({p.name})" for p in made]
    (out / "tables.md").write_text("\n".join(md) + "\n")
    return summary


def _listed_figures(tables_md: Path, figures: list[Path]) -> list[Path]:
    """``figures`` in the order an earlier tables.md lists them, the new ones last."""
    text = tables_md.read_text() if tables_md.exists() else ""
    order = {p: text.find(f"]({p.name})") for p in figures}
    return sorted(figures, key=lambda p: (order[p] < 0, order[p]))


def _method_figures(rows, out: Path, is_main, records_dir: str | None = None) -> list[Path]:
    from controller.accuracy import figures as AF
    by = {m: [r for r in rows if is_main(r, m)] for m in ("paper", "comp", "iter")}
    made = []
    if by["comp"] or by["iter"]:
        made.append(AF.error_by_mass({m: v for m, v in by.items() if v}, out / "fig_accuracy_nrms_by_mass.png"))
    if by["iter"]:
        made.append(AF.error_vs_iteration(by["iter"], out / "fig_accuracy_error_vs_iteration.png"))
    dmg = [r for r in rows if r.get("method") == "comp" and r.get("plant", "committed") == "committed"
           and r.get("inner", "paper") == "paper" and (r.get("damage") or r.get("adaptive"))]
    if any(r.get("damage") for r in dmg):
        from controller.accuracy.methods import damage_trace
        # One record's time history: NAcc1's (the README's example) where it was run.
        first = next((r for r in dmg if r["record"] == "nacc1"), dmg[0])
        fixed = [r for r in rows if r.get("method") == "comp" and r["record"] in {x["record"] for x in dmg}
                 and r["mass_kg"] == first["mass_kg"] and not r.get("adaptive") and r.get("plant", "committed")
                 == "committed" and r.get("inner", "paper") == "paper"]
        trace = damage_trace(first["record"], first["scale"], first["mass_kg"], records_dir)
        made.append(AF.damage(dmg + [r for r in fixed if r not in dmg], trace, out / "fig_accuracy_damage.png"))
    return made


def _figures(rows, traces, out: Path, dt_s: float) -> list[Path]:
    from controller import figures as F
    made = [F.nrms_by_mass([r for r in rows if not r.get("cold_start")], paper.TABLE3,
                           out / "fig_table3_nrms_by_mass.png")]
    for rec in ("northridge", "taft"):
        pair = {k: traces[(rec, 7500.0, k, False)] for k in ("tvc-paper", "mrac+tvc")
                if (rec, 7500.0, k, False) in traces}
        if pair:
            made.append(F.time_history(pair, f"{rec}, 7500 kg specimen (Figure 6)",
                                       out / f"fig6_time_{rec}_7500.png"))
            made.append(F.spectra(pair, dt_s, f"{rec}, 7500 kg specimen (Figure 7)",
                                  out / f"fig7_psd_{rec}_7500.png"))
        if (rec, 7500.0, "mrac+tvc", False) in traces:
            made.append(F.adaptive_gains(traces[(rec, 7500.0, "mrac+tvc", False)],
                                         f"adaptive gains, {rec}, 7500 kg (Figures 8-9)",
                                         out / f"fig8_gains_{rec}_7500.png"))
    for cold, tag, what in ((False, "", "tuned initial gains"), (True, "_cold_start", "neutral initial gains")):
        conv = {k: traces[("northridge", 7500.0, k, cold)] for k in ("mrac", "mrac+tvc")
                if ("northridge", 7500.0, k, cold) in traces}
        if conv:
            cs = {r["controller"]: r["convergence_s"] for r in rows
                  if r["record"] == "northridge" and r["mass_kg"] == 7500.0 and r.get("cold_start", False) == cold}
            made.append(F.convergence(conv, dt_s, f"error convergence, Northridge, 7500 kg, {what} (Figure 10)",
                                      out / f"fig10_convergence_northridge_7500{tag}.png", cs))
            made.append(F.adaptive_gains_compare(conv, f"adaptive gains, Northridge, 7500 kg, {what}",
                                                 out / f"fig10_gains_northridge_7500{tag}.png"))
    return made


# -- CLI plumbing ---------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    if p.prog.endswith("simulate"):
        _add_simulate(p)
        p.set_defaults(_which="simulate")
    else:
        _add_campaign(p)
        p.set_defaults(_which="campaign")


def run(args: argparse.Namespace) -> int:
    return _simulate(args) if args._which == "simulate" else _campaign(args)
