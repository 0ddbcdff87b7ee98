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
import sys
import time
from typing import Any, TextIO

from controller.service import protocol as P

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_ANSWER = 0, 1, 2, 3

# ctl action -> wire command.  Actions are spelt with hyphens on the command line.
_SIMPLE = {"arm": "arm", "disarm": "disarm", "start": "start", "stop": "stop",
           "abort": "abort", "reset": "reset", "ping": "ping"}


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
    g.add_argument("--timeout", type=float, default=2.0, metavar="S", help="wait per attempt [s] (default 2)")
    g.add_argument("--retries", type=int, default=2, metavar="N",
                   help="resends after the first attempt (default 2); retries are safe, the "
                        "service executes a request once")
    g.add_argument("--curve-secret-key", default=None, metavar="FILE",
                   help="this console's CURVE secret key (.key_secret), for a CURVE service")
    g.add_argument("--curve-server-key", default=None, metavar="FILE",
                   help="the service's CURVE public key (.key file or z85 text)")

    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    sub.add_parser("status", parents=[common], help="state, loaded record, timing, last trip")
    for name, help_ in (("ping", "check the service answers"),
                        ("arm", "IDLE -> ARMED (valve enabled at hold)"),
                        ("disarm", "ARMED -> IDLE (valve disabled)"),
                        ("start", "ARMED -> RUNNING (play the loaded record)"),
                        ("stop", "RUNNING -> STOPPING (ramp down, then hold)"),
                        ("abort", "any state -> FAULT (valve to hold at once)"),
                        ("reset", "FAULT -> IDLE once the cause is cleared")):
        sub.add_parser(name, parents=[common], help=help_)
    p = sub.add_parser("load", parents=[common], help="load a ground motion and a controller")
    p.add_argument("--record", required=True, help="manifest name (elcentro, kobe, nacc1, ...) or file path")
    p.add_argument("--scale", type=float, default=None, help="amplitude scale [1]")
    p.add_argument("--controller", default=None, help="tvc-paper, tvc-tuned, mrac or mrac+tvc")
    p.add_argument("--mass", type=float, default=None, metavar="KG", dest="mass_kg", help="specimen mass [kg]")
    p = sub.add_parser("get-params", parents=[common], help="show controller and loop parameters")
    p.add_argument("names", nargs="*", help="show only these (default: all)")
    p = sub.add_parser("set-params", parents=[common], help="change parameters: NAME=VALUE ...")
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
    print(format_reply(cmd, reply, names=getattr(args, "names", None)), file=out)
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
    if args.action in _SIMPLE:
        return _SIMPLE[args.action], {}
    if args.action == "status":
        return "status", {}
    if args.action == "load":
        a = {"record": args.record, "scale": args.scale, "controller": args.controller, "mass_kg": args.mass_kg}
        return "load", {k: v for k, v in a.items() if v is not None}
    if args.action == "get-params":
        return "get_params", {}
    if args.action == "set-params":
        return "set_params", {"params": parse_assignments(args.assignments)}
    raise ValueError(f"unknown action {args.action!r}")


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
        if not math.isfinite(v):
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


# Status keys shown first, in this order, under these headings; everything else follows.
_STATUS_ORDER = ("loaded", "run", "timing", "last_trip", "trip")


def format_status(reply: P.Reply) -> str:
    """The ``status`` reply as a short report: state first, then loaded record/controller,
    run progress, timing statistics, the last trip, then anything else the core reports."""
    result = dict(reply.result or {})
    result.pop("state", None)
    lines = [f"state  {reply.state}"]
    simple = {k: v for k, v in result.items() if not isinstance(v, dict)}
    if simple:
        lines.extend(render_map(simple))
    keys = [k for k in _STATUS_ORDER if isinstance(result.get(k), dict)]
    keys += [k for k, v in result.items() if isinstance(v, dict) and k not in keys]
    for k in keys:
        lines.append(f"{k.replace('_', ' ')}:")
        lines.extend(render_map(result[k], 2) if result[k] else ["  -"])
    for k in ("last_trip", "trip"):
        if k in result and result[k] is None:
            lines.append(f"{k.replace('_', ' ')}  none")
    return "\n".join(lines)


def format_reply(cmd: str, reply: P.Reply, names: list[str] | None = None) -> str:
    """The text printed for a successful command."""
    if cmd == "status":
        return format_status(reply)
    result = dict(reply.result or {})
    if cmd == "get_params":
        params = result.get("params", result)
        if names:
            missing = [n for n in names if n not in params]
            params = {n: params[n] for n in names if n in params}
            if missing:
                params["(unknown)"] = ", ".join(missing)
        return "\n".join(render_map(params)) if params else "(no parameters)"
    if cmd == "ping":
        return f"service answered; state {reply.state}"
    lines = [f"{cmd}: ok; state {reply.state}"]
    result.pop("state", None)
    if result:
        lines.extend(render_map(result, 2))
    return "\n".join(lines)


# -- watch ---------------------------------------------------------------------------------
_WATCH_ROWS = (
    ("state", "state", ""),
    ("t_s", "time", "s"),
    ("acc_des_m_s2", "acc desired", "m/s^2"),
    ("acc_meas_m_s2", "acc measured", "m/s^2"),
    ("disp_m", "displacement", "m"),
    ("valve_cmd_v", "valve command", "V"),
)


def format_watch(data: dict[str, Any], state: str, age_s: float | None, note: str = "") -> list[str]:
    """The lines of the live block: state, time, desired vs measured acceleration,
    displacement, valve command, adaptive gains; then any other numeric fields."""
    data_in = data
    data = dict(data)
    data.setdefault("state", state)
    lines = []
    for key, label, unit in _WATCH_ROWS:
        v = data.pop(key, None)
        text = fmt_value(v) if v is not None else "-"
        lines.append(f"{label:<14} {text:>12} {unit}".rstrip())
    a_des, a_meas = data_in.get("acc_des_m_s2"), data_in.get("acc_meas_m_s2")
    if isinstance(a_des, (int, float)) and isinstance(a_meas, (int, float)):
        lines.insert(4, f"{'acc error':<14} {fmt_value(float(a_meas - a_des)):>12} m/s^2")
    gains = data.pop("gains", None)
    if isinstance(gains, dict) and gains:
        lines.append("gains          " + "  ".join(f"{k}={fmt_value(v)}" for k, v in gains.items()))
    else:
        lines.append("gains          -")
    extra = {k: v for k, v in data.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    if extra:
        lines.append("other          " + "  ".join(f"{k}={fmt_value(v)}" for k, v in extra.items()))
    lines.append(("telemetry      " + (f"{age_s:.1f} s ago" if age_s is not None else "none yet")
                  + (f"   {note}" if note else "")))
    return lines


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
        state = sub.snapshot.state if sub.snapshot is not None else "?"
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
                    state = str(msg.data.get("state", state))
                elif msg.topic == P.TOPIC_HEARTBEAT:
                    state = str(msg.data.get("state", state))
                elif msg.topic == P.TOPIC_EVENT:
                    state = str(msg.data.get("state", state))
                    block_lines = _print_above(out, tty, block_lines, format_event(msg))
            if pinger is not None and now >= next_ping:
                next_ping = now + args.keepalive
                try:
                    state = pinger.call("ping").state
                    note = ""
                except (C.OperatorTimeout, C.OperatorAuthError):
                    note = "service not answering pings"
            if now - last_heartbeat_mono > 3.0:
                note = f"no heartbeat for {now - last_heartbeat_mono:.0f} s"
            if now >= next_draw:
                next_draw = now + period_s
                age = None if last_data_mono is None else now - last_data_mono
                block_lines = _draw(out, tty, block_lines, format_watch(data, state, age, note))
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
    kind = d.pop("kind", d.pop("event", "event"))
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
