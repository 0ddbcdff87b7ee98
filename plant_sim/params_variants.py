"""Named variants of the plant, for the ablation study and the robustness checks.

Each variant is the committed plant (``params.toml``) with a few values changed, and says
whether the loop keeps its one-sample computation delay (the lockstep driver applies the
command written after a sample at the next one, as a synchronous RPDO does; without it the
command acts from the sample it was computed on, as in a continuous-time block diagram).

Ablation (cumulative, in the order of ``ABLATION``): committed; no computation delay; ideal
sensors (no noise, 48-bit converters); both; then valve delay 0; then a linear orifice.
Perturbations (each alone): an 8 Hz specimen, bulk modulus -30 %, a 60 Hz valve with 3 ms
delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from plant_sim.params import PlantParams, load_plant_params

IDEAL_SENSORS = {"lvdt_noise_m": 0.0, "accel_noise_m_s2": 0.0, "dp_noise_pa": 0.0, "adc_bits": 48}


@dataclass(frozen=True)
class PlantVariant:
    name: str
    description: str
    changes: dict = field(default_factory=dict)
    computation_delay: bool = True

    def params(self, base: PlantParams | None = None) -> PlantParams:
        p = base or load_plant_params()
        if "bulk_modulus_scale" in self.changes.get("hydraulics", {}):
            ch = dict(self.changes["hydraulics"])
            ch["bulk_modulus_pa"] = p.hydraulics.bulk_modulus_pa * ch.pop("bulk_modulus_scale")
            return p.with_changes(**{**self.changes, "hydraulics": ch})
        return p.with_changes(**self.changes)


_V = PlantVariant
VARIANTS: dict[str, PlantVariant] = {v.name: v for v in (
    _V("committed", "as committed (plant_sim/params.toml)"),
    _V("no-comp-delay", "without the one-sample computation delay", computation_delay=False),
    _V("ideal-sensors", "ideal sensors: no noise, 48-bit converters", {"sensors": IDEAL_SENSORS}),
    _V("no-delay-ideal", "no computation delay and ideal sensors", {"sensors": IDEAL_SENSORS},
       computation_delay=False),
    _V("no-valve-delay", "... and valve delay 0", {"sensors": IDEAL_SENSORS, "valve": {"delay_s": 0.0}},
       computation_delay=False),
    _V("linear-orifice", "... and a linear orifice (no square root)",
       {"sensors": IDEAL_SENSORS, "valve": {"delay_s": 0.0}, "simulation": {"linear_orifice": 1}},
       computation_delay=False),
    _V("specimen-8hz", "specimen natural frequency 8 Hz instead of 5 Hz",
       {"specimen": {"natural_freq_hz": 8.0}}),
    _V("bulk-70pct", "oil bulk modulus -30 %", {"hydraulics": {"bulk_modulus_scale": 0.7}}),
    _V("valve-60hz-3ms", "servo valve 60 Hz with 3 ms delay",
       {"valve": {"natural_freq_rad_s": 2.0 * math.pi * 60.0, "delay_s": 0.003}}),
)}
ABLATION = ("committed", "no-comp-delay", "ideal-sensors", "no-delay-ideal", "no-valve-delay", "linear-orifice")
PERTURBED = ("specimen-8hz", "bulk-70pct", "valve-60hz-3ms")


def variant(name: str) -> PlantVariant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown plant variant {name!r}; choose one of {', '.join(VARIANTS)}") from None
