"""The loop's clock policies and timing statistics.  Wall-clock policies are checked for
behaviour (overruns counted and skipped, the streak trips the interlock), never for speed."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import structlog

from controller.api import build_controller
from controller.service.config import parse_config
from controller.service.core import ServiceCore
from controller.service.lifecycle import State
from controller.service.timing import RingStats
from controller.service.recorder import read_recording
from drivers.sim import InProcessDriver


def test_ring_stats_percentiles_and_all_time_max():
    r = RingStats(100)
    for v in range(1, 201):  # the ring keeps the last 100: 101..200
        r.add(v * 1000)
    s = r.summary()
    assert s["n"] == 200 and s["max_us"] == 200.0
    assert s["p50_us"] == pytest.approx(150.5) and s["p99_us"] == pytest.approx(199.01)
    r.add(10**9)
    assert r.summary()["max_us"] == 1e6
    r.clear()
    assert r.summary()["n"] == 0


class SlowController:
    """A real controller whose step stalls ``stall_s`` from sample ``from_k`` on (every
    ``every`` samples) -- a compute overrun injected at a known place."""

    def __init__(self, inner, stall_s: float, from_k: int, every: int = 1):
        self._inner, self.stall_s, self.from_k, self.every = inner, stall_s, from_k, every

    def __getattr__(self, name):
        inner = self.__dict__.get("_inner")  # absent while unpickling (the loop's process)
        if inner is None:
            raise AttributeError(name)
        return getattr(inner, name)

    def step(self, d, a, p, ref_scale=1.0):
        k = self._inner.k
        if k >= self.from_k and (k - self.from_k) % self.every == 0:
            time.sleep(self.stall_s)
        return self._inner.step(d, a, p, ref_scale)


def make_core(tmp_path, clock="timer", factory=None, driver_factory=None, **loop):
    # Wall-clock loops run at a real-time priority where the host permits it, so the other
    # work of a shared host does not add overruns of its own to the ones a test injects
    # (without the permission the loop keeps the normal scheduler and says so).
    if clock != "lockstep":
        loop.setdefault("sched_fifo_priority", 10)
    cfg = parse_config({"loop": {"clock": clock, **loop},
                        "recording": {"dir": str(tmp_path), "post_trip_s": 0.0},
                        "safety": {"stop_settle_s": 0.0}})
    return ServiceCore(cfg, controller_factory=factory, driver_factory=driver_factory).start()


def burst(n: int) -> np.ndarray:
    t = np.arange(n) / 1000.0
    return 0.3 * np.sin(2 * np.pi * t) * np.minimum(t, 1.0)


def run_to_end(core, n: int) -> dict:
    core.handle("load", {"desired_acc_m_s2": burst(n)})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    return core.wait_run_finished(n0, timeout_s=30)


def paced_drivers(cfg, plant, mass):
    return PacedDriver(cfg.loop.rate_hz, mass, seed=1, params=plant)


@pytest.mark.parametrize("clock", ["timer", "driver"])
def test_a_streak_of_overruns_trips_the_interlock(tmp_path, clock):
    # The timer loop misses deadlines; a driver-paced loop (DAQ, CAN) misses the samples the
    # hardware took while the cycle stalled.  Either way the streak is counted and trips.
    def factory(kind, dt_s, **kw):
        return SlowController(build_controller(kind, dt_s, **kw), 0.0025, from_k=300)

    paced = clock == "driver"
    with structlog.testing.capture_logs():
        core = make_core(tmp_path, clock=clock, factory=factory, max_consecutive_overruns=5,
                         driver_factory=paced_drivers if paced else None,
                         read_timeout_s=0.2 if paced else 0.0)
        try:
            result = run_to_end(core, 3000)
            timing = core.loop.timing
        finally:
            core.close()
    assert result["end_reason"] == "interlock:overrun"
    assert timing.worst_consecutive_overruns >= 5
    # each 2.5 ms cycle misses at least two 1 ms deadlines, and they are skipped, not caught
    # up; a paced loop counts at least one per stalled cycle
    assert timing.overruns >= (5 if paced else 10)
    rec = read_recording(result["recording"])
    k = np.flatnonzero(rec["state"] == rec["attrs"]["state_codes"]["FAULT"])[0]
    assert rec["cycle"][k] >= 300 + 4
    assert rec["valve_mode"][k] == rec["attrs"]["valve_mode_codes"]["hold"]


def test_missed_deadlines_are_skipped_not_caught_up(tmp_path):
    def factory(kind, dt_s, **kw):
        return SlowController(build_controller(kind, dt_s, **kw), 0.0105, from_k=500, every=10**9)

    with structlog.testing.capture_logs():
        core = make_core(tmp_path, factory=factory, max_consecutive_overruns=1000)
        try:
            result = run_to_end(core, 1500)
        finally:
            core.close()
    assert result["end_reason"] == "completed"
    rec = read_recording(result["recording"])
    wall = rec["wall_time_s"]
    k = 501  # the cycle after the 10.5 ms stall at sample 500
    assert wall[k] - wall[k - 1] > 0.010
    # a catch-up burst would start ~10 cycles back to back; skipping starts the next one on
    # the deadline grid, so in the 3 ms after the stall at most 4 cycles start
    assert np.count_nonzero((wall > wall[k]) & (wall < wall[k] + 0.003)) <= 4
    assert core.loop.timing.overruns >= 10


class PacedDriver(InProcessDriver):
    """The in-process plant behind a driver whose read waits for the next 'hardware' sample
    (a 1 kHz tick from a thread), as a CAN SYNC-driven driver does."""

    paces_loop = True
    lockstep = False

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self._tick = threading.Event()
        self._stop = threading.Event()
        self._thread = None

    def _open(self):
        super()._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._ticker, daemon=True)
        self._thread.start()

    def _close(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)

    def _ticker(self):
        due = time.monotonic()
        while not self._stop.is_set():
            due += 1.0 / self.rate_hz
            time.sleep(max(0.0, due - time.monotonic()))
            self._tick.set()

    def _read(self, timeout_s):
        from drivers.base import DriverTimeout

        if not self._tick.wait(timeout_s if timeout_s else 1.0):
            raise DriverTimeout("no sample")
        self._tick.clear()
        return super()._read(timeout_s)


def test_driver_paced_clock_runs_on_the_drivers_samples(tmp_path):
    with structlog.testing.capture_logs():
        # Generous timeout and overrun streak: this test is about pacing, and the ticker is
        # an ordinary thread on a shared host.
        core = make_core(tmp_path, clock="driver", driver_factory=paced_drivers,
                         read_timeout_s=0.2, max_consecutive_overruns=1000)
        try:
            result = run_to_end(core, 1000)
            st = core.status()
        finally:
            core.close()
    assert result["end_reason"] == "completed", (result, st["timing"])
    rec = read_recording(result["recording"])
    # one cycle per driver sample: sequence numbers advance by one
    seq = rec["seq"][:1000]
    assert np.all(np.diff(seq) == 1)
    assert st["clock"] == "driver" and st["timing"]["period"]["n"] > 1000


def test_lockstep_time_is_frozen_until_start(tmp_path):
    with structlog.testing.capture_logs():
        core = make_core(tmp_path, clock="lockstep")
        try:
            core.handle("load", {"desired_acc_m_s2": burst(500)})
            core.handle("arm")
            time.sleep(0.2)
            st = core.status()  # the loop's own figures (it runs in its own process)
            assert st["timing"]["cycles"] == 0 and st["sample"] is None
            assert core.state is State.ARMED
        finally:
            core.close()


def test_clock_and_driver_must_agree(tmp_path):
    from controller.service.config import ConfigError

    with pytest.raises(ConfigError, match="loop.clock"):
        ServiceCore(parse_config({"loop": {"clock": "driver"}}))


def test_the_overrun_streak_restarts_after_a_cycle_on_time(tmp_path):
    # Every other cycle stalls 2.5 ms: many overruns, never two in a row, so never a streak
    # of eight (an on-time cycle in between restarts the count; the margin is for a shared
    # host, where an ordinary cycle may also be late now and then).
    def factory(kind, dt_s, **kw):
        return SlowController(build_controller(kind, dt_s, **kw), 0.0025, from_k=300, every=2)

    with structlog.testing.capture_logs():
        core = make_core(tmp_path, factory=factory, max_consecutive_overruns=8)
        try:
            result = run_to_end(core, 800)
            timing = core.loop.timing
        finally:
            core.close()
    assert result["end_reason"] == "completed", result
    assert timing.overruns >= 2 * 200  # each stall misses at least two 1 ms deadlines
    assert timing.worst_consecutive_overruns < 8
