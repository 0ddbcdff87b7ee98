"""What the operator sees: the ``status`` snapshot, telemetry and events, as plain data.

The loop speaks in its own terms (a telemetry tuple, events with the loop's ``cycle``, trips
with the supervisor's ``cycle``); this module turns them into the operator protocol's maps:

* every number is finite or nil: NaN and infinities become ``None`` (JSON ``null``), so
  telemetry, replies and the JSON log lines are valid JSON for any console;
* the three counters keep three names: ``loop_cycle`` (cycles of the control loop since the
  service started: telemetry, events), ``supervisor_cycle`` (checks of the supervisor since it
  was built at start-up or the last ``load``: trips) and ``cycle`` (the recording's channel,
  cycles since the start of the run).

Pure apart from reading the core's attributes and the loop's shared figures; off the
real-time path (dispatcher and operator threads).
"""

from __future__ import annotations

import math
import os
from typing import Any

from controller.service.supervisor import cause_names


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (maps, lists and tuples walked)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if hasattr(obj, "dtype") and getattr(obj, "ndim", 1) == 0:      # numpy scalar
        return finite(obj.item())
    return obj


def trip_view(trip: Any) -> Any:
    if isinstance(trip, dict) and "cycle" in trip:
        trip = dict(trip)
        trip["supervisor_cycle"] = trip.pop("cycle")
    return trip


def event_view(ev: dict) -> dict:
    """An event of the loop as the operator protocol names it."""
    out = dict(ev)
    if "cycle" in out:
        # A safety_trip carries its trip's fields: there the cycle is the supervisor's.
        name = "supervisor_cycle" if out.get("event") == "safety_trip" else "loop_cycle"
        out[name] = out.pop("cycle")
    if isinstance(out.get("trips"), list):
        out["trips"] = [trip_view(t) for t in out["trips"]]
    return finite(out)


def telemetry_view(message: dict) -> dict:
    """A telemetry frame's message (``TelemetryFrame.to_message``, already in the protocol's
    names) with every non-finite number as None."""
    return finite(message)


def console_block(core: Any, health: dict, hydraulics_off: bool) -> dict[str, Any]:
    """What a live operator display needs beside the snapshot: the valve mode, the
    hydraulics, every limit with its value (a load may change them, so they are read here,
    not from the config), the table's ratings that the feasibility check uses (the rig
    file's), and where the records, the recordings, the rig file and the plant parameters
    are on this host."""
    from pathlib import Path

    lim = core.limits
    cfg = core.config
    t = core.rig.table
    return {
        "valve_mode": health.get("mode"),
        # output: the hydraulics output as the driver last drove it ("on"/"off");
        # off_output: the loop raised hydraulics-off (an interlock), until a reset.
        "hydraulics": {"output": health.get("hydraulics", "unknown"),
                       "off_output": hydraulics_off},
        "limits": {"stroke_m": lim.stroke_m, "stop_within_m": lim.stop_within_m,
                   "velocity_limit_m_s": lim.velocity_limit_m_s,
                   "accel_limit_m_s2": lim.accel_limit_m_s2,
                   "force_limit_n": lim.force_limit_n, "piston_area_m2": lim.piston_area_m2,
                   "command_limit_v": lim.valve_saturation_v / cfg.safety.valve_saturation_frac,
                   "valve_saturation_v": lim.valve_saturation_v,
                   "tracking_rms_m_s2": lim.tracking_rms_m_s2,
                   "max_consecutive_overruns": cfg.loop.max_consecutive_overruns},
        "ratings": {"stroke_m": t.stroke_m, "velocity_limit_m_s": t.velocity_limit_m_s,
                    "force_limit_n": t.force_limit_n},
        "paths": {"records_dir": cfg.controller.records_dir,
                  "recording_dir": str(Path(cfg.recording.dir).resolve()),
                  "plant_params_path": cfg.plant.params_path,
                  "rig_path": str(Path(core.rig.origin).resolve()),
                  "check_feasibility": cfg.controller.check_feasibility},
    }


def status_view(core: Any) -> dict[str, Any]:
    """The ``status`` snapshot: state, loaded motion, run progress, timing, safety, the
    console block (valve mode, hydraulics, limits, ratings, paths) and start-up problems.

    The loop's figures come from its shared block and timing rings; trips, health and
    warnings from its snapshot (:mod:`controller.service.loop_status`), in either isolation."""
    from controller.service.loop_status import sample_of, state_of

    lp = core.loop
    fig = lp.status_block.read()
    slow = lp.snapshot()
    hyd_off = bool(fig["hydraulics_off"])
    out: dict[str, Any] = {
        "state": state_of(lp.status_block).value, "uptime_s": core.uptime_s(),
        "rate_hz": core.config.loop.rate_hz, "clock": core.config.loop.clock,
        "isolation": core.isolation, "loop_pid": getattr(lp, "pid", None) or os.getpid(),
        "loop_alive": lp.alive, "loop_crashed": lp.crashed,
        "loaded": core.loaded.summary() if core.loaded else None,
        "run": None, "last_run": core.last_run,
        "timing": lp.timing.summary(), "rt_warnings": list(slow["rt_warnings"]),
        "safety": {"flags": cause_names(int(fig["safety_flags"])),
                   "latched": cause_names(int(fig["safety_latched"])),
                   "hydraulics_off": hyd_off,
                   "trips": [trip_view(t) for t in slow["trips"]],
                   "velocity_m_s": fig["velocity_m_s"], "predicted_stop_m": fig["predicted_stop_m"]},
        "sample": sample_of(fig),
        "valve_cmd_v": fig["valve_cmd_v"], "ref_scale": fig["ref_scale"],
        "heartbeat_timeout_s": core.config.operator.heartbeat_timeout_s,
        "specimen_mass_kg": core.specimen_mass_kg,
    }
    health = dict(slow["health"])
    if slow["driver_open_error"]:
        health["open_error"] = slow["driver_open_error"]
    out["driver"] = health
    out.update(console_block(core, health, hyd_off))
    out["problems"] = core.problems(slow)
    run = slow["run"]
    if run is not None and fig["run_serial"]:
        k, n = int(fig["run_k"]), int(fig["run_n_samples"])
        out["run"] = {"run_id": run["run_id"], "k": k, "n_samples": n, "rows": int(fig["run_rows"]),
                      "recording": run["recording"], "progress": k / max(1, n)}
    return finite(out)


__all__ = ["finite", "event_view", "telemetry_view", "status_view", "trip_view"]
