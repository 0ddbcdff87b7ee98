"""The ranges of the controller parameters an operator may change (``set_params``).

Every settable parameter has one closed range here, with its unit; a value outside it is
refused before any controller is built with it, and ``get_params`` shows the ranges.  The
ranges are sanity bounds of the physics, not tuning advice: each admits every value the
parameter files, the tuner's search spaces and the paper use, and refuses values no table
could run with (a gain of 1e30, a negative crossover frequency, a zero command limit).

Sections and keys are those of :class:`controller.params.ControllerParams`; ``tuning`` (the
tuner's record of itself) is not settable.  A test checks that every numeric field of every
settable section has a range, so a new parameter cannot arrive without one.

Pure: no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

#: (lowest, highest, unit, low bound exclusive).  Closed unless marked exclusive.
Range = tuple[float, float, str, bool]


def _r(lo: float, hi: float, unit: str, *, lo_open: bool = False) -> Range:
    return (lo, hi, unit, lo_open)


# The TVC gains of Figure 5B, shared by the paper's and the tuned set.  Signed: a tuned
# feedforward may come out negative.
_TVC = {
    "k_dr": _r(-1.0e3, 1.0e3, "V/m"), "k_df": _r(-1.0e3, 1.0e3, "V/m"),
    "k_vr": _r(-1.0e2, 1.0e2, "V/(m/s)"), "k_vf": _r(-1.0e2, 1.0e2, "V/(m/s)"),
    "k_ar": _r(-1.0, 1.0, "V/(m/s^2)"), "k_af": _r(-1.0, 1.0, "V/(m/s^2)"),
    "k_pf_v_mpa": _r(-10.0, 10.0, "V/MPa"),
    "preview_s": _r(0.0, 0.05, "s"),           # beyond 50 ms the preview is no delay compensation
}

RANGES: dict[str, dict[str, Range]] = {
    "generator": {
        "omega0_rad_s": _r(0.0, 100.0, "rad/s", lo_open=True),
        "xi0": _r(0.0, 2.0, "1", lo_open=True),
        "gain": _r(0.0, 2.0, "1", lo_open=True),
    },
    "tvc_paper": dict(_TVC),
    "tvc_tuned": dict(_TVC),
    "blend": {
        "velocity_crossover_hz": _r(0.0, 50.0, "Hz", lo_open=True),
        "acceleration_crossover_hz": _r(0.0, 50.0, "Hz", lo_open=True),
    },
    "mrac": {
        "reference_centring_hz": _r(0.0, 10.0, "Hz", lo_open=True),
        "reference_centring_damping": _r(0.0, 2.0, "1", lo_open=True),
        "q_displacement": _r(0.0, 1.0e8, "1/m^2", lo_open=True),
        "q_velocity": _r(0.0, 1.0e8, "1/(m/s)^2", lo_open=True),
        "q_specimen": _r(0.0, 1.0e8, "1", lo_open=True),
        "command_limit_v": _r(0.0, 10.0, "V", lo_open=True),   # the servo-valve's +/-10 V input
        "ku_min": _r(0.0, 10.0, "1", lo_open=True),
        "ku_max": _r(0.0, 10.0, "1", lo_open=True),
        "kp_disp_max": _r(0.0, 1.0e4, "1/s^2", lo_open=True),
        "kp_vel_max": _r(0.0, 1.0e3, "1/s", lo_open=True),
        "outer_loop_min_fraction": _r(0.0, 1.0, "1", lo_open=True),
        "normalisation_acc_m_s2": _r(0.0, 1.0e3, "m/s^2", lo_open=True),
        "normalisation_disp_m": _r(0.0, 10.0, "m", lo_open=True),
        "normalisation_vel_m_s": _r(0.0, 100.0, "m/s", lo_open=True),
        "dead_zone": _r(0.0, 1.0, "1"),
    },
    "mrac_alone": {"k_df": _r(-1.0e3, 1.0e3, "V/m")},
    "mrac_gains": {
        "gamma_p_disp": _r(0.0, 1.0e3, "1"), "gamma_p_vel": _r(0.0, 1.0e3, "1"),
        "gamma_u": _r(0.0, 1.0e3, "1"), "sigma": _r(0.0, 10.0, "1/s"),
        "kp0_disp": _r(-1.0e4, 1.0e4, "1/s^2"), "kp0_vel": _r(-1.0e3, 1.0e3, "1/s"),
        "ku0": _r(0.0, 10.0, "1", lo_open=True),
        "preview_s": _r(0.0, 0.05, "s"),
    },
}


class ParamError(ValueError):
    """A parameter change names an unknown key or a value outside its range."""


def range_text(r: Range) -> str:
    lo, hi, unit, lo_open = r
    return f"{'>' if lo_open else '>='} {lo:g} and <= {hi:g}" + (f" [{unit}]" if unit != "1" else "")


def ranges_dict() -> dict[str, str]:
    """``{"section.key": "> 0 and <= 10 [V]"}`` for get_params and the docs."""
    return {f"{s}.{k}": range_text(r) for s, keys in RANGES.items() for k, r in keys.items()}


def flatten_changes(changes: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` and ``{"a": {"b": 1}}`` both as ``{"a.b": 1}``."""
    flat: dict[str, Any] = {}
    for k, v in changes.items():
        if isinstance(v, Mapping):
            flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            flat[str(k)] = v
    return flat


def check_value(key: str, value: Any) -> float:
    """The value of ``section.key`` as a float within its range, or ParamError."""
    section, _, name = key.partition(".")
    if section not in RANGES:
        raise ParamError(f"{key}: unknown parameter section {section!r} (settable: "
                         f"{', '.join(RANGES)})")
    if name not in RANGES[section]:
        raise ParamError(f"{key}: unknown parameter (known in {section}: "
                         f"{', '.join(sorted(RANGES[section]))})")
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParamError(f"{key}: must be a finite number, got {value!r}")
    r = RANGES[section][name]
    lo, hi, _, lo_open = r
    if not ((value > lo if lo_open else value >= lo) and value <= hi):
        raise ParamError(f"{key}: {value:g} is outside its range ({range_text(r)})")
    return float(value)


def apply_changes(params: Any, changes: Mapping[str, Any]) -> Any:
    """``ControllerParams`` with the checked changes applied; ParamError naming the first
    bad key (nothing is applied then)."""
    by_section: dict[str, dict[str, Any]] = {}
    for key, v in flatten_changes(changes).items():
        value = check_value(key, v)
        section, _, name = key.partition(".")
        old = getattr(getattr(params, section), name)
        by_section.setdefault(section, {})[name] = int(value) if isinstance(old, int) else value
    return dataclasses.replace(params, **{s: dataclasses.replace(getattr(params, s), **kv)
                                          for s, kv in by_section.items()})


def params_dict(p: Any) -> dict[str, Any]:
    """ControllerParams as plain data: section -> {key: value}."""
    out = {}
    for f in dataclasses.fields(p):
        v = getattr(p, f.name)
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


__all__ = ["RANGES", "ParamError", "check_value", "apply_changes", "params_dict", "ranges_dict",
           "flatten_changes", "range_text"]
