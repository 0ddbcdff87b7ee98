"""The clock policies against a fake monotonic clock: deadlines, skipped deadlines, missed
samples, and the overrun streak they feed (deterministic: no wall-clock time involved)."""

from __future__ import annotations

import pytest

from controller.service.clocks import (ClockMismatch, DriverPacedClock, LockstepClock,
                                       TimerClock, make_clock)
from controller.service.timing import LoopTiming
from drivers.sim import InProcessDriver

MS = 1_000_000


class FakeTime:
    def __init__(self):
        self.t = 10 * MS
        self.slept: list[float] = []

    def now(self) -> int:
        self.t += 1_000  # each reading of the clock takes 1 us (a spin loop ends)
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += int(s * 1e9)


def test_timer_sleeps_to_the_deadline_and_skips_missed_deadlines():
    ft = FakeTime()
    clk = TimerClock(MS, spin_ns=100_000, now_ns=ft.now, sleep_s=ft.sleep)
    d0 = clk.due_ns
    wake = clk.wait()
    assert 0 <= clk.latency_ns(wake) <= 2_000 and wake >= d0
    assert ft.slept == [pytest.approx(0.0009, abs=2e-6)]  # until spin before the deadline
    assert clk.finish(wake, wake + 200_000) == 0 and clk.due_ns == d0 + MS
    # a cycle that ends 3.5 periods after its deadline has missed 3 deadlines: they are
    # skipped, the next cycle starts on the grid, not in a catch-up burst
    wake = clk.wait()
    assert clk.finish(wake, d0 + MS + 3_500_000) == 3
    assert clk.due_ns == d0 + 5 * MS
    assert clk.latency_ns(d0 + 5 * MS + 30_000) == 30_000  # a wake 30 us late


def test_driver_paced_counts_a_cycle_longer_than_the_sample_period():
    ft = FakeTime()
    clk = DriverPacedClock(MS, now_ns=ft.now)
    clk.restart()
    ft.t += MS - 3_000
    wake = clk.sampled(clk.wait())
    assert clk.latency_ns(wake) == 0
    assert clk.finish(wake, wake + 900_000) == 0
    ft.t = wake + 2_500_000 - 2_000  # the read returned 1.5 periods late
    wake2 = clk.sampled(clk.wait())
    assert clk.latency_ns(wake2) == 1_500_000
    assert clk.finish(wake2, wake2 + MS + 1) == 1


def test_the_streak_restarts_on_a_cycle_on_time():
    t = LoopTiming(16)
    for _ in range(100):
        assert t.missed(2) == 1
        t.on_time()
    assert t.overruns == 200 and t.worst_consecutive_overruns == 1
    assert [t.missed(1) for _ in range(3)] == [1, 2, 3]


def test_which_driver_runs_under_which_clock():
    sim = InProcessDriver(1000.0)
    LockstepClock(MS).check_driver(sim)
    TimerClock(MS).check_driver(sim)
    with pytest.raises(ClockMismatch, match="driver"):
        DriverPacedClock(MS).check_driver(sim)
    assert LockstepClock(MS).simulated and not LockstepClock(MS).realtime
    assert not LockstepClock(MS).ticking(False) and LockstepClock(MS).ticking(True)
    assert TimerClock(MS).ticking(False)
    with pytest.raises(ValueError, match="unknown clock"):
        make_clock("sundial", 1000)
    assert make_clock("driver", 2000).period_ns == 500_000
