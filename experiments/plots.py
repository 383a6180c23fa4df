"""Learning-curve figures from a run's curves.csv (matplotlib, headless)."""

from __future__ import annotations

import csv

import numpy as np


def read_curves(path: str) -> dict[str, np.ndarray]:
    """Columns of curves.csv as arrays of shape (seeds, evaluations); missing values are NaN."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    seeds = sorted({int(r["seed"]) for r in rows})
    out = {}
    for key in rows[0]:
        per = []
        for s in seeds:
            vals = [r[key] for r in rows if int(r["seed"]) == s]
            per.append([float(v) if v not in ("", None) else np.nan for v in vals])
        out[key] = np.array(per)
    return out


def band(ax, x, y, label=None, color=None):
    """Mean over seeds with a min-max band; x, y of shape (seeds, K); NaN columns are skipped."""
    keep = ~np.all(np.isnan(y), axis=0)
    x, y = x[:, keep], y[:, keep]
    mean = np.nanmean(y, axis=0)
    line = ax.plot(x[0], mean, label=label, color=color)[0]
    if y.shape[0] > 1:
        ax.fill_between(x[0], np.nanmin(y, axis=0), np.nanmax(y, axis=0), alpha=0.2, color=line.get_color())
    return line


def plot_run(csv_path: str, png_path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = read_curves(csv_path)
    x = c["env_steps"]
    panels = [
        ("eval_return_mean", "evaluation return"),
        ("eval_violation_rate", "evaluation violation rate"),
        ("train_violation_rate", "training violation rate"),
        ("eval_goal_reach_rate", "goal reach rate"),
    ]
    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    for ax, (key, label) in zip(axes, panels):
        if np.all(np.isnan(c[key])):
            ax.text(0.5, 0.5, "n/a", ha="center", transform=ax.transAxes)
        else:
            band(ax, x, c[key])
        ax.set_xlabel("env steps per seed")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title} ({x.shape[0]} seeds: mean, min-max band)")
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)
