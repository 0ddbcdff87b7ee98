"""Frequency response of a closed loop: H1 estimate, and its HDF5 file with provenance.

:func:`estimate_h1` is the textbook H1 estimator (Bendat & Piersol, "Random Data", 4th ed.,
Sec. 9.1): H1 = G_xy / G_xx from Welch cross- and auto-spectra of input x (the drive given to
the controller) and output y (the measured table acceleration).  Noise on the output does not
bias H1; the coherence gamma^2 = |G_xy|^2 / (G_xx G_yy) says where to trust it.

The file (:func:`save_frf`, :func:`load_frf`) holds datasets ``f_hz``, ``H`` (complex) and
``coherence``, and attributes for provenance: ``kind`` (``"shaketable-frf"``), ``rate_hz``,
``rig``, ``specimen_mass_kg``, ``controller``, ``created_utc``, plus the identification
settings.  :func:`check_frf` refuses a response measured on another rig, at another rate, or
with another specimen mass or controller, with one line naming the mismatch.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import signal

FRF_KIND = "shaketable-frf"


class FRFError(ValueError):
    """A frequency-response file is unreadable, or does not belong to this rig or test."""


@dataclass(frozen=True)
class FrequencyResponse:
    """H(f) from drive to measured table acceleration, with coherence and provenance."""

    f_hz: np.ndarray
    h: np.ndarray
    coherence: np.ndarray
    rate_hz: float
    provenance: dict = field(default_factory=dict)

    def at(self, f_hz: np.ndarray) -> np.ndarray:
        """H interpolated (real and imaginary part, linearly) at the frequencies ``f_hz``;
        1 beyond the identified range."""
        f = np.asarray(f_hz, dtype=float)
        re = np.interp(f, self.f_hz, self.h.real, left=1.0, right=1.0)
        im = np.interp(f, self.f_hz, self.h.imag, left=0.0, right=0.0)
        return re + 1j * im

    def coherence_at(self, f_hz: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(f_hz, dtype=float), self.f_hz, self.coherence, left=0.0, right=0.0)

    def gain_at(self, f_hz: float) -> float:
        return float(np.abs(self.at(np.array([f_hz])))[0])


def estimate_h1(x: np.ndarray, y: np.ndarray, rate_hz: float, segment_s: float,
                provenance: dict | None = None) -> FrequencyResponse:
    """H1 = G_xy / G_xx and coherence from Welch spectra (Hann, 50 % overlap, mean removed).

    The frequency resolution is 1 / ``segment_s``.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"input and output must be 1-D arrays of one length, got {x.shape} and {y.shape}")
    nperseg = int(round(segment_s * rate_hz))
    if nperseg > x.size // 2:
        raise ValueError(f"a {x.size / rate_hz:g} s run holds fewer than two {segment_s:g} s Welch segments")
    kw = {"fs": rate_hz, "window": "hann", "nperseg": nperseg, "noverlap": nperseg // 2,
          "detrend": "constant"}
    f, gxx = signal.welch(x, **kw)
    _, gyy = signal.welch(y, **kw)
    _, gxy = signal.csd(x, y, **kw)      # scipy: conj(X) Y, so G_xy / G_xx = Y / X
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(gxx > 0.0, gxy / gxx, 0.0)
        coh = np.where(gxx * gyy > 0.0, np.abs(gxy) ** 2 / (gxx * gyy), 0.0)
    # The DC bin carries no information (the mean is removed per segment): its ratio of two
    # rounding residues is not a response.  Hold the first bin's value there, untrusted.
    h[0], coh[0] = h[1].real, 0.0
    return FrequencyResponse(f, h, np.clip(coh, 0.0, 1.0), float(rate_hz), dict(provenance or {}))


# -- file ---------------------------------------------------------------------------------
def write_provenance(f, kind: str, rate_hz: float, provenance: dict) -> None:
    """HDF5 root attributes: kind, rate, creation time and provenance (non-scalars as JSON)."""
    f.attrs["kind"] = kind
    f.attrs["rate_hz"] = rate_hz
    prov = {"created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), **provenance}
    for k, v in prov.items():
        f.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)


def read_provenance(f) -> dict:
    """The provenance attributes written by :func:`write_provenance` (without kind and rate)."""
    return {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items() if k not in ("kind", "rate_hz")}


def save_frf(frf: FrequencyResponse, path: str | Path) -> Path:
    import h5py

    p = Path(path)
    with h5py.File(p, "w") as f:
        write_provenance(f, FRF_KIND, frf.rate_hz, frf.provenance)
        f.create_dataset("f_hz", data=frf.f_hz)
        f.create_dataset("H", data=frf.h)
        f.create_dataset("coherence", data=frf.coherence)
        f["f_hz"].attrs["unit"] = "Hz"
        f["H"].attrs["unit"] = "(m/s^2)/(m/s^2): measured table acceleration per drive"
    return p


def load_frf(path: str | Path) -> FrequencyResponse:
    import h5py

    p = Path(path)
    if not p.is_file():
        raise FRFError(f"{p}: no such frequency-response file")
    try:
        with h5py.File(p, "r") as f:
            if f.attrs.get("kind") != FRF_KIND:
                raise FRFError(f"{p}: not a frequency-response file (kind {f.attrs.get('kind')!r})")
            out = FrequencyResponse(f["f_hz"][()], f["H"][()], f["coherence"][()],
                                    float(f.attrs["rate_hz"]), read_provenance(f))
    except (OSError, KeyError) as exc:
        raise FRFError(f"{p}: not a readable frequency-response file ({exc})") from None
    if not (out.f_hz.ndim == 1 and out.f_hz.shape == out.h.shape == out.coherence.shape
            and np.all(np.isfinite(out.h)) and np.all(np.diff(out.f_hz) > 0)):
        raise FRFError(f"{p}: f_hz, H and coherence must be finite 1-D arrays of one length, f rising")
    return out


def check_frf(frf: FrequencyResponse, *, rate_hz: float, rig: str | None = None,
              specimen_mass_kg: float | None = None, controller: str | None = None,
              origin: str = "frequency response") -> None:
    """Refuse a response that was not measured on this rig, rate, specimen and controller."""
    if not math.isclose(frf.rate_hz, rate_hz, rel_tol=1e-9):
        raise FRFError(f"{origin}: measured at {frf.rate_hz:g} Hz, this test runs at {rate_hz:g} Hz")
    checks = (("rig", rig), ("controller", controller))
    for key, want in checks:
        have = frf.provenance.get(key)
        if want is not None and have != want:
            raise FRFError(f"{origin}: identified with {key} {have!r}, this test uses {want!r}")
    if specimen_mass_kg is not None:
        have = frf.provenance.get("specimen_mass_kg")
        if have is None or not math.isclose(float(have), specimen_mass_kg, abs_tol=0.5):
            raise FRFError(f"{origin}: identified with a {have} kg specimen, this test has "
                           f"{specimen_mass_kg:g} kg mounted; identify with the specimen mounted")
