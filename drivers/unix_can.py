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

Command line::

    python -m drivers.unix_can serve --channel NAME [--priority N]

prints the channel on its first stdout line once it listens, and serves until SIGTERM/SIGINT
or until its stdin closes.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import select
import signal
import socket
import struct
import sys
import time

import can
from can import BusABC, BusState, Message

INTERFACE = "unixcan"
HELLO = b"UNIXCAN\x01"
_OPT_RECEIVE_OWN = 0x01
_HEADER = struct.Struct("<dIBB")
_MAX_PACKET = _HEADER.size + 64
_RECV_BYTES = _MAX_PACKET + 1  # one byte more: a longer (truncated) packet shows as too long
_F_EXT, _F_RTR, _F_ERR, _F_FD, _F_BRS, _F_ESI = 1, 2, 4, 8, 16, 32
#: Socket buffer asked for on both sides [bytes]; the kernel caps it (net.core.wmem_max).
_SOCKET_BUFFER_BYTES = 1 << 20
_ABSTRACT_PREFIX = "shaketable-unixcan/"

_log = logging.getLogger(__name__)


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
        self._state = BusState.ACTIVE
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # -- BusABC hooks ------------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None):
        try:
            packet = self._sock.recv(_RECV_BYTES, socket.MSG_DONTWAIT)
        except BlockingIOError:
            if timeout is not None and timeout <= 0:
                return None, False
            if not _wait(self._fd, False, timeout):
                return None, False
            try:
                packet = self._sock.recv(_RECV_BYTES, socket.MSG_DONTWAIT)
            except BlockingIOError:  # another thread of this process took it
                return None, False
            except OSError as exc:
                raise self._lost(exc) from None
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
            try:
                self._sock.send(packet, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if not _wait(self._fd, True, timeout):
                    raise can.CanOperationError(f"unixcan {self.channel!r}: transmit buffer full "
                                                f"after {timeout} s") from None
                self._sock.send(packet)
        except can.CanError:
            raise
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


class _Member:
    __slots__ = ("sock", "fd", "greeted", "own", "dropped", "rx")

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.fd = sock.fileno()
        self.greeted = False
        self.own = False
        self.dropped = 0
        self.rx = 0


class BusServer:
    """The hub of one ``unixcan`` channel (see the module docstring).

    :meth:`serve` runs the forwarding loop in the calling thread until :meth:`close`; the
    command line runs it as a process of its own, which is how the bus is meant to be used.
    """

    #: Packets taken from one member before the others get a turn (fairness, bounded latency).
    BURST = 64

    def __init__(self, channel: str):
        self.channel = str(channel)
        addr = address(self.channel)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            if isinstance(addr, str) and os.path.exists(addr):
                self._claim_stale_path(addr)
            self._listener.bind(addr)
            self._listener.listen(64)
        except OSError as exc:
            self._listener.close()
            raise can.CanInitializationError(f"unixcan channel {self.channel!r}: cannot listen "
                                             f"({exc.strerror or exc})") from None
        self._path = addr if isinstance(addr, str) else None
        self._members: dict[int, _Member] = {}
        self._stop_r, self._stop_w = os.pipe()
        self.frames = 0
        self.dropped = 0
        self.malformed = 0

    @staticmethod
    def _claim_stale_path(path: str) -> None:
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            probe.connect(path)
        except ConnectionRefusedError:
            os.unlink(path)  # left by a server that died; nobody listens there
            return
        finally:
            probe.close()
        raise OSError(errno.EADDRINUSE, "another bus server serves this channel")

    def serve(self) -> None:
        ep = select.epoll()
        lfd = self._listener.fileno()
        ep.register(lfd, select.EPOLLIN)
        ep.register(self._stop_r, select.EPOLLIN)
        members = self._members
        try:
            while True:
                for fd, _ in ep.poll():
                    if fd == lfd:
                        self._accept(ep)
                    elif fd == self._stop_r:
                        return
                    elif fd in members:
                        self._forward(ep, members[fd])
        finally:
            ep.close()
            for m in list(members.values()):
                m.sock.close()
            members.clear()

    def _accept(self, ep) -> None:
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SOCKET_BUFFER_BYTES)
        m = _Member(sock)
        self._members[m.fd] = m
        ep.register(m.fd, select.EPOLLIN)

    def _forward(self, ep, src: _Member) -> None:
        recv = src.sock.recv
        for _ in range(self.BURST):
            try:
                packet = recv(_RECV_BYTES, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError:
                packet = b""
            if not packet:  # end of file: the member closed, exited or was killed
                self._drop_member(ep, src)
                return
            if not src.greeted:
                self._greet(ep, src, packet)
                continue
            if malformed(packet):  # never forwarded: every member can trust the frame layout
                self.malformed += 1
                continue
            self.frames += 1
            src.rx += 1
            for dst in tuple(self._members.values()):
                if (dst is src and not dst.own) or not dst.greeted:
                    continue
                try:
                    dst.sock.send(packet, socket.MSG_DONTWAIT)
                except BlockingIOError:  # that member does not read: its overrun, not the bus's
                    dst.dropped += 1
                    self.dropped += 1
                    if dst.dropped in (1, 1000) or dst.dropped % 100_000 == 0:
                        _log.warning("unixcan %s: member fd %d is not reading; %d frames dropped "
                                     "for it", self.channel, dst.fd, dst.dropped)
                except OSError:
                    self._drop_member(ep, dst)

    def _greet(self, ep, m: _Member, packet: bytes) -> None:
        if len(packet) != len(HELLO) + 1 or not packet.startswith(HELLO):
            _log.warning("unixcan %s: a client without the unixcan handshake; closed", self.channel)
            self._drop_member(ep, m)
            return
        m.own = bool(packet[-1] & _OPT_RECEIVE_OWN)
        try:
            m.sock.send(HELLO)
        except OSError:
            self._drop_member(ep, m)
            return
        m.greeted = True

    def _drop_member(self, ep, m: _Member) -> None:
        if self._members.pop(m.fd, None) is None:
            return
        try:
            ep.unregister(m.fd)
        except (OSError, ValueError):
            pass
        m.sock.close()

    def close(self) -> None:
        """Stop :meth:`serve` (from any thread) and release the channel."""
        try:
            os.write(self._stop_w, b"x")
        except OSError:
            pass

    def release(self) -> None:
        """Close the listening socket (after :meth:`serve` returned)."""
        self._listener.close()
        if self._path and os.path.exists(self._path):
            os.unlink(self._path)
        for fd in (self._stop_r, self._stop_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def stats(self) -> dict:
        return {"channel": self.channel, "members": len(self._members), "frames": self.frames,
                "dropped": self.dropped, "malformed": self.malformed}


def _serve(args: argparse.Namespace) -> int:
    try:
        server = BusServer(args.channel)
    except can.CanInitializationError as exc:
        print(f"unixcan: {exc}", file=sys.stderr)
        return 1
    if args.priority:
        try:  # the hub is on every frame's path: in real time it must not wait behind others
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
        except (OSError, AttributeError) as exc:
            print(f"unixcan: SCHED_FIFO {args.priority} not applied: {exc}", file=sys.stderr)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: server.close())

    from drivers.can_transport import stdin_lease

    stdin_lease(server.close)
    print(args.channel, flush=True)
    try:
        server.serve()
    finally:
        # Exiting anyway: a second SIGTERM (the lease ended first) must not turn a clean exit
        # into death by signal once the interpreter has dropped the Python handlers.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)
        server.release()
        print(f"unixcan: {server.stats()}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.unix_can")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="host a unixcan bus (the hub every member connects to)")
    s.add_argument("--channel", required=True, help="bus name (abstract socket) or /path/to/socket")
    s.add_argument("--priority", type=int, default=0, choices=range(0, 100), metavar="0..99",
                   help="SCHED_FIFO priority of the hub (0: normal scheduler)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="unixcan %(levelname)s %(message)s")
    return _serve(args)


if __name__ == "__main__":
    sys.exit(main())
