"""Identification on the service: a characterisation run of ``shaketable serve``, measured from
its recording.

The service plays the band-limited noise of offline identification (``load`` with
``characterise``: the same :func:`controller.accuracy.identify.identification_signal`, the
service's ``params.toml`` settings with the fields asked here put in) through its controller
and driver with the specimen mounted, and records the run like any other.  This side reads
the recording (the service runs on this machine) and estimates the response with the offline
estimator, :func:`controller.accuracy.frf.estimate_h1`, from what the controller was given to
what the table did.  The response's provenance names the service's rig (from the recording),
so the service accepts drive files iterated with it and another rig refuses them.

Off the real-time path: an operator client like ``shaketable ctl``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.accuracy.frf import FrequencyResponse, estimate_h1
from controller.accuracy.identify import identification_provenance
from controller.accuracy.params import IdentifyParams
from controller.accuracy.seeds import run_seed
from controller.accuracy.service_runs import ServiceRunError, run_on_service


def service_identify_seed(controller: str, mass_kg: float) -> int:
    """The sensor-noise seed of a characterisation run on a simulated service
    (:mod:`controller.accuracy.seeds`: label ``"identify/<mass>/<controller>:service/run"``)."""
    return run_seed("identify", mass_kg, f"{controller}:service", "run")


def characterise_request(params: IdentifyParams) -> dict:
    """The ``characterise`` argument of ``load`` for these settings (the taper and the Welch
    segment are not the service's business: the taper is its params.toml's, the segment this
    side's)."""
    return {"rms_m_s2": params.rms_m_s2, "duration_s": params.duration_s,
            "f_lo_hz": params.f_lo_hz, "f_hi_hz": params.f_hi_hz, "noise_seed": params.seed}


def identify_on_service(client: Any, params: IdentifyParams, *, mass_kg: float, controller: str,
                        sensor_seed: int | None, timeout_s: float,
                        provenance: dict | None = None) -> tuple[FrequencyResponse, dict]:
    """Run a characterisation on the service and estimate its response; (response, recording).

    ``sensor_seed``: the simulator's sensor-noise seed of the run (None: the service's own;
    a real rig refuses one).  ServiceRunError when the run does not complete or its recording
    is not a characterisation run.
    """
    args = {"characterise": characterise_request(params), "mass_kg": mass_kg,
            "controller": controller}
    if sensor_seed is not None:
        args["seed"] = int(sensor_seed)
    rec = run_on_service(client, args, timeout_s)
    attrs = rec["attrs"]
    path = rec["recording_path"]
    if attrs.get("run_kind") != "characterise":
        raise ServiceRunError(f"{path}: not a characterisation run (run_kind "
                              f"{attrs.get('run_kind')!r})")
    drive = np.asarray(rec["drive_acc_m_s2"], dtype=float)
    acc = np.asarray(rec["acc_m_s2"], dtype=float)
    rate_hz = float(attrs["rate_hz"])
    expected = int(round(params.duration_s * rate_hz))
    if drive.size != expected:
        raise ServiceRunError(f"{path}: {drive.size} RUNNING samples for {params.duration_s:g} s "
                              f"of noise at {rate_hz:g} Hz ({expected})")
    loaded = attrs.get("record_provenance") or {}
    prov = identification_provenance(params, controller, rec["disp_m"], {
        "rig": loaded.get("rig"), "specimen_mass_kg": float(attrs["specimen_mass_kg"]),
        "inner": "paper",
        "sensor_seed": attrs.get("seed") if attrs.get("driver_backend") == "sim" else None,
        "recording": str(Path(path).resolve()), "run_id": attrs.get("run_id"),
        **(provenance or {})})
    return estimate_h1(drive, acc, rate_hz, params.segment_s, prov), rec


__all__ = ["characterise_request", "identify_on_service", "service_identify_seed"]
