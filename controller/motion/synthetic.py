"""Synthetic spectrum-compatible accelerograms: NAcc1-NAcc5 and the built-in default motion.

Tsai et al. (2018) drive their table with five artificial records, NAcc1-NAcc5, but publish
neither the records nor their target spectra.  The authors are at Tsinghua, so the natural
target is the design spectrum of the Chinese seismic code, GB 50011-2010 (Code for Seismic
Design of Buildings) Sec. 5.1.5, which is what Chinese laboratories match artificial waves to.
The five records here use five different (intensity, site class, design group) cases, so they
differ in amplitude and in frequency content (characteristic period T_g from 0.30 s to 0.95 s):

========  ==============================  =====  =====  =======  =========  ========  ==========
record    GB 50011 case (rare earthquake)  site  group  T_g [s]  alpha_max  code PGA  record PGA
========  ==============================  =====  =====  =======  =========  ========  ==========
NAcc1     intensity 7 (0.10 g)             II     1      0.40     0.50       220 gal   0.29 g
NAcc2     intensity 7 (0.15 g)             I1     1      0.30     0.72       310 gal   0.35 g
NAcc3     intensity 7 (0.15 g)             II     3      0.50     0.72       310 gal   0.37 g
NAcc4     intensity 7 (0.15 g)             III    2      0.60     0.72       310 gal   0.36 g
NAcc5     intensity 7 (0.10 g)             IV     3      0.95     0.50       220 gal   0.30 g
default   intensity 7 (0.10 g)             II     1      0.40     0.50       220 gal   0.29 g
========  ==============================  =====  =====  =======  =========  ========  ==========

"Rare earthquake" (罕遇地震, 2 % in 50 years) levels are used because they give the 0.2-0.4 g
peak accelerations of shaking-table tests; as the code requires for rare earthquakes, T_g is the
Table 5.1.4-2 value + 0.05 s.  "code PGA" is the peak the code asks of time histories for that
case (Table 5.1.2-2).  No separate PGA scaling is applied: spectrum matching alone sets the
peak, and white-noise-based records come out 10-35 % above the code value because their peaks
are sharper than those of recorded motions; the spectrum, not the PGA, is what is matched.

Generation (the classic SIMQKE scheme, Gasparini & Vanmarcke 1976): Gaussian white noise from a
seeded generator, shaped by the Jennings, Housner & Tsai (1968) envelope (quadratic rise,
constant strong phase, exponential decay), then iterative correction of its Fourier amplitudes
by the ratio target/actual 5 %-damped PSA (phases kept) until the spectrum matches over
0.05-4 s.  Below that band the correction rolls off to zero (at half the lowest matched
frequency): left uncontrolled, the noise's long-period content gave 0.15-0.40 m of table
displacement depending on the seed, and with the roll-off 0.09-0.16 m after :func:`prepare`,
which a +/-250 mm table can follow at full scale.  Everything
is a pure function of the seed: the same seed gives the same record bit for bit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.fft import irfft, next_fast_len, rfft, rfftfreq

from controller.motion.records import G_M_S2, GroundMotion
from controller.motion.spectrum import response_spectrum

# GB 50011-2010 Table 5.1.4-1: maximum horizontal seismic influence coefficient alpha_max.
# Keys are the fortification intensity with its design basic acceleration.
GB50011_ALPHA_MAX = {
    "frequent": {"6": 0.04, "7": 0.08, "7(0.15g)": 0.12, "8": 0.16, "8(0.30g)": 0.24, "9": 0.32},
    "rare": {"6": 0.28, "7": 0.50, "7(0.15g)": 0.72, "8": 0.90, "8(0.30g)": 1.20, "9": 1.40},
}
# GB 50011-2010 Table 5.1.4-2: characteristic period T_g [s] by design group and site class.
GB50011_TG_S = {
    1: {"I0": 0.20, "I1": 0.25, "II": 0.35, "III": 0.45, "IV": 0.65},
    2: {"I0": 0.25, "I1": 0.30, "II": 0.40, "III": 0.55, "IV": 0.75},
    3: {"I0": 0.30, "I1": 0.35, "II": 0.45, "III": 0.65, "IV": 0.90},
}


@dataclass(frozen=True)
class GB50011Spectrum:
    """A GB 50011-2010 design spectrum case (Sec. 5.1.4-5.1.5)."""

    intensity: str          # "6", "7", "7(0.15g)", "8", "8(0.30g)", "9"
    site_class: str         # "I0", "I1", "II", "III", "IV"
    design_group: int       # 1, 2, 3
    level: str = "rare"     # "frequent" (多遇) or "rare" (罕遇)
    damping: float = 0.05

    @property
    def alpha_max(self) -> float:
        return GB50011_ALPHA_MAX[self.level][self.intensity]

    @property
    def tg_s(self) -> float:
        # Sec. 5.1.4: for rare earthquakes the characteristic period is increased by 0.05 s.
        return GB50011_TG_S[self.design_group][self.site_class] + (0.05 if self.level == "rare" else 0.0)

    def psa_m_s2(self, periods_s: np.ndarray) -> np.ndarray:
        """Target pseudo-acceleration alpha(T) * g [m/s^2]."""
        return gb50011_alpha(periods_s, self.alpha_max, self.tg_s, self.damping) * G_M_S2

    def describe(self) -> dict:
        return {"code": "GB 50011-2010 Sec. 5.1.5", "level": self.level, "intensity": self.intensity,
                "site_class": self.site_class, "design_group": self.design_group,
                "tg_s": round(self.tg_s, 3), "alpha_max": self.alpha_max, "damping": self.damping}


def gb50011_alpha(periods_s: np.ndarray, alpha_max: float, tg_s: float, damping: float = 0.05) -> np.ndarray:
    """Seismic influence coefficient alpha(T) of GB 50011-2010 Sec. 5.1.5 (Fig. 5.1.5), in g.

    With gamma = 0.9 + (0.05 - zeta)/(0.3 + 6 zeta), eta1 = 0.02 + (0.05 - zeta)/(4 + 32 zeta),
    eta2 = 1 + (0.05 - zeta)/(0.08 + 1.6 zeta) (>= 0.55):

    * 0 <= T < 0.1 s: linear from 0.45 alpha_max to eta2 alpha_max
    * 0.1 <= T <= T_g: eta2 alpha_max (plateau)
    * T_g < T <= 5 T_g: (T_g/T)^gamma eta2 alpha_max (curved descent)
    * 5 T_g < T <= 6 s: [eta2 0.2^gamma - eta1 (T - 5 T_g)] alpha_max (straight descent)

    The code defines the spectrum up to 6 s; beyond it the straight descent is continued.
    """
    T = np.asarray(periods_s, dtype=float)
    z = damping
    gamma = 0.9 + (0.05 - z) / (0.3 + 6.0 * z)
    eta1 = max(0.02 + (0.05 - z) / (4.0 + 32.0 * z), 0.0)
    eta2 = max(1.0 + (0.05 - z) / (0.08 + 1.6 * z), 0.55)
    rise = (0.45 + (eta2 - 0.45) * T / 0.1) * alpha_max
    plateau = np.full_like(T, eta2 * alpha_max)
    curve = (tg_s / np.maximum(T, 1e-12)) ** gamma * eta2 * alpha_max
    line = (eta2 * 0.2 ** gamma - eta1 * (T - 5.0 * tg_s)) * alpha_max
    return np.select([T < 0.1, T <= tg_s, T <= 5.0 * tg_s], [rise, plateau, curve], line)


def jennings_envelope(t_s: np.ndarray, rise_s: float, strong_end_s: float, decay_per_s: float) -> np.ndarray:
    """Jennings, Housner & Tsai (1968) envelope: (t/t1)^2, then 1 until t2, then exp(-c (t - t2))."""
    t = np.asarray(t_s, dtype=float)
    return np.select([t < rise_s, t <= strong_end_s],
                     [(t / rise_s) ** 2, np.ones_like(t)], np.exp(-decay_per_s * (t - strong_end_s)))


# The band over which the spectrum is matched.  0.05 s (20 Hz) is well above the 5 Hz specimen
# and below the 30 Hz band limit of preprocessing; 4 s covers 5 T_g for every T_g below 0.8 s.
# Longer periods are not matched on purpose: GB 50011 demands spectral displacements of metres
# there, which no +/-250 mm table can follow and which preprocessing's 0.1 Hz high-pass removes.
MATCH_PERIODS_S = (0.05, 4.0)
_F_CUT_HZ = 0.1  # Fourier content below this is removed during matching (table stroke)


def synthesize(target: GB50011Spectrum, duration_s: float, dt_s: float, seed: int,
               envelope_s: tuple[float, float, float], name: str,
               match_periods_s: tuple[float, float] = MATCH_PERIODS_S, n_periods: int = 100,
               iterations: int = 30) -> GroundMotion:
    """A spectrum-compatible artificial accelerogram (SIMQKE-style frequency-domain matching).

    Args:
        target: the design spectrum to match (5 %-damped PSA).
        duration_s, dt_s: record length and sample interval [s].
        seed: seed of ``numpy.random.default_rng``; the record is a pure function of it.
        envelope_s: (rise end t1 [s], strong-phase end t2 [s], decay rate c [1/s]) of
            :func:`jennings_envelope`.
        match_periods_s: (T_min, T_max) of the matched band; n_periods log-spaced periods in it.
        iterations: correction passes; each multiplies the Fourier amplitudes by
            target/actual PSA interpolated to the FFT frequencies (log-period interpolation).
    """
    n = int(round(duration_s / dt_s)) + 1
    t = np.arange(n) * dt_s
    env = jennings_envelope(t, *envelope_s)
    acc = env * np.random.default_rng(seed).standard_normal(n)
    periods = np.geomspace(match_periods_s[0], match_periods_s[1], n_periods)
    target_psa = target.psa_m_s2(periods)
    nfft = next_fast_len(2 * n)  # zero padding: the correction must not wrap the tail onto the start
    f = rfftfreq(nfft, dt_s)
    f_match = 1.0 / periods[::-1]  # ascending frequency
    log_f = np.log(np.maximum(f, 1e-6 * f_match[0]))
    # Below the band: 1 at f_min, half-cosine (in log f) to 0 at f_min / 2, 0 below _F_CUT_HZ.
    x = np.clip((log_f - np.log(0.5 * f_match[0])) / np.log(2.0), 0.0, 1.0)
    below = np.where(f < _F_CUT_HZ, 0.0, 0.5 - 0.5 * np.cos(np.pi * x))
    for _ in range(iterations):
        ratio = (target_psa / response_spectrum(acc, dt_s, periods, target.damping))[::-1]
        corr = np.interp(log_f, np.log(f_match), ratio) * below  # flat above the band
        acc = irfft(rfft(acc, nfft) * corr, nfft)[:n]
        acc *= env / env.max()  # keep the envelope: no energy leaks into the quiet ends
    achieved = response_spectrum(acc, dt_s, periods, target.damping) / target_psa
    prov = {
        "file": None, "event": "synthetic (spectrum-compatible artificial accelerogram)",
        "station": None, "component": None,
        "target_spectrum": target.describe(), "seed": seed,
        "method": "Jennings-envelope Gaussian noise + iterative Fourier-amplitude spectral matching",
        "envelope_s": {"rise_end_s": envelope_s[0], "strong_end_s": envelope_s[1],
                       "decay_per_s": envelope_s[2]},
        "match_periods_s": list(match_periods_s), "iterations": iterations,
        "match_ratio_range": [round(float(achieved.min()), 4), round(float(achieved.max()), 4)],
    }
    return GroundMotion(name=name, acc_m_s2=acc, dt_s=dt_s, units_in="m/s^2", provenance=prov)


# The paper's five artificial records (module docstring table).  25 s total with a 13 s strong
# phase: GB 50011 Sec. 5.1.2 asks for an effective duration of 5-10 fundamental periods and
# at least 15 s; the decay to 3 % by the end keeps the record's end quiet.
_RECORD_ENVELOPE_S = (2.0, 15.0, 0.35)
NACC_CASES = {
    "nacc1": (GB50011Spectrum("7", "II", 1), 1),
    "nacc2": (GB50011Spectrum("7(0.15g)", "I1", 1), 2),
    "nacc3": (GB50011Spectrum("7(0.15g)", "II", 3), 3),
    "nacc4": (GB50011Spectrum("7(0.15g)", "III", 2), 4),
    "nacc5": (GB50011Spectrum("7", "IV", 3), 5),
}
NACC_DURATION_S = 25.0
SYNTHETIC_DT_S = 0.01
DEFAULT_TARGET = GB50011Spectrum("7", "II", 1)
DEFAULT_SEED = 2018
DEFAULT_DURATION_S = 16.0
_DEFAULT_ENVELOPE_S = (1.5, 8.0, 0.4)


@functools.lru_cache(maxsize=None)  # deterministic and immutable, so generate once per process
def nacc(name: str) -> GroundMotion:
    """NAcc1-NAcc5 (``"nacc1"`` .. ``"nacc5"``) as in the module docstring."""
    key = name.lower()
    if key not in NACC_CASES:
        raise KeyError(f"no synthetic record {name!r} (known: {', '.join(NACC_CASES)})")
    target, seed = NACC_CASES[key]
    return synthesize(target, NACC_DURATION_S, SYNTHETIC_DT_S, seed, _RECORD_ENVELOPE_S, name=key)


@functools.lru_cache(maxsize=None)
def default_motion() -> GroundMotion:
    """The built-in default motion ``"default"``: 16 s, matched to GB 50011 intensity 7, site II.

    Real records are not shipped with the project, so the demo and the first run use this.
    """
    return synthesize(DEFAULT_TARGET, DEFAULT_DURATION_S, SYNTHETIC_DT_S, DEFAULT_SEED,
                      _DEFAULT_ENVELOPE_S, name="default")
