"""PNG figures in the manner of the paper's Figures 6-10, for the campaign and for one run.

Plotting only: every number shown comes from :mod:`controller.metrics` or from the traces
handed in.  matplotlib runs on the Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

G = 9.80665
COLORS = {"desired": "0.35", "tvc-paper": "tab:orange", "tvc-tuned": "tab:green", "mrac": "tab:purple",
          "mrac+tvc": "tab:blue"}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def time_history(traces: Mapping[str, Mapping[str, np.ndarray]], title: str, path: Path) -> Path:
    """Figure 6 style: desired vs achieved table acceleration, and the error, per controller."""
    kinds = list(traces)
    fig, axes = plt.subplots(len(kinds) + 1, 1, figsize=(10, 2.4 * (len(kinds) + 1)), sharex=True)
    first = traces[kinds[0]]
    t = first["t_s"]
    axes[0].plot(t, first["desired_m_s2"] / G, color=COLORS["desired"], lw=0.8, label="desired")
    for k in kinds:
        axes[0].plot(t, traces[k]["acc_m_s2"] / G, lw=0.6, color=COLORS.get(k), label=k, alpha=0.8)
    axes[0].set_ylabel("acceleration [g]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=len(kinds) + 1)
    axes[0].set_title(title)
    # One error scale for every controller, so the panels compare at a glance.
    lim = max(np.max(np.abs(traces[k]["desired_m_s2"] - traces[k]["acc_m_s2"])) for k in kinds) / G
    for ax, k in zip(axes[1:], kinds):
        tr = traces[k]
        ax.plot(t, (tr["desired_m_s2"] - tr["acc_m_s2"]) / G, lw=0.6, color=COLORS.get(k))
        ax.set_ylabel(f"error [g]\n{k}")
        ax.set_ylim(-1.05 * lim, 1.05 * lim)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def spectra(traces: Mapping[str, Mapping[str, np.ndarray]], dt_s: float, title: str, path: Path,
            f_max_hz: float = 30.0) -> Path:
    """Figure 7 style: PSD of desired and achieved acceleration, and the transfer function."""
    from controller.metrics import transfer_function

    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    first = traces[next(iter(traces))]
    nper = min(4096, first["desired_m_s2"].size)
    f, p_des = signal.welch(first["desired_m_s2"] / G, fs=1.0 / dt_s, nperseg=nper)
    band = f <= f_max_hz
    a1.semilogy(f[band], p_des[band], color=COLORS["desired"], label="desired")
    for k, tr in traces.items():
        _, p = signal.welch(tr["acc_m_s2"] / G, fs=1.0 / dt_s, nperseg=nper)
        a1.semilogy(f[band], p[band], color=COLORS.get(k), lw=0.9, label=k)
        tf = transfer_function(tr["desired_m_s2"], tr["acc_m_s2"], dt_s)
        fb = tf[0] <= f_max_hz
        a2.plot(tf[0][fb], np.abs(tf[1][fb]), color=COLORS.get(k), lw=0.9, label=k)
        a3.plot(tf[0][fb], np.degrees(np.angle(tf[1][fb])), color=COLORS.get(k), lw=0.9, label=k)
    a1.set_ylabel("PSD [g$^2$/Hz]")
    a1.legend(fontsize=8)
    a1.set_title(title)
    a2.axhline(1.0, color="0.6", lw=0.6)
    a2.set_ylabel("|H| achieved/desired")
    a2.set_ylim(0, 2)
    a3.axhline(0.0, color="0.6", lw=0.6)
    a3.set_ylabel("phase [deg]")
    a3.set_ylim(-90, 90)
    a3.set_xlabel("frequency [Hz]")
    return _save(fig, path)


def adaptive_gains(trace: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    """Figures 8-9 style: K_p (displacement, velocity) and K_u histories."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    t = trace["t_s"]
    for ax, key, label in zip(axes, ("kp_disp_1_s2", "kp_vel_1_s", "ku"),
                              ("$K_p$[0] [1/s$^2$]", "$K_p$[1] [1/s]", "$K_u$")):
        ax.plot(t, trace[key], lw=0.9)
        ax.set_ylabel(label)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def adaptive_gains_compare(traces: Mapping[str, Mapping[str, np.ndarray]], title: str, path: Path) -> Path:
    """Adaptive-gain histories of several controllers on one set of axes per gain."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for k, tr in traces.items():
        for ax, key in zip(axes, ("kp_disp_1_s2", "kp_vel_1_s", "ku")):
            ax.plot(tr["t_s"], tr[key], lw=0.9, color=COLORS.get(k), label=k)
    for ax, label in zip(axes, ("$K_p$[0] [1/s$^2$]", "$K_p$[1] [1/s]", "$K_u$")):
        ax.set_ylabel(label)
    axes[0].legend(fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def convergence(traces: Mapping[str, Mapping[str, np.ndarray]], dt_s: float, title: str, path: Path,
                convergence_s: Mapping[str, float] | None = None) -> Path:
    """Figure 10 style: the windowed tracking-error ratio of controllers over time."""
    from controller.metrics import error_ratio_curve

    fig, ax = plt.subplots(figsize=(9, 4))
    for k, tr in traces.items():
        t, r = error_ratio_curve(tr["desired_m_s2"], tr["acc_m_s2"], dt_s)
        ax.plot(t, 100.0 * r, color=COLORS.get(k), lw=1.0, label=k)
        if convergence_s and np.isfinite(convergence_s.get(k, np.nan)):
            ax.axvline(convergence_s[k], color=COLORS.get(k), ls="--", lw=0.8)
    ax.set_ylabel("windowed RMS error / RMS desired [%]")
    ax.set_xlabel("time [s]")
    ax.set_title(title + " (dashed: convergence time)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def nrms_by_mass(rows: Sequence[dict], paper: Mapping[float, Mapping[str, tuple]], path: Path) -> Path:
    """Median time-domain NRMS per mass and controller, beside the paper's Table 3."""
    masses = sorted({r["mass_kg"] for r in rows})
    kinds = [k for k in COLORS if k != "desired" and any(r["controller"] == k for r in rows)]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for k in kinds:
        med = [np.median([r["nrms_time_pct"] for r in rows if r["controller"] == k and r["mass_kg"] == m])
               for m in masses]
        ax.plot(np.array(masses) / 1000, med, "o-", color=COLORS[k], label=k)
    pm = [m for m in masses if m in paper]
    ax.plot(np.array(pm) / 1000, [paper[m]["median"][0] for m in pm], "s--", color=COLORS["tvc-paper"],
            alpha=0.5, label="paper TVC")
    ax.plot(np.array(pm) / 1000, [paper[m]["median"][1] for m in pm], "s--", color=COLORS["mrac+tvc"],
            alpha=0.5, label="paper MRAC+TVC")
    ax.set_xlabel("specimen mass [t]")
    ax.set_ylabel("median time-domain NRMS [%]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title("Tracking error over 10 motions (Table 3)")
    return _save(fig, path)


def run_overview(t_s: np.ndarray, desired_m_s2: np.ndarray, acc_m_s2: np.ndarray, disp_m: np.ndarray,
                 valve_cmd_v: np.ndarray, title: str, path: Path,
                 gains: Mapping[str, np.ndarray] | None = None) -> Path:
    """One run at a glance: acceleration, error, displacement, valve command (and gains)."""
    n = 5 if gains else 4
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.1 * n), sharex=True)
    axes[0].plot(t_s, desired_m_s2 / G, color=COLORS["desired"], lw=0.8, label="desired")
    axes[0].plot(t_s, acc_m_s2 / G, color="tab:blue", lw=0.6, label="measured")
    axes[0].set_ylabel("acc [g]")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title(title)
    axes[1].plot(t_s, (desired_m_s2 - acc_m_s2) / G, color="tab:red", lw=0.6)
    axes[1].set_ylabel("error [g]")
    axes[2].plot(t_s, 1000 * disp_m, lw=0.8)
    axes[2].set_ylabel("disp [mm]")
    axes[3].plot(t_s, valve_cmd_v, lw=0.6)
    axes[3].set_ylabel("valve [V]")
    if gains:
        for name, v in gains.items():
            axes[4].plot(t_s, v, lw=0.9, label=name)
        axes[4].set_ylabel("adaptive gains")
        axes[4].legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)
