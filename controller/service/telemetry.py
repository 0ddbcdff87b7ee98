"""Typed telemetry: the named frame the loop publishes at the telemetry rate.

The loop writes one frame into a slot of a :class:`controller.service.rings.SpscRing`
column by column (:func:`write_frame`; no dict, no tuple, nothing allocated); the service's
dispatcher drains the ring off the real-time path into :class:`TelemetryFrame` objects and
turns each into the operator message (:meth:`TelemetryFrame.to_message`).  A frame the ring
has no room for is dropped and counted (the recording has every cycle; telemetry is a view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from controller.service.lifecycle import State
from controller.service.rings import SpscRing
from controller.service.supervisor import cause_names

#: The scalar fields of a frame, in slot column order; the controller's signals follow.
FIELDS: tuple[str, ...] = (
    "t_s", "state_code", "disp_m", "acc_m_s2", "dp_pa", "valve_cmd_v", "acc_des_m_s2",
    "ref_scale", "safety_flags", "safety_latched", "velocity_m_s", "k", "n_samples",
    "overruns", "cycle", "run_serial", "n_signals")
N_FIELDS = len(FIELDS)
MAX_SIGNALS = 48
WIDTH = N_FIELDS + MAX_SIGNALS
F = {name: i for i, name in enumerate(FIELDS)}

_STATE_OF_CODE = {s.code: s for s in State}


@dataclass(frozen=True)
class TelemetryFrame:
    """One telemetry frame (units in the names; NaN where no sample arrived)."""

    t_s: float
    state: State
    disp_m: float
    acc_m_s2: float
    dp_pa: float
    valve_cmd_v: float
    acc_des_m_s2: float
    ref_scale: float
    safety_flags: int
    safety_latched: int
    velocity_m_s: float
    k: int
    n_samples: int
    overruns: int
    cycle: int
    signals: dict[str, float]

    @classmethod
    def from_slot(cls, row: np.ndarray, signal_names: tuple[str, ...]) -> "TelemetryFrame":
        n = int(row[F["n_signals"]])
        sig = dict(zip(signal_names, row[N_FIELDS:N_FIELDS + n].tolist())) if n else {}
        i = lambda name: int(row[F[name]])  # noqa: E731
        f = lambda name: float(row[F[name]])  # noqa: E731
        return cls(f("t_s"), _STATE_OF_CODE[i("state_code")], f("disp_m"), f("acc_m_s2"),
                   f("dp_pa"), f("valve_cmd_v"), f("acc_des_m_s2"), f("ref_scale"),
                   i("safety_flags"), i("safety_latched"), f("velocity_m_s"), i("k"),
                   i("n_samples"), i("overruns"), i("cycle"), sig)

    def to_message(self) -> dict[str, Any]:
        """The operator protocol's telemetry message (docs/OPERATOR_PROTOCOL.md)."""
        sig = self.signals
        return {"t_s": self.t_s, "state": self.state.value, "k": self.k,
                "n_samples": self.n_samples, "acc_des_m_s2": self.acc_des_m_s2,
                "acc_meas_m_s2": self.acc_m_s2, "disp_m": self.disp_m, "dp_pa": self.dp_pa,
                "valve_cmd_v": self.valve_cmd_v, "disp_ref_m": sig.get("r_d_m", math.nan),
                "gains": {g: sig[g] for g in ("kp_disp_1_s2", "kp_vel_1_s", "ku") if g in sig},
                "signals": sig, "ref_scale": self.ref_scale, "velocity_m_s": self.velocity_m_s,
                "safety_flags": cause_names(self.safety_flags),
                "safety_latched": cause_names(self.safety_latched),
                "overruns": self.overruns, "loop_cycle": self.cycle}


class TelemetryChannel:
    """The loop-to-dispatcher telemetry path: a ring of frames and the signal names of each
    run (a frame carries its run's serial, so a late frame still finds its names)."""

    def __init__(self, capacity: int = 256):
        self.ring = SpscRing(capacity, WIDTH)
        self.signal_names: dict[int, tuple[str, ...]] = {0: ()}

    def new_run(self, serial: int, names: tuple[str, ...]) -> None:
        """Off the per-cycle path (run start): remember the run's signal names."""
        self.signal_names[serial] = tuple(names[:MAX_SIGNALS])
        for old in [s for s in self.signal_names if 0 < s < serial - 8]:
            del self.signal_names[old]

    def frames(self) -> list[TelemetryFrame]:
        """Everything published since the last call (dispatcher thread)."""
        rows = self.ring.drain()
        names = self.signal_names
        return [TelemetryFrame.from_slot(r, names.get(int(r[F["run_serial"]]), ()))
                for r in rows]

    @property
    def dropped(self) -> int:
        return self.ring.dropped


_C = tuple(F[n] for n in FIELDS)
(_T, _ST, _D, _A, _P, _U, _AD, _SC, _FL, _LA, _V, _K, _N, _OV, _CY, _RS, _NS) = _C


@njit(cache=True)
def _fill_frame(row, t_s, state_code, d, a, p, u, a_ref, scale, flags, latched, v, overruns,
                cycle, k, n_samples, run_serial, n_signals):
    row[_T] = t_s
    row[_ST] = state_code
    row[_D] = d
    row[_A] = a
    row[_P] = p
    row[_U] = u
    row[_AD] = a_ref
    row[_SC] = scale
    row[_FL] = flags
    row[_LA] = latched
    row[_V] = v
    row[_OV] = overruns
    row[_CY] = cycle
    row[_K] = k
    row[_N] = n_samples
    row[_RS] = run_serial
    row[_NS] = n_signals


def write_frame(ch: TelemetryChannel, t_s: float, state_code: int, d: float, a: float,
                p: float, u: float, a_ref: float, scale: float, flags: int, latched: int,
                v: float, overruns: int, cycle: int, controller: Any, run_serial: int) -> bool:
    """Fill (compiled) and publish one frame (loop thread).  False if the ring was full
    (dropped)."""
    ring = ch.ring
    j = ring.claim()
    if j < 0:
        return False
    row = ring.slots[j]
    if controller is not None:
        n = min(len(controller.SIGNALS), MAX_SIGNALS)
        _fill_frame(row, t_s, state_code, d, a, p, u, a_ref, scale, flags, latched, v,
                    overruns, cycle, controller.k, controller.n_samples, run_serial, n)
        if n:
            controller.signals_into(row[N_FIELDS:N_FIELDS + n])
    else:
        _fill_frame(row, t_s, state_code, d, a, p, u, a_ref, scale, flags, latched, v,
                    overruns, cycle, 0, 0, 0, 0)
    ring.publish()
    return True


__all__ = ["TelemetryFrame", "TelemetryChannel", "write_frame", "FIELDS", "MAX_SIGNALS"]
