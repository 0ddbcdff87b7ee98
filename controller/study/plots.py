"""Summary figures of a sweep: error against each parameter, the worst cases, distributions.

Plotting only: every number comes from the results rows.  Colours per controller are those of
the campaign figures (controller.figures.COLORS); methods other than ``paper`` get markers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from controller.figures import COLORS, _save, plt

MARKERS = ("o", "s", "^", "D", "v", "P")
WORST_N = 15


def _groups(rows: list[dict]) -> list[tuple[str, str]]:
    return sorted({(r["controller"], r["method"]) for r in rows},
                  key=lambda g: (list(COLORS).index(g[0]) if g[0] in COLORS else 99, g))


def _ok(rows: list[dict], metric: str) -> list[dict]:
    return [r for r in rows if r["status"] == "ok" and np.isfinite(r[metric])]


def _y_scale(ax, values) -> None:
    """Log scale where the values span more than two decades (an unstable case beside stable
    ones would otherwise flatten every stable case onto the axis)."""
    v = np.asarray([x for x in values if x > 0])
    if v.size and v.max() > 100.0 * v.min():
        ax.set_yscale("log")


def error_vs_parameters(rows: list[dict], study, path: Path) -> Path:
    """One panel per varied parameter: the primary metric of every case against its value."""
    metric = study.primary
    keys = [p.key for p in study.parameters] or ["sample"]
    ok = _ok(rows, metric)
    ncol = min(3, len(keys))
    nrow = math.ceil(len(keys) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    methods = sorted({r["method"] for r in ok})
    for ax, key in zip(axes.flat, keys):
        for kind, method in _groups(ok):
            sel = [r for r in ok if r["controller"] == kind and r["method"] == method]
            ax.scatter([r[key] for r in sel], [r[metric] for r in sel], s=12, alpha=0.7,
                       color=COLORS.get(kind), marker=MARKERS[methods.index(method) % len(MARKERS)],
                       label=kind if len(methods) == 1 else f"{kind}/{method}")
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        _y_scale(ax, [r[metric] for r in ok])
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(keys):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(f"{study.name}: {metric} against each varied parameter")
    return _save(fig, path)


def worst_cases(rows: list[dict], study, path: Path, n: int = WORST_N) -> Path:
    """The n cases with the largest primary metric, labelled with their plant values."""
    metric = study.primary
    worst = sorted(_ok(rows, metric), key=lambda r: r[metric], reverse=True)[:n]
    fig, ax = plt.subplots(figsize=(11, 0.42 * len(worst) + 1.2))
    y = np.arange(len(worst))[::-1]
    vals = [r[metric] for r in worst]
    ax.barh(y, vals, color=[COLORS.get(r["controller"], "0.5") for r in worst])
    ax.set_yticks(y, [f"#{int(r['case'])} {r['controller']}/{r['method']}, {r['motion']}" for r in worst], fontsize=7)
    for yi, r in zip(y, worst):  # the plant of each case, written beside its bar
        plant = ", ".join(f"{p.key.split('.')[-1]}={r[p.key]:.3g}" for p in study.parameters)
        ax.text(r[metric], yi, f"  {r[metric]:.3g}  {plant}", va="center", fontsize=7)
    ax.set_xlim(0, 2.2 * max(vals))
    ax.set_xlabel(metric)
    ax.set_title(f"{study.name}: the {len(worst)} worst cases")
    ax.grid(axis="x", alpha=0.3)
    return _save(fig, path)


def distributions(rows: list[dict], study, path: Path) -> Path:
    """Box plot of the primary metric per controller and method, every case as a dot."""
    metric = study.primary
    ok = _ok(rows, metric)
    groups = _groups(ok)
    data = [[r[metric] for r in ok if (r["controller"], r["method"]) == g] for g in groups]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.6 * len(groups)), 4.0))
    ax.boxplot(data, showfliers=False)
    rng = np.random.default_rng(0)  # jitter only, so dots do not hide each other
    for i, (vals, g) in enumerate(zip(data, groups), 1):
        ax.scatter(i + rng.uniform(-0.15, 0.15, len(vals)), vals, s=8, alpha=0.6, color=COLORS.get(g[0]))
    ax.set_xticks(range(1, len(groups) + 1), [f"{k}\n{m}" for k, m in groups], fontsize=8)
    ax.set_ylabel(metric)
    _y_scale(ax, [r[metric] for r in ok])
    ax.set_title(f"{study.name}: {metric} over {len({r['sample'] for r in ok})} plants "
                 f"x {len({r['motion'] for r in ok})} motions")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def all_figures(rows: list[dict], study, out: Path) -> list[Path]:
    from controller.study.sweep import FIGURES
    return [error_vs_parameters(rows, study, out / FIGURES[0]), worst_cases(rows, study, out / FIGURES[1]),
            distributions(rows, study, out / FIGURES[2])]
