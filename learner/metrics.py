"""What the learner records: one CSV row per finished episode, the beta schedule, the learning-curve plot."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from common.config import TrainConfig

METRIC_COLUMNS = ("episode", "reward", "length", "final_uncertainty", "final_water_uncertainty", "collisions",
                  "distance", "env_steps", "updates", "wall_seconds", "weights_version", "loss", "mean_q")


def beta_at(progress: float, config: TrainConfig) -> float:
    """Importance-weight exponent, annealed linearly over the run (0.6 -> 1.0)."""
    p = min(max(progress, 0.0), 1.0)
    return config.replay.beta_start + p * (config.replay.beta_end - config.replay.beta_start)


class MetricsWriter:
    """Appends one CSV row per episode (flushed, so a crash loses at most the row being written)."""

    def __init__(self, path: Path, columns: tuple[str, ...] = METRIC_COLUMNS) -> None:
        self.columns = columns
        new = not path.exists()
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore")
        if new:
            self._writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def plot_curves(metrics_csv: Path, png: Path, x: str = "episode") -> None:
    """Reward and final uncertainty against episodes (raw and a moving mean)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(metrics_csv.open()))
    if not rows:
        return
    xs = np.array([float(r[x]) for r in rows])
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, key, label in ((axes[0], "reward", "episode reward (AER)"),
                           (axes[1], "final_uncertainty", "final mean uncertainty")):
        ys = np.array([float(r[key]) for r in rows])
        ax.plot(xs, ys, alpha=0.3, lw=0.8)
        window = max(1, len(ys) // 20)
        if len(ys) >= window:
            smooth = np.convolve(ys, np.ones(window) / window, mode="valid")
            ax.plot(xs[window - 1:], smooth, lw=2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel(x.replace("_", " "))
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def read_series(metrics_csv: Path, key: str = "final_uncertainty") -> tuple[np.ndarray, np.ndarray]:
    """``(wall_seconds, key)`` of every episode in a run's metrics.csv; ``ValueError`` naming the file and the
    column when one is missing or a value is not a number."""
    with metrics_csv.open(newline="") as f:
        reader = csv.DictReader(f)
        for column in ("wall_seconds", key):
            if column not in (reader.fieldnames or []):
                raise ValueError(f"{metrics_csv}: no {column!r} column (has {', '.join(reader.fieldnames or [])})")
        rows = list(reader)
    try:
        return (np.array([float(r["wall_seconds"]) for r in rows]), np.array([float(r[key]) for r in rows]))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{metrics_csv}: a {key!r} or 'wall_seconds' value is not a number ({err})") from None


def windowed(t: np.ndarray, y: np.ndarray, window_s: float = 300.0) -> list[dict[str, float]]:
    """Mean of ``y`` over the episodes that ended (at ``t`` seconds from the run's start) in each ``window_s``
    of wall-clock time: ``[{"start_s", "end_s", "episodes", "mean"}]``, empty windows left out."""
    out = []
    for k in range(int(t.max() // window_s) + 1 if t.size else 0):
        inside = (t >= k * window_s) & (t < (k + 1) * window_s)
        if inside.any():
            out.append({"start_s": k * window_s, "end_s": (k + 1) * window_s, "episodes": int(inside.sum()),
                        "mean": float(y[inside].mean())})
    return out


def plot_comparison(series: dict[str, tuple[np.ndarray, np.ndarray]], png: Path, key: str = "final_uncertainty",
                    window_s: float = 300.0) -> None:
    """``key`` of the runs' episodes against wall-clock time, one colour per run: every episode (faint) and
    the mean over each ``window_s`` (bold, at the window's middle). ``series``: label -> ``read_series``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for k, (label, (t, y)) in enumerate(series.items()):
        colour = f"C{k}"
        ax.plot(t / 60.0, y, ".", ms=1.5, alpha=0.15, color=colour)
        means = windowed(t, y, window_s)
        ax.plot([(w["start_s"] + w["end_s"]) / 120.0 for w in means], [w["mean"] for w in means], "-o",
                lw=2, color=colour, label=f"{label} ({len(t):,} episode{'' if len(t) == 1 else 's'})")
    ax.set_xlabel("wall-clock time (minutes)")
    ax.set_ylabel(key.replace("_", " ") + f" (bold: mean per {window_s / 60:g} min)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
