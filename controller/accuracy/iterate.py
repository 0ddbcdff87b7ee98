"""Drive iteration: replay, measure, correct the drive, as a lab's time-waveform replication.

Update rule (the issue of every commercial "drive file iteration"): with d the desired table
acceleration, y_k what the table did with drive u_k, and C the regularised inverse of the
identified loop (:mod:`controller.accuracy.inverse`; in the update it blends to 0, not 1,
where the response is not trusted),

    u_{k+1} = u_k + alpha C (d - y_k),        u_0 = C d (the single-pass drive).

On a linear loop H the error of iteration k is e_k = (1 - alpha H C)^k e_0 at each
frequency, so with C = 1/H it shrinks by 1 - alpha = 0.3 per iteration; where H C differs
from 1 it still shrinks as long as |1 - alpha H C| < 1.

Safety: a divergence monitor keeps the best drive so far and stops as soon as an
iteration's error exceeds the best by ``divergence_growth``; a drive whose peak exceeds
``max_drive_ratio`` times the desired peak is never run.  Either way the result is the best
drive measured, with the reason the iteration stopped.

Reduced amplitude: the iterations may run at ``scale`` < 1 (desired and drive scaled alike);
the drive for the test at full level is then the iterated drive / scale.

Every run is made by ``run_drive(drive, k)``, which plays a drive through the test's own
controller and driver and returns the measured acceleration (any plant behind the
:class:`drivers.base.Driver` contract; a simulator draws a fresh noise seed per run).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.accuracy.frf import FrequencyResponse
from controller.accuracy.inverse import apply_filter, compensator
from controller.accuracy.params import InverseParams, IterationParams
from controller.metrics import nrms_time_pct


class IterationError(ValueError):
    """The iteration cannot start (bad drive or desired motion)."""


@dataclass
class IterationResult:
    """Outcome of :func:`iterate`: the best drive and every iteration's error."""

    best_drive_m_s2: np.ndarray
    best_iteration: int
    nrms_pct: list[float]                 # iteration 0..N, at the iteration amplitude
    stopped: str                          # "completed", "diverged", "drive limit"
    scale: float = 1.0
    runs: list = field(default_factory=list, repr=False)   # the run results, if kept

    @property
    def full_level_drive_m_s2(self) -> np.ndarray:
        return self.best_drive_m_s2 / self.scale


def iterate(desired_m_s2: np.ndarray, frf: FrequencyResponse, run_drive: Callable[[np.ndarray, int], np.ndarray],
            inverse: InverseParams, params: IterationParams, *, scale: float = 1.0,
            initial_drive_m_s2: np.ndarray | None = None, keep_runs: bool = False,
            on_iteration: Callable[[int, float], None] | None = None) -> IterationResult:
    """Iterate the drive for ``desired_m_s2`` (see module docstring).

    ``run_drive(drive, k)`` plays ``drive`` as run k and returns the measured acceleration
    (same length).  ``initial_drive_m_s2`` defaults to the single-pass inverse C d.
    """
    d = np.asarray(desired_m_s2, dtype=float) * scale
    if d.ndim != 1 or not np.all(np.isfinite(d)) or not np.max(np.abs(d)) > 0:
        raise IterationError("desired motion must be a finite, non-zero 1-D array")
    if not 0.0 < scale <= 1.0:
        raise IterationError(f"iteration scale must be in (0, 1], got {scale}")
    c_update = compensator(frf, inverse, outside=0.0)
    if initial_drive_m_s2 is None:
        u = apply_filter(d, compensator(frf, inverse), frf.rate_hz, inverse.pad_s)
    else:
        u = np.asarray(initial_drive_m_s2, dtype=float) * scale
        if u.shape != d.shape:
            raise IterationError(f"initial drive has {u.size} samples, the desired motion {d.size}")
    limit = params.max_drive_ratio * np.max(np.abs(d))
    errors: list[float] = []
    runs = []
    best_u, best_k, best_e = u, 0, np.inf
    stopped = "completed"
    for k in range(params.iterations + 1):
        if not (np.all(np.isfinite(u)) and np.max(np.abs(u)) <= limit):
            stopped = "drive limit"
            break
        y = np.asarray(run_drive(u, k), dtype=float)
        if y.shape != d.shape:
            raise IterationError(f"run {k} returned {y.size} samples for a drive of {d.size}")
        e = nrms_time_pct(d, y)
        errors.append(e)
        if keep_runs:
            runs.append(y)
        if on_iteration:
            on_iteration(k, e)
        if e < best_e:
            best_u, best_k, best_e = u, k, e
        elif e > params.divergence_growth * best_e:
            stopped = "diverged"
            break
        if k < params.iterations:
            u = u + params.alpha * apply_filter(d - y, c_update, frf.rate_hz, inverse.pad_s)
    return IterationResult(best_u, best_k, errors, stopped, scale, runs)
