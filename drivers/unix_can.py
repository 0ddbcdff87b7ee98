"""``unixcan``: a CAN bus between processes of one machine, over Unix-domain sockets.

A python-can interface plugin (entry point ``can.interface`` -> ``unixcan``), so every
python-can user -- the CANopen master, the HIL simulator, the ``canopen`` library -- opens it
with ``can.Bus(interface="unixcan", channel="NAME")``.  It is the fast loopback transport for
machines without kernel CAN; vcan/socketcan stays the deployment path.

Topology: one small **bus server** process owns the channel and every bus member connects to
it with a ``SOCK_SEQPACKET`` socket::

    master --.                         .--> simulator
              >--  bus server (hub)  --
    canopen --'   one frame at a time  '--> master, canopen, ...

The hub forwards each frame, unchanged, to every *other* member (and back to its sender if
that member asked for ``receive_own_messages``), one frame at a time, so every member sees the
same frames in the same order, as on a CAN bus where arbitration serialises the traffic.  A
member that stops reading does not stall the bus: once its socket buffer is full the hub drops
frames for that member alone and counts them (a receive overrun, as a CAN controller has).

Why not python-can's own interfaces: ``virtual`` is in-process only; ``udp_multicast`` sends
to the LAN and is refused here; python-can-remote (the older test transport of
:mod:`drivers.can_transport`) runs JSON over a WebSocket over TCP and costs about 1.2 ms per
SYNC exchange, more than a 1 kHz period.  Unix sockets never touch the network stack (no IP
at all), keep datagram boundaries (``SEQPACKET``), report a vanished peer as end-of-file on
its connection, and give the receiver a file descriptor to ``select`` on.

Addresses: a bare channel name lives in the Linux abstract socket namespace
(``"\\0shaketable-unixcan/NAME"``: no file to clean up, gone when the server dies); a channel
starting with ``/`` is a socket file at that path (file permissions then control access).

Wire format (one frame per packet, little endian): ``timestamp f64`` (sender's
``time.time()``), ``arbitration_id u32``, ``flags u8`` (extended, remote, error, FD, BRS, ESI),
``dlc u8``, then the data bytes (0..64).  A member opens with the 8-byte hello
:data:`HELLO` plus one option byte; the hub answers :data:`HELLO`.

The hub (:mod:`drivers.unix_can_hub`) also runs the members' periodic transmit tasks
(``send_periodic``), as SocketCAN's broadcast manager does, so a member stalled in Python
cannot starve its heartbeat.  Command line::

    python -m drivers.unix_can serve --channel NAME [--priority N]

prints the channel on its first stdout line once it listens, and serves until SIGTERM/SIGINT
or until its stdin closes.
"""

from __future__ import annotations

import ctypes
import errno
import os
import select
import socket
import struct
import sys
import time

import can
from can import BusABC, BusState, Message
from can.broadcastmanager import (LimitedDurationCyclicSendTaskABC, ModifiableCyclicTaskABC,
                                  RestartableCyclicTaskABC)

INTERFACE = "unixcan"
HELLO = b"UNIXCAN\x01"
_OPT_RECEIVE_OWN = 0x01
#: A member-to-hub control packet: tag, ``op u8, task_id u32, period_s f64, duration_s f64``,
#: then (start, modify) the frame.  No frame starts with the tag: its first 8 bytes are the
#: sender's timestamp, and these bytes read as a float64 are about 1e170 s.
_CTRL_TAG = b"UNIXCANc"
_CONTROL = struct.Struct("<BIdd")
OP_START, OP_STOP, OP_MODIFY = 1, 2, 3
_HEADER = struct.Struct("<dIBB")
_MAX_PACKET = _HEADER.size + 64
_RECV_BYTES = _MAX_PACKET + 1  # one byte more: a longer (truncated) packet shows as too long
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = 1, 2, 4, 8, 16, 32
#: Socket buffer asked for on both sides [bytes]; the kernel caps it (net.core.wmem_max).
_SOCKET_BUFFER_BYTES = 1 << 20
_ABSTRACT_PREFIX = "shaketable-unixcan/"


def address(channel: str) -> str | bytes:
    """The socket address of ``channel``: a path for ``/...``, else an abstract name."""
    channel = str(channel)
    if not channel or "\0" in channel:
        raise ValueError(f"unixcan channel {channel!r}: must be a non-empty name or an absolute path")
    if channel.startswith("/"):
        return channel
    name = ("\0" + _ABSTRACT_PREFIX + channel).encode()
    if len(name) > 107:  # sun_path is 108 bytes
        raise ValueError(f"unixcan channel {channel!r}: name too long")
    return name


def pack(msg: Message, timestamp: float) -> bytes:
    """One frame as a packet (see the module docstring)."""
    flags = ((_F_EXT if msg.is_extended_id else 0) | (_F_RTR if msg.is_remote_frame else 0)
             | (_F_ERR if msg.is_error_frame else 0) | (_F_FD if msg.is_fd else 0)
             | (_F_BRS if msg.bitrate_switch else 0) | (_F_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data) if msg.data is not None else b""
    return _HEADER.pack(timestamp, msg.arbitration_id, flags, msg.dlc) + data


def unpack(packet: bytes, channel: str) -> Message:
    """The frame in ``packet``; ValueError names what is wrong with a malformed one."""
    problem = malformed(packet)
    if problem:
        raise ValueError(problem)
    timestamp, can_id, flags, dlc = _HEADER.unpack_from(packet)
    return Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=bool(flags & _F_EXT),
                   is_remote_frame=bool(flags & _F_RTR), is_error_frame=bool(flags & _F_ERR),
                   is_fd=bool(flags & _F_FD), bitrate_switch=bool(flags & _F_BRS),
                   error_state_indicator=bool(flags & _F_ESI), dlc=dlc, data=packet[_HEADER.size:],
                   channel=channel, check=False)


def malformed(packet: bytes) -> str | None:
    """What is wrong with ``packet`` as a frame, or None (checked by the hub for every frame)."""
    n = len(packet)
    if not _HEADER.size <= n <= _MAX_PACKET:
        return f"unixcan packet of {n} bytes (a frame is {_HEADER.size}..{_MAX_PACKET})"
    if n - _HEADER.size > 8 and not packet[_HEADER.size - 2] & _F_FD:
        return f"unixcan classic frame with {n - _HEADER.size} data bytes (at most 8)"
    return None


class _Fd:
    """Non-blocking ``recv``/``send`` on one socket that keep the GIL.

    Python's socket methods release the GIL around every system call, even one that cannot
    block; in a process whose other threads run Python (the service: recorder, operator
    server), each release can cost the real-time thread a switch interval before it gets the
    GIL back.  These calls go through libc with ``MSG_DONTWAIT`` via ``ctypes.PyDLL``, which
    keeps the GIL; only :func:`_wait` (``select``) releases it, and only to block.
    """

    _libc = ctypes.PyDLL(None, use_errno=True)
    _recv = _libc.recv
    _recv.argtypes = (ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    _recv.restype = ctypes.c_ssize_t
    _send = _libc.send
    _send.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int)
    _send.restype = ctypes.c_ssize_t
    _FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
    _AGAIN = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})

    def __init__(self, fd: int):
        self.fd = fd
        self._buf = ctypes.create_string_buffer(_RECV_BYTES)

    def recv(self) -> bytes | None:
        """The next packet (``b""``: the peer closed), or None when none is queued."""
        n = self._recv(self.fd, self._buf, _RECV_BYTES, self._FLAGS)
        if n >= 0:
            return ctypes.string_at(self._buf, n)
        return self._again()

    def send(self, packet: bytes) -> bool:
        """True when sent; False when the socket buffer is full."""
        if self._send(self.fd, packet, len(packet), self._FLAGS) >= 0:
            return True
        return bool(self._again())

    def _again(self):
        err = ctypes.get_errno()
        if err in self._AGAIN:
            return None
        raise OSError(err, os.strerror(err))


def _wait(fd: int, for_write: bool, timeout_s: float | None) -> bool:
    # select() has microsecond timeouts; poll() and socket timeouts round up to whole
    # milliseconds, a full period at 1 kHz.
    r, w, _ = select.select(() if for_write else (fd,), (fd,) if for_write else (), (), timeout_s)
    return bool(r or w)


class UnixCanBus(BusABC):
    """A member of a ``unixcan`` bus (python-can ``BusABC``; see the module docstring).

    ``channel`` names the bus server; ``receive_own_messages`` has the hub echo this member's
    frames back to it in bus order.  Opening fails with ``can.CanInitializationError`` when
    no server listens on the channel.
    """

    def __init__(self, channel: str, can_filters=None, receive_own_messages: bool = False,
                 connect_timeout_s: float = 2.0, **kwargs):
        self.channel = self.channel_info = str(channel)
        self._state = BusState.ERROR
        try:
            addr = address(self.channel)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SOCKET_BUFFER_BYTES)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SOCKET_BUFFER_BYTES)
            sock.connect(addr)
            sock.sendall(HELLO + bytes([_OPT_RECEIVE_OWN if receive_own_messages else 0]))
            ok = _wait(sock.fileno(), False, connect_timeout_s) and sock.recv(64) == HELLO
        except OSError as exc:
            sock.close()
            raise can.CanInitializationError(
                f"no unixcan bus server on channel {self.channel!r} ({exc.strerror or exc}); "
                f"start one with: python -m drivers.unix_can serve --channel {self.channel}") from None
        if not ok:
            sock.close()
            raise can.CanInitializationError(f"unixcan channel {self.channel!r}: the server did not "
                                             "answer the handshake (not a unixcan bus server?)")
        self._sock = sock
        self._fd = sock.fileno()
        self._io = _Fd(self._fd)
        self._state = BusState.ACTIVE
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- BusABC hooks ------------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None):
        try:
            packet = self._io.recv()
            if packet is None:
                if (timeout is not None and timeout <= 0) or not _wait(self._fd, False, timeout):
                    return None, False
                packet = self._io.recv()
                if packet is None:  # another thread of this process took it
                    return None, False
        except OSError as exc:
            raise self._lost(exc) from None
        if not packet:
            raise self._lost(None)
        try:
            return unpack(packet, self.channel), False
        except ValueError as exc:
            raise can.CanOperationError(str(exc)) from None

    def send(self, msg: Message, timeout: float | None = None) -> None:
        packet = pack(msg, time.time())
        try:
            if not self._io.send(packet):
                if not _wait(self._fd, True, timeout) or not self._io.send(packet):
                    raise can.CanOperationError(f"unixcan {self.channel!r}: transmit buffer full "
                                                f"after {timeout} s")
        except OSError as exc:
            raise self._lost(exc) from None

    def _send_periodic_internal(self, msgs, period: float, duration: float | None = None,
                                autostart: bool = True, modifier_callback=None):
        """One frame at a fixed period: a task of the hub (as SocketCAN's broadcast manager),
        immune to stalls of this process.  A sequence of frames or a ``modifier_callback``
        needs code run per transmission: python-can's thread-based task then."""
        msgs = _HubCyclicTask._check_and_convert_messages(msgs)
        if modifier_callback is not None or len(msgs) > 1:
            return BusABC._send_periodic_internal(self, msgs, period, duration, autostart, modifier_callback)
        self._task_ids = getattr(self, "_task_ids", 0) + 1
        return _HubCyclicTask(self, self._task_ids, msgs, period, duration, autostart)

    def _control(self, op: int, task_id: int, period_s: float = 0.0, duration_s: float = 0.0,
                 msg: Message | None = None) -> None:
        packet = _CTRL_TAG + _CONTROL.pack(op, task_id, period_s, duration_s)
        if msg is not None:
            packet += pack(msg, 0.0)
        try:
            if not self._io.send(packet) and not (_wait(self._fd, True, 1.0) and self._io.send(packet)):
                raise can.CanOperationError(f"unixcan {self.channel!r}: transmit buffer full")
        except OSError as exc:
            raise self._lost(exc) from None

    def fileno(self) -> int:
        return self._fd

    @property
    def state(self) -> BusState:
        return self._state

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()  # stops periodic tasks first: they send on this socket
        self._state = BusState.ERROR
        self._sock.close()

    def _lost(self, exc: OSError | None) -> can.CanOperationError:
        self._state = BusState.ERROR
        why = exc.strerror if exc is not None and exc.strerror else "connection closed"
        return can.CanOperationError(f"unixcan {self.channel!r}: the bus server is gone ({why})")


class _HubCyclicTask(LimitedDurationCyclicSendTaskABC, ModifiableCyclicTaskABC, RestartableCyclicTaskABC):
    """A periodic frame transmitted by the hub for its bus (see ``_send_periodic_internal``)."""

    def __init__(self, bus: UnixCanBus, task_id: int, msgs, period: float, duration: float | None,
                 autostart: bool):
        super().__init__(msgs, period, duration)
        self._bus = bus
        self.task_id = task_id
        if autostart:
            self.start()

    def start(self) -> None:
        self._bus._control(OP_START, self.task_id, self.period, self.duration or 0.0, self.messages[0])

    def stop(self) -> None:
        if self._bus._state is BusState.ACTIVE:  # a closed or lost bus has no tasks left
            try:
                self._bus._control(OP_STOP, self.task_id)
            except can.CanOperationError:
                pass

    def modify_data(self, messages) -> None:
        super().modify_data(messages)
        self._bus._control(OP_MODIFY, self.task_id, msg=self.messages[0])


def main(argv: list[str] | None = None) -> int:
    """``python -m drivers.unix_can serve ...``: run the hub (:mod:`drivers.unix_can_hub`)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["serve"]:
        print("usage: python -m drivers.unix_can serve --channel NAME [--priority N]", file=sys.stderr)
        return 2
    from drivers.unix_can_hub import main as hub_main

    return hub_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
