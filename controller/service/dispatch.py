"""The core's dispatcher thread: everything the loop emits, delivered off the loop.

The loop only puts items on a queue (``("telemetry", tuple)``, ``("event", dict)``,
``("run_closed", run, event)``); this thread logs them (one line per state change, trip or
run, never per cycle), closes finished recordings *before* announcing ``run_ended`` (so a
console that opens the file on that event finds it complete), hands telemetry and events to
the core's callbacks in their operator form (:mod:`~controller.service.views`), and watches
the optional operator heartbeat.

Off the real-time path.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import structlog

from controller.service import views
from controller.service.lifecycle import State

log = structlog.get_logger("controller.service")

_ERROR_EVENTS = frozenset({"safety_trip", "loop_crashed", "driver_open_failed",
                           "valve_hold_failed", "hydraulics_off_failed"})


class Dispatcher:
    """Drains ``outbox`` on its own thread for ``core`` (its callbacks, loop and config)."""

    def __init__(self, core: Any):
        self.core = core
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.last_run: dict[str, Any] | None = None
        self.runs_finished = threading.Condition()
        self.n_runs_finished = 0
        self.heartbeat_fired_for: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._main, name="core-dispatch", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def publish_event(self, ev: dict) -> None:
        cb = self.core.on_event
        if cb is not None:
            cb(views.event_view(ev))

    def _main(self) -> None:
        get = self.outbox.get
        while True:
            try:
                item = get(timeout=0.05)
            except queue.Empty:
                if self._stop.is_set():
                    return
                self._check_heartbeat()
                continue
            try:
                kind = item[0]
                if kind == "telemetry":
                    frames = self.core.loop.telemetry.frames()  # typed frames from the loop's ring
                    cb = self.core.on_telemetry
                    if cb is not None:
                        for frame in frames:
                            cb(views.telemetry_view(frame.to_message()))
                elif kind == "event":
                    self._log_event(item[1])
                    self.publish_event(item[1])
                elif kind == "run_closed":
                    self._close_run(item[1], item[2])
            except Exception:  # a callback bug must not stop event delivery
                log.exception("dispatch_failed")
            self._check_heartbeat()

    @staticmethod
    def _log_event(ev: dict) -> None:
        ev = views.event_view(ev)
        name = ev.pop("event", "event")
        if name in _ERROR_EVENTS:
            log.error(name, **ev)
        elif name == "rt_setup_warning":
            log.warning(name, **ev)
        else:
            log.info(name, **ev)

    def _close_run(self, run: Any, ev: dict) -> None:
        rec = run.recording
        if rec is not None:
            rec.close(end_reason=ev.get("end_reason", ""),
                      trips_json=views.finite(ev.get("trips", [])),
                      run_id=run.run_id)
            if rec.error:
                ev = {**ev, "recording_error": rec.error}
        self._log_event(ev)
        self.publish_event(ev)
        with self.runs_finished:
            view = views.event_view(ev)
            self.last_run = {k: view.get(k) for k in ("run_id", "end_reason", "n_samples",
                                                      "recording", "trips")}
            self.n_runs_finished += 1
            self.runs_finished.notify_all()

    def _check_heartbeat(self) -> None:
        core = self.core
        timeout = core.config.operator.heartbeat_timeout_s
        run = core.loop.run
        if not timeout or run is None or core.loop.state is not State.RUNNING:
            return
        if self.heartbeat_fired_for == run.run_id:
            return
        silent = time.monotonic() - core.last_traffic_mono
        if silent > timeout:
            self.heartbeat_fired_for = run.run_id
            core.loop.post("heartbeat_lost", f"no operator traffic for {silent:.1f} s")


__all__ = ["Dispatcher"]
