"""CAN transports: open any python-can interface from config, and host the loopback buses.

Production uses ``socketcan`` (``vcan0`` for HIL on a control PC, ``can0`` at 1 Mbit/s on the
rig).  Machines without kernel CAN use one of two loopback buses, each a real transport
between real processes (master, HIL simulator, a ``canopen`` peer):

* ``unixcan`` (:mod:`drivers.unix_can`, the default): a hub process and Unix-domain
  ``SEQPACKET`` sockets, installed as a python-can interface plugin.  No IP at all; tens of
  microseconds per frame, fast enough for real-time HIL at 1 kHz.
* ``remote`` (python-can-remote): one small server process hosts a python-can ``virtual`` bus
  and every client joins it over a WebSocket on 127.0.0.1.  About 1.2 ms per SYNC exchange:
  lockstep only.  Kept as a second, independent transport.

Rules enforced here, because they are easy to get wrong from a config file:

* the ``remote`` interface may only reach 127.0.0.1 (the server binds there too);
* ``udp_multicast`` is refused outright (it sends to the LAN).

Command line of the remote server (the unixcan hub has its own, ``python -m drivers.unix_can``)::

    python -m drivers.can_transport serve [--channel NAME]

prints ``ws://127.0.0.1:PORT/`` (an OS-chosen free port) on its first stdout line and serves
until SIGTERM/SIGINT or until stdin closes.  :func:`bus_server` starts either kind as a child.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
from urllib.parse import urlparse

from drivers.base import DriverOpenError

LOOPBACK = "127.0.0.1"
FORBIDDEN_INTERFACES = frozenset({"udp_multicast"})
#: Interfaces without a physical bit rate (the option is not passed to them).
SOFTWARE_BUSES = frozenset({"virtual", "remote", "unixcan"})
#: The loopback bus of tests, the bench and the demo on a machine without kernel CAN.
DEFAULT_LOOPBACK = "unixcan"

_log = logging.getLogger(__name__)


def check_remote_channel(channel: str) -> str:
    """The normalised ``ws://127.0.0.1:PORT/`` URL; DriverOpenError for any other host."""
    url = channel if "://" in channel else "ws://" + channel
    parsed = urlparse(url)
    if parsed.scheme not in ("ws", "wss"):
        raise DriverOpenError(f"remote CAN channel {channel!r}: scheme must be ws://")
    if parsed.hostname != LOOPBACK:
        raise DriverOpenError(f"remote CAN channel {channel!r}: only {LOOPBACK} is allowed "
                              "(the test transport is loopback-only)")
    if not parsed.port:
        raise DriverOpenError(f"remote CAN channel {channel!r}: a port is required")
    return url


def open_bus(interface: str, channel, bitrate: int | None = None, **options):
    """A python-can bus for ``interface``/``channel``; DriverOpenError explains any failure.

    ``options`` go to the interface unchanged (e.g. ``receive_own_messages``, vendor keys).
    The vendor library is imported only here, by python-can, on demand.
    """
    import can

    if interface in FORBIDDEN_INTERFACES:
        raise DriverOpenError(f"CAN interface {interface!r} is not allowed here (it sends "
                              "beyond loopback); use 'unixcan', 'remote' on 127.0.0.1 or 'socketcan'")
    if interface not in can.VALID_INTERFACES:
        raise DriverOpenError(f"unknown python-can interface {interface!r}; known: "
                              f"{', '.join(sorted(can.VALID_INTERFACES))}")
    kwargs = dict(options)
    if interface == "remote":
        channel = check_remote_channel(str(channel))
    if bitrate is not None and interface not in SOFTWARE_BUSES:
        kwargs["bitrate"] = int(bitrate)
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except ImportError as exc:
        raise DriverOpenError(f"CAN interface {interface!r}: its library is missing ({exc})") from exc
    except can.CanInterfaceNotImplementedError as exc:
        raise DriverOpenError(f"CAN interface {interface!r} is not available here: {exc}") from exc
    except (can.CanError, OSError, ValueError, AssertionError) as exc:
        # AssertionError: python-can-remote asserts on a bad handshake.
        raise DriverOpenError(f"cannot open CAN interface {interface!r} channel {channel!r}: "
                              f"{exc or type(exc).__name__}") from exc


def _server_class():
    """python-can-remote's server, with one fix: a client that vanishes (SIGKILL) must take its
    bus with it.  In can_remote 0.3 the thread forwarding frames to a dead client dies on the
    failed send before it shuts that client's bus down, so the client's periodic tasks -- the
    master's heartbeat -- would go on for ever and nobody would notice the master is gone."""
    from http.server import HTTPServer
    from socketserver import ThreadingMixIn

    from can_remote.server import ClientRequestHandler, RemoteServerProtocol
    from can_remote.websocket import WebSocket, get_accept_key

    class Protocol(RemoteServerProtocol):
        def _send_to_client(self) -> None:
            try:
                while self.running:
                    msg = self.bus.recv(0.5)
                    if msg is not None:
                        self.send_msg(msg)
            except Exception:  # the client is gone
                self.running = False
            finally:
                self.bus.shutdown()  # stops the client's periodic tasks

    class Handler(ClientRequestHandler):
        def start_websocket(self) -> None:
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
            protocol = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", protocol)
            self.end_headers()
            proto = Protocol(self.server.config, WebSocket(None, protocol, sock=self.request))
            self.server.clients.append(proto)
            try:
                proto.run()
            except Exception:  # the client vanished mid-frame: nothing to tell it
                pass
            finally:
                self.server.clients.remove(proto)
                proto.bus.shutdown()

    class Server(ThreadingMixIn, HTTPServer):
        daemon_threads = True

        def __init__(self, host: str, port: int, **config):
            self.config = config
            self.clients = []
            HTTPServer.__init__(self, (host, port), Handler)

    return Server


class RemoteBusServer:
    """A python-can-remote server hosting one ``virtual`` bus, in a thread of this process.

    For in-process tests of the remote client path; tests that need a process boundary use
    :class:`RemoteBusServerProcess`.  Binds 127.0.0.1 with an OS-chosen port.
    """

    def __init__(self, channel: str = "shaketable"):
        _quiet_can_remote()
        self._server = _server_class()(LOOPBACK, 0, interface="virtual", channel=channel)
        self.url = f"ws://{LOOPBACK}:{self._server.server_port}/"
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="can-remote-server", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(2.0)

    def __enter__(self) -> "RemoteBusServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _BusServerProcess:
    """A bus server as a child process; ``channel`` (what members pass as ``channel=``) once it
    listens.  Its stdin is the lease: the server exits when this process dies."""

    interface = ""

    def __init__(self, argv: list[str], start_timeout_s: float):
        self.proc = subprocess.Popen([sys.executable, *argv], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.channel = _read_ready_line(self.proc, start_timeout_s)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        for f in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if f:
                f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteBusServerProcess(_BusServerProcess):
    """``python -m drivers.can_transport serve`` as a child process; ``url`` once it listens."""

    interface = "remote"

    def __init__(self, channel: str = "shaketable", start_timeout_s: float = 20.0):
        super().__init__(["-m", "drivers.can_transport", "serve", "--channel", channel], start_timeout_s)
        if not self.channel.startswith("ws://"):
            self.close()
            raise DriverOpenError(f"CAN remote server did not start: {self.channel}")
        self.url = self.channel


class UnixBusServerProcess(_BusServerProcess):
    """``python -m drivers.unix_can serve`` (the unixcan hub) as a child process.

    ``channel`` defaults to a name unique to this process; ``priority`` > 0 runs the hub under
    SCHED_FIFO (where permitted), as a real-time HIL run wants.
    """

    interface = "unixcan"

    def __init__(self, channel: str | None = None, priority: int = 0, start_timeout_s: float = 20.0):
        channel = channel or f"shaketable-{os.getpid()}-{id(self):x}"
        super().__init__(["-m", "drivers.unix_can", "serve", "--channel", channel,
                          "--priority", str(int(priority))], start_timeout_s)


def bus_server(interface: str = DEFAULT_LOOPBACK, channel: str | None = None, **options) -> _BusServerProcess:
    """A loopback bus server child process for ``interface`` (``unixcan`` or ``remote``)."""
    if interface == "unixcan":
        return UnixBusServerProcess(channel, **options)
    if interface == "remote":
        return RemoteBusServerProcess(channel or "shaketable", **options)
    raise ValueError(f"no loopback bus server for interface {interface!r} (unixcan, remote)")


def _read_ready_line(proc: subprocess.Popen, timeout_s: float) -> str:
    result: list[str] = []

    def reader() -> None:
        result.append(proc.stdout.readline())

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout_s)
    line = result[0].strip() if result else ""
    if not line:
        proc.kill()
        proc.wait(5.0)
        err = proc.stderr.read()
        raise DriverOpenError(f"CAN bus server did not start: {err.strip()[-500:] or 'no output'}")
    return line


def _quiet_can_remote() -> None:
    # The server logs every connection at INFO and python-can DEBUG; keep test output readable.
    for name in ("can_remote", "can_remote.server", "can_remote.websocket", "can_remote.protocol"):
        logging.getLogger(name).setLevel(logging.WARNING)


def stdin_lease(on_end) -> None:
    """Call ``on_end`` when stdin closes: the parent holding our stdin open is a bus server's
    lease, so when the parent dies the server goes too (not when stdin is a terminal)."""
    def watch() -> None:
        try:
            while sys.stdin.read(1):
                pass
        except (OSError, ValueError):
            pass
        on_end()

    if not os.isatty(0):
        threading.Thread(target=watch, name="stdin-lease", daemon=True).start()


def _serve(args: argparse.Namespace) -> int:
    server = RemoteBusServer(args.channel)
    print(server.url, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    stdin_lease(stop.set)
    while not stop.wait(0.2):
        pass
    server.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.can_transport")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="host a python-can-remote virtual bus on 127.0.0.1")
    s.add_argument("--channel", default="shaketable", help="name of the hosted virtual bus")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    return _serve(args)


if __name__ == "__main__":
    sys.exit(main())
