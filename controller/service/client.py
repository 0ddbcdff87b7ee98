"""The console side of the operator interface: a Lazy Pirate command client and a subscriber.

Everything here runs on the caller's thread and owns its sockets; make one client per thread.

* :class:`OperatorClient` -- REQ socket, Lazy Pirate (zguide ch. 4): send, poll with a timeout;
  no reply -> close and reopen the socket and resend the *same* request (same id, same bytes,
  so the server's de-duplication answers a retry from its cache instead of executing twice);
  give up after ``retries`` resends with :class:`OperatorTimeout`.
* :class:`TelemetrySubscriber` -- SUB socket; the late-joining console subscribes first, then
  takes a ``status`` snapshot and drops published messages older than it (``seq <= pub_seq``).

Exception tree::

    OperatorClientError (RuntimeError)
     +-- OperatorTimeout (also TimeoutError)   no reply after all attempts
     +-- OperatorAuthError                     the CURVE handshake was refused
     +-- CommandRefused                        the service answered ok=false (from check())
    protocol.ProtocolError (ValueError)        bad arguments caught locally, or a malformed reply
"""

from __future__ import annotations

import os
import time
import uuid
from typing import Any

import zmq
from zmq.utils.monitor import recv_monitor_message

from controller.service import protocol as P

_HANDSHAKE_FAILURES = (zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                       | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)


class OperatorClientError(RuntimeError):
    """Base of the operator client's errors."""


class OperatorTimeout(OperatorClientError, TimeoutError):
    """No reply from the service after every attempt."""


class OperatorAuthError(OperatorClientError):
    """The service refused the CURVE handshake (unknown key, or security mismatch)."""


class CommandRefused(OperatorClientError):
    """The service answered ok=false.  ``code``/``message`` are the reply's error; ``reply``
    is the whole :class:`~controller.service.protocol.Reply`."""

    def __init__(self, reply: P.Reply):
        super().__init__(f"{reply.error_code}: {reply.error_message} (state {reply.state})")
        self.code = reply.error_code
        self.message = reply.error_message
        self.reply = reply


class _CurveClientKeys:
    """The client's CURVE keypair and the server's public key, all z85."""

    def __init__(self, secret_key_path: str | os.PathLike, server_key: str | bytes | os.PathLike):
        from controller.service import keys
        try:
            self.public, self.secret = keys.load_keypair(secret_key_path, need_secret=True)
            self.server = keys.load_public_key(server_key)
        except (OSError, ValueError) as exc:
            raise OperatorAuthError(f"cannot load CURVE keys: {exc}") from None

    def apply(self, sock: zmq.Socket) -> None:
        sock.curve_secretkey = self.secret
        sock.curve_publickey = self.public
        sock.curve_serverkey = self.server


def _curve_keys(secret_key_path, server_key) -> _CurveClientKeys | None:
    if not secret_key_path and not server_key:
        return None
    if not secret_key_path or not server_key:
        raise OperatorAuthError("CURVE needs both the client's secret key file and the server's public key")
    return _CurveClientKeys(secret_key_path, server_key)


class OperatorClient:
    """Command client with Lazy Pirate retries.

    ``timeout_s`` is the wait per attempt; ``retries`` is how many times a request is resent
    after the first attempt (so at most ``1 + retries`` attempts, ``(1 + retries) * timeout_s``
    in all).  ``client_id`` defaults to a random one per client object; request ids are
    ``client_id:seq`` with ``seq`` counting from 1.  CURVE: pass this console's secret key file
    and the server's public key (file or z85 text).
    """

    def __init__(self, endpoint: str = P.DEFAULT_COMMAND_ENDPOINT, timeout_s: float = 2.0,
                 retries: int = 2, *, client_id: str | None = None,
                 curve_secret_key_path: str | os.PathLike | None = None,
                 curve_server_key: str | bytes | os.PathLike | None = None,
                 context: zmq.Context | None = None):
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.endpoint = endpoint
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.client_id = client_id or f"c{uuid.uuid4().hex[:16]}"
        P.make_request_id(self.client_id, 0)   # validates the id's alphabet now, not at first call
        self._curve = _curve_keys(curve_secret_key_path, curve_server_key)
        # The process-wide context, never one of its own: a client nobody closed would
        # otherwise leave a context whose collection (zmq_ctx_term) waits forever for its
        # still-open socket.
        self._context = context if context is not None else zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._monitor: zmq.Socket | None = None
        self._seq = 0
        self.attempts_last_call = 0          # attempts the last call() needed (diagnostics, tests)

    # -- public API -------------------------------------------------------------------------
    def call(self, cmd: str, **args: Any) -> P.Reply:
        """Send one command and return its reply (ok or refused).  Raises
        :class:`~controller.service.protocol.ProtocolError` for arguments the schema rejects
        (nothing is sent), :class:`OperatorTimeout` / :class:`OperatorAuthError` otherwise."""
        self._seq += 1
        request_id = P.make_request_id(self.client_id, self._seq)
        return self._exchange(request_id, P.encode_request(request_id, cmd, args))

    def check(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Like :meth:`call`, but return the result and raise :class:`CommandRefused` on ok=false."""
        reply = self.call(cmd, **args)
        if not reply.ok:
            raise CommandRefused(reply)
        return reply.result or {}

    def subscribe(self, telemetry_endpoint: str = P.DEFAULT_TELEMETRY_ENDPOINT,
                  topics: tuple[bytes, ...] = P.TOPICS, sync_timeout_s: float | None = None
                  ) -> TelemetrySubscriber:
        """A subscriber already holding a ``status`` snapshot (late-joining console): subscribe
        first, then snapshot.  Shares this client's context and CURVE keys; same thread."""
        sub = TelemetrySubscriber(telemetry_endpoint, topics, context=self._context, _curve=self._curve)
        try:
            sub.sync(self, self.timeout_s if sync_timeout_s is None else sync_timeout_s)
        except BaseException:
            sub.close()
            raise
        return sub

    def close(self) -> None:
        """Close the socket (linger 0)."""
        self._close_socket()

    def __enter__(self) -> OperatorClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- Lazy Pirate ------------------------------------------------------------------------
    def _open_socket(self) -> zmq.Socket:
        sock = self._context.socket(zmq.REQ)
        sock.linger = 0
        sock.maxmsgsize = P.MAX_TRANSPORT_BYTES
        if self._curve is not None:
            self._curve.apply(sock)
        # The monitor tells a refused handshake apart from a silent service, so a wrong key
        # fails at once with a clear message instead of after every retry.
        self._monitor = sock.get_monitor_socket(_HANDSHAKE_FAILURES)
        sock.connect(self.endpoint)
        self._sock = sock
        return sock

    def _close_socket(self) -> None:
        sock, mon = self._sock, self._monitor
        self._sock = self._monitor = None
        if sock is not None:
            if mon is not None:
                try:
                    sock.disable_monitor()
                except zmq.ZMQError:
                    pass
            sock.close(linger=0)
        if mon is not None:
            mon.close(linger=0)

    def _exchange(self, request_id: str, frame: bytes) -> P.Reply:
        attempts = 1 + self.retries
        for attempt in range(1, attempts + 1):
            self.attempts_last_call = attempt
            sock = self._sock or self._open_socket()
            sock.send(frame)
            reply_frame = self._wait(sock)
            if reply_frame is not None:
                reply = P.decode_reply(reply_frame)
                if reply.id is not None and reply.id != request_id:
                    self._close_socket()
                    raise P.ProtocolError(P.ErrorCode.BAD_ID,
                                          f"reply id {reply.id} does not match request {request_id}")
                return reply
            # No reply: a REQ socket cannot send again without a reply, so it is dropped
            # and reopened (Lazy Pirate); linger 0 discards the unsent request.
            self._close_socket()
        raise OperatorTimeout(f"no reply from {self.endpoint} after {attempts} attempt(s) of "
                              f"{self.timeout_s:g} s (is the service running? with CURVE, "
                              f"are the keys right?)")

    def _wait(self, sock: zmq.Socket) -> bytes | None:
        """The reply frame, or None after timeout_s; OperatorAuthError on a refused handshake."""
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        poller.register(self._monitor, zmq.POLLIN)
        deadline = time.monotonic() + self.timeout_s
        while (remaining_s := deadline - time.monotonic()) > 0:
            ready = dict(poller.poll(max(1, int(remaining_s * 1000))))
            if sock in ready:
                return sock.recv()
            if self._monitor in ready:
                event = recv_monitor_message(self._monitor)
                if event["event"] & _HANDSHAKE_FAILURES:
                    self._close_socket()
                    raise OperatorAuthError(
                        f"{self.endpoint} refused the security handshake "
                        f"({_event_name(event['event'])}): the service needs CURVE keys this "
                        f"console does not have, or does not allow its key")
        return None


def _event_name(event: int) -> str:
    names = {zmq.EVENT_HANDSHAKE_FAILED_AUTH: "authentication refused",
             zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "security protocol mismatch",
             zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "handshake failed"}
    return names.get(event, f"event {event}")


class TelemetrySubscriber:
    """SUB socket on the telemetry endpoint.  It subscribes in the constructor; :meth:`sync`
    then takes the snapshot.  Runs on the caller's thread.

    ``snapshot`` is the ``status`` reply after :meth:`sync`; :meth:`recv` skips messages with
    ``seq <= snapshot.pub_seq`` (already reflected in the snapshot).  ``gaps`` counts messages
    lost between two received ones (counted only when subscribed to every topic, since ``seq``
    runs across all topics).
    """

    def __init__(self, endpoint: str = P.DEFAULT_TELEMETRY_ENDPOINT,
                 topics: tuple[bytes, ...] = P.TOPICS, *,
                 curve_secret_key_path: str | os.PathLike | None = None,
                 curve_server_key: str | bytes | os.PathLike | None = None,
                 context: zmq.Context | None = None, _curve: _CurveClientKeys | None = None):
        self.endpoint = endpoint
        self.topics = tuple(topics)
        self._wants_heartbeats = any(P.TOPIC_HEARTBEAT.startswith(t) for t in self.topics)
        # seq counts every topic, so a jump means loss only when every topic is subscribed.
        self._counts_gaps = all(any(t.startswith(s) for s in self.topics) for t in P.TOPICS)
        self._curve = _curve if _curve is not None else _curve_keys(curve_secret_key_path, curve_server_key)
        self._context = context if context is not None else zmq.Context.instance()  # as above
        self._sock = self._context.socket(zmq.SUB)
        self._sock.linger = 0
        self._sock.maxmsgsize = P.MAX_TRANSPORT_BYTES
        if self._curve is not None:
            self._curve.apply(self._sock)
        # The heartbeat topic is always subscribed: sync() waits for the beat the server sends
        # to each new subscription.  recv() hides heartbeats unless they were asked for.
        for t in {*self.topics, P.TOPIC_HEARTBEAT}:
            self._sock.subscribe(t)
        self._sock.connect(endpoint)
        self._pending: list[P.PubMessage] = []
        self._last_seq: int | None = None
        self.snapshot: P.Reply | None = None
        self.synced = False        # a message arrived before the snapshot: subscription confirmed
        self.gaps = 0

    def sync(self, client: OperatorClient, timeout_s: float = 2.0) -> P.Reply:
        """Wait (up to ``timeout_s``) for the first published message -- the server sends a
        heartbeat to every new subscription -- so the subscription is known to be live, then
        ask ``status``.  Without that wait, messages between the snapshot and the subscription
        taking effect would be lost silently."""
        first = self._recv_raw(timeout_s)
        if first is not None:
            self.synced = True
            self._pending.append(first)
        self.snapshot = client.call("status")
        return self.snapshot

    def recv(self, timeout_s: float) -> P.PubMessage | None:
        """The next message newer than the snapshot, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._pending.pop(0) if self._pending else \
                self._recv_raw(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return None
            if self.snapshot is not None and msg.seq <= self.snapshot.pub_seq:
                continue
            if msg.topic == P.TOPIC_HEARTBEAT and not self._wants_heartbeats:
                continue
            if self._counts_gaps and self._last_seq is not None and msg.seq > self._last_seq + 1:
                self.gaps += msg.seq - self._last_seq - 1
            self._last_seq = msg.seq
            return msg

    def _recv_raw(self, timeout_s: float) -> P.PubMessage | None:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int(max(0.0, deadline - time.monotonic()) * 1000)
            if not self._sock.poll(remaining_ms, zmq.POLLIN):
                return None
            frames = self._sock.recv_multipart()
            try:
                return P.decode_pub(frames)
            except P.ProtocolError:
                # A malformed publication is skipped, not fatal: the console keeps watching.
                if time.monotonic() >= deadline:
                    return None

    def close(self) -> None:
        self._sock.close(linger=0)

    def __enter__(self) -> TelemetrySubscriber:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
