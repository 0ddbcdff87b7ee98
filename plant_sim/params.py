"""Plant parameters: Table 1 of Tsai et al. (2018) with the ERRATA reading, plus chosen values.

The numbers live in ``params.toml`` beside this module, each with its source and the reason it
was chosen.  :func:`load_plant_params` validates the file into frozen dataclasses and rejects
unknown keys, missing keys and non-positive values with an error that names the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

DEFAULT_PARAMS_PATH = Path(__file__).with_name("params.toml")


class ParamsError(ValueError):
    """A plant parameter file is unreadable, incomplete or holds an invalid value."""


@dataclass(frozen=True, slots=True)
class Hydraulics:
    piston_area_m2: float
    chamber_volume_m3: float
    bulk_modulus_pa: float
    leakage_m3_s_pa: float
    null_flow_pressure_m3_s_pa: float
    supply_pressure_pa: float


@dataclass(frozen=True, slots=True)
class Valve:
    flow_gain_m3_s_v: float
    natural_freq_rad_s: float
    damping_ratio: float
    delay_s: float
    spool_limit_v: float


@dataclass(frozen=True, slots=True)
class Table:
    mass_kg: float
    centring_stiffness_n_m: float
    stroke_m: float
    velocity_limit_m_s: float
    force_limit_n: float


@dataclass(frozen=True, slots=True)
class Specimen:
    natural_freq_hz: float
    damping_ratio: float
    reference_mass_kg: float


@dataclass(frozen=True, slots=True)
class Sensors:
    adc_bits: int
    full_scale_v: float
    lvdt_range_m: float
    accel_range_m_s2: float
    dp_range_pa: float
    lvdt_noise_m: float
    accel_noise_m_s2: float
    dp_noise_pa: float


@dataclass(frozen=True, slots=True)
class Simulation:
    substeps: int
    #: 1 replaces the orifice law's square root by 1 (Q_L = k_q x_q - K_c p_L), for the
    #: ablation study (plant_sim/params_variants.py); 0, the default, is Eq. 3.
    linear_orifice: int = 0


@dataclass(frozen=True, slots=True)
class PlantParams:
    hydraulics: Hydraulics
    valve: Valve
    table: Table
    specimen: Specimen
    sensors: Sensors
    simulation: Simulation

    # Derived quantities used by tests, the feasibility check and the controllers' nominal models.
    @property
    def velocity_gain_m_s_v(self) -> float:
        """No-load table velocity per volt of valve command, k_q / A_p."""
        return self.valve.flow_gain_m3_s_v / self.hydraulics.piston_area_m2

    def oil_column_freq_hz(self, moving_mass_kg: float) -> float:
        """Oil-column frequency sqrt(4 beta A_p^2 / (V_a m)) for a rigid moving mass (Eq. 4 + Eq. 6)."""
        h = self.hydraulics
        return math.sqrt(4.0 * h.bulk_modulus_pa * h.piston_area_m2**2
                         / (h.chamber_volume_m3 * moving_mass_kg)) / (2.0 * math.pi)

    def with_changes(self, **sections: Mapping[str, Any]) -> "PlantParams":
        """Copy with some fields replaced, e.g. ``with_changes(valve={"delay_s": 0.0})``."""
        return replace_sections(self, sections)


_SECTION_TYPES = {"hydraulics": Hydraulics, "valve": Valve, "table": Table,
                  "specimen": Specimen, "sensors": Sensors, "simulation": Simulation}
# Values that may be zero (a noise-free or delay-free study is legitimate); all others must be > 0.
_MAY_BE_ZERO = frozenset({"lvdt_noise_m", "accel_noise_m_s2", "dp_noise_pa", "delay_s", "leakage_m3_s_pa",
                          "null_flow_pressure_m3_s_pa", "centring_stiffness_n_m", "damping_ratio",
                          "linear_orifice"})


def replace_sections(params: Any, sections: Mapping[str, Mapping[str, Any]]) -> Any:
    """A copy of a dataclass of section dataclasses with the given fields of each section
    replaced (``{section: {field: value}}``); the sections not named are kept as they are."""
    return type(params)(**{f.name: dataclasses.replace(getattr(params, f.name), **sections.get(f.name, {}))
                           for f in fields(params)})


def _entry_value(where: str, entry: Any, error: type[Exception] = ParamsError) -> Any:
    if isinstance(entry, Mapping):
        unknown = set(entry) - {"value", "unit", "source", "why"}
        if unknown:
            raise error(f"{where}: unknown field(s) {sorted(unknown)}")
        if "value" not in entry:
            raise error(f"{where}: missing 'value'")
        return entry["value"]
    return entry


def parse_valued_sections(data: Mapping[str, Any], sections: Mapping[str, type], origin: str,
                          may_be_zero: frozenset[str] = frozenset(),
                          may_be_negative: frozenset[str] = frozenset(),
                          optional_sections: frozenset[str] = frozenset(),
                          error: type[Exception] = ParamsError) -> dict[str, Any]:
    """Validate ``{section: {key: value | {value, unit, source, why}}}`` into dataclasses.

    Shared by the plant, controller and rig files.  Every error names the file and the key
    and is raised as ``error``.  Fields typed ``str`` take a non-empty string; every other
    value must be a finite number, > 0 unless the key is in ``may_be_zero`` (>= 0) or
    ``may_be_negative`` (any sign).
    """
    if not isinstance(data, Mapping):
        raise error(f"{origin}: the file must be a table")
    unknown = set(data) - set(sections)
    if unknown:
        raise error(f"{origin}: unknown section(s) {sorted(unknown)} (known: {', '.join(sections)})")
    built: dict[str, Any] = {}
    for name, cls in sections.items():
        sec = data.get(name)
        if sec is None and name in optional_sections:
            continue
        if not isinstance(sec, Mapping):
            raise error(f"{origin}: missing section [{name}]")
        expected = {f.name: f for f in fields(cls)}
        extra = set(sec) - set(expected)
        if extra:
            raise error(f"{origin}: [{name}] unknown key(s) {sorted(extra)}")
        kwargs = {}
        for key, f in expected.items():
            where = f"{origin}: {name}.{key}"
            if key not in sec:
                if f.default is not dataclasses.MISSING:
                    kwargs[key] = f.default
                    continue
                raise error(f"{where} is missing")
            v = _entry_value(where, sec[key], error)
            if f.type in ("str", str):
                if not isinstance(v, str) or not v:
                    raise error(f"{where} must be a non-empty string")
                kwargs[key] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise error(f"{where} must be a number, got {type(v).__name__}")
            if f.type in ("int", int):
                if int(v) != v:
                    raise error(f"{where} must be an integer, got {v}")
                v = int(v)
            else:
                v = float(v)
            if not math.isfinite(v):
                raise error(f"{where} must be finite, got {v}")
            if key not in may_be_negative and (v < 0 or (v == 0 and key not in may_be_zero)):
                raise error(f"{where} must be {'>= 0' if key in may_be_zero else '> 0'}, got {v}")
            kwargs[key] = v
        built[name] = cls(**kwargs)
    return built


def parse_plant_params(data: Mapping[str, Any], origin: str = "<dict>") -> PlantParams:
    """Validate a parsed TOML mapping into :class:`PlantParams`."""
    return PlantParams(**parse_valued_sections(data, _SECTION_TYPES, origin, may_be_zero=_MAY_BE_ZERO))


def read_toml(path: str | Path, error: type[Exception] = ParamsError,
              what: str = "parameters") -> dict[str, Any]:
    """Read a TOML file; an unreadable or invalid file raises ``error`` naming the file."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise error(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML ({exc})") from None


def load_plant_params(path: str | Path | None = None) -> PlantParams:
    """Load and validate a plant parameter file (default: the shipped ``params.toml``)."""
    p = Path(path) if path is not None else DEFAULT_PARAMS_PATH
    return parse_plant_params(read_toml(p), origin=str(p))
