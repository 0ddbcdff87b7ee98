"""``shaketable demo``: the newcomer's path -- HIL simulator, controller service and an operator.

One command, no arguments needed.  It starts three processes, each in a process group of its
own, with its output in a log file of the run folder (default ``./demo-out/<timestamp>/``)::

    shaketable demo                      the operator (this process)
     |- python -m drivers.unix_can serve          loopback CAN bus (unixcan hub, Unix sockets)
     |- shaketable plant-sim --config plant-sim.toml   the rig's CANopen nodes around the plant
     '- shaketable serve --config service.toml         the controller service, CAN master

and then acts only as an operator would, over the ZeroMQ operator interface
(:class:`controller.service.client.OperatorClient` and its telemetry subscriber): arm, load
the motion, start, watch the telemetry on one updating line, wait for the run to end and the
service to return to ARMED, disarm.  It stops every process (SIGTERM to its group, wait,
SIGKILL only as a last resort), writes the report (``controller.report.write_report``) and
prints the tracking metrics and the paths of the report and of the HDF5 recording.

Lockstep (the default) is deterministic: the plant moves one period per SYNC, as fast as the
transport allows.  ``--realtime`` runs the plant on the simulator's clock and the service on
its timer, as on a control PC.

The CAN bus is a Unix-domain socket named after this process (no IP at all); the service
binds ``tcp://127.0.0.1:*`` and names its endpoints in its ``service_ready`` log line, so two
demos, or a test and a demo, never collide.

No stray processes: children are stopped in a ``finally`` (also on Ctrl-C, SIGTERM, SIGHUP and
errors); each child also gets SIGTERM from the kernel if this process dies without cleaning
up (``setpriv --pdeathsig``, where available), and the CAN hub exits when its stdin closes.

Exit status: 0 when the run completed; 1 when it ended on a safety trip, a process failed or
the time limit passed; 2 for bad options (one line, before any process starts); 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

# Light imports only at module level: `shaketable demo --help` must stay fast.
LOOP_RATES_HZ = (1000, 2000, 4000)
CONTROLLER_KINDS = ("tvc-paper", "tvc-tuned", "mrac", "mrac+tvc")

#: Longest wait for a child to announce readiness [s] (the first start compiles numba kernels).
START_TIMEOUT_S = 90.0
#: Longest wait for a child to exit after SIGTERM before SIGKILL [s], by child name.  The
#: service needs the longest: it ends a run in progress and closes its recording on the way out.
STOP_TIMEOUT_S = {"service": 20.0, "plant simulator": 10.0, "can-bus": 5.0}
#: After Ctrl-C during a run: how long the program stop (reference ramp-down) may take [s].
STOP_RAMP_WAIT_S = 10.0
#: SCHED_FIFO priority of the loop thread in real time (as ``bench loop --priority``); the CAN
#: hub and the simulator's event loop run one and two above it, so that the SYNC's answer
#: preempts the loop's own busy-wait.  Applied where permitted; the normal scheduler otherwise.
REALTIME_PRIORITY = 80
#: Real time: how long a read waits for the SYNC's answer [periods].  On a software bus between
#: processes the answer needs a few process wake-ups (hundreds of microseconds on a shared
#: virtual machine), more than the half period the loop waits by default; an answer later
#: than a period costs an overrun (counted, the missed deadline skipped) instead of a sample
#: with channels missing, which trips the interlock.
REALTIME_READ_TIMEOUT_PERIODS = 1.5


class DemoError(RuntimeError):
    """The demo could not complete (a process failed, a command was refused, time ran out).
    Printed as one line; exit status 1."""


class _Interrupted(Exception):
    """SIGTERM or SIGHUP arrived: unwind through the ``finally`` blocks like Ctrl-C does."""


# -- command line ---------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--record", default="default", metavar="NAME|FILE",
                   help="ground motion: 'default' (built-in synthetic, the default), a manifest "
                        "name (elcentro, kobe, nacc1, ...) or a record file (.AT2, .csv, column text)")
    p.add_argument("--units", help="acceleration units of a column-text/CSV record file "
                                   "(g, m/s^2, cm/s^2, gal); the file itself does not say")
    p.add_argument("--dt", type=float, metavar="S", help="sample interval of a column-text "
                                                         "record file [s]")
    p.add_argument("--mass", type=float, default=0.0, metavar="KG",
                   help="specimen mass on the simulated table [kg] (default 0: bare table)")
    p.add_argument("--controller", default="mrac+tvc", choices=CONTROLLER_KINDS,
                   help="controller kind (default mrac+tvc)")
    p.add_argument("--scale", type=float, default=1.0, help="amplitude scale of the record "
                                                            "(default 1.0)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="run folder for configs, logs, recording and report "
                        "(default ./demo-out/<timestamp>/)")
    p.add_argument("--rate-hz", type=int, default=1000, choices=LOOP_RATES_HZ,
                   help="control and plant rate [Hz] (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the plant (default 0)")
    p.add_argument("--realtime", action="store_true",
                   help="run the plant and the loop in real time instead of lockstep "
                        "(lockstep: deterministic and faster)")
    p.add_argument("--can-channel", metavar="vcanN",
                   help="use this SocketCAN virtual interface (e.g. vcan0, see "
                        "deploy/prepare-control-pc.sh) instead of the loopback unixcan bus")
    p.add_argument("--timeout", type=float, default=600.0, metavar="S",
                   help="wall-clock limit for the whole demo [s] (default 600); on expiry the "
                        "run is stopped and the demo exits 1")


def _check_args(args: argparse.Namespace) -> None:
    """Bad options are one line and exit 2 (cli turns ValueError into that), before anything
    starts."""
    if not (math.isfinite(args.mass) and 0.0 <= args.mass <= 1.0e5):
        raise ValueError(f"--mass must be between 0 and 100000 kg, got {args.mass:g}")
    if not (math.isfinite(args.scale) and 0.0 < args.scale <= 10.0):
        raise ValueError(f"--scale must be > 0 and <= 10, got {args.scale:g}")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ValueError(f"--timeout must be > 0 s, got {args.timeout:g}")
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0):
        raise ValueError(f"--dt must be > 0 s, got {args.dt:g}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.can_channel is not None and not re.fullmatch(r"vcan\d+", args.can_channel):
        # The simulator answers as the valve and sensor nodes: on a real bus (can0) it would
        # impersonate the rig's own nodes.  Only virtual interfaces are safe for a demo.
        raise ValueError(f"--can-channel must be a virtual SocketCAN interface (vcan0, vcan1, ...), "
                         f"got {args.can_channel!r}")


# -- output ---------------------------------------------------------------------------------
class Console:
    """Step lines, plus one updating status line when stdout is a terminal.

    Without a terminal (a test, a CI log) the status line is printed as a plain line every
    10 % of the run instead, so progress stays visible without flooding the log.
    """

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._live = False
        self._last_live = 0.0
        self._last_decile = -1

    def line(self, text: str = "") -> None:
        self._clear_live()
        print(text, file=self.stream, flush=True)

    def step(self, n: int, total: int, label: str, detail: str, seconds: float | None = None) -> None:
        took = f"  ({seconds:.1f} s)" if seconds is not None else ""
        self.line(f"  [{n}/{total}] {label:<20} {detail}{took}")

    def live(self, text: str, fraction: float) -> None:
        now = time.monotonic()
        if self.tty:
            if now - self._last_live < 0.1:  # 10 Hz is readable; 50 Hz only costs terminal time
                return
            self._last_live = now
            width = shutil.get_terminal_size((100, 20)).columns - 1
            self.stream.write("\r" + text[:width].ljust(width))
            self.stream.flush()
            self._live = True
        else:
            decile = int(max(0.0, min(fraction, 1.0)) * 10)
            if decile > self._last_decile:
                self._last_decile = decile
                print(text, file=self.stream, flush=True)

    def _clear_live(self) -> None:
        if self._live:
            width = shutil.get_terminal_size((100, 20)).columns - 1
            self.stream.write("\r" + " " * width + "\r")
            self.stream.flush()
            self._live = False


# -- child processes ------------------------------------------------------------------------
def _shaketable_argv() -> list[str]:
    """The console script beside this interpreter (readable in ps), else ``python -m``."""
    script = Path(sys.executable).with_name("shaketable")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "controller.cli"]


def _pdeathsig_prefix() -> list[str]:
    # If this process is killed outright (SIGKILL, OOM), its finally never runs; the kernel
    # then sends the children SIGTERM, and they stop cleanly on their own.  setpriv (util-linux)
    # sets that flag between fork and exec, which Python's preexec_fn cannot do safely once
    # numpy's thread pool exists.
    setpriv = shutil.which("setpriv")
    if setpriv and sys.platform.startswith("linux"):
        return [setpriv, "--pdeathsig", "TERM", "--"]
    return []


class Child:
    """One child process in its own process group, its stdout and stderr in one log file.

    Its own group keeps a terminal's Ctrl-C away from it, so the demo can stop the processes
    in order (service first: it puts the valve safe and closes the recording while the bus is
    still there), and lets :meth:`stop` reach anything the child itself started.
    """

    def __init__(self, name: str, argv: list[str], log_path: Path, cwd: Path, *,
                 lease_stdin: bool = False):
        self.name = name
        self.log_path = log_path
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._log = open(log_path, "w")
        try:
            self.proc = subprocess.Popen(
                _pdeathsig_prefix() + argv, cwd=cwd, env=env, stdout=self._log,
                stderr=subprocess.STDOUT, stdin=subprocess.PIPE if lease_stdin else subprocess.DEVNULL,
                start_new_session=True)
        except OSError as exc:
            self._log.close()
            raise DemoError(f"cannot start the {name}: {exc}") from None
        self.pid = self.proc.pid
        self._read_pos = 0
        self._partial = ""

    def new_lines(self) -> list[str]:
        """Complete lines written to the log since the last call."""
        try:
            with open(self.log_path, "r", errors="replace") as fh:
                fh.seek(self._read_pos)
                chunk = fh.read()
                self._read_pos = fh.tell()
        except OSError:
            return []
        text = self._partial + chunk
        lines = text.split("\n")
        self._partial = lines.pop()
        return lines

    def wait_for(self, match: Callable[[str], Any], what: str, deadline: float,
                 on_wait: Callable[[float], None] | None = None) -> Any:
        """The first truthy ``match(line)`` of the log; DemoError if the child exits or the
        deadline passes first."""
        t0 = time.monotonic()
        next_note = t0 + 10.0
        while True:
            for line in self.new_lines():
                got = match(line)
                if got:
                    return got
            if self.proc.poll() is not None:
                raise DemoError(f"the {self.name} exited (status {self.proc.returncode}) before "
                                f"{what}: {self.last_words()} (log: {self.log_path})")
            now = time.monotonic()
            if now > deadline:
                raise DemoError(f"the {self.name} did not report {what} in {now - t0:.0f} s "
                                f"(log: {self.log_path})")
            if on_wait is not None and now >= next_note:
                on_wait(now - t0)
                next_note = now + 10.0
            time.sleep(0.05)

    def last_words(self, n: int = 3) -> str:
        """The last non-empty log lines, joined into one (for one-line errors)."""
        try:
            lines = [ln.strip() for ln in self.log_path.read_text(errors="replace").splitlines()
                     if ln.strip()]
        except OSError:
            return "no log"
        return " | ".join(lines[-n:])[-600:] or "no output"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float) -> int | None:
        """SIGTERM to the group, wait; SIGKILL to the group only as a last resort.

        Returns the exit status (negative: killed by that signal)."""
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()  # the CAN server's lease: it exits when stdin closes
            except OSError:
                pass
        if self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                try:
                    self.proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    pass
        # Whatever the child started in its group goes with it (the group id is its pid).
        self._signal(signal.SIGKILL, quiet=True)
        self._log.close()
        return self.proc.returncode

    def _signal(self, sig: int, quiet: bool = False) -> None:
        try:
            os.killpg(self.pid, sig)
        except ProcessLookupError:
            pass
        except PermissionError:
            if not quiet:
                self.proc.send_signal(sig)


# -- configuration files --------------------------------------------------------------------
def _toml_str(s: str) -> str:
    return json.dumps(str(s))  # a JSON string is a valid TOML basic string


def _interface(args: argparse.Namespace) -> str:
    return "socketcan" if args.can_channel else "unixcan"


def plant_sim_toml(url: str, args: argparse.Namespace) -> str:
    mode = "realtime" if args.realtime else "lockstep"
    return f"""\
# Written by `shaketable demo`: the HIL plant simulator on the demo's CAN bus.
[transport]
interface = "{_interface(args)}"
channel = {_toml_str(url)}
bitrate = 1000000

[plant]
rate_hz = {float(args.rate_hz)!r}
seed = {int(args.seed)}
specimen_mass_kg = {float(args.mass)!r}

[hil]
mode = "{mode}"
"""


def service_toml(url: str, args: argparse.Namespace, recordings: Path,
                 records_dir: Path | None = None) -> str:
    from drivers import rig as rig_module

    # Lockstep: each driver read sends one SYNC and the simulator advances one period.
    # Real time: the simulator keeps its own clock and the loop runs on the OS timer.
    clock = "timer" if args.realtime else "lockstep"
    return f"""\
# Written by `shaketable demo`: the controller service as the CAN master of the HIL simulator.
[loop]
rate_hz = {int(args.rate_hz)}
clock = "{clock}"
sched_fifo_priority = {REALTIME_PRIORITY if args.realtime else 0}
{"read_timeout_s = " + repr(REALTIME_READ_TIMEOUT_PERIODS / args.rate_hz) if args.realtime else ""}

[driver]
backend = "can"

[driver.can]
interface = "{_interface(args)}"
channel = {_toml_str(url)}
bitrate = 1000000
lockstep = {"false" if args.realtime else "true"}

[rig]
path = {_toml_str(str(rig_module.DEFAULT_RIG_PATH))}

[controller]
kind = "{args.controller}"
{"" if records_dir is None else f"records_dir = {_toml_str(records_dir)}"}

[recording]
dir = {_toml_str(recordings)}

[operator]
# "*": the OS picks free ports; the service names them in its service_ready log line.
command_endpoint = "tcp://127.0.0.1:*"
telemetry_endpoint = "tcp://127.0.0.1:*"
telemetry_rate_hz = 50.0

[logging]
format = "json"
"""


# -- the motion -----------------------------------------------------------------------------
def prepare_record(args: argparse.Namespace, run_dir: Path | None) -> str:
    """What to send as ``load``'s ``record``, after checking the record here first.

    The record is read, prepared and checked against the table with the specimen mass before
    any process starts, so a bad file is one line at once.  This is also the only place the
    mass is known: the service's ``load`` takes ``mass_kg`` for its in-process plant only,
    and here the plant is the simulator's.

    ``load`` has no units/dt arguments, so a text record given with --units/--dt is written
    as a self-describing CSV (``time (s),acc (m/s^2)``) into the run folder and that file is
    loaded; the service then prepares and checks it exactly as any record.
    """
    from controller import motion
    from drivers.rig import default_rig

    spec = str(args.record)
    is_file = Path(spec).suffix != "" or Path(spec).exists()
    if is_file:
        # Absolute: the service reads it from its own working directory, the run folder.
        spec = str(Path(spec).expanduser().resolve())
    if not is_file and (args.units or args.dt):
        raise ValueError("--units and --dt apply to a record file, not to a motion name")
    try:
        gm = motion.resolve(spec, dt_s=args.dt, units=args.units)
    except motion.RecordError as exc:
        if "give dt_s" in str(exc):
            raise motion.RecordError(f"{exc} (options --dt S and --units U)") from None
        raise
    prepared = motion.prepare(gm, float(args.rate_hz), scale=args.scale)
    motion.check_feasibility(prepared, default_rig(), args.mass)
    if not is_file:
        return spec
    if (args.units or args.dt) and run_dir is not None:
        return str(write_motion_csv(gm, run_dir / "motion"))
    return spec


def write_motion_csv(gm: Any, folder: Path) -> Path:
    """The ground motion as CSV with a time column and units in the header (exact floats)."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{gm.name}.csv"
    with open(path, "w") as fh:
        fh.write(f"# {gm.name}: written by shaketable demo from {gm.provenance.get('file', '?')}\n")
        fh.write("time (s),acc (m/s^2)\n")
        for i, a in enumerate(gm.acc_m_s2):
            fh.write(f"{i * gm.dt_s!r},{float(a)!r}\n")
    return path


def _run_folder(out: Path | None) -> Path:
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file in the way, no permission: the user's to fix
            raise ValueError(f"--out {out}: cannot create the run folder ({exc.strerror or exc})") from None
        return out
    base = Path("demo-out")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for i in range(1, 1000):
        d = base / (stamp if i == 1 else f"{stamp}-{i}")
        try:
            d.mkdir(parents=True)  # exist_ok=False: two demos started in one second differ
            return d
        except FileExistsError:
            if d.is_dir():
                continue
            raise ValueError(f"{d}: cannot create the run folder (a file is in the way)") from None
        except OSError as exc:
            raise ValueError(f"{d}: cannot create the run folder ({exc.strerror or exc}); "
                             "give --out DIR") from None
    raise DemoError(f"cannot create a run folder under {base}")


# -- the operator side ----------------------------------------------------------------------
def _live_text(d: dict, dt_s: float, rtf: float | None) -> tuple[str, float]:
    n = int(d.get("n_samples") or 0)
    k = int(d.get("k") or 0)
    frac = k / n if n else 0.0
    total_s = n * dt_s
    rt = f"  {rtf:4.2f}x real time" if rtf else ""

    def num(key: str) -> float:  # null (no sample that cycle) shows as nan
        v = d.get(key)
        return float("nan") if v is None else float(v)

    text = (f"        {str(d.get('state', '?')):<8} t {num('t_s'):6.2f}/{total_s:.2f} s "
            f"{100 * min(frac, 1.0):3.0f}%  acc des {num('acc_des_m_s2'):+6.3f} "
            f"meas {num('acc_meas_m_s2'):+6.3f} m/s^2  disp "
            f"{1000 * num('disp_m'):+6.1f} mm  valve {num('valve_cmd_v'):+5.2f} V{rt}")
    return text, frac


class Operator:
    """The demo's operator: an OperatorClient and its telemetry subscriber, one thread."""

    def __init__(self, command_endpoint: str, telemetry_endpoint: str):
        from controller.service import protocol as P
        from controller.service.client import OperatorClient

        self.P = P
        # Lockstep `start` re-opens the CAN driver (SDO start-up of three nodes), and `load`
        # prepares the record: allow them seconds, not the console's usual fraction.
        self.client = OperatorClient(command_endpoint, timeout_s=15.0, retries=1)
        try:
            self.sub = self.client.subscribe(telemetry_endpoint,
                                             topics=(P.TOPIC_TELEMETRY, P.TOPIC_EVENT))
        except BaseException:
            self.client.close()
            raise

    def check(self, cmd: str, **args: Any) -> dict:
        from controller.service.client import CommandRefused, OperatorClientError

        try:
            return self.client.check(cmd, **args)
        except CommandRefused as exc:
            why = self.fault_causes() if exc.reply.state == "FAULT" else ""
            raise DemoError(f"the service refused {cmd}: {exc.code}: {exc.message}{why}") from None
        except OperatorClientError as exc:
            raise DemoError(f"{cmd}: {exc}") from None

    def fault_causes(self) -> str:
        """'; tripped: cause (message), ...' from the status snapshot, for one-line errors."""
        try:
            reply = self.client.call("status")
            trips = (reply.result or {}).get("safety", {}).get("trips", []) if reply.ok else []
        except Exception:
            return ""
        seen = []
        for t in trips:
            text = f"{t.get('cause')} ({t.get('message')})"
            if text not in seen:
                seen.append(text)
        return f"; tripped: {', '.join(seen)}" if seen else ""

    def close(self) -> None:
        try:
            self.sub.close()
        finally:
            self.client.close()


def watch_run(op: Operator, run_id: str, console: Console, dt_s: float, deadline: float,
              children: list[Child]) -> dict:
    """Show telemetry until the run ends; its ``run_ended`` event data.

    The events are the primary signal; a ``status`` poll every 2 s is the fallback should a
    publication be lost (PUB/SUB may drop under load), so the demo never waits forever.
    """
    P = op.P
    t_wall0 = time.monotonic()
    next_poll = t_wall0 + 2.0
    last_t_s = 0.0
    while True:
        now = time.monotonic()
        if now > deadline:
            raise TimeoutError("the run did not end before the --timeout")
        for c in children:
            if not c.alive():
                raise DemoError(f"the {c.name} exited during the run (status {c.proc.returncode}): "
                                f"{c.last_words()} (log: {c.log_path})")
        msg = op.sub.recv(0.2)
        if msg is not None:
            d = msg.data
            if msg.topic == P.TOPIC_TELEMETRY:
                t_s = d.get("t_s")   # null in a frame of a cycle whose sample did not arrive
                last_t_s = float(t_s) if t_s is not None else last_t_s
                wall = time.monotonic() - t_wall0
                text, frac = _live_text(d, dt_s, last_t_s / wall if wall > 0.5 else None)
                console.live(text, frac)
            elif msg.topic.startswith(P.TOPIC_EVENT):
                name = d.get("event")
                if name == "state_changed":
                    console.line(f"        t {float(d.get('t_s', 0.0)):6.2f} s  {d.get('from')} -> "
                                 f"{d.get('to')} ({d.get('why', '')})")
                elif name == "safety_trip":
                    console.line(f"        SAFETY TRIP: {_trip_text(d)}")
                elif name == "run_ended" and d.get("run_id") == run_id:
                    return dict(d)
        if time.monotonic() >= next_poll:
            next_poll = time.monotonic() + 2.0
            st = op.check("status")
            last = st.get("last_run") or {}
            if last.get("run_id") == run_id and st.get("state") not in ("RUNNING", "STOPPING"):
                return dict(last)


def _trip_text(d: dict) -> str:
    parts = [str(d.get(k)) for k in ("cause", "tier", "message") if d.get(k)]
    return ", ".join(parts) or json.dumps(d, default=str)[:200]


def wait_state(op: Operator, states: tuple[str, ...], timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        st = op.check("status").get("state", "?")
        if st in states or time.monotonic() > deadline:
            return st
        time.sleep(0.1)


def _ready_json(marker: str) -> Callable[[str], dict | None]:
    def match(line: str) -> dict | None:
        if marker not in line:
            return None
        try:
            d = json.loads(line[line.index("{"):])
        except (ValueError, json.JSONDecodeError):
            return None
        return d if isinstance(d, dict) else None
    return match


def _set_fifo(pid: int, priority: int) -> None:
    """SCHED_FIFO for the main thread of ``pid`` -- the simulator's event loop, which answers
    every SYNC -- where permitted (it only narrows the timing spread; the demo runs without)."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        pass


# -- the demo -------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    _check_args(args)
    console = Console()
    t_start = time.monotonic()
    deadline = t_start + args.timeout
    mode = "real time" if args.realtime else "lockstep"
    console.line(f"shaketable demo: HIL {mode}, record {args.record}, {args.controller}, "
                 f"{args.mass:g} kg, scale {args.scale:g}, {args.rate_hz} Hz")
    # Fail fast on the record, before a folder or a process exists.
    record_arg = prepare_record(args, None)
    run_dir = _run_folder(args.out).resolve()
    if args.units or args.dt:
        record_arg = prepare_record(args, run_dir)
    dt_s = 1.0 / args.rate_hz
    console.line(f"  run folder          {run_dir}")

    children: list[Child] = []
    old_handlers = {}

    def _on_signal(signum: int, _frame: Any) -> None:
        raise _Interrupted(signal.Signals(signum).name)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        old_handlers[sig] = signal.signal(sig, _on_signal)
    result: dict[str, Any] = {}
    rc = 0
    interrupted = False
    try:
        _operate(args, console, run_dir, record_arg, dt_s, deadline, children, result)
    except (KeyboardInterrupt, _Interrupted) as exc:
        interrupted = True
        console.line(f"  interrupted ({str(exc) or 'Ctrl-C'}): stopping the run and the processes")
        _graceful_stop(result.get("operator"), console)
        rc = 130
    except TimeoutError as exc:
        console.line(f"  {exc}: stopping the run")
        _graceful_stop(result.get("operator"), console)
        console.line(f"shaketable demo: error: {exc} ({args.timeout:g} s)")
        rc = 1
    except DemoError as exc:
        hint = ""
        if args.realtime and not args.can_channel and re.search(r"stale|overrun", str(exc)):
            hint = (" -- in real time every SYNC must be answered within one period; on a "
                    "busy machine use lockstep (the default), or --can-channel vcan0 on a "
                    "control PC")
        console.line(f"shaketable demo: error: {exc}{hint}")
        rc = 1
    finally:
        op = result.get("operator")
        # A second Ctrl-C (or a SIGTERM) must not cut the shutdown short and leave processes
        # behind; it is bounded by the stop timeouts, and SIGKILL still works (pdeathsig).
        prev_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        for sig in old_handlers:
            signal.signal(sig, signal.SIG_IGN)
        try:
            if op is not None:
                try:
                    op.close()
                except Exception:
                    pass
            _shutdown(children, console)
        finally:
            signal.signal(signal.SIGINT, prev_int)
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
    if rc != 0 or interrupted:
        return rc
    return _report(result, run_dir, console, t_start)


def _operate(args: argparse.Namespace, console: Console, run_dir: Path, record_arg: str,
             dt_s: float, deadline: float, children: list[Child], result: dict) -> None:
    """Start the processes, then act as the operator.  Children and the operator are put into
    ``children`` / ``result`` as soon as they exist, so the caller can always clean up."""
    total = 6
    argv = _shaketable_argv()

    def note(what: str) -> Callable[[float], None]:
        return lambda s: console.line(f"        ... still waiting for the {what} ({s:.0f} s)")

    # 1. The CAN bus: a unixcan hub (Unix-domain sockets, a channel name unique to this
    #    demo), or a virtual SocketCAN interface the control PC already has.
    t0 = time.monotonic()
    if args.can_channel:
        url = args.can_channel
        if not Path("/sys/class/net", url).exists():
            raise DemoError(f"no network interface {url}: create it with "
                            f"deploy/prepare-control-pc.sh --hil (modprobe vcan; ip link add dev "
                            f"{url} type vcan; ip link set up {url})")
        console.step(1, total, "CAN bus", f"socketcan {url}", time.monotonic() - t0)
    else:
        channel = f"shaketable-demo-{os.getpid()}"
        can_bus = Child("can-bus", [sys.executable, "-m", "drivers.unix_can", "serve",
                                    "--channel", channel, "--priority",
                                    str(REALTIME_PRIORITY + 2 if args.realtime else 0)],
                        run_dir / "can-bus.log", run_dir, lease_stdin=True)
        children.append(can_bus)
        url = can_bus.wait_for(lambda ln: ln.strip() if ln.strip() == channel else None,
                               "its URL", min(deadline, time.monotonic() + START_TIMEOUT_S))
        console.step(1, total, "CAN loopback bus", f"{url}  pid {can_bus.pid}",
                     time.monotonic() - t0)

    # 2. The plant simulator: the valve, LVDT and accelerometer CANopen nodes.
    t0 = time.monotonic()
    plant_cfg = run_dir / "plant-sim.toml"
    plant_cfg.write_text(plant_sim_toml(url, args))
    plant = Child("plant simulator", argv + ["plant-sim", "--config", str(plant_cfg),
                                             "--stats-out", str(run_dir / "plant-sim-stats.json")],
                  run_dir / "plant-sim.log", run_dir)
    children.append(plant)
    ready = plant.wait_for(_ready_json('"ready"'), "ready",
                           min(deadline, time.monotonic() + START_TIMEOUT_S), note("plant simulator"))
    if args.realtime:
        _set_fifo(plant.pid, REALTIME_PRIORITY + 1)
    console.step(2, total, "plant simulator", f"{ready.get('mode', '?')}, {args.mass:g} kg, "
                 f"nodes {ready.get('nodes', {})}  pid {plant.pid}", time.monotonic() - t0)

    # 3. The controller service, the CAN master.
    t0 = time.monotonic()
    svc_cfg = run_dir / "service.toml"
    # The service reads record files only from its records directory: a file record's own.
    record_file = Path(record_arg) if Path(record_arg).is_absolute() else None
    if record_file is not None:
        record_arg = record_file.name
    svc_cfg.write_text(service_toml(url, args, run_dir / "recordings",
                                    record_file.parent if record_file is not None else None))
    service = Child("service", argv + ["serve", "--config", str(svc_cfg)],
                    run_dir / "service.log", run_dir)
    children.append(service)
    ready = service.wait_for(_ready_json("service_ready"), "service_ready",
                             min(deadline, time.monotonic() + START_TIMEOUT_S), note("service"))
    cmd_ep, tel_ep = ready.get("command_endpoint"), ready.get("telemetry_endpoint")
    if not (isinstance(cmd_ep, str) and isinstance(tel_ep, str)):
        raise DemoError(f"service_ready names no endpoints: {ready}")
    op = Operator(cmd_ep, tel_ep)
    result["operator"] = op
    state = op.sub.snapshot.state if op.sub.snapshot is not None else "?"
    console.step(3, total, "controller service", f"{cmd_ep}, telemetry {tel_ep}, {state}  "
                 f"pid {service.pid}", time.monotonic() - t0)

    # 4. Arm (valve enabled in HOLD), then load the motion.
    t0 = time.monotonic()
    if state == "FAULT":
        raise DemoError(f"the service started in FAULT{op.fault_causes()} (log: {service.log_path})")
    op.check("arm")
    loaded = op.check("load", record=record_arg, scale=float(args.scale), controller=args.controller,
                      mass_kg=float(args.mass))
    console.step(4, total, "arm, load", f"{loaded.get('record')}: {loaded.get('duration_s', 0):.2f} s, "
                 f"peak {loaded.get('peak_acc_m_s2', 0):.2f} m/s^2, {loaded.get('controller')} "
                 f"-> {loaded.get('state')}", time.monotonic() - t0)

    # 5. Start, and watch until the run has ended and the service is back in ARMED.
    while op.sub.recv(0.0) is not None:
        pass  # what was published before the start (arm, load) is already on screen
    t0 = time.monotonic()
    started = op.check("start")
    run_id = str(started.get("run_id"))
    result["recording"] = started.get("recording")
    console.step(5, total, "start", f"{run_id}, recording {started.get('recording')}")
    ended = watch_run(op, run_id, console, dt_s, deadline, children)
    wall = time.monotonic() - t0
    result["ended"] = ended
    result["recording"] = ended.get("recording") or result.get("recording")
    n = int(ended.get("n_samples") or 0)
    sim_s = n * dt_s
    console.line(f"        run ended: {ended.get('end_reason')}, {n} samples ({sim_s:.2f} s simulated) "
                 f"in {wall:.1f} s wall ({sim_s / wall if wall > 0 else 0:.2f}x real time)")
    trips = ended.get("trips") or []
    for t in trips:
        console.line(f"        trip: {_trip_text(t) if isinstance(t, dict) else t}")

    # 6. Back to ARMED after the stop ramp, then disarm.
    t0 = time.monotonic()
    state = wait_state(op, ("ARMED", "FAULT", "IDLE"), 15.0)
    if state == "ARMED":
        state = op.check("disarm").get("state", "?")
    console.step(6, total, "disarm", state, time.monotonic() - t0)
    result["final_state"] = state
    if trips or state == "FAULT" or ended.get("end_reason") not in ("completed", "stopped"):
        result["failed"] = f"the run ended {ended.get('end_reason')!r} in state {state}"


def _graceful_stop(op: Operator | None, console: Console) -> None:
    """Ask for a program stop (reference ramped to zero) before the processes go.  A SIGTERM
    to the service would also put the valve safe, but abruptly (HOLD in mid-motion)."""
    if op is None:
        return
    try:
        st = op.client.call("status")
        if st.ok and st.state == "RUNNING":
            op.client.call("stop")
            console.line("        stop sent: ramping the reference down ...")
            wait_state(op, ("ARMED", "FAULT", "IDLE"), STOP_RAMP_WAIT_S)
        if op.client.call("status").state == "ARMED":
            op.client.call("disarm")
    except (KeyboardInterrupt, _Interrupted):
        console.line("        second interrupt: not waiting for the stop ramp")
    except Exception as exc:  # the service may be gone already; shutting down goes on
        console.line(f"        could not stop the run over ZeroMQ ({exc})")


def _shutdown(children: list[Child], console: Console) -> None:
    """Service first (valve safe, recording closed while the bus still exists), then the
    simulator, then the bus: the reverse of the start order."""
    if not children:
        return
    t0 = time.monotonic()
    codes = []
    for c in reversed(children):
        try:
            rc = c.stop(STOP_TIMEOUT_S.get(c.name, 10.0))
        except Exception as exc:  # keep stopping the others
            rc = None
            console.line(f"        could not stop the {c.name} (pid {c.pid}): {exc}")
        codes.append(f"{c.name} {rc}")
        if rc not in (0, None, -signal.SIGTERM):
            console.line(f"        the {c.name} exited with status {rc}: {c.last_words(2)} "
                         f"(log: {c.log_path})")
    console.line(f"        stopped {len(children)} process(es): {', '.join(codes)}  "
                 f"({time.monotonic() - t0:.1f} s)")


def _final_displacement_m(rec_path: Path) -> float | None:
    """The table's displacement in the recording's last row (None if it cannot be read)."""
    from controller.service.recorder import read_recording

    try:
        disp_m = read_recording(rec_path)["disp_m"]
    except (OSError, KeyError, ValueError):
        return None
    return float(disp_m[-1]) if len(disp_m) else None


def _report(result: dict, run_dir: Path, console: Console, t_start: float) -> int:
    from controller.report import write_report

    rec = result.get("recording")
    if not rec or not Path(rec).is_file():
        console.line(f"shaketable demo: error: no recording was written ({rec})")
        return 1
    rec_path = Path(rec)
    out = run_dir / "report"
    t0 = time.monotonic()
    try:
        m = write_report(rec_path, out)
    except (ValueError, OSError) as exc:  # ReportError is a ValueError
        console.line(f"shaketable demo: error: the report failed: {exc} (recording: {rec_path})")
        return 1
    pngs = sorted(p.name for p in out.glob("*.png"))
    summary = {"metrics": m, "recording": str(rec_path), "report": str(out / "report.md"),
               "figures": [str(out / p) for p in pngs], "run_ended": result.get("ended"),
               "final_state": result.get("final_state")}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    console.line(f"  metrics and figures written in {time.monotonic() - t0:.1f} s")
    console.line("results")
    console.line(f"  NRMS (time domain)    {m['nrms_time_pct']:.3f} %")
    console.line(f"  frequency error       {m['freq_error']:.4g} g^2/Hz")
    console.line(f"  peak error            {m['peak_error_pct']:.3f} %")
    conv = m["convergence_s"]
    console.line("  convergence time      " + (f"{conv:.2f} s" if math.isfinite(conv) else
                                              "not settled (NaN: the error did not settle to 2x "
                                              "its final level)"))
    console.line(f"  peak displacement     {1000 * m['peak_disp_m']:.1f} mm, peak valve command "
                 f"{m['peak_valve_cmd_v']:.2f} V")
    final_disp_m = _final_displacement_m(rec_path)
    if final_disp_m is not None:
        # The live line stops at the end of the motion; the return to centre follows it.
        console.line(f"  table at the end      {1000 * final_disp_m:+.2f} mm from centre "
                     "(last recorded sample, after the return to centre)")
    console.line(f"  report                {out / 'report.md'}")
    console.line(f"  figures               {', '.join(pngs)}")
    console.line(f"  recording             {rec_path}")
    console.line(f"  logs                  {run_dir}/service.log, plant-sim.log, can-bus.log")
    console.line(f"done in {time.monotonic() - t_start:.1f} s")
    if result.get("failed"):
        console.line(f"shaketable demo: error: {result['failed']}")
        return 1
    return 0
