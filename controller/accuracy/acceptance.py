"""The accuracy methods' acceptance figures, from a campaign's rows (pure functions).

A row's set-up is (method, plant, inner, adaptive, damage); the main comparison is between the
rows of the committed plant with the paper inner loop, no damage and no adaptation:
``paper`` (mrac+tvc alone), ``comp`` and ``iter``.
"""

from __future__ import annotations

import numpy as np

COMP_MEDIAN_PCT, COMP_BARE_MEDIAN_PCT = 2.3, 1.5
ITER_MEDIAN_PCT, ITER_CASE_PCT = 0.8, 1.5
DAMAGE_RATIO = 1.3


def is_main(r: dict, method: str, controller: str = "mrac+tvc") -> bool:
    return (r.get("method", "paper") == method and r["controller"] == controller and not r.get("cold_start")
            and r.get("plant", "committed") == "committed" and r.get("inner", "paper") == "paper"
            and not r.get("adaptive") and not r.get("damage"))


def _medians(rows: list[dict], key: str = "nrms_time_pct") -> dict[str, float]:
    masses = sorted({r["mass_kg"] for r in rows})
    return {f"{m:.0f}": float(np.median([r[key] for r in rows if r["mass_kg"] == m and r[key] is not None]))
            for m in masses}


def accuracy_acceptance(rows: list[dict], controller: str = "mrac+tvc") -> dict:
    out: dict = {}
    by = {m: {(r["record"], r["mass_kg"]): r for r in rows if is_main(r, m, controller)}
          for m in ("paper", "comp", "iter")}
    for method in ("paper", "comp", "iter"):
        if by[method]:
            rs = list(by[method].values())
            out[f"{method}_median_nrms_pct"] = _medians(rs)
            out[f"{method}_median_nrms_strong_pct"] = _medians(rs, "nrms_strong_pct")
            out[f"{method}_median_nrms_truth_pct"] = _medians(rs, "nrms_truth_pct")
    if by["comp"]:
        med = out["comp_median_nrms_pct"]
        out["comp_median_le_2_3_every_mass"] = all(v <= COMP_MEDIAN_PCT for v in med.values())
        out["comp_bare_median_le_1_5"] = med.get("0", np.inf) <= COMP_BARE_MEDIAN_PCT
    if by["iter"]:
        med = out["iter_median_nrms_pct"]
        worst = max(by["iter"].values(), key=lambda r: r["nrms_time_pct"])
        out["iter_median_le_0_8_every_mass"] = all(v <= ITER_MEDIAN_PCT for v in med.values())
        out["iter_every_case_le_1_5"] = worst["nrms_time_pct"] <= ITER_CASE_PCT
        out["iter_worst_case"] = {"record": worst["record"], "mass_kg": worst["mass_kg"],
                                  "nrms_time_pct": worst["nrms_time_pct"]}
        its = [r["iteration_nrms_pct"] for r in by["iter"].values()]
        n = min(len(i) for i in its)
        out["iter_median_by_iteration_pct"] = [float(np.median([i[k] for i in its])) for k in range(n)]
        out["iter_stopped"] = {s: sum(r["iteration_stopped"] == s for r in by["iter"].values())
                               for s in {r["iteration_stopped"] for r in by["iter"].values()}}
    if by["paper"]:
        harm = [f"{m}:{rec}/{mass:.0f}" for m in ("comp", "iter") for (rec, mass), r in by[m].items()
                if (rec, mass) in by["paper"] and r["nrms_time_pct"] > by["paper"][(rec, mass)]["nrms_time_pct"]]
        out["no_case_worse_than_uncompensated"] = not harm
        out["worse_than_uncompensated"] = harm
    out.update(_robustness(rows, controller))
    return out


def _robustness(rows: list[dict], controller: str) -> dict:
    out: dict = {}
    pert = {}
    for r in rows:
        if r.get("method") == "iter" and r.get("plant", "committed") != "committed" and r["controller"] == controller:
            pert.setdefault(r["plant"], []).append(r)
    if pert:
        out["perturbed_iter"] = {
            name: {"median_nrms_pct": _medians(rs), "worst_nrms_pct": max(r["nrms_time_pct"] for r in rs),
                   "meets_iteration_figure": (all(v <= ITER_MEDIAN_PCT for v in _medians(rs).values())
                                              and max(r["nrms_time_pct"] for r in rs) <= ITER_CASE_PCT)}
            for name, rs in sorted(pert.items())}
    comp = {(r["record"], r["mass_kg"], bool(r.get("adaptive")), bool(r.get("damage"))): r for r in rows
            if r.get("method") == "comp" and r.get("plant", "committed") == "committed"
            and r.get("inner", "paper") == "paper" and r["controller"] == controller}
    damaged = [k for k in comp if k[3]]
    if damaged:
        recs = sorted({(k[0], k[1]) for k in damaged})

        def med(adaptive, damage):
            v = [comp[(rec, m, adaptive, damage)]["nrms_time_pct"] for rec, m in recs
                 if (rec, m, adaptive, damage) in comp]
            return float(np.median(v)) if v else float("nan")

        undamaged = med(False, False)
        out["damage"] = {"masses_kg": sorted({m for _, m in recs}), "fixed_undamaged_median_pct": undamaged,
                         "fixed_damaged_median_pct": med(False, True),
                         "adaptive_undamaged_median_pct": med(True, False),
                         "adaptive_damaged_median_pct": med(True, True)}
        d = out["damage"]
        d["adaptive_ratio_to_undamaged"] = d["adaptive_damaged_median_pct"] / undamaged
        d["adaptive_ratio_to_own_undamaged"] = d["adaptive_damaged_median_pct"] / d["adaptive_undamaged_median_pct"]
        d["fixed_ratio_to_undamaged"] = d["fixed_damaged_median_pct"] / undamaged
        # "Within 1.3x of its undamaged figure": held against the adaptive run's own undamaged
        # figure and against the fixed inverse's, whichever is the stricter.
        d["adaptive_within_1_3x"] = max(d["adaptive_ratio_to_undamaged"],
                                        d["adaptive_ratio_to_own_undamaged"]) <= DAMAGE_RATIO
    return out


def accuracy_md(acc: dict) -> str:
    """The acceptance figures as a markdown section."""
    if not any(k.startswith(("comp_", "iter_")) for k in acc):
        return ""
    lines = ["### Accuracy methods (mrac+tvc; paper = uncompensated, comp = single-pass inverse "
             "identified per specimen, iter = drive iteration)", "",
             "| method | " + " | ".join(f"{m} kg" for m in acc.get("paper_median_nrms_pct", acc.get("comp_median_nrms_pct", {})))
             + " |", "|---|" + "---|" * len(acc.get("paper_median_nrms_pct", acc.get("comp_median_nrms_pct", {})))]
    for method in ("paper", "comp", "iter"):
        for key, what in (("nrms_pct", "time"), ("nrms_strong_pct", "strong"), ("nrms_truth_pct", "truth")):
            med = acc.get(f"{method}_median_{key}")
            if med:
                lines.append(f"| {method} median NRMS {what} % | " + " | ".join(f"{v:.3f}" for v in med.values()) + " |")
    lines.append("")
    if "comp_median_le_2_3_every_mass" in acc:
        lines.append(f"- comp median <= 2.3 % at every mass: **{acc['comp_median_le_2_3_every_mass']}**; "
                     f"<= 1.5 % bare: **{acc['comp_bare_median_le_1_5']}**")
    if "iter_median_le_0_8_every_mass" in acc:
        w = acc["iter_worst_case"]
        lines.append(f"- iter median <= 0.8 % at every mass: **{acc['iter_median_le_0_8_every_mass']}**; every case "
                     f"<= 1.5 %: **{acc['iter_every_case_le_1_5']}** (worst {w['record']} {w['mass_kg']:.0f} kg "
                     f"{w['nrms_time_pct']:.3f} %); median by iteration: "
                     + ", ".join(f"{v:.2f}" for v in acc["iter_median_by_iteration_pct"])
                     + f"; stopped: {acc['iter_stopped']}")
    if "no_case_worse_than_uncompensated" in acc:
        lines.append(f"- no comp or iter case worse than uncompensated mrac+tvc: "
                     f"**{acc['no_case_worse_than_uncompensated']}**"
                     + (f" ({', '.join(acc['worse_than_uncompensated'])})" if acc["worse_than_uncompensated"] else ""))
    for name, p in acc.get("perturbed_iter", {}).items():
        lines.append(f"- perturbed plant {name}, iter re-identified: median "
                     + ", ".join(f"{m} kg {v:.3f} %" for m, v in p["median_nrms_pct"].items())
                     + f", worst {p['worst_nrms_pct']:.3f} %: meets the iteration figure **{p['meets_iteration_figure']}**")
    if "damage" in acc:
        d = acc["damage"]
        lines.append(f"- damage (k_s -40 % at half the record, {d['masses_kg']} kg), median NRMS: fixed inverse "
                     f"{d['fixed_undamaged_median_pct']:.3f} % undamaged, {d['fixed_damaged_median_pct']:.3f} % damaged "
                     f"({d['fixed_ratio_to_undamaged']:.2f}x); adaptive {d['adaptive_undamaged_median_pct']:.3f} % / "
                     f"{d['adaptive_damaged_median_pct']:.3f} % ({d['adaptive_ratio_to_own_undamaged']:.2f}x of its own "
                     f"undamaged figure, {d['adaptive_ratio_to_undamaged']:.2f}x of the fixed inverse's): within 1.3x "
                     f"**{d['adaptive_within_1_3x']}**")
    return "\n".join(lines)
