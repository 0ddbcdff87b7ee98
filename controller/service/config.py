"""The service's configuration: one TOML file validated at start-up into frozen dataclasses.

Every key has a default, a unit and a one-line meaning, kept in the dataclass field metadata
below; :func:`reference_markdown` renders them as the README's key table, so the two cannot
drift.  :func:`parse_config` rejects unknown sections and keys, wrong types and out-of-range
values with one :class:`ConfigError` whose message starts with the dotted key
(``loop.rate_hz: must be one of 1000, 2000, 4000 (got 500)``).

Off the real-time path: everything here runs once, at start-up.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

#: Loop rates the controllers, the motions and the drivers are validated for [Hz].
LOOP_RATES_HZ = (1000, 2000, 4000)
CLOCK_POLICIES = ("timer", "driver", "lockstep")
DRIVER_BACKENDS = ("sim", "can", "daq")
CONTROLLER_KINDS = ("tvc-paper", "tvc-tuned", "mrac", "mrac+tvc")
LOG_FORMATS = ("json", "console")
LOG_LEVELS = ("debug", "info", "warning", "error")
INTERLOCK_ACTIONS = ("hold", "disable")


class ConfigError(ValueError):
    """The service configuration is unreadable or holds an unknown key or an invalid value.

    ``key`` is the dotted key at fault (``""`` for the file as a whole).
    """

    def __init__(self, key: str, message: str):
        self.key = key
        self.detail = message
        super().__init__(f"{key}: {message}" if key else message)


def _key(default: Any, unit: str, doc: str, *, choices: tuple | None = None,
         gt: float | None = None, ge: float | None = None, le: float | None = None,
         loopback: bool = False) -> Any:
    """A config field: default, unit ("" for none) and meaning, plus its range checks."""
    return field(default=default, metadata={"unit": unit, "doc": doc, "choices": choices,
                                            "gt": gt, "ge": ge, "le": le, "loopback": loopback})


def _passthrough(doc: str) -> Any:
    """A backend's option table, handed to its driver unchanged (read-only mapping)."""
    return field(default_factory=lambda: types.MappingProxyType({}),
                 metadata={"unit": "", "doc": doc})


@dataclass(frozen=True)
class LoopConfig:
    """[loop] the fixed-rate control loop and how it waits."""

    rate_hz: int = _key(1000, "Hz", "control and sample rate", choices=LOOP_RATES_HZ)
    clock: str = _key("timer", "", "clock policy: `timer` (OS timer, absolute deadlines), "
                      "`driver` (read blocks until the next sample), `lockstep` (simulated "
                      "time, each read advances one period)", choices=CLOCK_POLICIES)
    isolation: str = _key("process", "", "where the loop runs: `process` (its own process, "
                          "forked at start; nothing else there takes the interpreter lock) or "
                          "`thread` (a thread of the service: for test harnesses that reach into "
                          "the driver object)", choices=("process", "thread"))
    spin_us: float = _key(100.0, "us", "timer policy: busy-wait this long before each deadline "
                          "instead of sleeping through it", ge=0.0, le=1000.0)
    sched_fifo_priority: int = _key(0, "", "SCHED_FIFO priority of the loop thread, 1..99; "
                                    "0 keeps the normal scheduler", ge=0, le=99)
    cpu_affinity: tuple = _key((), "", "CPUs the loop thread is pinned to; empty = no pinning")
    mlockall: bool = _key(False, "", "lock the process memory (mlockall MCL_CURRENT|MCL_FUTURE)")
    max_consecutive_overruns: int = _key(10, "cycles", "consecutive missed deadlines that trip "
                                         "the interlock", ge=1)
    read_timeout_s: float = _key(0.0, "s", "timeout of one driver read; 0 = half a period "
                                 "(timer) or two periods (driver)", ge=0.0, le=1.0)
    stats_window: int = _key(16384, "cycles", "length of the timing ring buffers behind the "
                             "p50/p99 figures", ge=64, le=1 << 22)


@dataclass(frozen=True)
class SimDriverConfig:
    """[driver.sim] the in-process simulated plant (drivers.sim.InProcessDriver)."""

    specimen_mass_kg: float = _key(0.0, "kg", "specimen mass on the table (a `load` may "
                                   "change it)", ge=0.0, le=1.0e5)
    seed: int = _key(0, "", "sensor-noise seed; the plant restarts from it at every lockstep "
                     "start; a load's seed replaces it for that load's runs", ge=0)
    hold_setpoint_v: float = _key(0.0, "V", "spool command while the valve is in HOLD or "
                                  "DISABLED", ge=-10.0, le=10.0)


@dataclass(frozen=True)
class DriverConfig:
    """[driver] which backend, and its options."""

    backend: str = _key("sim", "", "driver backend", choices=DRIVER_BACKENDS)
    sim: SimDriverConfig = field(default_factory=SimDriverConfig,
                                 metadata={"unit": "", "doc": "[driver.sim] options"})
    can: Mapping = _passthrough("[driver.can] table, passed to the CAN "
                               "driver's constructor as keyword arguments (checked against it at start)")
    daq: Mapping = _passthrough("[driver.daq] table, passed to the DAQ "
                               "driver's constructor as keyword arguments (checked against it at start)")


@dataclass(frozen=True)
class PlantConfig:
    """[plant] the simulated plant's physical truth (the sim driver's); the limits read [rig]."""

    params_path: str = _key("", "", "plant parameter TOML; empty = plant_sim/params.toml")


@dataclass(frozen=True)
class RigConfig:
    """[rig] the rig description: ratings, sensor ranges, command limit, valve (drivers/rig.py)."""

    path: str = _key("", "", "rig file the safety limits, feasibility check, controller design and "
                     "driver scaling read; relative to this file's directory; empty = "
                     "drivers/rig.toml, allowed only for a simulated plant (driver `sim`, or "
                     "clock `lockstep`)")


@dataclass(frozen=True)
class ControllerConfig:
    """[controller] which controller runs (the same objects as the offline campaign)."""

    kind: str = _key("mrac+tvc", "", "controller a `load` uses unless it names one",
                     choices=CONTROLLER_KINDS)
    fixed_path: str = _key("", "", "fixed controller parameters; empty = "
                           "controller/params/tvc_paper.toml")
    tuned_path: str = _key("", "", "tuned controller parameters; empty = "
                           "controller/params/tuned.toml")
    records_dir: str = _key("", "", "ground-motion directory: manifest names and the only place "
                            "a `load` reads record files from; empty = the motion module's default")
    check_feasibility: bool = _key(True, "", "refuse a `load` whose record exceeds the "
                                   "table's stroke, velocity or force")
    max_record_bytes: int = _key(64 * 2**20, "B", "largest record file a `load` reads (files "
                                 "must be regular files under records_dir)", ge=1024, le=2**31)


@dataclass(frozen=True)
class SafetyConfig:
    """[safety] the supervisor's thresholds.  0 means "derive from the plant parameters"."""

    stroke_m: float = _key(0.0, "m", "half-stroke the table must never pass; 0 = "
                           "table.stroke_m", ge=0.0)
    stroke_margin_m: float = _key(0.02, "m", "the stop must end this far inside the stroke",
                                  ge=0.0)
    brake_decel_m_s2: float = _key(0.0, "m/s^2", "deceleration assumed for the stroke "
                                   "prediction; 0 = the rated force over the table mass",
                                   ge=0.0)
    brake_latency_s: float = _key(0.01, "s", "time from trip to braking (valve delay, spool "
                                  "travel, one period), travelled at full speed", ge=0.0, le=1.0)
    velocity_limit_m_s: float = _key(0.0, "m/s", "table velocity limit (interlock); 0 = "
                                     "table.velocity_limit_m_s", ge=0.0)
    velocity_window_s: float = _key(0.005, "s", "LVDT difference window of the velocity "
                                    "estimate", gt=0.0, le=0.1)
    accel_limit_m_s2: float = _key(0.0, "m/s^2", "table acceleration limit (program stop); "
                                   "0 = 90 % of the accelerometer range", ge=0.0)
    force_limit_n: float = _key(0.0, "N", "actuator force A_p * delta-P limit (program stop); "
                                "0 = 90 % of p_s * A_p", ge=0.0)
    valve_saturation_frac: float = _key(0.98, "", "fraction of the command limit that counts "
                                        "as saturated", gt=0.0, le=1.0)
    valve_saturation_s: float = _key(0.5, "s", "continuous valve saturation that triggers a "
                                     "program stop", gt=0.0)
    tracking_error_m_s2: float = _key(4.9, "m/s^2", "RMS acceleration tracking error (over "
                                      "tracking_window_s) that triggers a program stop; 0 = off",
                                      ge=0.0)
    tracking_window_s: float = _key(0.5, "s", "time constant of the tracking-error RMS",
                                    gt=0.0, le=10.0)
    stale_timeout_s: float = _key(0.005, "s", "no fresh sample for this long trips the "
                                  "interlock", gt=0.0, le=1.0)
    stuck_time_s: float = _key(0.2, "s", "a channel frozen this long while the valve is "
                               "commanded trips the interlock", gt=0.0)
    stuck_min_cmd_v: float = _key(0.5, "V", "command magnitude above which a frozen channel "
                                  "counts as stuck", ge=0.0)
    sensor_range_frac: float = _key(0.999, "", "a reading beyond this fraction of its sensor "
                                    "range is out of range (saturated converter)", gt=0.0, le=1.0)
    stop_ramp_s: float = _key(2.0, "s", "program stop: reference ramp-down time", gt=0.0,
                              le=60.0)
    stop_settle_s: float = _key(0.25, "s", "program stop: control at zero reference before the "
                                "valve goes to HOLD", ge=0.0, le=10.0)
    interlock_action: str = _key("hold", "", "valve state on an interlock: `hold` (CiA 408 "
                                 "HOLD) or `disable` (failsafe)", choices=INTERLOCK_ACTIONS)


@dataclass(frozen=True)
class RecordingConfig:
    """[recording] one HDF5 file per run."""

    dir: str = _key("runs", "", "directory of the recordings (created if missing)")
    enabled: bool = _key(True, "", "write a recording for every run")
    flush_interval_s: float = _key(1.0, "s", "longest time between file flushes (kill -9 loses "
                                   "at most this)", ge=0.05, le=1.0)
    post_trip_s: float = _key(1.0, "s", "keep recording this long after a safety trip "
                              "(lockstep: keep simulating the plant)", ge=0.0, le=60.0)


@dataclass(frozen=True)
class OperatorConfig:
    """[operator] the ZeroMQ operator interface (loopback unless CURVE keys are configured)."""

    command_endpoint: str = _key("tcp://127.0.0.1:5555", "", "REP/ROUTER command socket",
                                 loopback=True)
    telemetry_endpoint: str = _key("tcp://127.0.0.1:5556", "", "PUB telemetry and events socket",
                                   loopback=True)
    telemetry_rate_hz: float = _key(50.0, "Hz", "decimated telemetry rate", ge=50.0, le=100.0)
    curve_secret_key_path: str = _key("", "", "server CURVE secret key file; empty = no CURVE")
    curve_authorized_dir: str = _key("", "", "directory of authorised client public keys")
    heartbeat_timeout_s: float = _key(0.0, "s", "no operator command for this long during a "
                                      "run triggers a program stop; 0 = off (the console is "
                                      "not a dead-man switch)", ge=0.0, le=3600.0)


@dataclass(frozen=True)
class LoggingConfig:
    """[logging] structlog output."""

    format: str = _key("json", "", "`json` lines (service) or `console`", choices=LOG_FORMATS)
    level: str = _key("info", "", "lowest level written", choices=LOG_LEVELS)


@dataclass(frozen=True)
class ServiceConfig:
    """The whole configuration.  ``origin`` is the file it came from (not a key)."""

    loop: LoopConfig = field(default_factory=LoopConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    origin: str = field(default="<defaults>", compare=False)

    def replace(self, **sections: Mapping[str, Any]) -> "ServiceConfig":
        """Copy with keys replaced, validated: ``cfg.replace(loop={"clock": "lockstep"})``."""
        data = to_dict(self)
        for name, values in sections.items():
            data.setdefault(name, {})
            _merge(data[name], values)
        return parse_config(data, origin=self.origin)


_SECTIONS: dict[str, type] = {f.name: f.default_factory for f in fields(ServiceConfig)
                              if f.name != "origin"}
_PASSTHROUGH = {("driver", "can"), ("driver", "daq")}


def _merge(dst: dict, src: Mapping) -> None:
    for k, v in src.items():
        if isinstance(v, Mapping) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


def _type_name(t: Any) -> str:
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false",
            tuple: "a list of integers"}.get(t, str(t))


def _coerce(key: str, f: dataclasses.Field, value: Any) -> Any:
    """Type-check one value against its field; returns it in the field's type."""
    t = {"int": int, "float": float, "str": str, "bool": bool, "tuple": tuple}.get(f.type, f.type)
    if t is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"must be {_type_name(bool)}, got {type(value).__name__}")
        return value
    if t is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"must be {_type_name(int)}, got {type(value).__name__} {value!r}")
        return value
    if t is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"must be {_type_name(float)}, got {type(value).__name__} {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ConfigError(key, f"must be finite, got {v}")
        return v
    if t is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"must be {_type_name(str)}, got {type(value).__name__}")
        return value
    if t is tuple:
        if not isinstance(value, (list, tuple)) or any(
                isinstance(x, bool) or not isinstance(x, int) or x < 0 for x in value):
            raise ConfigError(key, "must be a list of CPU numbers (integers >= 0)")
        return tuple(value)
    raise AssertionError(f"no coercion for {f.type}")  # a schema bug, not a user error


def _check_range(key: str, f: dataclasses.Field, v: Any) -> None:
    m = f.metadata
    if m.get("choices") is not None and v not in m["choices"]:
        opts = ", ".join(str(c) for c in m["choices"])
        raise ConfigError(key, f"must be one of {opts} (got {v!r})")
    if m.get("gt") is not None and not v > m["gt"]:
        raise ConfigError(key, f"must be > {m['gt']:g} (got {v})")
    if m.get("ge") is not None and not v >= m["ge"]:
        raise ConfigError(key, f"must be >= {m['ge']:g} (got {v})")
    if m.get("le") is not None and not v <= m["le"]:
        raise ConfigError(key, f"must be <= {m['le']:g} (got {v})")
    if m.get("loopback"):
        _check_loopback(key, v)


def _check_loopback(key: str, endpoint: str) -> None:
    """Endpoint syntax: tcp://HOST:PORT (PORT 1..65535 or *), ipc:// or inproc://.

    Whether a non-loopback HOST is allowed depends on CURVE being configured, which is a
    cross-key check (:func:`_cross_checks`).
    """
    if endpoint.startswith(("ipc://", "inproc://")):
        return
    if not endpoint.startswith("tcp://") or ":" not in endpoint[len("tcp://"):]:
        raise ConfigError(key, f"must be tcp://HOST:PORT, ipc:// or inproc://, got {endpoint!r}")
    port = endpoint.rsplit(":", 1)[1]
    # "*" asks ZeroMQ for any free port (tests, several services on one host).
    if not (port == "*" or (port.isdigit() and 0 < int(port) < 65536)):
        raise ConfigError(key, f"port must be 1..65535 or *, got {port!r}")


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, Mapping):
        raise ConfigError(prefix, f"must be a table, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    for k in data:
        if k not in known:
            raise ConfigError(f"{prefix}.{k}", f"unknown key (known: {', '.join(known)})")
    kwargs = {}
    for name, f in known.items():
        if name not in data:
            continue
        key = f"{prefix}.{name}"
        value = data[name]
        section = prefix.split(".")[0]
        if (section, name) in _PASSTHROUGH:
            if not isinstance(value, Mapping):
                raise ConfigError(key, f"must be a table, got {type(value).__name__}")
            kwargs[name] = types.MappingProxyType(dict(value))
        elif dataclasses.is_dataclass(f.default_factory if f.default_factory is not
                                      dataclasses.MISSING else None):
            kwargs[name] = _build(f.default_factory, value, key)
        else:
            v = _coerce(key, f, value)
            _check_range(key, f, v)
            kwargs[name] = v
    return cls(**kwargs)


def _cross_checks(cfg: ServiceConfig) -> None:
    """Checks that involve more than one key."""
    lp = cfg.loop
    if lp.clock == "lockstep" and lp.sched_fifo_priority:
        # Simulated time runs flat out; a SCHED_FIFO thread spinning at 100 % starves the host.
        raise ConfigError("loop.sched_fifo_priority", "must be 0 with clock = \"lockstep\"")
    if lp.clock == "lockstep" and cfg.driver.backend == "daq":
        raise ConfigError("loop.clock", "lockstep needs a simulated plant (driver.backend sim or can)")
    if cfg.driver.backend != "sim" and lp.clock != "lockstep" and not cfg.rig.path:
        # A real table's ratings must never silently be the simulator's.
        raise ConfigError("rig.path", f"driver.backend = \"{cfg.driver.backend}\" drives a real rig: "
                          "name its rig file (a copy of drivers/rig.toml with the table's ratings)")
    period_s = 1.0 / lp.rate_hz
    if lp.spin_us * 1e-6 >= period_s:
        raise ConfigError("loop.spin_us", f"must be shorter than the period ({period_s * 1e6:g} us)")
    if cfg.safety.stale_timeout_s < 2.0 * period_s:
        raise ConfigError("safety.stale_timeout_s",
                          f"must be >= 2 periods ({2e3 * period_s:g} ms at {lp.rate_hz} Hz)")
    op = cfg.operator
    from controller.service.server import endpoint_is_local
    curve = bool(op.curve_secret_key_path and op.curve_authorized_dir)
    for name in ("command_endpoint", "telemetry_endpoint"):
        ep = getattr(op, name)
        if not endpoint_is_local(ep) and not curve:
            # Loopback by default; another address exposes the rig's controls to a network.
            raise ConfigError(f"operator.{name}", f"{ep!r} is not loopback: binding it requires CURVE keys "
                              "(operator.curve_secret_key_path and operator.curve_authorized_dir)")
    if op.command_endpoint == op.telemetry_endpoint and not op.command_endpoint.endswith(":*"):
        raise ConfigError("operator.telemetry_endpoint", "must differ from operator.command_endpoint")


def parse_config(data: Mapping[str, Any], origin: str = "<dict>") -> ServiceConfig:
    """Validate a parsed TOML mapping into a :class:`ServiceConfig` (defaults for missing keys)."""
    if not isinstance(data, Mapping):
        raise ConfigError("", f"{origin}: the configuration must be a table")
    for k in data:
        if k not in _SECTIONS:
            raise ConfigError(k, f"unknown section (known: {', '.join(_SECTIONS)})")
    built = {name: _build(cls, data.get(name, {}), name) for name, cls in _SECTIONS.items()}
    cfg = ServiceConfig(**built, origin=origin)
    _cross_checks(cfg)
    return cfg


def load_config(path: str | Path) -> ServiceConfig:
    """Read and validate a service TOML file.  Errors: :class:`ConfigError` naming the key."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("", f"{p}: no such configuration file") from None
    except OSError as exc:
        raise ConfigError("", f"{p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{p}: not valid TOML ({exc})") from None
    try:
        return parse_config(data, origin=str(p))
    except ConfigError as exc:
        raise ConfigError(exc.key, f"{exc.detail} (in {p})") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """The effective configuration as plain TOML/JSON-able data (every key, defaults included)."""
    out: dict[str, Any] = {}
    for f in fields(cfg):
        if f.name == "origin":
            continue
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, Mapping):
            out[f.name] = dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def to_json(cfg: ServiceConfig) -> str:
    """The effective configuration as one JSON string (logged and stored in every recording)."""
    return json.dumps(to_dict(cfg), sort_keys=True)


def configure_logging(cfg: LoggingConfig | None = None, *, fmt: str | None = None) -> None:
    """Configure structlog once: JSON lines for the service, a console renderer for the CLI."""
    import logging
    import sys

    import structlog

    cfg = cfg or LoggingConfig()
    fmt = fmt or cfg.format
    # allow_nan=False: a log line is strict JSON; _finite_fields has made NaN and inf null.
    renderer = (structlog.processors.JSONRenderer(sort_keys=True, allow_nan=False) if fmt == "json"
                else structlog.dev.ConsoleRenderer(colors=False))
    # stderr: stdout stays free for a command's own output (ctl, bench, scripts).
    structlog.configure(
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        processors=[structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso", utc=True),
                    structlog.processors.format_exc_info, _finite_fields, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(
            getattr(logging, cfg.level.upper())),
        cache_logger_on_first_use=False)


def _finite_fields(_logger: Any, _method: str, event: dict) -> dict:
    """structlog processor: NaN and infinities become None, which JSON writes as null."""
    from controller.service.views import finite

    return finite(event)


def _rows(cls: type, prefix: str):
    for f in fields(cls):
        if f.name == "origin":
            continue
        key = f"{prefix}.{f.name}"
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            yield from _rows(f.default_factory, key)
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if isinstance(default, Mapping):
            shown = "{}"
        elif isinstance(default, tuple):
            shown = "[]"
        else:
            shown = json.dumps(default)
        m = f.metadata
        doc = m.get("doc", "")
        rng = []
        if m.get("choices") is not None:
            rng.append("one of " + ", ".join(f"`{c}`" if isinstance(c, str) else str(c)
                                             for c in m["choices"]))
        for op, sym in (("gt", ">"), ("ge", ">="), ("le", "<=")):
            if m.get(op) is not None:
                bound = m[op]
                rng.append(f"{sym} {bound if isinstance(bound, int) else format(bound, 'g')}")
        yield key, shown, m.get("unit", ""), doc + (f" ({'; '.join(rng)})" if rng else "")


def reference_markdown() -> str:
    """The key table of the README: every key with its default, unit and meaning."""
    lines = []
    for name, cls in _SECTIONS.items():
        lines.append(f"### [{name}]\n")
        summary = (cls.__doc__ or "").strip().split("\n")[0]
        lines.append(summary.removeprefix(f"[{name}] ") + "\n")
        lines.append("| key | default | unit | meaning |")
        lines.append("| --- | --- | --- | --- |")
        for key, shown, unit, doc in _rows(cls, name):
            lines.append(f"| `{key}` | `{shown}` | {unit} | {doc.replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines)


__all__ = ["ConfigError", "ServiceConfig", "LoopConfig", "DriverConfig", "SimDriverConfig",
           "PlantConfig", "RigConfig", "ControllerConfig", "SafetyConfig", "RecordingConfig", "OperatorConfig",
           "LoggingConfig", "parse_config", "load_config", "to_dict", "to_json",
           "reference_markdown", "configure_logging", "LOOP_RATES_HZ", "CLOCK_POLICIES"]
