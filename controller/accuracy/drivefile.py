"""Drive files: an iterated (or compensated) drive with its desired reference and provenance.

HDF5 with datasets ``drive_m_s2`` and ``desired_m_s2`` (same length, at ``rate_hz``) and
attributes ``kind`` (``"shaketable-drive"``), ``rate_hz``, ``record``, ``rig``,
``specimen_mass_kg``, ``controller``, ``method``, ``iteration_nrms_pct``, ``created_utc``.
:func:`load_drive` checks what a test needs before anything moves: the kind, equal lengths,
finite samples, and (given) the rate and the length of the motion it is meant for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controller.accuracy.frf import read_provenance, write_provenance

DRIVE_KIND = "shaketable-drive"


class DriveFileError(ValueError):
    """A drive file is unreadable or does not fit the test."""


@dataclass(frozen=True)
class DriveFile:
    drive_m_s2: np.ndarray
    desired_m_s2: np.ndarray
    rate_hz: float
    provenance: dict = field(default_factory=dict)


def save_drive(df: DriveFile, path: str | Path) -> Path:
    import h5py

    p = Path(path)
    with h5py.File(p, "w") as f:
        write_provenance(f, DRIVE_KIND, df.rate_hz, df.provenance)
        f.create_dataset("drive_m_s2", data=df.drive_m_s2)
        f.create_dataset("desired_m_s2", data=df.desired_m_s2)
    return p


def load_drive(path: str | Path, *, rate_hz: float | None = None, n_samples: int | None = None) -> DriveFile:
    import h5py

    p = Path(path)
    if not p.is_file():
        raise DriveFileError(f"{p}: no such drive file")
    try:
        with h5py.File(p, "r") as f:
            if f.attrs.get("kind") != DRIVE_KIND:
                raise DriveFileError(f"{p}: not a drive file (kind {f.attrs.get('kind')!r})")
            df = DriveFile(np.asarray(f["drive_m_s2"][()], dtype=float), np.asarray(f["desired_m_s2"][()], dtype=float),
                           float(f.attrs["rate_hz"]), read_provenance(f))
    except (OSError, KeyError) as exc:
        raise DriveFileError(f"{p}: not a readable drive file ({exc})") from None
    if df.drive_m_s2.ndim != 1 or df.drive_m_s2.shape != df.desired_m_s2.shape:
        raise DriveFileError(f"{p}: drive has {df.drive_m_s2.size} samples, its desired reference "
                             f"{df.desired_m_s2.size}; they must be equally long")
    if not (np.all(np.isfinite(df.drive_m_s2)) and np.all(np.isfinite(df.desired_m_s2))):
        raise DriveFileError(f"{p}: drive or desired reference holds NaN or infinite samples")
    if rate_hz is not None and not math.isclose(df.rate_hz, rate_hz, rel_tol=1e-9):
        raise DriveFileError(f"{p}: drive is sampled at {df.rate_hz:g} Hz, this test runs at {rate_hz:g} Hz")
    if n_samples is not None and df.drive_m_s2.size != n_samples:
        raise DriveFileError(f"{p}: drive has {df.drive_m_s2.size} samples, the motion {n_samples}; "
                             "it was iterated for another record or preparation")
    return df
