"""The lock-free SPSC ring: order, explicit overflow accounting, and a real second process
(forked) reading what the loop side wrote through the shared mapping."""

from __future__ import annotations

import os

import numpy as np

from controller.service.lifecycle import State
from controller.service.rings import SpscRing
from controller.service.telemetry import TelemetryChannel, write_frame


def put(ring: SpscRing, value: float) -> bool:
    j = ring.claim()
    if j < 0:
        return False
    ring.slots[j, :] = value
    ring.publish()
    return True


def test_records_come_out_in_order_and_a_full_ring_counts_what_it_refused():
    r = SpscRing(4, 3)
    assert [put(r, v) for v in range(6)] == [True] * 4 + [False] * 2
    assert r.dropped == 2 and r.pending == 4
    out = r.drain()
    assert out[:, 0].tolist() == [0, 1, 2, 3] and r.pending == 0
    # unread records were never overwritten; after the drain there is room again, wrapping
    assert [put(r, v) for v in (10, 11, 12)] == [True] * 3
    assert r.drain()[:, 2].tolist() == [10, 11, 12] and r.dropped == 2


def test_a_forked_consumer_reads_through_the_shared_mapping():
    r = SpscRing(64, 2)
    rd, wr = os.pipe()
    pid = os.fork()
    if pid == 0:  # the consumer process
        os.close(wr)
        os.read(rd, 1)  # wait until the producer has written
        got = r.drain()
        ok = got.shape == (50, 2) and np.array_equal(got[:, 0], np.arange(50.0))
        os._exit(0 if ok and r.pending == 0 else 1)
    os.close(rd)
    for v in range(50):
        assert put(r, float(v))
    os.write(wr, b"x")
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0
    assert r.pending == 0  # the consumer's tail is visible to the producer


def test_telemetry_frames_are_typed_and_carry_their_runs_signal_names():
    class Ctrl:
        SIGNALS = ("r_d_m", "ku")
        k, n_samples = 7, 100

        def signals_into(self, out):
            out[:] = (0.25, 1.5)

    ch = TelemetryChannel(capacity=2)
    ch.new_run(3, Ctrl.SIGNALS)
    for _ in range(3):
        write_frame(ch, 0.5, State.RUNNING.code, 0.01, 1.0, 2e5, 1.2, 0.9, 1.0, 0, 0, 0.1,
                    0, 42, Ctrl(), 3)
    frames = ch.frames()
    assert len(frames) == 2 and ch.dropped == 1
    f = frames[0]
    assert f.state is State.RUNNING and f.k == 7 and f.cycle == 42
    assert f.signals == {"r_d_m": 0.25, "ku": 1.5}
    msg = f.to_message()
    assert msg["disp_ref_m"] == 0.25 and msg["gains"] == {"ku": 1.5} and msg["state"] == "RUNNING"
