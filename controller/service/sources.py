"""What a ``load`` plays, and with which sensor-noise seed.

A ``load`` names exactly one source: a ``record`` (manifest name or file), a scripted
``desired_acc_m_s2``, a ``drive`` file, or a ``characterise`` request (band-limited noise).
Every source is checked for feasibility before anything changes (the rig's stroke, velocity
and force, :mod:`controller.motion.feasibility`; ``[controller] check_feasibility``): a
record after preparation, a drive file's drive (as played, at the load's scale), and the
noise (:mod:`controller.service.characterise`).

``seed`` sets the simulator's sensor-noise seed for the runs of the load, so that every run
of an iterative method can draw fresh noise; the service cannot set the noise of a real rig
(nor of a plant simulator behind CAN), and a ``load`` on ``can`` or ``daq`` that gives one is
refused.

Off the real-time path (command worker).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

from controller.service.config import ServiceConfig
from controller.service.prepare import MotionRefused, check_signal_feasible, prepare_motion

#: The arguments that name what a load plays; exactly one is given.
SOURCES = ("record", "desired_acc_m_s2", "drive", "characterise")


def prepare_source(config: ServiceConfig, rig: Any, args: Mapping[str, Any], scale: float,
                   mass_kg: float, kind: str
                   ) -> tuple[str, np.ndarray, np.ndarray | None, dict]:
    """(name, what the controller plays, the test's reference or None, provenance), the
    provenance's ``run_kind`` naming the source; MotionRefused naming the problem."""
    given = [k for k in SOURCES if k in args]
    if len(given) != 1:
        raise MotionRefused("bad_args", "give exactly one of record (manifest name or file), "
                                        "desired_acc_m_s2, drive or characterise")
    source = given[0]
    reference = None
    if source == "drive":
        from controller.service.drives import prepare_drive

        name, played, reference, prov = prepare_drive(config, args, scale, mass_kg, kind)
        check_signal_feasible(config, rig, name, played, scale, mass_kg,
                              f"drive {args['drive']!r}: ")
    elif source == "characterise":
        from controller.service.characterise import prepare_characterisation

        name, played, prov = prepare_characterisation(config, rig, args, scale, mass_kg)
    else:
        name, played, prov = prepare_motion(config, rig, args, scale, mass_kg)
    prov.setdefault("run_kind", "array" if source == "desired_acc_m_s2" else source)
    return name, played, reference, prov


def sensor_seed(config: ServiceConfig, args: Mapping[str, Any]) -> int | None:
    """The simulator's sensor-noise seed for this load (its ``seed``, else ``[driver.sim]
    seed``); None on a real rig, where a ``seed`` is refused."""
    if config.driver.backend != "sim":
        if "seed" in args:
            raise MotionRefused("bad_args", f"seed: a sensor-noise seed is the in-process "
                                            f"simulator's ([driver] backend sim); this service "
                                            f"drives {config.driver.backend}, whose sensor noise "
                                            f"it does not set")
        return None
    return int(args.get("seed", config.driver.sim.seed))


def with_sim_seed(config: ServiceConfig, seed: int | None) -> ServiceConfig:
    """``config`` with ``[driver.sim] seed`` = ``seed`` (what the driver factory builds from)."""
    if seed is None or seed == config.driver.sim.seed:
        return config
    sim = dataclasses.replace(config.driver.sim, seed=seed)
    return dataclasses.replace(config, driver=dataclasses.replace(config.driver, sim=sim))


__all__ = ["SOURCES", "prepare_source", "sensor_seed", "with_sim_seed"]
