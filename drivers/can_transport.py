"""CAN transports: open any python-can interface from config, and host the loopback test bus.

Production uses ``socketcan`` (``vcan0`` for HIL on a control PC, ``can0`` at 1 Mbit/s on the
rig).  Machines without kernel CAN use python-can-remote: one small server process hosts a
python-can ``virtual`` bus and every client (master, HIL simulator, a ``canopen`` peer) joins
it over a WebSocket on 127.0.0.1 with ``interface="remote"``.  That is a real second process on
a real transport, which python-can's in-process ``virtual`` interface is not.

Rules enforced here, because they are easy to get wrong from a config file:

* the ``remote`` interface may only reach 127.0.0.1 (the server binds there too);
* ``udp_multicast`` is refused outright (it sends to the LAN).

Command line (used by tests, the bench and the HIL demo)::

    python -m drivers.can_transport serve [--channel NAME]

prints ``ws://127.0.0.1:PORT/`` (an OS-chosen free port) on its first stdout line and serves
until SIGTERM/SIGINT or until stdin closes.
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
                              "beyond loopback); use 'remote' on 127.0.0.1 or 'socketcan'")
    if interface not in can.VALID_INTERFACES:
        raise DriverOpenError(f"unknown python-can interface {interface!r}; known: "
                              f"{', '.join(sorted(can.VALID_INTERFACES))}")
    kwargs = dict(options)
    if interface == "remote":
        channel = check_remote_channel(str(channel))
    if bitrate is not None and interface not in ("virtual", "remote"):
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


class RemoteBusServerProcess:
    """``python -m drivers.can_transport serve`` as a child process; ``url`` once it listens."""

    def __init__(self, channel: str = "shaketable", start_timeout_s: float = 20.0):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drivers.can_transport", "serve", "--channel", channel],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.url = _read_url(self.proc, start_timeout_s)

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

    def __enter__(self) -> "RemoteBusServerProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_url(proc: subprocess.Popen, timeout_s: float) -> str:
    result: list[str] = []

    def reader() -> None:
        result.append(proc.stdout.readline())

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout_s)
    line = result[0].strip() if result else ""
    if not line.startswith("ws://"):
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else ""
        raise DriverOpenError(f"CAN remote server did not start: {line or 'no output'} {err[-500:]}")
    return line


def _quiet_can_remote() -> None:
    # The server logs every connection at INFO and python-can DEBUG; keep test output readable.
    for name in ("can_remote", "can_remote.server", "can_remote.websocket", "can_remote.protocol"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _serve(args: argparse.Namespace) -> int:
    server = RemoteBusServer(args.channel)
    print(server.url, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    def watch_stdin() -> None:
        # The parent holding our stdin open is our lease: when it dies, we go too.
        try:
            while sys.stdin.read(1):
                pass
        except (OSError, ValueError):
            pass
        stop.set()

    if not os.isatty(0):
        threading.Thread(target=watch_stdin, daemon=True).start()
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
