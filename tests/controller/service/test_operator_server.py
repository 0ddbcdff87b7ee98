"""The operator server and client over real sockets on 127.0.0.1 (OS-assigned ports), against a
small in-test core with ServiceCore's handle()/state semantics.

Every fixture checks for leaked sockets: the test context refuses to end with an open socket,
and the server's stop() raises if one of its sockets is still open.
"""

from __future__ import annotations

import collections
import io
import random
import threading
import time

import msgpack
import pytest
import structlog
import zmq

from controller import cli
from controller.service import ctl as ctl_module
from controller.service import keys
from controller.service import protocol as P
from controller.service.client import (CommandRefused, OperatorAuthError, OperatorClient,
                                       OperatorTimeout, TelemetrySubscriber)
from controller.service.config import OperatorConfig
from controller.service.lifecycle import State
from controller.service.server import (OperatorBindError, OperatorError, OperatorSecurityError,
                                       OperatorServer)

pytestmark = pytest.mark.timeout(120)

LOOPBACK_ANY_PORT = "tcp://127.0.0.1:*"


# -- a core with ServiceCore's command semantics ---------------------------------------------
class CommandError(Exception):
    """Like the service's CommandError(code, message): a refusal, state unchanged."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


class FakeCore:
    """handle()/state as ServiceCore: refusals raise CommandError and change nothing; every
    executed command is counted; transitions are emitted as events through on_event."""

    def __init__(self):
        self.state = State.IDLE
        self.loaded: dict | None = None
        self.params = {"gamma_p": 1.0, "ramp_s": 2.0}
        self.calls: list[tuple[str, dict]] = []
        self.executed = collections.Counter()
        self.on_event = None
        self.fail_next: Exception | None = None
        self.last_trip: dict | None = None

    def _go(self, new: State) -> None:
        old, self.state = self.state, new
        if self.on_event is not None:
            self.on_event({"event": "state_changed", "from": old.value, "to": new.value, "why": "operator"})

    def _need(self, *states: State, cmd: str) -> None:
        if self.state not in states:
            raise CommandError("illegal_transition", f"{cmd} is not allowed in {self.state.name}")

    def handle(self, command: str, args: dict) -> dict:
        self.calls.append((command, args))
        if self.fail_next is not None:
            exc, self.fail_next = self.fail_next, None
            raise exc
        self.executed[command] += 1
        if command == "ping":
            return {"pong": True}
        if command == "status":      # the shape of ServiceCore.status(), abridged
            return {"state": self.state.value, "uptime_s": 75.0, "rate_hz": 1000, "clock": "timer",
                    "loop_alive": True, "loaded": self.loaded, "run": None, "last_run": None,
                    "timing": {"period": {"p50_us": 1000.2, "p99_us": 1012.7, "max_us": 1100.0, "n": 5000},
                               "overruns": 0, "cycles": 5000},
                    "safety": {"flags": [], "latched": [self.last_trip["cause"]] if self.last_trip else [],
                               "hydraulics_off": False, "trips": [self.last_trip] if self.last_trip else []}}
        if command == "arm":
            self._need(State.IDLE, cmd=command)
            self._go(State.ARMED)
        elif command == "disarm":
            self._need(State.ARMED, cmd=command)
            self._go(State.IDLE)
        elif command == "load":
            if self.state in (State.RUNNING, State.STOPPING):
                raise CommandError("refused_while_running", "cannot load while running")
            if args["record"] == "nonexistent":
                raise CommandError("bad_args", "no record named 'nonexistent'")
            self.loaded = {"record": args["record"], "scale": args.get("scale", 1.0),
                           "controller": args.get("controller", "mrac+tvc"),
                           "mass_kg": args.get("mass_kg", 0.0)}
            return {"state": self.state.value, **self.loaded, "duration_s": 40.0}
        elif command == "start":
            self._need(State.ARMED, cmd=command)
            if self.loaded is None:
                raise CommandError("not_loaded", "load a record first")
            self._go(State.RUNNING)
        elif command == "stop":
            self._need(State.RUNNING, cmd=command)
            self._go(State.STOPPING)
        elif command == "abort":
            self.last_trip = {"cause": "operator_abort", "tier": "INTERLOCK", "t_s": 1.5, "supervisor_cycle": 1500,
                              "message": "operator abort"}
            self._go(State.FAULT)
        elif command == "reset":
            self._need(State.FAULT, cmd=command)
            self._go(State.IDLE)
        elif command == "get_params":
            return {"params": dict(self.params)}
        elif command == "set_params":
            if self.state in (State.RUNNING, State.STOPPING):
                raise CommandError("refused_while_running", "parameters are fixed during a run")
            unknown = set(args["params"]) - set(self.params)
            if unknown:
                raise CommandError("bad_args", f"unknown parameter(s) {sorted(unknown)}")
            self.params.update(args["params"])
            return {"params": dict(self.params)}
        else:
            raise CommandError("unknown_command", command)
        return {}


# -- fixtures --------------------------------------------------------------------------------
def loopback_config(**over) -> OperatorConfig:
    fields = {"command_endpoint": LOOPBACK_ANY_PORT, "telemetry_endpoint": LOOPBACK_ANY_PORT,
              "telemetry_rate_hz": 100.0}
    fields.update(over)
    return OperatorConfig(**fields)


def open_sockets(ctx: zmq.Context) -> list:
    return [s for s in ctx._sockets if not s.closed]


@pytest.fixture(autouse=True)
def logs():
    """The server's structlog events, captured (and kept off stdout, which ctl tests read)."""
    with structlog.testing.capture_logs() as captured:
        yield captured


@pytest.fixture
def ctx():
    """The test's own context (raw sockets, clients); it must end with every socket closed."""
    c = zmq.Context()
    yield c
    leaked = open_sockets(c)
    c.destroy(linger=0)
    assert not leaked, f"{len(leaked)} test socket(s) leaked"


@pytest.fixture
def core():
    return FakeCore()


def start_server(core, **kw) -> OperatorServer:
    srv = OperatorServer(core, kw.pop("config", None) or loopback_config(), **kw)
    core.on_event = srv.on_event
    return srv.start()


def stop_server(srv: OperatorServer) -> None:
    own = srv.context
    srv.stop()                       # raises if one of the server's sockets is still open
    assert own is None or own.closed
    assert not srv.running


@pytest.fixture
def server(core):
    srv = start_server(core, heartbeat_interval_s=0.2)
    yield srv
    stop_server(srv)


@pytest.fixture
def client(server, ctx):
    c = OperatorClient(server.command_endpoint, timeout_s=2.0, retries=2, context=ctx)
    yield c
    c.close()


def raw_exchange(ctx, endpoint: str, frames: list[bytes], timeout_s: float = 2.0) -> list[bytes] | None:
    """Send raw frames from a DEALER (which adds no delimiter itself); the reply frames or None."""
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    try:
        s.connect(endpoint)
        s.send_multipart(frames)
        if s.poll(int(timeout_s * 1000), zmq.POLLIN):
            return s.recv_multipart()
        return None
    finally:
        s.close()


def decode_dealer_reply(frames: list[bytes]) -> P.Reply:
    assert frames[0] == b"" and len(frames) == 2, frames
    return P.decode_reply(frames[1])


def wait_until(pred, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


# -- every command ---------------------------------------------------------------------------
# (command, args, state after) -- walks the whole lifecycle through every command once or more.
SCRIPT = [
    ("ping", {}, "IDLE"),
    ("status", {}, "IDLE"),
    ("get_params", {}, "IDLE"),
    ("set_params", {"params": {"gamma_p": 0.5}}, "IDLE"),
    ("load", {"record": "elcentro", "scale": 0.5, "controller": "mrac", "mass_kg": 7500.0}, "IDLE"),
    ("arm", {}, "ARMED"),
    ("disarm", {}, "IDLE"),
    ("arm", {}, "ARMED"),
    ("start", {}, "RUNNING"),
    ("stop", {}, "STOPPING"),
    ("abort", {}, "FAULT"),
    ("reset", {}, "IDLE"),
]


def test_script_covers_every_command():
    assert {c for c, _, _ in SCRIPT} == set(P.COMMANDS)


def test_every_command_round_trip(client, core):
    for i, (cmd, args, state) in enumerate(SCRIPT, start=1):
        reply = client.call(cmd, **args)
        assert reply.ok, (cmd, reply)
        assert reply.state == state == core.state.name, cmd
        assert reply.id == f"{client.client_id}:{i}"
        assert core.calls[-1] == (cmd, args)
    assert client.call("get_params").result == {"params": {"gamma_p": 0.5, "ramp_s": 2.0}}
    assert client.call("status").result["loaded"]["record"] == "elcentro"


@pytest.mark.parametrize("cmd, args, code", [
    ("disarm", {}, "illegal_transition"),
    ("start", {}, "illegal_transition"),
    ("reset", {}, "illegal_transition"),
    ("load", {"record": "nonexistent"}, "bad_args"),
    ("set_params", {"params": {"nope": 1}}, "bad_args"),
])
def test_refusals_carry_the_core_code_and_change_nothing(client, core, cmd, args, code):
    before = core.state
    reply = client.call(cmd, **args)
    assert (reply.ok, reply.error_code, reply.state) == (False, code, before.name)
    assert core.state is before and core.loaded is None
    with pytest.raises(CommandRefused) as info:
        client.check(cmd, **args)
    assert info.value.code == code


def test_not_loaded_and_refused_while_running(client, core):
    client.check("arm")
    assert client.call("start").error_code == "not_loaded"
    client.check("load", record="kobe")
    client.check("start")
    reply = client.call("load", record="taft")
    assert (reply.error_code, reply.state, core.loaded["record"]) == ("refused_while_running", "RUNNING", "kobe")


def test_a_core_bug_is_an_internal_error_and_the_server_lives(client, core):
    core.fail_next = ZeroDivisionError("oops")
    reply = client.call("arm")
    assert (reply.ok, reply.error_code, reply.state) == (False, "internal_error", "IDLE")
    assert "ZeroDivisionError" in reply.error_message
    assert client.call("arm").ok


def test_bad_arguments_are_caught_before_sending(client, core):
    with pytest.raises(P.ProtocolError) as info:
        client.call("load", record="kobe", scale=20.0)
    assert info.value.code == P.ErrorCode.BAD_ARGS
    with pytest.raises(P.ProtocolError):
        client.call("launch")
    assert core.calls == []


# -- de-duplication --------------------------------------------------------------------------
def test_a_repeated_request_id_is_executed_once(server, core, ctx):
    frame = P.encode_request("console:1", "arm")
    replies = []
    for _ in range(3):
        # A fresh DEALER each time, as a Lazy Pirate client reopens its socket: the ZeroMQ
        # identity changes, the request id does not.
        replies.append(raw_exchange(ctx, server.command_endpoint, [b"", frame]))
    assert core.executed["arm"] == 1
    assert replies[0] == replies[1] == replies[2]
    assert decode_dealer_reply(replies[0]).ok
    assert server.stats.dedup_hits == 2
    # the next sequence number is a new request: executed (and refused, already armed)
    r = decode_dealer_reply(raw_exchange(ctx, server.command_endpoint, [b"", P.encode_request("console:2", "arm")]))
    assert (r.ok, r.error_code, core.executed["arm"]) == (False, "illegal_transition", 2)


def test_a_cached_refusal_is_replayed_not_re_executed(server, core, ctx):
    frame = P.encode_request("console:1", "start")
    first = raw_exchange(ctx, server.command_endpoint, [b"", frame])
    assert decode_dealer_reply(first).error_code == "illegal_transition"
    core.state = State.ARMED                 # the state changed meanwhile
    core.loaded = {"record": "kobe"}
    assert raw_exchange(ctx, server.command_endpoint, [b"", frame]) == first
    assert core.executed["start"] == 1 and core.state is State.ARMED


def test_same_sequence_number_from_another_client_is_executed(server, core, ctx):
    for cid in ("alpha", "beta"):
        raw_exchange(ctx, server.command_endpoint, [b"", P.encode_request(f"{cid}:1", "ping")])
    assert core.executed["ping"] == 2


def test_a_reused_id_with_another_body_is_refused(server, core, ctx):
    raw_exchange(ctx, server.command_endpoint, [b"", P.encode_request("console:1", "arm")])
    r = decode_dealer_reply(raw_exchange(ctx, server.command_endpoint,
                                         [b"", P.encode_request("console:1", "abort")]))
    assert (r.ok, r.error_code) == (False, "duplicate_id")
    assert core.executed["abort"] == 0 and core.state is State.ARMED


# -- malformed messages ----------------------------------------------------------------------
def _barrage(rng: random.Random, n: int):
    """(frames after the delimiter, allowed error codes) for n malformed requests."""
    E = P.ErrorCode
    good = {"v": P.PROTOCOL_VERSION, "id": "junk:1", "cmd": "ping", "args": {}}
    scalars = [None, True, 1.5, -3, "s", b"b", [], [1, "x"], {"a": 1}]
    for i in range(n):
        kind = i % 10
        if kind == 0:
            yield [rng.randbytes(rng.randint(1, 300))], None   # any protocol error
        elif kind == 1:
            yield [msgpack.packb(rng.choice([s for s in scalars if not isinstance(s, dict)]))], {E.NOT_A_MAP}
        elif kind == 2:
            field = rng.choice(["v", "id", "cmd", "args"])
            wrong = [s for s in scalars if type(s) is not type(good[field])]
            msg = dict(good, **{field: rng.choice(wrong)})
            yield [msgpack.packb(msg)], {E.WRONG_TYPE, E.VERSION_MISMATCH, E.BAD_ID, E.MISSING_FIELD}
        elif kind == 3:
            cmd = "".join(rng.choice("abcdefghijklmnopqrstuvwxyz_-") for _ in range(rng.randint(1, 20)))
            yield [msgpack.packb(dict(good, cmd=cmd + "!"))], {E.UNKNOWN_COMMAND}
        elif kind == 4:
            yield [rng.randbytes(P.MAX_FRAME_BYTES + 1 + rng.randint(0, 100_000))], {E.OVERSIZE}
        elif kind == 5:
            yield [msgpack.packb(good), msgpack.packb(good)], {E.BAD_FRAME}
        elif kind == 6:
            yield [], {E.BAD_FRAME}
        elif kind == 7:
            yield [b""], {E.BAD_FRAME}
        elif kind == 8:
            args = rng.choice([{"record": 5}, {"record": "kobe", "scale": -1}, {"record": "kobe", "x": 1},
                               {"desired_acc_m_s2": "0.5"}, {"record": "kobe", "mass_kg": float("nan")}])
            yield [msgpack.packb(dict(good, cmd="load", args=args))], {E.BAD_ARGS}
        else:
            field = rng.choice(["v", "id", "cmd", "args"])
            yield [msgpack.packb({k: v for k, v in good.items() if k != field})], \
                {E.MISSING_FIELD, E.VERSION_MISMATCH}


def test_a_thousand_malformed_messages_each_get_an_error_and_change_nothing(server, core, ctx, logs):
    core.state = State.ARMED           # a state a stray disarm/start/abort would visibly change
    core.loaded = {"record": "kobe"}
    s = ctx.socket(zmq.DEALER)
    s.linger = 0
    s.connect(server.command_endpoint)
    seen = collections.Counter()
    try:
        for i, (body, allowed) in enumerate(_barrage(random.Random(20240601), 1000)):
            s.send_multipart([b"", *body])
            assert s.poll(5000, zmq.POLLIN), f"no reply to malformed message {i}"
            reply = decode_dealer_reply(s.recv_multipart())
            assert not reply.ok and reply.state == "ARMED", (i, reply)
            assert reply.error_code in {c.value for c in P.ErrorCode}
            if allowed is not None:
                assert reply.error_code in allowed, (i, body[:1], reply)
            seen[reply.error_code] += 1
    finally:
        s.close()
    assert core.calls == [] and core.state is State.ARMED
    assert server.stats.malformed == 1000 and server.running
    # one summary log line per second of junk, not one per message
    assert 1 <= sum(e["event"] == "operator.malformed" for e in logs) < 100
    for code in ("bad_msgpack", "not_a_map", "wrong_type", "unknown_command", "oversize", "bad_frame",
                 "bad_args", "missing_field"):
        assert seen[code] > 0, code
    with OperatorClient(server.command_endpoint, timeout_s=2.0, retries=0, context=ctx) as c:
        assert c.call("status").state == "ARMED"


def test_a_frame_beyond_the_transport_limit_drops_only_that_peer(server, core, ctx):
    assert raw_exchange(ctx, server.command_endpoint, [b"", b"\0" * (2 * P.MAX_TRANSPORT_BYTES)],
                        timeout_s=0.5) is None
    with OperatorClient(server.command_endpoint, timeout_s=2.0, retries=0, context=ctx) as c:
        assert c.call("ping").ok


def test_a_request_without_delimiter_is_answered_the_same_way(server, core, ctx):
    frames = raw_exchange(ctx, server.command_endpoint, [P.encode_request("d:1", "ping")])
    assert len(frames) == 1 and P.decode_reply(frames[0]).ok


def test_a_client_vanishing_mid_request_does_not_disturb_the_service(server, core, ctx):
    s = ctx.socket(zmq.REQ)
    s.linger = 0
    s.connect(server.command_endpoint)
    s.send(P.encode_request("gone:1", "arm"))
    assert wait_until(lambda: core.executed["arm"] == 1)
    s.close()                          # the reply is dropped by the ROUTER, silently
    with OperatorClient(server.command_endpoint, timeout_s=2.0, retries=0, context=ctx) as c:
        assert c.call("ping").state == "ARMED"


# -- Lazy Pirate -----------------------------------------------------------------------------
class LossyProxy:
    """ROUTER (front) -> DEALER (back) proxy in its own thread that drops the first
    ``drop_requests`` requests and the first ``drop_replies`` replies.  Both sockets live and
    die in the proxy thread."""

    def __init__(self, ctx, backend: str, drop_requests: int = 0, drop_replies: int = 0):
        self.ctx, self.backend = ctx, backend
        self.drop_requests, self.drop_replies = drop_requests, drop_replies
        self.requests_seen: list[bytes] = []
        self.endpoint = None
        self._ready, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(5)
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)
        assert not self._thread.is_alive()

    def _run(self):
        front, back = self.ctx.socket(zmq.ROUTER), self.ctx.socket(zmq.DEALER)
        try:
            for s in (front, back):
                s.linger = 0
            front.bind(LOOPBACK_ANY_PORT)
            back.connect(self.backend)
            self.endpoint = front.last_endpoint.decode()
            self._ready.set()
            poller = zmq.Poller()
            poller.register(front, zmq.POLLIN)
            poller.register(back, zmq.POLLIN)
            while not self._stop.is_set():
                ready = dict(poller.poll(20))
                if front in ready:
                    frames = front.recv_multipart()
                    self.requests_seen.append(frames[-1])
                    if self.drop_requests > 0:
                        self.drop_requests -= 1
                    else:
                        back.send_multipart(frames)
                if back in ready:
                    frames = back.recv_multipart()
                    if self.drop_replies > 0:
                        self.drop_replies -= 1
                    else:
                        front.send_multipart(frames)
        finally:
            front.close()
            back.close()


@pytest.mark.parametrize("lost", ["request", "reply"])
def test_lazy_pirate_retry_executes_once(server, core, ctx, lost):
    drops = {"drop_requests": 1} if lost == "request" else {"drop_replies": 1}
    with LossyProxy(ctx, server.command_endpoint, **drops) as proxy:
        with OperatorClient(proxy.endpoint, timeout_s=0.5, retries=3, context=ctx) as c:
            reply = c.call("arm")
            assert c.attempts_last_call == 2
            assert c.call("ping").ok and c.attempts_last_call == 1
    assert reply.ok and reply.state == "ARMED"
    # the retry resent the very same request (same id, same bytes) ...
    assert proxy.requests_seen[0] == proxy.requests_seen[1]
    # ... and the service executed arm once, whether the request or the reply was lost
    assert core.executed["arm"] == 1
    assert server.stats.dedup_hits == (1 if lost == "reply" else 0)


def test_lazy_pirate_gives_up_with_a_clear_error(ctx):
    silent = ctx.socket(zmq.ROUTER)      # accepts requests, never answers
    silent.linger = 0
    try:
        silent.bind(LOOPBACK_ANY_PORT)
        endpoint = silent.last_endpoint.decode()
        with OperatorClient(endpoint, timeout_s=0.2, retries=2, context=ctx) as c:
            t0 = time.monotonic()
            with pytest.raises(OperatorTimeout, match="3 attempt"):
                c.call("start")
            assert time.monotonic() - t0 >= 3 * 0.2 * 0.9
            assert c.attempts_last_call == 3
        got = []
        while silent.poll(200, zmq.POLLIN):
            got.append(silent.recv_multipart()[-1])
    finally:
        silent.close()
    assert len(got) == 3 and len(set(got)) == 1          # three sends of one request
    assert P.decode_request(got[0]).cmd == "start"


# -- telemetry -------------------------------------------------------------------------------
def test_telemetry_and_events_reach_a_subscriber_in_order(server, core, client):
    with client.subscribe(server.telemetry_endpoint) as sub:
        assert sub.synced and sub.snapshot.ok and sub.snapshot.state == "IDLE"

        def loop_thread():        # stands in for the loop thread: 100 Hz decimated samples
            for k in range(50):
                server.on_telemetry({"t_s": k * 0.01, "acc_des_m_s2": 0.1 * k, "state": "RUNNING"})
                time.sleep(0.002)
        t = threading.Thread(target=loop_thread)
        t.start()
        client.check("arm")       # the fake core emits a state event from the operator thread
        t.join()
        samples, events = [], []
        deadline = time.monotonic() + 5
        while (len(samples) < 50 or not events) and time.monotonic() < deadline:
            m = sub.recv(timeout_s=0.5)
            if m is None:
                continue
            if m.topic == P.TOPIC_TELEMETRY:
                samples.append(m.data["t_s"])
            elif m.topic == b"event.state_changed":
                events.append(m.data)
        assert samples == [k * 0.01 for k in range(50)]
        assert events[0] == {"event": "state_changed", "from": "IDLE", "to": "ARMED", "why": "operator"}
        assert sub.gaps == 0
    assert server.queue_drops() == {"events": 0, "telemetry": 0}


def test_heartbeats_are_published(server, ctx):
    with TelemetrySubscriber(server.telemetry_endpoint, (P.TOPIC_HEARTBEAT,), context=ctx) as sub:
        beats = [m for m in (sub.recv(1.0) for _ in range(3)) if m is not None]
    assert len(beats) == 3 and all(b.data["state"] == "IDLE" for b in beats)
    assert beats[0].seq < beats[1].seq < beats[2].seq


def test_late_joiner_skips_what_the_snapshot_already_holds(core, ctx):
    srv = start_server(core, heartbeat_interval_s=3600.0)   # only the per-subscription beat
    try:
        with OperatorClient(srv.command_endpoint, timeout_s=2.0, context=ctx) as c:
            sub = TelemetrySubscriber(srv.telemetry_endpoint, context=ctx)
            try:
                assert sub._recv_raw(2.0) is not None       # the subscription is live
                srv.on_event({"event": "safety_trip", "n": 1})  # before the snapshot: received ...
                assert wait_until(lambda: srv.stats.published >= 3)
                snap = sub.sync(c)
                srv.on_event({"event": "safety_trip", "n": 2})  # after the snapshot
                first = sub.recv(2.0)
                while first is not None and first.topic != b"event.safety_trip":
                    first = sub.recv(2.0)
            finally:
                sub.close()
    finally:
        stop_server(srv)
    assert snap.ok and first is not None
    assert first.data == {"event": "safety_trip", "n": 2}  # ... but skipped as already in the snapshot
    assert first.seq > snap.pub_seq


def test_unencodable_telemetry_is_dropped_not_fatal(server, client):
    with client.subscribe(server.telemetry_endpoint, topics=(P.TOPIC_TELEMETRY,)) as sub:
        assert sub.synced             # by the heartbeat it did not ask for, and will not see
        server.on_telemetry({"bad": object()})
        server.on_telemetry({"t_s": 1.0})
        m = sub.recv(2.0)
    assert m is not None and m.data == {"t_s": 1.0}
    assert server.stats.pub_dropped == 1 and client.call("ping").ok


# -- CURVE -----------------------------------------------------------------------------------
@pytest.fixture
def curve(tmp_path):
    server_pub, server_sec = keys.generate(tmp_path / "server", "server")
    console_pub, console_sec = keys.generate(tmp_path / "allowed", "console")
    _, intruder_sec = keys.generate(tmp_path / "elsewhere", "intruder")
    return {"server_pub": server_pub, "server_sec": server_sec, "allowed": tmp_path / "allowed",
            "console_sec": console_sec, "intruder_sec": intruder_sec}


@pytest.fixture
def curve_server(core, curve):
    cfg = loopback_config(curve_secret_key_path=str(curve["server_sec"]),
                          curve_authorized_dir=str(curve["allowed"]))
    srv = start_server(core, config=cfg, heartbeat_interval_s=0.2)
    yield srv
    stop_server(srv)


def test_curve_authenticated_client_works(curve_server, core, curve, ctx):
    with OperatorClient(curve_server.command_endpoint, timeout_s=2.0, context=ctx,
                        curve_secret_key_path=curve["console_sec"],
                        curve_server_key=curve["server_pub"]) as c:
        assert c.check("arm") == {}
        with c.subscribe(curve_server.telemetry_endpoint) as sub:
            assert sub.synced and sub.snapshot.state == "ARMED"
    assert core.executed["arm"] == 1
    assert curve_server.curve_public_key == keys.load_public_key(curve["server_pub"])


@pytest.mark.parametrize("who", ["no keys", "key not allowed", "wrong server key"])
def test_curve_refuses_unauthenticated_clients(curve_server, core, curve, ctx, who):
    kw = {"no keys": {},
          "key not allowed": {"curve_secret_key_path": curve["intruder_sec"], "curve_server_key": curve["server_pub"]},
          "wrong server key": {"curve_secret_key_path": curve["console_sec"],
                               "curve_server_key": curve["console_sec"].with_suffix(".key")}}[who]
    with OperatorClient(curve_server.command_endpoint, timeout_s=0.5, retries=1, context=ctx, **kw) as c:
        with pytest.raises((OperatorAuthError, OperatorTimeout)):
            c.call("arm")
    # a plain socket gets no reply at all ...
    assert raw_exchange(ctx, curve_server.command_endpoint, [b"", P.encode_request("x:1", "arm")],
                        timeout_s=0.5) is None
    # ... nor telemetry
    with TelemetrySubscriber(curve_server.telemetry_endpoint, context=ctx, **kw) as sub:
        assert sub.recv(0.6) is None
    assert core.calls == [] and core.state is State.IDLE


def test_client_with_half_curve_config_fails_locally(curve):
    with pytest.raises(OperatorAuthError, match="both"):
        OperatorClient("tcp://127.0.0.1:1", curve_secret_key_path=curve["console_sec"])


# -- binding policy and lifecycle ------------------------------------------------------------
@pytest.mark.parametrize("field", ["command_endpoint", "telemetry_endpoint"])
@pytest.mark.parametrize("endpoint", ["tcp://0.0.0.0:5555", "tcp://*:5555", "tcp://192.0.2.7:5555"])
def test_non_loopback_bind_without_curve_is_refused_before_any_socket(core, monkeypatch, field, endpoint):
    def no_sockets(*a, **k):
        raise AssertionError("a socket was made for a refused configuration")
    monkeypatch.setattr(zmq.Context, "socket", no_sockets)
    with pytest.raises(OperatorSecurityError, match="refusing to bind"):
        OperatorServer(core, loopback_config(**{field: endpoint}))


def test_stop_closes_everything_and_frees_the_port(core, ctx):
    srv = start_server(core)
    endpoint = srv.command_endpoint
    stop_server(srv)
    srv.stop()                                          # idempotent
    s = ctx.socket(zmq.ROUTER)
    try:
        s.bind(endpoint)                                # the port is free again
    finally:
        s.close()
    with pytest.raises(OperatorError):
        srv.start()                                     # a server starts once


def test_bind_failure_is_reported_and_cleaned_up(core, server):
    other = OperatorServer(FakeCore(), loopback_config(command_endpoint=server.command_endpoint))
    with pytest.raises(OperatorBindError, match="cannot bind"):
        other.start()
    assert other.context is None and not other.running


def test_server_on_a_shared_context_leaves_it_open(core, ctx):
    srv = OperatorServer(core, loopback_config(), context=ctx).start()
    srv.stop()
    assert not ctx.closed and open_sockets(ctx) == []


# -- shaketable ctl --------------------------------------------------------------------------
def ctl(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(["ctl", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_ctl_status_is_readable(server, core, capsys):
    core.state = State.ARMED
    core.loaded = {"record": "elcentro", "controller": "mrac+tvc", "scale": 0.5, "mass_kg": 7500.0,
                   "n_samples": 40000, "peak_acc_m_s2": 3.4123}
    core.last_trip = {"cause": "tracking", "tier": "PROGRAM_STOP", "t_s": 12.25, "supervisor_cycle": 12250,
                      "message": "RMS tracking error 5.1 m/s^2"}
    code, out, err = ctl(capsys, "status", "--endpoint", server.command_endpoint)
    assert code == 0 and err == ""
    assert out.splitlines() == [
        "state        ARMED, up 1:15 min, 1000 Hz, clock timer",
        "loaded       elcentro x0.5, controller mrac+tvc, specimen 7500 kg, 40000 samples, peak 3.412 m/s^2",
        "timing       period p50 1000 / p99 1013 / max 1100 us",
        "             overruns 0, cycles 5000",
        "safety       flags none; latched tracking",
        "last trip    tracking (PROGRAM_STOP) at t = 12.25 s, supervisor cycle 12250: RMS tracking error 5.1 m/s^2",
    ]
    core.loaded = core.last_trip = None
    code, out, _ = ctl(capsys, "status", "--endpoint", server.command_endpoint, "--full")
    assert "loaded       nothing" in out and "last trip    none" in out
    assert "all fields:" in out and "{" not in out and "Reply(" not in out


def test_ctl_commands_and_their_exit_codes(server, core, capsys):
    ep = ("--endpoint", server.command_endpoint)
    code, out, _ = ctl(capsys, "load", *ep, "--record", "kobe", "--scale", "0.8", "--mass", "5000",
                       "--controller", "mrac")
    assert code == 0 and out.splitlines()[:2] == [
        "load: ok; state IDLE", "  kobe x0.8, controller mrac, specimen 5000 kg"]
    assert core.calls[-1] == ("load", {"record": "kobe", "scale": 0.8, "mass_kg": 5000.0, "controller": "mrac"})
    assert ctl(capsys, "arm", *ep)[:2] == (0, "arm: ok; state ARMED\n")
    code, out, err = ctl(capsys, "arm", *ep)
    assert code == 1 and out == "" and len(err.splitlines()) == 1
    assert "illegal_transition" in err and "state ARMED" in err
    code, out, _ = ctl(capsys, "set-params", *ep, "gamma_p=0.25")
    assert code == 0 and core.params["gamma_p"] == 0.25
    assert out.splitlines() == ["set_params: ok; state ARMED", "  gamma_p  0.25"]
    code, out, _ = ctl(capsys, "get-params", *ep, "gamma_p")
    assert code == 0 and out.split() == ["gamma_p", "0.25"]
    code, _, err = ctl(capsys, "load", *ep, "--record", "kobe", "--scale", "50")
    assert code == 2 and "scale" in err and len(err.splitlines()) == 1


def test_ctl_without_a_service_says_so_in_one_line(ctx, capsys):
    silent = ctx.socket(zmq.ROUTER)
    silent.linger = 0
    try:
        silent.bind(LOOPBACK_ANY_PORT)
        code, out, err = ctl(capsys, "status", "--endpoint", silent.last_endpoint.decode(),
                             "--timeout", "0.2", "--retries", "1")
    finally:
        silent.close()
    assert code == 3 and out == "" and len(err.splitlines()) == 1 and "no reply" in err


def test_ctl_watch_shows_live_values(server, core, capsys):
    core.state = State.RUNNING
    stop = threading.Event()

    def loop_thread():
        k = 0
        while not stop.is_set():
            server.on_telemetry({"state": "RUNNING", "t_s": 3.5, "k": 350, "n_samples": 1000,
                                 "acc_des_m_s2": 1.25, "acc_meas_m_s2": 1.0, "disp_m": 0.0123,
                                 "valve_cmd_v": -2.5, "gains": {"kp1": 0.75}, "safety_latched": ["tracking"]})
            k += 1
            time.sleep(0.01)
    t = threading.Thread(target=loop_thread)
    t.start()
    try:
        code, out, err = ctl(capsys, "watch", "--endpoint", server.command_endpoint,
                             "--telemetry-endpoint", server.telemetry_endpoint, "--seconds", "1.0")
    finally:
        stop.set()
        t.join()
    assert code == 0 and err == ""
    last = out.splitlines()[-1]          # not a TTY: one plain line per refresh
    for text in ("state RUNNING", "time 3.5 s sample 350/1000", "acc desired 1.25 m/s^2",
                 "acc measured 1 m/s^2", "acc error -0.25 m/s^2", "displacement 0.0123 m",
                 "valve cmd -2.5 V", "gains kp1=0.75", "latched tracking"):
        assert text in last, (text, last)
    assert "\x1b[" not in out
    assert core.executed["ping"] >= 1     # the keepalive


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_watch_redraws_one_block_in_place_on_a_terminal():
    out = _Terminal()
    running = ctl_module.format_watch({"state": "RUNNING", "t_s": 1.0, "acc_des_m_s2": 0.5,
                                       "acc_meas_m_s2": 0.25}, "RUNNING", 0.1)
    idle = ctl_module.format_watch({}, "IDLE", None, note="no heartbeat for 5 s")
    assert len(running) == len(idle)                  # a fixed block: no stale lines left behind
    n = ctl_module._draw(out, True, 0, running)
    n = ctl_module._print_above(out, True, n,
                                ctl_module.format_event(P.PubMessage(b"event.safety_trip", 9, 0.0,
                                                                     {"event": "safety_trip", "cause": "stroke"})))
    assert n == 0                                     # the event scrolled; the block is redrawn below
    n = ctl_module._draw(out, True, n, running)
    n = ctl_module._draw(out, True, n, idle)
    text = out.getvalue()
    assert text.count(f"\x1b[{len(running)}F\x1b[J") == 2     # up over the block, clear, redraw
    last = text.rsplit("\x1b[J", 1)[1]
    assert last.count("\n") == len(idle)
    assert "\x1b[2Kstate        IDLE\n" in last and "no heartbeat for 5 s" in last
    assert "safety_trip: cause=stroke" in text
