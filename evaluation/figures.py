"""Figures of an evaluation (PNG, matplotlib's headless Agg backend).

- ``plot_paths``: every policy's boat paths on one scenario, one panel per policy (the paper's Fig. 15).
- ``plot_curves``: mean uncertainty and RMSE against step for every policy, mean over the scenarios with a
  band of one standard deviation either side (Fig. 16; RMSE on a log axis).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # the backend is chosen first (ruff allows matplotlib.use before imports)
import numpy as np
from matplotlib.colors import ListedColormap

LAKE_COLOURS = ListedColormap(["#9a9a9a", "#eef4fa"])  # land, water


def plot_paths(nav: np.ndarray, paths: dict[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """``paths``: policy -> positions ``(T + 1, n_agents, 2)`` (row, col) of one mission."""
    n = max(1, len(paths))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    height, width = nav.shape
    size = (3.2 * cols * width / height + 0.5, 3.4 * rows)
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, (policy, positions) in zip(axes.ravel(), paths.items(), strict=False):
        ax.imshow(nav, cmap=LAKE_COLOURS, vmin=0, vmax=1, origin="upper", interpolation="nearest")
        for boat in range(positions.shape[1]):
            track = positions[:, boat]
            colour = colours(boat % 10)
            ax.plot(track[:, 1], track[:, 0], "-", color=colour, lw=1.2, label=f"boat {boat + 1}")
            ax.plot(track[0, 1], track[0, 0], "o", color=colour, ms=4)
            ax.plot(track[-1, 1], track[-1, 0], "x", color=colour, ms=5)
        ax.set_title(policy, fontsize=10)
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_curves(curves: dict[str, dict[str, np.ndarray]], path: str | Path, title: str = "") -> Path:
    """``curves``: policy -> {"uncertainty": (n_missions, T + 1), "rmse": (n_missions, T + 1)} by step."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    colours = plt.get_cmap("tab10")
    for k, (policy, series) in enumerate(curves.items()):
        colour = colours(k % 10)
        for ax, key in ((top, "uncertainty"), (bottom, "rmse")):
            values = np.asarray(series[key], dtype=float)
            steps = np.arange(values.shape[1])
            mean, std = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            ax.plot(steps, mean, color=colour, lw=1.5, label=policy)
            low = mean - std if key == "uncertainty" else np.maximum(mean - std, mean * 0.1)
            ax.fill_between(steps, low, mean + std, color=colour, alpha=0.2, lw=0)
    top.set_ylabel("mean uncertainty")
    bottom.set_ylabel("RMSE")
    bottom.set_yscale("log")
    bottom.set_xlabel("step")
    top.legend(fontsize=8)
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    if title:
        top.set_title(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
