"""The inner-loop retune: a larger matched acceleration gain K_af = K_ar in the paper's TVC.

The closed loop of ``tvc-paper`` and ``mrac+tvc`` has a 1.8x peak at 20-23 Hz: with the
Table 1 gain K_af = 1e-3 V/(m/s^2) the acceleration feedback damps the oil column too little
for the loop's delay.  Raising K_af, and K_ar with it so the feedback still acts on the
error only (Figure 5B), flattens that peak; ``params.toml`` [inner_retune] holds the value
and why.  The retune is a parameter set, not a new controller kind: it replaces the two gains
of the ``tvc_paper`` section, which ``tvc-paper`` and ``mrac+tvc`` use.
"""

from __future__ import annotations

import dataclasses

from controller.accuracy.params import load_accuracy_params
from controller.params import ControllerParams, load_controller_params


def retuned_controller_params(base: ControllerParams | None = None) -> ControllerParams:
    """The committed controller parameters with K_af = K_ar set to the retune's value."""
    base = base or load_controller_params()
    k = load_accuracy_params().inner_retune.k_af_v_per_m_s2
    return dataclasses.replace(base, tvc_paper=dataclasses.replace(base.tvc_paper, k_af=k, k_ar=k))
