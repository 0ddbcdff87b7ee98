"""`shaketable tune --robust` on a tiny family: it writes a separate parameter file, leaves
the paper-protocol tuning alone, and the statistic it reports is the one the public pieces
compute for the written gains over the family."""

from __future__ import annotations

import numpy as np
import pytest

from controller.params import TUNED_PATH, load_controller_params

FAMILY = """
[study]
design = "grid"
seed = 4
[plant]
"specimen.mass_kg" = { values = [0.0, 7500.0] }
[motions]
synthetic = [{ name = "train", spectrum = ["7", "II", 1], seed = 4242, duration_s = 2.0 }]
[methods]
controllers = ["mrac+tvc"]  # one case per plant x motion (the tuner sets the controller)
"""


def _family_nrms(params, kind: str) -> list[float]:
    """NRMS of ``kind`` with ``params`` on each family case, from the public pieces."""
    from controller.api import build_controller
    from controller.metrics import nrms_time_pct
    from controller.motion import prepare
    from controller.motion.synthetic import GB50011Spectrum, SYNTHETIC_DT_S, synthesize
    from controller.runner import run_case
    from controller.study.spec import parse_study
    from drivers.sim import InProcessDriver
    import tomllib

    family = parse_study(tomllib.loads(FAMILY))
    gm = synthesize(GB50011Spectrum("7", "II", 1), 2.0, SYNTHETIC_DT_S, 4242, (0.16, 1.2, 4.375), name="train")
    desired = prepare(gm, 1000.0).acc_m_s2
    out = []
    for case in family.cases({"train": 1.0}):
        ctrl = build_controller(kind, 1e-3, params=params)
        ctrl.load(desired)
        res = run_case(ctrl, InProcessDriver(1000.0, dict(case.plant)["specimen.mass_kg"], seed=case.seed),
                       record_signals=False)
        out.append(nrms_time_pct(res.desired_m_s2, res.acc_m_s2))
    return out


def test_robust_tune_writes_its_own_file_with_the_family_statistic(tmp_path, capsys):
    from controller.cli import main

    family = tmp_path / "family.toml"
    family.write_text(FAMILY)
    committed = TUNED_PATH.read_bytes()
    out = tmp_path / "robust.toml"
    rc = main(["tune", "--robust", "--family", str(family), "--only", "mrac", "--budget", "20",
               "--statistic", "q75", "--executor", "pool", "--jobs", "2", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert TUNED_PATH.read_bytes() == committed  # the paper-protocol tuning is untouched
    robust = load_controller_params(tuned_path=out)
    assert robust.tvc_tuned == load_controller_params().tvc_tuned  # --only mrac keeps tvc as committed
    assert robust.mrac_gains != load_controller_params().mrac_gains
    nrms = _family_nrms(robust, "mrac+tvc")
    assert robust.tuning.nrms_mrac_tvc_pct == pytest.approx(np.quantile(nrms, 0.75), rel=1e-12)
    assert robust.tuning.nrms_tvc_tuned_pct == pytest.approx(
        np.quantile(_family_nrms(robust, "tvc-tuned"), 0.75), rel=1e-12)
    assert "q75 of time-domain NRMS" in out.read_text()


@pytest.mark.parametrize("argv,word", [
    (["--robust", "--out", str(TUNED_PATH)], "--out"),
    (["--robust", "--statistic", "median"], "--statistic"),
    (["--robust", "--statistic", "q100"], "--statistic"),
    (["--family", "deploy/studies/robust_tune.toml"], "--family"),
])
def test_bad_robust_options_are_one_line(argv, word, capsys):
    from controller.cli import main
    assert main(["tune", "--budget", "20", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err


def test_family_with_a_campaign_record_is_refused(tmp_path, capsys):
    from controller.cli import main
    family = tmp_path / "leaky.toml"
    family.write_text(FAMILY.replace('synthetic = [', 'records = ["nacc3"]\nsynthetic = ['))
    assert main(["tune", "--robust", "--family", str(family), "--budget", "20", "--out", str(tmp_path / "r.toml")]) == 2
    err = capsys.readouterr().err
    assert "nacc3 is one of the campaign's records" in err and not (tmp_path / "r.toml").exists()
