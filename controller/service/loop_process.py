"""The control loop in a process of its own: nothing else there can take the interpreter lock.

The service builds the :class:`~controller.service.loop.ControlLoop` as usual, then
:meth:`LoopProcess.start` forks.  The child runs the loop in its main thread at the real-time
priority; its only other thread blocks in ``recv`` on the request pipe and queues what
arrives into the loop's mailbox (applied at a cycle boundary, as in a thread).  The parent
keeps everything else: the operator server, the dispatcher, the recordings' HDF5 writers,
logging.  Between the two:

* requests (``arm``, a prepared ``start``...) go down one pipe, pickled; replies and the
  loop's events come up another, read by a parent thread that resolves the waiting
  :class:`~controller.service.mailbox.Request` and feeds the dispatcher's outbox;
* telemetry frames, recording rows, the timing rings and the status block are shared memory
  mapped before the fork (:mod:`~controller.service.shm`): the parent reads them without a
  message and without a lock.

The parent stops the child in order (``shutdown``: valve safe, run ended, driver closed);
SIGTERM makes the child do the same by itself, and it ignores SIGINT (the service handles
Ctrl-C).  If the parent dies, the request pipe reaches end of file and the child stops in
order as well.  If the child dies, the parent fails the waiting
requests with ``loop_dead``, closes the open recording with every row the ring held, and
reports ``loop_crashed``.

:class:`LoopProcess` offers the part of ControlLoop's interface the service uses (``post``,
``state``, ``alive``, ``crashed``, ``snapshot``, the shared ``timing``, ``telemetry``,
``record_ring`` and ``status_block``), so the core does not care where its loop runs.
"""

from __future__ import annotations

import itertools
import multiprocessing
import os
import pickle
import signal
import threading
import time
from typing import Any, Callable

from controller.service.lifecycle import IllegalTransition, State
from controller.service.loop_status import state_of
from controller.service.mailbox import Refused, Request

#: How long a ``status`` may reuse the loop's last snapshot (trips, health, warnings).
SNAPSHOT_MAX_AGE_S = 0.1


def _error_wire(exc: BaseException) -> tuple[str, str, str]:
    if isinstance(exc, Refused):
        return ("refused", exc.code, str(exc))
    if isinstance(exc, IllegalTransition):
        return ("illegal_transition", "illegal_transition", str(exc))
    return ("refused", "internal_error", f"{type(exc).__name__}: {exc}")


class _WireIllegalTransition(IllegalTransition):
    """An IllegalTransition raised in the loop process, rebuilt from its message."""

    def __init__(self, message: str):  # noqa: D107 -- only the message crosses the pipe
        ValueError.__init__(self, message)


def _error_from_wire(err: tuple[str, str, str]) -> BaseException:
    kind, code, message = err
    if kind == "illegal_transition":
        return _WireIllegalTransition(message)
    return Refused(code, message)


# -- the child ------------------------------------------------------------------------------------
class _Sender:
    """The child's end of the event pipe; a dead parent is not an error here."""

    def __init__(self, conn: Any):
        self.conn = conn
        self.lock = threading.Lock()
        self.broken = False

    def send(self, item: Any) -> None:
        if self.broken:
            return
        with self.lock:
            try:
                self.conn.send(item)
            except (OSError, ValueError):
                self.broken = True


class _ReplyOnSet:
    """Stands in for a Request's ``done`` event in the child: setting it sends the reply."""

    __slots__ = ("req", "req_id", "sender")

    def __init__(self, req: Request, req_id: int, sender: _Sender):
        self.req, self.req_id, self.sender = req, req_id, sender

    def set(self) -> None:
        r = self.req
        self.sender.send(("reply", self.req_id, r.result,
                          None if r.error is None else _error_wire(r.error)))


def _receive(loop: Any, conn: Any, sender: _Sender) -> None:
    while True:
        try:
            req_id, op, cycle, payload_bytes = conn.recv()
        except (EOFError, OSError):
            # The service is gone: stop in order (valve safe, run ended) rather than run on.
            loop.mailbox.put(Request("shutdown"))
            return
        req = Request(op, None, cycle)
        req.done = _ReplyOnSet(req, req_id, sender)
        try:
            req.payload = pickle.loads(payload_bytes)
        except Exception as exc:  # noqa: BLE001 -- a payload this side cannot rebuild
            req.error = Refused("bad_request", f"{op}: payload unreadable in the loop process "
                                f"({type(exc).__name__}: {exc})")
            req.done.set()
            continue
        loop.mailbox.put(req)


def _child_main(loop: Any, cmd_r: Any, evt_w: Any, parent_ends: tuple) -> None:
    for conn in parent_ends:
        conn.close()
    # Ctrl-C reaches the whole process group: the service handles it and stops the loop in
    # order.  SIGTERM (the service exiting without a close, systemd's stop) asks the loop for
    # that same orderly stop itself: the handler runs between two bytecodes of the loop
    # thread and only queues the request.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: loop.mailbox.put(Request("shutdown")))
    sender = _Sender(evt_w)
    loop._emit_raw = sender.send
    threading.Thread(target=_receive, args=(loop, cmd_r, sender), name="loop-requests",
                     daemon=True).start()
    try:
        loop._thread_main()
    except BaseException:  # already reported by the loop (loop_crashed); the exit says the rest
        pass
    sender.send(("exited", loop.crashed))


# -- the parent -----------------------------------------------------------------------------------
class LoopProcess:
    """The service's handle on a ControlLoop running in a forked process.

    Args:
        loop: the constructed (not started) loop; after :meth:`start` only its shared memory
            is read on this side.
        emit: the dispatcher's outbox ``put`` (events and ``run_closed`` from the child).
    """

    def __init__(self, loop: Any, emit: Callable[[tuple], None]):
        self._loop = loop
        self._emit = emit
        self.timing = loop.timing
        self.telemetry = loop.telemetry
        self.record_ring = loop.record_ring
        self.status_block = loop.status_block
        self.clock = loop.clock
        self.rate_hz = loop.rate_hz
        self.max_consecutive_overruns = loop.max_consecutive_overruns
        self.crashed: str | None = None
        self.pid: int | None = None
        self._proc: Any = None
        self._cmd: Any = None
        self._evt: Any = None
        self._reader: threading.Thread | None = None
        self._pending: dict[int, Request] = {}
        self._ids = itertools.count(1)
        self._send_lock = threading.Lock()
        self._dead = False
        self._snap: dict | None = None
        self._snap_t = 0.0

    # -- start, stop ------------------------------------------------------------------------
    def start(self) -> None:
        ctx = multiprocessing.get_context("fork")
        cmd_r, cmd_w = ctx.Pipe(duplex=False)
        evt_r, evt_w = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_child_main, name="shaketable-loop", daemon=True,
                                 args=(self._loop, cmd_r, evt_w, (cmd_w, evt_r)))
        self._proc.start()
        cmd_r.close()
        evt_w.close()
        self.pid = self._proc.pid
        self._cmd, self._evt = cmd_w, evt_r
        self._reader = threading.Thread(target=self._read_main, name="loop-events", daemon=True)
        self._reader.start()

    def join(self, timeout_s: float) -> None:
        if self._proc is not None:
            self._proc.join(timeout_s)
        if self._reader is not None:
            self._reader.join(timeout_s)

    def kill(self) -> None:
        """SIGKILL the loop process (the last resort when it no longer answers)."""
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()

    # -- what the core reads ------------------------------------------------------------------
    @property
    def alive(self) -> bool:
        return self._proc is not None and not self._dead and self._proc.is_alive()

    @property
    def state(self) -> State:
        return state_of(self.status_block)

    @property
    def rt_warnings(self) -> list[str]:
        return list(self.snapshot()["rt_warnings"])

    @property
    def driver_open_error(self) -> str | None:
        return self.snapshot()["driver_open_error"]

    @property
    def hydraulics_off(self) -> bool:
        return bool(self.status_block.field("hydraulics_off"))

    def snapshot(self) -> dict[str, Any]:
        """The loop's snapshot (trips, health, warnings), at most SNAPSHOT_MAX_AGE_S old:
        twenty consoles polling ``status`` cost the loop a few requests a second."""
        snap = self._snap
        if snap is not None and time.monotonic() - self._snap_t < SNAPSHOT_MAX_AGE_S:
            return snap
        if self.alive:
            try:
                snap = self.post("snapshot").wait(2.0)
            except (Refused, TimeoutError) as exc:
                snap = None
                why = str(exc)
        else:
            why = self.crashed or "loop process not running"
        if snap is None:
            return {"trips": [], "health": {"error": f"loop process: {why}"},
                    "rt_warnings": [], "driver_open_error": None, "crashed": self.crashed,
                    "hydraulics_off": self.hydraulics_off, "run": None}
        self._snap, self._snap_t = snap, time.monotonic()
        return snap

    # -- requests ---------------------------------------------------------------------------
    def _not_running(self) -> Refused:
        return Refused("loop_dead", f"the control loop is not running ({self.crashed})")

    def post(self, op: str, payload: Any = None) -> Request:
        """Send a request to the loop's mailbox; wait on the returned Request."""
        req = Request(op, payload, int(self.status_block.field("cycle")))
        if not self.alive:
            req.error = self._not_running()
            req.done.set()
            return req
        try:
            # Pickled apart, so the loop can answer even a payload it cannot rebuild.
            payload_bytes = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001 -- a payload that cannot cross
            req.error = Refused("bad_request", f"{op}: payload cannot be sent to the loop "
                                f"process ({type(exc).__name__}: {exc})")
            req.done.set()
            return req
        rid = next(self._ids)
        self._pending[rid] = req
        try:
            with self._send_lock:
                self._cmd.send((rid, op, req.cycle_posted, payload_bytes))
        except (OSError, ValueError) as exc:
            self._pending.pop(rid, None)
            req.error = Refused("loop_dead", f"cannot reach the loop process: {exc}")
            req.done.set()
        return req

    def _read_main(self) -> None:
        exited_with: str | None = None
        while True:
            try:
                msg = self._evt.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            self._snap = None  # whatever the loop says may change its snapshot
            if kind == "reply":
                req = self._pending.pop(msg[1], None)
                if req is not None:
                    req.result = msg[2]
                    req.error = None if msg[3] is None else _error_from_wire(msg[3])
                    req.done.set()
            elif kind == "exited":
                exited_with = msg[1]
            else:
                if kind == "event" and msg[1].get("event") == "loop_crashed":
                    self.crashed = msg[1].get("message")
                self._emit(msg)
        self._lost(exited_with)

    def _lost(self, exited_with: str | None) -> None:
        """The event pipe closed: the loop process ended (in order, or killed)."""
        self._dead = True
        if self._proc is not None:
            self._proc.join(1.0)
        code = self._proc.exitcode if self._proc is not None else None
        clean = code == 0 and exited_with is None
        if not clean and self.crashed is None:
            self.crashed = exited_with or f"loop process {self.pid} ended (exit code {code})"
        for rid in list(self._pending):
            req = self._pending.pop(rid)
            req.error = self._not_running()
            req.done.set()
        if clean:
            return
        self._emit(("event", {"event": "loop_crashed", "message": self.crashed}, 0))
        b = self.status_block
        serial = int(b.field("run_serial"))
        if serial:
            # The loop cannot end its run: close the recording with every row it published.
            self._emit(("run_closed", serial, {
                "event": "run_ended", "end_reason": "loop_process_died",
                "n_samples": int(b.field("run_rows")),
                "t_s": b.field("t_s"), "trips": []}))


def fork_supported() -> bool:
    return hasattr(os, "fork") and "fork" in multiprocessing.get_all_start_methods()


__all__ = ["LoopProcess", "SNAPSHOT_MAX_AGE_S", "fork_supported"]
