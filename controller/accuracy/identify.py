"""Identification: band-limited white noise through the test's own controller and driver.

A characterisation run is a test like any other: the noise of :mod:`controller.accuracy.noise`
is loaded into the controller as its desired acceleration and played through
:func:`controller.runner.run_case` against the driver, with the specimen mounted.  The H1
estimate from the drive to the measured table acceleration (:mod:`controller.accuracy.frf`)
is the closed loop's frequency response that compensation and iteration invert.

Works against any plant behind the :class:`drivers.base.Driver` contract; ``make_driver``
gives the driver of a run (a simulator's is built with the run's sensor-noise seed).
"""

from __future__ import annotations

from typing import Callable

from controller.accuracy.frf import FrequencyResponse, estimate_h1
from controller.accuracy.noise import band_limited_noise
from controller.accuracy.params import IdentifyParams
from controller.base import Controller
from controller.runner import RunResult, run_case
from drivers.base import Driver


def identification_signal(params: IdentifyParams, rate_hz: float):
    return band_limited_noise(params.f_lo_hz, params.f_hi_hz, params.rms_m_s2, params.duration_s,
                              rate_hz, params.taper_s, params.seed)


def identify(controller: Controller, driver: Driver, params: IdentifyParams, rate_hz: float,
             provenance: dict | None = None) -> tuple[FrequencyResponse, RunResult]:
    """Run the identification noise through ``controller`` and ``driver``; (response, run).

    ``provenance`` (rig, specimen_mass_kg, ...) is stored with the response, completed by the
    controller kind and the identification settings.
    """
    drive = identification_signal(params, rate_hz)
    controller.load(drive)
    res = run_case(controller, driver, record_signals=False)
    prov = identification_provenance(params, controller.kind, res.disp_m, provenance)
    frf = estimate_h1(drive, res.acc_m_s2, rate_hz, params.segment_s, prov)
    return frf, res


def identification_provenance(params: IdentifyParams, controller_kind: str, disp_m,
                              provenance: dict | None = None) -> dict:
    """What a response file says about how it was measured: controller, noise settings, the
    run's peak table displacement, then ``provenance`` (rig, specimen_mass_kg, ...)."""
    return {"controller": controller_kind, "noise_band_hz": [params.f_lo_hz, params.f_hi_hz],
            "noise_rms_m_s2": params.rms_m_s2, "duration_s": params.duration_s,
            "noise_seed": params.seed, "peak_disp_m": float(abs(disp_m).max()),
            **(provenance or {})}


def pressure_response(run: RunResult, params: IdentifyParams, rate_hz: float,
                      provenance: dict | None = None) -> FrequencyResponse:
    """The response from the drive to the measured load pressure (Delta-P) of the
    identification run ``run``, for the flow linearisation's forecast
    (:func:`controller.accuracy.flowlin.pressure_forecast`)."""
    return estimate_h1(identification_signal(params, rate_hz), run.dp_pa, rate_hz, params.segment_s,
                       {**(provenance or {}), "output": "dp_pa"})


DriverFactory = Callable[[int], Driver]
