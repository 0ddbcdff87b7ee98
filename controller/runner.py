"""The one cycle body: read -> step -> write, shared by the campaign and the lockstep service.

:func:`run_case` drives a loaded controller against an opened-or-not driver for the length
of the loaded motion and returns the recorded channels.  The service's lockstep loop runs
the same three calls per cycle, which is what makes a recording equal the campaign's.

After the motion, :func:`run_case` brings the table back to centre with
:class:`controller.recentre.Recentre` (``recentre=True``, the default), through the same
driver; the return is not part of the recorded channels (the metrics cover the motion), its
outcome is in ``RunResult.meta["recentre"]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.base import Controller
from drivers.base import Driver


@dataclass
class RunResult:
    """Channels of one run, one row per sample (SI units; valve command in V).

    ``truth_acc_m_s2`` is the noise-free table acceleration when the driver is a simulator
    that knows it (:class:`drivers.sim.InProcessDriver`), else None.
    """

    t_s: np.ndarray
    desired_m_s2: np.ndarray
    disp_m: np.ndarray
    acc_m_s2: np.ndarray
    dp_pa: np.ndarray
    valve_cmd_v: np.ndarray
    signals: np.ndarray
    signal_names: tuple[str, ...]
    meta: dict = field(default_factory=dict)
    truth_acc_m_s2: np.ndarray | None = None

    def signal(self, name: str) -> np.ndarray:
        return self.signals[:, self.signal_names.index(name)]


def _truth_source(driver: Driver):
    """The simulator's true-acceleration getter behind ``driver``, or None for a real rig."""
    from plant_sim.model import TablePlant
    plant = getattr(driver, "plant", None)
    return plant if isinstance(plant, TablePlant) else None


def run_case(controller: Controller, driver: Driver, n_samples: int | None = None,
             record_signals: bool = True, recentre: bool = True) -> RunResult:
    """Run ``controller`` (already loaded) against ``driver`` for n_samples (default: the
    rest of the motion, from the controller's current sample on).

    The driver is opened and enabled here if it is not open yet, and left open.  With
    ``recentre`` and the motion finished, the table is then returned to centre.
    """
    k0 = controller.k
    n = controller.n_samples - k0 if n_samples is None else int(n_samples)
    if not driver.is_open:
        driver.open()
    driver.enable()
    t = np.empty(n)
    d = np.empty(n)
    a = np.empty(n)
    p = np.empty(n)
    u = np.empty(n)
    plant = _truth_source(driver)
    truth = np.empty(n) if plant is not None else None
    names = controller.SIGNALS
    sig = np.empty((n, len(names))) if record_signals else np.empty((0, len(names)))
    desired = controller._desired
    read, step, write = driver.read, controller.step, driver.write
    for k in range(n):
        s = read()
        cmd = step(s.disp_m, s.acc_m_s2, s.dp_pa)
        write(cmd)
        t[k] = s.t_s
        d[k] = s.disp_m
        a[k] = s.acc_m_s2
        p[k] = s.dp_pa
        u[k] = cmd
        if truth is not None:
            truth[k] = plant.table_accel_m_s2
        if record_signals:
            controller.signals_into(sig[k])
    des = np.zeros(n)
    m = max(0, min(n, desired.size - k0))
    des[:m] = desired[k0:k0 + m]
    res = RunResult(t, des, d, a, p, u, sig, names, truth_acc_m_s2=truth)
    if recentre and controller.done and n > 0:
        res.meta["recentre"] = recentre_table(driver, d[-1], 1.0 / driver.rate_hz)
    return res


def recentre_table(driver: Driver, disp_m: float, dt_s: float) -> dict:
    """Return the table to centre from ``disp_m`` (:class:`controller.recentre.Recentre`).

    Returns the start and final displacement [m], and ``settled_s``: the time after the
    motion from which |x| stayed within the tolerance (None if it never did).
    """
    from controller.recentre import recentre_for

    rc = recentre_for(driver, dt_s)
    rc.start(disp_m)
    tol = rc.params.tolerance_m
    settled_k = None
    x = disp_m
    while not rc.done:
        driver.write(rc.step(x))
        x = driver.read().disp_m
        if abs(x) >= tol:
            settled_k = None
        elif settled_k is None:
            settled_k = rc.k
    return {"start_disp_m": float(disp_m), "final_disp_m": float(x),
            "settled_s": None if settled_k is None else settled_k * dt_s,
            "duration_s": rc.n_samples * dt_s, "tolerance_m": tol}
