"""Return the table to mid-stroke after a run: a minimum-jerk path and a position loop.

When a motion has been played, the table is seldom at centre: the reference generator of
Eq. 9 and the MRAC's slow outer mode (w0^2 + K_p[0] ~ 1 1/s^2 with the tuned gains) let it
drift back over tens of seconds, and the operator cannot start the next test from there.
:class:`Recentre` brings it back in a fixed time, as a lab controller's "return to zero" does:

* a quintic path r(t) from the displacement x_0 where the motion left the table to 0 over
  ``path_s`` (zero velocity and acceleration at both ends, so the specimen is not excited);
* the command u = K_v r'(t) + K_d (r(t) - x): velocity feedforward through the inverse valve
  velocity gain A_p / k_q and displacement feedback.

It is a plain object with no I/O, stepped like a controller (measurements in, volts out), so
the offline runner and the service's loop can run the same object after the motion
(:func:`recentre_for` builds it for a driver; the loop steps it once per STOPPING cycle).
Parameters: ``controller/params/recentre.toml``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from plant_sim.params import ParamsError, PlantParams, parse_valued_sections, read_toml

RECENTRE_PATH = Path(__file__).with_name("params") / "recentre.toml"


@dataclass(frozen=True, slots=True)
class RecentreParams:
    k_disp_v_m: float
    path_s: float
    settle_s: float
    tolerance_m: float

    @property
    def duration_s(self) -> float:
        return self.path_s + self.settle_s


def load_recentre_params(path: str | Path | None = None) -> RecentreParams:
    p = Path(path) if path is not None else RECENTRE_PATH
    return parse_valued_sections(read_toml(p, ParamsError), {"recentre": RecentreParams},
                                 str(p))["recentre"]


def quintic_path(x0_m: float, t_s: float, duration_s: float) -> tuple[float, float]:
    """(r [m], r' [m/s]) of the minimum-jerk path from x0 to 0 over ``duration_s``."""
    if t_s >= duration_s:
        return 0.0, 0.0
    s = max(t_s, 0.0) / duration_s
    shape = 10.0 * s**3 - 15.0 * s**4 + 6.0 * s**5
    rate = (30.0 * s**2 - 60.0 * s**3 + 30.0 * s**4) / duration_s
    return x0_m * (1.0 - shape), -x0_m * rate


class Recentre:
    """Steps the table back to centre; ``step`` is real-time safe (no allocation)."""

    def __init__(self, plant: PlantParams, dt_s: float, params: RecentreParams | None = None):
        self.params = params or load_recentre_params()
        self.dt_s = float(dt_s)
        self.k_vel_v_per_m_s = plant.hydraulics.piston_area_m2 / plant.valve.flow_gain_m3_s_v
        self.n_samples = int(math.ceil(self.params.duration_s / self.dt_s))
        self.x0_m = 0.0
        self.k = 0

    def start(self, disp_m: float) -> None:
        """Begin a path from the displacement ``disp_m`` the table is at now."""
        self.x0_m = float(disp_m)
        self.k = 0

    @property
    def done(self) -> bool:
        return self.k >= self.n_samples

    def step(self, disp_m: float, acc_m_s2: float = 0.0, dp_pa: float = 0.0) -> float:
        """One sample of the return path: displacement in [m], valve command [V] out."""
        r, rd = quintic_path(self.x0_m, self.k * self.dt_s, self.params.path_s)
        self.k += 1
        return self.k_vel_v_per_m_s * rd + self.params.k_disp_v_m * (r - disp_m)


def recentre_for(driver, dt_s: float, params: RecentreParams | None = None) -> Recentre:
    """A :class:`Recentre` for the rig behind ``driver``: the simulator's plant parameters
    when the driver has them, else the committed rig description (a real rig's valve flow
    gain and piston area)."""
    from plant_sim.params import load_plant_params
    return Recentre(getattr(driver, "params", None) or load_plant_params(), dt_s, params)
