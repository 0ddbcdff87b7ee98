"""Study files: which plants, motions, controllers and methods a sweep runs, and which metrics.

A study file is TOML (deploy/studies/robustness.toml is the worked example)::

    [study]
    name = "robustness"
    design = "lhs"            # "lhs": Latin hypercube of `samples` plants; "grid": full factorial
    samples = 64              # lhs only
    seed = 2026               # LHS draw and sensor-noise seeds
    rate_hz = 1000.0

    [plant]                   # parameters to vary: a range (lhs; grid needs `points`) or a list
    "specimen.natural_freq_hz" = { range = [3.0, 8.0] }
    "specimen.mass_kg"         = { values = [0.0, 7500.0, 10000.0] }
    "hydraulics.bulk_modulus_pa" = { range = [4.9e8, 7.0e8], log = true }

    [motions]
    records = ["nacc1", "elcentro"]              # names :func:`controller.motion.resolve` knows
    synthetic = [{ name = "train1", spectrum = ["7", "II", 1], seed = 101, duration_s = 10.0 }]
    scale = "auto"            # or a number; "auto": as the campaign (feasible for the heaviest mass)

    [methods]
    controllers = ["tvc-paper", "tvc-tuned", "mrac", "mrac+tvc"]
    methods = ["paper"]       # case runners, controller.study.cases.METHODS

    [metrics]
    names = ["nrms_time_pct", "peak_error_pct"]
    primary = "nrms_time_pct" # the one the figures plot

Plant keys are ``section.field`` of plant_sim/params.toml (the nominal values come from that
file and are replaced with :func:`dataclasses.replace`), plus four study quantities:
``specimen.mass_kg`` (the mounted specimen), ``specimen.damage_pct`` (specimen stiffness lost
halfway through the record), ``sensors.noise_scale`` (factor on the three sensor noise RMS
values) and ``valve.bandwidth_hz`` (sets ``valve.natural_freq_rad_s`` = 2 pi f).

The cases are every sample x motion x controller x method, in that order.  A case's sensor-noise
seed depends on (study seed, sample, motion) only, so every controller and method of one plant
and motion sees the same noise (as in the campaign).  Every error names the file and the key.
"""

from __future__ import annotations

import itertools
import math
import zlib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.params import ParamsError, read_toml

#: Study quantities that are not fields of PlantParams (module docstring).
STUDY_KEYS = {"specimen.mass_kg": "kg", "specimen.damage_pct": "%", "sensors.noise_scale": "1",
              "valve.bandwidth_hz": "Hz"}
DESIGNS = ("lhs", "grid")
_SECTIONS = {"study": {"name", "design", "samples", "seed", "rate_hz"}, "plant": None,
             "motions": {"records", "synthetic", "scale"}, "methods": {"controllers", "methods"},
             "metrics": {"names", "primary"}}
#: Synthetic training motions: envelope times as fractions of the duration, chosen so a 25 s
#: motion gets NAcc1-5's envelope (2 s rise, strong phase to 15 s, decay 0.35/s).
_ENVELOPE_FRACTIONS = (0.08, 0.6, 8.75)


class StudyError(ParamsError):
    """A study file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Parameter:
    key: str
    values: tuple[float, ...] = ()          # a list; or the grid points of a range
    low: float | None = None
    high: float | None = None
    log: bool = False

    def from_unit(self, u: float) -> float:
        """The value at u in [0, 1) of a Latin hypercube column."""
        if self.low is None:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        if self.log:
            return float(math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low))))
        return float(self.low + u * (self.high - self.low))


@dataclass(frozen=True)
class MotionSpec:
    """A motion of the study: a record name, or a synthetic spectrum-matched motion."""
    name: str
    record: str | None = None
    spectrum: tuple[str, str, int] | None = None
    seed: int = 0
    duration_s: float = 0.0


@dataclass(frozen=True)
class StudyCase:
    """One case; everything a worker needs, including its own seed."""
    index: int
    sample: int
    plant: tuple[tuple[str, float], ...]
    motion: MotionSpec
    scale: float
    controller: str
    method: str
    seed: int
    rate_hz: float
    records_dir: str | None = None
    tuned_path: str | None = None

    @property
    def label(self) -> str:
        return f"sample {self.sample}, {self.motion.name}, {self.controller}, {self.method}"


@dataclass(frozen=True)
class Study:
    name: str
    design: str
    samples: int
    seed: int
    rate_hz: float
    parameters: tuple[Parameter, ...]
    motions: tuple[MotionSpec, ...]
    scale: float | None
    controllers: tuple[str, ...]
    methods: tuple[str, ...]
    metrics: tuple[str, ...]
    primary: str
    origin: str = "<study>"

    def plant_samples(self) -> list[tuple[tuple[str, float], ...]]:
        """The plant variants: a Latin hypercube (scipy.stats.qmc, seeded) or the full grid."""
        if not self.parameters:
            return [()]
        keys = [p.key for p in self.parameters]
        if self.design == "grid":
            return [tuple(zip(keys, combo)) for combo in itertools.product(*(p.values for p in self.parameters))]
        from scipy.stats import qmc
        unit = qmc.LatinHypercube(d=len(self.parameters), seed=self.seed).random(self.samples)
        return [tuple((p.key, p.from_unit(u)) for p, u in zip(self.parameters, row)) for row in unit]

    def heaviest_mass_kg(self) -> float:
        for p in self.parameters:
            if p.key == "specimen.mass_kg":
                return max(p.values) if p.low is None else float(p.high)
        return 0.0

    def cases(self, scales: dict[str, float], records_dir: str | None = None,
              tuned_path: str | None = None) -> list[StudyCase]:
        out = []
        for s, plant in enumerate(self.plant_samples()):
            for motion in self.motions:
                seed = zlib.crc32(f"{self.seed}/{s}/{motion.name}".encode())
                for kind in self.controllers:
                    for method in self.methods:
                        out.append(StudyCase(len(out), s, plant, motion, scales[motion.name], kind, method,
                                             seed, self.rate_hz, records_dir, tuned_path))
        return out


# -- parsing ----------------------------------------------------------------------------------
def _fail(origin: str, key: str, what: str):
    raise StudyError(f"{origin}: {key}: {what}")


def _number(origin: str, key: str, v: Any, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(origin, key, f"must be a finite number, got {v!r}")
    if positive and v <= 0:
        _fail(origin, key, f"must be > 0, got {v!r}")
    return float(v)


def _names(origin: str, key: str, v: Any, allowed=None) -> tuple[str, ...]:
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not v or not all(isinstance(x, str) and x for x in v):
        _fail(origin, key, "must be a non-empty list of names")
    if allowed is not None:
        bad = [x for x in v if x not in allowed]
        if bad:
            _fail(origin, key, f"unknown {', '.join(bad)}; choose from {', '.join(allowed)}")
    if len(set(v)) != len(v):
        _fail(origin, key, "names a value twice")
    return tuple(v)


def _plant_keys() -> set[str]:
    """``section.field`` of every plant parameter, plus the study quantities."""
    from plant_sim.params import load_plant_params
    nominal = load_plant_params()
    return {f"{sec.name}.{f.name}" for sec in fields(nominal) for f in fields(getattr(nominal, sec.name))} \
        | set(STUDY_KEYS)


#: Bounds of the study quantities: (lowest, highest, highest included).
_BOUNDS = {"specimen.mass_kg": (0.0, math.inf, False), "specimen.damage_pct": (0.0, 100.0, False),
           "sensors.noise_scale": (0.0, math.inf, False)}


def _check_bounds(origin: str, where: str, key: str, values) -> None:
    """Every value a parameter can take is one the plant accepts (plant_sim.params rules)."""
    from plant_sim.params import _MAY_BE_ZERO
    field = key.split(".")[1]
    lo, hi, _ = _BOUNDS.get(key, (0.0, math.inf, False))
    zero_ok = key in _BOUNDS or field in _MAY_BE_ZERO
    for v in values:
        if v < lo or (v == 0 and not zero_ok) or v >= hi:
            rule = f"in [{lo:g}, {hi:g})" if hi < math.inf else (">= 0" if zero_ok else "> 0")
            _fail(origin, where, f"every value must be {rule}, got {v:g}")


def _parameter(origin: str, key: str, v: Any, design: str) -> Parameter:
    p = _parse_parameter(origin, key, v, design)
    _check_bounds(origin, f"plant.{key}", key, p.values if p.low is None else (p.low, p.high))
    return p


def _parse_parameter(origin: str, key: str, v: Any, design: str) -> Parameter:
    where = f"plant.{key}"
    if not isinstance(v, dict):
        _fail(origin, where, "must be a table such as { range = [low, high] } or { values = [...] }")
    extra = set(v) - {"range", "values", "points", "log"}
    if extra:
        _fail(origin, where, f"unknown field(s) {sorted(extra)}; expected range, values, points, log")
    if ("range" in v) == ("values" in v):
        _fail(origin, where, "give exactly one of range = [low, high] or values = [...]")
    log = v.get("log", False)
    if not isinstance(log, bool):
        _fail(origin, where + ".log", "must be true or false")
    if "values" in v:
        vals = v["values"]
        if not isinstance(vals, list) or not vals:
            _fail(origin, where + ".values", "must be a non-empty list of numbers")
        return Parameter(key, tuple(_number(origin, where + ".values", x) for x in vals))
    rng = v["range"]
    if not isinstance(rng, list) or len(rng) != 2:
        _fail(origin, where + ".range", "must be [low, high]")
    lo, hi = (_number(origin, where + ".range", x) for x in rng)
    if not lo < hi:
        _fail(origin, where + ".range", f"low must be below high, got [{lo:g}, {hi:g}]")
    if log and lo <= 0:
        _fail(origin, where + ".range", "a log range must be > 0")
    points = v.get("points")
    if design == "grid":
        if isinstance(points, bool) or not isinstance(points, int) or points < 2:
            _fail(origin, where + ".points", "a range in a grid study needs points = N (N >= 2)")
        grid = np.geomspace(lo, hi, points) if log else np.linspace(lo, hi, points)
        return Parameter(key, tuple(float(x) for x in grid), lo, hi, log)
    if points is not None:
        _fail(origin, where + ".points", "only a grid study uses points (this one is lhs)")
    return Parameter(key, (), lo, hi, log)


def _motions(origin: str, sec: dict) -> tuple[MotionSpec, ...]:
    out = [MotionSpec(name, record=name) for name in
           (_names(origin, "motions.records", sec["records"]) if "records" in sec else ())]
    synth = sec.get("synthetic", [])
    if not isinstance(synth, list):
        _fail(origin, "motions.synthetic", "must be a list of tables")
    for i, s in enumerate(synth):
        where = f"motions.synthetic[{i}]"
        if not isinstance(s, dict):
            _fail(origin, where, "must be a table {name, spectrum, seed, duration_s}")
        missing = {"name", "spectrum", "seed", "duration_s"} - set(s)
        extra = set(s) - {"name", "spectrum", "seed", "duration_s"}
        if missing or extra:
            _fail(origin, where, f"needs exactly name, spectrum, seed, duration_s"
                  f" ({'missing ' + ', '.join(sorted(missing)) if missing else 'unknown ' + ', '.join(sorted(extra))})")
        spec = s["spectrum"]
        if not (isinstance(spec, list) and len(spec) == 3 and isinstance(spec[0], str)
                and isinstance(spec[1], str) and isinstance(spec[2], int)):
            _fail(origin, where + ".spectrum", 'must be [intensity, site class, design group], e.g. ["7", "II", 1]')
        from controller.motion.synthetic import GB50011Spectrum
        try:
            GB50011Spectrum(*spec).alpha_max  # noqa: B018 - validates the intensity
        except KeyError:
            _fail(origin, where + ".spectrum", f"unknown GB 50011 intensity {spec[0]!r}")
        seed = s["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            _fail(origin, where + ".seed", "must be a whole number >= 0")
        if not isinstance(s["name"], str) or not s["name"]:
            _fail(origin, where + ".name", "must be a non-empty name")
        out.append(MotionSpec(s["name"], spectrum=tuple(spec), seed=seed,
                              duration_s=_number(origin, where + ".duration_s", s["duration_s"], positive=True)))
    if not out:
        _fail(origin, "motions", "names no motion (records or synthetic)")
    if len({m.name for m in out}) != len(out):
        _fail(origin, "motions", "two motions share a name")
    return tuple(out)


def parse_study(data: dict, origin: str = "<study>") -> Study:
    """Validate a parsed study file (module docstring) into a :class:`Study`."""
    from controller.api import CONTROLLER_KINDS
    from controller.study.cases import METHODS, METRICS

    for name in set(data) - set(_SECTIONS):
        _fail(origin, name, f"unknown section; expected {', '.join(_SECTIONS)}")
    for name, allowed in _SECTIONS.items():
        sec = data.get(name, {})
        if not isinstance(sec, dict):
            _fail(origin, name, "must be a table")
        if allowed is not None:
            for k in set(sec) - allowed:
                _fail(origin, f"{name}.{k}", f"unknown key; expected one of {', '.join(sorted(allowed))}")
    st = data.get("study", {})
    design = st.get("design", "lhs")
    if design not in DESIGNS:
        _fail(origin, "study.design", f"choose lhs or grid, got {design!r}")
    samples = st.get("samples", 0 if design == "grid" else None)
    if design == "lhs" and (isinstance(samples, bool) or not isinstance(samples, int) or samples < 1):
        _fail(origin, "study.samples", "an lhs study needs samples = N (N >= 1)")
    if design == "grid" and "samples" in st:
        _fail(origin, "study.samples", "a grid study has no samples (its size is the grid's)")
    seed = st.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail(origin, "study.seed", "must be a whole number >= 0")
    known = _plant_keys()
    params = []
    for key, v in data.get("plant", {}).items():
        if key not in known:
            _fail(origin, f"plant.{key}", "not a plant parameter (section.field of plant_sim/params.toml, "
                  f"or one of {', '.join(STUDY_KEYS)})")
        params.append(_parameter(origin, key, v, design))
    if "valve.bandwidth_hz" in data.get("plant", {}) and "valve.natural_freq_rad_s" in data.get("plant", {}):
        _fail(origin, "plant.valve.bandwidth_hz", "and valve.natural_freq_rad_s set the same value; give one")
    motions = data.get("motions", {})
    scale = motions.get("scale", "auto")
    if scale != "auto":
        scale = _number(origin, "motions.scale", scale, positive=True)
    meth = data.get("methods", {})
    met = data.get("metrics", {})
    metrics = _names(origin, "metrics.names", met.get("names", ["nrms_time_pct"]), tuple(METRICS))
    primary = met.get("primary", metrics[0])
    if primary not in metrics:
        _fail(origin, "metrics.primary", f"{primary!r} is not among metrics.names")
    return Study(name=str(st.get("name", Path(origin).stem)), design=design, samples=samples or 0, seed=seed,
                 rate_hz=_number(origin, "study.rate_hz", st.get("rate_hz", 1000.0), positive=True),
                 parameters=tuple(params), motions=_motions(origin, motions),
                 scale=None if scale == "auto" else scale,
                 controllers=_names(origin, "methods.controllers", meth.get("controllers", list(CONTROLLER_KINDS)),
                                    CONTROLLER_KINDS),
                 methods=_names(origin, "methods.methods", meth.get("methods", ["paper"]), tuple(METHODS)),
                 metrics=metrics, primary=primary, origin=origin)


def load_study(path: str | Path) -> Study:
    return parse_study(read_toml(path, StudyError, "study file"), str(path))
