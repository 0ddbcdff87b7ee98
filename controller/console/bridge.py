"""The console's link to the service: operator-protocol clients on their own threads.

The web server (asyncio) never touches a ZeroMQ socket.  Three threads each own one
:class:`~controller.service.client.OperatorClient` (the client is single-threaded by design):

* **watch** -- subscribes to telemetry, events and heartbeats (subscribe first, then the
  ``status`` snapshot, protocol §7.1), and asks ``status`` again once a second for what the
  telemetry does not carry (timing, limits, the last run).  Every message goes to the
  asyncio loop through ``call_soon_threadsafe``; nothing is stored here beyond the latest
  snapshot, which is the service's own answer.
* **command** -- one command at a time, in the order the operator gave them.  ``load`` and
  ``set_params`` wait up to 30 s per attempt (the service prepares records and controllers
  before it answers), as ``shaketable ctl`` does.
* **abort** -- its own thread and socket, so an abort never queues behind a slow ``load``.

Replies are passed on as the service gave them: ``ok``, ``state``, ``result`` or the
``error`` code and message.  A request the schema refuses locally (protocol §6.2, step 1)
is reported the same way, with the code the service would have used.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import threading
import time
from typing import Any, Callable

from controller.service import protocol as P
from controller.service.client import OperatorAuthError, OperatorClient, OperatorClientError

#: Commands the service needs time to prepare (records read, controllers built) [s/attempt].
SLOW_COMMANDS = {"load": 30.0, "set_params": 30.0}
STATUS_PERIOD_S = 1.0


def json_safe(value: Any) -> Any:
    """msgpack data as JSON can carry it: NaN and +-inf become null (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return value


def reply_dict(reply: P.Reply) -> dict[str, Any]:
    out: dict[str, Any] = {"ok": reply.ok, "state": reply.state, "pub_seq": reply.pub_seq}
    if reply.ok:
        out["result"] = json_safe(reply.result or {})
    else:
        out["error"] = {"code": reply.error_code, "message": reply.error_message}
    return out


class ServiceBridge:
    """Operator-protocol clients for the web console (see the module docstring).

    ``publish(message)`` is called on the asyncio loop for every published message and every
    status snapshot: ``{"kind": "telemetry"|"event"|"heartbeat"|"status"|"link", ...}``.
    """

    def __init__(self, command_endpoint: str, telemetry_endpoint: str, *,
                 curve_secret_key_path: str | None = None, curve_server_key: str | None = None,
                 timeout_s: float = 2.0):
        self.command_endpoint = command_endpoint
        self.telemetry_endpoint = telemetry_endpoint
        self._curve = {"curve_secret_key_path": curve_secret_key_path,
                       "curve_server_key": curve_server_key}
        self.timeout_s = timeout_s
        self.snapshot: dict[str, Any] | None = None   # the latest status result, as the service sent it
        self.link = {"up": False, "message": "connecting"}
        self._stop = threading.Event()
        self._commands = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="console-cmd")
        self._aborts = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="console-abort")
        self._local = threading.local()
        self._watch: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._publish: Callable[[dict], None] | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop, publish: Callable[[dict], None]) -> None:
        self._loop, self._publish = loop, publish
        self._watch = threading.Thread(target=self._watch_main, name="console-watch", daemon=True)
        self._watch.start()

    def close(self) -> None:
        self._stop.set()
        if self._watch is not None:
            self._watch.join(5.0)
        for pool in (self._commands, self._aborts):
            pool.submit(self._close_clients).result(5.0)
            pool.shutdown(wait=True)

    # -- commands ----------------------------------------------------------------------------
    async def command(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """One protocol command; the reply as a JSON-ready dict (never raises for a refusal)."""
        pool = self._aborts if cmd == "abort" else self._commands
        return await asyncio.get_running_loop().run_in_executor(pool, self._call, cmd, args or {})

    def _client(self, timeout_s: float) -> OperatorClient:
        clients = getattr(self._local, "clients", None)
        if clients is None:
            clients = self._local.clients = {}
        if timeout_s not in clients:
            clients[timeout_s] = OperatorClient(self.command_endpoint, timeout_s=timeout_s,
                                                retries=2, **self._curve)
        return clients[timeout_s]

    def _close_clients(self) -> None:
        for c in getattr(self._local, "clients", {}).values():
            c.close()
        self._local.clients = {}

    def _call(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        try:
            reply = self._client(SLOW_COMMANDS.get(cmd, self.timeout_s)).call(cmd, **args)
        except P.ProtocolError as exc:
            return {"ok": False, "state": None, "error": {"code": str(exc.code), "message": exc.message}}
        except OperatorAuthError as exc:
            return {"ok": False, "state": None, "error": {"code": "auth", "message": str(exc)}}
        except OperatorClientError as exc:
            return {"ok": False, "state": None, "error": {"code": "no_reply", "message": str(exc)}}
        return reply_dict(reply)

    # -- watch thread --------------------------------------------------------------------------
    def _emit(self, message: dict[str, Any]) -> None:
        if self._loop is not None and self._publish is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._publish, message)
            except RuntimeError:   # the loop closed between the check and the call
                pass

    def _set_link(self, up: bool, message: str) -> None:
        if self.link != {"up": up, "message": message}:
            self.link = {"up": up, "message": message}
            self._emit({"kind": "link", **self.link})

    def _watch_main(self) -> None:
        while not self._stop.is_set():
            try:
                with OperatorClient(self.command_endpoint, timeout_s=self.timeout_s, retries=0,
                                    **self._curve) as client:
                    with client.subscribe(self.telemetry_endpoint) as sub:
                        self._status(sub.snapshot)
                        self._set_link(True, f"connected to {self.command_endpoint}")
                        self._follow(client, sub)
            except OperatorAuthError as exc:
                self._set_link(False, str(exc))
            except OperatorClientError as exc:
                self._set_link(False, f"service unreachable: {exc}")
            except P.ProtocolError as exc:
                self._set_link(False, f"malformed reply from the service: {exc}")
            self._stop.wait(1.0)

    def _status(self, reply: P.Reply | None) -> None:
        if reply is not None and reply.ok:
            self.snapshot = json_safe(reply.result or {})
            self._emit({"kind": "status", "data": self.snapshot, "pub_seq": reply.pub_seq})

    def _follow(self, client: OperatorClient, sub: Any) -> None:
        next_status = time.monotonic() + STATUS_PERIOD_S
        while not self._stop.is_set():
            msg = sub.recv(timeout_s=0.05)
            if msg is not None:
                topic = msg.topic.decode("ascii", "replace")
                kind = topic.split(".", 1)[0]
                data = msg.data
                if kind == "telemetry":
                    # Every controller signal rides along; the page shows the gains, which
                    # the service already copies out, so the rest is not sent to the page.
                    data = {k: v for k, v in data.items() if k != "signals"}
                self._emit({"kind": kind, "topic": topic, "seq": msg.seq, "time_s": msg.time_s,
                            "rx_s": time.time(), "data": json_safe(data)})
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + STATUS_PERIOD_S
                # A missing reply ends this session; the outer loop reconnects and re-syncs.
                self._status(client.call("status"))
