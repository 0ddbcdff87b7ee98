"""PNG figures in the manner of the paper's Figures 6-10, for the campaign and for one run.

Plotting only: every number shown comes from :mod:`controller.metrics` or from the traces
handed in.  matplotlib runs on the Agg backend (no display needed).

House rules, the same in the report, ``simulate``, the campaign and the console: axes and
legends carry physical names and units (never variable names), the title carries the NRMS
tracking error, the stroke and valve-command limits are drawn where displacement and command
are, the transfer function sits beside its coherence with the phase unwrapped (not clipped),
and tick labels are never offset (``1e-3 + ...``): the numbers on an axis are the values.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

matplotlib.rcParams.update({"axes.formatter.useoffset": False})

G = 9.80665
COLORS = {"desired": "0.35", "tvc-paper": "tab:orange", "tvc-tuned": "tab:green", "mrac": "tab:purple",
          "mrac+tvc": "tab:blue"}
#: What the legends call each controller.
CONTROLLER_NAMES = {"tvc-paper": "TVC (paper gains)", "tvc-tuned": "TVC (tuned gains)", "mrac": "MRAC",
                    "mrac+tvc": "MRAC + TVC"}
#: The adaptive gains of Eq. 19 by their physical meaning.
GAIN_NAMES = {"kp_disp_1_s2": "MRAC feedback gain $K_p$, displacement [1/s$^2$]",
              "kp_vel_1_s": "MRAC feedback gain $K_p$, velocity [1/s]",
              "ku": "MRAC feed-forward gain $K_u$ [1]"}
_LIMIT = {"color": "tab:red", "ls": "--", "lw": 0.8}


def controller_name(kind: str) -> str:
    return CONTROLLER_NAMES.get(kind, kind)


def _nrms_pct(desired_m_s2: np.ndarray, acc_m_s2: np.ndarray) -> float:
    from controller.metrics import nrms_time_pct

    return nrms_time_pct(desired_m_s2, acc_m_s2)


def _limit_lines(ax, limit: float | None, label: str) -> None:
    """Dashed lines at +-limit, labelled once."""
    if limit is None or not np.isfinite(limit) or limit <= 0:
        return
    ax.axhline(limit, label=label, **_LIMIT)
    ax.axhline(-limit, **_LIMIT)


def _unwrapped_phase_deg(h: np.ndarray) -> np.ndarray:
    """Phase of H in degrees, unwrapped over its finite points (NaN where H is undefined)."""
    out = np.full(h.shape, np.nan)
    ok = np.isfinite(h)
    out[ok] = np.degrees(np.unwrap(np.angle(h[ok])))
    return out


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
    nrms = {k: _nrms_pct(traces[k]["desired_m_s2"], traces[k]["acc_m_s2"]) for k in kinds}
    axes[0].plot(t, first["desired_m_s2"] / G, color=COLORS["desired"], lw=0.8, label="desired")
    for k in kinds:
        axes[0].plot(t, traces[k]["acc_m_s2"] / G, lw=0.6, color=COLORS.get(k),
                     label=f"measured, {controller_name(k)}", alpha=0.8)
    axes[0].set_ylabel("table acceleration [g]")
    axes[0].legend(loc="upper right", fontsize=8, ncol=len(kinds) + 1)
    axes[0].set_title(f"{title}\nNRMS " + ", ".join(f"{controller_name(k)} {nrms[k]:.2f} %" for k in kinds))
    # One error scale for every controller, so the panels compare at a glance.
    lim = max(np.max(np.abs(traces[k]["desired_m_s2"] - traces[k]["acc_m_s2"])) for k in kinds) / G
    for ax, k in zip(axes[1:], kinds):
        tr = traces[k]
        ax.plot(t, (tr["desired_m_s2"] - tr["acc_m_s2"]) / G, lw=0.6, color=COLORS.get(k))
        ax.set_ylabel(f"tracking error [g]\n{controller_name(k)}")
        ax.set_ylim(-1.05 * lim, 1.05 * lim)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def spectra(traces: Mapping[str, Mapping[str, np.ndarray]], dt_s: float, title: str, path: Path,
            f_max_hz: float = 30.0) -> Path:
    """Figure 7 style: PSD of desired and achieved acceleration, the transfer function
    achieved/desired (magnitude, unwrapped phase) and, beside it, its coherence."""
    from controller.metrics import transfer_function

    fig, ((a_mag, a_coh), (a_ph, a_psd)) = plt.subplots(2, 2, figsize=(12, 7.5), sharex=True)
    first = traces[next(iter(traces))]
    nper = min(4096, first["desired_m_s2"].size)
    f, p_des = signal.welch(first["desired_m_s2"] / G, fs=1.0 / dt_s, nperseg=nper)
    band = f <= f_max_hz
    a_psd.semilogy(f[band], p_des[band], color=COLORS["desired"], label="desired")
    nrms = []
    for k, tr in traces.items():
        name = controller_name(k)
        nrms.append(f"{name} {_nrms_pct(tr['desired_m_s2'], tr['acc_m_s2']):.2f} %")
        _, p = signal.welch(tr["acc_m_s2"] / G, fs=1.0 / dt_s, nperseg=nper)
        a_psd.semilogy(f[band], p[band], color=COLORS.get(k), lw=0.9, label=f"measured, {name}")
        f_tf, h, coh = transfer_function(tr["desired_m_s2"], tr["acc_m_s2"], dt_s)
        fb = f_tf <= f_max_hz
        a_mag.plot(f_tf[fb], np.abs(h[fb]), color=COLORS.get(k), lw=0.9, label=name)
        a_ph.plot(f_tf[fb], _unwrapped_phase_deg(h[fb]), color=COLORS.get(k), lw=0.9, label=name)
        a_coh.plot(f_tf[fb], coh[fb], color=COLORS.get(k), lw=0.9, label=name)
    fig.suptitle(f"{title}; NRMS " + ", ".join(nrms))
    a_mag.axhline(1.0, color="0.6", lw=0.6)
    a_mag.set_ylabel("transfer function magnitude |H|,\nmeasured / desired [1]")
    a_mag.set_ylim(bottom=0)
    a_mag.legend(fontsize=8)
    a_ph.axhline(0.0, color="0.6", lw=0.6)
    a_ph.set_ylabel("transfer function phase,\nunwrapped [deg]")
    a_coh.set_ylabel("coherence, measured vs desired [1]")
    a_coh.set_ylim(0, 1.05)
    a_psd.set_ylabel("acceleration PSD [g$^2$/Hz]")
    a_psd.legend(fontsize=8)
    for ax in (a_ph, a_psd):
        ax.set_xlabel("frequency [Hz]")
    return _save(fig, path)


def adaptive_gains(trace: Mapping[str, np.ndarray], title: str, path: Path) -> Path:
    """Figures 8-9 style: K_p (displacement, velocity) and K_u histories."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    t = trace["t_s"]
    for ax, key in zip(axes, GAIN_NAMES):
        ax.plot(t, trace[key], lw=0.9)
        ax.set_ylabel(GAIN_NAMES[key].replace(", ", ",\n", 1), fontsize=8)
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def adaptive_gains_compare(traces: Mapping[str, Mapping[str, np.ndarray]], title: str, path: Path) -> Path:
    """Adaptive-gain histories of several controllers on one set of axes per gain."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
    for k, tr in traces.items():
        for ax, key in zip(axes, GAIN_NAMES):
            ax.plot(tr["t_s"], tr[key], lw=0.9, color=COLORS.get(k), label=controller_name(k))
    for ax, key in zip(axes, GAIN_NAMES):
        ax.set_ylabel(GAIN_NAMES[key].replace(", ", ",\n", 1), fontsize=8)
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
        nrms = _nrms_pct(tr["desired_m_s2"], tr["acc_m_s2"])
        ax.plot(t, 100.0 * r, color=COLORS.get(k), lw=1.0, label=f"{controller_name(k)} (NRMS {nrms:.2f} %)")
        if convergence_s and np.isfinite(convergence_s.get(k, np.nan)):
            ax.axvline(convergence_s[k], color=COLORS.get(k), ls="--", lw=0.8)
    ax.set_ylabel("windowed RMS tracking error /\nRMS desired acceleration [%]")
    ax.set_xlabel("start of the 2 s window [s]")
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
        ax.plot(np.array(masses) / 1000, med, "o-", color=COLORS[k], label=controller_name(k))
    pm = [m for m in masses if m in paper]
    ax.plot(np.array(pm) / 1000, [paper[m]["median"][0] for m in pm], "s--", color=COLORS["tvc-paper"],
            alpha=0.5, label="paper TVC")
    ax.plot(np.array(pm) / 1000, [paper[m]["median"][1] for m in pm], "s--", color=COLORS["mrac+tvc"],
            alpha=0.5, label="paper MRAC+TVC")
    ax.set_xlabel("specimen mass [t]")
    ax.set_ylabel("median time-domain NRMS\ntracking error [%]")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title("Median NRMS tracking error over 10 motions (Table 3)")
    return _save(fig, path)


def run_overview(t_s: np.ndarray, desired_m_s2: np.ndarray, acc_m_s2: np.ndarray, disp_m: np.ndarray,
                 valve_cmd_v: np.ndarray, title: str, path: Path,
                 gains: Mapping[str, np.ndarray] | None = None, *, stroke_m: float | None = None,
                 command_limit_v: float | None = None) -> Path:
    """One run at a glance: acceleration, error, displacement against the stroke limit, valve
    command against the command limit (and the adaptive gains); the NRMS in the title."""
    n = 5 if gains else 4
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.1 * n), sharex=True)
    axes[0].plot(t_s, desired_m_s2 / G, color=COLORS["desired"], lw=0.8, label="desired")
    axes[0].plot(t_s, acc_m_s2 / G, color="tab:blue", lw=0.6, label="measured")
    axes[0].set_ylabel("table\nacceleration [g]")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[0].set_title(f"{title}; NRMS {_nrms_pct(desired_m_s2, acc_m_s2):.2f} %")
    axes[1].plot(t_s, (desired_m_s2 - acc_m_s2) / G, color="tab:red", lw=0.6)
    axes[1].set_ylabel("tracking error,\ndesired − measured [g]")
    axes[2].plot(t_s, 1000 * disp_m, lw=0.8, label="measured")
    _limit_lines(axes[2], None if stroke_m is None else 1000 * stroke_m, "± stroke limit")
    axes[2].set_ylabel("table\ndisplacement [mm]")
    axes[3].plot(t_s, valve_cmd_v, lw=0.6, label="command")
    _limit_lines(axes[3], command_limit_v, "± command limit")
    axes[3].set_ylabel("valve\ncommand [V]")
    for ax in axes[2:4]:
        if len(ax.get_legend_handles_labels()[0]) > 1:
            ax.legend(fontsize=8, loc="upper right")
    if gains:
        for name, v in gains.items():
            start = v[0] if v.size and v[0] else 1.0
            axes[4].plot(t_s, v / start, lw=0.9, label=GAIN_NAMES.get(name, name).split(" [")[0])
        axes[4].set_ylabel("adaptive gain /\nstart value [1]")
        axes[4].legend(fontsize=7)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)
