"""Property-based fuzzing of the operator protocol against a real service (hypothesis).

10 000 operator messages -- random bytes, random msgpack, envelopes with wrong fields and
types, known commands with arguments of every wrong type and range, multi-frame and empty
requests -- go over a real ZeroMQ socket to a lockstep ServiceCore behind the real
OperatorServer *while a run is playing*.  Every message must get a reply, the service must
never crash, no message may change the state, and the run must end as it would have alone,
with its recording complete.

Messages that would legitimately act (a well-formed arm, start, stop, abort, reset, disarm or
load, or a set_params whose values are all in range) are not sent: they are not fuzz.
Deterministic: hypothesis runs derandomized, the service in lockstep.
"""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.service import protocol as P
from controller.service.commands import COMMANDS, ArgumentError
from controller.service.lifecycle import State
from controller.service.param_ranges import ParamError, check_value, flatten_changes
from controller.service.recorder import read_recording
from test_service_core import logs, make_core  # noqa: F401 -- fixtures

BATCH = 50
EXAMPLES = 200                       # 200 x 50 = 10 000 messages
READ_ONLY = {"ping", "status", "get_params"}

# Flat strategies (a few draws per message), so 10 000 messages take seconds to generate:
# the structure comes from the envelope, the variety from values chosen to hit each check.
MISSING = object()
INTERESTING = [None, True, False, 0, 1, -1, 2**63 - 1, -2**63, 2**64 - 1, 0.0, -0.0, 1e30, -1e30,
               float("nan"), float("inf"), float("-inf"), 1e-300, "", "x", "elcentro", "nacc1",
               "/dev/zero", "/etc/shadow", "../../etc/passwd", "\x00", "é" * 300, b"", b"\x00\xff",
               [], [0.0], [1.0, float("nan")], [[1.0, 2.0]], {}, {"a": 1}, {"mrac.ku0": 1e30}]
value = st.one_of(st.sampled_from(INTERESTING), st.integers(-2**63, 2**64 - 1),
                  st.floats(), st.text(max_size=8))
arg_names = st.sampled_from(sorted({a for c in COMMANDS.values() for a in c.arg_names} | {"x", ""}))
param_names = st.sampled_from(["mrac.command_limit_v", "mrac_gains.ku0", "tvc_tuned.k_dr",
                               "blend.velocity_crossover_hz", "tuning.seed", "nope.x", "mrac", ""])
args = st.one_of(
    st.dictionaries(arg_names, value, max_size=3),
    st.dictionaries(param_names, value, min_size=1, max_size=2).map(lambda p: {"params": p}),
    value)
envelope = st.tuples(
    st.sampled_from([P.PROTOCOL_VERSION] * 4 + [0, 2, "1", True, None, MISSING]),
    st.one_of(st.integers(0, 2**63 - 1).map(lambda n: f"fuzz:{n}"),
              st.sampled_from(["", "fuzz", ":1", "fuzz:-1", "fuzz:1.5", "a b:1", "x" * 80 + ":1",
                               "fuzz:99999999999999999999", 7, None, MISSING])),
    st.one_of(st.sampled_from(list(COMMANDS)), st.sampled_from(["", "PING", "get-params", "shutdown",
                                                                 "__init__", 3, None, MISSING])),
    args,
    st.sampled_from([MISSING] * 6 + ["extra", 0])).map(
    lambda t: {k: v for k, v in zip(("v", "id", "cmd", "args", "extra"), t) if v is not MISSING})


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


frames = st.one_of(
    envelope.map(lambda m: [_pack(m)]),                                      # near-requests
    envelope.map(lambda m: [_pack(m)]),
    envelope.map(lambda m: [_pack(m)]),
    st.binary(max_size=48).map(lambda b: [b]),                               # raw bytes
    st.sampled_from(INTERESTING).map(lambda v: [_pack(v)]),                  # msgpack, not a map
    st.tuples(envelope, st.integers(1, 8)).map(lambda t: [_pack(t[0])[:-t[1]]]),   # truncated
    st.lists(st.binary(max_size=8), min_size=2, max_size=3),                 # several frames
    st.just([]),                                                              # no frame at all
)


def would_act(body: list[bytes]) -> bool:
    """True for a request the service would legitimately execute with an effect."""
    if len(body) != 1:
        return False
    try:
        req = P.decode_request(body[0])
    except P.ProtocolError:
        return False
    if req.cmd in READ_ONLY:
        return False
    if req.cmd == "set_params":
        try:
            for k, v in flatten_changes(req.args["params"]).items():
                check_value(k, v)
        except ParamError:
            return False           # an out-of-range value: refused, so it is fuzz
    return True


@pytest.fixture
def playing(operator_service):
    """A lockstep service in the middle of a 60 s run."""
    client, core = operator_service({"loop": {"clock": "lockstep"}, "driver": {"sim": {"seed": 3}}})
    t = np.arange(60_000) / 1000.0
    desired = 0.8 * np.sin(2 * np.pi * 1.3 * t) * np.sin(np.pi * t / t[-1]) ** 2
    events, forward = [], core.on_event

    def record(ev):
        events.append(ev)
        forward(ev)

    core.on_event = record
    core.handle("load", {"desired_acc_m_s2": desired, "name": "fuzzrun", "controller": "tvc-paper"})
    core.handle("arm")
    n0 = core.runs_completed
    core.handle("start")
    core.events = events
    ctx = zmq.Context()
    sock = ctx.socket(zmq.DEALER)
    sock.linger = 0
    sock.connect(client.endpoint)
    yield core, sock, n0
    sock.close(0)
    ctx.term()


def test_ten_thousand_fuzzed_messages_change_nothing(playing):
    core, sock, n0 = playing
    sent = {"n": 0, "ok": 0}

    @settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(st.lists(frames, min_size=BATCH, max_size=BATCH))
    def fuzz(batch):
        for body in batch:
            if would_act(body):
                body = [b"\xc1"]           # replaced by junk, so every batch sends BATCH
            sock.send_multipart([b"", *body])
            assert sock.poll(10_000), f"no reply to {body!r:.200}"
            reply_frames = sock.recv_multipart()
            reply = P.decode_reply(reply_frames[-1])
            sent["n"] += 1
            sent["ok"] += reply.ok
            assert reply.ok == (reply.ok and _read_only(body)), (body, reply)
            assert core.loop.alive, core.loop.crashed

    fuzz()
    assert sent["n"] == BATCH * EXAMPLES >= 10_000
    last = core.wait_run_finished(n0, timeout_s=120)
    core.wait_for_state(State.ARMED, timeout_s=30)
    # The only state changes are the run's own: arm, start, end of motion, stop ramp done.
    state_events = [e for e in core.events if e["event"] in ("state_changed", "safety_trip")]
    assert not [e for e in state_events if e["event"] == "safety_trip"], state_events
    assert [(e["from"], e["to"]) for e in state_events] == [
        ("IDLE", "ARMED"), ("ARMED", "RUNNING"), ("RUNNING", "STOPPING"), ("STOPPING", "ARMED")], state_events
    assert last["end_reason"] == "completed"
    rec = read_recording(last["recording"])
    assert rec["attrs"]["complete"]
    running = rec["state"] == rec["attrs"]["state_codes"]["RUNNING"]
    assert running.sum() == 60_000          # every sample of the motion was played and recorded
    np.testing.assert_array_equal(rec["cycle"], np.arange(rec["t_s"].size))


record_specs = st.one_of(
    st.sampled_from(["nacc1", "NACC2 ", "default", "kobe", "burst.txt", "./burst.txt", "sub/../burst.txt",
                     "/dev/zero", "/dev/stdin", "/proc/self/environ", "/etc/shadow", "..", ".", "/",
                     "pipe.txt", "link.txt", "big.txt", "bad.txt", "nul\x00.txt", "~/x", "%s%n",
                     "x" * 255, "a/" * 100]),
    st.text(min_size=1, max_size=40))


@pytest.fixture
def idle_core(make_core, tmp_path):  # noqa: F811
    import os

    d = tmp_path / "records"
    d.mkdir()
    t = np.arange(0.0, 3.0, 0.01)
    np.savetxt(d / "burst.txt", 0.05 * np.sin(2 * np.pi * 1.5 * t) * np.sin(np.pi * t / 3.0) ** 2)
    (d / "bad.txt").write_text("0.01\nsecret\n")
    (d / "big.txt").write_text("0.0\n" * 50_000)
    os.mkfifo(d / "pipe.txt")
    os.symlink("/etc/passwd", d / "link.txt")
    return make_core(controller={"records_dir": str(d), "max_record_bytes": 100_000})


def test_fuzzed_load_arguments_are_answered_and_never_crash(idle_core):
    """``load`` with arguments the schema accepts (so the core itself must judge them): every
    call ends in a result or a named refusal, never an internal error, and the state stays."""
    from controller.service.core import CommandError

    seen = {"n": 0}

    @settings(max_examples=400, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(record_specs, st.fixed_dictionaries({}, optional={
        "units": st.sampled_from(["g", "m/s2", "gal", "furlongs", "G"]),
        "dt_s": st.sampled_from([1e-9, 0.005, 0.01, 1.0]),
        "column": st.integers(0, 64), "time_column": st.integers(0, 64),
        "scale": st.sampled_from([1e-6, 0.5, 10.0]), "controller": st.sampled_from(["mrac", "pid"])}))
    def fuzz(record, extra):
        seen["n"] += 1
        try:
            idle_core.handle("load", {"record": record, **extra})
        except CommandError as exc:
            assert exc.code in ("bad_args", "infeasible"), exc
            assert "secret" not in exc.message and "root:" not in exc.message, exc
        assert idle_core.state is State.IDLE

    fuzz()
    assert seen["n"] == 400


def _read_only(body: list[bytes]) -> bool:
    try:
        return P.decode_request(body[0]).cmd in READ_ONLY
    except (P.ProtocolError, IndexError):
        return False


def test_the_local_check_and_the_table_agree():
    """The fuzz filter's notion of 'acts' rests on the table's schema (ArgumentError)."""
    with pytest.raises(ArgumentError):
        COMMANDS["load"].check_args({"scale": 1e30})
