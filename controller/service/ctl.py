"""``shaketable ctl``: the operator console, one command per invocation (plus ``watch``).

Runs on the main thread of a short-lived process; talks to the service only through
:class:`~controller.service.client.OperatorClient` (Lazy Pirate) and
:class:`~controller.service.client.TelemetrySubscriber`.  Output is for people: replies are
rendered as aligned text, never as raw dicts; an error is one line on stderr.

Exit status: 0 done; 1 the service refused the command; 2 a usage or local error (bad
argument, unreadable key file); 3 no answer (timeout, refused handshake).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Any, TextIO

from controller.service import protocol as P
from controller.service.commands import COMMANDS, cli_options

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_ANSWER = 0, 1, 2, 3

_TIMEOUT_S = 2.0
# load and set_params build controllers (a first numba compile) and read and check records
# before they answer; a short per-attempt timeout would give up on a command that succeeds.
_SLOW_TIMEOUT_S = 30.0
_SLOW_ACTIONS = ("load", "set-params")

# ctl action (hyphens) -> the command it sends; every command of the table is an action.
_BY_ACTION = {c.action: c for c in COMMANDS.values()}
# Commands whose sub-command has its own positional or display arguments.
_CUSTOM = ("status", "get_params", "set_params")
# Arguments ctl asks for although the wire makes them optional.  None now: load takes one of
# --record or --drive (or a scripted array from Python), and the service refuses neither or
# both in one line.
_REQUIRED: dict[str, tuple[str, ...]] = {}


def _help(cmd) -> str:
    if cmd.target is not None:
        src = "any state" if len(cmd.allowed) > 1 else next(iter(cmd.allowed)).value
        return f"{src} -> {cmd.target.value}: {cmd.doc}"
    return cmd.doc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = ("exit status: 0 done, 1 refused by the service, 2 usage or local error, "
                     "3 no answer (timeout or refused handshake)")
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("connection")
    g.add_argument("--endpoint", default=None,
                   help=f"command endpoint (default: from --config, else {P.DEFAULT_COMMAND_ENDPOINT})")
    g.add_argument("--telemetry-endpoint", default=None,
                   help=f"telemetry endpoint for watch (default: from --config, else {P.DEFAULT_TELEMETRY_ENDPOINT})")
    g.add_argument("--config", default=None, help="service TOML: take the endpoints from its [operator]")
    g.add_argument("--timeout", type=float, default=None, metavar="S",
                   help=f"wait per attempt [s] (default {_TIMEOUT_S:g}; {_SLOW_TIMEOUT_S:g} for load and "
                        f"set-params, which prepare controllers and records before answering)")
    g.add_argument("--retries", type=int, default=2, metavar="N",
                   help="resends after the first attempt (default 2); retries are safe, the "
                        "service executes a request once")
    g.add_argument("--curve-secret-key", default=None, metavar="FILE",
                   help="this console's CURVE secret key (.key_secret), for a CURVE service")
    g.add_argument("--curve-server-key", default=None, metavar="FILE",
                   help="the service's CURVE public key (.key file or z85 text)")

    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    # One sub-command per operator command, with the options its arguments declare
    # (commands.py); get-params, set-params and status add their own display options.
    for cmd in COMMANDS.values():
        if cmd.name in _CUSTOM:
            continue
        p = sub.add_parser(cmd.action, parents=[common], help=_help(cmd))
        for opt in cli_options(cmd):
            p.add_argument(opt["flag"], dest=opt["name"], type=opt["type"], default=None,
                           metavar=opt["metavar"], required=opt["name"] in _REQUIRED.get(cmd.name, ()),
                           help=opt["help"], nargs=opt["nargs"])
    p = sub.add_parser("status", parents=[common], help=_help(COMMANDS["status"]))
    p.add_argument("--full", action="store_true", help="also list every field the service reports")
    p = sub.add_parser("get-params", parents=[common], help=_help(COMMANDS["get_params"]))
    p.add_argument("names", nargs="*", help="show only these: section.key or a whole section (default: all)")
    p.add_argument("--full", action="store_true", help="also show the derived safety limits")
    p = sub.add_parser("set-params", parents=[common],
                       help=_help(COMMANDS["set_params"]) + ": section.key=VALUE ... (names and "
                            "ranges as get-params shows them)")
    p.add_argument("assignments", nargs="+", metavar="NAME=VALUE")
    p = sub.add_parser("watch", parents=[common], help="live state and signals, updated in place")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--refresh-hz", type=float, default=10.0, help="screen refresh rate (default 10)")
    p.add_argument("--keepalive", type=float, default=1.0, metavar="S",
                   help="ping the service every S seconds while watching, so a configured operator "
                        "heartbeat timeout sees a live console; 0 = never (default 1)")
    p = sub.add_parser("keygen", help="make a CURVE keypair (NAME.key public, NAME.key_secret secret)")
    p.add_argument("directory")
    p.add_argument("name")


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    from controller.service import client as C

    def fail(code: int, text: str) -> int:
        print(f"shaketable ctl {args.action}: {text}", file=err)
        return code

    if args.action == "keygen":
        return _keygen(args, out, fail)
    try:
        endpoint, telemetry_endpoint = _endpoints(args)
        if args.timeout is None:
            args.timeout = _SLOW_TIMEOUT_S if args.action in _SLOW_ACTIONS else _TIMEOUT_S
        client = C.OperatorClient(endpoint, timeout_s=args.timeout, retries=args.retries,
                                  curve_secret_key_path=args.curve_secret_key,
                                  curve_server_key=args.curve_server_key)
    except (ValueError, OSError, C.OperatorAuthError) as exc:
        return fail(EXIT_USAGE, str(exc))
    try:
        if args.action == "watch":
            return _watch(args, client, telemetry_endpoint, out)
        cmd, cmd_args = _request_of(args)
        reply = client.call(cmd, **cmd_args)
    except P.ProtocolError as exc:
        return fail(EXIT_USAGE, exc.message)
    except ValueError as exc:
        return fail(EXIT_USAGE, str(exc))
    except (C.OperatorTimeout, C.OperatorAuthError) as exc:
        return fail(EXIT_NO_ANSWER, str(exc))
    finally:
        client.close()
    if not reply.ok:
        return fail(EXIT_REFUSED, f"refused: {reply.error_message} [{reply.error_code}; state {reply.state}]")
    text = format_reply(cmd, reply, names=getattr(args, "names", None), full=getattr(args, "full", False),
                        assigned=cmd_args.get("params") if cmd == "set_params" else None)
    try:
        print(text, file=out)
        out.flush()
    except BrokenPipeError:
        # `ctl get-params | head`: the reader left early, which is not an error.  Point stdout
        # at /dev/null so the interpreter's own flush at exit does not complain either.
        if out is sys.stdout:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_OK


def _endpoints(args: argparse.Namespace) -> tuple[str, str]:
    endpoint = args.endpoint or P.DEFAULT_COMMAND_ENDPOINT
    telemetry = args.telemetry_endpoint or P.DEFAULT_TELEMETRY_ENDPOINT
    if args.config:
        from controller.service.config import load_config
        op = load_config(args.config).operator
        endpoint = args.endpoint or op.command_endpoint
        telemetry = args.telemetry_endpoint or op.telemetry_endpoint
    return endpoint, telemetry


def _request_of(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    cmd = _BY_ACTION.get(args.action)
    if cmd is None:
        raise ValueError(f"unknown action {args.action!r}")
    if cmd.name == "set_params":
        return "set_params", {"params": parse_assignments(args.assignments)}
    values = {name: getattr(args, name, None) for name in cmd.arg_names}
    # A map argument comes as KEY=VALUE words (``--characterise duration_s=100``).
    return cmd.name, {k: parse_assignments(v) if isinstance(v, list) else v
                      for k, v in values.items() if v is not None}


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``["gamma=0.5", "enabled=true", "name=x"]`` -> typed map (bool, int, float, else str)."""
    params: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise ValueError(f"expected NAME=VALUE, got {item!r}")
        params[name.strip()] = _parse_value(text.strip())
    return params


def _parse_value(text: str) -> Any:
    low = text.lower()
    if low in ("true", "false"):
        return low == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _keygen(args: argparse.Namespace, out: TextIO, fail) -> int:
    from controller.service import keys
    try:
        public, secret = keys.generate(args.directory, args.name)
    except (ValueError, OSError) as exc:
        return fail(EXIT_USAGE, str(exc))
    print(f"public key  {public}   (give to the other side; for a console, put it in the "
          f"service's curve_authorized_dir)", file=out)
    print(f"secret key  {secret}   (keep here, mode 0600)", file=out)
    return EXIT_OK


# -- rendering -----------------------------------------------------------------------------
def fmt_value(v: Any) -> str:
    """A value for people: 4 significant digits, booleans as yes/no, short lists inline."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        if math.isinf(v):
            return str(v)
        return f"{v:.4g}" if v != 0 else "0"
    if isinstance(v, (list, tuple)):
        if len(v) > 8:
            return "[" + ", ".join(fmt_value(x) for x in v[:8]) + f", ... ({len(v)} values)]"
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    if v is None:
        return "-"
    return str(v)


def render_map(d: dict[str, Any], indent: int = 0) -> list[str]:
    """Aligned ``key  value`` lines; nested maps become indented blocks."""
    lines: list[str] = []
    width = max((len(str(k)) for k in d), default=0)
    pad = " " * indent
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"{pad}{k}:")
            lines.extend(render_map(v, indent + 2) if v else [f"{pad}  -"])
        else:
            lines.append(f"{pad}{str(k).ljust(width)}  {fmt_value(v)}")
    return lines


_LABEL = 13     # width of the label column of status and watch


def _row(label: str, text: str) -> str:
    return f"{label:<{_LABEL}}{text}"


def _duration(t_s: Any) -> str:
    if not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
        return "-"
    t = int(t_s)
    return f"{t // 3600}:{t // 60 % 60:02d}:{t % 60:02d}" if t >= 3600 else \
        (f"{t // 60}:{t % 60:02d} min" if t >= 60 else f"{t_s:.1f} s")


def _loaded_text(ld: Any) -> str:
    if not isinstance(ld, dict) or not ld:
        return "nothing (use `shaketable ctl load --record ...`)"
    parts = [f"{ld.get('record', '?')}"]
    if "scale" in ld:
        parts[0] += f" x{fmt_value(ld['scale'])}"
    if "controller" in ld:
        parts.append(f"controller {ld['controller']}")
    if "mass_kg" in ld:
        parts.append(f"specimen {fmt_value(ld['mass_kg'])} kg")
    if "n_samples" in ld:
        parts.append(f"{ld['n_samples']} samples")
    if "peak_acc_m_s2" in ld:
        parts.append(f"peak {fmt_value(ld['peak_acc_m_s2'])} m/s^2")
    return ", ".join(parts)


def _run_text(run: Any) -> str | None:
    if not isinstance(run, dict) or not run:
        return None
    k, n = run.get("k"), run.get("n_samples")
    text = str(run.get("run_id", "run"))
    if isinstance(k, int) and isinstance(n, int) and n > 0:
        text += f"  sample {k}/{n} ({100.0 * k / n:.0f} %)"
    if run.get("recording"):
        text += f"  -> {run['recording']}"
    return text


def _last_run_text(run: Any) -> str | None:
    if not isinstance(run, dict) or not run:
        return None
    text = f"{run.get('run_id', 'run')} {run.get('end_reason') or 'ended'}"
    if run.get("n_samples") is not None:
        text += f", {run['n_samples']} samples"
    if run.get("recording"):
        text += f" -> {run['recording']}"
    return text


def _stats_text(name: str, st: Any) -> str | None:
    if not isinstance(st, dict):
        return None
    return (f"{name} p50 {fmt_value(st.get('p50_us'))} / p99 {fmt_value(st.get('p99_us'))} / "
            f"max {fmt_value(st.get('max_us'))} us")


def _trip_text(trip: Any) -> str:
    if not isinstance(trip, dict) or not trip:
        return "none"
    text = str(trip.get("cause", "?"))
    if trip.get("tier"):
        text += f" ({trip['tier']})"
    if isinstance(trip.get("t_s"), (int, float)):
        text += f" at t = {fmt_value(float(trip['t_s']))} s"
    if trip.get("supervisor_cycle") is not None:
        text += f", supervisor cycle {trip['supervisor_cycle']}"
    if trip.get("message"):
        text += f": {trip['message']}"
    return text


def _names(v: Any) -> str:
    return ", ".join(map(str, v)) if isinstance(v, (list, tuple)) and v else "none"


def format_status(reply: P.Reply, full: bool = False) -> str:
    """The ``status`` reply as a short report: state, loaded record and controller, run
    progress, timing statistics, safety and the last trip; ``full`` appends every field."""
    r = dict(reply.result or {})
    head = [reply.state]
    if isinstance(r.get("uptime_s"), (int, float)):
        head.append(f"up {_duration(r['uptime_s'])}")
    if r.get("rate_hz"):
        head.append(f"{r['rate_hz']} Hz")
    if r.get("clock"):
        head.append(f"clock {r['clock']}")
    lines = [_row("state", ", ".join(head))]
    if r.get("loop_alive") is False:
        lines.append(_row("LOOP", f"not running: {r.get('loop_crashed') or 'stopped'}"))
    lines.append(_row("loaded", _loaded_text(r.get("loaded"))))
    for label, text in (("run", _run_text(r.get("run"))), ("last run", _last_run_text(r.get("last_run")))):
        if text:
            lines.append(_row(label, text))
    timing = r.get("timing")
    if isinstance(timing, dict):
        rows = [t for t in (_stats_text("period", timing.get("period")),
                            _stats_text("wake latency", timing.get("wake_latency")),
                            _stats_text("compute", timing.get("compute"))) if t]
        over = [f"{k.replace('_', ' ')} {timing[k]}" for k in ("overruns", "worst_consecutive_overruns", "cycles")
                if k in timing]
        if over:
            rows.append(", ".join(over))
        rows += [f"{k} {fmt_value(v)}" for k, v in timing.items()
                 if k not in ("period", "wake_latency", "compute", "overruns", "consecutive_overruns",
                              "worst_consecutive_overruns", "cycles") and not isinstance(v, dict)]
        for i, text in enumerate(rows):
            lines.append(_row("timing" if i == 0 else "", text))
    safety = r.get("safety") if isinstance(r.get("safety"), dict) else {}
    if safety:
        text = f"flags {_names(safety.get('flags'))}; latched {_names(safety.get('latched'))}"
        if safety.get("hydraulics_off"):
            text += "; HYDRAULICS OFF"
        lines.append(_row("safety", text))
    if r.get("valve_mode"):
        lines.append(_row("valve", str(r["valve_mode"])))
    hyd = r.get("hydraulics")
    if isinstance(hyd, dict) and hyd.get("output"):   # as the driver drives it ("safety" shows the flag)
        lines.append(_row("hydraulics", str(hyd["output"])))
    elif hyd:
        lines.append(_row("hydraulics", str(hyd)))
    for problem in r.get("problems") or ():
        lines.append(_row("PROBLEM", str(problem)))
    trips = safety.get("trips") if isinstance(safety.get("trips"), list) else None
    last_trip = trips[-1] if trips else r.get("last_trip")
    lines.append(_row("last trip", _trip_text(last_trip)))
    if r.get("heartbeat_timeout_s"):
        lines.append(_row("heartbeat", f"a run stops after {fmt_value(r['heartbeat_timeout_s'])} s "
                                       f"without operator traffic"))
    for w in r.get("rt_warnings") or ():
        lines.append(_row("warning", str(w)))
    if full:
        lines.append("all fields:")
        lines.extend(render_map(r, 2))
    return "\n".join(lines)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"mrac": {"gamma": 1}}`` -> ``{"mrac.gamma": 1}``: the names set-params takes."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _select(flat: dict[str, Any], names: list[str] | None) -> dict[str, Any]:
    """Entries named exactly, or by their section prefix (``mrac`` selects ``mrac.*``)."""
    if not names:
        return flat
    return {k: v for k, v in flat.items() if any(k == n or k.startswith(n + ".") for n in names)}


def format_reply(cmd: str, reply: P.Reply, names: list[str] | None = None, full: bool = False,
                 assigned: dict[str, Any] | None = None) -> str:
    """The text printed for a successful command."""
    if cmd == "status":
        return format_status(reply, full)
    result = dict(reply.result or {})
    result.pop("state", None)
    if cmd == "ping":
        return f"service answered; state {reply.state}"
    if cmd == "get_params":
        params = result.get("params", result)
        flat = _select(flatten(params) if isinstance(params, dict) else {}, names)
        lines = []
        if result.get("controller") and not names:
            loaded = result.get("loaded_controller")
            lines.append(f"controller {result['controller']}" + (f" (loaded: {loaded})" if loaded else ""))
        lines.extend(render_map(flat) if flat else ["(no parameters" + (" of that name)" if names else ")")])
        if full and isinstance(result.get("safety_limits"), dict):
            lines.append("safety limits:")
            lines.extend(render_map(result["safety_limits"], 2))
        return "\n".join(lines)
    lines = [f"{cmd}: ok; state {reply.state}"]
    if cmd == "set_params" and isinstance(result.get("params"), dict):
        flat = flatten(result["params"])
        lines.extend(render_map(_select(flat, list(flatten(assigned or {}))) or flat, 2))
    elif cmd == "load":
        lines.append("  " + _loaded_text(result))
        if isinstance(result.get("duration_s"), (int, float)):
            lines.append(f"  duration {_duration(result['duration_s'])}")
    elif result:
        lines.extend(render_map(result, 2))
    return "\n".join(lines)


# -- watch ---------------------------------------------------------------------------------
def _num(v: Any, unit: str = "", width: int = 10) -> str:
    text = fmt_value(float(v)) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"
    return f"{text:>{width}} {unit}".rstrip()


class StateTracker:
    """The service state as ``watch`` shows it, from every source, the newest winning.

    A ``state_changed`` event is the authority at its ``loop_cycle``; a telemetry sample only
    moves the state if it is not older than that event (the service may publish a sample taken
    before a change after the change's event, and in lockstep no sample follows the end of a
    run at all); heartbeats and ping replies are read live, so they always count.
    """

    def __init__(self, state: str = "?"):
        self.state = state
        self._cycle = -1

    def on_telemetry(self, data: dict[str, Any]) -> None:
        cycle = data.get("loop_cycle")
        if isinstance(cycle, int) and cycle >= self._cycle and isinstance(data.get("state"), str):
            self.state, self._cycle = data["state"], cycle

    def on_event(self, data: dict[str, Any]) -> None:
        if data.get("event") == "state_changed" and isinstance(data.get("to"), str):
            self.state = data["to"]
            cycle = data.get("loop_cycle")
            if isinstance(cycle, int):
                self._cycle = max(self._cycle, cycle)

    def on_live(self, state: str) -> None:
        self.state = state


def format_watch(data: dict[str, Any], state: str, age_s: float | None, note: str = "") -> list[str]:
    """The live block, always the same lines: state, time and progress, desired vs measured
    acceleration and their difference, displacement, valve command, adaptive gains, safety.
    ``state`` is the tracked state (:class:`StateTracker`), not the sample's own."""
    d = data
    k, n = d.get("k"), d.get("n_samples")
    progress = f"   sample {k}/{n}" if isinstance(k, int) and isinstance(n, int) and n > 0 else ""
    a_des, a_meas = d.get("acc_des_m_s2"), d.get("acc_meas_m_s2")
    err = (a_meas - a_des) if all(isinstance(x, (int, float)) for x in (a_des, a_meas)) else None
    gains = d.get("gains")
    gains_text = "  ".join(f"{g}={fmt_value(v)}" for g, v in gains.items()) \
        if isinstance(gains, dict) and gains else "-"
    safety = f"flags {_names(d.get('safety_flags'))}; latched {_names(d.get('safety_latched'))}"
    if d.get("overruns"):
        safety += f"; overruns {d['overruns']}"
    telemetry = f"{age_s:.1f} s ago" if age_s is not None else "none yet"
    return [
        _row("state", state),
        _row("time", _num(d.get("t_s"), "s") + progress),
        _row("acc desired", _num(a_des, "m/s^2")),
        _row("acc measured", _num(a_meas, "m/s^2")),
        _row("acc error", _num(err, "m/s^2")),
        _row("displacement", _num(d.get("disp_m"), "m")),
        _row("valve cmd", _num(d.get("valve_cmd_v"), "V")),
        _row("ref scale", _num(d.get("ref_scale"))),
        _row("gains", gains_text),
        _row("safety", safety),
        _row("telemetry", telemetry + (f"   {note}" if note else "")),
    ]


def _watch(args: argparse.Namespace, client, telemetry_endpoint: str, out: TextIO) -> int:
    from controller.service import client as C

    tty = out.isatty()
    sub = client.subscribe(telemetry_endpoint)
    pinger = None
    if args.keepalive > 0:
        # Its own short-timeout client: a silent service must not freeze the display for
        # the full retry budget of the main client.
        pinger = C.OperatorClient(client.endpoint, timeout_s=min(args.timeout, 0.5), retries=0,
                                  curve_secret_key_path=args.curve_secret_key,
                                  curve_server_key=args.curve_server_key)
    try:
        tracker = StateTracker(sub.snapshot.state if sub.snapshot is not None else "?")
        data: dict[str, Any] = {}
        last_data_mono: float | None = None
        last_heartbeat_mono = time.monotonic()
        note = ""
        block_lines = 0
        period_s = 1.0 / max(0.5, args.refresh_hz)
        t_end = None if args.seconds is None else time.monotonic() + args.seconds
        next_draw = time.monotonic()
        next_ping = time.monotonic() + args.keepalive
        if sub.snapshot is not None and not sub.snapshot.ok:
            note = f"status refused: {sub.snapshot.error_code}"
        while t_end is None or time.monotonic() < t_end:
            msg = sub.recv(timeout_s=min(period_s, 0.1))
            now = time.monotonic()
            if msg is not None:
                last_heartbeat_mono = now
                if msg.topic == P.TOPIC_TELEMETRY:
                    data, last_data_mono = msg.data, now
                    tracker.on_telemetry(msg.data)
                elif msg.topic == P.TOPIC_HEARTBEAT:
                    tracker.on_live(str(msg.data.get("state", tracker.state)))
                elif msg.topic.startswith(P.TOPIC_EVENT):
                    tracker.on_event(msg.data)
                    block_lines = _print_above(out, tty, block_lines, format_event(msg))
            if pinger is not None and now >= next_ping:
                next_ping = now + args.keepalive
                try:
                    tracker.on_live(pinger.call("ping").state)
                    note = ""
                except (C.OperatorTimeout, C.OperatorAuthError):
                    note = "service not answering pings"
            if now - last_heartbeat_mono > 3.0:
                note = f"no heartbeat for {now - last_heartbeat_mono:.0f} s"
            if now >= next_draw:
                next_draw = now + period_s
                age = None if last_data_mono is None else now - last_data_mono
                block_lines = _draw(out, tty, block_lines, format_watch(data, tracker.state, age, note))
    except KeyboardInterrupt:
        pass
    finally:
        if pinger is not None:
            pinger.close()
        sub.close()
    if tty:
        print(file=out)
    return EXIT_OK


def format_event(msg: P.PubMessage) -> str:
    d = dict(msg.data)
    kind = d.pop("event", msg.topic.decode(errors="replace"))
    stamp = time.strftime("%H:%M:%S", time.localtime(msg.time_s))
    return f"[{stamp}] {kind}: " + "  ".join(f"{k}={fmt_value(v)}" for k, v in d.items())


def _draw(out: TextIO, tty: bool, previous: int, lines: list[str]) -> int:
    """Redraw the block in place (ANSI: cursor up, clear line); plain lines when not a TTY."""
    if tty:
        if previous:
            out.write(f"\x1b[{previous}F\x1b[J")  # up, then clear: the block may shrink
        out.write("".join(f"\x1b[2K{line}\n" for line in lines))
    else:
        out.write(" | ".join(" ".join(line.split()) for line in lines) + "\n")
    out.flush()
    return len(lines) if tty else 0


def _print_above(out: TextIO, tty: bool, block: int, line: str) -> int:
    """An event line that scrolls above the live block (the block is redrawn below it)."""
    if tty and block:
        out.write(f"\x1b[{block}F\x1b[J")
    out.write(line + "\n")
    out.flush()
    return 0
