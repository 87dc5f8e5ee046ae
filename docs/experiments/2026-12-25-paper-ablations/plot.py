"""Draws curves.png of this page from the runs' curve.csv files (the CSVs beside this script).

    python docs/experiments/2026-12-25-paper-ablations/plot.py
"""

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

HERE = Path(__file__).parent
ARMS = {"default": ("decoupled reward, noisy layers (defaults)", "tab:blue"),
        "coupled": ("coupled reward", "tab:orange"),
        "epsilon": ("epsilon-greedy (no noisy layers)", "tab:green")}
LINES = {"greedy": ("tab:red", "--"), "lawnmower": ("tab:olive", ":"), "sa": ("tab:cyan", "--"),
         "floor": ("black", "-")}


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharey="row")
for r, missions in enumerate(("default", "validation")):
    suffix = "" if missions == "default" else "-validation"
    for c, x in enumerate(("minute", "updates")):
        ax = axes[r][c]
        for arm, (label, colour) in ARMS.items():
            data = [d for d in rows(HERE / f"{arm}{suffix}.csv") if d["minute"]]
            xs = [float(d[x]) for d in data]
            mean = [float(d["uncertainty_mean"]) for d in data]
            std = [float(d["uncertainty_std"]) for d in data]
            ax.plot(xs, mean, "o-", color=colour, label=label)
            low = [m - s for m, s in zip(mean, std, strict=True)]
            high = [m + s for m, s in zip(mean, std, strict=True)]
            ax.fill_between(xs, low, high, color=colour, alpha=0.15)
        for d in rows(HERE / f"default{suffix}.csv"):
            if d["policy"] in LINES:
                colour, style = LINES[d["policy"]]
                ax.axhline(float(d["uncertainty_mean"]), color=colour, ls=style, lw=1, label=d["policy"])
        ax.set_xlabel("minutes of training" if x == "minute" else "learner updates")
        ax.set_ylabel(f"U(t=T), {missions} missions")
        ax.grid(alpha=0.3)
axes[0][0].legend(fontsize=8)
fig.suptitle("The paper's ablations on lakefleet's stack, legacy model, 20 minutes each (kept policies, greedy play)")
fig.tight_layout()
fig.savefig(HERE / "curves.png", dpi=110)
