"""Ground-motion records: the value object and the file readers.

A :class:`GroundMotion` is an acceleration time history in m/s^2 at a uniform sample interval,
with a record of where it came from.  The readers turn the three file layouts found among
public strong-motion data into one:

* :func:`read_at2` -- PEER NGA ``.AT2``: four header lines (the fourth gives ``NPTS`` and ``DT``),
  then the samples, several per line, in g.
* :func:`read_text` -- whitespace-separated columns: acceleration only, or time + acceleration,
  or several components with a column index; ``%``/``#`` comment lines; CRLF tolerated.  The
  sample interval and the units are not in such files, so the caller (or the manifest) gives them.
* :func:`read_csv` -- comma-separated columns under one header line (``time,acc (g)``).

Every problem with a file raises :class:`RecordError` with a single-line message that names the
file and the problem (unreadable, ill-formed token at line N, NPTS mismatch, unknown units,
missing or non-positive dt, NaN/inf, non-uniform time column, empty record), so an operator
can fix the input without reading a traceback.  Apart from opening the file, everything here
is a pure function of the text.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

G_M_S2 = 9.80665  # standard gravity, the g of every strong-motion database

# Factor from the file's units to m/s^2, keyed by the normalised spelling (see _normalise_units).
_UNIT_FACTORS = {
    "g": G_M_S2,
    "m/s^2": 1.0,
    "cm/s^2": 0.01,
    "gal": 0.01,
    "mm/s^2": 0.001,
}


class RecordError(ValueError):
    """A ground-motion record could not be read or is not a usable acceleration history.

    The message is one line that names the file (or record) and the problem.
    """


def _normalise_units(units: str) -> str:
    # Accept the spellings seen in files and papers: "m/s2", "m/s**2", "m/sec^2", "cm/s/s",
    # "Gal", "G" ...  Spaces and case carry no meaning in any of them.
    u = units.strip().lower().replace(" ", "").replace("**", "^").replace("sec", "s")
    u = re.sub(r"/s/s$", "/s^2", u)
    u = re.sub(r"/s2$", "/s^2", u)
    return u


def unit_factor_m_s2(units: str) -> float:
    """Factor that converts a value in ``units`` to m/s^2.

    Known units: g (9.80665 m/s^2), m/s^2, cm/s^2 (= gal), mm/s^2, in their common spellings
    ("g", "m/s^2", "m/s2", "gal", "cm/s^2", "cm/s2", "cm/sec^2", ...).  Raises
    :class:`RecordError` for anything else rather than guessing: a factor-of-100 error in a
    shaking-table command is not a recoverable mistake.
    """
    if not isinstance(units, str):
        raise RecordError(f"units must be a string such as 'g', 'm/s^2' or 'gal', got {units!r}")
    try:
        return _UNIT_FACTORS[_normalise_units(units)]
    except KeyError:
        known = "g, m/s^2 (m/s2), cm/s^2 (cm/s2, gal), mm/s^2"
        raise RecordError(f"unknown acceleration units {units!r} (known: {known})") from None


def to_m_s2(values: np.ndarray, units: str) -> np.ndarray:
    """``values`` (in ``units``) converted to m/s^2, as a new float array."""
    return np.asarray(values, dtype=float) * unit_factor_m_s2(units)


class SampledAcceleration:
    """Time-base properties shared by every uniformly sampled acceleration history
    (a mixin for dataclasses with ``acc_m_s2`` and ``dt_s``)."""

    acc_m_s2: np.ndarray
    dt_s: float

    @property
    def n_samples(self) -> int:
        return int(self.acc_m_s2.size)

    @property
    def duration_s(self) -> float:
        """Time of the last sample, (n - 1) * dt [s]."""
        return (self.n_samples - 1) * self.dt_s

    @property
    def time_s(self) -> np.ndarray:
        return np.arange(self.n_samples) * self.dt_s

    @property
    def peak_acc_m_s2(self) -> float:
        return float(np.max(np.abs(self.acc_m_s2)))


@dataclass(frozen=True)
class GroundMotion(SampledAcceleration):
    """An acceleration time history at a uniform sample interval.

    Attributes:
        name: short identifier (a manifest name such as ``"kobe"``, ``"nacc1"`` or a file stem).
        acc_m_s2: ground acceleration [m/s^2], 1-D, read-only.
        dt_s: sample interval [s].
        units_in: the units the source was given in (``"g"``, ``"cm/s^2"`` ...), for the record.
        provenance: where it came from: ``file``, ``event``, ``station``, ``component`` and
            free-form notes (how dt and units were established, generator settings ...).
    """

    name: str
    acc_m_s2: np.ndarray
    dt_s: float
    units_in: str = "m/s^2"
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = np.array(self.acc_m_s2, dtype=float)  # private copy: the caller's array stays theirs
        if a.ndim != 1 or a.size == 0:
            raise RecordError(f"{self.name}: acceleration must be a non-empty 1-D array")
        if not np.all(np.isfinite(a)):
            raise RecordError(f"{self.name}: acceleration holds NaN or infinite samples")
        if not (isinstance(self.dt_s, (int, float)) and math.isfinite(self.dt_s) and self.dt_s > 0):
            raise RecordError(f"{self.name}: sample interval must be a finite dt_s > 0, got {self.dt_s!r}")
        a.setflags(write=False)  # frozen means frozen: records are shared and cached
        object.__setattr__(self, "acc_m_s2", a)
        object.__setattr__(self, "dt_s", float(self.dt_s))

    @property
    def pga_m_s2(self) -> float:
        """Peak ground acceleration max|a| [m/s^2]."""
        return self.peak_acc_m_s2

    @property
    def pga_g(self) -> float:
        return self.pga_m_s2 / G_M_S2


# -- reading text ------------------------------------------------------------------------------

def _read_lines(path: Path) -> list[str]:
    """The file's lines without line ends (LF, CRLF or CR), or RecordError if unreadable."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RecordError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise RecordError(f"{path}: not a text file (holds NUL bytes)")
    # Latin-1 never fails to decode; a stray non-ASCII byte in a title line is harmless and a
    # stray one in the data is caught as a non-numeric token with its line number.
    return raw.decode("latin-1").splitlines()


def _short(token: str) -> str:
    return repr(token if len(token) <= 24 else token[:21] + "...")


def _parse_float(path: Path, token: str, line_no: int) -> float:
    try:
        v = float(token)
    except ValueError:
        raise RecordError(f"{path}: line {line_no}: non-numeric token {_short(token)}") from None
    if not math.isfinite(v):
        raise RecordError(f"{path}: line {line_no}: NaN or infinite value {_short(token)}")
    return v


def _parse_rows(path: Path, lines: list[str], first_line: int, delimiter: str | None) -> np.ndarray:
    """Numeric table from ``lines[first_line:]``: one row per non-blank, non-comment line.

    Comment lines start with ``%`` or ``#``.  Every row must have the same number of columns.
    """
    rows: list[list[float]] = []
    width = None
    for i in range(first_line, len(lines)):
        line = lines[i].strip()
        if not line or line[0] in "%#":
            continue
        tokens = [t.strip() for t in line.split(delimiter)] if delimiter else line.split()
        values = [_parse_float(path, t, i + 1) for t in tokens]
        if width is None:
            width = len(values)
        elif len(values) != width:
            raise RecordError(f"{path}: line {i + 1}: {len(values)} columns where earlier lines have {width}")
        rows.append(values)
    if not rows:
        raise RecordError(f"{path}: empty record (no data lines)")
    return np.array(rows, dtype=float)


def _uniform_dt(path: Path, t_s: np.ndarray) -> float:
    """Sample interval of a time column, or RecordError if it is not uniform."""
    if t_s.size < 2:
        raise RecordError(f"{path}: a time column needs at least 2 samples to give dt")
    steps = np.diff(t_s)
    dt = (t_s[-1] - t_s[0]) / (t_s.size - 1)
    if not dt > 0:
        raise RecordError(f"{path}: time column does not increase (dt = {dt:g} s)")
    # Time columns are printed with a few decimals; 0.1 % of dt absorbs that rounding and
    # still catches a dropped or repeated sample (an error of 100 %).
    bad = np.flatnonzero(np.abs(steps - dt) > 1e-3 * dt)
    if bad.size:
        k = int(bad[0])
        raise RecordError(f"{path}: non-uniform time column: step {steps[k]:g} s after t = {t_s[k]:g} s "
                          f"where the mean step is {dt:g} s")
    return float(f"{dt:.6g}")  # drop the float noise of the subtraction (0.0200000001 -> 0.02)


def _check_dt(path: Path, dt_s: Any) -> float:
    if dt_s is None:
        raise RecordError(f"{path}: missing dt: the file has no time column; give dt_s "
                          "(or add the record to the manifest)")
    try:
        dt = float(dt_s)
    except (TypeError, ValueError):
        raise RecordError(f"{path}: dt_s must be a number, got {dt_s!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise RecordError(f"{path}: dt must be > 0 s, got {dt_s!r}")
    return dt


def _pick_column(path: Path, table: np.ndarray, column: int | None, time_column: int | None) -> int:
    """Index of the acceleration column (non-negative), checked against the table's width."""
    n_cols = table.shape[1]
    for what, idx in (("column", column), ("time_column", time_column)):
        if idx is not None and not (isinstance(idx, int) and -n_cols <= idx < n_cols):
            raise RecordError(f"{path}: {what} {idx!r} is out of range for a file with {n_cols} column(s)")
    if column is None:
        candidates = [c for c in range(n_cols) if time_column is None or c != time_column % n_cols]
        if len(candidates) != 1:
            raise RecordError(f"{path}: {n_cols} columns; say which holds the acceleration (column=...)")
        column = candidates[0]
    if time_column is not None and column % n_cols == time_column % n_cols:
        raise RecordError(f"{path}: column {column} cannot be both time and acceleration")
    return column % n_cols


def _sample_interval(path: Path, table: np.ndarray, time_column: int | None,
                     dt_s: float | None) -> tuple[float, str]:
    """(dt [s], where it came from): from the time column if there is one, else from the caller."""
    if time_column is None:
        return _check_dt(path, dt_s), "given by the caller"
    dt_col = _uniform_dt(path, table[:, time_column])
    if dt_s is not None and abs(_check_dt(path, dt_s) - dt_col) > 1e-3 * dt_col:
        raise RecordError(f"{path}: dt_s = {dt_s} s disagrees with the time column's {dt_col:g} s")
    return dt_col, "time column"


def _build(path: Path, name: str | None, acc: np.ndarray, dt_s: float, units: str,
           provenance: dict[str, Any]) -> GroundMotion:
    try:
        factor = unit_factor_m_s2(units)
    except RecordError as exc:
        raise RecordError(f"{path}: {exc}") from None
    prov = {"file": str(path), **provenance}
    return GroundMotion(name=name or path.stem, acc_m_s2=acc * factor, dt_s=dt_s, units_in=units,
                        provenance=prov)


# -- PEER NGA .AT2 -----------------------------------------------------------------------------

# "NPTS=   5372, DT=   .0100 SEC," and "NPTS =   7500 , DT =   .020 SEC ," both occur.
_AT2_NPTS_DT = re.compile(r"NPTS\s*=\s*(\d+)\s*,?\s*DT\s*=\s*([-+0-9.EeDd]+)\s*(SEC)?", re.IGNORECASE)
_AT2_UNITS = re.compile(r"UNITS\s+OF\s+(\S+)", re.IGNORECASE)


def read_at2(path: str | Path, name: str | None = None) -> GroundMotion:
    """Read a PEER NGA ``.AT2`` acceleration file.

    Layout (PEER NGA strong-motion database): line 1 database banner; line 2
    ``event, date, station, component``; line 3 ``ACCELERATION TIME SERIES IN UNITS OF G``;
    line 4 ``NPTS=..., DT=... SEC``; from line 5 the NPTS samples, row-major, any number per line.
    The count of samples must equal NPTS: a short file is a truncated download.
    """
    path = Path(path)
    lines = _read_lines(path)
    if len(lines) < 5:
        raise RecordError(f"{path}: not a PEER AT2 file (needs 4 header lines and data, has {len(lines)} lines)")
    m = _AT2_NPTS_DT.search(lines[3])
    if not m:
        raise RecordError(f"{path}: line 4: no 'NPTS=..., DT=...' header ({_short(lines[3].strip())})")
    npts = int(m.group(1))
    dt = _check_dt(path, _parse_float(path, m.group(2).replace("D", "E").replace("d", "e"), 4))
    mu = _AT2_UNITS.search(lines[2])
    units = mu.group(1).rstrip(".,") if mu else "g"  # PEER NGA files are always in g
    values = [_parse_float(path, tok, i + 1)
              for i in range(4, len(lines)) for tok in lines[i].split()]
    if not values:
        raise RecordError(f"{path}: empty record (no samples after the header)")
    if len(values) != npts:
        raise RecordError(f"{path}: header says NPTS = {npts} but {len(values)} samples follow")
    title = [s.strip() for s in lines[1].split(",")]
    prov: dict[str, Any] = {"format": "PEER NGA AT2", "title": lines[1].strip(), "npts": npts,
                            "dt_source": "AT2 header"}
    if len(title) >= 4:
        prov.update(event=title[0], date=title[1], station=", ".join(title[2:-1]), component=title[-1])
    return _build(path, name, np.array(values), dt, units, prov)


# -- column text and CSV -----------------------------------------------------------------------

def read_text(path: str | Path, units: str, dt_s: float | None = None, column: int | None = None,
              time_column: int | None = None, name: str | None = None,
              delimiter: str | None = None, header_lines: int = 0) -> GroundMotion:
    """Read acceleration from a column text file.

    Args:
        path: the file.  Blank lines and lines starting with ``%`` or ``#`` are skipped.
        units: units of the acceleration column (the file does not say; see :func:`unit_factor_m_s2`).
        dt_s: sample interval [s]; required unless ``time_column`` is given.  With a time column
            it is optional and, if given, must agree with the column to 0.1 %.
        column: 0-based index of the acceleration column; may be omitted when only one column
            is not the time column.
        time_column: 0-based index of a time column [s], whose steps must be uniform.
        name: record name (default: the file stem).
        delimiter: column separator (default: any whitespace).
        header_lines: lines to skip at the top before the data.
    """
    path = Path(path)
    table = _parse_rows(path, _read_lines(path), header_lines, delimiter)
    col = _pick_column(path, table, column, time_column)
    dt, dt_source = _sample_interval(path, table, time_column, dt_s)
    prov = {"format": "column text", "column": col, "time_column": time_column,
            "dt_source": dt_source, "npts": int(table.shape[0])}
    return _build(path, name, table[:, col], dt, units, prov)


_CSV_UNITS = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")
_TIME_NAMES = re.compile(r"^(t|time)(\b|_|\s|\(|\[)", re.IGNORECASE)


def read_csv(path: str | Path, units: str | None = None, dt_s: float | None = None,
             column: int | str | None = None, name: str | None = None) -> GroundMotion:
    """Read acceleration from a CSV file with one header line (e.g. ``time,acc (g)``).

    A column whose header starts with ``t``/``time`` is taken as the time column.  ``column``
    selects the acceleration column by index or header name (optional when only one remains).
    Units come from the caller, else from the acceleration column's header in parentheses or
    brackets (``acc (g)``, ``a [m/s^2]``); with neither, RecordError.
    """
    path = Path(path)
    lines = _read_lines(path)
    first = next((i for i, ln in enumerate(lines) if ln.strip() and ln.strip()[0] not in "%#"), None)
    if first is None:
        raise RecordError(f"{path}: empty record (no header and no data)")
    header = [h.strip() for h in lines[first].split(",")]
    table = _parse_rows(path, lines, first + 1, ",")
    if table.shape[1] != len(header):
        raise RecordError(f"{path}: header names {len(header)} columns but the data has {table.shape[1]}")
    time_cols = [i for i, h in enumerate(header) if _TIME_NAMES.match(h)]
    time_column = time_cols[0] if time_cols else None
    if isinstance(column, str):
        if column not in header:
            raise RecordError(f"{path}: no column named {column!r} (header: {', '.join(header)})")
        column = header.index(column)
    col = _pick_column(path, table, column, time_column)
    if units is None:
        m = _CSV_UNITS.search(header[col])
        if not m:
            raise RecordError(f"{path}: units not given and not in the header {header[col]!r}")
        units = m.group(1)
    dt, dt_source = _sample_interval(path, table, time_column, dt_s)
    prov = {"format": "CSV", "column": header[col], "dt_source": dt_source, "npts": int(table.shape[0])}
    return _build(path, name, table[:, col], dt, units, prov)
