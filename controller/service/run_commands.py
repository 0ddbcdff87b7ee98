"""The operator commands that prepare runs: ``load``, ``start``, ``get_params``,
``set_params`` (a part of :class:`~controller.service.core.ServiceCore`).

They run on the command worker, one at a time under the core's lock, and do the slow work
there: motions read and checked, controllers built and loaded, drivers made for a new
specimen, recordings created.  The loop then gets a ready object to apply at a cycle
boundary (:class:`~controller.service.mailbox.Swap`, :class:`~controller.service.mailbox.Run`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import structlog

from controller.service.config import CONTROLLER_KINDS
from controller.service.errors import CommandError
from controller.service.lifecycle import IllegalTransition, State, check_command
from controller.service.mailbox import RecordingTicket, Run, Swap
from controller.service.param_ranges import ParamError, apply_changes, params_dict, ranges_dict
from controller.service.prepare import Loaded, MotionRefused, open_recording, safety_limits
from controller.service.recorder import RecordingError
from controller.service.sources import prepare_source, sensor_seed, with_sim_seed
from controller.service.supervisor import Supervisor

log = structlog.get_logger("controller.service")


class RunCommands:
    """Mixed into ServiceCore (uses its config, loop, dispatcher and factories)."""

    def _cmd_load(self, args: dict) -> dict:
        kind = args.get("controller", self.config.controller.kind)
        if kind not in CONTROLLER_KINDS:
            raise CommandError("bad_args", f"controller: unknown kind {kind!r}; choose one of "
                                           f"{', '.join(CONTROLLER_KINDS)}")
        scale = args.get("scale", 1.0)
        # With the sim driver the mass changes the simulated plant; on a rig (can, daq) the
        # specimen is what it is, and mass_kg declares it for the feasibility check, the
        # safety limits and the recording.
        mass = args.get("mass_kg", self.specimen_mass_kg)
        try:
            name, desired, reference, provenance = prepare_source(self.config, self.rig, args,
                                                                  scale, mass, kind)
            seed = sensor_seed(self.config, args)
        except MotionRefused as exc:
            raise CommandError(exc.code, str(exc)) from None
        ctrl = self._new_controller(kind, desired)  # proves the pair loads before anything changes
        new_driver = None
        if self.config.driver.backend == "sim" and (mass != self.specimen_mass_kg
                                                    or seed != self._sim_seed):
            new_driver = self._driver_factory(with_sim_seed(self.config, seed), self.plant_params,
                                              mass)
            self._check_clock(new_driver)
        limits = safety_limits(self.config, self.rig, mass, ctrl.command_limit_v)
        self._post("load", Swap(Supervisor(limits), new_driver))
        if new_driver is not None:
            self.driver = new_driver
        self.specimen_mass_kg = mass
        self._sim_seed = seed
        self.limits = limits
        self.loaded = Loaded(name, kind, desired, scale, mass, provenance, reference, seed)
        log.info("motion_loaded", **self.loaded.summary())
        return {"state": self.state.value, **self.loaded.summary(),
                "duration_s": desired.size * self.dt_s}

    def _cmd_start(self, args: dict) -> dict:
        if self.loaded is None and self.state is State.ARMED:
            raise CommandError("not_loaded", "load a record before start")
        try:
            check_command(self.state, "start")
        except IllegalTransition as exc:
            raise CommandError("illegal_transition", str(exc)) from None
        ld = self.loaded
        ctrl = self._new_controller(ld.kind, ld.desired_acc_m_s2)
        serial = next(self._run_ids)
        run_id = f"run{serial:04d}"
        rec = self._open_recording(ld, ctrl, run_id)
        meta = {"record": ld.name, "controller": ld.kind, "scale": ld.scale,
                "mass_kg": ld.mass_kg, "n_samples": int(ld.desired_acc_m_s2.size),
                "recording": str(rec.path) if rec else None}
        ticket = RecordingTicket(rec.path, serial) if rec is not None else None
        run = Run(run_id, ctrl, np.asarray(ld.desired_acc_m_s2, float), ticket, meta, serial=serial)
        d = self._dispatcher
        d.run_ids[serial] = run_id
        if rec is not None:
            d.recordings[serial] = rec
        self.loop.telemetry.new_run(serial, tuple(ctrl.SIGNALS))
        try:
            self._post("start", run)
        except CommandError:
            d.recordings.pop(serial, None)
            if rec is not None:
                rec.close(end_reason="not_started")
                rec.path.unlink(missing_ok=True)
            raise
        d.heartbeat_fired_for = None
        return {"state": self.state.value, "run_id": run_id, "recording": meta["recording"]}

    def _cmd_get_params(self, args: dict) -> dict:
        return {"controller": self.config.controller.kind,
                "loaded_controller": self.loaded.kind if self.loaded else None,
                "params": params_dict(self._controller_params), "ranges": ranges_dict(),
                "rate_hz": self.config.loop.rate_hz, "safety_limits": self.limits.as_dict()}

    def _cmd_set_params(self, args: dict) -> dict:
        changes = args["params"]
        try:
            new = apply_changes(self._controller_params, changes)
        except ParamError as exc:
            raise CommandError("bad_args", str(exc)) from None
        # Build every kind once with the new values: a combination that breaks a controller
        # (e.g. ku_min above ku_max) is refused here, not at start.
        for kind in CONTROLLER_KINDS:
            try:
                self._controller_factory(kind, self.dt_s, params=new, rig=self.rig)
            except Exception as exc:
                raise CommandError("bad_args", f"params rejected by {kind}: {exc}") from None
        self._controller_params = new
        log.info("params_changed", changes=dict(changes))
        self._dispatcher.publish_event({"event": "params_changed", "changes": dict(changes)})
        return {"state": self.state.value, "params": params_dict(new)}

    def _new_controller(self, kind: str, desired: np.ndarray) -> Any:
        try:
            ctrl = self._controller_factory(kind, self.dt_s, params=self._controller_params,
                                            rig=self.rig)
            ctrl.load(desired)
        except Exception as exc:
            raise CommandError("bad_args", f"controller {kind}: {exc}") from None
        return ctrl

    def _open_recording(self, ld: Loaded, ctrl: Any, run_id: str) -> Any:
        try:
            return open_recording(self.config, ld, tuple(ctrl.SIGNALS), run_id, self.git_revision,
                                  params_dict(self._controller_params), self.limits.as_dict())
        except (RecordingError, OSError) as exc:
            raise CommandError("recording_failed", str(exc)) from None


__all__ = ["RunCommands"]
