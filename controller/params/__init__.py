"""Controller parameter files.

``tvc_paper.toml`` holds what is fixed (Table 1 as reconstructed, generator, sensor blend,
MRAC structure and robustness settings); ``tuned.toml`` holds what ``shaketable tune`` found
on the bare table with NAcc1 and is used unchanged for every record and mass.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from plant_sim.params import ParamsError, parse_valued_sections, read_toml

PARAMS_DIR = Path(__file__).parent
FIXED_PATH = PARAMS_DIR / "tvc_paper.toml"
TUNED_PATH = PARAMS_DIR / "tuned.toml"


@dataclass(frozen=True, slots=True)
class Generator:
    """Eq. 9 reference generator."""
    omega0_rad_s: float
    xi0: float
    gain: float


@dataclass(frozen=True, slots=True)
class TVCGains:
    """Figure 5B gains: feedforward (r) and feedback (f) on displacement, velocity, acceleration."""
    k_dr: float
    k_vr: float
    k_ar: float
    k_df: float
    k_vf: float
    k_af: float
    k_pf_v_mpa: float = 0.0
    preview_s: float = 0.0


@dataclass(frozen=True, slots=True)
class Blend:
    velocity_crossover_hz: float
    acceleration_crossover_hz: float


@dataclass(frozen=True, slots=True)
class MRACStructure:
    """Fixed parts of the MRAC: reference model, Q of Eq. 20, projection bounds, normalisation, dead-zone."""
    reference_centring_hz: float
    reference_centring_damping: float
    q_displacement: float
    q_velocity: float
    q_specimen: float
    command_limit_v: float
    ku_min: float
    ku_max: float
    kp_disp_max: float
    kp_vel_max: float
    outer_loop_min_fraction: float
    normalisation_acc_m_s2: float
    normalisation_disp_m: float
    normalisation_vel_m_s: float
    dead_zone: float


@dataclass(frozen=True, slots=True)
class MRACAloneLoop:
    k_df: float


@dataclass(frozen=True, slots=True)
class MRACGains:
    """Tuned MRAC parameters: adaptation rates of Eq. 23, sigma-modification, initial gains."""
    gamma_p_disp: float
    gamma_p_vel: float
    gamma_u: float
    sigma: float
    kp0_disp: float
    kp0_vel: float
    ku0: float
    preview_s: float = 0.0


@dataclass(frozen=True, slots=True)
class TuningMeta:
    budget_evaluations: int
    seed: int
    nrms_tvc_tuned_pct: float
    nrms_mrac_tvc_pct: float


@dataclass(frozen=True, slots=True)
class ControllerParams:
    generator: Generator
    tvc_paper: TVCGains
    blend: Blend
    mrac: MRACStructure
    mrac_alone: MRACAloneLoop
    tvc_tuned: TVCGains
    mrac_gains: MRACGains
    tuning: TuningMeta | None
    fixed_path: str
    tuned_path: str


_FIXED = {"generator": Generator, "tvc_paper": TVCGains, "blend": Blend, "mrac": MRACStructure,
          "mrac_alone": MRACAloneLoop}
_TUNED = {"tvc_tuned": TVCGains, "mrac_gains": MRACGains, "tuning": TuningMeta}
_SIGNED = frozenset(f.name for f in fields(TVCGains)) | {"kp0_disp", "kp0_vel"}
_ZERO_OK = frozenset({"dead_zone", "sigma", "gamma_p_disp", "gamma_p_vel", "gamma_u",
                      "k_pf_v_mpa", "preview_s",
                      "nrms_tvc_tuned_pct", "nrms_mrac_tvc_pct", "seed"})


def load_controller_params(fixed_path: str | Path | None = None,
                           tuned_path: str | Path | None = None) -> ControllerParams:
    """Load and validate the fixed and tuned controller parameter files."""
    fp = Path(fixed_path) if fixed_path else FIXED_PATH
    tp = Path(tuned_path) if tuned_path else TUNED_PATH
    fixed = parse_valued_sections(read_toml(fp), _FIXED, str(fp), may_be_zero=_ZERO_OK,
                                  may_be_negative=_SIGNED)
    if not tp.exists():
        raise ParamsError(f"{tp}: tuned parameters missing; run `shaketable tune` to create them")
    tuned = parse_valued_sections(read_toml(tp), _TUNED, str(tp), may_be_zero=_ZERO_OK,
                                  may_be_negative=_SIGNED, optional_sections=frozenset({"tuning"}))
    m = fixed["mrac"]
    if not m.ku_min < m.ku_max:
        raise ParamsError(f"{fp}: mrac.ku_min must be below mrac.ku_max")
    return ControllerParams(**fixed, tvc_tuned=tuned["tvc_tuned"], mrac_gains=tuned["mrac_gains"],
                            tuning=tuned.get("tuning"), fixed_path=str(fp), tuned_path=str(tp))


__all__ = ["ControllerParams", "Generator", "TVCGains", "Blend", "MRACStructure", "MRACGains",
           "MRACAloneLoop", "TuningMeta", "load_controller_params", "ParamsError", "FIXED_PATH",
           "TUNED_PATH"]
