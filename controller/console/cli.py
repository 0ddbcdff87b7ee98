"""``shaketable console``: the operator console in the browser.

    shaketable console [--service tcp://127.0.0.1:5555] [--telemetry tcp://127.0.0.1:5556]
                       [--listen 127.0.0.1:8080] [--token-file FILE]
                       [--curve-secret-key FILE --curve-server-key FILE]

Binds to loopback by default.  Listening on any other address serves the buttons of a
shaking table to a network, so it needs both an operator token for the page (``--token-file``,
or ``$SHAKETABLE_CONSOLE_TOKEN``) and CURVE keys towards the service; without them the
console refuses to start and says which is missing.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import os
import signal
import sys

TOKEN_ENV = "SHAKETABLE_CONSOLE_TOKEN"
MIN_TOKEN_CHARS = 16


class ConsoleConfigError(ValueError):
    """The console's options are unsafe or unusable; one line."""


def parse_listen(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConsoleConfigError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]") or "127.0.0.1", int(port)


def is_loopback(host: str) -> bool:
    """Only a loopback address literal or ``localhost`` counts; names are never resolved."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def read_token(path: str | None) -> str | None:
    if path:
        try:
            token = open(path, encoding="utf-8").read().strip()
        except OSError as exc:
            raise ConsoleConfigError(f"--token-file {path}: {exc.strerror}") from None
    else:
        token = os.environ.get(TOKEN_ENV, "").strip()
    if token and len(token) < MIN_TOKEN_CHARS:
        raise ConsoleConfigError(f"the operator token must have at least {MIN_TOKEN_CHARS} characters")
    return token or None


def check_security(host: str, token: str | None, curve_secret: str | None, curve_server: str | None) -> None:
    """Loopback, or a token and CURVE keys: the rule of the module docstring."""
    if is_loopback(host):
        return
    missing = [what for what, have in (("an operator token (--token-file or $" + TOKEN_ENV + ")", token),
                                       ("CURVE keys towards the service (--curve-secret-key and "
                                        "--curve-server-key)", curve_secret and curve_server))
               if not have]
    if missing:
        raise ConsoleConfigError(f"refusing to listen on {host}: a non-loopback console needs "
                                 + " and ".join(missing))


def add_arguments(p: argparse.ArgumentParser) -> None:
    from controller.service import protocol as P

    p.add_argument("--service", default=P.DEFAULT_COMMAND_ENDPOINT, metavar="EP",
                   help="the service's command endpoint (default %(default)s)")
    p.add_argument("--telemetry", default=P.DEFAULT_TELEMETRY_ENDPOINT, metavar="EP",
                   help="the service's telemetry endpoint (default %(default)s)")
    p.add_argument("--listen", default="127.0.0.1:8080", metavar="HOST:PORT",
                   help="address of the web page (default %(default)s; anything but loopback "
                        "needs --token-file and CURVE keys)")
    p.add_argument("--token-file", default=None, metavar="FILE",
                   help=f"operator token the page asks for (or ${TOKEN_ENV})")
    p.add_argument("--curve-secret-key", default=None, metavar="FILE",
                   help="this console's CURVE secret key file (shaketable ctl keygen)")
    p.add_argument("--curve-server-key", default=None, metavar="FILE",
                   help="the service's CURVE public key file")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="wait per attempt for a reply (load and set_params: 30 s)")


def run(args: argparse.Namespace) -> int:
    from controller.console.bridge import ServiceBridge
    from controller.console.server import Console, serve

    host, port = parse_listen(args.listen)
    token = read_token(args.token_file)
    check_security(host, token, args.curve_secret_key, args.curve_server_key)
    bridge = ServiceBridge(args.service, args.telemetry, curve_secret_key_path=args.curve_secret_key,
                           curve_server_key=args.curve_server_key, timeout_s=args.timeout)
    console = Console(bridge, token=token)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await serve(console, host, port, stop=stop,
                    ready=lambda url: print(f"console: serving {url} for {args.service}",
                                            file=sys.stderr, flush=True))

    try:
        asyncio.run(main())
    except OSError as exc:
        raise ConsoleConfigError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return 0
