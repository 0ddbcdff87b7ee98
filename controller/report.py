"""``shaketable report RECORDING.h5 --out DIR``: the campaign's metrics and figures for one run.

Reads a run recording written by the service (controller.service.recorder), computes the
same metrics as the campaign (:func:`controller.metrics.summarize`) over the RUNNING part of
the run, and writes ``metrics.json``, ``report.md`` and PNG figures.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

ADAPTIVE = ("kp_disp_1_s2", "kp_vel_1_s", "ku")


class ReportError(ValueError):
    """The recording cannot be reported on (unreadable, empty, not a run recording)."""


_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def check_complete_hdf5(path: Path) -> None:
    """ReportError at once for a file that is not HDF5 or is shorter than HDF5 says.

    A recording is opened SWMR (so a file left by kill -9 reads), and an SWMR reader retries a
    truncated file's metadata for ever.  The superblock (version 2 or 3, as ``libver="latest"``
    writes) stores the end-of-file address; every flush of the writer puts the data before
    that address on disk first, so a file shorter than it has lost its end.
    """
    import struct

    try:
        with open(path, "rb") as fh:
            head = fh.read(48)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise ReportError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not head.startswith(_HDF5_SIGNATURE):
        raise ReportError(f"{path}: not an HDF5 file")
    if len(head) < 12 or head[8] not in (2, 3) or head[9] != 8:
        return                      # an older superblock layout: no SWMR, h5py checks it
    if len(head) < 44:
        raise ReportError(f"{path}: truncated HDF5 file ({size} bytes, the header is incomplete)")
    eof = struct.unpack_from("<Q", head, 28)[0]
    if size < eof:
        raise ReportError(f"{path}: truncated HDF5 file ({size} bytes of {eof}); not a complete "
                          "recording")


def load_run(path: Path) -> dict:
    """The recording's channels restricted to the run (the cycles whose desired motion was played)."""
    from controller.service.recorder import read_recording

    if not path.exists():
        raise ReportError(f"{path}: no such file")
    check_complete_hdf5(path)
    try:
        rec = read_recording(path)
    except (OSError, KeyError) as exc:
        raise ReportError(f"{path}: not a readable run recording ({exc})") from None
    n = rec["t_s"].size
    if n == 0:
        raise ReportError(f"{path}: the recording holds no samples")
    # The metrics cover the played motion only: the RUNNING rows, not the stop ramp or the
    # post-trip tail, so a report equals the campaign's figure for the same case.
    codes = rec["attrs"].get("state_codes") or {}
    running = codes.get("running", codes.get("RUNNING"))
    if running is not None:
        keep = rec["state"] == running
        if not keep.any():
            raise ReportError(f"{path}: the recording holds no RUNNING samples")
        per_cycle = {name for name, value in rec.items()
                     if isinstance(value, np.ndarray) and value.shape[:1] == (n,)}
        for name in per_cycle:
            rec[name] = rec[name][keep]
        rec["signals"] = {k: v[keep] for k, v in rec["signals"].items()}
    rec["drive_acc_m_s2"] = rec["desired_acc_m_s2"]
    ref = rec["motion"].get("reference_acc_m_s2")
    if ref is not None:
        # A drive file's run: the controller played the drive, the test is judged against
        # the desired reference, sample for sample (the RUNNING rows are motion steps 0..n-1).
        m = min(ref.size, rec["t_s"].size)
        if m < rec["t_s"].size:
            raise ReportError(f"{path}: {rec['t_s'].size} RUNNING rows for a desired reference "
                              f"of {ref.size} samples")
        rec["desired_acc_m_s2"] = ref[:m] * rec["ref_scale"]
    return rec


def bridge_missing(acc_m_s2: np.ndarray) -> tuple[np.ndarray, int]:
    """``acc_m_s2`` with its missing samples (NaN) bridged linearly, and how many there were.

    A real-time cycle that got no fresh sample records NaN, as it should; the spectral metrics
    need a uniform series, so they see the gap bridged, and the report says how many."""
    acc = np.asarray(acc_m_s2, dtype=float)
    gap = ~np.isfinite(acc)
    n = int(gap.sum())
    if n == 0 or n == acc.size:
        return acc, n
    k = np.arange(acc.size)
    acc = acc.copy()
    acc[gap] = np.interp(k[gap], k[~gap], acc[~gap])
    return acc, n


def summarize_recording(rec: dict) -> dict:
    from controller.metrics import summarize

    dt_s = float(rec["attrs"].get("dt_s") or np.median(np.diff(rec["t_s"])))
    acc, missing = bridge_missing(rec["acc_m_s2"])
    m = summarize(rec["desired_acc_m_s2"], acc, dt_s)
    m.update(samples=int(rec["t_s"].size), duration_s=float(rec["t_s"].size * dt_s),
             missing_samples=missing,
             # cycles without a sample record NaN (missing_samples counts them)
             peak_disp_m=float(np.nanmax(np.abs(rec["disp_m"]))) if missing < rec["disp_m"].size
             else float("nan"),
             peak_valve_cmd_v=float(np.max(np.abs(rec["valve_cmd_v"]))),
             complete=bool(rec["attrs"].get("complete", False)),
             end_reason=rec["attrs"].get("end_reason", "unknown"))
    return m


def write_report(path: Path, out: Path) -> dict:
    """Write metrics.json, report.md and figures for recording ``path`` into ``out``."""
    from controller import figures as F

    path = Path(path)
    rec = load_run(path)
    metrics = summarize_recording(rec)
    out.mkdir(parents=True, exist_ok=True)
    a = rec["attrs"]
    dt_s = float(a.get("dt_s") or np.median(np.diff(rec["t_s"])))
    kind = a.get("controller_kind", "?")
    title = f"{a.get('record_name', '?')}, {float(a.get('specimen_mass_kg', 0) or 0):.0f} kg, {kind}"
    t = rec["t_s"] - rec["t_s"][0]
    sig = rec["signals"]
    gains = {k: sig[k] for k in ADAPTIVE if k in sig} if kind in ("mrac", "mrac+tvc") else None
    acc = bridge_missing(rec["acc_m_s2"])[0]  # the figures' metrics see what the summary sees
    tr = {"t_s": t, "desired_m_s2": rec["desired_acc_m_s2"], "acc_m_s2": acc}
    limits = a.get("safety_limits") or {}
    command_limit_v = ((a.get("controller_params") or {}).get("mrac") or {}).get("command_limit_v")
    figs = [F.run_overview(t, rec["desired_acc_m_s2"], acc, rec["disp_m"], rec["valve_cmd_v"],
                           title, out / "overview.png", gains, stroke_m=limits.get("stroke_m"),
                           command_limit_v=command_limit_v),
            F.spectra({kind: tr}, dt_s, title, out / "spectra.png"),
            F.convergence({kind: tr}, dt_s, title, out / "convergence.png",
                          {kind: metrics["convergence_s"]})]
    if gains:
        figs.append(F.adaptive_gains({"t_s": t, **gains}, title, out / "gains.png"))
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    lines = [f"# Run report: {title}", "", f"Recording: `{path}`", "",
             f"- time-domain NRMS: **{metrics['nrms_time_pct']:.3f} %** (RMS error / max|desired|)",
             f"- frequency-domain error: {metrics['freq_error']:.4g} g^2/Hz",
             f"- peak error: {metrics['peak_error_pct']:.3f} %",
             f"- convergence time: {metrics['convergence_s']:.2f} s",
             f"- peak displacement: {1000 * metrics['peak_disp_m']:.1f} mm; peak valve command "
             f"{metrics['peak_valve_cmd_v']:.2f} V",
             f"- samples: {metrics['samples']} ({metrics['duration_s']:.1f} s"
             + (f", {metrics['missing_samples']} missing, bridged for the metrics" if metrics["missing_samples"] else "")
             + f"); ended: {metrics['end_reason']}"
             + ("" if metrics["complete"] else " (file did not end cleanly)"),
             f"- git revision: {a.get('git_revision', 'unknown')}", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figs]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return metrics


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="run recording (.h5) written by `shaketable serve`")
    p.add_argument("--out", type=Path, required=True, help="output folder for report.md, metrics.json, PNGs")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.out.is_dir():
        raise ReportError(f"--out {args.out}: exists and is not a directory (the report is a "
                          "folder of report.md, metrics.json and figures)")
    m = write_report(args.recording, args.out)
    print(f"NRMS {m['nrms_time_pct']:.3f} %, frequency error {m['freq_error']:.4g} g^2/Hz, "
          f"peak error {m['peak_error_pct']:.2f} %; wrote {args.out}/report.md")
    return 0
