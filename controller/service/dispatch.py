"""The core's dispatcher thread: everything the loop produces, delivered off the loop.

The loop puts events on a queue (``("event", dict, run_serial)``, ``("run_closed",
run_serial, event)``; across a process boundary the loop process's reader thread puts them
there) and writes telemetry frames and recording rows into shared rings.  This thread drains
both rings every few milliseconds: rows go to the recording of their run's serial (the
:class:`~controller.service.recorder.Recording` and its writer thread live here, never in
the loop), frames to the telemetry callback.  It logs events (one line per state change, trip
or run, never per cycle), writes them into the open recording, closes a finished recording
*before* announcing ``run_ended`` (so a console that opens the file on that event finds it
complete, every row in it), hands events to the core's callbacks in their operator form
(:mod:`~controller.service.views`), and watches the optional operator heartbeat.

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
from controller.service.loop_status import state_of
from controller.service.recording_rows import split_rows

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
        self.heartbeat_fired_for: int | None = None
        #: Open recordings by run serial (the core adds one at ``start``).
        self.recordings: dict[int, Any] = {}
        #: Run ids by serial (a run's end reported for a dead loop process carries none).
        self.run_ids: dict[int, str] = {}
        self.rows_unclaimed = 0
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
                item = get(timeout=0.01)
            except queue.Empty:
                item = None
                if self._stop.is_set():
                    self._drain()
                    return
            try:
                self._drain()
                if item is not None:
                    kind = item[0]
                    if kind == "event":
                        rec = self.recordings.get(item[2])
                        if rec is not None:
                            rec.event(item[1])
                        self._log_event(item[1])
                        self.publish_event(item[1])
                    elif kind == "run_closed":
                        self._close_run(item[1], item[2])
            except Exception:  # a callback bug must not stop event delivery
                log.exception("dispatch_failed")
            self._check_heartbeat()

    def _drain(self) -> None:
        """Move what the loop wrote into its rings on: rows to their recordings, frames to the
        telemetry callback."""
        loop = self.core.loop
        for serial, rows in split_rows(loop.record_ring.drain()):
            rec = self.recordings.get(serial)
            if rec is not None:
                rec.append(rows[:, :rec.n_cols])
            else:
                self.rows_unclaimed += rows.shape[0]
        frames = loop.telemetry.frames()
        cb = self.core.on_telemetry
        if cb is not None:
            for frame in frames:
                cb(views.telemetry_view(frame.to_message()))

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

    def _close_run(self, serial: int, ev: dict) -> None:
        self._drain()  # the loop published every row of the run before it said so
        rec = self.recordings.pop(serial, None)
        ev = {"run_id": self.run_ids.pop(serial, ""), **ev}
        if rec is not None:
            ev.setdefault("recording", str(rec.path))
            rec.event(ev)
            rec.close(end_reason=ev.get("end_reason", ""),
                      trips_json=views.finite(ev.get("trips", [])),
                      run_id=ev.get("run_id", ""))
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
        if not timeout:
            return
        block = core.loop.status_block
        serial = int(block.field("run_serial"))
        if not serial or state_of(block) is not State.RUNNING:
            return
        if self.heartbeat_fired_for == serial:
            return
        silent = time.monotonic() - core.last_traffic_mono
        if silent > timeout:
            self.heartbeat_fired_for = serial
            core.loop.post("heartbeat_lost", f"no operator traffic for {silent:.1f} s")


__all__ = ["Dispatcher"]
