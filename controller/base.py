"""The controller contract shared by the campaign, the real-time service and outside harnesses.

A controller is a plain object with no I/O.  It is given the desired table acceleration once
(:meth:`Controller.load`), then stepped once per sample with the measurements in SI units;
each step returns the valve command in volts.  The same object runs offline, in lockstep HIL
and in the live loop.

Real-time contract: :meth:`Controller.step` and :meth:`Controller.signals_into` run in the
real-time path and allocate nothing after the first call; everything else is called off it.
"""

from __future__ import annotations

import abc

import numpy as np


class ControllerError(ValueError):
    """A controller was built or loaded with invalid parameters or an invalid motion."""


class Controller(abc.ABC):
    """Base class of the four controllers (``tvc-paper``, ``tvc-tuned``, ``mrac``, ``mrac+tvc``).

    Attributes:
        kind: the registry name the controller was built as.
        dt_s: the sample period it was built for [s].
        command_limit_v: the saturation of the valve command [V].
        k: index of the next sample of the desired motion.
        SIGNALS: names of the internal signals :meth:`signals_into` fills, in order.
    """

    SIGNALS: tuple[str, ...] = ()

    def __init__(self, kind: str, dt_s: float, command_limit_v: float = 10.0):
        if not dt_s > 0:
            raise ControllerError(f"sample period must be > 0 s, got {dt_s}")
        self.kind = kind
        self.dt_s = float(dt_s)
        self.command_limit_v = float(command_limit_v)
        self._desired = np.zeros(0)
        self.k = 0
        self.preview_samples = 0

    # -- off the real-time path -----------------------------------------------------------
    def load(self, desired_acc_m_s2: np.ndarray) -> None:
        """Take the desired table acceleration [m/s^2], sampled at 1/dt_s, and reset."""
        a = np.ascontiguousarray(desired_acc_m_s2, dtype=float)
        if a.ndim != 1 or a.size == 0:
            raise ControllerError("desired motion must be a non-empty 1-D array")
        if not np.all(np.isfinite(a)):
            raise ControllerError("desired motion holds NaN or infinite samples")
        self._desired = a
        self.reset()

    @abc.abstractmethod
    def reset(self) -> None:
        """Initial gains and filter states; sample index back to 0."""

    @property
    def n_samples(self) -> int:
        return self._desired.size

    @property
    def done(self) -> bool:
        """True once every sample of the desired motion has been used."""
        return self.k >= self._desired.size

    # -- real-time path --------------------------------------------------------------------
    def step(self, disp_m: float, acc_m_s2: float, dp_pa: float, ref_scale: float = 1.0) -> float:
        """One sample: measurements in, valve command [V] out.

        Uses desired[k + preview_samples] * ref_scale as the desired acceleration (0 after the
        motion ends) and advances k.  ``preview_samples`` > 0 is delay compensation: a test
        replays a motion known in advance, so the controller may act that many samples early
        to cancel the loop's known transport delay.  ``ref_scale`` lets the loop taper a start
        or ramp a stop down without touching the controller's internals.
        """
        k = self.k
        j = k + self.preview_samples
        a_des = self._desired[j] * ref_scale if j < self._desired.size else 0.0
        self.k = k + 1
        return self._step(a_des, disp_m, acc_m_s2, dp_pa)

    @abc.abstractmethod
    def _step(self, a_des_m_s2: float, disp_m: float, acc_m_s2: float, dp_pa: float) -> float: ...

    @abc.abstractmethod
    def signals_into(self, out: np.ndarray) -> None:
        """Write the current internal signals (see SIGNALS) into ``out``."""

    def signals(self) -> dict[str, float]:
        """Internal signals by name (off the real-time path; allocates)."""
        buf = np.empty(len(self.SIGNALS))
        self.signals_into(buf)
        return dict(zip(self.SIGNALS, buf.tolist()))
