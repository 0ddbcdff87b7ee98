"""Identification on the service (real ZeroMQ, lockstep): a characterisation run recorded like
any run, its response estimated from the recording with the offline estimator.

* against the offline identification of the same plant, noise and sensor seed (the lockstep
  service runs the campaign's run sample for sample, so the responses agree to rounding);
* against the figures the outside study of this plant measured at 10 t (|H| about 0.85 at
  1 Hz, the 5 Hz specimen notch about 0.33);
* against scipy's exact response of a linear plant behind the Driver contract, played by the
  service with a pass-through controller (the linear plant of test_accuracy_linear).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from controller.accuracy.frf import load_frf
from controller.accuracy.identify import identify
from controller.accuracy.methods import build_case_controller, make_driver
from controller.accuracy.params import load_accuracy_params
from controller.accuracy.service_identify import identify_on_service, service_identify_seed
from controller.campaign import Case
from controller.service.client import CommandRefused
from controller.service.protocol import ProtocolError
from controller.service.recorder import read_recording

RATE_HZ = 1000.0
KIND = "mrac+tvc"
IDENT = load_accuracy_params().identification


def _lockstep(records=None, **extra):
    cfg = {"loop": {"clock": "lockstep", "rate_hz": int(RATE_HZ)}, "driver": {"sim": {"seed": 5}}}
    if records is not None:
        cfg["controller"] = {"records_dir": str(records)}
    cfg.update(extra)
    return cfg


def test_identify_on_the_service_equals_the_offline_identification_at_10t(operator_service, tmp_path):
    """`shaketable identify --service` at 10 t: the frf.h5 it writes equals the offline
    identification with the same noise and sensor seed; the notch and the 1 Hz gain are the
    study's; the recording says it is a characterisation run and with which noise."""
    from controller.cli import main

    mass = 10_000.0
    client, _ = operator_service(_lockstep())
    out = tmp_path / "out"
    rc = main(["identify", "--service", client.endpoint, "--mass", str(mass), "--controller", KIND,
               "--duration", "100", "--out", str(out)])
    assert rc == 0
    served = load_frf(out / "frf.h5")
    assert (out / "frf.png").stat().st_size > 10_000
    summary = json.loads((out / "identify.json").read_text())

    seed = service_identify_seed(KIND, mass)
    ident = dataclasses.replace(IDENT, duration_s=100.0)
    case = Case("identify", mass, KIND, rate_hz=RATE_HZ)
    offline, _ = identify(build_case_controller(case), make_driver(case, seed), ident, RATE_HZ, {})
    np.testing.assert_array_equal(served.f_hz, offline.f_hz)
    np.testing.assert_allclose(served.h, offline.h, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(served.coherence, offline.coherence, rtol=1e-9, atol=1e-12)
    assert served.gain_at(1.0) == pytest.approx(0.85, abs=0.05)
    assert served.gain_at(5.0) == pytest.approx(0.33, abs=0.05)
    assert summary["resolution_hz"] == pytest.approx(1.0 / IDENT.segment_s)   # 0.025 Hz bins

    prov = served.provenance
    assert prov["rig"] == "sim:committed" and prov["specimen_mass_kg"] == mass
    assert prov["controller"] == KIND and prov["sensor_seed"] == seed and "created_utc" in prov
    raw = read_recording(prov["recording"])
    attrs = raw["attrs"]
    assert attrs["run_kind"] == "characterise" and attrs["seed"] == seed
    noise = attrs["record_provenance"]
    assert noise["noise_band_hz"] == [IDENT.f_lo_hz, IDENT.f_hi_hz]
    assert noise["noise_rms_m_s2"] == IDENT.rms_m_s2 and noise["duration_s"] == 100.0
    assert noise["noise_seed"] == IDENT.seed


def test_characterise_requests_are_checked_and_refused_in_one_line(operator_service):
    client, _ = operator_service(_lockstep())

    def refusal(**args):
        # The client checks the schema before sending (ProtocolError); the service refuses
        # what only it can judge (CommandRefused).  Both in one line naming the problem.
        with pytest.raises((CommandRefused, ProtocolError)) as exc:
            client.check("load", controller=KIND, **args)
        assert "\n" not in str(exc.value)
        return str(exc.value)

    assert "f_lo_hz 5 Hz must be below f_hi_hz 2 Hz" in refusal(characterise={"f_lo_hz": 5.0, "f_hi_hz": 2.0})
    assert "rate/2" in refusal(characterise={"f_hi_hz": 600.0})
    assert "'characterise.rms_m_s2'" in refusal(characterise={"rms_m_s2": -1.0})
    assert "level" in refusal(characterise={"level": 1.0})
    assert "not scale" in refusal(characterise={}, scale=0.5)
    assert "exactly one of record" in refusal(characterise={}, record="nacc1")
    # 3 m/s^2 RMS of 0.1-40 Hz noise is about 0.75 m peak: beyond the 0.25 m stroke.
    msg = refusal(characterise={"rms_m_s2": 3.0})
    assert msg.startswith("infeasible: characterise: ") and "table displacement" in msg
    assert "the largest rms_m_s2 that fits is 0.903 m/s^2" in msg
    reply = client.check("load", controller=KIND, characterise={"duration_s": 20.0})
    assert reply["n_samples"] == 20_000 and reply["record"] == "noise_0.1-40Hz"


class _LinearPlantOnService:
    """The linear plant and pass-through controller of test_accuracy_linear, as the service's
    driver and controller factories."""

    def __init__(self):
        from test_accuracy_linear import LinearDriver, PassThrough

        self.driver = LinearDriver(noise=0.002)
        self.passthrough = PassThrough

    def driver_factory(self, config, plant_params, mass_kg):
        return self.driver

    def controller_factory(self, kind, dt_s, *, params=None, rig=None):
        return self.passthrough(kind, dt_s)


def test_service_identification_of_a_linear_plant_matches_the_exact_response(operator_service):
    """scipy's G(z) of the plant is the reference: within 3 % over 0.5-30 Hz, and at 1 and 5 Hz."""
    lin = _LinearPlantOnService()
    # The linear plant reports no displacement: the frozen-channel check would call it stuck.
    client, _ = operator_service(_lockstep(safety={"stuck_time_s": 1.0e6}),
                                 driver_factory=lin.driver_factory,
                                 controller_factory=lin.controller_factory)
    ident = dataclasses.replace(IDENT, duration_s=120.0, segment_s=10.0)
    frf, rec = identify_on_service(client, ident, mass_kg=0.0, controller=KIND, sensor_seed=None,
                                   timeout_s=300.0)
    band = (frf.f_hz >= 0.5) & (frf.f_hz <= 30.0)
    exact = lin.driver.response(frf.f_hz[band])
    assert np.max(np.abs(frf.h[band] - exact) / np.abs(exact)) < 0.03
    for f in (1.0, 5.0):
        h_exact = lin.driver.response(np.array([f]))[0]
        assert abs(frf.at(np.array([f]))[0] - h_exact) / abs(h_exact) < 0.01
    assert frf.f_hz[1] - frf.f_hz[0] == pytest.approx(0.1)
    assert rec["drive_acc_m_s2"].size == 120_000


def test_ctl_load_characterise_runs_a_recorded_characterisation(operator_service, capsys):
    """`shaketable ctl load --characterise KEY=VALUE ...` (the option derives from the command
    table) loads the noise; the run is recorded like any run and marked as a characterisation."""
    from controller.accuracy.identify import identification_signal
    from controller.accuracy.service_runs import run_on_service
    from controller.cli import main

    client, core = operator_service(_lockstep())
    code = main(["ctl", "load", "--endpoint", client.endpoint, "--characterise", "duration_s=20",
                 "rms_m_s2=0.2", "--mass", "2500", "--seed", "9"])
    out = capsys.readouterr().out
    assert code == 0 and "noise_0.1-40Hz" in out
    assert core.loaded.provenance["run_kind"] == "characterise" and core.loaded.seed == 9
    rec = run_on_service(client, {"characterise": {"duration_s": 20.0, "rms_m_s2": 0.2},
                                  "mass_kg": 2500.0, "seed": 9}, timeout_s=120.0)
    expected = identification_signal(dataclasses.replace(IDENT, duration_s=20.0, rms_m_s2=0.2), RATE_HZ)
    np.testing.assert_array_equal(rec["drive_acc_m_s2"], expected)     # the offline noise itself
    assert rec["attrs"]["run_kind"] == "characterise" and rec["attrs"]["seed"] == 9


def test_iterate_on_the_service_identifies_there_when_no_response_is_given(operator_service, tmp_path,
                                                                           monkeypatch):
    """`shaketable iterate --service` without --frf: a characterisation run on the service
    first (its frf.h5 kept in --out, naming the service's rig and recording), then the
    iterations with that response; the error falls."""
    import controller.accuracy.params as accuracy_params
    from controller.cli import main

    short = accuracy_params.load_accuracy_params().with_changes(identification={"duration_s": 100.0})
    monkeypatch.setattr(accuracy_params, "load_accuracy_params", lambda path=None: short)
    records = tmp_path / "records"
    records.mkdir()
    client, _ = operator_service(_lockstep(records))
    out = tmp_path / "out"
    rc = main(["iterate", "--service", client.endpoint, "--records-dir", str(records),
               "--record", "nacc1", "--mass", "2500", "--controller", KIND, "--iterations", "1",
               "--out", str(out)])
    summary = json.loads((out / "iterate.json").read_text())
    assert rc == 0 and summary["stopped"] == "completed"
    assert summary["iteration_nrms_pct"][1] < summary["iteration_nrms_pct"][0]
    frf = load_frf(out / "frf.h5")
    assert frf.provenance["rig"] == "sim:committed" and frf.provenance["duration_s"] == 100.0
    assert read_recording(frf.provenance["recording"])["attrs"]["run_kind"] == "characterise"
