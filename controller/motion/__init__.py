"""Ground motions for the shaking table: records, synthetic motions, preprocessing, feasibility.

Typical use (the campaign and the service do exactly this)::

    from controller import motion
    gm = motion.resolve("kobe")                      # or "nacc3", "default", a file path
    prepared = motion.prepare(gm, rate_hz=1000.0, scale=0.5)
    motion.check_feasibility(prepared, rig, specimen_mass_kg=10_000.0)  # rig = drivers.rig.load_rig()

Errors: :class:`RecordError` (a record cannot be read or used) and :class:`InfeasibleRecord`
(the table cannot follow it); both are ``ValueError`` with a one-line message.

The real records are not shipped: see :mod:`controller.motion.manifest` for where they are read
from.  The synthetic ones (``nacc1``..``nacc5``, ``default``) are generated on demand.
"""

from __future__ import annotations

from pathlib import Path

from controller.motion.feasibility import FeasibilityReport, InfeasibleRecord, check_feasibility
from controller.motion.manifest import load_manifest, read_entry
from controller.motion.preprocess import PreparedMotion, prepare
from controller.motion.records import GroundMotion, RecordError, read_at2, read_csv, read_text
from controller.motion.synthetic import NACC_CASES, default_motion, nacc

RECORDED_MOTIONS = ("hachinohe", "kobe", "northridge", "elcentro", "taft")
SYNTHETIC_MOTIONS = tuple(NACC_CASES)
PAPER_MOTIONS = RECORDED_MOTIONS + SYNTHETIC_MOTIONS

__all__ = ["resolve", "prepare", "check_feasibility", "PAPER_MOTIONS", "RECORDED_MOTIONS",
           "SYNTHETIC_MOTIONS", "GroundMotion", "PreparedMotion", "FeasibilityReport", "RecordError",
           "InfeasibleRecord", "default_motion"]


def resolve(spec: str | Path, records_dir: str | Path | None = None, *, dt_s: float | None = None,
            units: str | None = None, column: int | None = None,
            time_column: int | None = None) -> GroundMotion:
    """The ground motion named by ``spec``.

    ``spec`` is a manifest name (``hachinohe``, ``kobe``, ``northridge``, ``elcentro``, ``taft``,
    read from ``records_dir``, see :func:`controller.motion.manifest.records_dir`), a synthetic
    name (``nacc1``..``nacc5``, ``default``), or a file path.  Files are read by extension:
    ``.at2`` as PEER NGA, ``.csv`` as CSV, anything else as column text.  A file the manifest
    names is read with the manifest's settings; any other text file needs ``dt_s`` (or a
    ``time_column``) and ``units`` from the caller, as the file itself does not say.
    """
    key = str(spec).strip().lower()
    manifest = load_manifest()
    given = [n for n, v in (("units", units), ("dt_s", dt_s), ("column", column),
                            ("time_column", time_column)) if v is not None]
    if given and (key in manifest or key in NACC_CASES or key == "default"
                  or Path(spec).suffix.lower() == ".at2"):
        # Silently ignoring them would play a record other than the one the caller described.
        raise RecordError(f"{spec}: {', '.join(given)} apply only to text or CSV record files the "
                          "manifest does not name; this record defines its own")
    if key in manifest:
        return read_entry(manifest[key], records_dir)
    if key in NACC_CASES:
        return nacc(key)
    if key == "default":
        return default_motion()
    path = Path(spec)
    if not path.suffix and not path.exists():
        known = ", ".join(PAPER_MOTIONS + ("default",))
        raise RecordError(f"unknown motion {str(spec)!r}: not a motion name ({known}) nor an existing file")
    if not path.exists():
        raise RecordError(f"{path}: no such file")
    for entry in manifest.values():
        if path.name == entry.file and dt_s is None and units is None:
            return read_entry(entry, path.parent)
    ext = path.suffix.lower()
    if ext == ".at2":
        return read_at2(path)
    if ext == ".csv":
        return read_csv(path, units=units, dt_s=dt_s, column=column)
    if units is None or (dt_s is None and time_column is None):
        raise RecordError(f"{path}: not in the manifest, so give dt_s (or time_column) and units "
                          "for this text file")
    return read_text(path, units=units, dt_s=dt_s, column=column, time_column=time_column)
