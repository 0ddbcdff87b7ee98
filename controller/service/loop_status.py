"""What the loop shows of itself without being asked: a seqlocked block in shared memory.

The loop rewrites the block at every state change, after every operator request it applies
and with every telemetry frame; the service (in the loop's process or another) reads it for
``status`` and for the state its command checks need, without a lock and without a message
to the loop.  Slower-changing facts (trips, the driver's health, set-up warnings) come from
the loop's :meth:`~controller.service.loop.ControlLoop.snapshot`.
"""

from __future__ import annotations

import math
from typing import Any

from numba import njit

from controller.service.lifecycle import State
from controller.service.shm import SeqBlock
from controller.service.supervisor import S_STOP, S_VEL

FIELDS: tuple[str, ...] = (
    "state_code", "cycle", "safety_flags", "safety_latched", "velocity_m_s",
    "predicted_stop_m", "hydraulics_off", "have_sample", "t_s", "disp_m", "acc_m_s2", "dp_pa",
    "seq", "valve_cmd_v", "ref_scale", "run_serial", "run_k", "run_n_samples", "run_rows",
    "driver_open")

_STATE_OF_CODE = {s.code: s for s in State}
# _write below stores the fields by position, in this order.
assert FIELDS.index("seq") == 12 and FIELDS.index("driver_open") == 19 and len(FIELDS) == 20


def new_block() -> SeqBlock:
    block = SeqBlock(FIELDS)
    block.values[block.index["state_code"]] = State.IDLE.code
    return block


@njit(cache=True)
def _write(seq, v, state_code, cycle, flags, latched, vel, stop, hyd_off, have, t_s, d, a, p,
           seq_no, u, scale, serial, k, n, rows, drv_open):
    seq[0] += 1
    v[0] = state_code
    v[1] = cycle
    v[2] = flags
    v[3] = latched
    v[4] = vel
    v[5] = stop
    v[6] = hyd_off
    v[7] = have
    if have:
        v[8] = t_s
        v[9] = d
        v[10] = a
        v[11] = p
        v[12] = seq_no
    v[13] = u
    v[14] = scale
    v[15] = serial
    v[16] = k
    v[17] = n
    v[18] = rows
    v[19] = drv_open
    seq[0] += 1


def publish(block: SeqBlock, loop: Any) -> None:
    """Write the loop's current figures (loop thread; compiled, about a microsecond)."""
    sup = loop.supervisor
    s = loop.last_sample
    run = loop.run
    st = sup.kernel_state
    have = s is not None
    t_s, d, a, p, seq_no = (s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.seq) if have else (0.0,) * 5
    if run is not None:
        serial, k, n, rows = run.serial, run.controller.k, run.controller.n_samples, run.rows
    else:
        serial = k = n = rows = 0
    _write(block._seq, block.values, loop.lifecycle.state.code, loop.cycle, sup.flags,
           sup.latched, st[S_VEL], st[S_STOP], loop.hydraulics_off, have, t_s, d, a, p,
           seq_no, loop.last_u, loop.ramp.ref_scale, serial, k, n, rows, loop.driver.is_open)


def state_of(block: SeqBlock) -> State:
    """The lifecycle state as last published (one aligned read: no seqlock needed)."""
    return _STATE_OF_CODE[int(block.field("state_code"))]


def sample_of(fig: dict[str, float]) -> dict[str, float] | None:
    if not fig["have_sample"]:
        return None
    return {"t_s": fig["t_s"], "disp_m": fig["disp_m"], "acc_m_s2": fig["acc_m_s2"],
            "dp_pa": fig["dp_pa"], "seq": int(fig["seq"]) if math.isfinite(fig["seq"]) else None}


def snapshot(loop: Any) -> dict[str, Any]:
    """What ``status`` needs beside the block: the last trips, the driver's health, set-up
    warnings, the driver's open error and the run's identity.  Plain data (it may cross a
    process boundary); taken between cycles or from another thread of the loop's process."""
    sup = loop.supervisor
    run = loop.run
    try:
        health = dict(loop.driver.health())
    except Exception as exc:  # noqa: BLE001 -- a status must answer whatever the driver does
        health = {"error": str(exc)}
    return {"trips": [t.as_dict() for t in sup.trips[-10:]],
            "health": health, "rt_warnings": list(loop.rt_warnings),
            "driver_open_error": loop.driver_open_error, "crashed": loop.crashed,
            "hydraulics_off": loop.hydraulics_off,
            "run": None if run is None else {
                "run_id": run.run_id,
                "recording": str(run.recording.path) if run.recording else None}}


__all__ = ["FIELDS", "new_block", "publish", "snapshot", "state_of", "sample_of"]
