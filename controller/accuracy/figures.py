"""PNG figures of identification, compensation, iteration and the ablation (plotting only)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

METHOD_COLORS = {"paper": "tab:blue", "comp": "tab:green", "iter": "tab:red"}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def frequency_response(responses: Mapping[str, object], title: str, path: Path,
                       f_range_hz: tuple[float, float] = (0.05, 50.0)) -> Path:
    """|H|, unwrapped phase and coherence of one or more FrequencyResponse objects."""
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for label, frf in responses.items():
        sel = (frf.f_hz >= f_range_hz[0]) & (frf.f_hz <= f_range_hz[1])
        f = frf.f_hz[sel]
        ax[0].semilogx(f, np.abs(frf.h[sel]), lw=0.9, label=label)
        ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(frf.h[sel]))), lw=0.9, label=label)
        ax[2].semilogx(f, frf.coherence[sel], lw=0.9, label=label)
    ax[0].axhline(1.0, color="0.6", lw=0.6)
    ax[0].set_ylabel("|H| (measured / drive)")
    ax[1].set_ylabel("phase [deg], unwrapped")
    ax[2].set_ylabel("coherence")
    ax[2].set_ylim(0, 1.05)
    ax[2].set_xlabel("frequency [Hz]")
    ax[0].legend(fontsize=8)
    ax[0].set_title(title)
    for a in ax:
        a.grid(True, which="both", lw=0.3)
    return _save(fig, path)


def error_vs_iteration(rows: Sequence[dict], path: Path, title: str = "drive iteration, mrac+tvc") -> Path:
    """NRMS after each iteration: every case thin, the median per mass thick."""
    fig, ax = plt.subplots(figsize=(8, 5))
    masses = sorted({r["mass_kg"] for r in rows})
    cmap = plt.get_cmap("viridis")
    for i, m in enumerate(masses):
        color = cmap(i / max(1, len(masses) - 1))
        its = [r["iteration_nrms_pct"] for r in rows if r["mass_kg"] == m]
        for it in its:
            ax.plot(range(len(it)), it, color=color, lw=0.5, alpha=0.4)
        n = min(len(it) for it in its)
        ax.plot(range(n), [np.median([it[k] for it in its]) for k in range(n)], color=color, lw=2.2,
                marker="o", label=f"{m:.0f} kg, median")
    ax.axhline(0.8, color="k", ls="--", lw=0.8, label="0.8 % (median target)")
    return _finish_log(fig, ax, "iteration", title, path)


def _finish_log(fig, ax, xlabel: str, title: str, path: Path) -> Path:
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("time-domain NRMS [%]")
    ax.set_title(title)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def error_by_mass(rows_by_method: Mapping[str, Sequence[dict]], path: Path,
                  title: str = "mrac+tvc: error by specimen mass and method") -> Path:
    """Median (line) and every case (dots) of the NRMS per mass, one colour per method."""
    fig, ax = plt.subplots(figsize=(8, 5))
    for method, rows in rows_by_method.items():
        masses = sorted({r["mass_kg"] for r in rows})
        color = METHOD_COLORS.get(method)
        for m in masses:
            v = [r["nrms_time_pct"] for r in rows if r["mass_kg"] == m]
            ax.scatter([m / 1000.0] * len(v), v, s=8, color=color, alpha=0.5)
        ax.plot([m / 1000.0 for m in masses],
                [np.median([r["nrms_time_pct"] for r in rows if r["mass_kg"] == m]) for m in masses],
                color=color, lw=2, marker="o", label=f"{method} (median)")
    return _finish_log(fig, ax, "specimen mass [t]", title, path)


def ablation(medians: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path) -> Path:
    """Median NRMS per plant variant (x), one line per controller and mass."""
    fig, ax = plt.subplots(figsize=(10, 5))
    variants = list(medians)
    for kind in sorted({k for v in medians.values() for k in v}):
        for m in sorted({m for v in medians.values() for m in v.get(kind, {})}, key=float):
            ax.plot(range(len(variants)), [medians[v].get(kind, {}).get(m, np.nan) for v in variants],
                    marker="o", lw=1.2, label=f"{kind}, {m} kg")
    ax.set_xticks(range(len(variants)), variants, rotation=20, ha="right")
    ax.set_ylabel("median time-domain NRMS [%]")
    ax.set_title("ablation: median over the motions, per plant variant (cumulative left to right from "
                 "no-delay-ideal)", fontsize=9)
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def damage(rows: Sequence[dict], trace: Mapping[str, object] | None, path: Path) -> Path:
    """The damage case: NRMS per record of the fixed inverse and the specimen-tracking
    feedforward, undamaged and damaged (top); one record's tracking error and specimen
    estimate through the damage (bottom, from ``trace``: t_s, desired, the two accelerations,
    the estimate's retune log and the damage time)."""
    fig, ax = plt.subplots(2, 1, figsize=(10, 8))
    recs = sorted({r["record"] for r in rows}, key=lambda r: [x["record"] for x in rows].index(r))
    cases = [(False, False, "fixed inverse, undamaged", "tab:green", 0.35),
             (False, True, "fixed inverse, damaged", "tab:green", 1.0),
             (True, False, "tracking, undamaged", "tab:purple", 0.35),
             (True, True, "tracking, damaged", "tab:purple", 1.0)]
    width = 0.2
    for i, (adaptive, dmg, label, color, alpha) in enumerate(cases):
        vals = [next((r["nrms_time_pct"] for r in rows if r["record"] == rec
                      and bool(r.get("adaptive")) == adaptive and bool(r.get("damage")) == dmg), np.nan)
                for rec in recs]
        ax[0].bar(np.arange(len(recs)) + (i - 1.5) * width, vals, width, color=color, alpha=alpha, label=label)
    ax[0].set_xticks(range(len(recs)), recs, rotation=20, ha="right")
    ax[0].set_ylabel("time-domain NRMS [%]")
    ax[0].set_title("specimen stiffness -40 % halfway through the record, 7.5 t, single pass (comp)")
    ax[0].grid(True, axis="y", lw=0.3)
    ax[0].legend(fontsize=8, ncol=2)
    if trace is not None:
        t = np.asarray(trace["t_s"])
        win = 250

        def rolling_rms(x):
            return np.sqrt(np.convolve(np.asarray(x) ** 2, np.ones(win) / win, mode="same"))

        d = np.asarray(trace["desired_m_s2"])
        for key, label, color in (("fixed_m_s2", "fixed inverse", "tab:green"),
                                  ("tracking_m_s2", "specimen tracking", "tab:purple")):
            ax[1].plot(t, rolling_rms(d - np.asarray(trace[key])), color=color, lw=1.0, label=f"{label}: error")
        ax[1].axvline(trace["damage_s"], color="k", ls="--", lw=0.8, label="damage")
        ax[1].set_xlabel("time [s]")
        ax[1].set_ylabel("error, 0.25 s moving RMS [m/s²]")
        ax[1].set_title(f"{trace['record']}: tracking error, and the specimen frequency the estimator follows")
        ax[1].grid(True, lw=0.3)
        tw = ax[1].twinx()
        log = np.asarray(trace["theta_log"], dtype=float).reshape(-1, 3)
        f_est = np.sqrt(log[:, 2]) / (2.0 * np.pi)
        tw.step(np.concatenate([[0.0], log[:, 0], [t[-1]]]),
                np.concatenate([[trace["f0_hz"]], f_est, [f_est[-1] if f_est.size else trace["f0_hz"]]]),
                where="post", color="tab:orange", lw=1.2, label="specimen frequency used [Hz]")
        tw.set_ylabel("specimen frequency used [Hz]", color="tab:orange")
        h1, l1 = ax[1].get_legend_handles_labels()
        h2, l2 = tw.get_legend_handles_labels()
        ax[1].legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
    return _save(fig, path)
