"""``shaketable bench console``: the console's latency from telemetry to the screen.

A real ``shaketable serve`` (sim driver, timer clock, so telemetry flows at its configured
rate in real time), a real ``shaketable console``, and Debian's headless Chromium showing the
live view while a run plays.  For every telemetry message the page notes, at the first
animation frame after the frame that drew it (so the sample is on screen):

* ``latency_ms`` -- that time minus the service's publication time (``time_s`` in the
  message): everything the console adds, ZeroMQ hop, bridge thread, asyncio, websocket,
  JSON, buffering to the animation frame, uPlot's draw;
* ``bridge_ms`` -- the same minus the time the console's bridge received the message: the
  part spent in the web server, the browser and the drawing;
* ``draw_ms`` -- the page's own work per animation frame (ingest, five plots, the panel).

All three processes share one host clock (``time.time()`` and the browser's
``performance.timeOrigin + performance.now()``), so the differences need no clock sync.
The JSON written to ``--out`` holds the median, p90, p99 and max of both, the telemetry rate,
the message and frame counts.  A shared 2-core VM: one run's percentiles, to be read as such.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, metavar="FILE.json", help="where to write the results")
    parser.add_argument("--seconds", type=float, default=15.0, help="measurement time [s]")
    parser.add_argument("--telemetry-rate-hz", type=float, default=100.0,
                        help="the service's telemetry rate, 50-100 Hz (default 100: the worst case)")
    parser.add_argument("--record", default="nacc1", help="motion played while measuring")


def _stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50_ms": float(np.percentile(v, 50)), "p90_ms": float(np.percentile(v, 90)),
            "p99_ms": float(np.percentile(v, 99)), "max_ms": float(v.max())}


def measure(seconds: float, telemetry_rate_hz: float, record: str, folder: Path) -> dict:
    from controller.console import harness as H
    from controller.service.client import OperatorClient

    reason = H.chromium_missing()
    if reason:
        raise RuntimeError(f"bench console needs Chromium: {reason}")
    svc = H.start_service(folder, {"loop": {"clock": "timer", "max_consecutive_overruns": 100000},
                                   "operator": {"telemetry_rate_hz": telemetry_rate_hz},
                                   "recording": {"enabled": False}})
    try:
        con = H.start_console(folder, svc)
        try:
            with H.launch_chromium() as page, OperatorClient(svc.command, timeout_s=30.0) as c:
                page.goto(con.url)
                page.wait_for_function("document.getElementById('link').textContent.startsWith('connected')")
                c.check("load", record=record, scale=0.5)
                c.check("arm")
                c.check("start")
                page.wait_for_function("document.getElementById('state').textContent === 'RUNNING'")
                page.evaluate("window.consoleStats.latency_ms = []; window.consoleStats.bridge_ms = [];"
                              "window.consoleStats.draw_ms = [];"
                              "window.consoleStats.frames = 0; window.consoleStats.samples = 0;")
                t0 = time.monotonic()
                page.wait_for_timeout(1000 * seconds)
                stats = page.evaluate("window.consoleStats")
                elapsed = time.monotonic() - t0
                state = c.check("status")["state"]
                if state == "RUNNING":
                    c.call("stop")
        finally:
            con.close()
    finally:
        svc.close()
    return {"latency": _stats(stats["latency_ms"]), "bridge_to_screen": _stats(stats["bridge_ms"]),
            "draw": _stats(stats["draw_ms"]),
            "messages": stats["samples"], "frames": stats["frames"], "seconds": elapsed,
            "messages_per_s": stats["samples"] / elapsed, "telemetry_rate_hz": telemetry_rate_hz,
            "state_at_end": state, "host": platform.node(), "python": platform.python_version()}


def run(args: argparse.Namespace) -> int:
    if not 50.0 <= args.telemetry_rate_hz <= 100.0:
        raise ValueError("--telemetry-rate-hz must be within 50-100 Hz (the service's range)")
    with tempfile.TemporaryDirectory(prefix="shaketable-bench-console-") as tmp:
        result = measure(args.seconds, args.telemetry_rate_hz, args.record, Path(tmp))
    Path(args.out).write_text(json.dumps(result, indent=2))
    lat, b = result["latency"], result["bridge_to_screen"]
    print(f"telemetry to screen: median {lat['p50_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms "
          f"(bridge to screen: median {b['p50_ms']:.1f} ms, p99 {b['p99_ms']:.1f} ms); "
          f"{result['messages_per_s']:.0f} messages/s in {result['frames']} frames; wrote {args.out}")
    return 0
