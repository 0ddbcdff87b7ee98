"""``shaketable bench can``: CAN exchange cost, HIL lockstep throughput, real-time mode.

Figures (medians and percentiles, because the machine is noisy), written as JSON.  The
top-level figures are those of the default loopback transport, ``unixcan``
(:mod:`drivers.unix_can`: Unix-domain sockets through a hub process):

``cycle_us_p50`` / ``cycle_us_p99``
    one cycle of the master's cyclic path -- ``CanOpenDriver._write`` (encode + send the
    RPDO) and ``CanOpenDriver._read`` (send SYNC, receive and decode the three TPDOs) -- against
    a responder process that answers each SYNC at once with pre-built TPDOs.
``round_trip_us_p50`` / ``_p99``
    one frame out and one back (echo by the responder process).
``lockstep_cycles_per_s``
    the master against the HIL simulator process in lockstep mode (plant step included).
``realtime_1khz``
    the master at 1 kHz with absolute deadlines against the simulator in real-time mode:
    achieved rate (cycles with a complete sample per second: skipped deadlines, failed reads
    and samples with channels missing count against it; ``loop_rate_hz`` counts every
    cycle), overruns, wake latency and busy time of the loop, wake latency of the
    simulator's own clock.
``transports``
    the same figures per transport: ``unixcan``, ``remote`` (python-can-remote over a
    WebSocket on 127.0.0.1) and python-can's in-process ``virtual`` bus (exchange figures only,
    responder in a thread).

``--priority N`` runs the master, the hub, the responder and the simulator's event loop under
SCHED_FIFO while measuring, as ``bench loop --priority`` does for the loop.

The responder mode (``python -m drivers.bench responder --interface I --channel C``) is the
echo and TPDO peer used above.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from drivers import wire
from drivers.canopen import protocol as P

ECHO_REQUEST = 0x7E0
ECHO_REPLY = 0x7E1


def _pct(samples_s, scale: float = 1e6) -> dict:
    v = np.asarray(samples_s) * scale
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max()), "n": int(v.size)}


class Responder:
    """Answers SYNC with the three TPDOs (pre-built) and echoes 0x7E0 as 0x7E1."""

    def __init__(self, bus, valve: int = P.DEFAULT_VALVE_NODE_ID, lvdt: int = P.DEFAULT_LVDT_NODE_ID,
                 accel: int = P.DEFAULT_ACCEL_NODE_ID):
        import can

        def frame(cob, data):
            return can.Message(arbitration_id=cob, data=data, is_extended_id=False)

        self.bus = bus
        self.tpdos = (frame(P.COB_TPDO1_BASE + valve, P.VALVE_TPDO.pack(P.ValveState.DISABLED.status_word, 0,
                                                                         wire.encode_dp(1.0e5))),
                      frame(P.COB_TPDO1_BASE + lvdt, P.SENSOR_TPDO.pack(wire.encode_disp(1.0e-3))),
                      frame(P.COB_TPDO1_BASE + accel, P.SENSOR_TPDO.pack(wire.encode_acc(0.5))))
        self.echo = frame(ECHO_REPLY, bytes(8))
        self.stop = threading.Event()

    def serve(self) -> None:
        send, recv = self.bus.send, self.bus.recv
        while not self.stop.is_set():
            m = recv(0.1)
            if m is None:
                continue
            if m.arbitration_id == P.COB_SYNC:
                for t in self.tpdos:
                    send(t)
            elif m.arbitration_id == ECHO_REQUEST:
                send(self.echo)


def _bare_master(interface: str, channel, rate_hz: float = 1000.0):
    """A CanOpenDriver whose cyclic path runs against a Responder (no SDO start-up, no heartbeat)."""
    from drivers.base import ValveMode
    from drivers.can_transport import open_bus
    from drivers.canopen.master import CanOpenDriver

    d = CanOpenDriver(rate_hz=rate_hz, interface=interface, channel=channel, heartbeat_period_ms=1000,
                      heartbeat_timeout_ms=60000)
    d._bus = open_bus(interface, channel)
    d._build_frames()
    now = time.monotonic()
    for n in d.nodes:
        n.hb_t = now + 3600.0  # the responder sends no heartbeats; do not call it silent
    d.is_open = True
    d.mode = ValveMode.DISABLED
    return d


def measure_exchange(d, cycles: int, timeout_s: float = 0.5) -> dict:
    """Wall time of write + read per cycle (the cyclic path of the real driver)."""
    write, read = d._write, d._read
    for _ in range(200):  # warm-up: caches, the responder's first frames
        write(0.1)
        read(timeout_s)
    t = np.empty(cycles)
    pc = time.perf_counter
    for k in range(cycles):
        t0 = pc()
        write(0.1)
        s = read(timeout_s)
        t[k] = pc() - t0
    assert s.valid == 7, "responder frames were not all received"
    return _pct(t)


def measure_round_trip(bus, n: int) -> dict:
    import can

    msg = can.Message(arbitration_id=ECHO_REQUEST, data=bytes(8), is_extended_id=False)
    t = np.empty(n)
    pc = time.perf_counter
    for k in range(n + 100):
        t0 = pc()
        bus.send(msg)
        while True:
            r = bus.recv(1.0)
            if r is None:
                raise RuntimeError("echo peer did not answer")
            if r.arbitration_id == ECHO_REPLY:
                break
        if k >= 100:
            t[k - 100] = pc() - t0
    return _pct(t)


def _responder_process(interface: str, channel: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "drivers.bench", "responder", "--interface", interface,
                          "--channel", channel], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "ready":
        p.kill()
        raise RuntimeError("bench responder did not start")
    return p


def bench_exchange(interface: str, channel: str, cycles: int, priority: int = 0) -> dict:
    """Cycle and round-trip figures against a responder in another process."""
    from drivers.can_transport import open_bus

    resp = _responder_process(interface, channel)
    try:
        d = _bare_master(interface, channel)
        bus = open_bus(interface, channel)
        try:
            with _fifo(priority, resp.pid):
                out = {"cycle_us": measure_exchange(d, cycles)}
                out["round_trip_us"] = measure_round_trip(bus, min(cycles, 3000))
        finally:
            d._bus.shutdown()
            bus.shutdown()
    finally:
        resp.terminate()
        resp.wait(10)
    return out


def bench_virtual(cycles: int) -> dict:
    from drivers.can_transport import open_bus

    channel = f"bench-{os.getpid()}"
    r = Responder(open_bus("virtual", channel))
    th = threading.Thread(target=r.serve, daemon=True)
    th.start()
    try:
        d = _bare_master("virtual", channel)
        try:
            out = {"cycle_us": measure_exchange(d, cycles)}
            out["round_trip_us"] = measure_round_trip(d._bus, min(cycles, 3000))
        finally:
            d._bus.shutdown()
    finally:
        r.stop.set()
        th.join(2)
        r.bus.shutdown()
    return out


def bench_lockstep(interface: str, channel: str, cycles: int, priority: int = 0) -> dict:
    from drivers.canopen.master import CanOpenDriver
    from plant_sim.hil import HilProcess

    with HilProcess(channel, interface=interface, seed=0) as sim, _fifo(priority, sim.proc.pid):
        d = CanOpenDriver(interface=interface, channel=channel, lockstep=True)
        d.open()
        try:
            d.enable()
            for _ in range(200):
                d.read(0.5)
                d.write(0.0)
            t = np.empty(cycles)
            pc = time.perf_counter
            t_start = pc()
            for k in range(cycles):
                t0 = pc()
                d.read(0.5)
                d.write(0.2 * np.sin(k * 0.01))
                t[k] = pc() - t0
            elapsed = pc() - t_start
        finally:
            d.close()
    return {"lockstep_cycles_per_s": cycles / elapsed, "lockstep_cycle_us": _pct(t)}


@contextlib.contextmanager
def _fifo(priority: int, *pids: int):
    """SCHED_FIFO ``priority`` for this thread and the main threads of ``pids`` while measuring
    (the children start under the normal scheduler: their start-up compiles kernels).  Yields
    the priority applied, 0 where not asked for or not permitted."""
    if priority <= 0:
        yield 0
        return
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        for pid in (*pids, 0):
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        os.sched_setscheduler(0, *old)
        yield 0
        return
    try:
        yield priority
    finally:
        os.sched_setscheduler(0, *old)


def bench_realtime(interface: str, channel: str, seconds: float, rate_hz: float = 1000.0,
                   priority: int = 0) -> dict:
    """The master at ``rate_hz`` with absolute deadlines against the simulator in real-time
    mode; with ``priority`` the loop and the simulator's event loop run under SCHED_FIFO."""
    from drivers.canopen.master import CanOpenDriver
    from plant_sim.hil import HilProcess

    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "sim.json"
        sim = HilProcess(channel, interface=interface, mode="realtime", seed=0, stats_out=stats_path)
        try:
            d = CanOpenDriver(rate_hz=rate_hz, interface=interface, channel=channel, lockstep=False)
            d.open()
            try:
                d.enable()
                with _fifo(priority, sim.proc.pid) as applied:
                    out = _realtime_loop(d, int(seconds * rate_hz), 1.0 / rate_hz)
            finally:
                d.close()
        finally:
            sim.terminate()
        sim_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        sim.close()
    return {"rate_hz_target": rate_hz, **out, "sched_fifo_priority": applied,
            "simulator_tick_wake_latency": sim_stats.get("wake_latency"),
            "simulator_ticks": sim_stats.get("ticks"), "simulator_syncs": sim_stats.get("sync")}


def _realtime_loop(d, n: int, period: float) -> dict:
    from drivers.base import DriverError

    wake = np.empty(n)
    busy = np.empty(n)
    overruns = invalid = errors = 0
    due = time.monotonic() + 0.1
    t_start = due
    for k in range(n):
        while True:  # absolute deadlines: sleep the remainder, spin the last 200 us
            left = due - time.monotonic()
            if left <= 0:
                break
            if left > 3e-4:
                time.sleep(left - 2e-4)
        t_wake = time.monotonic()
        wake[k] = t_wake - due
        try:
            s = d.read(period)
            invalid += s.valid != 7
            d.write(0.0)
        except DriverError:
            errors += 1
        busy[k] = time.monotonic() - t_wake
        due += period
        now = time.monotonic()
        if now > due:  # overrun: skip the missed deadlines instead of catching up
            overruns += 1
            due += (int((now - due) / period) + 1) * period
    elapsed = time.monotonic() - t_start
    # Only a cycle with a complete sample counts: a loop that spins on failing reads is not
    # running at rate.
    return {"achieved_rate_hz": (n - invalid - errors) / elapsed, "loop_rate_hz": n / elapsed,
            "cycles": n, "overruns": overruns, "invalid_samples": invalid,
            "read_errors": errors, "wake_latency_us": _pct(wake), "cycle_busy_us": _pct(busy)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--cycles", type=int, default=5000, help="cycles per exchange/lockstep figure")
    p.add_argument("--realtime-s", type=float, default=3.0, help="duration of the 1 kHz real-time run [s]")
    p.add_argument("--priority", type=int, default=80, choices=range(0, 100), metavar="0..99",
                   help="SCHED_FIFO priority of the master, the bus hub, the responder and the "
                        "simulator while measuring, where permitted (default 80, as bench loop; "
                        "0: normal scheduler)")


def bench_transport(interface: str, channel: str, cycles: int, realtime_s: float, priority: int) -> dict:
    """Every figure of one loopback transport (see the module docstring)."""
    out = bench_exchange(interface, channel, cycles, priority)
    out.update(bench_lockstep(interface, channel, cycles, priority))
    out["realtime_1khz"] = bench_realtime(interface, channel, realtime_s, priority=priority)
    return out


def run(args: argparse.Namespace) -> int:
    from drivers.can_transport import RemoteBusServerProcess, UnixBusServerProcess

    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path, "a"):  # fail now, not after the run, if the file cannot be written
        pass
    with UnixBusServerProcess(priority=args.priority) as hub:
        fast = bench_transport("unixcan", hub.channel, args.cycles, args.realtime_s, args.priority)
    with RemoteBusServerProcess(channel="bench-can") as srv:
        remote = bench_transport("remote", srv.url, args.cycles, args.realtime_s, args.priority)
    virtual = bench_virtual(args.cycles)
    rt = fast["realtime_1khz"]
    result = {
        "transport": "unixcan (Unix-domain SEQPACKET sockets through a hub process)",
        "cycle_us_p50": fast["cycle_us"]["p50"], "cycle_us_p99": fast["cycle_us"]["p99"],
        "round_trip_us_p50": fast["round_trip_us"]["p50"], "round_trip_us_p99": fast["round_trip_us"]["p99"],
        "lockstep_cycles_per_s": fast["lockstep_cycles_per_s"], "lockstep_cycle_us": fast["lockstep_cycle_us"],
        "realtime_1khz": rt,
        "sched_fifo_priority": rt["sched_fifo_priority"],  # as applied (0 where not permitted)
        "transports": {"unixcan": fast, "remote": remote, "virtual": virtual},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "notes": "cycle = CanOpenDriver write + read against a responder process answering SYNC at once; "
                 "unixcan and remote include the loopback round trip through their server process, "
                 "virtual is in-process with a responder thread",
    }
    out_path.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("cycle_us_p50", "cycle_us_p99", "round_trip_us_p50",
                                             "round_trip_us_p99", "lockstep_cycles_per_s")}, indent=2))
    print(json.dumps({"realtime_1khz": {k: rt[k] for k in ("achieved_rate_hz", "overruns", "wake_latency_us",
                                                            "cycle_busy_us")}}))
    print(json.dumps({"remote": {"cycle_us_p50": remote["cycle_us"]["p50"],
                                 "realtime_achieved_rate_hz": remote["realtime_1khz"]["achieved_rate_hz"]}}))
    return 0


def _responder_main(argv: list[str]) -> int:
    from drivers.can_transport import open_bus

    p = argparse.ArgumentParser(prog="python -m drivers.bench responder")
    p.add_argument("--channel", required=True)
    p.add_argument("--interface", default="unixcan")
    a = p.parse_args(argv)
    r = Responder(open_bus(a.interface, a.channel))
    signal.signal(signal.SIGTERM, lambda *_: r.stop.set())
    threading.Thread(target=lambda: (sys.stdin.read(), r.stop.set()), daemon=True).start()
    print("ready", flush=True)
    try:
        r.serve()
    finally:
        r.bus.shutdown()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["responder"]:
        sys.exit(_responder_main(sys.argv[2:]))
    parser = argparse.ArgumentParser(prog="python -m drivers.bench")
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
