"""A reduced campaign: 2 synthetic motions x 2 masses x 4 controllers, through the CLI and the API.

The campaign is run once as `shaketable campaign ... --jobs 2` (a subprocess of the installed
console script).  Its numbers are then checked against runs made here with the public pieces
(build_controller, InProcessDriver, run_case, controller.metrics) and the case's own seed, so
the summary must be what those pieces compute, not merely well-formed.  Only tvc-paper rows are
recomputed: its gains are fixed, while tuned.toml may be rewritten by a tuning run meanwhile.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.api import CONTROLLER_KINDS, build_controller
from controller.campaign import Case, run_cases
from controller.campaign_cli import write_outputs
from controller.metrics import nrms_time_pct
from controller.motion import prepare, resolve
from controller.runner import run_case
from drivers.sim import InProcessDriver

from conftest import REPO_ROOT

SHAKETABLE = Path(sys.executable).with_name("shaketable")
RECORDS = ("nacc1", "nacc2")
MASSES = (0.0, 10000.0)
ROW_KEYS = {"record", "mass_kg", "controller", "nrms_time_pct", "freq_error", "peak_error_pct", "convergence_s"}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    r = subprocess.run([str(SHAKETABLE), "campaign", "--records", ",".join(RECORDS), "--masses", "0,10000",
                        "--out", str(out), "--no-figures", "--jobs", "2"],
                       capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    return r, out


@pytest.fixture(scope="module")
def summary(campaign):
    r, out = campaign
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())


def _own_nrms(record: str, mass: float, scale: float, seed: int) -> float:
    motion = prepare(resolve(record), 1000.0, scale=scale)
    ctrl = build_controller("tvc-paper", 1e-3)
    ctrl.load(motion.acc_m_s2)
    res = run_case(ctrl, InProcessDriver(1000.0, mass, seed=seed), record_signals=False)
    return nrms_time_pct(res.desired_m_s2, res.acc_m_s2)


def test_cli_exit_and_outputs(campaign):
    r, out = campaign
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert (out / "summary.json").is_file() and (out / "tables.md").is_file()
    assert not list(out.glob("*.png"))  # --no-figures
    md = (out / "tables.md").read_text()
    assert "Table 3" in md
    for m in ("| 0 | median |", "| 10000 | median |"):
        assert m in md


def test_summary_rows(summary):
    rows = summary["runs"]
    assert len(rows) == len(RECORDS) * len(MASSES) * len(CONTROLLER_KINDS)
    assert {(r["record"], r["mass_kg"], r["controller"]) for r in rows} == set(
        itertools.product(RECORDS, MASSES, CONTROLLER_KINDS))
    for r in rows:
        assert ROW_KEYS <= set(r), set(r)
        assert math.isfinite(r["nrms_time_pct"]) and r["nrms_time_pct"] > 0.0
        assert math.isfinite(r["freq_error"]) and r["freq_error"] >= 0.0
        assert math.isfinite(r["peak_error_pct"]) and r["peak_error_pct"] >= 0.0
        assert r["convergence_s"] is None or r["convergence_s"] >= 0.0  # NaN (never settled) -> null
        assert r["seed"] == Case(r["record"], r["mass_kg"], r["controller"]).seed
    assert set(summary["scales"]) == set(RECORDS)
    assert all(0.0 < s <= 1.0 for s in summary["scales"].values())


def test_seed_is_shared_by_the_controllers_of_a_case(summary):
    seeds = {}
    for r in summary["runs"]:
        seeds.setdefault((r["record"], r["mass_kg"]), set()).add(r["seed"])
    assert all(len(s) == 1 for s in seeds.values())
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)  # ... and differs between cases


def test_tvc_paper_nrms_is_what_the_pieces_compute(summary):
    row = next(r for r in summary["runs"]
               if (r["record"], r["mass_kg"], r["controller"]) == ("nacc1", 0.0, "tvc-paper"))
    seed = Case("nacc1", 0.0, "tvc-paper").seed
    ours = _own_nrms("nacc1", 0.0, summary["scales"]["nacc1"], seed)
    assert row["nrms_time_pct"] == pytest.approx(ours, rel=1e-12)
    # The seed matters: another noise stream gives a (slightly) different number.
    assert _own_nrms("nacc1", 0.0, summary["scales"]["nacc1"], seed + 1) != ours


def test_api_pool_and_write_outputs(summary, tmp_path):
    """run_cases over a 2-process pool returns rows in case order equal to the CLI's, and
    write_outputs writes the summary and the tables."""
    scales = summary["scales"]
    cases = [Case("nacc2", 10000.0, "tvc-paper", scales["nacc2"]), Case("nacc1", 10000.0, "tvc-paper", scales["nacc1"])]
    rows = run_cases(cases, jobs=2)
    assert [(r["record"], r["mass_kg"]) for r in rows] == [("nacc2", 10000.0), ("nacc1", 10000.0)]
    cli = {(r["record"], r["mass_kg"], r["controller"]): r for r in summary["runs"]}
    for r in rows:
        ref = cli[(r["record"], r["mass_kg"], r["controller"])]
        for k in ("nrms_time_pct", "freq_error", "peak_error_pct", "peak_disp_m"):
            assert r[k] == pytest.approx(ref[k], rel=1e-12), k
    written = write_outputs(rows, scales, tmp_path, wall_s=1.0, figures=False)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert len(on_disk["runs"]) == 2 and on_disk["scales"] == scales
    assert on_disk["runs"][0]["nrms_time_pct"] == pytest.approx(rows[0]["nrms_time_pct"], rel=1e-15)
    assert "acceptance" in written and (tmp_path / "tables.md").read_text().startswith("# Campaign results")
    assert np.isfinite(on_disk["acceptance"]["median_nrms_pct"]["tvc-paper"]["10000"])
