"""A ``load`` of a drive file: the controller plays the drive, the test is judged against its
desired reference.

A drive file (:mod:`controller.accuracy.drivefile`, written by ``shaketable iterate`` or
``identify``) is read under the same rules as a record file (a regular file under the records
directory, at most ``[controller] max_record_bytes``; :func:`prepare.checked_record_file`)
and refused with one line naming the problem when it does not fit this service: not a drive
file, another loop rate, drive and desired of different lengths, another rig, another
specimen mass or another controller than the ``load`` names.

Rig identity: ``sim:committed`` for the simulator on the committed plant (the name the offline
tools write), ``sim:<plant file stem>`` for another plant file, ``<backend>:<rig file>`` on a
real table, so a drive iterated offline never drives a real rig.

Off the real-time path (command worker).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from controller.service.config import ServiceConfig
from controller.service.prepare import MotionRefused, checked_record_file, records_root


def service_rig_id(config: ServiceConfig) -> str:
    """The rig name a drive file's provenance must carry to run on this service."""
    backend = config.driver.backend
    if backend == "sim":
        path = config.plant.params_path
        return f"sim:{Path(path).stem}" if path else "sim:committed"
    from drivers.rig import resolve_rig_path
    return f"{backend}:{resolve_rig_path(config.rig.path, config.origin)}"


def prepare_drive(config: ServiceConfig, args: Mapping[str, Any], scale: float, mass_kg: float,
                  kind: str) -> tuple[str, np.ndarray, np.ndarray, dict]:
    """(name, drive, desired reference, provenance) of a ``load`` with ``drive``, both scaled
    by ``scale``; MotionRefused (bad_args) naming the problem otherwise."""
    from controller.accuracy.drivefile import DriveFileError, load_drive

    spec = args["drive"]
    path = checked_record_file(spec, records_root(config), config.controller.max_record_bytes)
    try:
        df = load_drive(path, rate_hz=config.loop.rate_hz)
    except DriveFileError as exc:
        raise MotionRefused("bad_args", f"drive {spec!r}: {str(exc).split(': ', 1)[-1]}") from None
    prov = dict(df.provenance)
    rig = service_rig_id(config)
    if prov.get("rig") != rig:
        raise MotionRefused("bad_args", f"drive {spec!r}: made on rig {prov.get('rig')!r}, this "
                                        f"service drives {rig!r}")
    have_mass = prov.get("specimen_mass_kg")
    if have_mass is None:
        raise MotionRefused("bad_args", f"drive {spec!r}: its provenance names no specimen mass")
    if not math.isclose(float(have_mass), mass_kg, abs_tol=0.5):
        raise MotionRefused("bad_args", f"drive {spec!r}: made with a {float(have_mass or 0):g} kg specimen, "
                                        f"this load declares {mass_kg:g} kg")
    if prov.get("controller", kind) != kind:
        raise MotionRefused("bad_args", f"drive {spec!r}: made for controller "
                                        f"{prov['controller']!r}, this load uses {kind!r}")
    if df.drive_m_s2.size < 2:
        raise MotionRefused("bad_args", f"drive {spec!r}: holds {df.drive_m_s2.size} samples")
    name = str(prov.get("record") or Path(spec).stem)
    prov.update(source="drive", drive_file=str(path), scale=scale, rate_hz=config.loop.rate_hz)
    return name, df.drive_m_s2 * scale, df.desired_m_s2 * scale, prov


__all__ = ["prepare_drive", "service_rig_id"]
