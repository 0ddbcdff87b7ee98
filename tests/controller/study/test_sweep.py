"""Study files and `shaketable sweep`: validation naming the key, the designs (Latin
hypercube strata, full grid), the plant the case really runs on, a failed case kept as a row
with its cause, a method registered with one line, and the example study end to end."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.study import cases as C
from controller.study.spec import StudyError, load_study, parse_study

from conftest import REPO_ROOT

EXAMPLE = REPO_ROOT / "deploy" / "studies" / "robustness.toml"
SHORT = {"synthetic": [{"name": "short", "spectrum": ["7", "II", 1], "seed": 5, "duration_s": 2.0}]}


def _study(**sections):
    data = {"study": {"design": "lhs", "samples": 4, "seed": 1}, "motions": SHORT}
    data.update(sections)
    return data


@pytest.mark.parametrize("edit,key", [
    ({"study": {"design": "sobol", "samples": 4}}, "study.design"),
    ({"study": {"design": "lhs"}}, "study.samples"),
    ({"study": {"design": "lhs", "samples": 0}}, "study.samples"),
    ({"study": {"design": "lhs", "samples": 2, "colour": 1}}, "study.colour"),
    ({"plant": {"valve.colour": {"range": [1, 2]}}}, "plant.valve.colour"),
    ({"plant": {"valve.delay_s": {"range": [0.003, 0.002]}}}, "plant.valve.delay_s.range"),
    ({"plant": {"valve.delay_s": {"range": [0.001, 0.002], "values": [1]}}}, "plant.valve.delay_s"),
    ({"plant": {"valve.delay_s": 0.002}}, "plant.valve.delay_s"),
    ({"plant": {"hydraulics.bulk_modulus_pa": {"range": [0.0, 7e8], "log": True}}}, "plant.hydraulics.bulk_modulus_pa.range"),
    ({"study": {"design": "grid"}, "plant": {"valve.delay_s": {"range": [0.001, 0.002]}}}, "plant.valve.delay_s.points"),
    ({"plant": {"valve.delay_s": {"range": [0.001, 0.002], "points": 3}}}, "plant.valve.delay_s.points"),
    ({"motions": {}}, "motions"),
    ({"motions": {"records": ["nacc1", "nacc1"]}}, "motions.records"),
    ({"motions": {"synthetic": [{"name": "x", "spectrum": ["11", "II", 1], "seed": 1, "duration_s": 2.0}]}},
     "motions.synthetic[0].spectrum"),
    ({"motions": {"synthetic": [{"name": "x", "seed": 1, "duration_s": 2.0}]}}, "motions.synthetic[0]"),
    ({"motions": {"records": ["nacc1"], "scale": -1}}, "motions.scale"),
    ({"methods": {"controllers": ["pid"]}}, "methods.controllers"),
    ({"methods": {"methods": ["magic"]}}, "methods.methods"),
    ({"metrics": {"names": ["nrms_time_pct"], "primary": "freq_error"}}, "metrics.primary"),
    ({"metrics": {"names": ["beauty"]}}, "metrics.names"),
    ({"extras": {}}, "extras"),
    ({"plant": {"specimen.damage_pct": {"values": [0.0, 100.0]}}}, "plant.specimen.damage_pct"),
    ({"plant": {"specimen.mass_kg": {"range": [-1.0, 10.0]}}}, "plant.specimen.mass_kg"),
    ({"plant": {"hydraulics.bulk_modulus_pa": {"values": [0.0]}}}, "plant.hydraulics.bulk_modulus_pa"),
])
def test_bad_study_names_the_key(edit, key):
    with pytest.raises(StudyError) as err:
        parse_study(_study(**edit), "bad.toml")
    msg = str(err.value)
    assert msg.startswith(f"bad.toml: {key}:") and "\n" not in msg, msg


def test_unreadable_study_file_is_one_line(tmp_path, capsys):
    from controller.cli import main
    bad = tmp_path / "broken.toml"
    bad.write_text("[study\nname = 1\n")
    assert main(["sweep", "--spec", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.toml" in err[0] and "TOML" in err[0]


def test_latin_hypercube_fills_every_stratum_and_is_seeded():
    """Latin hypercube property: each parameter's n samples fall one per 1/n stratum of its range."""
    data = _study(plant={"valve.delay_s": {"range": [0.002, 0.003]},
                         "hydraulics.bulk_modulus_pa": {"range": [4.9e8, 7.0e8], "log": True},
                         "specimen.mass_kg": {"values": [0.0, 2500.0, 7500.0, 10000.0]}})
    data["study"]["samples"] = 16
    st = parse_study(data)
    samples = [dict(s) for s in st.plant_samples()]
    strata = np.floor((np.array([s["valve.delay_s"] for s in samples]) - 0.002) / 0.001 * 16)
    assert sorted(strata) == list(range(16))
    beta = np.log([s["hydraulics.bulk_modulus_pa"] for s in samples])
    lo, hi = math.log(4.9e8), math.log(7.0e8)
    assert sorted(np.floor((beta - lo) / (hi - lo) * 16)) == list(range(16))
    masses = [s["specimen.mass_kg"] for s in samples]
    assert all(masses.count(m) == 4 for m in (0.0, 2500.0, 7500.0, 10000.0))  # 16 strata over 4 values
    assert [dict(s) for s in parse_study(data).plant_samples()] == samples  # the seed fixes the draw
    data["study"]["seed"] = 2
    assert [dict(s) for s in parse_study(data).plant_samples()] != samples


def test_grid_is_the_full_product_and_cases_share_noise_per_plant_and_motion():
    data = {"study": {"design": "grid", "seed": 3},
            "plant": {"valve.delay_s": {"range": [0.002, 0.003], "points": 3},
                      "specimen.mass_kg": {"values": [0.0, 7500.0]}},
            "motions": {"records": ["nacc1", "nacc2"]}, "methods": {"controllers": ["tvc-paper", "mrac"]}}
    st = parse_study(data)
    plants = [dict(s) for s in st.plant_samples()]
    assert len(plants) == 6
    assert {(p["valve.delay_s"], p["specimen.mass_kg"]) for p in plants} == {
        (d, m) for d in (0.002, 0.0025, 0.003) for m in (0.0, 7500.0)}
    cases = st.cases({"nacc1": 1.0, "nacc2": 1.0})
    assert len(cases) == 6 * 2 * 2 and [c.index for c in cases] == list(range(24))
    seeds = {}
    for c in cases:
        seeds.setdefault((c.sample, c.motion.name), set()).add(c.seed)
    assert all(len(s) == 1 for s in seeds.values())  # both controllers see the same noise
    assert len({next(iter(s)) for s in seeds.values()}) == len(seeds)  # and each plant x motion its own


def test_case_runs_on_the_plant_it_names():
    """plant_for puts every study quantity where the simulator reads it."""
    plant, mass, damage = C.plant_for({"valve.bandwidth_hz": 60.0, "sensors.noise_scale": 2.0,
                                       "specimen.mass_kg": 7500.0, "specimen.damage_pct": 40.0,
                                       "hydraulics.bulk_modulus_pa": 4.9e8})
    from plant_sim.params import load_plant_params
    nominal = load_plant_params()
    assert plant.valve.natural_freq_rad_s == 2 * math.pi * 60.0
    assert plant.sensors.accel_noise_m_s2 == 2.0 * nominal.sensors.accel_noise_m_s2
    assert plant.sensors.lvdt_noise_m == 2.0 * nominal.sensors.lvdt_noise_m
    assert plant.hydraulics.bulk_modulus_pa == 4.9e8 and (mass, damage) == (7500.0, 40.0)
    assert dataclasses.replace(plant, valve=nominal.valve, sensors=nominal.sensors,
                               hydraulics=nominal.hydraulics) == nominal


def _one_case(**plant):
    st = parse_study(_study(methods={"controllers": ["tvc-paper"]}))
    return dataclasses.replace(st.cases({"short": 1.0})[0], plant=tuple(plant.items()))


def test_damage_halfway_changes_only_the_second_half():
    """With damage the first half of the record is the undamaged run's, sample for sample."""
    from controller.api import build_controller
    runs = {}
    for dmg in (0.0, 40.0):
        setup = C.setup_for(_one_case(**{"specimen.mass_kg": 7500.0, "specimen.damage_pct": dmg}))
        ctrl = build_controller("tvc-paper", setup.dt_s)
        ctrl.load(setup.desired_m_s2)
        runs[dmg] = C.drive(setup, ctrl)
    a, b = runs[0.0].acc_m_s2, runs[40.0].acc_m_s2
    half = a.size // 2
    assert a.size == b.size and np.array_equal(a[:half], b[:half])
    assert np.max(np.abs(a[half:] - b[half:])) > 1e-3  # a 40 % softer 7.5 t specimen moves the table


def test_failed_case_is_a_row_with_its_cause_and_registered_method_runs(tmp_path, capsys):
    from controller.cli import main
    from controller.study.sweep import read_csv

    def halved(setup):  # a method registered with one line: the paper's run, and a new metric
        row = C.run_paper(setup)
        if setup.mass_kg > 0:
            raise RuntimeError(f"cannot halve with {setup.mass_kg:.0f} kg mounted")
        return {**row, "half_nrms_pct": row["nrms_time_pct"] / 2}

    C.register_method("halved", halved, metrics=("half_nrms_pct",))
    try:
        spec = tmp_path / "s.toml"
        spec.write_text('[study]\ndesign = "grid"\n[plant]\n"specimen.mass_kg" = { values = [0.0, 2500.0] }\n'
                        '[motions]\nsynthetic = [{ name = "short", spectrum = ["7", "II", 1], seed = 5, duration_s = 2.0 }]\n'
                        '[methods]\ncontrollers = ["tvc-paper"]\nmethods = ["paper", "halved"]\n'
                        '[metrics]\nnames = ["nrms_time_pct"]\n')
        rc = main(["sweep", "--spec", str(spec), "--out", str(tmp_path / "o"), "--jobs", "1", "--no-figures"])
        out = capsys.readouterr()
        assert rc == 1
        rows = read_csv(tmp_path / "o" / "results.csv")
        assert [r["status"] for r in rows] == ["ok", "ok", "ok", "failed"]
        assert [r["method"] for r in rows] == ["paper", "halved", "paper", "halved"]
        assert rows[0]["nrms_time_pct"] == rows[1]["nrms_time_pct"]
        assert rows[3]["error"] == "RuntimeError: cannot halve with 2500 kg mounted"
        assert "case 3 (sample 1, short, tvc-paper, halved) failed: RuntimeError" in out.err
        assert (tmp_path / "o" / "summary.json").is_file()
    finally:
        del C.METHODS["halved"]


def test_example_study_with_limit_writes_table_and_figures(tmp_path):
    """The shipped study through the console script on the default executor."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    from controller.study.sweep import FIGURES, read_csv

    out = tmp_path / "quick"
    r = subprocess.run([str(Path(sys.executable).with_name("shaketable")), "sweep", "--spec", str(EXAMPLE),
                        "--out", str(out), "--limit", "8", "--jobs", "2"],
                       capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr
    study = load_study(EXAMPLE)
    rows = read_csv(out / "results.csv")
    assert len(rows) == 8 and all(r["status"] == "ok" for r in rows)
    assert [(r["motion"], r["controller"]) for r in rows] == [
        (m, k) for m in ("nacc1", "nacc2") for k in study.controllers]
    first = dict(study.plant_samples()[0])
    for row in rows:  # every row ran on plant sample 0, and has every metric the study names
        assert all(row[k] == v for k, v in first.items())
        assert all(np.isfinite(row[m]) for m in study.metrics)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cases"] == 8 and summary["failed"] == 0
    med = summary["by_controller_method"]["mrac+tvc/paper"]["median"]
    assert med == float(np.median([r["nrms_time_pct"] for r in rows if r["controller"] == "mrac+tvc"]))
    for name in FIGURES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("path", sorted((REPO_ROOT / "deploy" / "studies").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_studies_load(path):
    study = load_study(path)
    assert study.motions and study.controllers and study.metrics
