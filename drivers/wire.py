"""Wire scaling shared by every path that carries rig signals as integers.

The CAN nodes (CiA 404 sensors, CiA 408 valve) carry process values as integers; the
in-process simulated driver pushes its numbers through the very same encode/decode pair, so a
lockstep run in-process and a lockstep run over CAN see bit-identical values (issue: HIL
NRMS equal within 1e-6).

=================  =======  ==========================================  ===============
signal             type     scaling                                     range
=================  =======  ==========================================  ===============
displacement       INT32    1 count = 0.1 um  (1e-7 m)                  +/- 214 m
acceleration       INT32    1 count = 1e-5 m/s^2                        +/- 21 475 m/s^2
Delta-P            INT32    1 count = 1 Pa                              +/- 2147 MPa
spool setpoint     INT16    16384 = 100 % = the rig's valve full scale  -200 % .. +200 %
spool actual       INT16    same as setpoint
=================  =======  ==========================================  ===============

The valve's volts-per-percent comes from the rig description (``valve.full_scale_v`` of
:mod:`drivers.rig`): ``VALVE_FULL_SCALE_V`` is the shipped rig's, and the valve functions take
another rig's full scale as an argument.  The sensor counts are fixed by the CiA 404 nodes'
decimal digits (0x6132), which the CAN master checks against the constants below.
"""

from __future__ import annotations

import math

from drivers.rig import default_rig

DISP_M_PER_COUNT = 1e-7
ACC_M_S2_PER_COUNT = 1e-5
DP_PA_PER_COUNT = 1.0
VALVE_COUNTS_100PCT = 16384
VALVE_FULL_SCALE_V = default_rig().valve.full_scale_v

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1
INT16_MIN, INT16_MAX = -(1 << 15), (1 << 15) - 1


class WireRangeError(ValueError):
    """A value does not fit its wire type."""


def _to_int(value: float, per_count: float, lo: int, hi: int, name: str) -> int:
    if not math.isfinite(value):
        raise WireRangeError(f"{name}: value is not finite ({value})")
    c = round(value / per_count)
    if c < lo or c > hi:
        raise WireRangeError(f"{name}: {value} is outside the wire range")
    return c


def encode_disp(disp_m: float) -> int:
    return _to_int(disp_m, DISP_M_PER_COUNT, INT32_MIN, INT32_MAX, "displacement")


def decode_disp(count: int) -> float:
    return count * DISP_M_PER_COUNT


def encode_acc(acc_m_s2: float) -> int:
    return _to_int(acc_m_s2, ACC_M_S2_PER_COUNT, INT32_MIN, INT32_MAX, "acceleration")


def decode_acc(count: int) -> float:
    return count * ACC_M_S2_PER_COUNT


def encode_dp(dp_pa: float) -> int:
    return _to_int(dp_pa, DP_PA_PER_COUNT, INT32_MIN, INT32_MAX, "delta-P")


def decode_dp(count: int) -> float:
    return count * DP_PA_PER_COUNT


def encode_valve(cmd_v: float, full_scale_v: float = VALVE_FULL_SCALE_V) -> int:
    """Valve command [V] to the INT16 setpoint, saturating at the INT16 range; ``full_scale_v``
    is the command that means 100 % spool (the rig's ``valve.full_scale_v``)."""
    if not math.isfinite(cmd_v):
        raise WireRangeError(f"valve command: value is not finite ({cmd_v})")
    c = round(cmd_v / full_scale_v * VALVE_COUNTS_100PCT)
    return INT16_MAX if c > INT16_MAX else INT16_MIN if c < INT16_MIN else c


def decode_valve(count: int, full_scale_v: float = VALVE_FULL_SCALE_V) -> float:
    return count * full_scale_v / VALVE_COUNTS_100PCT


def roundtrip_sample(disp_m: float, acc_m_s2: float, dp_pa: float) -> tuple[float, float, float]:
    """What the controller reads after the sensor values crossed the wire.

    Same arithmetic as decode(encode(.)) for each channel, written out because the lockstep
    driver calls it once per cycle.  Sensor readings are bounded by their converters' full
    scale, far inside the INT32 ranges, so only finiteness needs checking here.
    """
    cd = round(disp_m / DISP_M_PER_COUNT)
    ca = round(acc_m_s2 / ACC_M_S2_PER_COUNT)
    cp = round(dp_pa / DP_PA_PER_COUNT)
    return cd * DISP_M_PER_COUNT, ca * ACC_M_S2_PER_COUNT, cp * DP_PA_PER_COUNT


def roundtrip_valve(cmd_v: float, full_scale_v: float = VALVE_FULL_SCALE_V) -> float:
    """What the valve applies after the command crossed the wire."""
    return decode_valve(encode_valve(cmd_v, full_scale_v), full_scale_v)
