"""What the service prepares off the loop: the driver, controllers and the motion of a ``load``.

Everything here runs on the command worker (never the operator thread, never the loop):
reading a record file is slow and, for a hostile path, dangerous, so a ``load`` reads only

* a manifest or synthetic name, or
* a regular file under the records directory (``[controller] records_dir``, else the motion
  module's default), of at most ``[controller] max_record_bytes``.

Devices (``/dev/zero``), FIFOs, sockets, symlinks that lead out of the directory and paths
outside it are refused before anything is opened, with one message that does not say whether
such a path exists.  Errors about a file's content never quote the content.

Off the real-time path throughout.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import re
import stat
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from controller.service.config import ConfigError, ServiceConfig, to_dict

READER_ARGS = ("units", "dt_s", "column", "time_column")


class MotionRefused(ValueError):
    """A ``load`` cannot use this motion; ``code`` is ``bad_args`` or ``infeasible``."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclasses.dataclass(frozen=True)
class Loaded:
    """What a successful ``load`` left ready to start."""

    name: str
    kind: str
    desired_acc_m_s2: np.ndarray
    scale: float
    mass_kg: float
    provenance: dict
    #: The test's desired acceleration when ``desired_acc_m_s2`` is a drive (drive file),
    #: else None: the recording keeps it, and the report judges the run against it.
    reference_acc_m_s2: np.ndarray | None = None
    #: The simulator's sensor-noise seed for the runs of this load (sim backend), else None.
    seed: int | None = None

    def summary(self) -> dict[str, Any]:
        n = int(self.desired_acc_m_s2.size)
        return {"record": self.name, "controller": self.kind, "scale": self.scale,
                "mass_kg": self.mass_kg, "n_samples": n,
                "peak_acc_m_s2": float(np.max(np.abs(self.desired_acc_m_s2)))}


def load_service_rig(config: ServiceConfig) -> Any:
    """The rig description ``[rig] path`` names (drivers/rig.toml if empty); a bad file is a
    ConfigError on ``rig.path``."""
    from drivers.rig import RigError, load_rig, resolve_rig_path

    try:
        return load_rig(resolve_rig_path(config.rig.path, config.origin))
    except RigError as exc:
        raise ConfigError("rig.path", str(exc)) from None


def build_driver(config: ServiceConfig, plant_params: Any, specimen_mass_kg: float,
                 rig: Any = None) -> Any:
    """The configured driver (not opened), scaled by the rig description (``rig``, else the
    one the config names).  Backend options are checked against the driver's constructor so
    an unknown key is a ConfigError naming it."""
    from drivers import get_driver_class

    backend = config.driver.backend
    cls = get_driver_class(backend)
    rate = config.loop.rate_hz
    rig = rig or load_service_rig(config)
    if backend == "sim":
        sim = config.driver.sim
        return cls(rate_hz=rate, specimen_mass_kg=specimen_mass_kg, seed=sim.seed,
                   params=plant_params, hold_setpoint_v=sim.hold_setpoint_v, rig=rig)
    options = dict(getattr(config.driver, backend))
    params = inspect.signature(cls).parameters
    if "rig" in options:
        raise ConfigError(f"driver.{backend}.rig", "the rig file is named in [rig] path")
    takes_any = any(p.kind is p.VAR_KEYWORD for p in params.values())
    if not takes_any:
        for k in options:
            if k not in params or k == "self":
                raise ConfigError(f"driver.{backend}.{k}", f"unknown option for {cls.__name__} "
                                  f"(accepted: {', '.join(n for n in params if n != 'rate_hz')})")
    if "rate_hz" in params or takes_any:
        options.setdefault("rate_hz", rate)
    if "rig" in params or takes_any:
        options["rig"] = rig
    return cls(**options)


def default_controller_factory(kind: str, dt_s: float, *, params: Any = None,
                               rig: Any = None) -> Any:
    from controller.api import build_controller

    return build_controller(kind, dt_s, params=params, rig=rig)


# -- record files -------------------------------------------------------------------------
def records_root(config: ServiceConfig) -> Path | None:
    """The records directory a ``load`` may read from (resolved), or None if there is none."""
    from controller.motion.manifest import records_dir

    try:
        return Path(os.path.realpath(records_dir(config.controller.records_dir or None)))
    except ValueError:      # RecordError: no such directory
        return None


def checked_record_file(spec: str, root: Path | None, max_bytes: int) -> Path:
    """The real path of a record file a ``load`` may read, or MotionRefused.

    Relative paths are relative to the records directory.  Nothing is opened here: a FIFO or
    a device is recognised by ``stat`` alone, so no read can block or run away.
    """
    outside = MotionRefused("bad_args", f"record {spec!r}: not a motion name and not a file "
                                        f"under the records directory ({root or 'none configured'})")
    if root is None:
        raise outside
    try:
        real = Path(os.path.realpath(root / spec))
    except (ValueError, OSError):   # a NUL byte, a symlink loop
        raise outside from None
    if real != root and root not in real.parents:
        raise outside               # same words whether or not the path exists
    try:
        st = os.stat(real)
    except OSError:
        raise MotionRefused("bad_args", f"record {spec!r}: no such file in the records "
                                        f"directory {root}") from None
    if not stat.S_ISREG(st.st_mode):
        raise MotionRefused("bad_args", f"record {spec!r}: not a regular file")
    if st.st_size > max_bytes:
        raise MotionRefused("bad_args", f"record {spec!r}: {st.st_size / 2**20:.1f} MiB is more "
                                        f"than the {max_bytes / 2**20:.1f} MiB a load reads "
                                        f"([controller] max_record_bytes)")
    return real


_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"")


def _without_content(message: str) -> str:
    """A reader's message with the file's own text (quoted tokens) taken out."""
    return _QUOTED.sub("<...>", message) if ": line " in message or "header" in message else message


def prepare_motion(config: ServiceConfig, rig: Any, args: Mapping[str, Any],
                   scale: float, mass_kg: float) -> tuple[str, np.ndarray, dict]:
    """(name, desired acceleration at the loop rate [m/s^2], provenance) of a ``load``'s
    motion, scaled and checked for feasibility; MotionRefused otherwise."""
    rate_hz = config.loop.rate_hz
    if ("record" in args) == ("desired_acc_m_s2" in args):
        raise MotionRefused("bad_args", "give exactly one of record (manifest name or file), "
                                        "desired_acc_m_s2 or drive")
    if "desired_acc_m_s2" in args:
        acc = np.asarray(args["desired_acc_m_s2"], dtype=float) * scale
        name = str(args.get("name", "array"))
        return name, acc, {"source": "array", "name": name, "scale": scale, "rate_hz": rate_hz}
    import controller.motion as motion
    from controller.motion.manifest import load_manifest

    record = args["record"]
    reader = {k: args[k] for k in READER_ARGS if k in args}
    key = record.strip().lower()
    manifest = load_manifest()
    root = records_root(config)
    limit = config.controller.max_record_bytes
    if key in manifest:
        if root is None:
            raise MotionRefused("bad_args", f"record {record!r}: the records directory does not "
                                            "exist ([controller] records_dir, or "
                                            "$SHAKETABLE_RECORDS_DIR)")
        checked_record_file(manifest[key].file, root, limit)
        spec: Any = record
    elif key in motion.SYNTHETIC_MOTIONS or key == "default":
        spec = record
    else:
        spec = checked_record_file(record, root, limit)
    try:
        gm = motion.resolve(spec, records_dir=root, **reader)
        prepared = motion.prepare(gm, rate_hz, scale=scale)
    except (ValueError, OSError) as exc:  # RecordError is a ValueError
        raise MotionRefused("bad_args", _without_content(f"record {record!r}: {exc}")) from None
    check_feasible(config, rig, prepared, mass_kg)
    prov = dict(getattr(prepared, "provenance", {}) or {})
    return prepared.name, np.array(prepared.acc_m_s2, dtype=float), prov


def check_feasible(config: ServiceConfig, rig: Any, prepared: Any, mass_kg: float,
                   what: str = "") -> None:
    """MotionRefused (infeasible) when ``[controller] check_feasibility`` is on and the table
    cannot follow ``prepared`` (a PreparedMotion) with this specimen; ``what`` prefixes the
    message (e.g. ``"drive 'x.h5': "``)."""
    if not config.controller.check_feasibility:
        return
    from controller.motion import check_feasibility

    try:
        check_feasibility(prepared, rig, mass_kg)
    except ValueError as exc:
        raise MotionRefused("infeasible", f"{what}{exc}") from None


def check_signal_feasible(config: ServiceConfig, rig: Any, name: str, acc_m_s2: np.ndarray,
                          scale: float, mass_kg: float, what: str = "") -> None:
    """:func:`check_feasible` for an acceleration at the loop rate that is not a prepared
    record (a drive, a characterisation noise): the same stroke, velocity and force check."""
    if not config.controller.check_feasibility:
        return
    from controller.motion.preprocess import PreparedMotion

    check_feasible(config, rig, PreparedMotion(name, acc_m_s2, 1.0 / config.loop.rate_hz, scale),
                   mass_kg, what)


def safety_limits(config: ServiceConfig, rig: Any, mass_kg: float,
                  command_limit_v: float | None = None) -> Any:
    """The supervisor's limits for this specimen mass (ConfigError if they make no sense)."""
    from controller.service.supervisor import SafetyLimits

    try:
        return SafetyLimits.derive(config.safety, rig, mass_kg, config.loop.rate_hz,
                                   command_limit_v)
    except ValueError as exc:
        raise ConfigError("safety", str(exc)) from None


def open_recording(config: ServiceConfig, loaded: Any, signals: tuple, run_id: str,
                   git_rev: str, params: dict, limits: dict) -> Any:
    """The run's HDF5 recording with its provenance attributes, or None when recording is
    off; RecordingError / OSError if the file cannot be made."""
    from controller.service.lifecycle import STATE_CODES
    from controller.service.recorder import VALVE_MODE_CODES, Recording, recording_path
    from controller.service.supervisor import Cause

    rc = config.recording
    if not rc.enabled:
        return None
    attrs = {
        "config_json": to_dict(config), "config_origin": config.origin,
        "git_revision": git_rev, "run_id": run_id,
        "controller_kind": loaded.kind, "controller_params_json": params,
        "record_name": loaded.name, "record_provenance_json": loaded.provenance,
        "rate_hz": config.loop.rate_hz, "dt_s": 1.0 / config.loop.rate_hz,
        "clock": config.loop.clock, "driver_backend": config.driver.backend,
        "specimen_mass_kg": loaded.mass_kg, "scale": loaded.scale,
        "seed": config.driver.sim.seed if loaded.seed is None else loaded.seed,
        "run_kind": loaded.provenance.get("run_kind", "record"),
        "safety_limits_json": limits,
        "state_codes_json": {s.value: c for s, c in STATE_CODES.items()},
        "safety_bits_json": {c.name.lower(): int(c) for c in Cause if c},
        "valve_mode_codes_json": VALVE_MODE_CODES,
    }
    return Recording(recording_path(rc.dir, loaded.name, loaded.kind), signals, attrs,
                     loaded.desired_acc_m_s2, config.loop.rate_hz, rc.flush_interval_s,
                     reference_acc_m_s2=loaded.reference_acc_m_s2)


def startup_problems(config: ServiceConfig) -> list[str]:
    """What would make ``arm`` or ``start`` fail later, found without opening anything."""
    import importlib.util

    out = []
    if config.driver.backend == "daq" and importlib.util.find_spec("nidaqmx") is None:
        out.append("driver: the DAQ backend needs NI-DAQmx, and the nidaqmx package is not "
                   "installed (`pip install .[daq]` and NI's runtime); arm will be refused")
    problem = recording_dir_problem(config)
    if problem:
        out.append(f"recording: {problem}; start will be refused")
    return out


def recording_dir_problem(config: ServiceConfig) -> str | None:
    """Why runs could not be recorded (directory not creatable or not writable), else None."""
    rc = config.recording
    if not rc.enabled:
        return None
    d = Path(rc.dir)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"recording directory {d} cannot be created ({exc.strerror or exc})"
    if not os.access(d, os.W_OK | os.X_OK):
        return f"recording directory {d} is not writable"
    return None


__all__ = ["Loaded", "load_service_rig", "build_driver", "default_controller_factory", "prepare_motion", "MotionRefused",
           "checked_record_file", "records_root", "check_feasible", "check_signal_feasible", "recording_dir_problem", "READER_ARGS",
           "safety_limits", "open_recording", "startup_problems"]
