"""``shaketable bench can``: CAN exchange cost, HIL lockstep throughput, real-time mode.

Figures (medians and percentiles, because the machine is noisy), written as JSON:

``cycle_us_p50`` / ``cycle_us_p99``
    one cycle of the master's cyclic path -- ``CanOpenDriver._write`` (encode + send the
    RPDO) and ``CanOpenDriver._read`` (send SYNC, receive and decode the three TPDOs) -- against
    a responder that answers each SYNC at once with pre-built TPDOs, on the **test transport**
    (python-can-remote on 127.0.0.1, responder in another process).  ``transports`` nests the
    same figures for that transport and for python-can's in-process ``virtual`` bus (responder
    in a thread).
``round_trip_us_p50`` / ``_p99``
    one frame out and one back through the test transport (echo process).
``lockstep_cycles_per_s``
    the master against the HIL simulator process in lockstep mode (plant step included).
``realtime_1khz``
    the master at 1 kHz with absolute deadlines against the simulator in real-time mode:
    achieved rate, wake latency of the loop and of the simulator's own clock.

The responder mode (``python -m drivers.bench responder --channel URL``) is the echo and
TPDO peer used above.
"""

from __future__ import annotations

import argparse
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


def _responder_process(url: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "drivers.bench", "responder", "--channel", url],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "ready":
        p.kill()
        raise RuntimeError("bench responder did not start")
    return p


def bench_remote(url: str, cycles: int) -> dict:
    from drivers.can_transport import open_bus

    resp = _responder_process(url)
    try:
        d = _bare_master("remote", url)
        try:
            out = {"cycle_us": measure_exchange(d, cycles)}
        finally:
            d._bus.shutdown()
        bus = open_bus("remote", url)
        try:
            out["round_trip_us"] = measure_round_trip(bus, min(cycles, 3000))
        finally:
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


def bench_lockstep(url: str, cycles: int) -> dict:
    from drivers.canopen.master import CanOpenDriver
    from plant_sim.hil import HilProcess

    with HilProcess(url, seed=0):
        d = CanOpenDriver(interface="remote", channel=url, lockstep=True)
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


def bench_realtime(url: str, seconds: float, rate_hz: float = 1000.0) -> dict:
    from drivers.base import DriverError
    from drivers.canopen.master import CanOpenDriver
    from plant_sim.hil import HilProcess

    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "sim.json"
        sim = HilProcess(url, mode="realtime", seed=0, stats_out=stats_path)
        try:
            d = CanOpenDriver(rate_hz=rate_hz, interface="remote", channel=url, lockstep=False)
            d.open()
            wake = np.empty(n)
            busy = np.empty(n)
            overruns = invalid = errors = 0
            try:
                d.enable()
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
                        missed = int((now - due) / period) + 1
                        overruns += 1
                        due += missed * period
                elapsed = time.monotonic() - t_start
            finally:
                d.close()
        finally:
            sim.terminate()
        sim_stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        sim.close()
    return {"rate_hz_target": rate_hz, "achieved_rate_hz": n / elapsed, "cycles": n, "overruns": overruns,
            "invalid_samples": invalid, "read_errors": errors, "wake_latency_us": _pct(wake),
            "cycle_busy_us": _pct(busy), "simulator_tick_wake_latency": sim_stats.get("wake_latency"),
            "simulator_ticks": sim_stats.get("ticks"), "simulator_syncs": sim_stats.get("sync")}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--cycles", type=int, default=5000, help="cycles per exchange/lockstep figure")
    p.add_argument("--realtime-s", type=float, default=3.0, help="duration of the 1 kHz real-time run [s]")


def run(args: argparse.Namespace) -> int:
    from drivers.can_transport import RemoteBusServerProcess

    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path, "a"):  # fail now, not after the run, if the file cannot be written
        pass
    result: dict = {"transport": "remote (python-can-remote on 127.0.0.1, virtual bus in a server process)"}
    with RemoteBusServerProcess(channel="bench-can") as srv:
        remote = bench_remote(srv.url, args.cycles)
        virtual = bench_virtual(args.cycles)
        lock = bench_lockstep(srv.url, args.cycles)
        rt = bench_realtime(srv.url, args.realtime_s)
    result.update({
        "cycle_us_p50": remote["cycle_us"]["p50"], "cycle_us_p99": remote["cycle_us"]["p99"],
        "round_trip_us_p50": remote["round_trip_us"]["p50"], "round_trip_us_p99": remote["round_trip_us"]["p99"],
        "transports": {"remote": remote, "virtual": virtual},
        **lock,
        "realtime_1khz": rt,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "notes": "cycle = CanOpenDriver write + read against a responder answering SYNC at once; "
                 "remote includes the loopback round trip, virtual is in-process with a responder thread",
    })
    out_path.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("cycle_us_p50", "cycle_us_p99", "round_trip_us_p50",
                                             "round_trip_us_p99", "lockstep_cycles_per_s")}, indent=2))
    print(json.dumps({"realtime_1khz": {k: rt[k] for k in ("achieved_rate_hz", "overruns", "wake_latency_us")}}))
    return 0


def _responder_main(argv: list[str]) -> int:
    from drivers.can_transport import open_bus

    p = argparse.ArgumentParser(prog="python -m drivers.bench responder")
    p.add_argument("--channel", required=True)
    p.add_argument("--interface", default="remote")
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
