"""The manifest of recorded ground motions and where their files live.

``manifest.toml`` beside this module names each recorded motion of the paper (file, format,
units, dt, columns, and why that version of the record was chosen).  The record files are not
shipped with the project; :func:`records_dir` finds them at run time, in this order:

1. the ``records_dir`` argument,
2. the environment variable ``SHAKETABLE_RECORDS_DIR``,
3. ``../shared/ground_motions`` beside the repository root (the development layout).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, fields
from pathlib import Path

from controller.motion.records import GroundMotion, RecordError, read_at2, read_csv, read_text, unit_factor_m_s2
from plant_sim.params import read_toml

MANIFEST_PATH = Path(__file__).with_name("manifest.toml")
RECORDS_DIR_ENV = "SHAKETABLE_RECORDS_DIR"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_RECORDS_DIR = REPO_ROOT.parent / "shared" / "ground_motions"
FORMATS = ("at2", "text", "csv")


@dataclass(frozen=True)
class ManifestEntry:
    """One ``[records.<name>]`` table of the manifest (keys documented in manifest.toml)."""

    name: str
    file: str
    format: str
    units: str
    dt_s: float
    column: int
    event: str
    station: str
    component: str
    why: str
    time_column: int | None = None
    notes: str = ""


_REQUIRED = {f.name for f in fields(ManifestEntry) if f.name not in ("name", "time_column", "notes")}
_ALLOWED = {f.name for f in fields(ManifestEntry)} - {"name"}


def _entry(origin: str, name: str, table: dict) -> ManifestEntry:
    where = f"{origin}: [records.{name}]"
    unknown = set(table) - _ALLOWED
    if unknown:
        raise RecordError(f"{where}: unknown key(s) {sorted(unknown)}")
    missing = _REQUIRED - set(table)
    if missing:
        raise RecordError(f"{where}: missing key(s) {sorted(missing)}")
    if table["format"] not in FORMATS:
        raise RecordError(f"{where}: format must be one of {FORMATS}, got {table['format']!r}")
    dt = table["dt_s"]
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (math.isfinite(dt) and dt > 0):
        raise RecordError(f"{where}: dt_s must be a number > 0, got {dt!r}")
    for key in ("column", "time_column"):
        v = table.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise RecordError(f"{where}: {key} must be a column index >= 0, got {v!r}")
    try:
        unit_factor_m_s2(table["units"])
    except RecordError as exc:
        raise RecordError(f"{where}: {exc}") from None
    return ManifestEntry(name=name, **table)


@functools.lru_cache(maxsize=4)
def load_manifest(path: str | Path | None = None) -> dict[str, ManifestEntry]:
    """The manifest's entries by name (default: the shipped ``manifest.toml``); validated."""
    p = Path(path) if path is not None else MANIFEST_PATH
    data = read_toml(p, RecordError, "the motion manifest")
    records = data.get("records")
    if not isinstance(records, dict) or set(data) != {"records"}:
        raise RecordError(f"{p}: the manifest holds exactly one table, [records.<name>]")
    return {name: _entry(str(p), name, table) for name, table in records.items()}


def records_dir(records_dir: str | Path | None = None) -> Path:
    """The directory holding the record files (argument, then $SHAKETABLE_RECORDS_DIR, then
    ../shared/ground_motions beside the repository); RecordError if it does not exist."""
    if records_dir is not None:
        d, how = Path(records_dir), "records_dir"
    elif os.environ.get(RECORDS_DIR_ENV):
        d, how = Path(os.environ[RECORDS_DIR_ENV]), f"${RECORDS_DIR_ENV}"
    else:
        d, how = DEFAULT_RECORDS_DIR, "the default location"
    if not d.is_dir():
        raise RecordError(f"{d}: ground-motion records directory ({how}) does not exist; real records are "
                          f"not shipped with the project: set {RECORDS_DIR_ENV} or pass records_dir")
    return d


def read_entry(entry: ManifestEntry, directory: str | Path | None = None) -> GroundMotion:
    """Read the record a manifest entry names and cross-check it against the entry.

    ``directory`` is the records directory (default: :func:`records_dir`).  For AT2 files the
    header's dt and units must agree with the entry, for files with a time column the column's
    dt: a mismatch means the file is not the one the manifest describes.
    """
    path = records_dir(directory) / entry.file
    if entry.format == "at2":
        motion = read_at2(path, name=entry.name)
        if abs(motion.dt_s - entry.dt_s) > 1e-9 * entry.dt_s:
            raise RecordError(f"{path}: header dt {motion.dt_s:g} s but the manifest says {entry.dt_s:g} s")
        if unit_factor_m_s2(motion.units_in) != unit_factor_m_s2(entry.units):
            raise RecordError(f"{path}: header units {motion.units_in!r} but the manifest says {entry.units!r}")
    elif entry.format == "csv":
        motion = read_csv(path, units=entry.units, dt_s=entry.dt_s, column=entry.column, name=entry.name)
    else:
        motion = read_text(path, units=entry.units, dt_s=entry.dt_s, column=entry.column,
                           time_column=entry.time_column, name=entry.name)
    prov = {**motion.provenance, "manifest": entry.name, "event": entry.event, "station": entry.station,
            "component": entry.component, "why": entry.why, "notes": entry.notes}
    return GroundMotion(name=entry.name, acc_m_s2=motion.acc_m_s2, dt_s=motion.dt_s,
                        units_in=motion.units_in, provenance=prov)
