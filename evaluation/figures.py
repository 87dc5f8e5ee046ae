"""Figures of an evaluation (PNG, matplotlib's headless Agg backend).

- ``plot_paths``: every policy's boat paths on one scenario, one panel per policy (the paper's Fig. 15), over
  the lake's uncertainty at the end of that policy's mission (land grey), with a legend for the boats'
  colours and the start / end markers and one colour bar for the uncertainty.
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
from matplotlib import patheffects
from matplotlib.colors import ListedColormap
from matplotlib.lines import Line2D

LAKE_COLOURS = ListedColormap(["#9a9a9a", "#eef4fa"])  # land, water (a panel without an uncertainty map)
UNCERTAINTY_COLOURS = "viridis"  # as the viewer draws the uncertainty map
LAND_COLOUR = "#8c8c8c"
HALO = [patheffects.withStroke(linewidth=2.4, foreground="white", alpha=0.6)]  # a path stands out on any colour


def plot_paths(nav: np.ndarray, paths: dict[str, np.ndarray], path: str | Path, title: str = "",
               uncertainty: dict[str, np.ndarray] | None = None) -> Path:
    """``paths``: policy -> positions ``(T + 1, n_agents, 2)`` (row, col) of one mission; ``uncertainty``:
    policy -> the lake's uncertainty ``(H, W)`` at the end of that mission, drawn under its paths (a panel
    without one shows land and water only). Writes ``path``; returns it."""
    uncertainty = uncertainty or {}
    n = max(1, len(paths))
    cols = min(3, n)
    rows = math.ceil(n / cols)
    height, width = nav.shape
    size = (3.2 * cols * width / height + 1.2, 3.4 * rows + 0.6)
    fig, axes = plt.subplots(rows, cols, figsize=size, squeeze=False)
    colours = plt.get_cmap("tab10")
    maps = [np.asarray(m, dtype=float) for m in uncertainty.values()]
    high = max([1.0] + [float(np.nanmax(m)) for m in maps if m.size])  # the prior variance is 1
    cmap = plt.get_cmap(UNCERTAINTY_COLOURS).with_extremes(bad=LAND_COLOUR)
    image = None
    n_boats = 0
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, (policy, positions) in zip(axes.ravel(), paths.items(), strict=False):
        positions = np.asarray(positions, dtype=float)
        if policy in uncertainty:
            shown = np.ma.masked_where(nav == 0, np.asarray(uncertainty[policy], dtype=float))
            image = ax.imshow(shown, cmap=cmap, vmin=0.0, vmax=high, origin="upper", interpolation="nearest")
        else:
            ax.imshow(nav, cmap=LAKE_COLOURS, vmin=0, vmax=1, origin="upper", interpolation="nearest")
        n_boats = max(n_boats, positions.shape[1])
        for boat in range(positions.shape[1]):
            # through the centres of the cells the boat sampled, floor(row, col), as the viewer draws it
            track = np.floor(positions[:, boat])
            colour = colours(boat % 10)
            ax.plot(track[:, 1], track[:, 0], "-", color=colour, lw=1.3, path_effects=HALO)
            ax.plot(track[0, 1], track[0, 0], "o", color=colour, ms=6, mec="white", mew=1.0)
            ax.plot(track[-1, 1], track[-1, 0], "X", color=colour, ms=7, mec="white", mew=0.8)
        ax.set_title(policy, fontsize=10)
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Line2D([], [], color=colours(b % 10), lw=2, label=f"boat {b}") for b in range(n_boats)]
    handles += [Line2D([], [], ls="", marker="o", color="0.2", mec="white", ms=6, label="start"),
                Line2D([], [], ls="", marker="X", color="0.2", mec="white", ms=7, label="end")]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    legend_rows = math.ceil(len(handles) / 6)
    bottom = (0.05 + 0.03 * legend_rows) * 3.4 / size[1]
    if image is not None:
        fig.tight_layout(rect=(0, bottom, 0.9, 1))
        bar = fig.colorbar(image, ax=axes.ravel().tolist(), fraction=0.04, pad=0.02)
        bar.set_label("uncertainty at the mission's end (posterior variance; land grey)", fontsize=8)
        bar.ax.tick_params(labelsize=7)
    else:
        fig.tight_layout(rect=(0, bottom, 1, 1))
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
