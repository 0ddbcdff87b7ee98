"""What the console reads on the service host: records, feasibility previews, run recordings.

Nothing here is the console's own state.  Where the records and recordings are, which plant
parameters the service uses and at what rate it runs all come from the service's ``status``
reply (``paths``, ``rate_hz``); the preview is computed with the very functions the service's
``load`` calls (``controller.motion.resolve``, ``prepare``, ``check_feasibility``), so the page
shows what the service will decide.  The run history reads the HDF5 files the service wrote,
through the report's own readers (:mod:`controller.report`).

Pure functions of their arguments and the files; blocking, so the web server runs them in a
worker thread.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

#: Largest number of points sent to the page for one trace (min/max envelope beyond this).
MAX_POINTS = 4000
_RECORD_SUFFIXES = (".at2", ".csv", ".txt", ".dat", ".acc")
_RUN_NAME = re.compile(r"[A-Za-z0-9_.\-]+\.h5")


class LibraryError(ValueError):
    """A request the console cannot answer (unknown record or run, bad value); one line."""


def decimate(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[list, list]:
    """At most ``max_points`` points that keep every peak: per bucket, its minimum and maximum
    in time order (plain striding would hide the peaks an operator looks for)."""
    n = y.size
    if n <= max_points:
        return t.tolist(), y.tolist()
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(int)
    tt, yy = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = y[a:b]
        i, j = a + int(np.argmin(seg)), a + int(np.argmax(seg))
        for k in sorted((i, j)):
            tt.append(float(t[k]))
            yy.append(float(y[k]))
    return tt, yy


# -- records and the feasibility preview -----------------------------------------------------
def list_records(paths: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Manifest names (with whether their file is present), synthetic motions, and any other
    record file in the service's records directory (offered by path)."""
    from controller import motion
    from controller.motion.manifest import load_manifest, records_dir

    out: list[dict[str, Any]] = []
    try:
        directory: Path | None = records_dir(paths.get("records_dir") or None)
    except ValueError:
        directory = None
    manifest = load_manifest()
    for name, entry in manifest.items():
        present = directory is not None and (directory / entry.file).is_file()
        out.append({"name": name, "kind": "recorded", "available": present,
                    "label": f"{name} ({entry.event}, {entry.station})"})
    for name in (*motion.SYNTHETIC_MOTIONS, "default"):
        out.append({"name": name, "kind": "synthetic", "available": True, "label": f"{name} (synthetic)"})
    if directory is not None:
        known = {e.file for e in manifest.values()}
        for f in sorted(directory.iterdir()):
            if f.is_file() and f.suffix.lower() in _RECORD_SUFFIXES and f.name not in known:
                out.append({"name": str(f), "kind": "file", "available": True, "label": f.name})
    return out


@functools.lru_cache(maxsize=4)
def _rig(path: str):
    from drivers.rig import load_rig

    return load_rig(path or None)


def preview(paths: Mapping[str, Any], rate_hz: float, record: str, scale: float,
            mass_kg: float) -> dict[str, Any]:
    """The feasibility preview of ``record`` at ``scale`` with a ``mass_kg`` specimen: each
    demand against its rating, the largest feasible scale, and the prepared motion."""
    from controller import motion

    if not (0.0 < scale <= 10.0):
        raise LibraryError(f"scale must be in (0, 10], got {scale:g}")
    if not (0.0 <= mass_kg <= 1.0e5):
        raise LibraryError(f"specimen mass must be in [0, 100000] kg, got {mass_kg:g}")
    try:
        gm = motion.resolve(record, records_dir=paths.get("records_dir") or None)
        prepared = motion.prepare(gm, rate_hz, scale=scale)
        report = motion.check_feasibility(prepared, _rig(paths.get("rig_path") or ""),
                                          mass_kg, raise_if_infeasible=False)
    except (ValueError, OSError) as exc:
        raise LibraryError(f"record {record!r}: {exc}") from None
    t = np.arange(prepared.acc_m_s2.size) * prepared.dt_s
    traces = {}
    for key, arr in (("acc_m_s2", prepared.acc_m_s2), ("vel_m_s", prepared.vel_m_s),
                     ("disp_m", prepared.disp_m)):
        traces[key] = dict(zip(("t_s", "y"), decimate(t, np.asarray(arr))))
    return {
        "record": prepared.name, "scale": scale, "mass_kg": mass_kg, "rate_hz": rate_hz,
        "duration_s": float(t[-1] + prepared.dt_s), "n_samples": int(t.size),
        "feasible": report.feasible, "max_scale": report.max_scale, "margin": report.margin,
        "governing": report.governing.quantity, "message": report.message(),
        "checks": [{"quantity": c.quantity, "parameter": c.parameter, "unit": c.unit,
                    "demand": c.demand, "limit": c.limit, "allowed": c.allowed, "ok": c.ok}
                   for c in report.checks],
        "enforced": bool(paths.get("check_feasibility", True)),
        "traces": traces,
    }


# -- run history -------------------------------------------------------------------------------
def _plain(v: Any) -> Any:
    """An HDF5 attribute as a plain Python value."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return v.item() if isinstance(v, np.generic) else v


def _attrs(path: Path) -> dict[str, Any]:
    import h5py

    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        a = {k: _plain(v) for k, v in f.attrs.items()}
        n = int(f["t_s"].shape[0]) if "t_s" in f else 0
    trips = a.get("trips_json")
    return {"record": a.get("record_name"), "controller": a.get("controller_kind"),
            "mass_kg": a.get("specimen_mass_kg"), "scale": a.get("scale"),
            "run_id": a.get("run_id"), "started_utc": a.get("started_utc"),
            "end_reason": a.get("end_reason"), "complete": bool(a.get("complete", False)),
            "rows": n, "trips": json.loads(trips) if isinstance(trips, str) else []}


def list_runs(recording_dir: str | Path) -> list[dict[str, Any]]:
    """The recordings in the service's recording directory, newest first."""
    d = Path(recording_dir)
    if not d.is_dir():
        return []
    out = []
    for p in sorted(d.glob("*.h5"), key=lambda p: p.stat().st_mtime, reverse=True):
        entry = {"name": p.name, "bytes": p.stat().st_size,
                 "modified_utc": _dt.datetime.fromtimestamp(p.stat().st_mtime, _dt.timezone.utc)
                 .strftime("%Y-%m-%d %H:%M:%S")}
        try:
            entry.update(_attrs(p))
        except (OSError, KeyError, ValueError) as exc:
            entry["error"] = f"unreadable: {exc}"
        out.append(entry)
    return out


def run_path(recording_dir: str | Path, name: str) -> Path:
    """The recording called ``name`` in the directory; never a path outside it."""
    if not _RUN_NAME.fullmatch(name or ""):
        raise LibraryError(f"{name!r} is not a recording name")
    p = Path(recording_dir) / name
    if not p.is_file():
        raise LibraryError(f"no recording {name!r} in {recording_dir}")
    return p


def run_report(recording_dir: str | Path, name: str, out_dir: Path) -> dict[str, Any]:
    """Metrics, figures (PNG names in ``out_dir``), trips and channel names of one run,
    written by the same code as ``shaketable report``; cached by the file's mtime."""
    from controller.report import ReportError, write_report

    path = run_path(recording_dir, name)
    stamp = f"{path.stat().st_mtime_ns}"
    folder = out_dir / name
    cached = folder / "console.json"
    if cached.is_file():
        data = json.loads(cached.read_text())
        if data.get("stamp") == stamp:
            return data
    try:
        metrics = write_report(path, folder)
    except (ReportError, ValueError) as exc:   # e.g. a run too short for the metrics' windows
        raise LibraryError(f"{name}: no report: {exc}") from None
    info = _attrs(path)
    data = {"name": name, "stamp": stamp, **info,
            "metrics": {k: (v if not isinstance(v, float) or np.isfinite(v) else None)
                        for k, v in metrics.items()},
            "figures": sorted(p.name for p in folder.glob("*.png")),
            "channels": channel_names(path)}
    cached.write_text(json.dumps(data))
    return data


def channel_names(path: Path) -> list[str]:
    import h5py

    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        names = [k for k in f if isinstance(f[k], h5py.Dataset) and f[k].ndim == 1 and k != "events"]
        names += [f"signals/{k}" for k in f.get("signals", {})]
    return names


def run_channel(recording_dir: str | Path, name: str, channel: str) -> dict[str, Any]:
    """One recorded channel of a run against the sample time, with its unit and description."""
    import h5py

    path = run_path(recording_dir, name)
    if channel not in channel_names(path):
        raise LibraryError(f"{name} has no channel {channel!r}")
    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        y = np.asarray(f[channel][:], dtype=float)
        t = np.asarray(f["t_s"][: y.size], dtype=float)
        y = y[: t.size]
        unit = _plain(f[channel].attrs.get("unit", ""))
        desc = _plain(f[channel].attrs.get("description", ""))
    tt, yy = decimate(t - (t[0] if t.size else 0.0), y)
    return {"name": name, "channel": channel, "unit": unit, "description": desc,
            "n": int(y.size), "t_s": tt, "y": [v if np.isfinite(v) else None for v in yy]}
