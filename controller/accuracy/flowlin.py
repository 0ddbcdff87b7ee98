"""Valve-flow linearisation: the load-pressure (Delta-P) compensation of the valve command.

The servo valve's orifice law (Eq. 3, spool x_q in command volts),

    Q = k_q x_q sqrt(1 - sign(x_q) p_L / p_s),

makes the flow per volt fall where the load pressure p_L opposes the flow and rise where it
aids it: at the rated force (p_L = 2/3 p_s) the gain is 0.58 of its no-load value one way
and 1.29 the other.  The loop's response then depends on the force, i.e. on the drive level
and on the specimen mass, and one linear inverse identified at one level cannot cancel it
(heavy specimens, strong records: peak p_L of 0.3-0.5 p_s).  Dividing the command by the
same root, with the rig's rated supply pressure p_s,

    u_valve = u / sqrt(1 - sign(u) p_L / p_s),

makes the flow linear in u again (Q = k_q u): the Delta-P compensation of commercial servo
controllers.  The root is clamped to [``min_root``, sqrt 2], so the command is never boosted
by more than 1 / ``min_root`` and a reading beyond the supply pressure is not trusted.

Which p_L?  The command acts on the orifice some milliseconds after the sample it was
computed from (``lead_s``: the computation delay, the valve's transport delay and lag), and
by then p_L has moved; dividing by the root of the *measured* p_L leaves a product of the
command and that change, most of it at the oil column's 20-25 Hz.  The motion is known in
advance, so the load pressure's course is too: :func:`pressure_forecast` filters the drive
through the response from drive to Delta-P, identified in the same characterisation run as
the acceleration response.  The root is then evaluated at

    p_L(k + lead) ~ p_meas(k) + [p_fc(k + lead) - p_fc(k)],

the measured pressure plus the forecast's change over the lead: the measurement carries what
the linear forecast misses, the forecast carries the lead.  Without a forecast (the
identification run itself, or a motion not known in advance) the measured p_L is used.

:class:`FlowLinearised` puts the compensation behind any controller's valve command, so it
works with every controller kind; it changes nothing inside the controller.
"""

from __future__ import annotations

import math

import numpy as np

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.inverse import apply_filter, trusted_response
from controller.accuracy.params import InverseParams
from controller.base import Controller, ControllerError


def flow_root(cmd_v: float, dp_pa: float, supply_pa: float, min_root: float) -> float:
    """sqrt(1 - sign(cmd) p_L / p_s), clamped to [min_root, sqrt 2] (module docstring)."""
    arg = 1.0 - (dp_pa if cmd_v >= 0.0 else -dp_pa) / supply_pa
    return math.sqrt(min(max(arg, min_root * min_root), 2.0))


def linearise_command(cmd_v: float, dp_pa: float, supply_pa: float, min_root: float,
                      limit_v: float) -> float:
    """The valve command whose orifice flow at load pressure ``dp_pa`` is k_q ``cmd_v``,
    saturated at +/- ``limit_v``."""
    u = cmd_v / flow_root(cmd_v, dp_pa, supply_pa, min_root)
    return min(max(u, -limit_v), limit_v)


def pressure_forecast(drive_m_s2: np.ndarray, dp_response: FrequencyResponse,
                      inverse: InverseParams) -> np.ndarray:
    """The load pressure [Pa] the loop is expected to build while it plays ``drive_m_s2``:
    the drive filtered by the identified drive -> Delta-P response, where that response is
    trusted (blended to 0 elsewhere, :func:`controller.accuracy.inverse.trusted_response`)."""
    return apply_filter(drive_m_s2, trusted_response(dp_response, inverse, outside=0.0),
                        dp_response.rate_hz, inverse.pad_s)


class FlowLinearised(Controller):
    """Any controller with its valve command divided by the orifice's load-pressure root.

    ``dp_forecast_pa``, if given, is the forecast load pressure of every sample of the motion
    the controller will be loaded with (:func:`pressure_forecast`).  ``step`` and
    ``signals_into`` are real-time safe after :meth:`load`.
    """

    def __init__(self, inner: Controller, supply_pressure_pa: float, min_root: float, lead_s: float,
                 dp_forecast_pa: np.ndarray | None = None):
        super().__init__(inner.kind, inner.dt_s, inner.command_limit_v)
        if not supply_pressure_pa > 0.0:
            raise ControllerError(f"supply pressure must be > 0 Pa, got {supply_pressure_pa}")
        if not 0.0 < min_root <= 1.0:
            raise ControllerError(f"min_root must be in (0, 1], got {min_root}")
        if not lead_s >= 0.0:
            raise ControllerError(f"lead_s must be >= 0 s, got {lead_s}")
        self.inner = inner
        self.SIGNALS = inner.SIGNALS
        self.supply_pressure_pa = float(supply_pressure_pa)
        self.min_root = float(min_root)
        self.lead_samples = lead_s / inner.dt_s
        self.set_forecast(dp_forecast_pa)

    def set_forecast(self, dp_forecast_pa: np.ndarray | None) -> None:
        """The forecast load pressure [Pa] of every sample of the next motion loaded (None:
        use the measured Delta-P as it is)."""
        self._forecast = None if dp_forecast_pa is None else np.ascontiguousarray(dp_forecast_pa, dtype=float)

    def load(self, desired_acc_m_s2: np.ndarray) -> None:
        self.inner.load(desired_acc_m_s2)
        if self._forecast is not None and self._forecast.size != self.inner.n_samples:
            raise ControllerError(f"Delta-P forecast holds {self._forecast.size} samples, the motion "
                                  f"{self.inner.n_samples}")
        self._desired = self.inner._desired
        self.preview_samples = self.inner.preview_samples
        self.k = self.inner.k

    def reset(self) -> None:
        self.inner.reset()
        self.k = self.inner.k

    def dp_at_valve(self, k: int, dp_pa: float) -> float:
        """The load pressure expected when the command of sample k reaches the orifice."""
        fc = self._forecast
        if fc is None:
            return dp_pa
        last = fc.size - 1
        j = min(k + self.lead_samples, float(last))
        i = min(int(j), last)
        frac = j - i
        ahead = fc[i] + frac * (fc[min(i + 1, last)] - fc[i])
        return dp_pa + ahead - fc[min(k, last)]

    def step(self, disp_m: float, acc_m_s2: float, dp_pa: float, ref_scale: float = 1.0) -> float:
        k = self.inner.k
        cmd_v = self.inner.step(disp_m, acc_m_s2, dp_pa, ref_scale)
        self.k = self.inner.k
        return linearise_command(cmd_v, self.dp_at_valve(k, dp_pa), self.supply_pressure_pa,
                                 self.min_root, self.command_limit_v)

    def _step(self, a_des_m_s2, disp_m, acc_m_s2, dp_pa):  # pragma: no cover - step is overridden
        raise NotImplementedError

    def signals_into(self, out: np.ndarray) -> None:
        self.inner.signals_into(out)
