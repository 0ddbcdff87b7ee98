"""The rig description: the table's nominal ratings, read from one TOML file.

``drivers/rig.toml`` (or the file a service configuration names in ``[rig] path``) holds what
the data sheets and calibration sheets of a table say: table mass and stroke, velocity and
force ratings, actuator area and supply pressure, sensor ranges and zero offsets, the command
limit and the valve's identity.  :func:`load_rig` validates it into a frozen :class:`Rig`, and
every consumer takes its numbers from that object:

* the safety supervisor's limits (``SafetyLimits.derive``);
* the record feasibility check (``controller.motion.feasibility``);
* the controller design (the table mass and reference specimen of the MRAC reference model);
* the drivers' scaling: the DAQ's volts-to-SI scales, the CAN master's plausibility limits,
  the command limit, and the valve's volts-to-percent scale on the wire (``drivers.wire``).

The simulator's physical truth is ``plant_sim/params.toml`` and stays there: a simulated
plant may differ from the rig's nominal values (model mismatch), and nothing here reads it.

Section and key names match those of the plant parameters where the quantity is the same
(``table.stroke_m``, ``hydraulics.piston_area_m2``, ``sensors.lvdt_range_m``), so a message
that names a key names the same thing in both files.

Off the real-time path: loaded once, at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

DEFAULT_RIG_PATH = Path(__file__).with_name("rig.toml")
EDS_DIR = Path(__file__).with_name("eds")


class RigError(ValueError):
    """The rig file is unreadable, incomplete or holds an invalid value (message names the key)."""


@dataclass(frozen=True, slots=True)
class RigTable:
    mass_kg: float
    stroke_m: float
    centring_stiffness_n_m: float
    velocity_limit_m_s: float
    force_limit_n: float


@dataclass(frozen=True, slots=True)
class RigHydraulics:
    piston_area_m2: float
    supply_pressure_pa: float

    @property
    def stall_force_n(self) -> float:
        """p_s * A_p: the force of the actuator with the load pressure at the supply pressure."""
        return self.supply_pressure_pa * self.piston_area_m2


@dataclass(frozen=True, slots=True)
class RigValve:
    model: str
    eds: str
    vendor_id: int
    product_code: int
    full_scale_v: float
    command_limit_v: float

    @property
    def eds_path(self) -> Path:
        return EDS_DIR / self.eds


@dataclass(frozen=True, slots=True)
class RigSensors:
    full_scale_v: float
    lvdt_range_m: float
    lvdt_offset_v: float
    accel_range_m_s2: float
    accel_offset_v: float
    dp_range_pa: float
    dp_offset_v: float

    # Conditioner sensitivities: each range spans the +/- full_scale_v output.
    @property
    def lvdt_m_per_v(self) -> float:
        return self.lvdt_range_m / self.full_scale_v

    @property
    def accel_m_s2_per_v(self) -> float:
        return self.accel_range_m_s2 / self.full_scale_v

    @property
    def dp_pa_per_v(self) -> float:
        return self.dp_range_pa / self.full_scale_v


@dataclass(frozen=True, slots=True)
class RigSpecimen:
    natural_freq_hz: float
    damping_ratio: float
    reference_mass_kg: float


@dataclass(frozen=True, slots=True)
class RigActuator:
    """The nominal linear model of valve and actuator (data sheets; Eqs. 1-4 linearised).

    Optional: only the specimen-tracking feedforward (``controller.accuracy.tracking``) reads
    it, to predict how the closed loop's response moves when the specimen changes.
    """

    flow_gain_m3_s_v: float        # k_q: no-load flow per command volt
    valve_natural_freq_hz: float   # omega_q / 2 pi of the valve's second-order lag
    valve_damping_ratio: float     # zeta_q
    valve_delay_s: float           # the valve's transport delay tau
    bulk_modulus_pa: float         # beta of the oil
    chamber_volume_m3: float       # V_a, both chambers
    leakage_m3_s_pa: float         # K_c + C_tc: the flow lost per pascal of load pressure


@dataclass(frozen=True, slots=True)
class Rig:
    """One table's nominal description; ``origin`` is the file it came from."""

    table: RigTable
    hydraulics: RigHydraulics
    valve: RigValve
    sensors: RigSensors
    specimen: RigSpecimen
    origin: str = "<dict>"
    actuator: RigActuator | None = None


_SECTIONS: dict[str, type] = {"table": RigTable, "hydraulics": RigHydraulics, "valve": RigValve,
                              "sensors": RigSensors, "specimen": RigSpecimen, "actuator": RigActuator}
_OPTIONAL_SECTIONS = frozenset({"actuator"})
# May be zero: a table without a centring spring, a sensor without zero offset, vendor ID 0
# (unregistered).  Offsets may also be negative.  Every other number must be > 0.
_MAY_BE_ZERO = frozenset({"centring_stiffness_n_m", "vendor_id", "lvdt_offset_v",
                          "accel_offset_v", "dp_offset_v"})
_MAY_BE_NEGATIVE = frozenset({"lvdt_offset_v", "accel_offset_v", "dp_offset_v"})


def parse_rig(data: Mapping[str, Any], origin: str = "<dict>") -> Rig:
    """Validate a parsed rig TOML mapping into a :class:`Rig`; errors name the file and key."""
    from plant_sim.params import parse_valued_sections  # the shared validator, not the plant's values

    built = parse_valued_sections(data, _SECTIONS, origin, may_be_zero=_MAY_BE_ZERO | {"valve_delay_s"},
                                  may_be_negative=_MAY_BE_NEGATIVE, optional_sections=_OPTIONAL_SECTIONS,
                                  error=RigError)
    rig = Rig(**built, origin=origin)
    _cross_checks(rig)
    return rig


def _cross_checks(rig: Rig) -> None:
    v, sn, o = rig.valve, rig.sensors, rig.origin
    if v.command_limit_v > v.full_scale_v:
        # Beyond 100 % spool there is nothing to command; a larger limit only hides saturation.
        raise RigError(f"{o}: valve.command_limit_v ({v.command_limit_v:g} V) must not exceed "
                       f"valve.full_scale_v ({v.full_scale_v:g} V)")
    for key in ("lvdt_offset_v", "accel_offset_v", "dp_offset_v"):
        if abs(getattr(sn, key)) >= sn.full_scale_v:
            raise RigError(f"{o}: sensors.{key} must lie inside +/- sensors.full_scale_v")
    if rig.table.force_limit_n > rig.hydraulics.stall_force_n:
        raise RigError(f"{o}: table.force_limit_n ({rig.table.force_limit_n:g} N) exceeds what the "
                       f"actuator can give, p_s * A_p = {rig.hydraulics.stall_force_n:g} N")
    if not v.eds_path.is_file():
        raise RigError(f"{o}: valve.eds = {v.eds!r} is not a file under {EDS_DIR}")


def load_rig(path: str | Path | None = None) -> Rig:
    """Load and validate a rig file (default: the shipped ``drivers/rig.toml``)."""
    from plant_sim.params import read_toml  # the shared TOML reader, not the plant's values

    p = Path(path) if path else DEFAULT_RIG_PATH
    return parse_rig(read_toml(p, RigError, "the rig file"), origin=str(p))


@lru_cache(maxsize=1)
def default_rig() -> Rig:
    """The shipped ``drivers/rig.toml``, loaded once (the defaults of the drivers and the wire)."""
    return load_rig(DEFAULT_RIG_PATH)


def resolve_rig_path(path: str, config_origin: str | None = None) -> Path | None:
    """A service configuration's ``[rig] path``: relative paths are taken from the directory
    of the configuration file (so ``rig.toml`` beside ``/etc/shaketable/controller.toml``
    works whatever the working directory); ``""`` is None (the shipped default)."""
    if not path:
        return None
    p = Path(path).expanduser()
    if not p.is_absolute() and config_origin and not config_origin.startswith("<"):
        p = Path(config_origin).parent / p
    return p


__all__ = ["DEFAULT_RIG_PATH", "Rig", "RigActuator", "RigError", "RigHydraulics", "RigSensors", "RigSpecimen",
           "RigTable", "RigValve", "default_rig", "load_rig", "parse_rig", "resolve_rig_path"]
