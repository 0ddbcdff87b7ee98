"""The operator protocol's pure functions: schemas, limits, error codes, binding policy, the
reply cache and key files.  No sockets here (see test_operator_server.py)."""

from __future__ import annotations

from conftest import REPO_ROOT
import enum
import math
import os
import stat

import msgpack
import numpy as np
import pytest

from controller.service import keys
from controller.service import protocol as P
from controller.service.server import (OperatorSecurityError, ReplyCache, check_bind_policy,
                                       endpoint_is_local, load_curve_config)
from controller.service.config import OperatorConfig

RID = "console-1:7"


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def req(**over) -> dict:
    msg = {"v": P.PROTOCOL_VERSION, "id": RID, "cmd": "ping", "args": {}}
    msg.update(over)
    return msg


def code_of(frame: bytes) -> P.ErrorCode:
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(frame)
    return info.value.code


# -- requests ------------------------------------------------------------------------------
VALID_ARGS = {
    "load": {"record": "elcentro", "scale": 0.5, "controller": "mrac+tvc", "mass_kg": 7500,
             "desired_acc_m_s2": [0.0, 0.1], "name": "pulse"},
    "set_params": {"params": {"gamma_p": 0.5}},
}


@pytest.mark.parametrize("cmd", list(P.COMMANDS))
def test_every_command_round_trips(cmd):
    args = VALID_ARGS.get(cmd, {})
    frame = P.encode_request(RID, cmd, args)
    r = P.decode_request(frame)
    assert (r.id, r.client_id, r.seq, r.cmd) == (RID, "console-1", 7, cmd)
    assert r.args == args


def test_integer_numbers_are_widened_to_float():
    r = P.decode_request(P.encode_request(RID, "load", {"record": "kobe", "mass_kg": 7500, "scale": 1}))
    assert r.args == {"record": "kobe", "mass_kg": 7500.0, "scale": 1.0}
    assert all(type(r.args[k]) is float for k in ("mass_kg", "scale"))


@pytest.mark.parametrize("frame, code", [
    (b"", P.ErrorCode.BAD_FRAME),
    (b"\xc1", P.ErrorCode.BAD_MSGPACK),                        # never-used msgpack byte
    (pack(req())[:-3], P.ErrorCode.BAD_MSGPACK),               # truncated
    (pack(req()) + b"\x00", P.ErrorCode.BAD_MSGPACK),          # trailing data
    (b"\xa2\xff\xfe", P.ErrorCode.BAD_MSGPACK),                # str that is not UTF-8
    (pack([1, 2, 3]), P.ErrorCode.NOT_A_MAP),
    (pack(42), P.ErrorCode.NOT_A_MAP),
    (pack("ping"), P.ErrorCode.NOT_A_MAP),
    (pack({b"v": 1}), P.ErrorCode.NOT_A_MAP),                  # binary keys
    (pack({k: v for k, v in req().items() if k != "v"}), P.ErrorCode.MISSING_FIELD),
    (pack({k: v for k, v in req().items() if k != "id"}), P.ErrorCode.MISSING_FIELD),
    (pack({k: v for k, v in req().items() if k != "cmd"}), P.ErrorCode.MISSING_FIELD),
    (pack({k: v for k, v in req().items() if k != "args"}), P.ErrorCode.MISSING_FIELD),
    (pack(req(v="1")), P.ErrorCode.WRONG_TYPE),
    (pack(req(v=True)), P.ErrorCode.WRONG_TYPE),
    (pack(req(v=P.PROTOCOL_VERSION + 1)), P.ErrorCode.VERSION_MISMATCH),
    (pack(req(v=0)), P.ErrorCode.VERSION_MISMATCH),
    (pack(req(id=17)), P.ErrorCode.WRONG_TYPE),
    (pack(req(id="no-seq")), P.ErrorCode.BAD_ID),
    (pack(req(id="console:")), P.ErrorCode.BAD_ID),
    (pack(req(id=":5")), P.ErrorCode.BAD_ID),
    (pack(req(id="bad id:5")), P.ErrorCode.BAD_ID),
    (pack(req(id="c:-5")), P.ErrorCode.BAD_ID),
    (pack(req(id="c:" + "9" * 30)), P.ErrorCode.BAD_ID),
    (pack(req(id="c:\u0661")), P.ErrorCode.BAD_ID),            # a non-ASCII digit
    (pack(req(cmd=3)), P.ErrorCode.WRONG_TYPE),
    (pack(req(cmd=None)), P.ErrorCode.WRONG_TYPE),
    (pack(req(args=[])), P.ErrorCode.WRONG_TYPE),
    (pack(req(args="x")), P.ErrorCode.WRONG_TYPE),
    (pack(req(extra=1)), P.ErrorCode.UNKNOWN_FIELD),
    (pack(req(cmd="launch")), P.ErrorCode.UNKNOWN_COMMAND),
    (pack(req(cmd="get-params")), P.ErrorCode.UNKNOWN_COMMAND),   # the wire spelling is get_params
    (pack(req(args={"x": 1})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"desired_acc_m_s2": 0.5})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"desired_acc_m_s2": [0.5] * 8000})), P.ErrorCode.OVERSIZE),
    (pack(req(cmd="load", args={"record": ""})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": 5})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "x" * 300})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": 0})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": -1.0})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": 11.0})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": math.nan})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": math.inf})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "scale": True})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "mass_kg": "heavy"})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "mass_kg": -1})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="load", args={"record": "kobe", "controller": ["mrac"]})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="set_params", args={})), P.ErrorCode.BAD_ARGS),
    (pack(req(cmd="set_params", args={"params": [1]})), P.ErrorCode.BAD_ARGS),
    (b"\x91" * 5000, P.ErrorCode.BAD_MSGPACK),                 # nesting deeper than the unpacker allows
    (b"\x00" * (P.MAX_FRAME_BYTES + 1), P.ErrorCode.OVERSIZE),
])
def test_each_malformation_has_its_code(frame, code):
    assert code_of(frame) == code


def test_oversize_is_checked_before_parsing():
    # A valid request padded past the limit is refused on size alone.
    frame = pack(req(cmd="load", args={"record": "x" * P.MAX_FRAME_BYTES}))
    assert code_of(frame) == P.ErrorCode.OVERSIZE


def test_error_carries_the_id_only_when_well_formed():
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(pack(req(cmd="launch")))
    assert info.value.request_id == RID
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(pack(req(id="x" * 5000)))
    assert info.value.request_id is None        # a hostile id is never echoed back
    with pytest.raises(P.ProtocolError) as info:
        P.decode_request(pack(req(cmd="load", args={"record": 1})))
    assert info.value.request_id == RID and "record" in info.value.message


def test_encode_request_validates_locally():
    with pytest.raises(P.ProtocolError) as info:
        P.encode_request(RID, "load", {"record": "kobe", "scale": 99})
    assert info.value.code == P.ErrorCode.BAD_ARGS
    with pytest.raises(P.ProtocolError):
        P.encode_request(RID, "fly")
    with pytest.raises(P.ProtocolError):
        P.encode_request("bad id", "ping")


def test_request_ids():
    assert P.make_request_id("a.b-c_9", 12) == "a.b-c_9:12"
    assert P.parse_request_id("a.b-c_9:12") == ("a.b-c_9", 12)
    for bad in ("", "x" * 65, "a b", "a:b"):
        with pytest.raises(ValueError):
            P.make_request_id(bad, 1)
    with pytest.raises(ValueError):
        P.make_request_id("a", -1)


# -- replies -------------------------------------------------------------------------------
def test_reply_round_trip_ok_and_error():
    ok = P.decode_reply(P.encode_reply(P.make_reply(RID, "ARMED", 5, {"x": 1.5})))
    assert (ok.id, ok.ok, ok.state, ok.pub_seq, ok.result) == (RID, True, "ARMED", 5, {"x": 1.5})
    err = P.decode_reply(P.encode_reply(P.make_error(None, "IDLE", 0, P.ErrorCode.NOT_LOADED, "no record")))
    assert (err.id, err.ok, err.error_code, err.error_message) == (None, False, "not_loaded", "no record")


def test_every_reply_carries_version_and_state():
    for frame in (P.encode_reply(P.make_reply(RID, "IDLE", 0, {})),
                  P.encode_reply(P.make_error(RID, "FAULT", 0, "bad_args", "x"))):
        msg = msgpack.unpackb(frame)
        assert msg["v"] == P.PROTOCOL_VERSION and msg["state"] in ("IDLE", "FAULT")
        assert isinstance(msg["ok"], bool) and ("result" in msg) == msg["ok"] and ("error" in msg) != msg["ok"]


class _Color(enum.Enum):
    RED = 1


def test_results_with_numpy_and_enums_are_sent_as_plain_values():
    result = {"a": np.float64(1.25), "arr": np.arange(3), "e": _Color.RED, "t": (1, 2), "s": {3}}
    r = P.decode_reply(P.encode_reply(P.make_reply(RID, "IDLE", 0, result)))
    assert r.result == {"a": 1.25, "arr": [0, 1, 2], "e": "RED", "t": [1, 2], "s": [3]}


def test_unencodable_or_oversize_result_becomes_an_error_reply_with_the_same_id():
    r = P.decode_reply(P.encode_reply(P.make_reply(RID, "IDLE", 0, {"x": object()})))
    assert (r.ok, r.id, r.error_code) == (False, RID, "internal_error")
    r = P.decode_reply(P.encode_reply(P.make_reply(RID, "IDLE", 0, {"x": "y" * P.MAX_FRAME_BYTES})))
    assert (r.ok, r.id, r.error_code) == (False, RID, "oversize")


@pytest.mark.parametrize("msg", [
    {"v": 1, "id": RID, "ok": True, "state": "IDLE"},                       # no pub_seq
    {"v": 1, "id": RID, "ok": "yes", "state": "IDLE", "pub_seq": 0, "result": {}},
    {"v": 1, "id": RID, "ok": True, "state": "IDLE", "pub_seq": 0, "result": []},
    {"v": 1, "id": RID, "ok": False, "state": "IDLE", "pub_seq": 0, "error": "boom"},
    {"v": 2, "id": RID, "ok": True, "state": "IDLE", "pub_seq": 0, "result": {}},
    {"v": 1, "id": 3, "ok": True, "state": "IDLE", "pub_seq": 0, "result": {}},
])
def test_malformed_replies_are_rejected_by_the_client(msg):
    with pytest.raises(P.ProtocolError):
        P.decode_reply(pack(msg))


# -- published messages --------------------------------------------------------------------
def test_event_topics_name_the_event():
    assert P.event_topic({"event": "safety_trip"}) == b"event.safety_trip"
    assert P.event_topic({"event": "Bad Name!"}) == P.event_topic({}) == b"event"
    P.encode_pub(b"event.safety_trip", 1, 0.0, {})
    with pytest.raises(ValueError):
        P.encode_pub(b"eventual", 1, 0.0, {})


def test_pub_round_trip_and_validation():
    frames = P.encode_pub(P.TOPIC_TELEMETRY, 9, 12.5, {"t_s": np.float32(0.5), "state": _Color.RED})
    m = P.decode_pub(frames)
    assert (m.topic, m.seq, m.time_s, m.data) == (P.TOPIC_TELEMETRY, 9, 12.5, {"t_s": 0.5, "state": "RED"})
    with pytest.raises(ValueError):
        P.encode_pub(b"other", 1, 0.0, {})
    with pytest.raises(P.ProtocolError):
        P.decode_pub([P.TOPIC_EVENT])
    with pytest.raises(P.ProtocolError):
        P.decode_pub([P.TOPIC_EVENT, pack({"v": 1, "seq": "1", "time_s": 0.0, "data": {}})])


# -- binding policy ------------------------------------------------------------------------
@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:5555", True),
    ("tcp://127.0.0.1:*", True),
    ("tcp://127.1.2.3:5555", True),
    ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True),
    ("ipc:///tmp/shaketable.sock", True),
    ("inproc://operator", True),
    ("tcp://*:5555", False),
    ("tcp://0.0.0.0:5555", False),
    ("tcp://192.168.1.10:5555", False),
    ("tcp://eth0:5555", False),
    ("tcp://[::]:5555", False),
    ("tcp://shaketable.lab:5555", False),
    ("tcp://127.0.0.1", False),
    ("udp://127.0.0.1:5555", False),
    ("127.0.0.1:5555", False),
])
def test_endpoint_is_local(endpoint, local):
    assert endpoint_is_local(endpoint) is local


def test_non_loopback_needs_curve_and_loopback_does_not():
    with pytest.raises(OperatorSecurityError, match="CURVE"):
        check_bind_policy("tcp://0.0.0.0:5555", curve_enabled=False)
    check_bind_policy("tcp://0.0.0.0:5555", curve_enabled=True)
    check_bind_policy("tcp://127.0.0.1:5555", curve_enabled=False)


def test_half_configured_curve_is_refused(tmp_path):
    with pytest.raises(OperatorSecurityError, match="both"):
        load_curve_config(OperatorConfig(curve_secret_key_path=str(tmp_path / "server.key_secret")))
    _, secret = keys.generate(tmp_path, "server")
    with pytest.raises(OperatorSecurityError, match="not a directory"):
        load_curve_config(OperatorConfig(curve_secret_key_path=str(secret),
                                         curve_authorized_dir=str(tmp_path / "none")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(OperatorSecurityError, match="no public keys"):
        load_curve_config(OperatorConfig(curve_secret_key_path=str(secret),
                                         curve_authorized_dir=str(tmp_path / "empty")))
    with pytest.raises(OperatorSecurityError, match="secret"):
        load_curve_config(OperatorConfig(curve_secret_key_path=str(tmp_path / "server.key"),
                                         curve_authorized_dir=str(tmp_path)))
    assert load_curve_config(OperatorConfig()) is None


# -- the reply cache -----------------------------------------------------------------------
def test_reply_cache_keeps_the_last_n_per_client_and_evicts_old_clients():
    cache = ReplyCache(depth=3, max_clients=2)
    a, b, c = ("", "a"), ("", "b"), ("", "c")
    for i in range(5):
        cache.put(a, f"a:{i}", b"d%d" % i, b"r%d" % i)
    assert cache.get(a, "a:0") is None and cache.get(a, "a:1") is None
    assert cache.get(a, "a:4") == (b"d4", b"r4") and cache.get(a, "a:2") == (b"d2", b"r2")
    cache.put(b, "b:1", b"d", b"r")
    cache.get(a, "a:4")                     # a is now the most recent client
    cache.put(c, "c:1", b"d", b"r")         # evicts b, the least recently seen
    assert len(cache) == 2 and cache.get(b, "b:1") is None and cache.get(a, "a:4") is not None
    # the authenticated key is part of the client's identity
    assert cache.get(("KEY", "a"), "a:4") is None
    with pytest.raises(ValueError):
        ReplyCache(depth=0)


# -- key files -----------------------------------------------------------------------------
def test_keygen_writes_a_private_secret_and_refuses_to_overwrite(tmp_path):
    public, secret = keys.generate(tmp_path / "k", "console")
    assert stat.S_IMODE(os.stat(secret).st_mode) == 0o600
    pub, sec = keys.load_keypair(secret, need_secret=True)
    assert keys.load_keypair(public) == (pub, None)
    assert len(pub) == 40 and len(sec) == 40
    assert keys.load_public_key(public) == pub == keys.load_public_key(pub.decode())
    assert keys.list_public_keys(tmp_path / "k") == [public]
    with pytest.raises(FileExistsError):
        keys.generate(tmp_path / "k", "console")
    with pytest.raises(ValueError, match="secret"):
        keys.load_keypair(public, need_secret=True)
    with pytest.raises(ValueError):
        keys.generate(tmp_path, "../escape")


# -- the specification names everything the schema defines ------------------------------------
def test_the_protocol_document_covers_the_schema():
    doc = (REPO_ROOT / "docs" / "OPERATOR_PROTOCOL.md").read_text()
    assert f"# Operator protocol, version {P.PROTOCOL_VERSION}" in doc
    assert f"MAX_FRAME_BYTES = {P.MAX_FRAME_BYTES}" in doc
    missing = [name for name in (
        [f"`{c}`" for c in P.COMMANDS]
        + [f"`{a}`" for c in P.COMMANDS.values() for a in c.arg_names]
        + [f"`{e.value}`" for e in P.ErrorCode]
        + [f"`{t.decode()}`" for t in P.TOPICS]
        + [f"`{f}`" for f in P.TELEMETRY_FIELDS]) if name not in doc]
    assert not missing, f"docs/OPERATOR_PROTOCOL.md does not mention {missing}"


def test_the_documents_command_table_is_the_command_tables():
    from controller.service import commands
    doc = (REPO_ROOT / "docs" / "OPERATOR_PROTOCOL.md").read_text()
    block = doc.split("<!-- commands:begin", 1)[1].split("-->", 1)[1].split("<!-- commands:end -->")[0]
    assert block.strip() == commands.reference_markdown(), \
        "docs/OPERATOR_PROTOCOL.md §4: paste `python -m controller.service.commands`"
