"""The service side of the operator interface: commands on a ROUTER, telemetry on an XPUB.

Threads and sockets::

    operator thread (this module)      owns the ROUTER (commands) and the XPUB (telemetry,
                                       events, heartbeats); calls core.handle() for the
                                       immediate commands (ping, status, stop, abort);
                                       nothing else touches either socket
    command worker                     calls core.handle() for every other command, one at a
                                       time in arrival order, and hands each reply back over
                                       an inproc PAIR socket the operator thread polls
    ZAP thread (zmq.auth)              checks CURVE client keys against the allow-list, only
                                       when CURVE is enabled
    any other thread                   calls on_event()/on_telemetry() (ServiceCore does so
                                       from its dispatcher thread): one deque append, no socket,
                                       no lock, no blocking -- safe even in a real-time path

The operator thread polls both sockets with a short timeout (one telemetry period) and on every
wake publishes what the callbacks queued, so published messages leave from the thread that owns
the socket.  The protocol itself (schemas, limits, error codes) is in
:mod:`controller.service.protocol`; the human specification is ``docs/OPERATOR_PROTOCOL.md``.

Configuration: ``controller.service.config.OperatorConfig`` (the ``[operator]`` section):
``command_endpoint``, ``telemetry_endpoint``, ``telemetry_rate_hz``, ``curve_secret_key_path``,
``curve_authorized_dir``.  Any object with those attributes works.

Security: a bind to anything but loopback (or ipc/inproc) is refused unless CURVE is configured
(server secret key + a directory of allowed client public keys); with CURVE, clients whose key
is not in the directory never complete the handshake, so they get no reply at all.  The config
parser already rejects non-loopback endpoints; this module checks again before binding, so an
object built in code cannot bypass the rule.

The binding policy, the CURVE key loading, the reply cache and the exception tree are in
:mod:`controller.service.server_policy`.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import queue
import threading
import time
from typing import Any, Protocol

import structlog
import zmq

from controller.service import protocol as P
from controller.service.commands import COMMANDS
from controller.service.config import OperatorConfig
# The binding policy, CURVE keys, de-duplication and the errors live in server_policy.py;
# they are re-exported here, where the server's users have always found them.
from controller.service.server_policy import (OperatorBindError, OperatorError,  # noqa: F401 (re-exported)
                                              OperatorSecurityError, ReplyCache,
                                              check_bind_policy, endpoint_is_local,
                                              load_curve_config)

log = structlog.get_logger("controller.service.server")


MAX_QUEUED_COMMANDS = 16


@dataclasses.dataclass
class _Pending:
    """A command handed to the worker: its token, request digest and who waits for it."""

    token: int
    digest: bytes
    envelopes: list


class Core(Protocol):
    """What the server needs of the service core."""

    state: Any

    def handle(self, command: str, args: dict) -> dict: ...


@dataclasses.dataclass
class ServerStats:
    """Counters, written by the operator thread only (read them for diagnostics)."""

    requests: int = 0            # well-formed requests executed by the core
    refused: int = 0             # of those, refused by the core (CommandError)
    malformed: int = 0           # frames answered with a protocol error
    dedup_hits: int = 0          # repeats answered from the cache, not executed
    internal_errors: int = 0     # core raised something that is not a CommandError
    published: int = 0           # messages sent on the XPUB
    pub_dropped: int = 0         # messages dropped (queue overflow, HWM, not encodable)


class OperatorServer:
    """ZeroMQ operator interface of the service.

    ``OperatorServer(core, config).start()`` binds a ROUTER (commands) and an XPUB (telemetry)
    in a thread of its own and returns once both are bound (or raises).  Pass
    :meth:`on_event` and :meth:`on_telemetry` to the core as its callbacks.  :meth:`stop`
    closes both sockets (linger 0), joins the thread and, if the server made its own context,
    terminates it; it is also the context manager's exit.

    ``core.handle()`` runs on the operator thread for the commands the table marks immediate,
    and on the command worker for the others, so a slow ``load`` never delays an ``abort``.
    """

    def __init__(self, core: Core, config: Any = None, *, context: zmq.Context | None = None,
                 heartbeat_interval_s: float = 1.0, dedup_depth: int = 32, max_clients: int = 1024,
                 event_queue_len: int = 4096, telemetry_queue_len: int = 1024):
        self._core = core
        if config is None:
            config = OperatorConfig()
        cfg = self._config = config
        self._command_endpoint_cfg = cfg.command_endpoint
        self._telemetry_endpoint_cfg = cfg.telemetry_endpoint
        rate_hz = float(cfg.telemetry_rate_hz)
        self._heartbeat_interval_s = float(heartbeat_interval_s)
        if not rate_hz > 0 or not self._heartbeat_interval_s > 0:
            raise OperatorError("telemetry_rate_hz and heartbeat_interval_s must be > 0")
        # Wake at least once per telemetry period (so queued samples leave promptly) and at
        # most every 100 ms (so stop() and heartbeats stay responsive at low rates).
        self._tick_ms = max(1, min(100, round(1000.0 / rate_hz)))
        # Security is decided here, before any socket exists: a refused configuration never binds.
        self._curve = load_curve_config(cfg)
        for ep in (self._command_endpoint_cfg, self._telemetry_endpoint_cfg):
            check_bind_policy(ep, self._curve is not None)

        self._given_context = context
        self._context: zmq.Context | None = None
        self._auth = None
        self._cache = ReplyCache(dedup_depth, max_clients)
        # deque.append/popleft are atomic in CPython: the callbacks need no lock.  A full
        # telemetry queue drops its oldest sample (a stale value is worthless); a full event
        # queue too, but 4096 events means the operator thread has been stuck for a long time.
        self._events: collections.deque = collections.deque(maxlen=event_queue_len)
        self._telemetry: collections.deque = collections.deque(maxlen=telemetry_queue_len)
        self._events_in = 0
        self._telemetry_in = 0
        self._events_out = 0
        self._telemetry_out = 0
        self._stop_flag = threading.Event()
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._pub_seq = 0
        self._started_mono = 0.0
        self._malformed_since_log = 0
        self._malformed_last_code = ""
        self._malformed_log_due = 0.0
        self.stats = ServerStats()
        # Commands that are not immediate wait here for the command worker (FIFO); the
        # worker answers over an inproc socket the operator thread polls.
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._pending: dict[tuple, _Pending] = {}
        self._tokens = itertools.count(1)
        self._worker: threading.Thread | None = None
        self._worker_endpoint = f"inproc://operator-worker-{id(self):x}"
        self.command_endpoint: str | None = None    # as bound (port resolved), after start()
        self.telemetry_endpoint: str | None = None

    # -- callbacks: run on the core's threads -----------------------------------------------
    def on_event(self, event: dict) -> None:
        """Queue an event for the ``event`` topic.  Any thread; never blocks.  The server
        takes the dict as it is: the caller must not change it afterwards."""
        self._events_in += 1
        self._events.append(event)

    def on_telemetry(self, sample: dict) -> None:
        """Queue a decimated telemetry sample.  Real-time safe: one deque append, no lock,
        no syscall.  The caller must not change the dict afterwards."""
        self._telemetry_in += 1
        self._telemetry.append(sample)

    # -- lifecycle: run on the caller's thread ----------------------------------------------
    @property
    def context(self) -> zmq.Context | None:
        return self._context

    @property
    def curve_public_key(self) -> bytes | None:
        """The server's public key (z85) clients need, or None without CURVE."""
        return None if self._curve is None else self._curve.public_key

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, timeout_s: float = 5.0) -> OperatorServer:
        """Bind both sockets in the operator thread; return once they are bound."""
        if self._thread is not None or self._stop_flag.is_set():
            raise OperatorError("an operator server starts once; make a new one")
        self._context = self._given_context if self._given_context is not None else zmq.Context()
        try:
            if self._curve is not None:
                from zmq.auth.thread import ThreadAuthenticator
                self._auth = ThreadAuthenticator(self._context)
                self._auth.start()
                self._auth.configure_curve(domain="*", location=self._curve.clients_dir)
            self._started_mono = time.monotonic()
            self._thread = threading.Thread(target=self._run, name="operator-server", daemon=True)
            self._thread.start()
            if not self._ready.wait(timeout_s):
                raise OperatorError(f"operator thread did not bind within {timeout_s} s")
            if self._start_error is not None:
                raise self._start_error
        except BaseException:
            self.stop()
            raise
        log.info("operator.listening", command=self.command_endpoint, telemetry=self.telemetry_endpoint,
                 curve=self._curve is not None)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the sockets, join the thread, stop the authenticator, end an own context.
        Idempotent.  Raises OperatorError if the thread does not stop or a socket leaked."""
        self._stop_flag.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                raise OperatorError(f"operator thread did not stop within {timeout_s} s")
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        ctx, self._context = self._context, None
        if ctx is not None and ctx is not self._given_context:
            leaked = [s for s in getattr(ctx, "_sockets", ()) if not s.closed]
            if leaked:
                ctx.destroy(linger=0)
                raise OperatorError(f"{len(leaked)} operator socket(s) left open at stop")
            ctx.term()

    def __enter__(self) -> OperatorServer:
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the operator thread ----------------------------------------------------------------
    def _secure(self, sock: zmq.Socket) -> None:
        sock.linger = 0
        if self._curve is not None:
            sock.curve_secretkey = self._curve.secret_key
            sock.curve_publickey = self._curve.public_key
            sock.curve_server = True

    def _run(self) -> None:
        router = xpub = done = None
        try:
            key, endpoint = "operator.command_endpoint", self._command_endpoint_cfg
            try:
                router = self._context.socket(zmq.ROUTER)
                self._secure(router)
                router.maxmsgsize = P.MAX_TRANSPORT_BYTES
                router.bind(endpoint)
                self.command_endpoint = router.last_endpoint.decode()
                key, endpoint = "operator.telemetry_endpoint", self._telemetry_endpoint_cfg
                xpub = self._context.socket(zmq.XPUB)
                self._secure(xpub)
                xpub.maxmsgsize = P.MAX_TRANSPORT_BYTES
                # Verbose: every new subscriber's subscription reaches us, not only the first
                # one per topic, so each late joiner gets an immediate heartbeat.
                xpub.xpub_verbose = 1
                xpub.bind(endpoint)
                self.telemetry_endpoint = xpub.last_endpoint.decode()
            except zmq.ZMQError as exc:
                self._start_error = OperatorBindError(key, f"cannot bind {endpoint}: {exc}")
                return
            finally:
                if self._start_error is not None:
                    self._ready.set()
            done = self._context.socket(zmq.PAIR)
            done.linger = 0
            done.bind(self._worker_endpoint)
            self._worker = threading.Thread(target=self._work, name="operator-worker", daemon=True)
            self._worker.start()
            self._ready.set()
            self._serve(router, xpub, done)
        except Exception:  # noqa: BLE001 -- the thread must never die silently
            log.exception("operator.thread_failed")
        finally:
            self._ready.set()
            self._jobs.put(None)
            if self._worker is not None:
                self._worker.join(2.0)
            for sock in (router, xpub, done):
                if sock is not None:
                    sock.close(linger=0)

    def _serve(self, router: zmq.Socket, xpub: zmq.Socket, done: zmq.Socket) -> None:
        poller = zmq.Poller()
        poller.register(router, zmq.POLLIN)
        poller.register(xpub, zmq.POLLIN)
        poller.register(done, zmq.POLLIN)
        next_heartbeat = time.monotonic()
        while not self._stop_flag.is_set():
            ready = dict(poller.poll(self._tick_ms))
            self._publish_pending(xpub)
            now = time.monotonic()
            if now >= next_heartbeat:
                self._heartbeat(xpub)
                # Absolute deadlines; a stall skips missed beats instead of bursting them.
                next_heartbeat += self._heartbeat_interval_s * max(
                    1, int((now - next_heartbeat) // self._heartbeat_interval_s) + 1)
            if xpub in ready and self._drain_subscriptions(xpub):
                self._heartbeat(xpub)
            if done in ready:
                self._answer_done(router, done)
            if router in ready:
                # Bounded batch so a flood of commands cannot starve telemetry.
                for _ in range(64):
                    try:
                        frames = router.recv_multipart(zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        break
                    self._serve_one(router, xpub, frames)

    def _drain_subscriptions(self, xpub: zmq.Socket) -> bool:
        """Read subscription messages; True if someone (re)subscribed."""
        subscribed = False
        while True:
            try:
                msg = xpub.recv(zmq.NOBLOCK)
            except zmq.Again:
                return subscribed
            subscribed |= msg[:1] == b"\x01"

    def _state_name(self) -> str:
        state = getattr(self._core, "state", None)
        if state is None:
            return "UNKNOWN"
        return state.name if hasattr(state, "name") else str(state)

    def _serve_one(self, router: zmq.Socket, xpub: zmq.Socket, frames: list[zmq.Frame]) -> None:
        # REQ clients send [identity, b"", body]; DEALER clients may omit the empty delimiter.
        # The envelope (everything up to the delimiter) goes back unchanged.
        split = next((i for i in range(1, len(frames)) if len(frames[i]) == 0), None)
        envelope, body = (frames[:split + 1], frames[split + 1:]) if split is not None else (frames[:1], frames[1:])
        if len(body) != 1:
            self._send(router, envelope, self._protocol_error(P.ProtocolError(
                P.ErrorCode.BAD_FRAME, f"a request is exactly one frame after the envelope, got {len(body)}")))
            return
        frame = body[0]
        payload = frame.bytes
        try:
            request = P.decode_request(payload)
        except P.ProtocolError as exc:
            self._send(router, envelope, self._protocol_error(exc))
            return
        # Any well-formed request is proof of a live console, a retry answered from the cache
        # included (the core's operator heartbeat, when configured, counts it).
        touch = getattr(self._core, "touch", None)
        if callable(touch):
            touch()
        client = (_user_id(frame), request.client_id)
        digest = ReplyCache.digest(payload)
        cached = self._cache.get(client, request.id)
        if cached is not None:
            if cached[0] == digest:
                self.stats.dedup_hits += 1
                self._send(router, envelope, cached[1])
            else:
                self._send(router, envelope, self._protocol_error(P.ProtocolError(
                    P.ErrorCode.DUPLICATE_ID, f"id {request.id} was already used for another request")))
            return
        key = (client, request.id)
        pending = self._pending.get(key)
        if pending is not None:     # a retry of a command the worker has not finished yet
            if pending.digest == digest:
                self.stats.dedup_hits += 1
                pending.envelopes.append(envelope)
            else:
                self._send(router, envelope, self._protocol_error(P.ProtocolError(
                    P.ErrorCode.DUPLICATE_ID, f"id {request.id} was already used for another request")))
            return
        if not COMMANDS[request.cmd].immediate:
            if len(self._pending) >= MAX_QUEUED_COMMANDS:
                self._send(router, envelope, P.encode_reply(P.make_error(
                    request.id, self._state_name(), self._pub_seq, P.ErrorCode.BUSY,
                    f"{len(self._pending)} commands are already waiting; retry later")))
                return
            token = next(self._tokens)
            self._pending[key] = _Pending(token, digest, [envelope])
            self._jobs.put((token, key, request))
            return
        # Everything the core queued before this command goes out first, so pub_seq in the
        # reply separates "before the snapshot" from "after" for a late-joining console.
        self._publish_pending(xpub)
        reply = self._execute(request)
        self._cache.put(client, request.id, digest, reply)
        self._send(router, envelope, reply)

    def _answer_done(self, router: zmq.Socket, done: zmq.Socket) -> None:
        """Send the replies the worker finished to every envelope that asked for them."""
        while True:
            try:
                token_b, reply = done.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            token = int(token_b)
            key = next((k for k, p in self._pending.items() if p.token == token), None)
            if key is None:
                continue
            pending = self._pending.pop(key)
            self._cache.put(key[0], key[1], pending.digest, reply)
            for envelope in pending.envelopes:
                self._send(router, envelope, reply)

    def _work(self) -> None:
        """The command worker: executes queued commands one at a time, in arrival order.
        A slow command (a record read, a controller build) waits here, never on the operator
        thread, so ``abort``, ``stop``, ``ping`` and ``status`` are answered meanwhile."""
        sock = self._context.socket(zmq.PAIR)
        sock.linger = 0
        sock.connect(self._worker_endpoint)
        try:
            while True:
                job = self._jobs.get()
                if job is None or self._stop_flag.is_set():
                    return
                token, _, request = job
                sock.send_multipart([str(token).encode(), self._execute(request)])
        finally:
            sock.close(linger=0)

    def _execute(self, request: P.Request) -> bytes:
        self.stats.requests += 1
        try:
            result = self._core.handle(request.cmd, dict(request.args))
        except Exception as exc:  # noqa: BLE001 -- a refusal or a bug; either way the service lives
            code, message = _command_error(exc)
            if code is None:
                self.stats.internal_errors += 1
                log.exception("operator.command_failed", cmd=request.cmd, id=request.id)
                code, message = P.ErrorCode.INTERNAL_ERROR, f"{type(exc).__name__}: {exc}"
            else:
                self.stats.refused += 1
                log.info("operator.command_refused", cmd=request.cmd, id=request.id, code=code,
                         state=self._state_name())
            return P.encode_reply(P.make_error(request.id, self._state_name(), self._pub_seq, code, message))
        if result is None:
            result = {}
        elif not isinstance(result, dict):
            result = {"value": result}
        log.info("operator.command", cmd=request.cmd, id=request.id, state=self._state_name())
        return P.encode_reply(P.make_reply(request.id, self._state_name(), self._pub_seq, result))

    def _protocol_error(self, exc: P.ProtocolError) -> bytes:
        self.stats.malformed += 1
        # A barrage of junk must not become a barrage of log lines: one summary per second.
        self._malformed_since_log += 1
        self._malformed_last_code = str(exc.code)
        now = time.monotonic()
        if now >= self._malformed_log_due:
            log.warning("operator.malformed", count=self._malformed_since_log,
                        last_code=self._malformed_last_code, message=exc.message)
            self._malformed_since_log = 0
            self._malformed_log_due = now + 1.0
        return P.encode_reply(P.make_error(exc.request_id, self._state_name(), self._pub_seq,
                                           exc.code, exc.message))

    @staticmethod
    def _send(router: zmq.Socket, envelope: list, reply: bytes) -> None:
        try:
            # ROUTER drops a reply to a vanished peer silently (ROUTER_MANDATORY off): a console
            # that went away must not disturb the service.
            router.send_multipart([*envelope, reply], zmq.NOBLOCK, copy=False)
        except zmq.Again:
            pass

    # -- publishing (operator thread only) --------------------------------------------------
    def _publish_pending(self, xpub: zmq.Socket) -> None:
        for queue, topic in ((self._events, P.TOPIC_EVENT), (self._telemetry, P.TOPIC_TELEMETRY)):
            while True:
                try:
                    data = queue.popleft()
                except IndexError:
                    break
                if topic is P.TOPIC_EVENT:
                    self._events_out += 1
                    self._publish(xpub, P.event_topic(data) if isinstance(data, dict) else topic, data)
                else:
                    self._telemetry_out += 1
                    self._publish(xpub, topic, data)

    def _heartbeat(self, xpub: zmq.Socket) -> None:
        self._publish(xpub, P.TOPIC_HEARTBEAT, {
            "state": self._state_name(),
            "uptime_s": round(time.monotonic() - self._started_mono, 3),
            "protocol": P.PROTOCOL_VERSION,
        })

    def _publish(self, xpub: zmq.Socket, topic: bytes, data: Any) -> None:
        if not isinstance(data, dict):
            data = {"value": data}
        try:
            frames = P.encode_pub(topic, self._pub_seq + 1, time.time(), data)
        except (TypeError, ValueError, OverflowError) as exc:
            self.stats.pub_dropped += 1
            log.warning("operator.unpublishable", topic=topic.decode(), error=str(exc))
            return
        try:
            xpub.send_multipart(frames, zmq.NOBLOCK)
        except zmq.Again:
            self.stats.pub_dropped += 1
            return
        self._pub_seq += 1
        self.stats.published += 1

    def queue_drops(self) -> dict[str, int]:
        """Samples and events lost to a full queue (the operator thread fell behind)."""
        return {"events": self._events_in - self._events_out - len(self._events),
                "telemetry": self._telemetry_in - self._telemetry_out - len(self._telemetry)}


def _user_id(frame: zmq.Frame) -> str:
    """The ZAP user id (the client's z85 public key under CURVE), '' without authentication.
    Part of the de-duplication key, so one client cannot read another's cached replies."""
    try:
        return frame.get("User-Id") or ""
    except (zmq.ZMQError, KeyError, AttributeError):
        return ""


def _command_error(exc: BaseException) -> tuple[str | None, str]:
    """(code, message) of a core refusal -- any exception with a string ``code``, as the core's
    ``CommandError(code, message)`` -- else (None, '')."""
    code = getattr(exc, "code", None)
    if not isinstance(code, str) or not code:
        return None, ""
    message = getattr(exc, "message", None)
    if not isinstance(message, str):
        message = exc.args[1] if len(exc.args) > 1 and isinstance(exc.args[1], str) else str(exc)
    return code, message
