"""What the operator server enforces before and around a request: where it may bind, whose
CURVE keys it accepts, and which repeats it answers from a cache instead of executing.

Used by :mod:`controller.service.server` (which re-exports every name here).  Pure apart from
reading key files.

Exception tree::

    OperatorError (RuntimeError)
     +-- OperatorSecurityError   refused to start: non-loopback bind without CURVE, bad key files
     +-- OperatorBindError       a socket could not bind (address in use, bad endpoint)
    (both also config.ConfigError, so the CLI prints them as one line)
"""

from __future__ import annotations

import dataclasses
import hashlib
import ipaddress
import os
from collections import OrderedDict
from typing import Any

from controller.service.config import ConfigError


class OperatorError(RuntimeError):
    """Base of the operator server's errors."""


class OperatorSecurityError(OperatorError, ConfigError):
    """The server refuses to start: its binding or its CURVE keys are not safe to use.
    Also a ConfigError (key ``operator``), so ``shaketable serve`` reports it in one line."""

    def __init__(self, message: str):
        ConfigError.__init__(self, "operator", message)


class OperatorBindError(OperatorError, ConfigError):
    """A socket could not bind its endpoint (in use, or not an address of this host).
    Also a ConfigError naming the endpoint key, for the same one-line report."""

    def __init__(self, key: str, message: str):
        ConfigError.__init__(self, key, message)


#: Commands waiting for (or inside) the command worker before new ones are refused ``busy``.


# -- binding policy ------------------------------------------------------------------------
def endpoint_is_local(endpoint: str) -> bool:
    """True for tcp on a loopback address (127.0.0.0/8, ::1, localhost), ipc and inproc.

    Wildcards (``*``, ``0.0.0.0``), interface names and other host names count as
    non-local: the check is on the text, never on name resolution, so it cannot be fooled by a
    resolver and never touches the network.
    """
    transport, sep, rest = endpoint.partition("://")
    if not sep:
        return False
    if transport in ("ipc", "inproc"):
        return True
    if transport != "tcp":
        return False
    if ";" in rest:  # "source;destination" form: both must be local
        return all(endpoint_is_local(f"tcp://{part}") for part in rest.split(";"))
    host, colon, port = rest.rpartition(":")
    if not colon or not port:
        return False
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind_policy(endpoint: str, curve_enabled: bool) -> None:
    """Refuse (OperatorSecurityError) a non-local bind without CURVE.  Runs before any bind."""
    if not endpoint_is_local(endpoint) and not curve_enabled:
        raise OperatorSecurityError(
            f"refusing to bind {endpoint}: a non-loopback operator endpoint needs CURVE "
            f"(set curve_secret_key_path and curve_authorized_dir in [operator]; "
            f"`shaketable ctl keygen` makes the keys)")


@dataclasses.dataclass(frozen=True)
class CurveServerKeys:
    public_key: bytes     # z85
    secret_key: bytes     # z85
    clients_dir: str


def load_curve_config(config: Any) -> CurveServerKeys | None:
    """The server's CURVE keys from the config, None when CURVE is off; OperatorSecurityError
    for a half-configured or unreadable setup (never silently falls back to no security)."""
    secret_path = getattr(config, "curve_secret_key_path", "") or ""
    clients_dir = getattr(config, "curve_authorized_dir", "") or ""
    if not secret_path and not clients_dir:
        return None
    if not secret_path or not clients_dir:
        raise OperatorSecurityError("operator: CURVE needs both curve_secret_key_path and "
                                    "curve_authorized_dir")
    from controller.service import keys
    try:
        public, secret = keys.load_keypair(secret_path, need_secret=True)
    except (OSError, ValueError) as exc:
        raise OperatorSecurityError(f"cannot load the server's CURVE key {secret_path}: {exc}") from None
    if not os.path.isdir(clients_dir):
        raise OperatorSecurityError(f"CURVE client allow-list {clients_dir} is not a directory")
    if not keys.list_public_keys(clients_dir):
        raise OperatorSecurityError(f"CURVE client allow-list {clients_dir} holds no public keys (*.key)")
    return CurveServerKeys(public, secret, str(clients_dir))


# -- de-duplication ------------------------------------------------------------------------
class ReplyCache:
    """The last ``depth`` replies of each client, for at most ``max_clients`` clients (least
    recently seen evicted), keyed by (authenticated key, client id) and request id.

    Each entry keeps a digest of the request frame, so a reused id with a different body is
    told apart from a retry.  Owned by the operator thread; not thread-safe.
    """

    def __init__(self, depth: int = 32, max_clients: int = 1024):
        if depth < 1 or max_clients < 1:
            raise ValueError("depth and max_clients must be >= 1")
        self.depth = depth
        self.max_clients = max_clients
        self._clients: OrderedDict[tuple, OrderedDict[str, tuple[bytes, bytes]]] = OrderedDict()

    @staticmethod
    def digest(frame: bytes) -> bytes:
        return hashlib.blake2b(frame, digest_size=16).digest()

    def get(self, client: tuple, request_id: str) -> tuple[bytes, bytes] | None:
        """(request digest, reply frame) of a request already answered, else None."""
        replies = self._clients.get(client)
        if replies is None:
            return None
        self._clients.move_to_end(client)
        return replies.get(request_id)

    def put(self, client: tuple, request_id: str, request_digest: bytes, reply: bytes) -> None:
        replies = self._clients.get(client)
        if replies is None:
            replies = self._clients[client] = OrderedDict()
            while len(self._clients) > self.max_clients:
                self._clients.popitem(last=False)
        self._clients.move_to_end(client)
        replies[request_id] = (request_digest, reply)
        while len(replies) > self.depth:
            replies.popitem(last=False)

    def __len__(self) -> int:
        return len(self._clients)


__all__ = ["OperatorError", "OperatorSecurityError", "OperatorBindError", "endpoint_is_local",
           "check_bind_policy", "CurveServerKeys", "load_curve_config", "ReplyCache"]
