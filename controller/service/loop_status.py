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

from controller.service.lifecycle import State
from controller.service.shm import SeqBlock

FIELDS: tuple[str, ...] = (
    "state_code", "cycle", "safety_flags", "safety_latched", "velocity_m_s",
    "predicted_stop_m", "hydraulics_off", "have_sample", "t_s", "disp_m", "acc_m_s2", "dp_pa",
    "seq", "valve_cmd_v", "ref_scale", "run_serial", "run_k", "run_n_samples", "run_rows",
    "driver_open")

_STATE_OF_CODE = {s.code: s for s in State}


def new_block() -> SeqBlock:
    block = SeqBlock(FIELDS)
    block.values[block.index["state_code"]] = State.IDLE.code
    return block


def publish(block: SeqBlock, loop: Any) -> None:
    """Write the loop's current figures (loop thread; a few microseconds, never per cycle)."""
    v = block.begin()
    i = block.index
    sup = loop.supervisor
    s = loop.last_sample
    run = loop.run
    v[i["state_code"]] = loop.lifecycle.state.code
    v[i["cycle"]] = loop.cycle
    v[i["safety_flags"]] = sup.flags
    v[i["safety_latched"]] = sup.latched
    v[i["velocity_m_s"]] = sup.velocity_m_s
    v[i["predicted_stop_m"]] = sup.predicted_stop_m
    v[i["hydraulics_off"]] = loop.hydraulics_off
    v[i["have_sample"]] = s is not None
    if s is not None:
        v[i["t_s"]], v[i["disp_m"]], v[i["acc_m_s2"]], v[i["dp_pa"]], v[i["seq"]] = (
            s.t_s, s.disp_m, s.acc_m_s2, s.dp_pa, s.seq)
    v[i["valve_cmd_v"]] = loop.last_u
    v[i["ref_scale"]] = loop.ramp.ref_scale
    if run is not None:
        v[i["run_serial"]] = run.serial
        v[i["run_k"]] = run.controller.k
        v[i["run_n_samples"]] = run.controller.n_samples
        v[i["run_rows"]] = run.rows
    else:
        v[i["run_serial"]] = 0
    v[i["driver_open"]] = loop.driver.is_open
    block.end()


def state_of(block: SeqBlock) -> State:
    """The lifecycle state as last published (one aligned read: no seqlock needed)."""
    return _STATE_OF_CODE[int(block.values[block.index["state_code"]])]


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
