"""The HIL simulator is strict about what it takes from the bus, and its physics follows the
valve on its own clock in real-time mode.  The simulator is driven frame by frame here
(``handle_frame``, ``_housekeeping`` with explicit times), so every case is deterministic."""

from __future__ import annotations

import itertools
import time

import can
import pytest

from drivers import wire
from drivers.can_transport import open_bus
from drivers.canopen import protocol as P
from plant_sim.hil import HilSimulator
from plant_sim.model import D_T, V_T, TablePlant
from plant_sim.params import load_plant_params

S = P.ValveState
_channels = itertools.count()


def frame(cob: int, data: bytes = b"", **kw) -> can.Message:
    kw.setdefault("is_extended_id", False)
    return can.Message(arbitration_id=cob, data=data, check=False, **kw)


@pytest.fixture
def make():
    buses = []

    def build(mode: str = "lockstep") -> HilSimulator:
        bus = open_bus("virtual", f"test-hil-strict-{next(_channels)}")
        buses.append(bus)
        sim = HilSimulator(bus, TablePlant(load_plant_params(), 0.0, control_rate_hz=1000.0, seed=0), mode)
        sim.boot()
        return sim
    yield build
    for b in buses:
        b.shutdown()


def start_active(sim: HilSimulator, volts: float) -> None:
    sim.handle_frame(frame(0x000, b"\x01\x00"))                              # NMT start all
    sim.handle_frame(frame(0x201, P.VALVE_RPDO.pack(P.CW_ACTIVE, wire.encode_valve(volts))))
    sim.handle_frame(frame(0x080, b"\x01"))
    assert sim.valve.state is S.ACTIVE


@pytest.mark.parametrize("cob,dlc", [(0x201, 4), (0x080, 1), (0x000, 2), (0x77F, 1), (0x601, 8)])
def test_remote_frames_never_crash_and_are_counted(make, cob, dlc):
    sim = make()
    start_active(sim, 0.5)
    sim.handle_frame(frame(cob, is_remote_frame=True, dlc=dlc))
    assert sim.counters["rtr_frames"] == 1 and sim.valve.state is S.ACTIVE
    assert sim.counters["sync"] == 1


def test_a_remote_frame_is_no_heartbeat(make):
    sim = make()
    sim.valve.store.set(0x1016, 1, P.heartbeat_consumer_entry(0x7F, 100))
    sim.handle_frame(frame(0x77F, b"\x05"))                                  # monitoring starts
    sim.valve._hb_last_t = time.monotonic() - 0.08                           # that heartbeat was 80 ms ago
    sim.handle_frame(frame(0x77F, is_remote_frame=True, dlc=1))              # not a heartbeat ...
    assert sim.valve.check_master(time.monotonic() + 0.05)                   # ... so the master is lost


@pytest.mark.parametrize("kw", [{"is_extended_id": True}, {"is_fd": True}])
def test_29_bit_and_fd_frames_are_not_the_11_bit_objects(make, kw):
    sim = make()
    sim.handle_frame(frame(0x000, b"\x01\x00", **kw))                        # not an NMT start
    assert sim.valve.nmt_state == P.NmtState.PRE_OPERATIONAL
    sim.handle_frame(frame(0x000, b"\x01\x00"))
    sim.handle_frame(frame(0x201, P.VALVE_RPDO.pack(P.CW_ACTIVE, wire.encode_valve(1.0)), **kw))
    sim.handle_frame(frame(0x080, b"\x01"))
    assert sim.valve.state is S.INIT and sim.valve.spool_command_counts() == 0   # not ACTIVE at +10 %
    assert sim.counters["extended_frames" if "is_extended_id" in kw else "fd_frames"] == 2


def test_pre_operational_sdo_writes_do_not_drive_the_table(make):
    sim = make()
    sim.handle_frame(frame(0x000, b"\x01\x00"))                              # a session ...
    sim.handle_frame(frame(0x000, b"\x80\x00"))                              # ... then PRE-OPERATIONAL
    sdo = sim.valve.sdo
    assert sdo.handle(bytes.fromhex("2b40600007000000"))[0] == 0x80          # ACTIVE by SDO: abort
    sdo.handle(bytes.fromhex("2b00630100200000"))                            # +5 V setpoint by SDO
    for k in range(2, 200):
        sim.handle_frame(frame(0x080, bytes([k % 240 + 1])))
    assert sim.valve.state is S.INIT and abs(float(sim.plant.x[V_T])) < 1e-6


def run_realtime(sim: HilSimulator, t0: float, ms: range) -> list[float]:
    """The simulator's own clock, one period per step, no SYNC: table velocity after each step."""
    out = []
    for k in ms:
        sim._housekeeping(t0 + k * 1e-3)
        out.append(float(sim.plant.x[V_T]))
    return out


def test_real_time_master_loss_reaches_the_spool_at_once(make):
    sim = make("realtime")
    sim.valve.store.set(0x1016, 1, P.heartbeat_consumer_entry(0x7F, 100))
    sim.valve.store.set(0x6314, 1, 0)
    start_active(sim, 1.0)
    sim.handle_frame(frame(0x77F, b"\x05"))                                  # the master's last heartbeat ...
    t0 = sim._t_session
    sim.valve.on_heartbeat(0x7F, t0)                                         # ... at the session's start
    v = run_realtime(sim, t0, range(1, 100))                                 # +1 V, heartbeat fresh
    assert sim.valve.state is S.ACTIVE and v[-1] > 0.02
    v += run_realtime(sim, t0, range(100, 400))                              # master lost at ~100 ms
    assert sim.counters["master_lost"] == 1 and sim.valve.state is S.FAULT_HOLD
    assert abs(v[-1]) < 0.05 * max(v)                                        # hold setpoint 0: at rest
    assert sim.counters["sync"] == 1                                         # with no SYNC at all


def test_real_time_rpdo_deadline_reaches_the_spool_at_once(make):
    sim = make("realtime")
    sim.valve.store.set(0x1400, 5, 20)
    start_active(sim, 1.0)
    t0 = sim.valve._rpdo_t
    v = run_realtime(sim, t0, range(1, 20))
    v += run_realtime(sim, t0, range(20, 300))
    assert sim.valve.state is S.FAULT_HOLD and sim.valve.fault_reason == "RPDO deadline expired"
    assert v[18] > 0.005 and abs(v[-1]) < 0.05 * max(v)


def test_disabled_holds_the_failsafe_position_in_the_plant(make):
    sim = make()
    sim.valve.store.set(0x6314, 1, wire.encode_valve(1.0))                   # hold setpoint +1 V
    sim.handle_frame(frame(0x000, b"\x01\x00"))
    sim.handle_frame(frame(0x201, P.VALVE_RPDO.pack(P.CW_DISABLED, 0)))
    for k in range(1, 300):
        sim.handle_frame(frame(0x080, bytes([k % 240 + 1])))
    assert sim.valve.state is S.DISABLED and abs(float(sim.plant.x[D_T])) < 1e-6   # failsafe: centred spool
