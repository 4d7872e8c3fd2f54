"""Plot helpers shared by the experiments (matplotlib, Agg, no pyplot state).

Each draws one kind of panel the paper uses: learning curves with a band over seeds, box plots,
histograms and kernel density estimates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.experiments.measure import seed_band, smooth


def figure(panels: int, width: float = 6.0, height: float = 4.0):
    """A figure with ``panels`` axes side by side (no global pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * panels, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, list(np.atleast_1d(fig.subplots(1, panels, squeeze=False).ravel()))


def save(fig, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path.name


def seed_mean_line(ax, runs: list[list[dict]], key: str, style: str, color: str, label: str) -> None:
    """One line: the mean over training runs (their episode rows, one list per seed) of metric ``key``."""
    per_seed = np.array([[r[key] for r in rows] for rows in runs], dtype=float)
    ax.plot(np.arange(1, per_seed.shape[1] + 1), per_seed.mean(axis=0), style, color=color, label=label)


def training_axes(axes, ylabels: tuple[str, ...], title: str) -> None:
    """Label panels of training curves (x: the training episode), with a grid and a legend; title the first."""
    for ax, label in zip(axes, ylabels, strict=True):
        ax.set(xlabel="training episode", ylabel=label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    axes[0].set_title(title)


def curves(ax, series: dict[str, list[np.ndarray]], window: int, ylabel: str, xlabel: str = "episode") -> None:
    """One line per label: the mean over seeds of a trailing mean, the seeds' range shaded."""
    for j, (label, per_seed) in enumerate(series.items()):
        mean, lo, hi = seed_band([smooth(c, window) for c in per_seed])
        x = np.arange(1, len(mean) + 1)
        ax.plot(x, mean, color=f"C{j}", label=label, linewidth=1.6)
        if len(per_seed) > 1:
            ax.fill_between(x, lo, hi, color=f"C{j}", alpha=0.2, linewidth=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def boxes(ax, groups: dict[str, np.ndarray], ylabel: str, xlabel: str) -> None:
    ax.boxplot([np.asarray(v, float) for v in groups.values()], tick_labels=list(groups))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, axis="y")


def histograms(ax, groups: dict[str, np.ndarray], xlabel: str, bins: np.ndarray) -> None:
    for j, (label, values) in enumerate(groups.items()):
        ax.hist(np.asarray(values, float), bins=bins, alpha=0.45, color=f"C{j}", label=label, density=True)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


def kdes(ax, groups: dict[str, np.ndarray], xlabel: str) -> None:
    """Kernel density estimates (a histogram line where the values do not vary)."""
    from scipy.stats import gaussian_kde

    values = [np.asarray(v, float) for v in groups.values() if len(v)]
    if not values:
        return
    lo = min(v.min() for v in values)
    hi = max(v.max() for v in values)
    grid = np.linspace(lo - 0.1 * (hi - lo + 1), hi + 0.1 * (hi - lo + 1), 200)
    for j, (label, v) in enumerate(groups.items()):
        v = np.asarray(v, float)
        if len(v) > 1 and v.std() > 0:
            ax.plot(grid, gaussian_kde(v)(grid), color=f"C{j}", label=label)
        elif len(v):
            ax.axvline(v[0], color=f"C{j}", label=f"{label} (all {v[0]:.0f})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
