"""Frequency-response and drive files: round trip, provenance, and refusal of the wrong file."""

from __future__ import annotations

import numpy as np
import pytest

from controller.accuracy.drivefile import DriveFile, DriveFileError, load_drive, save_drive
from controller.accuracy.frf import FRFError, FrequencyResponse, check_frf, load_frf, save_frf
from controller.cli import main


def _frf(rate_hz=1000.0, rig="sim:committed", mass=7500.0):
    f = np.linspace(0.0, 50.0, 11)
    return FrequencyResponse(f, (1 + 0.1j) * np.ones(11), np.full(11, 0.99), rate_hz,
                             {"rig": rig, "specimen_mass_kg": mass, "controller": "mrac+tvc"})


def test_frf_file_round_trip_with_provenance(tmp_path):
    save_frf(_frf(), tmp_path / "frf.h5")
    back = load_frf(tmp_path / "frf.h5")
    np.testing.assert_array_equal(back.h, _frf().h)
    assert back.rate_hz == 1000.0
    assert back.provenance["rig"] == "sim:committed" and back.provenance["specimen_mass_kg"] == 7500.0
    assert "created_utc" in back.provenance
    check_frf(back, rate_hz=1000.0, rig="sim:committed", specimen_mass_kg=7500.0, controller="mrac+tvc")


@pytest.mark.parametrize("frf, kwargs, words", [
    (_frf(rate_hz=2000.0), {}, "2000 Hz"),
    (_frf(rig="sim:specimen-8hz"), {}, "rig"),
    (_frf(mass=0.0), {}, "specimen mounted"),
    (_frf(), {"controller": "tvc-paper"}, "controller"),
])
def test_frf_from_another_rig_rate_or_specimen_is_refused(frf, kwargs, words):
    want = {"rate_hz": 1000.0, "rig": "sim:committed", "specimen_mass_kg": 7500.0, **kwargs}
    with pytest.raises(FRFError, match=words) as exc:
        check_frf(frf, **want)
    assert "\n" not in str(exc.value)


def test_not_an_frf_file(tmp_path):
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(FRFError, match="not a readable"):
        load_frf(tmp_path / "x.h5")
    with pytest.raises(FRFError, match="no such"):
        load_frf(tmp_path / "missing.h5")


def test_drive_file_round_trip_and_wrong_length(tmp_path):
    d = np.sin(np.arange(1000) * 0.01)
    save_drive(DriveFile(1.1 * d, d, 1000.0, {"record": "x", "iteration_nrms_pct": [3.0, 1.0]}), tmp_path / "drive.h5")
    back = load_drive(tmp_path / "drive.h5", rate_hz=1000.0, n_samples=1000)
    np.testing.assert_array_equal(back.drive_m_s2, 1.1 * d)
    assert back.provenance["record"] == "x"
    with pytest.raises(DriveFileError, match="1000 samples, the motion 999"):
        load_drive(tmp_path / "drive.h5", n_samples=999)
    with pytest.raises(DriveFileError, match="2000 Hz"):
        load_drive(tmp_path / "drive.h5", rate_hz=2000.0)


def test_iterate_cli_refuses_an_frf_of_another_rate_in_one_line(tmp_path, capsys):
    save_frf(_frf(rate_hz=2000.0, mass=0.0), tmp_path / "frf.h5")
    rc = main(["iterate", "--record", "nacc1", "--frf", str(tmp_path / "frf.h5"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0 and "2000 Hz" in err and "1000 Hz" in err


def test_iterate_identifies_first_with_the_settings_asked(tmp_path, capsys, monkeypatch):
    import controller.accuracy.methods as methods
    seen = []
    real = methods.identify_specimen

    def spy(controller, mass_kg, plant, inner, rate_hz, params):
        seen.append((params.identification.duration_s, params.identification.rms_m_s2))
        return real(controller, mass_kg, plant, inner, rate_hz, params)

    monkeypatch.setattr(methods, "identify_specimen", spy)
    rc = main(["iterate", "--record", "default", "--iterations", "0", "--identify-duration", "100",
               "--identify-rms", "0.2", "--out", str(tmp_path / "o")])
    assert rc == 0, capsys.readouterr().err
    assert "iteration 0" in capsys.readouterr().out
    assert seen == [(100.0, 0.2)]


@pytest.mark.parametrize("argv, words", [
    (["--identify-duration", "0"], "--identify-rms and --identify-duration must be > 0"),
    (["--identify-rms", "0.2", "--frf", "x.h5"], "--frf names a response already measured"),
])
def test_iterate_identification_options_are_checked_in_one_line(tmp_path, capsys, argv, words):
    rc = main(["iterate", "--record", "default", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and words in err
