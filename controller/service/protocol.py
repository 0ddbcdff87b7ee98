"""The operator protocol: the one place its messages, limits and error codes are defined.

Pure functions and value objects only -- no sockets, no threads -- so the service's
:mod:`~controller.service.server`, the :mod:`~controller.service.client` and the tests share
one schema and cannot drift.  The specification for humans is ``docs/OPERATOR_PROTOCOL.md``.

Wire format (all payloads are msgpack maps with string keys)::

    command  (REQ/DEALER -> ROUTER)  one frame:  {v, id, cmd, args}
    reply    (ROUTER -> REQ/DEALER)  one frame:  {v, id, ok, state, pub_seq, result}      ok=true
                                                 {v, id, ok, state, pub_seq, error:{code, message}}
    publish  (XPUB -> SUB)           two frames: topic, {v, seq, time_s, data}

``id`` is ``"<client_id>:<seq>"``; the server executes a given id once per client and answers
a repeat with the cached reply (de-duplication, so Lazy Pirate retries are safe for
non-idempotent commands).

Exception tree::

    ProtocolError (ValueError)   a message breaks the schema; carries ``code`` (ErrorCode)
                                 and, where it could be read, the request ``request_id``
"""

from __future__ import annotations

import dataclasses
import enum
import re
from collections.abc import Mapping
from typing import Any

import msgpack

from controller.service.commands import COMMANDS, ArgumentError, Command

PROTOCOL_VERSION = 1

# A command or reply frame larger than this is refused with ``oversize`` (a reply is still
# sent).  Commands are a few hundred bytes; 64 KiB leaves room for parameter maps.
MAX_FRAME_BYTES = 64 * 1024
# Beyond this the transport itself (ZMQ_MAXMSGSIZE) drops the connection without a reply, so a
# hostile peer cannot make the service buffer arbitrary amounts of memory.
MAX_TRANSPORT_BYTES = 1024 * 1024

DEFAULT_COMMAND_ENDPOINT = "tcp://127.0.0.1:5555"
DEFAULT_TELEMETRY_ENDPOINT = "tcp://127.0.0.1:5556"

TOPIC_TELEMETRY = b"telemetry"   # decimated loop state, 50-100 Hz while the service runs
TOPIC_EVENT = b"event"           # state changes, trips, run start/end: never decimated;
                                 # sent as event.<name>, so b"event" subscribes to all
TOPIC_HEARTBEAT = b"heartbeat"   # service alive + state, once per heartbeat interval
TOPICS = (TOPIC_TELEMETRY, TOPIC_EVENT, TOPIC_HEARTBEAT)

_CLIENT_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_MAX_SEQ = 2**63 - 1
MAX_TEXT_CHARS = 512              # error messages and free-text arguments are cut to this


class ErrorCode(enum.StrEnum):
    """Every error code a reply can carry.  The first group is the protocol's own; the second
    is the service core's refusals (``CommandError.code``), passed through unchanged (a code
    the core adds later reaches the client as it is, so clients must accept any string)."""

    # -- envelope: the message could not be read as a valid request -----------------------
    BAD_FRAME = "bad_frame"                  # wrong number of frames / empty frame
    OVERSIZE = "oversize"                    # frame larger than MAX_FRAME_BYTES
    BAD_MSGPACK = "bad_msgpack"              # not decodable as exactly one msgpack object
    NOT_A_MAP = "not_a_map"                  # the object is not a map with string keys
    MISSING_FIELD = "missing_field"          # v, id, cmd or args absent
    UNKNOWN_FIELD = "unknown_field"          # a top-level key the schema does not define
    WRONG_TYPE = "wrong_type"                # a field of the wrong msgpack type
    BAD_ID = "bad_id"                        # id is not "<client_id>:<seq>"
    VERSION_MISMATCH = "version_mismatch"    # v != PROTOCOL_VERSION
    UNKNOWN_COMMAND = "unknown_command"      # cmd not in COMMANDS (commands.py)
    BAD_ARGS = "bad_args"                    # an argument missing, unknown, mistyped or out of range
    DUPLICATE_ID = "duplicate_id"            # an id already used for a *different* request
    BUSY = "busy"                            # too many commands already wait for the worker
    # -- the service core's refusals (ServiceCore's CommandError codes; state unchanged) ---
    ILLEGAL_TRANSITION = "illegal_transition"        # not allowed in the current state
    NOT_LOADED = "not_loaded"                        # start without a loaded motion
    REFUSED_WHILE_RUNNING = "refused_while_running"  # load / set_params while moving
    INFEASIBLE = "infeasible"                        # record beyond stroke, velocity or force
    CAUSE_PRESENT = "cause_present"                  # reset while the trip's cause persists
    LOOP_UNRESPONSIVE = "loop_unresponsive"          # the loop did not apply the command in time
    LOOP_DEAD = "loop_dead"                          # the control loop thread has stopped
    DRIVER_UNAVAILABLE = "driver_unavailable"        # arm while the driver cannot open (node missing)
    RECORDING_FAILED = "recording_failed"            # the run's recording could not be created
    # -- the service failed while executing an accepted command ----------------------------
    INTERNAL_ERROR = "internal_error"


class ProtocolError(ValueError):
    """A message breaks the schema.  ``code`` is an :class:`ErrorCode`; ``request_id`` is the
    request's id when it could be read (so the error reply can still be matched)."""

    def __init__(self, code: ErrorCode, message: str, request_id: str | None = None):
        super().__init__(f"{code}: {message}")
        self.code = ErrorCode(code)
        self.message = message
        self.request_id = request_id


# -- commands ------------------------------------------------------------------------------
def check_args(command: Command, args: Mapping[str, Any]) -> dict[str, Any]:
    """A command's validated arguments (its schema is in :mod:`~controller.service.commands`),
    or :class:`ProtocolError` (bad_args) naming the argument."""
    try:
        return command.check_args(args)
    except ArgumentError as exc:
        raise ProtocolError(ErrorCode.BAD_ARGS, _clip(str(exc), MAX_TEXT_CHARS)) from None


_TYPE_NAMES = {str: "a string", float: "a number", int: "an integer", bool: "a boolean",
               dict: "a map", list: "an array"}


def _type_name(value: Any) -> str:
    if value is None:
        return "nil"
    if isinstance(value, bool):
        return "a boolean"
    for t, name in _TYPE_NAMES.items():
        if isinstance(value, t):
            return name
    return type(value).__name__


# -- requests ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Request:
    """A validated command.  ``id`` is ``client_id:seq``; the pair is the de-duplication key."""

    id: str
    client_id: str
    seq: int
    cmd: str
    args: dict[str, Any]


_REQUEST_FIELDS = ("v", "id", "cmd", "args")


def make_request_id(client_id: str, seq: int) -> str:
    """``"<client_id>:<seq>"``, checked against the schema."""
    if not _CLIENT_ID_RE.fullmatch(client_id):
        raise ValueError(f"client id must be 1-64 of [A-Za-z0-9_.-], got {client_id!r}")
    if not 0 <= seq <= _MAX_SEQ:
        raise ValueError(f"sequence number out of range: {seq}")
    return f"{client_id}:{seq}"


def parse_request_id(request_id: str) -> tuple[str, int]:
    """(client_id, seq) of an id, or :class:`ProtocolError` (bad_id)."""
    client_id, sep, seq_text = request_id.rpartition(":")
    if not sep or not _CLIENT_ID_RE.fullmatch(client_id) or not seq_text.isdigit() \
            or not seq_text.isascii() or len(seq_text) > 19 or int(seq_text) > _MAX_SEQ:
        raise ProtocolError(ErrorCode.BAD_ID,
                            f"id must be '<client_id>:<seq>' (client id 1-64 of [A-Za-z0-9_.-], "
                            f"seq a decimal integer), got {_clip(request_id, 80)!r}")
    return client_id, int(seq_text)


def encode_request(request_id: str, cmd: str, args: Mapping[str, Any] | None = None) -> bytes:
    """One request frame.  The client validates locally first, so a typo never leaves the host."""
    args = dict(args or {})
    if cmd not in COMMANDS:
        raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {cmd!r}", request_id)
    check_args(COMMANDS[cmd], args)
    parse_request_id(request_id)
    frame = _pack({"v": PROTOCOL_VERSION, "id": request_id, "cmd": cmd, "args": args})
    if len(frame) > MAX_FRAME_BYTES:
        raise ProtocolError(ErrorCode.OVERSIZE, f"request is {len(frame)} bytes > {MAX_FRAME_BYTES}",
                            request_id)
    return frame


def decode_request(frame: bytes) -> Request:
    """Validate one request frame, field by field; raises :class:`ProtocolError`.

    The order is fixed so that a client always learns the first thing wrong: size, msgpack,
    map, version, id, cmd, args, unknown fields, command, argument schema.  ``request_id`` is
    set on the error as soon as the id has been read.
    """
    msg = _unpack_map(frame)
    if "v" not in msg:
        raise ProtocolError(ErrorCode.MISSING_FIELD, "field 'v' (protocol version) is missing")
    v = msg["v"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise ProtocolError(ErrorCode.WRONG_TYPE, f"field 'v' must be an integer, got {_type_name(v)}")
    rid = _readable_id(msg.get("id"))
    if v != PROTOCOL_VERSION:
        raise ProtocolError(ErrorCode.VERSION_MISMATCH,
                            f"protocol version {v} is not supported; this service speaks {PROTOCOL_VERSION}",
                            rid)
    for name in ("id", "cmd", "args"):
        if name not in msg:
            raise ProtocolError(ErrorCode.MISSING_FIELD, f"field {name!r} is missing", rid)
    if not isinstance(msg["id"], str):
        raise ProtocolError(ErrorCode.WRONG_TYPE, f"field 'id' must be a string, got {_type_name(msg['id'])}")
    client_id, seq = parse_request_id(msg["id"])
    if not isinstance(msg["cmd"], str):
        raise ProtocolError(ErrorCode.WRONG_TYPE, f"field 'cmd' must be a string, got {_type_name(msg['cmd'])}",
                            rid)
    if not isinstance(msg["args"], dict):
        raise ProtocolError(ErrorCode.WRONG_TYPE, f"field 'args' must be a map, got {_type_name(msg['args'])}",
                            rid)
    extra = sorted(set(msg) - set(_REQUEST_FIELDS))
    if extra:
        raise ProtocolError(ErrorCode.UNKNOWN_FIELD,
                            f"unknown field(s) {', '.join(repr(_clip(k, 40)) for k in extra)}", rid)
    command = COMMANDS.get(msg["cmd"])
    if command is None:
        raise ProtocolError(ErrorCode.UNKNOWN_COMMAND,
                            f"unknown command {_clip(msg['cmd'], 40)!r}; known: {', '.join(COMMANDS)}", rid)
    try:
        args = check_args(command, msg["args"])
    except ProtocolError as exc:
        exc.request_id = rid
        raise
    return Request(id=msg["id"], client_id=client_id, seq=seq, cmd=command.name, args=args)


def _readable_id(value: Any) -> str | None:
    """The id to echo in an error reply: only a well-formed one, so a hostile id of any size
    is never reflected back."""
    if not isinstance(value, str) or len(value) > 96:
        return None
    try:
        parse_request_id(value)
    except ProtocolError:
        return None
    return value


# -- replies -------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Reply:
    """A decoded reply.  ``state`` is the lifecycle state *after* the command (unchanged on
    refusal); ``pub_seq`` is the sequence number of the last message published before the
    reply was made (a late-joining subscriber drops published messages with seq <= pub_seq
    after taking a ``status`` snapshot)."""

    id: str | None
    ok: bool
    state: str
    pub_seq: int
    result: dict[str, Any] | None = None
    error_code: str | None = None
    error_message: str | None = None


def make_reply(request_id: str | None, state: str, pub_seq: int, result: Mapping[str, Any]) -> dict:
    """The reply map of an accepted, executed command."""
    return {"v": PROTOCOL_VERSION, "id": request_id, "ok": True, "state": state,
            "pub_seq": pub_seq, "result": dict(result)}


def make_error(request_id: str | None, state: str, pub_seq: int, code: str, message: str) -> dict:
    """The reply map of a refused or unreadable command."""
    return {"v": PROTOCOL_VERSION, "id": request_id, "ok": False, "state": state,
            "pub_seq": pub_seq, "error": {"code": str(code), "message": _clip(str(message), MAX_TEXT_CHARS)}}


def encode_reply(reply: Mapping[str, Any]) -> bytes:
    """One reply frame.  A result that cannot be encoded or is too large becomes an error
    reply (internal / oversize) with the same id, so the client always gets an answer."""
    try:
        frame = _pack(reply)
    except (TypeError, ValueError, OverflowError) as exc:
        return _pack(make_error(reply.get("id"), reply.get("state", "UNKNOWN"), reply.get("pub_seq", 0),
                                ErrorCode.INTERNAL_ERROR, f"reply could not be encoded: {exc}"))
    if len(frame) > MAX_FRAME_BYTES:
        return _pack(make_error(reply.get("id"), reply.get("state", "UNKNOWN"), reply.get("pub_seq", 0),
                                ErrorCode.OVERSIZE, f"reply is {len(frame)} bytes > {MAX_FRAME_BYTES}"))
    return frame


def decode_reply(frame: bytes) -> Reply:
    """Validate one reply frame (client side); raises :class:`ProtocolError`."""
    msg = _unpack_map(frame)
    for name, kinds in (("v", int), ("ok", bool), ("state", str), ("pub_seq", int)):
        if name not in msg:
            raise ProtocolError(ErrorCode.MISSING_FIELD, f"reply field {name!r} is missing")
        if not isinstance(msg[name], kinds) or (kinds is int and isinstance(msg[name], bool)):
            raise ProtocolError(ErrorCode.WRONG_TYPE, f"reply field {name!r} has the wrong type")
    if msg["v"] != PROTOCOL_VERSION:
        raise ProtocolError(ErrorCode.VERSION_MISMATCH,
                            f"service speaks protocol {msg['v']}, this client {PROTOCOL_VERSION}")
    rid = msg.get("id")
    if rid is not None and not isinstance(rid, str):
        raise ProtocolError(ErrorCode.WRONG_TYPE, "reply field 'id' must be a string or nil")
    if msg["ok"]:
        result = msg.get("result")
        if not isinstance(result, dict):
            raise ProtocolError(ErrorCode.WRONG_TYPE, "reply field 'result' must be a map")
        return Reply(rid, True, msg["state"], msg["pub_seq"], result=result)
    err = msg.get("error")
    if not isinstance(err, dict) or not isinstance(err.get("code"), str) \
            or not isinstance(err.get("message"), str):
        raise ProtocolError(ErrorCode.WRONG_TYPE, "reply field 'error' must be {code: str, message: str}")
    return Reply(rid, False, msg["state"], msg["pub_seq"], error_code=err["code"],
                 error_message=err["message"])


# -- published messages (telemetry, events, heartbeats) -----------------------------------
# Telemetry ``data`` fields the console knows how to show; the core may send more (shown as
# they are) or fewer.  Units are in the names.
TELEMETRY_FIELDS: dict[str, str] = {
    "t_s": "time since the start of the run [s]",
    "state": "lifecycle state name",
    "k": "sample index of the desired motion",
    "n_samples": "length of the desired motion [samples]",
    "acc_des_m_s2": "desired table acceleration (after ref_scale) [m/s^2]",
    "acc_meas_m_s2": "measured table acceleration [m/s^2]",
    "disp_m": "measured table displacement [m]",
    "disp_ref_m": "displacement reference of the inner loop [m] (nil when not defined)",
    "dp_pa": "actuator differential pressure [Pa]",
    "valve_cmd_v": "servo-valve command [V]",
    "velocity_m_s": "table velocity estimate of the supervisor [m/s]",
    "ref_scale": "reference scale: 1 while playing, ramping to 0 in a program stop [1]",
    "gains": "adaptive gains, name -> value (MRAC kp_disp_1_s2, kp_vel_1_s, ku)",
    "signals": "every internal signal of the controller, name -> value",
    "safety_flags": "names of the safety conditions that hold this cycle",
    "safety_latched": "names of the causes tripped since the last reset",
    "overruns": "missed loop deadlines so far",
    "loop_cycle": "cycles of the control loop since the service started",
}

# Event ``data`` always has ``event`` (its name: state_changed, safety_trip, run_started,
# run_ended, params_changed, ...); the topic is ``event.<name>`` so a tool may subscribe to
# ``event.safety_trip`` alone, or to ``event`` for all of them.
_EVENT_NAME_RE = re.compile(r"[a-z0-9_]{1,48}")


def event_topic(data: Mapping[str, Any]) -> bytes:
    """``event.<name>`` for an event map; plain ``event`` when its name is missing or odd."""
    name = data.get("event")
    if isinstance(name, str) and _EVENT_NAME_RE.fullmatch(name):
        return TOPIC_EVENT + b"." + name.encode()
    return TOPIC_EVENT


@dataclasses.dataclass(frozen=True)
class PubMessage:
    """One published message.  ``seq`` counts every message the server publishes (all topics),
    so a subscriber sees gaps as a jump and can compare with a reply's ``pub_seq``."""

    topic: bytes
    seq: int
    time_s: float          # service wall-clock time (time.time()) at publication [s]
    data: dict[str, Any]


def encode_pub(topic: bytes, seq: int, time_s: float, data: Mapping[str, Any]) -> list[bytes]:
    """The two frames of a published message: topic, payload.  Raises TypeError if ``data``
    holds something msgpack cannot carry even after :func:`to_wire` conversion."""
    if not any(topic == t or topic.startswith(t + b".") for t in TOPICS):
        raise ValueError(f"unknown topic {topic!r}")
    return [topic, _pack({"v": PROTOCOL_VERSION, "seq": seq, "time_s": time_s, "data": dict(data)})]


def decode_pub(frames: list[bytes]) -> PubMessage:
    """Validate a published message (subscriber side); raises :class:`ProtocolError`."""
    if len(frames) != 2:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"published message has {len(frames)} frames, expected 2")
    topic, payload = bytes(frames[0]), bytes(frames[1])
    msg = _unpack_map(payload)
    if msg.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(ErrorCode.VERSION_MISMATCH, f"published message has version {msg.get('v')!r}")
    seq, time_s, data = msg.get("seq"), msg.get("time_s"), msg.get("data")
    if isinstance(seq, bool) or not isinstance(seq, int) or not isinstance(time_s, (int, float)) \
            or not isinstance(data, dict):
        raise ProtocolError(ErrorCode.WRONG_TYPE, "published message needs seq:int, time_s:number, data:map")
    return PubMessage(topic, seq, float(time_s), data)


# -- encoding helpers ----------------------------------------------------------------------
def to_wire(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy scalars/arrays, Enums, tuples-as-lists, dataclasses,
    paths -- the things a core naturally returns -- become plain msgpack types."""
    if isinstance(obj, enum.Enum):
        return obj.name
    if hasattr(obj, "tolist"):        # numpy scalar or array, without importing numpy here
        return obj.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if hasattr(obj, "__fspath__"):
        return str(obj)
    raise TypeError(f"cannot send a {type(obj).__name__} over the operator protocol")


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=to_wire, use_bin_type=True)


def _unpack_map(frame: bytes) -> dict[str, Any]:
    if len(frame) > MAX_FRAME_BYTES:
        raise ProtocolError(ErrorCode.OVERSIZE, f"frame is {len(frame)} bytes > {MAX_FRAME_BYTES}")
    if not frame:
        raise ProtocolError(ErrorCode.BAD_FRAME, "empty frame")
    try:
        # raw=False: strings must be valid UTF-8; strict_map_key: keys str/bytes only.
        # The C unpacker bounds nesting depth, so deep nesting is an error, not a crash.
        obj = msgpack.unpackb(frame, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # noqa: BLE001 -- msgpack raises many types; all mean "not msgpack"
        raise ProtocolError(ErrorCode.BAD_MSGPACK, f"not one valid msgpack object ({type(exc).__name__})") \
            from None
    if not isinstance(obj, dict):
        raise ProtocolError(ErrorCode.NOT_A_MAP, f"top level must be a map, got {_type_name(obj)}")
    if not all(isinstance(k, str) for k in obj):
        raise ProtocolError(ErrorCode.NOT_A_MAP, "map keys must be strings")
    return obj


def _clip(text: Any, n: int) -> str:
    text = str(text)
    return text if len(text) <= n else text[: n - 3] + "..."
