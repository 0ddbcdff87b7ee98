"""A drive file loaded on the service (real ZeroMQ, lockstep sim): the controller plays the
drive, the recording keeps the desired reference, the report judges against it, and every bad
drive file is refused in one line while the service keeps running."""

from __future__ import annotations

import numpy as np
import pytest

from controller.accuracy.drivefile import DriveFile, save_drive
from controller.accuracy.service_runs import play_on_service
from controller.metrics import nrms_time_pct
from controller.motion import prepare, resolve
from controller.report import summarize_recording
from controller.service.client import CommandRefused, OperatorClient
from controller.service.recorder import read_recording

RATE_HZ = 1000.0
MASS_KG = 2500.0
KIND = "mrac+tvc"
PROV = {"record": "nacc1", "rig": "sim:committed", "specimen_mass_kg": MASS_KG, "controller": KIND}


@pytest.fixture
def svc(operator_service, tmp_path):
    records = tmp_path / "records"
    records.mkdir()
    client, _ = operator_service({"loop": {"clock": "lockstep", "rate_hz": int(RATE_HZ)},
                                  "driver": {"sim": {"seed": 5}},
                                  "controller": {"records_dir": str(records)}})
    return client, records


def desired() -> np.ndarray:
    return np.asarray(prepare(resolve("nacc1"), RATE_HZ).acc_m_s2, dtype=float)


def test_a_drive_file_drives_the_controller_and_the_report_judges_the_desired(svc):
    client, records = svc
    d = desired()
    drive = 1.2 * d          # a drive distinct from the desired, as an iterated one is
    save_drive(DriveFile(drive, d, RATE_HZ, PROV), records / "drive.h5")
    rec = play_on_service(client, records / "drive.h5", records, mass_kg=MASS_KG, controller=KIND,
                          timeout_s=120.0)
    assert rec["t_s"].size == d.size
    np.testing.assert_array_equal(rec["drive_acc_m_s2"], drive)       # what the controller got
    np.testing.assert_array_equal(rec["desired_acc_m_s2"], d)         # what the test is judged on
    raw = read_recording(rec["recording_path"])
    np.testing.assert_array_equal(raw["motion"]["reference_acc_m_s2"], d)
    np.testing.assert_array_equal(raw["motion"]["desired_acc_m_s2"], drive)
    m = summarize_recording(rec)
    assert m["nrms_time_pct"] == pytest.approx(nrms_time_pct(d, rec["acc_m_s2"]), rel=1e-9)
    assert m["nrms_time_pct"] != pytest.approx(nrms_time_pct(drive, rec["acc_m_s2"]), rel=1e-3)


def _refusal(client: OperatorClient, **args) -> str:
    with pytest.raises(CommandRefused) as exc:
        client.check("load", mass_kg=MASS_KG, controller=KIND, **args)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_bad_drive_files_are_refused_in_one_line_and_the_service_keeps_running(svc, tmp_path):
    import h5py

    client, records = svc
    d = desired()[:3000]
    save_drive(DriveFile(d, d, 500.0, PROV), records / "rate.h5")
    save_drive(DriveFile(d, d, RATE_HZ, {**PROV, "rig": "can:/etc/shaketable/rig.toml"}), records / "rig.h5")
    save_drive(DriveFile(d, d, RATE_HZ, {**PROV, "specimen_mass_kg": 10000.0}), records / "mass.h5")
    save_drive(DriveFile(d, d, RATE_HZ, {**PROV, "controller": "tvc-paper"}), records / "ctrl.h5")
    with h5py.File(records / "length.h5", "w") as f:
        f.attrs.update(kind="shaketable-drive", rate_hz=RATE_HZ, **{k: v for k, v in PROV.items()})
        f["drive_m_s2"], f["desired_m_s2"] = d, d[:-10]
    with h5py.File(records / "other.h5", "w") as f:
        f.attrs["kind"] = "shaketable-frf"
    (records / "text.h5").write_text("not HDF5")
    save_drive(DriveFile(d, d, RATE_HZ, PROV), tmp_path / "outside.h5")
    assert "500 Hz" in _refusal(client, drive="rate.h5")
    assert "rig 'can:" in _refusal(client, drive="rig.h5")
    assert "10000 kg" in _refusal(client, drive="mass.h5")
    assert "tvc-paper" in _refusal(client, drive="ctrl.h5")
    assert "equally long" in _refusal(client, drive="length.h5")
    assert "not a drive file" in _refusal(client, drive="other.h5")
    assert "not a readable drive file" in _refusal(client, drive="text.h5")
    assert "not a motion name and not a file under the records directory" in \
        _refusal(client, drive="../outside.h5")
    assert "one of record" in _refusal(client, drive="rig.h5", record="nacc1")
    save_drive(DriveFile(d, d, RATE_HZ, PROV), records / "good.h5")
    reply = client.check("load", drive="good.h5", mass_kg=MASS_KG, controller=KIND)
    assert reply["n_samples"] == d.size and reply["record"] == "nacc1"


def test_iterate_against_the_service_reduces_the_error_as_the_offline_iteration(operator_service, tmp_path):
    """`shaketable iterate --service`: each drive runs on a lockstep service over ZeroMQ; the
    errors match the offline iteration (same update function, same plant, same seed) and fall."""
    import dataclasses
    import json

    from controller.accuracy.frf import save_frf
    from controller.accuracy.identify import identify
    from controller.accuracy.iterate import iterate
    from controller.accuracy.methods import build_case_controller, make_driver, play
    from controller.accuracy.params import load_accuracy_params
    from controller.accuracy.seeds import run_seed
    from controller.campaign import Case
    from controller.cli import main

    seed = 5
    records = tmp_path / "records"
    records.mkdir()
    client, _ = operator_service({"loop": {"clock": "lockstep", "rate_hz": int(RATE_HZ)},
                                  "driver": {"sim": {"seed": seed}},
                                  "controller": {"records_dir": str(records)}})
    params = load_accuracy_params()
    ident = dataclasses.replace(params.identification, duration_s=120.0)
    case = Case("identify", MASS_KG, KIND, rate_hz=RATE_HZ)
    frf, _ = identify(build_case_controller(case), make_driver(case, 3), ident, RATE_HZ,
                      {"rig": "sim:committed", "specimen_mass_kg": MASS_KG})
    save_frf(frf, tmp_path / "frf.h5")
    out = tmp_path / "out"
    rc = main(["iterate", "--service", client.endpoint, "--records-dir", str(records),
               "--record", "nacc1", "--mass", str(MASS_KG), "--controller", KIND,
               "--frf", str(tmp_path / "frf.h5"), "--iterations", "2", "--out", str(out)])
    summary = json.loads((out / "iterate.json").read_text())
    served = summary["iteration_nrms_pct"]
    assert rc == 0 and summary["stopped"] == "completed" and len(served) == 3
    assert served[2] < served[1] < served[0]
    assert len(list((records / "drives").glob("drive_*.h5"))) == 3

    # Every run drew fresh sensor noise, seeded as the offline iteration seeds its runs.
    seeds = [read_recording(p)["attrs"]["seed"] for p in sorted((tmp_path / "runs0").glob("*.h5"))]
    assert seeds == [run_seed("nacc1", MASS_KG, "iter", k) for k in range(3)]

    # Offline: the same update function on the same plant and the same fresh seeds.
    ctrl = build_case_controller(Case("nacc1", MASS_KG, KIND, rate_hz=RATE_HZ))

    def run(drive, k):
        return play(ctrl, drive, make_driver(case, run_seed("nacc1", MASS_KG, "iter", k)), False).acc_m_s2

    offline = iterate(desired(), frf, run, params.inverse,
                      dataclasses.replace(params.iteration, iterations=2)).nrms_pct
    np.testing.assert_allclose(served, offline, rtol=1e-9)


def _short_motion() -> list[float]:
    t = np.arange(3000) / RATE_HZ
    return (0.5 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / t[-1]) ** 2).tolist()


def _run_to_end(client, **load_args) -> dict:
    from controller.accuracy.service_runs import run_on_service
    return run_on_service(client, {"controller": KIND, **load_args}, timeout_s=120.0)


def test_a_loads_seed_sets_the_simulated_sensor_noise_of_its_runs(svc):
    """Same seed, same sensor noise (sample for sample); another seed, other noise of the
    accelerometer's size on the same motion; the recording names the seed."""
    client, _ = svc
    motion = {"desired_acc_m_s2": _short_motion(), "name": "sine", "mass_kg": MASS_KG}
    a = _run_to_end(client, seed=11, **motion)
    b = _run_to_end(client, seed=11, **motion)
    c = _run_to_end(client, seed=12, **motion)
    d = _run_to_end(client, **motion)                      # no seed: [driver.sim] seed
    np.testing.assert_array_equal(a["acc_m_s2"], b["acc_m_s2"])
    diff = c["acc_m_s2"] - a["acc_m_s2"]
    assert np.any(diff != 0.0)
    # Two draws of the accelerometer's white noise differ by sqrt(2) sigma RMS; the loop's
    # response to its own sensor noise adds a little; the motion itself is the same.
    from plant_sim.params import load_plant_params
    two_draws = np.sqrt(2.0) * load_plant_params().sensors.accel_noise_m_s2
    assert 0.9 * two_draws < np.std(diff) < 2.0 * two_draws
    assert [r["attrs"]["seed"] for r in (a, b, c, d)] == [11, 11, 12, 5]


def test_a_seed_is_refused_on_a_real_rig_in_one_line():
    from controller.service.config import parse_config
    from controller.service.prepare import MotionRefused
    from controller.service.sources import sensor_seed

    can = parse_config({"driver": {"backend": "can"}, "loop": {"clock": "lockstep"}})
    with pytest.raises(MotionRefused) as exc:
        sensor_seed(can, {"seed": 3})
    assert "simulator's" in str(exc.value) and "can" in str(exc.value) and "\n" not in str(exc.value)
    assert sensor_seed(can, {}) is None
    assert sensor_seed(parse_config({"driver": {"sim": {"seed": 4}}}), {}) == 4


def test_an_infeasible_drive_file_is_refused_naming_the_limit(svc):
    client, records = svc
    d = desired()
    save_drive(DriveFile(5.0 * d, d, RATE_HZ, PROV), records / "big.h5")
    msg = _refusal(client, drive="big.h5")
    assert msg.startswith("infeasible: drive 'big.h5': ") and "peak table displacement" in msg
    assert "table.stroke_m" in msg and "largest scale that fits" in msg
    # The same drive at a scale that fits loads.
    assert client.check("load", drive="big.h5", scale=0.2, mass_kg=MASS_KG, controller=KIND)["n_samples"] == d.size


def test_load_and_start_right_after_last_run_names_the_run(svc):
    """last_run is published once the table is back at rest (ARMED): a client that loads and
    starts as soon as it sees it is not refused."""
    import time

    client, _ = svc
    motion = {"desired_acc_m_s2": _short_motion(), "name": "sine", "mass_kg": MASS_KG,
              "controller": KIND}
    client.check("load", **motion)
    client.check("arm")
    for _ in range(3):
        run_id = client.check("start")["run_id"]
        while True:
            st = client.check("status")
            if (st.get("last_run") or {}).get("run_id") == run_id:
                break
            time.sleep(0.001)
        assert st["state"] == "ARMED" and st["last_run"]["end_reason"] == "completed"
        client.check("load", **motion)       # at once: no illegal_transition
