"""The campaign's comp and iter methods on one small case each (the full set is a benchmark)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.accuracy.seeds import run_seed
from controller.campaign import Case, build_method_cases, run_one
from controller.campaign_cli import write_outputs


@pytest.fixture(scope="module")
def rows():
    paper = run_one(Case("nacc1", 2500.0, "mrac+tvc"))
    comp = run_one(Case("nacc1", 2500.0, "mrac+tvc", method="comp"))
    it = run_one(Case("nacc1", 2500.0, "mrac+tvc", method="iter"))
    return [paper, comp, it]


def test_methods_improve_on_the_controller_alone_and_report_every_metric(rows):
    paper, comp, it = rows
    assert [r["method"] for r in rows] == ["paper", "comp", "iter"]
    for r in rows:
        for key in ("nrms_time_pct", "nrms_strong_pct", "nrms_truth_pct"):
            assert r[key] > 0.0
    assert comp["nrms_time_pct"] < 0.6 * paper["nrms_time_pct"]
    assert it["nrms_time_pct"] < comp["nrms_time_pct"]
    assert len(it["iteration_nrms_pct"]) == 6 and it["iteration_stopped"] == "completed"
    assert it["nrms_time_pct"] == min(it["iteration_nrms_pct"])
    # The noise-free figure is below the measured one: the sensor noise is part of the error.
    assert it["nrms_truth_pct"] < it["nrms_time_pct"]


def test_every_run_has_its_own_noise_seed(rows):
    paper, comp, it = rows
    seeds = {paper["seed"], comp["seed"], it["seed"],
             *(run_seed("nacc1", 2500.0, "iter", k) for k in range(6))}
    assert len(seeds) == 3 + 6 - 1     # the iter row's seed is that of its best iteration


def test_summary_json_holds_methods_and_no_nan(rows, tmp_path):
    write_outputs([dict(r) for r in rows], {"nacc1": 1.0}, tmp_path, 1.0, figures=True)
    text = (tmp_path / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    summary = json.loads(text)
    assert {r["method"] for r in summary["runs"]} == {"paper", "comp", "iter"}
    acc = summary["acceptance"]["accuracy"]
    assert acc["no_case_worse_than_uncompensated"] is True
    assert (tmp_path / "fig_accuracy_error_vs_iteration.png").stat().st_size > 0
    assert "Accuracy methods" in (tmp_path / "tables.md").read_text()


def test_robustness_cases_cover_damage_and_perturbed_plants():
    cases = build_method_cases(["taft"], [0.0, 7500.0], ["comp", "iter"], {"taft": 1.0}, 1000.0, None,
                               robustness=True)
    assert {(c.method, c.mass_kg) for c in cases if c.plant == "committed" and not c.damage
            and not c.adaptive} == {("comp", 0.0), ("comp", 7500.0), ("iter", 0.0), ("iter", 7500.0)}
    assert {(c.adaptive, c.damage) for c in cases if c.damage or c.adaptive} == {(False, True), (True, False),
                                                                                   (True, True)}
    assert {c.plant for c in cases} == {"committed", "specimen-8hz", "bulk-70pct", "valve-60hz-3ms"}


def test_robustness_cases_follow_the_methods_run():
    comp = build_method_cases(["taft"], [0.0], ["comp"], {"taft": 1.0}, 1000.0, None, robustness=True)
    assert {c.plant for c in comp} == {"committed"} and any(c.damage for c in comp)
    assert any(c.mass_kg == 7500.0 and not c.damage and not c.adaptive for c in comp)   # the damage's reference
    it = build_method_cases(["taft"], [0.0], ["iter"], {"taft": 1.0}, 1000.0, None, robustness=True)
    assert not any(c.damage or c.adaptive for c in it) and {c.plant for c in it} > {"committed"}


def test_update_replaces_the_repeated_runs_and_keeps_the_others(tmp_path):
    from controller.campaign_cli import merge_runs

    def row(rec, method, nrms, **kw):
        return {"record": rec, "mass_kg": 0.0, "controller": "mrac+tvc", "method": method, "nrms_time_pct": nrms, **kw}

    old = {"runs": [row("taft", "paper", 5.0), row("taft", "comp", 2.0), row("taft", "comp", 3.0, damage=True)],
           "cold_start_runs": [row("taft", "paper", 9.0, cold_start=True, convergence_s=None)],
           "scales": {"taft": 1.0, "kobe": 0.77}, "campaign_wall_s": 900.0}
    (tmp_path / "summary.json").write_text(json.dumps(old))
    rows, scales, wall_s = merge_runs(tmp_path / "summary.json", [row("taft", "comp", 1.0)], {"taft": 1.0})
    assert sorted((r["method"], bool(r.get("damage")), bool(r.get("cold_start")), r["nrms_time_pct"]) for r in rows) == [
        ("comp", False, False, 1.0), ("comp", True, False, 3.0), ("paper", False, False, 5.0), ("paper", False, True, 9.0)]
    assert scales == {"taft": 1.0, "kobe": 0.77} and wall_s == 900.0
    assert np.isnan(next(r for r in rows if r.get("cold_start"))["convergence_s"])   # null read back as NaN
    (tmp_path / "summary.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="is not a campaign summary"):
        merge_runs(tmp_path / "summary.json", [], {})
