"""The simulated valve read by an independent CANopen peer (the ``canopen`` library, over
SDO on the loopback transport): what the HIL tests check after the controller is gone."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

import canopen

from drivers.can_transport import open_bus
from drivers.canopen import protocol as P


@contextmanager
def valve_node(url: str) -> Iterator[canopen.RemoteNode]:
    """The valve (node 1, its EDS) on the remote bus at ``url``, as an SDO client sees it."""
    net = canopen.Network(open_bus("remote", url))
    net.connect()
    try:
        yield net.add_node(1, str(P.EDS_VALVE))
    finally:
        net.disconnect()


def wait_fault_hold(valve: canopen.RemoteNode, timeout_s: float = 5.0) -> None:
    """Wait until the valve's own heartbeat consumer (CiA 301) has noticed the lost
    controller, then check it took the fault reaction: hold."""
    deadline = time.monotonic() + timeout_s
    while valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_FREE_RUNNING].raw != 1:
        assert time.monotonic() < deadline, "the valve never noticed the lost controller"
        time.sleep(0.05)
    assert valve.sdo[0x6041].raw == P.ValveState.FAULT_HOLD.status_word


def assert_at_rest(valve: canopen.RemoteNode, after_s: float = 1.0) -> None:
    """After ``after_s``, five readings of the table's true velocity all below 2 mm/s."""
    time.sleep(after_s)
    vel = [valve.sdo[P.OD_TRUTH][P.TRUTH_SUB_VEL].raw for _ in range(5)]
    assert max(abs(v) for v in vel) < 2000        # < 2 mm/s: the table is at rest
