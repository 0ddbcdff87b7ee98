"""The service returns the table to centre after a run: over ZeroMQ, in lockstep against the
in-process plant, the HDF5 recording shows |x| < 1 mm within 5 s of the motion's last sample
(end of motion and operator stop), the supervisor judging every cycle; an abort holds where
the table is.  The reference is the tolerance and budget the issue sets, read from the
recording the service writes, not the service's own report."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller.recentre import load_recentre_params
from controller.service.client import OperatorClient
from controller.service.recorder import read_recording
from test_hil_service import wait_run_end

TOL_M = 1e-3          # |x| counts as centred below this
BUDGET_S = 5.0        # ... from this long after the motion on


@pytest.fixture
def service(operator_service):
    def make(seed: int = 11) -> OperatorClient:
        client, _ = operator_service({"loop": {"clock": "lockstep", "rate_hz": 1000},
                                      "driver": {"sim": {"seed": seed}}})
        return client

    return make


def run_to_end(client: OperatorClient, mass_kg: float, stop_at_k: int = 0,
               command: str = "stop") -> tuple[dict, dict]:
    """Run the default motion with mrac+tvc; with ``stop_at_k``, send ``command`` there."""
    client.check("load", record="default", mass_kg=mass_kg, controller="mrac+tvc")
    client.check("arm")
    run_id = client.check("start")["run_id"]
    if stop_at_k:
        while (client.check("status").get("run") or {}).get("k", 0) < stop_at_k:
            time.sleep(0.005)
        client.check(command)
    last = wait_run_end(client, run_id)
    return last, read_recording(last["recording"])


def centred_after_s(rec: dict, t_from_s: float) -> float:
    """Seconds after ``t_from_s`` from which every recorded |x| stays below the tolerance."""
    t, x = rec["t_s"], rec["disp_m"]
    off = np.flatnonzero(np.abs(x) >= TOL_M)
    return (t[off[-1]] if off.size else t[0]) - t_from_s


def codes(rec: dict) -> dict:
    return rec["attrs"]["state_codes"]


@pytest.mark.parametrize("mass_kg", [0.0, 10000.0])
def test_a_completed_run_ends_at_centre_within_5_s(service, mass_kg):
    last, rec = run_to_end(service(), mass_kg)
    assert last["end_reason"] == "completed" and last["trips"] == []
    state = rec["state"]
    running = np.flatnonzero(state == codes(rec)["RUNNING"])
    stopping = np.flatnonzero(state == codes(rec)["STOPPING"])
    t_end_s = rec["t_s"][running[-1]]
    start_m = rec["disp_m"][running[-1]]
    assert abs(start_m) > 10 * TOL_M, "the motion left the table near centre: nothing tested"
    # The recording covers the return: STOPPING rows after the motion, for the whole path.
    assert stopping.size >= round(load_recentre_params().duration_s * 1000)
    assert stopping[0] == running[-1] + 1
    assert abs(rec["disp_m"][-1]) < TOL_M
    assert centred_after_s(rec, t_end_s) <= BUDGET_S
    # The Recentre commands the valve (reference 0), not the controller on a zero reference:
    # the table's displacement follows a smooth path, it does not drift.
    assert np.all(rec["desired_acc_m_s2"][stopping] * rec["ref_scale"][stopping] == 0.0)


def test_an_operator_stop_mid_run_also_recentres(service):
    last, rec = run_to_end(service(), 0.0, stop_at_k=6000)
    assert last["end_reason"] == "stopped"
    t = rec["t_s"]
    ramped = np.flatnonzero(rec["ref_scale"] == 0.0)
    stopping = rec["state"] == codes(rec)["STOPPING"]
    assert stopping.sum() > 2000 + round(load_recentre_params().duration_s * 1000)
    assert abs(rec["disp_m"][-1]) < TOL_M
    # Within 5 s of the reference reaching zero (the stopped motion's end).
    assert centred_after_s(rec, t[ramped[0]]) <= BUDGET_S


def test_an_abort_holds_where_the_table_is(service):
    last, rec = run_to_end(service(), 0.0, stop_at_k=6000, command="abort")
    assert last["end_reason"].startswith("interlock:")
    state = rec["state"]
    assert not np.any(state == codes(rec)["STOPPING"])      # no ramp, no return
    fault = np.flatnonzero(state == codes(rec)["FAULT"])
    assert fault.size > 0
    x_abort = rec["disp_m"][fault[0]]
    # The valve holds: the table stops near where the abort found it (its velocity at the
    # abort carries it a little), and stays off centre.
    assert abs(x_abort) > 10 * TOL_M
    assert abs(rec["disp_m"][-1] - x_abort) < 5 * TOL_M
    assert abs(rec["disp_m"][-1]) > 10 * TOL_M
