"""Published results of Tsai et al. (2018), Tables 2 and 3, for side-by-side reporting.

Units as ERRATA.md reads them: the time-domain columns are % of max|reference| (printed
"RMS (g)"); the frequency-domain columns are the paper's "RMS (g^2/Hz)" of a PSD difference
whose definition the paper does not give.
"""

from __future__ import annotations

#: Table 2, payload 10 000 kg: record -> (TVC time %, MRAC+TVC time %, TVC freq, MRAC+TVC freq).
TABLE2_10T = {
    "hachinohe": (3.849, 1.705, 1.516, 0.458),
    "kobe": (5.810, 1.753, 3.540, 0.738),
    "northridge": (5.780, 2.311, 2.863, 0.710),
    "elcentro": (6.975, 2.213, 8.490, 1.466),
    "taft": (7.488, 1.951, 3.842, 1.569),
    "nacc1": (4.528, 3.238, 0.530, 0.468),
    "nacc2": (6.217, 1.979, 6.162, 1.101),
    "nacc3": (8.160, 3.970, 3.251, 0.907),
    "nacc4": (8.731, 4.296, 6.242, 1.787),
    "nacc5": (9.371, 6.214, 3.218, 1.039),
}

#: Table 3: mass_kg -> {"median": (...), "std": (...)} with the column order of TABLE2_10T.
TABLE3 = {
    0.0: {"median": (6.470, 1.847, 3.517, 0.862), "std": (1.532, 1.022, 1.810, 0.508)},
    600.0: {"median": (6.487, 1.829, 3.510, 0.855), "std": (1.893, 0.982, 1.810, 0.506)},
    2500.0: {"median": (6.578, 1.985, 3.486, 0.864), "std": (1.642, 1.222, 1.809, 0.495)},
    7500.0: {"median": (6.576, 2.219, 3.429, 0.950), "std": (1.660, 1.253, 1.806, 0.466)},
    10000.0: {"median": (6.596, 2.262, 3.396, 0.973), "std": (1.789, 1.471, 2.375, 0.460)},
}

#: Growth of the median time-domain error from bare table to 10 t quoted in the text.
GROWTH_PCT = {"tvc": 15.0, "mrac+tvc": 7.0}
#: Figure 10: MRAC+TVC converges in about half the time of MRAC alone.
CONVERGENCE_RATIO = 0.5
