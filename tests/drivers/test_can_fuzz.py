"""Property-based fuzzing (hypothesis) of CAN frames against both bus ends.

Each end gets frames that are not CANopen objects for it: remote (RTR) frames, 29-bit and CAN
FD frames on every identifier, error frames, frames whose DLC disagrees with their data,
frames of the wrong length on the identifiers it does consume, frames on identifiers it does
not consume, and EMCY warnings.  The property: no exception, and no state change (valve device
state, NMT states, object dictionaries, plant, hydraulics output; for the master: no fault, the
valve still ACTIVE, every following cycle complete).  Deterministic (``derandomize``), at least
10 000 frames per end, bounded in time by the example count rather than by a clock.
"""

from __future__ import annotations

import copy
import itertools

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import Valid, wire
from drivers.can_transport import open_bus
from drivers.canopen import protocol as P
from plant_sim.hil import HilSimulator
from plant_sim.model import TablePlant
from plant_sim.params import load_plant_params
from test_can_master import SimThread

FRAMES_PER_EXAMPLE = 100
EXAMPLES = 110
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
_channels = itertools.count()

ids11 = st.integers(0, 0x7FF)
payload = st.binary(min_size=0, max_size=8)
FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def msg(cob, data=b"", **kw) -> can.Message:
    kw.setdefault("is_extended_id", False)
    return can.Message(arbitration_id=cob, data=data, check=False, **kw)


def _wrong_length(cob: int, right: tuple[int, ...]):
    return st.binary(min_size=0, max_size=8).filter(lambda d: len(d) not in right).map(lambda d: msg(cob, d,
                                                                                                   is_extended_id=False))


# Frames that are never CANopen objects, whoever receives them.
foreign = st.one_of(
    st.tuples(ids11, st.integers(0, 8)).map(lambda t: msg(t[0], is_remote_frame=True, dlc=t[1],
                                                          is_extended_id=False)),
    st.tuples(st.integers(0, 0x1FFFFFFF), payload).map(lambda t: msg(t[0], t[1], is_extended_id=True)),
    st.tuples(ids11, st.sampled_from(FD_SIZES), st.randoms(use_true_random=False)).map(
        lambda t: msg(t[0], bytes(t[2].getrandbits(8) for _ in range(t[1])), is_fd=True)),
    st.tuples(ids11, payload, st.integers(0, 8)).filter(lambda t: len(t[1]) != t[2]).map(
        lambda t: msg(t[0], t[1], dlc=t[2])),
    # Error frames, except the bus-off class (a real fault, tested on its own).
    st.integers(0, 0x1FFFFFFF).map(lambda e: msg(e & ~P.CAN_ERR_BUSOFF, bytes(8), is_error_frame=True,
                                                 is_extended_id=False)),
)

# -- the simulator ------------------------------------------------------------------------------
SIM_CONSUMED = {P.COB_NMT, P.COB_SYNC, 0x201, 0x204, 0x601, 0x602, 0x603, 0x604}
for_sim = st.one_of(
    foreign,
    _wrong_length(P.COB_NMT, (2,)),
    _wrong_length(P.COB_SYNC, (0, 1)),
    _wrong_length(0x201, (4,)),                      # valve RPDO: EMCY 0x8210, nothing else
    _wrong_length(0x204, (1,)),                      # hydraulics RPDO
    _wrong_length(0x77F, (1,)),                      # the master's heartbeat
    # NMT commands that are no command, or for a node that is not here.
    st.tuples(st.integers(0, 255).filter(lambda c: c not in set(P.NmtCommand)), st.integers(0, 127)).map(
        lambda t: msg(P.COB_NMT, bytes(t))),
    st.tuples(st.sampled_from(list(P.NmtCommand)), st.integers(5, 127)).map(
        lambda t: msg(P.COB_NMT, bytes([t[0], t[1]]))),
    st.tuples(ids11.filter(lambda c: c not in SIM_CONSUMED and not 0x700 <= c <= 0x77F), payload).map(
        lambda t: msg(t[0], t[1])),
)


def _objects(node) -> dict:
    # The error register 0x1001 is left out: it records the 0x8210 warning a wrong-length RPDO
    # causes (CiA 301), which is the node reporting the frame, not a change of what it does.
    return {k: v for k, v in node.store.values.items() if k != (0x1001, 0)}


def sim_snapshot(sim: HilSimulator):
    return (sim.valve.state, sim.valve._cw_rx, sim.valve._sp_rx, sim.valve._sp_active,
            tuple(int(n.nmt_state) for n in sim.nodes), [copy.deepcopy(_objects(n)) for n in sim.nodes],
            sim.plant.x.copy(), sim.supply_on, sim.counters["sessions"], sim.counters["sync"], sim.bus_off)


def test_simulator_ignores_and_counts_foreign_and_malformed_frames():
    bus = open_bus("virtual", f"test-can-fuzz-sim-{next(_channels)}")
    try:
        plant = TablePlant(load_plant_params(), 0.0, control_rate_hz=1000.0, seed=1)
        sim = HilSimulator(bus, plant, "lockstep")
        sim.boot()
        # A running session: NMT start, valve ACTIVE at +1 V, hydraulics on, two SYNCs.
        for m in (msg(0, b"\x01\x00"), msg(0x201, P.VALVE_RPDO.pack(P.CW_ACTIVE, wire.encode_valve(1.0))),
                  msg(0x204, b"\x01"), msg(0x080, b"\x01"), msg(0x080, b"\x02")):
            sim.handle_frame(m)
        assert sim.valve.state is P.ValveState.ACTIVE and sim.supply_on
        before = sim_snapshot(sim)
        seen = {"frames": 0}

        @FUZZ
        @given(st.lists(for_sim, min_size=FRAMES_PER_EXAMPLE, max_size=FRAMES_PER_EXAMPLE))
        def property_(frames):
            for m in frames:
                sim.handle_frame(m)
            seen["frames"] += len(frames)
            after = sim_snapshot(sim)
            assert after[:6] == before[:6] and np.array_equal(after[6], before[6]) and after[7:] == before[7:]

        property_()
    finally:
        bus.shutdown()
    c = sim.counters
    assert seen["frames"] >= 10_000
    ignored = c["rtr_frames"] + c["extended_frames"] + c["fd_frames"] + c["error_frames"] + c["bad_dlc"]
    assert ignored > 0.3 * seen["frames"] and c["unknown_cob_id"] > 0 and c["sync_bad_dlc"] > 0
    assert sim.valve.counters["bad_frames"] > 0 and sim.valve.counters["emcy_sent"] > 0   # 0x8210 warnings


# -- the master ---------------------------------------------------------------------------------
MASTER_NODES = (1, 2, 3, 4)
for_master = st.one_of(
    foreign,
    _wrong_length(0x181, (8,)),
    _wrong_length(0x182, (4,)),
    _wrong_length(0x183, (4,)),
    *(_wrong_length(0x700 + n, (1,)) for n in MASTER_NODES),
    *(_wrong_length(0x080 + n, (8,)) for n in MASTER_NODES),
    # TPDOs between cycles (late), SDO answers nobody asked for, another SYNC producer, NMT.
    st.tuples(st.sampled_from([0x181, 0x182, 0x183, 0x581, 0x582, 0x583, 0x584, 0x080, 0x000]), payload).map(
        lambda t: msg(t[0], t[1])),
    # EMCY warnings: communication codes a node recovers from, or a register of 0 (no error present).
    st.tuples(st.sampled_from(MASTER_NODES), st.sampled_from(sorted(P.EMCY_WARNING_CODES)), st.integers(0, 255)).map(
        lambda t: msg(0x080 + t[0], P.EMCY_STRUCT.pack(t[1], t[2], b"\0" * 5))),
    st.tuples(st.sampled_from(MASTER_NODES), st.integers(1, 0xFFFF)).map(
        lambda t: msg(0x080 + t[0], P.EMCY_STRUCT.pack(t[1], 0, b"\0" * 5))),
    st.tuples(ids11.filter(lambda c: c not in {0x000, 0x080} and c & 0x7F not in MASTER_NODES), payload).map(
        lambda t: msg(t[0], t[1])),
)


@pytest.fixture
def running_master():
    s = SimThread()
    d = s.driver(heartbeat_timeout_ms=5000)
    d.open()
    d.enable()
    yield d
    d.close()
    s.close()


def test_master_ignores_and_counts_foreign_and_malformed_frames(running_master):
    d = running_master
    for _ in range(3):
        d.read(0.5)
        d.write(0.1)
    assert d.health()["valve_state"] == "ACTIVE"
    seen = {"frames": 0}

    @FUZZ
    @given(st.lists(for_master, min_size=FRAMES_PER_EXAMPLE, max_size=FRAMES_PER_EXAMPLE))
    def property_(frames):
        with d._rx_lock:
            d._draining = True   # as they would arrive: between cycles, drained before the next SYNC
            try:
                for m in frames:
                    d._dispatch(m)
            finally:
                d._draining = False
        seen["frames"] += len(frames)
        s = d.read(0.5)
        d.write(0.1)
        h = d.health()
        assert s.valid == Valid.ALL and h["fault"] is None and h["valve_fault"] is None
        assert h["valve_state"] == "ACTIVE" and d.mode.value == "active"

    property_()
    h = d.health()
    assert seen["frames"] >= 10_000
    assert h["rtr_frames"] and h["extended_frames"] and h["fd_frames"] and h["bad_dlc"] and h["unknown_cob_id"]
    assert h["emcy_warnings"] > 0 and h["late_tpdo"] > 0 and h["foreign_sync"] > 0
