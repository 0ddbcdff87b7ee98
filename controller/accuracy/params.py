"""Parameters of identification, compensation and iteration, read from ``params.toml``.

The file holds every value with its reason; this module validates it into frozen
dataclasses, with the error naming the file and the key (shared validator of
:func:`plant_sim.params.parse_valued_sections`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from plant_sim.params import ParamsError, parse_valued_sections, read_toml, replace_sections

ACCURACY_PATH = Path(__file__).with_name("params.toml")


@dataclass(frozen=True, slots=True)
class IdentifyParams:
    f_lo_hz: float
    f_hi_hz: float
    rms_m_s2: float
    duration_s: float
    segment_s: float
    taper_s: float
    seed: int


@dataclass(frozen=True, slots=True)
class InverseParams:
    regularisation: float
    max_gain: float
    min_coherence: float
    f_lo_hz: float
    f_hi_hz: float
    blend_ratio: float
    pad_s: float


@dataclass(frozen=True, slots=True)
class IterationParams:
    alpha: float
    iterations: int
    divergence_growth: float
    max_drive_ratio: float


@dataclass(frozen=True, slots=True)
class TrackingParams:
    highpass_hz: float
    lowpass_hz: float
    memory_s: float
    min_rms_m_s2: float
    freq_ratio_min: float
    freq_ratio_max: float
    damping_min: float
    damping_max: float
    detect_window_s: float
    detect_ratio: float
    detect_min_rms_m_s2: float
    detect_floor_m_s2: float
    detect_holdoff_s: float
    reset_covariance: float
    start_covariance: float
    settle_covariance: float
    update_s: float
    retune_tolerance: float
    taps: int
    ahead: int


@dataclass(frozen=True, slots=True)
class FlowLinearisation:
    min_root: float
    lead_s: float


@dataclass(frozen=True, slots=True)
class InnerRetune:
    k_af_v_per_m_s2: float


@dataclass(frozen=True, slots=True)
class AccuracyParams:
    identification: IdentifyParams
    inverse: InverseParams
    iteration: IterationParams
    tracking: TrackingParams
    inner_retune: InnerRetune
    flow_linearisation: FlowLinearisation

    def with_changes(self, **sections) -> "AccuracyParams":
        """Copy with fields replaced, e.g. ``with_changes(iteration={"alpha": 0.5})``."""
        return replace_sections(self, sections)


_SECTIONS = {"identification": IdentifyParams, "inverse": InverseParams, "iteration": IterationParams,
             "tracking": TrackingParams, "inner_retune": InnerRetune,
             "flow_linearisation": FlowLinearisation}


def load_accuracy_params(path: str | Path | None = None) -> AccuracyParams:
    p = Path(path) if path is not None else ACCURACY_PATH
    built = parse_valued_sections(read_toml(p, ParamsError), _SECTIONS, str(p))
    out = AccuracyParams(**built)
    i = out.identification
    if not i.f_lo_hz < i.f_hi_hz:
        raise ParamsError(f"{p}: identification.f_lo_hz must be below f_hi_hz")
    if not 0.0 < out.iteration.alpha <= 1.0:
        raise ParamsError(f"{p}: iteration.alpha must be in (0, 1], got {out.iteration.alpha}")
    if not 0.0 < out.flow_linearisation.min_root <= 1.0:
        raise ParamsError(f"{p}: flow_linearisation.min_root must be in (0, 1]")
    t = out.tracking
    if t.ahead >= t.taps:
        raise ParamsError(f"{p}: tracking.ahead must be below tracking.taps")
    if not (t.freq_ratio_min < 1.0 < t.freq_ratio_max and t.damping_min < t.damping_max):
        raise ParamsError(f"{p}: tracking bounds must bracket the identified specimen "
                          f"(freq_ratio_min < 1 < freq_ratio_max, damping_min < damping_max)")
    if not t.highpass_hz < t.lowpass_hz:
        raise ParamsError(f"{p}: tracking.highpass_hz must be below lowpass_hz")
    return out
