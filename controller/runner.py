"""The one cycle body: read -> step -> write, shared by the campaign and the lockstep service.

:func:`run_case` drives a loaded controller against an opened-or-not driver for the length
of the loaded motion and returns the recorded channels.  The service's lockstep loop runs
the same three calls per cycle, which is what makes a recording equal the campaign's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.base import Controller
from drivers.base import Driver


@dataclass
class RunResult:
    """Channels of one run, one row per sample (SI units; valve command in V)."""

    t_s: np.ndarray
    desired_m_s2: np.ndarray
    disp_m: np.ndarray
    acc_m_s2: np.ndarray
    dp_pa: np.ndarray
    valve_cmd_v: np.ndarray
    signals: np.ndarray
    signal_names: tuple[str, ...]
    meta: dict = field(default_factory=dict)

    def signal(self, name: str) -> np.ndarray:
        return self.signals[:, self.signal_names.index(name)]


def run_case(controller: Controller, driver: Driver, n_samples: int | None = None,
             record_signals: bool = True) -> RunResult:
    """Run ``controller`` (already loaded) against ``driver`` for n_samples (default: the motion).

    The driver is opened and enabled here if it is not open yet, and left open.
    """
    n = controller.n_samples if n_samples is None else int(n_samples)
    if not driver.is_open:
        driver.open()
    driver.enable()
    t = np.empty(n)
    d = np.empty(n)
    a = np.empty(n)
    p = np.empty(n)
    u = np.empty(n)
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
        if record_signals:
            controller.signals_into(sig[k])
    des = np.zeros(n)
    m = min(n, desired.size)
    des[:m] = desired[:m]
    return RunResult(t, des, d, a, p, u, sig, names)
