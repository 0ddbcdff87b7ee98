"""The operator command table: every command defined once.

Each :class:`Command` names its wire name, its arguments (a :mod:`msgspec` Struct that
declares every argument's type, range and meaning), the states it is allowed in, the state
it leads to, the fields of its reply, and how the service schedules it.  Everything else
derives from this table:

* the server's argument validation (:func:`Command.check_args`, through ``protocol.py``);
* the core's dispatch and its state pre-check (``core.ServiceCore.handle``);
* the lifecycle's command transitions (``lifecycle.COMMAND_TRANSITIONS``);
* ``shaketable ctl``'s argument parsers (``ctl.add_arguments``);
* the command list of ``docs/OPERATOR_PROTOCOL.md`` (:func:`reference_markdown`; a test keeps
  the document equal to it) and the JSON Schema of the arguments (:func:`json_schema`).

Scheduling: an ``immediate`` command (``ping``, ``status``, ``stop``, ``abort``) is executed on
the operator thread as soon as it arrives and never waits behind another command; every other
command goes to the service's one command worker, in arrival order, because it may read
files, build controllers or create recordings.

Pure: no I/O, no threads.  Regenerate the document's table with
``python -m controller.service.commands``.
"""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any, Mapping

import msgspec
from msgspec import UNSET, Meta, UnsetType

from controller.service.lifecycle import State

#: Every state: the command is accepted whatever the table is doing.
ANY_STATE = frozenset(State)
#: Longest scripted ``desired_acc_m_s2``: ten minutes at 4 kHz.  Over the wire the frame limit
#: (64 KiB, about 7000 float64 values) is reached first; Python callers of the core are not
#: bound by a frame.
MAX_SCRIPT_SAMPLES = 600 * 4000
#: A desired acceleration beyond this is no table's motion [m/s^2] (100 g).
MAX_SCRIPT_ACC_M_S2 = 981.0


class ArgumentError(ValueError):
    """Arguments that break a command's schema; the message names the argument."""


class Args(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """No arguments."""


def _arg(kind: Any, doc: str, *, flag: str | None = None, metavar: str | None = None,
         cli: bool = True, **bounds: Any) -> Any:
    """An optional argument: its type with bounds and meaning; ``flag``/``metavar``/``cli``
    say how ``shaketable ctl`` spells it (default ``--name-with-hyphens``)."""
    extra = {"cli": cli, "flag": flag, "metavar": metavar}
    return Annotated[kind, Meta(description=doc, extra=extra, **bounds)] | UnsetType


class CharacteriseArgs(Args):
    """The band-limited white noise of a characterisation run (``load`` with ``characterise``);
    a value left out is ``controller/accuracy/params.toml``'s ``[identification]`` value."""

    rms_m_s2: _arg(float, "noise level, RMS of the untapered part [m/s^2]", gt=0.0,
                   le=10.0) = UNSET
    duration_s: _arg(float, "noise duration [s]", gt=0.0, le=3600.0) = UNSET
    f_lo_hz: _arg(float, "lower band edge [Hz]", gt=0.0, le=100.0) = UNSET
    f_hi_hz: _arg(float, "upper band edge [Hz], below half the loop rate", gt=0.0,
                  le=2000.0) = UNSET
    noise_seed: _arg(int, "seed of the noise signal (not of the sensor noise: that is "
                          "load's seed)", ge=0, le=2**32 - 1) = UNSET


class LoadArgs(Args):
    """Arguments of ``load``: exactly one of ``record``, ``desired_acc_m_s2``, ``drive`` or
    ``characterise``."""

    record: _arg(str, "manifest name (elcentro, kobe, nacc1, ...) or a record file under the "
                      "configured records directories", min_length=1, max_length=256) = UNSET
    desired_acc_m_s2: _arg(list[Annotated[float, Meta(ge=-MAX_SCRIPT_ACC_M_S2, le=MAX_SCRIPT_ACC_M_S2)]],
                           "the desired table acceleration itself [m/s^2], one value per loop "
                           "period (scripted motions; over the wire the 64 KiB frame limit "
                           "bounds the length to about 7000)", cli=False,
                           min_length=2, max_length=MAX_SCRIPT_SAMPLES) = UNSET
    drive: _arg(str, "drive file (HDF5 from shaketable iterate or identify) under the records "
                     "directory: the controller plays its drive, the recording keeps its desired "
                     "reference and the report judges the run against it; refused if made for "
                     "another rate, rig, specimen mass or controller", metavar="FILE",
                min_length=1, max_length=256) = UNSET
    characterise: _arg(CharacteriseArgs, "characterisation run: the service plays band-limited "
                                          "white noise (controller.accuracy.noise, as offline "
                                          "shaketable identify) through the controller with the "
                                          "specimen mounted, recorded like any run and marked "
                                          "run_kind characterise; every field optional, "
                                          "default params.toml [identification]",
                        metavar="KEY=VALUE") = UNSET
    seed: _arg(int, "sensor-noise seed of the runs of this load (sim backend only; default "
                    "[driver.sim] seed)", ge=0, le=2**32 - 1) = UNSET
    name: _arg(str, "name of a desired_acc_m_s2 motion (recordings, status)", cli=False,
               min_length=1, max_length=64) = UNSET
    scale: _arg(float, "amplitude scale of the record [1]", gt=0.0, le=10.0) = UNSET
    controller: _arg(str, "controller kind (tvc-paper, tvc-tuned, mrac, mrac+tvc); default "
                          "[controller] kind", min_length=1, max_length=32) = UNSET
    mass_kg: _arg(float, "specimen mass [kg] (sim: the simulated specimen; can, daq: declares "
                         "the real one)", flag="--mass", metavar="KG", ge=0.0, le=1.0e5) = UNSET
    units: _arg(str, "units of a text record file the manifest does not name: g, m/s2 or gal",
                min_length=1, max_length=16) = UNSET
    dt_s: _arg(float, "sample interval of a text record file without a time column [s]",
               flag="--dt", metavar="S", gt=0.0, le=1.0) = UNSET
    column: _arg(int, "acceleration column of a multi-column text record file (0-based)",
                 ge=0, le=64) = UNSET
    time_column: _arg(int, "time column of a text record file (0-based)", ge=0, le=64) = UNSET


class SetParamsArgs(Args):
    """Arguments of ``set_params``."""

    params: Annotated[dict[str, float | dict[str, float]], Meta(
        min_length=1, max_length=256,
        description="map 'section.key' -> number (or section -> {key: number}); every key has "
                    "a range (controller.service.param_ranges), and one bad value refuses the "
                    "whole change")]


@dataclasses.dataclass(frozen=True)
class Command:
    """One operator command.

    ``allowed`` is where the core accepts it; ``target`` the state it moves to (None: no
    transition).  ``reply`` lists the result fields.  ``immediate`` commands run on the
    operator thread at once; the others on the command worker.
    """

    name: str
    doc: str
    args: type[Args] = Args
    allowed: frozenset[State] = ANY_STATE
    target: State | None = None
    reply: tuple[str, ...] = ("state",)
    idempotent: bool = False
    immediate: bool = False

    @property
    def action(self) -> str:
        """The ``shaketable ctl`` spelling (hyphens)."""
        return self.name.replace("_", "-")

    @property
    def arg_names(self) -> tuple[str, ...]:
        return self.args.__struct_fields__

    def check_args(self, args: Mapping[str, Any]) -> dict[str, Any]:
        """Validated arguments (numbers as float where a number is asked), or ArgumentError."""
        try:
            value = msgspec.convert(_builtin(dict(args)), self.args, strict=True)
        except msgspec.ValidationError as exc:
            raise ArgumentError(f"{self.name}: {_plain(str(exc))}") from None
        return {k: getattr(value, k) for k in self.arg_names if getattr(value, k) is not UNSET}


def _builtin(value: Any) -> Any:
    """numpy arrays and scalars (what Python callers of the core pass) as plain values."""
    if isinstance(value, dict):
        return {k: _builtin(v) for k, v in value.items()}
    if hasattr(value, "tolist") and not isinstance(value, (bool, int, float, str)):
        return value.tolist()
    return value


def _plain(text: str) -> str:
    """msgspec's message with the JSON path written as the argument's name."""
    msg, sep, where = text.partition(" - at `$.")
    return f"argument {where.rstrip('`')!r}: {msg}" if sep else text


_IDLE_ARMED = frozenset({State.IDLE, State.ARMED})

COMMANDS: dict[str, Command] = {c.name: c for c in (
    Command("ping", "liveness check; changes nothing", reply=("pong", "state", "uptime_s"),
            idempotent=True, immediate=True),
    Command("status", "snapshot: state, loaded motion, run, timing, safety, valve, hydraulics, "
                      "limits, driver, start-up problems",
            reply=("state", "uptime_s", "rate_hz", "clock", "isolation", "loop_pid",
                   "loop_alive", "loop_crashed",
                   "loaded", "run", "last_run", "timing", "rt_warnings", "safety", "sample",
                   "valve_cmd_v", "ref_scale", "heartbeat_timeout_s", "specimen_mass_kg",
                   "driver", "valve_mode", "hydraulics", "limits", "ratings", "paths",
                   "problems"),
            idempotent=True, immediate=True),
    Command("arm", "enable the valve at hold; sensors live, nothing moves",
            allowed=frozenset({State.IDLE}), target=State.ARMED),
    Command("disarm", "disable the valve", allowed=frozenset({State.ARMED}), target=State.IDLE),
    Command("load", "read, prepare and check a ground motion and build its controller",
            args=LoadArgs, allowed=_IDLE_ARMED,
            reply=("state", "record", "controller", "scale", "mass_kg", "n_samples",
                   "peak_acc_m_s2", "duration_s")),
    Command("start", "play the loaded motion (a recording is created first)",
            allowed=frozenset({State.ARMED}), target=State.RUNNING,
            reply=("state", "run_id", "recording")),
    Command("stop", "program stop: ramp the reference down, then hold",
            allowed=frozenset({State.RUNNING}), target=State.STOPPING, immediate=True),
    Command("abort", "interlock: valve to hold or disabled at once, whatever the state",
            target=State.FAULT, reply=("state", "posted_cycle", "applied_cycle", "valve_mode"),
            immediate=True),
    Command("reset", "leave FAULT once the cause is gone", allowed=frozenset({State.FAULT}),
            target=State.IDLE),
    Command("get_params", "controller and loop parameters, their ranges and the safety limits",
            reply=("controller", "loaded_controller", "params", "ranges", "rate_hz",
                   "safety_limits"), idempotent=True),
    Command("set_params", "change controller parameters (each within its range)",
            args=SetParamsArgs, allowed=frozenset({State.IDLE, State.ARMED, State.FAULT}),
            reply=("state", "params")),
)}


def command_transitions() -> dict[str, tuple[State, State]]:
    """command -> (the one state it acts from, target), for the lifecycle."""
    return {c.name: (next(iter(c.allowed)), c.target) for c in COMMANDS.values()
            if c.target is not None and len(c.allowed) == 1}


def _fields(cmd: Command) -> list[tuple[str, bool, Any, str, dict]]:
    """(name, required, type, meaning, extra) of each argument, from the Struct itself."""
    out = []
    for f in msgspec.inspect.type_info(cmd.args).fields:
        t = f.type
        if isinstance(t, msgspec.inspect.UnionType):
            t = next(x for x in t.types if not isinstance(x, msgspec.inspect.UnsetType))
        doc, extra = "", {}
        if isinstance(t, msgspec.inspect.Metadata):
            doc = (t.extra_json_schema or {}).get("description", "")
            extra = t.extra or {}
            t = t.type
        out.append((f.name, f.required, t, doc, extra))
    return out


def cli_options(cmd: Command) -> list[dict[str, Any]]:
    """The ``ctl`` options of a command's scalar and map arguments: name, flag, type, help,
    metavar, nargs (a map argument, e.g. ``characterise``, is given as KEY=VALUE words)."""
    out = []
    for name, _, t, doc, extra in _fields(cmd):
        is_map = isinstance(t, msgspec.inspect.StructType)
        kind = str if is_map else {msgspec.inspect.FloatType: float, msgspec.inspect.IntType: int,
                                   msgspec.inspect.StrType: str}.get(type(t))
        if kind is None or not extra.get("cli", True):
            continue
        out.append({"name": name, "flag": extra.get("flag") or "--" + name.replace("_", "-"),
                    "type": kind, "metavar": extra.get("metavar"), "help": _describe(t, doc),
                    "nargs": "*" if is_map else None})
    return out


def _describe(t: Any, doc: str) -> str:
    """The meaning and the range of one argument, as the document and ``--help`` show it."""
    rng = []
    for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="),
                      ("min_length", "length >="), ("max_length", "length <=")):
        v = getattr(t, attr, None)
        if v is not None:
            rng.append(f"{sym} {v:g}" if isinstance(v, float) else f"{sym} {v}")
    if isinstance(t, msgspec.inspect.ListType):
        rng.append(f"items {_bounds_text(t.item_type)}")
    if isinstance(t, msgspec.inspect.StructType):
        rng.extend(f"{f.name} {_describe(_meta(f.type)[0], '').strip() or 'any'}"
                   for f in t.fields)
    return doc + (f" ({', '.join(rng)})" if rng else "")


def _meta(t: Any) -> tuple[Any, str]:
    """(bare type, meaning) of an optional, annotated field type."""
    if isinstance(t, msgspec.inspect.UnionType):
        t = next(x for x in t.types if not isinstance(x, msgspec.inspect.UnsetType))
    doc = ""
    if isinstance(t, msgspec.inspect.Metadata):
        doc = (t.extra_json_schema or {}).get("description", "")
        t = t.type
    return t, doc


def _bounds_text(t: Any) -> str:
    parts = [f"{sym} {getattr(t, a):g}" for a, sym in (("gt", ">"), ("ge", ">="), ("le", "<="))
             if getattr(t, a, None) is not None]
    return " and ".join(parts) or "any"


def _type_word(t: Any) -> str:
    return {msgspec.inspect.FloatType: "number", msgspec.inspect.IntType: "int",
            msgspec.inspect.StrType: "str", msgspec.inspect.ListType: "array of numbers",
            msgspec.inspect.DictType: "map", msgspec.inspect.StructType: "map"}.get(type(t), "value")


def _args_markdown(cmd: Command) -> str:
    parts = [f"`{name}` {_type_word(t)}{' (required)' if required else ''}: {_describe(t, doc)}"
             for name, required, t, doc, _ in _fields(cmd)]
    return "; ".join(parts).replace("|", "/") if parts else "—"


def _states_text(states: frozenset[State]) -> str:
    if states == ANY_STATE:
        return "any"
    return ", ".join(s.value for s in State if s in states)


def reference_markdown() -> str:
    """The command table of docs/OPERATOR_PROTOCOL.md §4."""
    lines = ["| cmd | args | allowed in | leads to | result | runs |",
             "| --- | --- | --- | --- | --- | --- |"]
    for c in COMMANDS.values():
        lines.append(f"| `{c.name}` | {_args_markdown(c)} | {_states_text(c.allowed)} | "
                     f"{c.target.value if c.target else '—'} | "
                     f"{', '.join(f'`{r}`' for r in c.reply)} | "
                     f"{'at once' if c.immediate else 'in turn'} |")
    return "\n".join(lines)


def json_schema() -> dict[str, Any]:
    """JSON Schema of every command's ``args`` (for consoles written in other languages)."""
    _, components = msgspec.json.schema_components([c.args for c in COMMANDS.values()])
    return {"commands": {c.name: {"args": f"#/$defs/{c.args.__name__}", "doc": c.doc,
                                  "allowed": sorted(s.value for s in c.allowed),
                                  "reply": list(c.reply)} for c in COMMANDS.values()},
            "$defs": components}


__all__ = ["COMMANDS", "Command", "Args", "LoadArgs", "CharacteriseArgs", "SetParamsArgs", "ArgumentError",
           "ANY_STATE", "command_transitions", "cli_options", "reference_markdown",
           "json_schema"]


if __name__ == "__main__":  # pragma: no cover - regenerates the document's table
    print(reference_markdown())
