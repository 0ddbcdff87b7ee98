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


# -- the recording ring's writer (controller/service/recording_rows.py) ----------------------
class _Sup:
    """The two supervisor fields a row reads (flags/velocity/stop from its kernel state)."""

    def __init__(self):
        from controller.service.supervisor import N_STATE
        self.kernel_state = np.zeros(N_STATE)
        self.latched = 0


class _Ctrl:
    SIGNALS = ("a", "b")

    def signals_into(self, out):
        out[:2] = (1.0, 2.0)


def _rows(writer, n, first=0):
    from drivers.base import Sample
    for i in range(first, first + n):
        writer.write(Sample(i * 1e-3, 0.0, 0.0, 0.0, 7, i), 0, i, 0.0, 1.0, 0.0, 2, _Sup(),
                     "active", False, _Ctrl())
        writer.timing(1000, 0, 10)


def test_a_full_recording_ring_keeps_every_row_in_order_and_says_so_once():
    from controller.service.recorder import COL
    from controller.service.recording_rows import SLOT_WIDTH, RowWriter, split_rows

    ring = SpscRing(8, SLOT_WIDTH)
    w = RowWriter(ring)
    w.begin(serial=3)
    _rows(w, 20)                       # 12 more than the ring holds, nobody reading
    assert w.backlog and w.overflowed == 12 and ring.dropped == 0
    got = [ring.drain()]
    _rows(w, 5, first=20)              # room again: the overflow goes first, then new rows
    got.append(ring.drain())
    while w._overflow:                 # the loop moves the rest in as room appears
        w._drain_overflow()
        got.append(ring.drain())
    assert w.finish(wait_s=1.0)        # the last row, published at the run's end
    got.append(ring.drain())
    parts = split_rows(np.concatenate(got))
    assert [s for s, _ in parts] == [3]
    cycles = parts[0][1][:, COL["cycle"]]
    assert cycles.tolist() == list(range(25))          # every row, once, in order


def test_rows_of_two_runs_are_told_apart_by_serial():
    from controller.service.recording_rows import SLOT_WIDTH, RowWriter, split_rows

    ring = SpscRing(64, SLOT_WIDTH)
    w = RowWriter(ring)
    w.begin(serial=1)
    _rows(w, 3)
    assert w.finish()
    w.begin(serial=2)
    _rows(w, 2)
    assert w.finish()
    parts = split_rows(ring.drain())
    assert [(s, r.shape[0]) for s, r in parts] == [(1, 3), (2, 2)]


def test_the_status_block_is_never_read_half_written():
    # A forked writer rewrites every field with the same number, as fast as it can; the
    # reader must only ever see blocks whose fields agree (the seqlock's promise).
    from controller.service.shm import SeqBlock

    block = SeqBlock(tuple(f"f{i}" for i in range(20)))
    pid = os.fork()
    if pid == 0:
        try:
            for k in range(1, 200_000):
                v = block.begin()
                v[:] = float(k)
                block.end()
        finally:
            os._exit(0)
    seen = set()
    try:
        while True:
            done, _ = os.waitpid(pid, os.WNOHANG)
            fig = block.read_consistent()
            if fig is not None:        # None: the writer kept it busy for every attempt
                vals = set(fig.values())
                assert len(vals) == 1, f"torn read: {sorted(vals)[:3]}"
                seen |= vals
            if done:
                break
    finally:
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass
    assert len(seen) > 1           # the reader saw the writer's progress
