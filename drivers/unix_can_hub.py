"""The hub of a ``unixcan`` bus (:mod:`drivers.unix_can`): one process per channel.

It accepts members on the channel's ``SOCK_SEQPACKET`` socket and forwards each frame,
unchanged, to every other member (and back to a member that asked for its own), one frame at a
time, so every member sees one bus order.  A member that stops reading loses frames itself
(counted) and never stalls the others.

It also runs the members' **periodic transmit tasks** (python-can ``send_periodic``), as
SocketCAN's broadcast manager does in the kernel: a task's frame goes out at its period from
here, so a member process stalled in Python (a GIL-heavy command, a compile) cannot starve its
heartbeat, while a member that exits or is killed takes its tasks with it.  The hub's timer has
millisecond resolution (epoll); heartbeats and other periodic frames need no finer.

Command line (``python -m drivers.unix_can serve`` runs it)::

    python -m drivers.unix_can_hub --channel NAME [--priority N]

prints the channel on its first stdout line once it listens, and serves until SIGTERM/SIGINT
or until its stdin closes; on exit it prints its counters to stderr.
"""

from __future__ import annotations

import argparse
import errno
import heapq
import logging
import os
import select
import signal
import socket
import sys
import time

import can

from drivers.unix_can import (HELLO, OP_MODIFY, OP_START, OP_STOP, _CONTROL, _CTRL_TAG, _HEADER,
                              _OPT_RECEIVE_OWN, _RECV_BYTES, _SOCKET_BUFFER_BYTES, address, malformed)

_log = logging.getLogger(__name__)

class _Member:
    __slots__ = ("sock", "fd", "greeted", "own", "dropped", "rx", "tasks")

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.fd = sock.fileno()
        self.greeted = False
        self.own = False
        self.dropped = 0
        self.rx = 0
        self.tasks: dict[int, _Task] = {}


class _Task:
    """One periodic frame of a member: absolute deadlines, missed ones skipped, not burst."""

    __slots__ = ("owner", "task_id", "period_s", "end_t", "due_t", "frame", "live")

    def __init__(self, owner: _Member, task_id: int, period_s: float, duration_s: float, frame: bytes, now: float):
        self.owner = owner
        self.task_id = task_id
        self.period_s = period_s
        self.end_t = now + duration_s if duration_s > 0 else float("inf")
        self.due_t = now
        self.frame = frame
        self.live = True

    def __lt__(self, other: "_Task") -> bool:
        return self.due_t < other.due_t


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
        self._timers: list[_Task] = []  # heap by due time (stopped tasks are skipped lazily)
        self.frames = 0
        self.periodic_sent = 0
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
        timers = self._timers
        try:
            while True:
                wait = max(0.0, timers[0].due_t - time.monotonic()) if timers else -1
                for fd, _ in ep.poll(wait):
                    if fd == lfd:
                        self._accept(ep)
                    elif fd == self._stop_r:
                        return
                    elif fd in members:
                        self._forward(ep, members[fd])
                if timers and timers[0].due_t <= time.monotonic():
                    self._run_tasks(ep, time.monotonic())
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
            if packet.startswith(_CTRL_TAG):
                self._control(src, packet)
                continue
            if malformed(packet):  # never forwarded: every member can trust the frame layout
                self.malformed += 1
                continue
            self.frames += 1
            src.rx += 1
            self._broadcast(ep, src, packet)

    def _broadcast(self, ep, src: _Member, packet: bytes) -> None:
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

    # -- periodic transmit tasks (python-can send_periodic) -----------------------------------
    def _control(self, m: _Member, packet: bytes) -> None:
        n = len(_CTRL_TAG) + _CONTROL.size
        if len(packet) < n:
            self.malformed += 1
            return
        op, task_id, period_s, duration_s = _CONTROL.unpack_from(packet, len(_CTRL_TAG))
        frame = packet[n:]
        old = m.tasks.get(task_id)
        if op == OP_STOP:
            if old is not None:
                old.live = False
                del m.tasks[task_id]
            return
        if malformed(frame) or (op == OP_START and not period_s > 0.0):
            self.malformed += 1
            return
        if op == OP_MODIFY:
            if old is not None:
                old.frame = frame  # new data from the next transmission on, same timing
            return
        if op == OP_START:
            if old is not None:
                old.live = False
            task = _Task(m, task_id, period_s, duration_s, frame, time.monotonic())
            m.tasks[task_id] = task
            heapq.heappush(self._timers, task)
            return
        self.malformed += 1

    def _run_tasks(self, ep, now: float) -> None:
        timers = self._timers
        stamp = _HEADER.pack(time.time(), 0, 0, 0)[:8]
        while timers and timers[0].due_t <= now:
            task = heapq.heappop(timers)
            if not task.live or task.owner.fd not in self._members:
                continue
            if now >= task.end_t:
                task.live = False
                task.owner.tasks.pop(task.task_id, None)
                continue
            self.periodic_sent += 1
            self._broadcast(ep, task.owner, stamp + task.frame[8:])
            task.due_t += task.period_s
            if task.due_t <= now:  # the hub itself was late: skip, do not burst
                task.due_t = now + task.period_s
            heapq.heappush(timers, task)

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
        for task in m.tasks.values():  # its periodic frames end with it (heap entries lapse)
            task.live = False
        m.tasks.clear()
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
                "periodic_sent": self.periodic_sent, "dropped": self.dropped, "malformed": self.malformed}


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
    s = argparse.ArgumentParser(prog="python -m drivers.unix_can serve",
                                description="host a unixcan bus (the hub every member connects to)")
    s.add_argument("--channel", required=True, help="bus name (abstract socket) or /path/to/socket")
    s.add_argument("--priority", type=int, default=0, choices=range(0, 100), metavar="0..99",
                   help="SCHED_FIFO priority of the hub (0: normal scheduler)")
    args = s.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="unixcan %(levelname)s %(message)s")
    return _serve(args)


if __name__ == "__main__":
    sys.exit(main())
