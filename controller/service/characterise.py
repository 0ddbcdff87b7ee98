"""A ``load`` with ``characterise``: band-limited white noise, the identification signal.

The service plays the same noise as offline ``shaketable identify``: the settings of
``controller/accuracy/params.toml`` ``[identification]``, with the fields the request gives
replaced, built by :func:`controller.accuracy.identify.identification_signal`.  The run goes
through the loaded controller and the driver like any test and is recorded like any run;
its recording carries ``run_kind = "characterise"`` and the noise settings in its
provenance, so a client (``shaketable identify --service``) estimates the frequency response
from the recording with the offline estimator (:mod:`controller.accuracy.frf`).

The noise is checked for feasibility like a record (stroke, velocity and force of the
rig), with one difference: a record is prepared so that its double integral comes to rest,
the noise is not (its fades leak a little energy below the band, which integrated from rest
grows into metres of drift that no closed loop with a displacement loop follows: the offline
identification's table stays within about 90 mm at the default level).  Its velocity and
displacement are therefore integrated in the frequency domain from an octave below the band
on (:class:`BandMotion`): 75 mm peak, 22 mm RMS at the defaults, as ``params.toml`` states.
The rig's identity (:func:`controller.service.drives.service_rig_id`) goes into
the provenance, so a response identified here is accepted by this service's drive loads and
refused by another rig's.

Off the real-time path (command worker).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from controller.motion.preprocess import PreparedMotion
from controller.service.config import ServiceConfig
from controller.service.prepare import MotionRefused, check_feasible

#: The request's field -> the offline identification setting it replaces.
_FIELDS = {"rms_m_s2": "rms_m_s2", "duration_s": "duration_s", "f_lo_hz": "f_lo_hz",
           "f_hi_hz": "f_hi_hz", "noise_seed": "seed"}


@dataclass(frozen=True)
class BandMotion(PreparedMotion):
    """A band-limited acceleration as :func:`controller.motion.check_feasibility` reads a
    prepared motion, with velocity and displacement the frequency-domain integrals of its
    content above ``f_cut_hz`` instead of from rest (zero padded to twice the length, so the
    circular integration does not wrap)."""

    f_cut_hz: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.acc_m_s2.size
        spec = np.fft.rfft(self.acc_m_s2, 2 * n)
        f_hz = np.fft.rfftfreq(2 * n, self.dt_s)
        keep = f_hz >= self.f_cut_hz
        inv_jw = np.zeros(f_hz.size, dtype=complex)
        inv_jw[keep] = 1.0 / (2j * np.pi * f_hz[keep])
        for key, spectrum in (("vel_m_s", spec * inv_jw), ("disp_m", spec * inv_jw ** 2)):
            arr = np.fft.irfft(spectrum, 2 * n)[:n]
            arr.setflags(write=False)
            object.__setattr__(self, key, arr)


def characterisation_settings(request: Any) -> Any:
    """The offline ``IdentifyParams`` with the request's fields (a ``CharacteriseArgs`` or a
    map) put in; MotionRefused (bad_args) when the band is empty."""
    import msgspec

    from controller.accuracy.params import load_accuracy_params

    given = request if isinstance(request, Mapping) else msgspec.structs.asdict(request)
    changes = {_FIELDS[k]: v for k, v in given.items() if v is not msgspec.UNSET}
    params = dataclasses.replace(load_accuracy_params().identification, **changes)
    if not params.f_lo_hz < params.f_hi_hz:
        raise MotionRefused("bad_args", f"characterise: f_lo_hz {params.f_lo_hz:g} Hz must be "
                                        f"below f_hi_hz {params.f_hi_hz:g} Hz")
    return params


def prepare_characterisation(config: ServiceConfig, rig: Any, args: Mapping[str, Any],
                             scale: float, mass_kg: float) -> tuple[str, np.ndarray, dict]:
    """(name, noise [m/s^2], provenance) of a ``load`` with ``characterise``, checked for
    feasibility (module docstring); MotionRefused otherwise."""
    from controller.accuracy.identify import identification_signal
    from controller.service.drives import service_rig_id

    if scale != 1.0:
        raise MotionRefused("bad_args", "characterise: give the noise level as "
                                        "characterise.rms_m_s2, not scale")
    params = characterisation_settings(args["characterise"])
    rate_hz = config.loop.rate_hz
    try:
        noise = identification_signal(params, rate_hz)
    except ValueError as exc:
        raise MotionRefused("bad_args", f"characterise: {exc}") from None
    name = f"noise_{params.f_lo_hz:g}-{params.f_hi_hz:g}Hz"
    try:
        check_feasible(config, rig, BandMotion(name, noise, 1.0 / rate_hz, 1.0,
                                               f_cut_hz=0.5 * params.f_lo_hz),
                       mass_kg, "characterise: ")
    except MotionRefused as exc:
        # The scale of the message is the noise level's: say it in the request's own terms.
        text, _, fits = str(exc).rpartition("the largest scale that fits is ")
        if not text:
            raise
        factor, *rest = fits.split(maxsplit=1)
        raise MotionRefused(exc.code, f"{text}the largest rms_m_s2 that fits is "
                                      f"{float(factor) * params.rms_m_s2:.3g} m/s^2"
                                      + "".join(f" {r}" for r in rest)) from None
    prov = {"source": "characterise", "run_kind": "characterise", "name": name,
            "rig": service_rig_id(config), "rate_hz": rate_hz, "scale": 1.0,
            "noise_band_hz": [params.f_lo_hz, params.f_hi_hz], "noise_rms_m_s2": params.rms_m_s2,
            "duration_s": params.duration_s, "taper_s": params.taper_s,
            "noise_seed": params.seed}
    return name, noise, prov


__all__ = ["BandMotion", "characterisation_settings", "prepare_characterisation"]
