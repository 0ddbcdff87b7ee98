"""Linear models of the table: the corrected Eq. 8 and the linearised full plant.

Pure functions, no state.  The MRAC reference model (controller.mrac) is built from
:func:`table_state_space`; the tests check the nonlinear model of :mod:`plant_sim.model`
against :func:`linearised_plant`.
"""

from __future__ import annotations

import numpy as np

from plant_sim.params import PlantParams


def specimen_stiffness_damping(mass_kg: float, freq_hz: float, damping_ratio: float) -> tuple[float, float]:
    """k_s [N/m] and c_s [N s/m] of an SDOF specimen with the given mass, frequency and damping
    (both zero for a massless specimen, i.e. the bare table)."""
    w = 2.0 * np.pi * freq_hz
    return mass_kg * w * w, 2.0 * damping_ratio * mass_kg * w


def table_state_space(m_t: float, m_s: float, k: float, k_s: float, c_s: float,
                      c: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """State space of table + SDOF specimen, Eqs. 5-8 derived afresh (ERRATA.md).

    State x = [d_t, v_t, d_s, v_s] (table displacement relative to ground, table velocity,
    specimen displacement relative to the table, its velocity); input F_a [N].  From Eq. 6,
    m_t a_t = F_a + c_s v_s + k_s d_s - k d_t - c v_t, and from Eq. 5
    a_s = -a_t - (c_s v_s + k_s d_s) / m_s.  The printed Eq. 8 swaps the c_s and k_s columns of
    row 4; this derivation does not.  ``c`` is an optional ground-referenced damper (zero in
    the paper), used to make the MRAC reference model Hurwitz.

    With m_s = 0 the specimen rows decouple (k_s = c_s = 0 is required) and are set to a unit
    decay so the matrix stays well defined.
    """
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 0] = -k / m_t
    A[1, 1] = -c / m_t
    A[1, 2] = k_s / m_t
    A[1, 3] = c_s / m_t
    B = np.array([0.0, 1.0 / m_t, 0.0, -1.0 / m_t])
    if m_s > 0.0:
        ratio = (m_t + m_s) / (m_t * m_s)
        A[3, 0] = k / m_t
        A[3, 1] = c / m_t
        A[3, 2] = -k_s * ratio
        A[3, 3] = -c_s * ratio
    else:
        if k_s or c_s:
            raise ValueError("a massless specimen cannot have stiffness or damping")
        A[3, 2] = -1.0
        A[3, 3] = -2.0
        B[3] = 0.0
    return A, B


def linearised_plant(params: PlantParams, specimen_mass_kg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linearisation of the full plant about rest (x_q = 0, p_L = 0), without the delay.

    State [x_q, dx_q/dt, d_t, v_t, d_s, v_s, p_L]; input valve command u [V]; outputs
    [d_t, a_t, p_L].  At null spool the orifice law of Eq. 3 has zero pressure sensitivity, so
    the flow is Q_L = k_q x_q - K_c p_L with Table 1's K_c (Eq. 2), and Eq. 4 gives
    dp_L/dt = 4 beta / V_a (Q_L - A_p v_t - C_tc p_L).
    """
    h, v, t, s = params.hydraulics, params.valve, params.table, params.specimen
    k_s, c_s = specimen_stiffness_damping(specimen_mass_kg, s.natural_freq_hz, s.damping_ratio)
    Am, Bm = table_state_space(t.mass_kg, specimen_mass_kg, t.centring_stiffness_n_m, k_s, c_s)
    c_p = 4.0 * h.bulk_modulus_pa / h.chamber_volume_m3
    A = np.zeros((7, 7))
    A[0, 1] = 1.0
    A[1, 0] = -v.natural_freq_rad_s**2
    A[1, 1] = -2.0 * v.damping_ratio * v.natural_freq_rad_s
    A[2:6, 2:6] = Am
    A[2:6, 6] = Bm * h.piston_area_m2
    A[6, 0] = c_p * v.flow_gain_m3_s_v
    A[6, 3] = -c_p * h.piston_area_m2
    A[6, 6] = -c_p * (h.null_flow_pressure_m3_s_pa + h.leakage_m3_s_pa)
    B = np.zeros(7)
    B[1] = v.natural_freq_rad_s**2
    C = np.zeros((3, 7))
    C[0, 2] = 1.0
    C[1, :] = A[3, :]
    C[2, 6] = 1.0
    return A, B, C
