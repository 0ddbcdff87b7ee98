"""Compiled per-sample kernel shared by every controller (TVC, MRAC, MRAC+TVC).

One numba function, :func:`two_loop_step`, implements Figure 4 of Tsai et al. (2018): an
optional outer MRAC loop (Eqs. 10-23) whose drive u_s feeds the inner TVC (Figure 5,
Eq. 9).  TVC alone is the same kernel with the outer loop switched off; "MRAC alone" is the
same kernel with the inner loop reduced to displacement feedback.  Keeping one kernel means
the campaign, the lockstep service and the live loop cannot compute different things.

The kernel works on two flat float64 arrays so that it allocates nothing per call:
``s`` (state, S_* indices) and ``c`` (constants, C_* indices), both built by
:mod:`controller.controllers`.
"""

from __future__ import annotations

import numba

# -- constants vector ---------------------------------------------------------------------
C_GA00, C_GA01, C_GA10, C_GA11, C_GB0, C_GB1 = 0, 1, 2, 3, 4, 5   # ZOH of Eq. 9 (input K_g u)
C_W0SQ, C_2XW, C_KG = 6, 7, 8
C_KDR, C_KVR, C_KAR, C_KDF, C_KVF, C_KAF = 9, 10, 11, 12, 13, 14
C_VB_A, C_VB_X, C_VB_U = 15, 16, 17                                  # velocity blend (Tustin)
C_AB_A, C_AB_G, C_AB_V = 18, 19, 20                                  # acceleration blend (Tustin)
C_ULIM = 21
C_MRAC = 22
C_AM = 23                                                            # 16 entries, row-major ZOH A_m
C_BM = 39                                                            # 4 entries, ZOH B_m
C_B1, C_B2 = 43, 44                                                  # B_m^T P C^T (Eq. 23)
C_GP1, C_GP2, C_GU, C_SIGMA = 45, 46, 47, 48
C_KP01, C_KP02, C_KU0 = 49, 50, 51
C_KUMIN, C_KUMAX, C_KPMAX1, C_KPMAX2 = 52, 53, 54, 55
C_NA, C_ND, C_NV, C_DZ, C_DT = 56, 57, 58, 59, 60
C_KPF = 61                                                           # Delta-P feedback [V/Pa]
C_KPMIN1, C_KPMIN2 = 62, 63                                          # lower projection bounds on K_p
N_C = 64

# -- state vector -------------------------------------------------------------------------
S_R, S_RD = 0, 1                  # generator state: r_d [m], rdot_d [m/s]
S_XM = 2                          # reference model state, 4 entries
S_VHAT, S_AHAT, S_XPREV, S_APREV = 6, 7, 8, 9
S_KP1, S_KP2, S_KU = 10, 11, 12
S_US, S_U, S_RDD, S_EPS, S_EY1, S_EY2, S_INIT = 13, 14, 15, 16, 17, 18, 19
S_ADES = 20
S_ROUT, S_RDOUT = 21, 22          # r_d, rdot_d the command of this sample used (pre-update)
N_S = 23


@numba.njit(cache=True)
def two_loop_step(s, c, a_des, x, a, dp):
    """One sample of Figure 4.  Returns the valve command [V].

    a_des: desired table acceleration u_m [m/s^2]; x: LVDT displacement [m]; a: accelerometer
    [m/s^2]; dp: load pressure [Pa] (carried for the interface; the paper's TVC has no
    pressure feedback).
    """
    s[S_ADES] = a_des
    # 1. Sensor blend: velocity and acceleration feedback are synthesised from LVDT and
    #    accelerometer with complementary first-order filters (Tustin, direct feedthrough).
    if s[S_INIT] == 0.0:
        s[S_XPREV] = x
        s[S_APREV] = a
        s[S_VHAT] = 0.0
        s[S_AHAT] = a
        s[S_INIT] = 1.0
    v_prev = s[S_VHAT]
    v_hat = c[C_VB_A] * v_prev + c[C_VB_X] * (x - s[S_XPREV]) + c[C_VB_U] * (a + s[S_APREV])
    a_hat = c[C_AB_A] * s[S_AHAT] + c[C_AB_G] * (a - s[S_APREV]) + c[C_AB_V] * (v_hat - v_prev)
    s[S_VHAT] = v_hat
    s[S_AHAT] = a_hat
    s[S_XPREV] = x
    s[S_APREV] = a

    # 2. Outer loop: MRAC, Eqs. 13, 15 and the discretised adaptive law of Eq. 23.
    if c[C_MRAC] != 0.0:
        u_m = a_des
        e1 = s[S_XM] - x                 # e_y = y_m - y_s, Eq. 13, C of Eq. 12
        e2 = s[S_XM + 1] - v_hat
        eps = c[C_B1] * e1 + c[C_B2] * e2  # B^T P C^T e_y
        # Dead-zone: no adaptation on an error the sensors cannot resolve.
        dz = c[C_DZ]
        if eps > dz:
            eps -= dz
        elif eps < -dz:
            eps += dz
        else:
            eps = 0.0
        # Normalised gradient: the rate does not scale with the record's amplitude squared.
        nrm = 1.0 + u_m * u_m * c[C_NA] + x * x * c[C_ND] + v_hat * v_hat * c[C_NV]
        g = eps / nrm
        dt = c[C_DT]
        sig = c[C_SIGMA]
        # Anti-windup: while the valve command sits at its limit the loop is open, and the
        # error says nothing about the gains; adaptation pauses.
        if abs(s[S_U]) < c[C_ULIM]:
            kp1 = s[S_KP1] + dt * (-c[C_GP1] * g * x - sig * (s[S_KP1] - c[C_KP01]))
            kp2 = s[S_KP2] + dt * (-c[C_GP2] * g * v_hat - sig * (s[S_KP2] - c[C_KP02]))
            ku = s[S_KU] + dt * (c[C_GU] * g * u_m - sig * (s[S_KU] - c[C_KU0]))
            # Projection onto the gain box (see controller.controllers.kp_box).
            hi1 = c[C_KPMAX1]
            hi2 = c[C_KPMAX2]
            lo1 = c[C_KPMIN1]
            lo2 = c[C_KPMIN2]
            s[S_KP1] = hi1 if kp1 > hi1 else (lo1 if kp1 < lo1 else kp1)
            s[S_KP2] = hi2 if kp2 > hi2 else (lo2 if kp2 < lo2 else kp2)
            s[S_KU] = c[C_KUMAX] if ku > c[C_KUMAX] else (c[C_KUMIN] if ku < c[C_KUMIN] else ku)
        u_s = -(s[S_KP1] * x + s[S_KP2] * v_hat) + s[S_KU] * u_m    # Eq. 15
        s[S_EPS] = eps
        s[S_EY1] = e1
        s[S_EY2] = e2
        # Reference model, Eq. 11, advanced with u_m held over the sample (ZOH).
        xm0 = s[S_XM]
        xm1 = s[S_XM + 1]
        xm2 = s[S_XM + 2]
        xm3 = s[S_XM + 3]
        for i in range(4):
            r = C_AM + 4 * i
            s[S_XM + i] = (c[r] * xm0 + c[r + 1] * xm1 + c[r + 2] * xm2 + c[r + 3] * xm3
                           + c[C_BM + i] * u_m)
    else:
        u_s = a_des
    s[S_US] = u_s

    # 3. Reference generator, Eq. 9: r_d, rdot_d, rddot_d from the drive u_s.
    r = s[S_R]
    rd = s[S_RD]
    kgu = c[C_KG] * u_s
    rdd = kgu - c[C_2XW] * rd - c[C_W0SQ] * r
    s[S_ROUT] = r
    s[S_RDOUT] = rd
    s[S_R] = c[C_GA00] * r + c[C_GA01] * rd + c[C_GB0] * kgu
    s[S_RD] = c[C_GA10] * r + c[C_GA11] * rd + c[C_GB1] * kgu
    s[S_RDD] = rdd

    # 4. Inner loop: TVC, Figure 5B (feedforward minus feedback), then command saturation.
    u = (c[C_KDR] * r + c[C_KVR] * rd + c[C_KAR] * rdd
         - (c[C_KDF] * x + c[C_KVF] * v_hat + c[C_KAF] * a_hat + c[C_KPF] * dp))
    lim = c[C_ULIM]
    if u > lim:
        u = lim
    elif u < -lim:
        u = -lim
    s[S_U] = u
    return u


#: State indices behind TwoLoopController.SIGNALS, in order.
SIGNAL_INDEX = (S_ROUT, S_RDOUT, S_RDD, S_US, S_U, S_VHAT, S_AHAT, S_KP1, S_KP2, S_KU, S_EY1, S_EY2,
                S_XM, S_XM + 1)


@numba.njit(cache=True)
def copy_signals(s, out):
    """Copy the signals named by SIGNAL_INDEX from state s into out (real-time safe)."""
    for i in range(len(SIGNAL_INDEX)):
        out[i] = s[SIGNAL_INDEX[i]]
