"""Nonlinear servo-hydraulic shaking table with an SDOF specimen (Tsai et al. 2018, Eqs. 1-6).

Pure numerics, no I/O.  The hot path is a numba-compiled RK4 integrator; :class:`TablePlant`
is the stateful handle used by the in-process driver, the HIL plant simulator and the tests.

State vector (SI units), index constants below:

======  ==========================================================
X_Q     valve spool position, in volts of command equivalent (Eq. 1)
XD_Q    its rate [V/s]
D_T     table displacement relative to ground [m]
V_T     table velocity [m/s]
D_S     specimen displacement relative to the table [m]
V_S     specimen velocity relative to the table [m/s]
P_L     load pressure p_1 - p_2 [Pa]
======  ==========================================================

Model, per Eq.:

* Eq. 1, valve: second-order lag (omega_q, zeta_q) behind a transport delay tau; the spool
  stops at +/- ``spool_limit_v``.
* Eqs. 2-3, flow: turbulent orifice flow
  Q_L = k_q x_q sqrt(1 - sign(x_q) p_L / p_s) - K_c p_L, with K_c the null-spool
  flow-pressure coefficient of Table 1 (see params.toml for why both terms are there).
* Eq. 4, chamber: dp_L/dt = 4 beta / V_a (Q_L - A_p v_t - C_tc p_L).
* Eqs. 5-6, mechanics: F_a = A_p p_L on the table, centring spring k to ground, SDOF
  specimen (k_s, c_s) riding on the table.

Integration is fixed-step classical RK4 at ``substeps`` per control period (8 by default).
The command is a zero-order hold over the period and enters through a delay line of
round(tau / h) substeps.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from plant_sim.linear import specimen_stiffness_damping
from plant_sim.params import PlantParams

X_Q, XD_Q, D_T, V_T, D_S, V_S, P_L = range(7)
N_STATE = 7

# Layout of the packed parameter vector handed to the compiled kernels.
(_WQ, _ZQ, _KQ, _XLIM, _PS, _KC, _CTC, _AP, _CP, _MT, _K, _MS, _KS, _CS, _KSCALE, _LINEAR) = range(16)
_N_PARAM = 16


@numba.njit(cache=True, fastmath=False)
def _derivative(x, u, p, dx):
    """Right-hand side of Eqs. 1-6 for a delayed spool command u [V]; writes into dx."""
    wq = p[_WQ]
    dx[X_Q] = x[XD_Q]
    dx[XD_Q] = wq * wq * (u - x[X_Q]) - 2.0 * p[_ZQ] * wq * x[XD_Q]
    xq = x[X_Q]
    pl = x[P_L]
    # Orifice law, Eq. 3: the pressure drop across the metering edge is p_s - sign(x_q) p_L.
    # Written sign-preserving so a transient |p_L| > p_s reverses flow instead of stalling it.
    arg = 1.0 - (pl if xq >= 0.0 else -pl) / p[_PS]
    root = math.sqrt(arg) if arg >= 0.0 else -math.sqrt(-arg)
    if p[_LINEAR] != 0.0:
        root = 1.0  # ablation study only: the orifice linearised about null load pressure
    q_l = p[_KQ] * xq * root - p[_KC] * pl
    dx[P_L] = p[_CP] * (q_l - p[_AP] * x[V_T] - p[_CTC] * pl)
    ks = p[_KS] * p[_KSCALE]
    spring = p[_CS] * x[V_S] + ks * x[D_S]
    a_t = (p[_AP] * pl + spring - p[_K] * x[D_T]) / p[_MT]
    dx[D_T] = x[V_T]
    dx[V_T] = a_t
    dx[D_S] = x[V_S]
    if p[_MS] > 0.0:
        dx[V_S] = -a_t - spring / p[_MS]
    else:
        dx[V_S] = 0.0


@numba.njit(cache=True, fastmath=False)
def _advance(x, p, h, n_sub, u_cmd, delay_buf, head, scratch):
    """Advance ``n_sub`` RK4 substeps of size h with command u_cmd held; returns the new head.

    ``delay_buf`` is a ring buffer of D + 1 substep commands implementing a transport delay
    of D substeps: each substep writes the command at ``head``, advances ``head`` and reads
    the slot there, which was written D substeps earlier (D = 0 reads what it just wrote).
    ``scratch`` is a (5, n) work array, so nothing is allocated per call.
    """
    n = x.shape[0]
    k1 = scratch[0]
    k2 = scratch[1]
    k3 = scratch[2]
    k4 = scratch[3]
    xt = scratch[4]
    nbuf = delay_buf.shape[0]
    xlim = p[_XLIM]
    for _ in range(n_sub):
        delay_buf[head] = u_cmd
        head = (head + 1) % nbuf
        u = delay_buf[head]
        _derivative(x, u, p, k1)
        for i in range(n):
            xt[i] = x[i] + 0.5 * h * k1[i]
        _derivative(xt, u, p, k2)
        for i in range(n):
            xt[i] = x[i] + 0.5 * h * k2[i]
        _derivative(xt, u, p, k3)
        for i in range(n):
            xt[i] = x[i] + h * k3[i]
        _derivative(xt, u, p, k4)
        for i in range(n):
            x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        # Spool end stop: the spool cannot travel past 100 %; it stops there.
        if x[X_Q] > xlim:
            x[X_Q] = xlim
            if x[XD_Q] > 0.0:
                x[XD_Q] = 0.0
        elif x[X_Q] < -xlim:
            x[X_Q] = -xlim
            if x[XD_Q] < 0.0:
                x[XD_Q] = 0.0
    return head


@numba.njit(cache=True)
def _table_accel(x, p):
    """Absolute table acceleration [m/s^2] in state x (row 2 of Eq. 8 plus the actuator force)."""
    ks = p[_KS] * p[_KSCALE]
    return (p[_AP] * x[P_L] + p[_CS] * x[V_S] + ks * x[D_S] - p[_K] * x[D_T]) / p[_MT]


@numba.njit(cache=True)
def _sense(x, p, noise, chain, out):
    """Sensor chain for LVDT, accelerometer and Delta-P; writes SI readings into ``out``.

    ``chain`` is [v_per_si x3, lsb_v, code_min, code_max]: transducer scaling to volts, white
    noise, saturation at the converter's code range (+/- full scale) and rounding to the LSB.
    """
    truth0 = x[D_T]
    truth1 = _table_accel(x, p)
    truth2 = x[P_L]
    lsb = chain[3]
    for i in range(3):
        t = truth0 if i == 0 else (truth1 if i == 1 else truth2)
        volts = (t + noise[i]) * chain[i]
        code = np.floor(volts / lsb + 0.5)
        if code > chain[5]:
            code = chain[5]
        elif code < chain[4]:
            code = chain[4]
        out[i] = code * lsb / chain[i]


@numba.njit(cache=True)
def _advance_sense(x, p, h, n_sub, u_cmd, delay_buf, head, scratch, noise, chain, out):
    """_advance then _sense in one compiled call (one dispatch per lockstep cycle)."""
    head = _advance(x, p, h, n_sub, u_cmd, delay_buf, head, scratch)
    _sense(x, p, noise, chain, out)
    return head


def pack_params(params: PlantParams, specimen_mass_kg: float) -> np.ndarray:
    """The packed parameter vector for the compiled kernels."""
    h, v, t, s = params.hydraulics, params.valve, params.table, params.specimen
    if specimen_mass_kg < 0 or not math.isfinite(specimen_mass_kg):
        raise ValueError(f"specimen mass must be >= 0 kg, got {specimen_mass_kg}")
    k_s, c_s = specimen_stiffness_damping(specimen_mass_kg, s.natural_freq_hz, s.damping_ratio)
    p = np.zeros(_N_PARAM)
    p[_WQ] = v.natural_freq_rad_s
    p[_ZQ] = v.damping_ratio
    p[_KQ] = v.flow_gain_m3_s_v
    p[_XLIM] = v.spool_limit_v
    p[_PS] = h.supply_pressure_pa
    p[_KC] = h.null_flow_pressure_m3_s_pa
    p[_CTC] = h.leakage_m3_s_pa
    p[_AP] = h.piston_area_m2
    p[_CP] = 4.0 * h.bulk_modulus_pa / h.chamber_volume_m3
    p[_MT] = t.mass_kg
    p[_K] = t.centring_stiffness_n_m
    p[_MS] = specimen_mass_kg
    p[_KS] = k_s
    p[_CS] = c_s
    p[_KSCALE] = 1.0
    p[_LINEAR] = float(params.simulation.linear_orifice)
    return p


def derivative(x: np.ndarray, u_v: float, packed: np.ndarray) -> np.ndarray:
    """State derivative for an already-delayed spool command (for solve_ivp references)."""
    dx = np.empty(N_STATE)
    _derivative(np.asarray(x, dtype=float), float(u_v), packed, dx)
    return dx


class SensorChain:
    """Scaling of one sensor channel: transducer range onto the +/-10 V converter, ADC step
    and code range.  The conversion itself (noise, saturation, rounding) is the compiled
    :func:`_sense`, which reads these numbers through ``TablePlant._chain``.
    """

    __slots__ = ("range_si", "v_per_si", "lsb_v", "full_scale_v", "code_max", "code_min")

    def __init__(self, range_si: float, full_scale_v: float, adc_bits: int):
        self.range_si = range_si
        self.full_scale_v = full_scale_v
        self.v_per_si = full_scale_v / range_si
        self.lsb_v = 2.0 * full_scale_v / (1 << adc_bits)
        self.code_max = (1 << (adc_bits - 1)) - 1
        self.code_min = -(1 << (adc_bits - 1))

    @property
    def lsb_si(self) -> float:
        return self.lsb_v / self.v_per_si


class TablePlant:
    """Stateful simulated table: ``advance(u)`` one control period, ``sample()`` the sensors.

    Deterministic for a given seed: the sensor noise comes from one PCG64 stream drawn in a
    fixed order (LVDT, accelerometer, Delta-P) once per ``sample()``.

    Real-time safe after construction: ``advance`` and ``sample`` allocate nothing on the
    Python heap except the returned tuple.
    """

    _NOISE_BLOCK = 4096

    def __init__(self, params: PlantParams, specimen_mass_kg: float = 0.0,
                 control_rate_hz: float = 1000.0, seed: int = 0, substeps: int | None = None):
        if not (control_rate_hz > 0 and math.isfinite(control_rate_hz)):
            raise ValueError(f"control rate must be > 0 Hz, got {control_rate_hz}")
        self.params = params
        self.specimen_mass_kg = float(specimen_mass_kg)
        self.dt_s = 1.0 / control_rate_hz
        self.substeps = int(substeps or params.simulation.substeps)
        if self.substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.h_s = self.dt_s / self.substeps
        self._p = pack_params(params, specimen_mass_kg)
        delay_steps = int(round(params.valve.delay_s / self.h_s))
        self.delay_substeps = delay_steps
        self._delay = np.zeros(delay_steps + 1)
        sn = params.sensors
        self.lvdt = SensorChain(sn.lvdt_range_m, sn.full_scale_v, sn.adc_bits)
        self.accel = SensorChain(sn.accel_range_m_s2, sn.full_scale_v, sn.adc_bits)
        self.dp = SensorChain(sn.dp_range_pa, sn.full_scale_v, sn.adc_bits)
        self._noise_rms = np.array([sn.lvdt_noise_m, sn.accel_noise_m_s2, sn.dp_noise_pa])
        self._chain = np.array([self.lvdt.v_per_si, self.accel.v_per_si, self.dp.v_per_si,
                                self.lvdt.lsb_v, self.lvdt.code_min, self.lvdt.code_max], dtype=float)
        self._scratch = np.zeros((5, N_STATE))
        self._out = np.zeros(3)
        self.seed = seed
        self.reset()

    # -- lifecycle -----------------------------------------------------------------------
    def reset(self) -> None:
        """Table at rest at mid-stroke, zero pressure, delay line empty, noise stream restarted."""
        self.x = np.zeros(N_STATE)
        self._delay[:] = 0.0
        self._head = 0
        self.t_s = 0.0
        self.n_steps = 0
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._noise = np.empty((0, 3))
        self._noise_i = 0
        self._p[_KSCALE] = 1.0

    # -- stepping ------------------------------------------------------------------------
    def advance(self, valve_cmd_v: float) -> None:
        """Integrate one control period with ``valve_cmd_v`` held (it reaches the spool after tau)."""
        u = float(valve_cmd_v)
        if not math.isfinite(u):
            raise ValueError("valve command is not finite")
        self._head = _advance(self.x, self._p, self.h_s, self.substeps, u, self._delay, self._head,
                              self._scratch)
        self.n_steps += 1
        self.t_s = self.n_steps * self.dt_s

    def advance_and_sample(self, valve_cmd_v: float) -> tuple[float, float, float]:
        """``advance(valve_cmd_v)`` then ``sample()`` in one compiled call (the lockstep SYNC)."""
        u = float(valve_cmd_v)
        if not math.isfinite(u):
            raise ValueError("valve command is not finite")
        self._head = _advance_sense(self.x, self._p, self.h_s, self.substeps, u, self._delay,
                                    self._head, self._scratch, self._next_noise(), self._chain,
                                    self._out)
        self.n_steps += 1
        self.t_s = self.n_steps * self.dt_s
        d, a, p = self._out.tolist()
        return d, a, p

    def _next_noise(self) -> np.ndarray:
        if self._noise_i >= self._noise.shape[0]:
            self._noise = self._rng.standard_normal((self._NOISE_BLOCK, 3)) * self._noise_rms
            self._noise_i = 0
        row = self._noise[self._noise_i]
        self._noise_i += 1
        return row

    def sample(self) -> tuple[float, float, float]:
        """(displacement m, acceleration m/s^2, Delta-P Pa) as the converters read them.

        Each call draws the next noise triple, so sampling twice at one instant gives two
        independent noisy readings, as a real converter would.
        """
        _sense(self.x, self._p, self._next_noise(), self._chain, self._out)
        d, a, p = self._out.tolist()
        return d, a, p

    # -- truth and faults ----------------------------------------------------------------
    @property
    def table_accel_m_s2(self) -> float:
        """True absolute table acceleration (no sensor chain)."""
        return float(_table_accel(self.x, self._p))

    @property
    def actuator_force_n(self) -> float:
        return float(self.params.hydraulics.piston_area_m2 * self.x[P_L])

    def set_specimen_stiffness_scale(self, factor: float) -> None:
        """Scale the specimen stiffness (damage injection: 0.5 halves k_s mid-run)."""
        if not (0.0 <= factor and math.isfinite(factor)):
            raise ValueError(f"stiffness scale must be >= 0, got {factor}")
        self._p[_KSCALE] = float(factor)

    @property
    def packed_params(self) -> np.ndarray:
        return self._p.copy()

    # -- hydraulic supply ----------------------------------------------------------------
    #: Supply pressure of an unloaded power unit [Pa] (chosen): with the pump unloaded, or the
    #: supply dumped to tank, the P-line sits at the unloading valve's pressure drop above the
    #: return line -- 0.3-0.7 MPa at rated flow for the usual unloading and dump valves.  0.5 MPa
    #: is 2.4 % of the rated supply; the actuator's force falls from p_s A_p to 5.5 kN.
    UNLOADED_SUPPLY_PA = 0.5e6

    def set_supply_pressure(self, supply_pa: float) -> None:
        """Run the plant from a supply at ``supply_pa`` instead of the rated ``p_s``.

        The orifice law of Eq. 3 is Q = C_d w x sqrt((p_s - sign(x) p_L) / rho).  Table 1's
        flow gain k_q is its no-load gain at the rated supply p_r, so at another supply
        p_s the same law reads Q = k_q sqrt(p_s / p_r) x sqrt(1 - sign(x) p_L / p_s): the
        packed p_s and k_q change together and the compiled derivative needs no change.
        The normalised form divides by p_s, so ``supply_pa`` must be > 0; an unloaded supply
        is not at zero but at :attr:`UNLOADED_SUPPLY_PA`.  The model keeps the symmetric-valve
        relation p_1 + p_2 = p_s and does not represent cavitation.  Writes two floats, so it is real-time
        safe between two ``advance`` calls.
        """
        ps = float(supply_pa)
        if not (ps > 0.0 and math.isfinite(ps)):
            raise ValueError(f"supply pressure must be a finite value > 0 Pa, got {supply_pa}")
        rated = self.params.hydraulics.supply_pressure_pa
        self._p[_PS] = ps
        self._p[_KQ] = self.params.valve.flow_gain_m3_s_v * math.sqrt(ps / rated)

    def set_hydraulics(self, on: bool) -> None:
        """Hydraulic power on (rated supply) or off (unloaded supply, :attr:`UNLOADED_SUPPLY_PA`)."""
        self.set_supply_pressure(self.params.hydraulics.supply_pressure_pa if on
                                 else self.UNLOADED_SUPPLY_PA)

    @property
    def supply_pressure_pa(self) -> float:
        """The supply pressure the plant runs from now [Pa]."""
        return float(self._p[_PS])
