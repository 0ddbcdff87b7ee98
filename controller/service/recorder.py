"""Run recordings: one HDF5 file per run, every channel at the loop rate, written off-loop.

Layout of a recording (every dataset has ``unit`` and ``description`` attributes)::

    /                         attrs: config_json, git_revision, controller_kind,
                                     controller_params_json, record_name, record_provenance_json,
                                     rate_hz, dt_s, clock, specimen_mass_kg, scale,
                                     safety_limits_json, started_utc, signal_names,
                                     state_codes_json, safety_bits_json, valve_mode_codes_json,
                                     format_version; after a clean end also complete,
                                     end_reason, n_samples, ended_utc, trips_json
    /<channel>                1-D, one row per cycle (see CHANNELS)
    /signals/<name>           the controller's internal signals (controller.SIGNALS: drive,
                              reference generator, adaptive gains, ...)
    /motion/desired_acc_m_s2  the whole prepared motion as loaded (a drive file's drive: what
                              the controller was given)
    /motion/reference_acc_m_s2  only for a drive file: the test's desired acceleration, which
                              the report judges the run against
    /events                   JSON strings: state changes, trips, run start and end

Crash safety: the file is opened with ``libver='latest'`` and switched to SWMR mode once
its datasets exist, datasets are chunked and resizable, and the writer thread flushes within
0.1 s (at most ``flush_interval_s / 4``) of receiving data.  The loop's rows reach it through
the shared ring and the dispatcher within tens of milliseconds
(:mod:`controller.service.recording_rows`), so ``kill -9`` loses less than
``flush_interval_s`` of data and leaves a file that :func:`read_recording` opens (with
``swmr=True``).  A file without the ``complete`` attribute did not end cleanly.

Threading: :class:`Recording` is created and fed off the real-time path, in the service
process (:meth:`Recording.append` and :meth:`Recording.event` from the dispatcher); all file
I/O happens on the recording's own writer thread.
"""

from __future__ import annotations

import datetime as _dt
import json
import queue
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FORMAT_VERSION = 1

#: (name, unit, HDF5 dtype, description) of the per-cycle channels, in block column order.
CHANNELS: tuple[tuple[str, str, str, str], ...] = (
    ("t_s", "s", "f8", "sample time reported by the driver (simulated time in lockstep)"),
    ("wall_time_s", "s", "f8", "monotonic wall-clock time at the start of the cycle"),
    ("cycle", "1", "i8", "cycle index since the start of the run"),
    ("desired_acc_m_s2", "m/s^2", "f8", "desired table acceleration given to the controller "
                                        "(desired[k] x ref_scale)"),
    ("ref_scale", "1", "f8", "reference scale (1 while running, ramps to 0 on a program stop)"),
    ("valve_cmd_v", "V", "f8", "valve command computed this cycle"),
    ("disp_m", "m", "f8", "measured table displacement (LVDT)"),
    ("acc_m_s2", "m/s^2", "f8", "measured table acceleration"),
    ("dp_pa", "Pa", "f8", "measured actuator delta-P"),
    ("seq", "1", "i8", "driver sample sequence number"),
    ("valid", "1", "i4", "driver validity flags (1 disp, 2 acc, 4 delta-P)"),
    ("state", "1", "i1", "lifecycle state code (see state_codes_json)"),
    ("safety_flags", "1", "u4", "supervisor conditions holding this cycle (see safety_bits_json)"),
    ("safety_latched", "1", "u4", "supervisor trips latched since the last reset"),
    ("valve_mode", "1", "i1", "valve mode code (see valve_mode_codes_json)"),
    ("hydraulics_off", "1", "i1", "hydraulics-off output (1 after an interlock)"),
    ("velocity_est_m_s", "m/s", "f8", "supervisor's table velocity estimate from the LVDT"),
    ("predicted_stop_m", "m", "f8", "supervisor's predicted stop position"),
    ("period_us", "us", "f4", "time since the previous cycle's start"),
    ("wake_latency_us", "us", "f4", "cycle start minus its deadline (timer clock)"),
    ("compute_us", "us", "f4", "read + control + supervise + write time of the cycle"),
)
N_BASE = len(CHANNELS)
COL = {name: i for i, (name, *_rest) in enumerate(CHANNELS)}

VALVE_MODE_CODES = {"disabled": 0, "hold": 1, "active": 2, "fault": 3}

_UNIT_SUFFIXES = (("_m_s2", "m/s^2"), ("_m_s", "m/s"), ("_1_s2", "1/s^2"), ("_1_s", "1/s"),
                  ("_pa", "Pa"), ("_v", "V"), ("_n", "N"), ("_m", "m"), ("_s", "s"))


def unit_of(name: str) -> str:
    """The unit a signal name carries in its suffix (``kp_disp_1_s2`` -> ``1/s^2``)."""
    for suffix, unit in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return "1"


def git_revision(cwd: str | Path | None = None) -> str:
    """``git rev-parse HEAD`` of the source tree, or ``"unknown"``."""
    here = Path(cwd) if cwd else Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else "unknown"


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


class RecordingError(RuntimeError):
    """The recording file could not be created."""


class Recording:
    """One run's HDF5 file and its writer thread.

    Args:
        path: the file to create (its directory is created).
        signal_names: the controller's SIGNALS (one extra column each).
        attrs: root attributes (strings, numbers; dicts are stored as JSON).
        desired_acc_m_s2: the whole prepared motion, stored once.
        reference_acc_m_s2: a drive file's desired reference (None: the motion is its own).
        rate_hz: loop rate; with ``flush_interval_s`` it sets the chunk length.
        flush_interval_s: bound on the data a crash may lose (the writer flushes within a
            quarter of it, at most 0.1 s, after rows arrive).
    """

    def __init__(self, path: str | Path, signal_names: tuple[str, ...], attrs: Mapping[str, Any],
                 desired_acc_m_s2: np.ndarray, rate_hz: float, flush_interval_s: float = 1.0,
                 reference_acc_m_s2: np.ndarray | None = None):
        import h5py  # imported here so importing the service does not pull in HDF5

        self.path = Path(path)
        self.signal_names = tuple(signal_names)
        self.n_cols = N_BASE + len(self.signal_names)
        self.flush_gap_s = min(0.1, flush_interval_s / 4.0)
        self.block_rows = max(16, int(rate_hz * flush_interval_s / 2.0))  # the chunk length
        self.rows_written = 0
        self.error: str | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            f = h5py.File(self.path, "w", libver="latest")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create recording ({exc})") from None
        try:
            chunk = (self.block_rows,)
            self._ds = []
            for name, unit, dtype, desc in CHANNELS:
                ds = f.create_dataset(name, (0,), maxshape=(None,), chunks=chunk, dtype=dtype)
                ds.attrs["unit"] = unit
                ds.attrs["description"] = desc
                self._ds.append(ds)
            g = f.create_group("signals")
            for name in self.signal_names:
                ds = g.create_dataset(name, (0,), maxshape=(None,), chunks=chunk, dtype="f8")
                ds.attrs["unit"] = unit_of(name)
                ds.attrs["description"] = "controller internal signal (controller.SIGNALS)"
                self._ds.append(ds)
            m = f.create_group("motion")
            ds = m.create_dataset("desired_acc_m_s2", data=np.asarray(desired_acc_m_s2, float))
            ds.attrs["unit"] = "m/s^2"
            ds.attrs["description"] = "prepared desired table acceleration, as loaded"
            if reference_acc_m_s2 is not None:
                ds.attrs["description"] = "drive given to the controller (drive file), as loaded"
                ds = m.create_dataset("reference_acc_m_s2",
                                      data=np.asarray(reference_acc_m_s2, float))
                ds.attrs["unit"] = "m/s^2"
                ds.attrs["description"] = "desired table acceleration of the test (drive file)"
            ds = f.create_dataset("events", (0,), maxshape=(None,), chunks=(64,),
                                  dtype=h5py.string_dtype())
            ds.attrs["unit"] = ""
            ds.attrs["description"] = "JSON events: state changes, trips, run start and end"
            self._events = ds
            for k, v in attrs.items():
                f.attrs[k] = json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else v
            f.attrs["signal_names"] = json.dumps(list(self.signal_names))
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["started_utc"] = _utc_now()
            # After this no object may be created, but a crash leaves a readable file.
            f.swmr_mode = True
        except Exception:
            f.close()
            raise
        self._f = f
        self._closed = threading.Event()
        self._final: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._writer, name=f"recorder:{self.path.name}",
                                        daemon=True)
        self._thread.start()

    # -- the dispatcher's side --------------------------------------------------------------
    def append(self, rows: np.ndarray) -> None:
        """Queue rows (n, >= n_cols; the columns past n_cols are ignored) for the writer;
        the array is the writer's from now on.  Off the real-time path (the dispatcher
        draining the loop's ring)."""
        if rows.shape[0]:
            self._q.put(("rows", rows, rows.shape[0]))

    def event(self, event: Mapping[str, Any]) -> None:
        """Queue one event (a dict, JSON-encoded by the writer).  Real-time path."""
        self._q.put(("event", event, 0))

    # -- off the real-time path ----------------------------------------------------------------
    def close(self, timeout_s: float = 30.0, **final_attrs: Any) -> None:
        """Write what is queued, close the file, then add the final attributes (end_reason,
        n_samples, trips, ...) and mark it complete."""
        self._q.put(("close", final_attrs, 0))
        self._thread.join(timeout_s)

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def _writer(self) -> None:
        f = self._f
        last_flush = time.monotonic()
        dirty = False
        # Data reaches the file at most flush_gap_s after it reaches this thread, and the
        # dispatcher drains the loop's ring every few milliseconds: well inside
        # flush_interval_s together.
        flush_gap_s = self.flush_gap_s
        try:
            while True:
                try:
                    kind, payload, n = self._q.get(timeout=flush_gap_s)
                except queue.Empty:
                    kind = None
                if kind == "rows":
                    self._write_rows(payload, n)
                    dirty = True
                elif kind == "event":
                    ev = self._events
                    ev.resize((ev.shape[0] + 1,))
                    ev[-1] = json.dumps(payload, sort_keys=True, default=_json_default)
                    dirty = True
                elif kind == "close":
                    self._final = dict(payload)
                    break
                now = time.monotonic()
                if dirty and now - last_flush >= flush_gap_s:
                    f.flush()
                    last_flush = now
                    dirty = False
        except Exception as exc:  # a full disk must not take the service down
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            try:
                f.flush()
                f.close()
            except Exception as exc:
                self.error = self.error or f"{type(exc).__name__}: {exc}"
            self._finalise()
            self._closed.set()

    def _write_rows(self, block: np.ndarray, n: int) -> None:
        start = self.rows_written
        end = start + n
        for j, ds in enumerate(self._ds):
            ds.resize((end,))
            ds[start:end] = block[:n, j]
        self.rows_written = end

    def _finalise(self) -> None:
        import h5py

        attrs = dict(self._final)
        attrs.setdefault("end_reason", "closed")
        attrs["n_samples"] = self.rows_written
        attrs["ended_utc"] = _utc_now()
        attrs["complete"] = self.error is None
        if self.error:
            attrs["writer_error"] = self.error
        try:
            with h5py.File(self.path, "r+", libver="latest") as f:
                for k, v in attrs.items():
                    f.attrs[k] = (json.dumps(v, sort_keys=True, default=_json_default)
                                  if isinstance(v, (dict, list)) else v)
        except Exception as exc:
            self.error = self.error or f"{type(exc).__name__}: {exc}"


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _attr(v: Any) -> Any:
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        v = v.item()
    return v


def read_recording(path: str | Path) -> dict[str, Any]:
    """Everything in a recording, for the report command and tests.

    Returns ``{<channel>: array, ..., "signals": {name: array}, "motion": {name: array},
    "events": [dict], "units": {name: unit}, "attrs": {...}}``; ``*_json`` attributes are
    decoded into ``attrs[name without _json]``.  Opens with ``swmr=True`` so a file left by
    a crashed writer reads up to its last flush.
    """
    import h5py

    out: dict[str, Any] = {"signals": {}, "motion": {}, "units": {}}
    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        n = min(f[name].shape[0] for name, *_ in CHANNELS)
        for name, *_ in CHANNELS:
            out[name] = f[name][:n]
            out["units"][name] = _attr(f[name].attrs["unit"])
        for name in f["signals"]:
            out["signals"][name] = f["signals"][name][:n]
            out["units"][f"signals/{name}"] = _attr(f["signals"][name].attrs["unit"])
        for name in f["motion"]:
            out["motion"][name] = f["motion"][name][()]
        out["events"] = [json.loads(_attr(e)) for e in f["events"][:]]
        attrs: dict[str, Any] = {}
        for k, v in f.attrs.items():
            v = _attr(v)
            if k.endswith("_json") and isinstance(v, str):
                attrs[k[:-5]] = json.loads(v)
            attrs[k] = v
        if "signal_names" in attrs:
            attrs["signal_names"] = json.loads(attrs["signal_names"])
        out["attrs"] = attrs
    return out


def recording_path(directory: str | Path, record_name: str, controller_kind: str) -> Path:
    """A new file name: ``<dir>/<UTC time>_<record>_<controller>.h5`` (never reused)."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S_%fZ")
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in f"{record_name}_{controller_kind}")
    p = Path(directory) / f"{stamp}_{safe}.h5"
    i = 1
    while p.exists():
        p = Path(directory) / f"{stamp}_{safe}_{i}.h5"
        i += 1
    return p


__all__ = ["CHANNELS", "COL", "N_BASE", "VALVE_MODE_CODES", "Recording", "RecordingError",
           "read_recording", "recording_path", "git_revision", "unit_of"]
