"""The ``unixcan`` python-can interface (drivers.unix_can) against python-can's bus semantics,
between real processes: frames in order and unchanged, one bus order for every member,
timeouts, shutdown, a member or the hub that vanishes, a member that stops reading.  Then the
HIL simulator over it (bit-identical to the in-process run) and the ``canopen`` library as an
independent peer.  No assertion depends on how fast this machine is.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import can
import canopen
import pytest

from drivers.base import DriverOpenError
from drivers.can_transport import UnixBusServerProcess, open_bus
from drivers.canopen import protocol as P
from drivers.canopen.master import CanOpenDriver
from drivers.sim import InProcessDriver
from drivers.unix_can import HELLO, UnixCanBus, address, pack
from plant_sim.hil import HilProcess
from test_hil_process import run, script


@pytest.fixture(scope="module")
def hub():
    with UnixBusServerProcess() as srv:
        yield srv


def bus(channel: str, **kw) -> UnixCanBus:
    return can.Bus(interface="unixcan", channel=channel, **kw)


def frames() -> list[can.Message]:
    """One of each kind: standard, extended, remote with a DLC, FD with BRS/ESI, error, empty."""
    return [
        can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02\x03", is_extended_id=True),
        can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=4, is_extended_id=False),
        can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    error_state_indicator=True, is_extended_id=False),
        can.Message(arbitration_id=P.CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
    ]


_WINDOW = 100  # frames a side may send ahead of what it received: no receive overrun anywhere


def exchange(bus, my_cob: int, their_cob: int, n: int) -> list[int]:
    """Send ``n`` numbered frames while receiving the other side's ``n`` (windowed)."""
    got: list[int] = []

    def take() -> None:
        m = bus.recv(10.0)
        assert m is not None, f"only {len(got)} of the other side's {n} frames arrived"
        if m.arbitration_id == their_cob:
            got.append(int.from_bytes(m.data, "little"))

    for k in range(n):
        while len(got) < min(n, k - _WINDOW):
            take()
        bus.send(can.Message(arbitration_id=my_cob, data=k.to_bytes(4, "little"), is_extended_id=False))
    while len(got) < n:
        take()
    return got


_PEER = """
import sys, can
from test_can_fast_transport import exchange
bus = can.Bus(interface="unixcan", channel=sys.argv[1])
print("open", flush=True)
n = int(sys.argv[2])
got = exchange(bus, 0x300, 0x200, n)
print("received", int(got == list(range(n))), flush=True)
bus.shutdown()
"""


def test_the_entry_point_makes_it_a_python_can_interface(hub):
    assert "unixcan" in can.VALID_INTERFACES
    b = can.Bus(interface="unixcan", channel=hub.channel)
    try:
        assert isinstance(b, UnixCanBus) and b.state == can.BusState.ACTIVE and b.fileno() >= 0
    finally:
        b.shutdown()
    assert b.state == can.BusState.ERROR


def test_two_processes_exchange_streams_in_order_and_every_member_sees_one_bus_order(hub):
    n = 3000
    watchers = [can.BufferedReader(), can.BufferedReader()]
    watch_buses = [bus(hub.channel), bus(hub.channel)]
    notifiers = [can.Notifier(b, [w], timeout=0.05) for b, w in zip(watch_buses, watchers)]
    me = bus(hub.channel)  # on the bus before the peer starts sending
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), *sys.path]))
    peer = subprocess.Popen([sys.executable, "-c", _PEER, hub.channel, str(n)], stdout=subprocess.PIPE,
                            text=True, env=env)
    try:
        assert peer.stdout.readline().strip() == "open"
        assert exchange(me, 0x200, 0x300, n) == list(range(n))   # complete and in order
        assert peer.stdout.readline().split() == ["received", "1"]
        assert peer.wait(10) == 0
        me.shutdown()
        seen = []
        for w in watchers:
            order = []
            while (m := w.get_message(1.0)) is not None:
                order.append((m.arbitration_id, int.from_bytes(m.data, "little")))
            seen.append(order)
        assert len(seen[0]) == 2 * n
        assert seen[0] == seen[1]                      # one bus order, whatever the interleaving
        for cob in (0x200, 0x300):
            assert [k for c, k in seen[0] if c == cob] == list(range(n))
        assert len({c for c, _ in seen[0][:2 * _WINDOW + 10]}) == 2      # the streams did interleave
    finally:
        peer.kill()
        peer.wait()
        peer.stdout.close()
        for nt, b in zip(notifiers, watch_buses):
            nt.stop()
            b.shutdown()


def test_every_kind_of_frame_arrives_unchanged(hub):
    a, b = bus(hub.channel), bus(hub.channel)
    try:
        sent = frames()
        for m in sent:
            a.send(m)
        for m in sent:
            r = b.recv(2.0)
            assert r is not None
            assert r.equals(m, timestamp_delta=None, check_channel=False, check_direction=False), (r, m)
            assert r.channel == hub.channel and r.timestamp > 0
    finally:
        a.shutdown()
        b.shutdown()


def test_timeouts_and_own_messages(hub):
    a = bus(hub.channel)
    echo = bus(hub.channel, receive_own_messages=True)
    try:
        assert a.recv(0) is None
        t0 = time.monotonic()
        assert a.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045        # it waited for the timeout, not less
        a.send(frames()[0])
        assert a.recv(0.1) is None                     # no echo unless asked for
        assert echo.recv(1.0).arbitration_id == 0x181
        echo.send(frames()[1])
        assert echo.recv(1.0).arbitration_id == 0x1ABCDEF0   # its own, in bus order
        assert a.recv(1.0).arbitration_id == 0x1ABCDEF0
    finally:
        a.shutdown()
        echo.shutdown()


def test_filters_and_the_notifier_use_the_base_class_semantics(hub):
    a = bus(hub.channel)
    b = bus(hub.channel, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    reader = can.BufferedReader()
    notifier = can.Notifier(a, [reader], timeout=0.05)
    try:
        for m in frames():
            b.send(m)
        got = [reader.get_message(2.0) for _ in frames()]
        assert [m.arbitration_id for m in got] == [m.arbitration_id for m in frames()]
        a.send(frames()[1])
        a.send(frames()[0])
        assert b.recv(2.0).arbitration_id == 0x181     # the extended frame was filtered out
        assert b.recv(0.1) is None
    finally:
        notifier.stop()
        a.shutdown()
        b.shutdown()


def test_shutdown_stops_periodic_tasks_and_closes_the_member(hub):
    a, b = bus(hub.channel), bus(hub.channel)
    try:
        a.send_periodic(frames()[0], 0.005)
        assert b.recv(2.0) is not None
        a.shutdown()
        a.shutdown()                                   # idempotent
        while b.recv(0.05) is not None:                # what was already on its way
            pass
        assert b.recv(0.2) is None                     # the periodic task stopped with the bus
        with pytest.raises(can.CanOperationError):
            a.send(frames()[0])
    finally:
        b.shutdown()


def test_periodic_frames_come_from_the_hub_and_follow_modify_stop_and_duration(hub):
    a, b = bus(hub.channel), bus(hub.channel)
    try:
        hb = can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False)
        task = a.send_periodic(hb, 0.005)
        assert type(task).__name__ == "_HubCyclicTask"
        got = [b.recv(2.0) for _ in range(5)]
        assert all(m.arbitration_id == 0x77F and m.data == b"\x05" for m in got)
        assert all(t1.timestamp > t0.timestamp for t0, t1 in zip(got, got[1:]))  # stamped per send
        task.modify_data(can.Message(arbitration_id=0x77F, data=b"\x7f", is_extended_id=False))
        deadline = time.monotonic() + 2.0
        while b.recv(2.0).data != b"\x7f":
            assert time.monotonic() < deadline
        task.stop()
        while b.recv(0.05) is not None:
            pass
        assert b.recv(0.2) is None
        a.send_periodic(frames()[0], 0.005, duration=0.05)  # ends by itself
        assert b.recv(2.0).arbitration_id == 0x181
        while b.recv(0.2) is not None:
            pass
        seq = a.send_periodic([frames()[0], frames()[0]], 0.01)   # a sequence: thread-based
        assert type(seq).__name__ == "ThreadBasedCyclicSendTask"
        seq.stop()
    finally:
        a.shutdown()
        b.shutdown()


_OWNER = """
import sys, can
bus = can.Bus(interface="unixcan", channel=sys.argv[1])
bus.send_periodic(can.Message(arbitration_id=0x705, data=b"\\x05", is_extended_id=False), 0.01)
print("open", flush=True)
sys.stdin.read()
"""


def test_a_stalled_owner_keeps_its_heartbeat_and_a_killed_one_takes_it_along(hub):
    b = bus(hub.channel)
    owner = subprocess.Popen([sys.executable, "-c", _OWNER, hub.channel], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout.readline().strip() == "open"
        assert b.recv(2.0).arbitration_id == 0x705
        os.kill(owner.pid, signal.SIGSTOP)             # frozen: not a single Python instruction
        while b.recv(0) is not None:
            pass
        assert [b.recv(2.0).arbitration_id for _ in range(10)] == [0x705] * 10
        os.kill(owner.pid, signal.SIGKILL)
        owner.wait(10)
        while b.recv(0.1) is not None:                 # what was on its way
            pass
        assert b.recv(0.3) is None                     # the hub dropped its task with it
    finally:
        owner.kill()
        owner.wait()
        owner.stdin.close()
        owner.stdout.close()
        b.shutdown()


_VICTIM = """
import sys, can
bus = can.Bus(interface="unixcan", channel=sys.argv[1])
bus.send(can.Message(arbitration_id=0x700, data=b"\\x05", is_extended_id=False))
print("open", flush=True)
sys.stdin.read()
"""


def test_a_peer_killed_mid_run_leaves_the_bus_working(hub):
    a, b = bus(hub.channel), bus(hub.channel)
    victim = subprocess.Popen([sys.executable, "-c", _VICTIM, hub.channel], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert victim.stdout.readline().strip() == "open"
        assert a.recv(2.0).arbitration_id == b.recv(2.0).arbitration_id == 0x700
        victim.kill()                                  # no goodbye: the hub sees end of file
        victim.wait(10)
        for k in range(2000):                          # far more than one socket buffer holds
            a.send(can.Message(arbitration_id=0x10, data=k.to_bytes(2, "little"), is_extended_id=False))
            assert int.from_bytes(b.recv(2.0).data, "little") == k
    finally:
        victim.kill()
        victim.stdin.close()
        victim.stdout.close()
        a.shutdown()
        b.shutdown()


def test_a_member_that_never_reads_does_not_stall_the_others(hub):
    deaf = bus(hub.channel)
    a, b = bus(hub.channel), bus(hub.channel)
    try:
        n = 20_000                                     # far beyond the deaf member's buffer
        for k in range(n):
            a.send(can.Message(arbitration_id=0x20, data=k.to_bytes(4, "little"), is_extended_id=False))
            assert int.from_bytes(b.recv(2.0).data, "little") == k
        kept = 0
        while deaf.recv(0) is not None:
            kept += 1
        assert 0 < kept < n                            # its own receive overrun, nobody else's
    finally:
        deaf.shutdown()
        a.shutdown()
        b.shutdown()


def test_when_the_hub_dies_members_get_a_clear_error():
    srv = UnixBusServerProcess()
    a = bus(srv.channel)
    try:
        os.kill(srv.pid, signal.SIGKILL)
        srv.proc.wait(10)
        with pytest.raises(can.CanOperationError, match="bus server is gone"):
            for _ in range(100):
                a.recv(1.0)
        assert a.state == can.BusState.ERROR
        with pytest.raises(can.CanOperationError, match="bus server is gone"):
            a.send(frames()[0])
    finally:
        a.shutdown()
        srv.close()


def test_opening_without_a_hub_or_with_a_bad_channel_names_the_problem(tmp_path):
    with pytest.raises(can.CanInitializationError, match=r"no unixcan bus server on channel 'nobody-here'"):
        bus("nobody-here")
    with pytest.raises(DriverOpenError, match=r"cannot open CAN interface 'unixcan'.*nobody-here"):
        open_bus("unixcan", "nobody-here", 1_000_000)
    with pytest.raises(can.CanInitializationError, match="non-empty"):
        bus("")
    with pytest.raises(ValueError, match="too long"):
        address("x" * 200)


def test_a_socket_file_channel_is_reclaimed_after_its_hub_was_killed(tmp_path):
    path = str(tmp_path / "bus.sock")
    first = UnixBusServerProcess(path)
    os.kill(first.pid, signal.SIGKILL)                 # leaves the socket file behind
    first.proc.wait(10)
    first.close()
    assert os.path.exists(path)
    with UnixBusServerProcess(path) as second:
        a, b = bus(path), bus(path)
        try:
            a.send(frames()[0])
            assert b.recv(2.0).arbitration_id == 0x181
        finally:
            a.shutdown()
            b.shutdown()
        with pytest.raises(DriverOpenError, match="another bus server serves this channel"):
            UnixBusServerProcess(path)
    assert second.proc.returncode == 0 and not os.path.exists(path)


def test_a_client_without_the_handshake_is_closed_and_the_bus_goes_on(hub):
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.connect(address(hub.channel))
    raw.send(b"GET / HTTP/1.1\r\n\r\n")
    raw.settimeout(5.0)
    assert raw.recv(64) == b""                         # closed by the hub
    raw.close()
    good = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    good.connect(address(hub.channel))
    good.send(HELLO + b"\x00")
    good.settimeout(5.0)
    assert good.recv(64) == HELLO
    b = bus(hub.channel)
    try:
        good.send(b"\x00" * 3)                         # too short to be a frame: dropped
        good.send(b"\x00" * 200)                       # too long: dropped
        good.send(pack(can.Message(arbitration_id=0x41, data=bytes(12), is_extended_id=False, check=False), 1.0))
        good.send(pack(can.Message(arbitration_id=0x42, data=b"\x07", is_extended_id=False), 1.0))
        m = b.recv(2.0)
        assert m.arbitration_id == 0x42 and m.data == b"\x07" and m.timestamp == 1.0
    finally:
        good.close()
        b.shutdown()


# -- the HIL simulator and canopen over unixcan ----------------------------------------------
def master(channel: str, **kw) -> CanOpenDriver:
    # A generous heartbeat timeout: node loss is not under test here, and a loaded machine
    # may leave the simulator unscheduled for a few hundred milliseconds.
    return CanOpenDriver(interface="unixcan", channel=channel, lockstep=True, heartbeat_period_ms=25,
                         heartbeat_timeout_ms=3000, **kw)


def test_lockstep_hil_over_unixcan_is_bit_identical_to_in_process(hub):
    cmds = script(1500)
    ref = run(InProcessDriver(seed=42, specimen_mass_kg=500.0), cmds)
    with HilProcess(hub.channel, interface="unixcan", seed=42, args=("--specimen-mass-kg", 500.0)):
        got = run(master(hub.channel), cmds)
    assert len(got) == len(ref) == 1500
    assert got == ref                                  # exact float equality, sample by sample
    assert max(abs(r[1]) for r in ref) > 5e-3


def test_canopen_library_reads_and_writes_the_simulators_nodes_over_unixcan(hub):
    with HilProcess(hub.channel, interface="unixcan", seed=9):
        net = canopen.Network(open_bus("unixcan", hub.channel))
        net.connect()
        try:
            lvdt = net.add_node(2, str(P.EDS_LVDT))
            assert lvdt.sdo[0x1000].raw & 0xFFFF == 404         # device type: the CiA 404 profile
            lvdt.sdo[P.OD_FAULTS][P.SENSOR_FAULT_SUB_STUCK].raw = 1
            assert lvdt.sdo[P.OD_FAULTS][P.SENSOR_FAULT_SUB_STUCK].raw == 1
        finally:
            net.disconnect()


_CLI = textwrap.dedent("""
    import sys
    from drivers import unix_can
    sys.exit(unix_can.main(["serve", "--channel", sys.argv[1]]))
""")


def test_the_hub_exits_when_its_parent_closes_its_stdin():
    p = subprocess.Popen([sys.executable, "-c", _CLI, f"lease-{os.getpid()}"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == f"lease-{os.getpid()}"
        p.stdin.close()
        assert p.wait(10) == 0
        assert "'frames': 0" in p.stderr.read()
    finally:
        p.kill()
        p.stdout.close()
        p.stderr.close()
