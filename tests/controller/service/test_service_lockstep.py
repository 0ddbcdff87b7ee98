"""Lockstep reproduces the campaign: a run started (and stopped) over ZeroMQ against the
in-process plant records the acceleration the offline campaign computes for the same
record, mass, controller and seed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller.campaign import Case, run_one
from controller.service.client import OperatorClient
from controller.service.recorder import read_recording



@pytest.fixture
def service(operator_service):
    """make(seed, rate_hz, **safety) -> an OperatorClient talking to a lockstep service."""

    def make(seed: int, rate_hz: int = 1000, **safety) -> OperatorClient:
        client, _ = operator_service({"loop": {"clock": "lockstep", "rate_hz": rate_hz},
                                      "driver": {"sim": {"seed": seed}}, "safety": safety})
        return client

    return make


def wait_run_end(client: OperatorClient, run_id: str, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        st = client.check("status")
        last = st.get("last_run") or {}
        if last.get("run_id") == run_id:
            return last
        assert time.monotonic() < deadline, "run did not end"
        time.sleep(0.05)


def running_rows(rec: dict, ref: dict, last: dict) -> int:
    """How many leading rows the campaign must match: all of them for a completed run; up to
    the first safety trip otherwise (the campaign has no supervisor: a tuning that takes the
    table within the stroke margin makes the service stop where the campaign goes on)."""
    n = ref["acc_m_s2"].size
    m = int(np.count_nonzero(rec["state"] == rec["attrs"]["state_codes"]["RUNNING"]))
    if last["end_reason"] == "completed":
        assert m == n and last["trips"] == []
    else:
        assert last["end_reason"].startswith(("interlock:", "program_stop:")), last["end_reason"]
        assert m >= min(n, 2000), "tripped almost at once"
    return min(m, n)


def offline(record: str, mass_kg: float, kind: str) -> tuple[Case, dict]:
    case = Case(record, mass_kg, kind, keep_traces=True)
    return case, run_one(case)["traces"]


@pytest.mark.parametrize("kind", ["tvc-paper", "tvc-tuned", "mrac", "mrac+tvc"])
def test_a_lockstep_run_over_zeromq_equals_the_campaign(service, kind):
    case, ref = offline("nacc1", 2500.0, kind)
    client = service(case.seed)
    client.check("load", record="nacc1", mass_kg=2500.0, controller=kind)
    client.check("arm")
    run_id = client.check("start")["run_id"]
    last = wait_run_end(client, run_id)
    rec = read_recording(last["recording"])
    n = running_rows(rec, ref, last)
    assert rec["attrs"]["seed"] == case.seed
    np.testing.assert_allclose(rec["acc_m_s2"][:n], ref["acc_m_s2"][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec["valve_cmd_v"][:n], ref["valve_cmd_v"][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec["disp_m"][:n], ref["disp_m"][:n], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec["signals"]["ku"][:n], ref["ku"][:n], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rec["desired_acc_m_s2"][:n], ref["desired_m_s2"][:n])


def test_a_run_stopped_over_zeromq_equals_the_campaign_up_to_the_stop(service):
    case, ref = offline("nacc1", 600.0, "mrac+tvc")
    client = service(case.seed)
    client.check("load", record="nacc1", mass_kg=600.0, controller="mrac+tvc")
    client.check("arm")
    run_id = client.check("start")["run_id"]
    while (client.check("status").get("run") or {}).get("k", 0) < 3000:
        time.sleep(0.005)
    client.check("stop")
    last = wait_run_end(client, run_id)
    assert last["end_reason"] == "stopped"
    rec = read_recording(last["recording"])
    m = int(np.count_nonzero(rec["ref_scale"] == 1.0))
    assert 3000 <= m < ref["acc_m_s2"].size
    np.testing.assert_allclose(rec["acc_m_s2"][:m], ref["acc_m_s2"][:m], rtol=0, atol=1e-9)
    # after the stop the reference is ramped down, so the traces part
    assert rec["ref_scale"][m] < 1.0


@pytest.mark.shared
def test_a_real_record_in_lockstep_equals_the_campaign(service, shared_dir):
    case, ref = offline("elcentro", 7500.0, "mrac+tvc")
    client = service(case.seed)
    client.check("load", record="elcentro", mass_kg=7500.0, controller="mrac+tvc")
    client.check("arm")
    last = wait_run_end(client, client.check("start")["run_id"], timeout_s=120)
    rec = read_recording(last["recording"])
    n = running_rows(rec, ref, last)
    np.testing.assert_allclose(rec["acc_m_s2"][:n], ref["acc_m_s2"][:n], rtol=0, atol=1e-9)


def test_report_of_a_lockstep_recording_gives_the_campaigns_metrics(service, tmp_path):
    """`shaketable report` on a service recording computes the campaign's numbers for the
    same case: its metrics cover the RUNNING rows only, not the stop settle that follows."""
    from controller.report import write_report

    case = Case("nacc2", 600.0, "mrac+tvc")
    row = run_one(case)
    client = service(case.seed)
    client.check("load", record="nacc2", mass_kg=600.0, controller="mrac+tvc")
    client.check("arm")
    last = wait_run_end(client, client.check("start")["run_id"])
    assert last["end_reason"] == "completed"
    rec = read_recording(last["recording"])
    assert np.count_nonzero(rec["state"] != rec["attrs"]["state_codes"]["RUNNING"]) > 0  # settle rows exist
    metrics = write_report(last["recording"], tmp_path / "report")
    for key in ("nrms_time_pct", "freq_error", "peak_error_pct"):
        assert metrics[key] == pytest.approx(row[key], rel=1e-9, abs=1e-12), key
    assert (tmp_path / "report" / "report.md").exists()
    assert (tmp_path / "report" / "overview.png").stat().st_size > 10_000


@pytest.mark.parametrize("rate_hz", [2000, 4000])
def test_lockstep_at_higher_rates_equals_the_campaign_at_that_rate(service, rate_hz):
    """2 and 4 kHz: the same controller objects, built for the shorter period, give the
    campaign's trace at that rate (the plant integrates 8 substeps per period at any rate)."""
    case = Case("nacc1", 600.0, "mrac+tvc", rate_hz=float(rate_hz), keep_traces=True)
    ref = run_one(case)["traces"]
    client = service(case.seed, rate_hz=rate_hz)
    client.check("load", record="nacc1", mass_kg=600.0, controller="mrac+tvc")
    client.check("arm")
    last = wait_run_end(client, client.check("start")["run_id"], timeout_s=120)
    rec = read_recording(last["recording"])
    n = running_rows(rec, ref, last)
    assert rec["attrs"]["rate_hz"] == rate_hz
    np.testing.assert_allclose(rec["acc_m_s2"][:n], ref["acc_m_s2"][:n], rtol=0, atol=1e-9)


def test_a_text_record_loads_over_zeromq_with_units_and_dt(operator_service, tmp_path):
    """`load` takes units and dt_s for a plain text record in the records directory, so an
    operator can run any column file without converting it first; the run plays that record."""
    t = np.arange(0.0, 4.0, 0.01)
    acc_g = 0.05 * np.sin(2 * np.pi * 1.5 * t) * np.sin(np.pi * t / t[-1]) ** 2
    records = tmp_path / "records"
    records.mkdir()
    path = records / "burst.txt"
    np.savetxt(path, acc_g)
    client, _ = operator_service({"loop": {"clock": "lockstep"}, "driver": {"sim": {"seed": 5}},
                                  "controller": {"records_dir": str(records)}})
    with pytest.raises(Exception) as exc:
        client.check("load", record=str(path))          # no units, no dt: refused, named
    assert "burst.txt" in str(exc.value)
    loaded = client.check("load", record=str(path), units="g", dt_s=0.01, controller="tvc-paper")
    assert loaded["peak_acc_m_s2"] == pytest.approx(0.05 * 9.80665, rel=0.05)
    client.check("arm")
    last = wait_run_end(client, client.check("start")["run_id"])
    assert last["end_reason"] == "completed"
