"""Plots of finetuning runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from arli import checkpoint


def style(ax, xlabel: str, ylabel: str, title: str | None = None) -> None:
    """The house look of a success plot: labels, optional title, light grid, small legend, and the
    y axis spanning the rates 0 to 1."""
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def save(fig, path: Path) -> None:
    """Lay out, write a PNG (creating its folder) and close the figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_runs(run_dirs: list[Path], out: Path) -> None:
    """Mean eval success vs environment steps for each run directory (one line each, ± stderr band)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for d in run_dirs:
        recs = checkpoint.read_jsonl(d / "metrics.jsonl")
        if not recs:
            raise FileNotFoundError(f"{d} has no metrics.jsonl records to plot")
        x = np.array([r["env_steps_mean"] for r in recs])
        y = np.array([r["eval/success"] for r in recs], float)  # [points, seeds]
        m = y.mean(1)
        se = y.std(1, ddof=1) / np.sqrt(y.shape[1]) if y.shape[1] > 1 else np.zeros_like(m)
        ax.plot(x, m, label=d.name)
        ax.fill_between(x, m - se, m + se, alpha=0.2)
    style(ax, "environment steps", "success rate")
    save(fig, out)
