"""What ``lakefleet up`` shows while it runs: one progress line every few seconds from the processes' own
reports (``RUN/status/*.json``) and the recent episodes (``RUN/metrics.csv``), beside greedy's and random safe
search's levels on the run's lake (``RUN/baselines.json``, computed at start); every minute a line naming the
bottleneck (``WaitHistory``); and ``RUN/curve.png``, redrawn every minute and once more at the end: the
episodes' final uncertainty against the run's minutes, with greedy and the floor as lines (``RunCurve``).
"""

from __future__ import annotations

import csv
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

from common.config import EnvSettings
from common.runtime.service import read_status


def recent_episodes(run_dir: Path, n: int = 50) -> list[dict[str, str]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return rows[-n:]


BOTTLENECK_EVERY_S = 60.0  # the progress output names the bottleneck this often, over this window
BASELINES_FILE = "baselines.json"  # in the run directory: what greedy and rss reach on the run's lake
WAIT_SHARE = 0.25  # a side that waits this share of its time is the one kept waiting by the other


def fresh_reports(run_dir: Path, max_age_s: float = 30.0) -> dict[str, dict[str, Any]]:
    """The processes' latest reports, leaving out those older than ``max_age_s`` (a dead or frozen process)."""
    return {k: v for k, v in read_status(run_dir).items() if time.time() - v.get("time", 0) < max_age_s}


def wait_shares(fresh: dict[str, dict[str, Any]]) -> tuple[float | None, float | None]:
    """(the actors' mean share of time waiting on the shards' flow signal, the learner's share of time
    waiting for a batch), from the rates of their latest reports; None where no such process reported."""
    actors = [v["values"].get("flow_wait_s_per_s", 0.0) for k, v in fresh.items() if k.startswith("actor")]
    learner = fresh.get("learner-0", {}).get("values", {})
    actor_wait = min(1.0, sum(actors) / len(actors)) if actors else None
    learner_wait = min(1.0, learner["batch_wait_s_per_s"]) if "batch_wait_s_per_s" in learner else None
    return actor_wait, learner_wait


def bottleneck_line(actor_wait: float | None, learner_wait: float | None, window: str) -> str:
    """One line naming what holds the run back: the learner (the actors wait on the rate limiter's flow
    signal), the actors (the learner waits for batches), or neither."""
    if actor_wait is None or learner_wait is None:
        return f"bottleneck: not known yet (no {'actor' if actor_wait is None else 'learner'} report)"
    both = f"actors waited {actor_wait:.0%} of {window} on the flow signal, the learner {learner_wait:.0%} for batches"
    if actor_wait >= WAIT_SHARE and actor_wait >= learner_wait:
        return f"learner-bound: {both} (more actors would idle; a faster learner would use them)"
    if learner_wait >= WAIT_SHARE:
        return f"actor-bound: {both} (more actors, or more lakes per actor, would feed it)"
    return f"balanced: {both}"


class WaitHistory:
    """The wait shares of the progress lines of the last ``window_s`` seconds, for the bottleneck line."""

    def __init__(self, window_s: float = 60.0) -> None:
        self.window_s = window_s
        self.samples: list[tuple[float, float, float]] = []

    def observe(self, fresh: dict[str, dict[str, Any]], now: float) -> None:
        actor_wait, learner_wait = wait_shares(fresh)
        if actor_wait is not None and learner_wait is not None:
            self.samples.append((now, actor_wait, learner_wait))
        self.samples = [s for s in self.samples if now - s[0] <= self.window_s]

    def line(self) -> str:
        if not self.samples:
            return bottleneck_line(None, None, "")
        span = self.samples[-1][0] - self.samples[0][0]
        window = f"the last {span:.0f} s" if span >= 1 else "the last report"
        return bottleneck_line(sum(s[1] for s in self.samples) / len(self.samples),
                               sum(s[2] for s in self.samples) / len(self.samples), window)


def write_baselines(run_dir: Path, env: EnvSettings) -> None:
    """Compute what greedy and random safe search reach on the run's lake and write ``baselines.json``, with
    the floor over the same missions where one exists (``evaluation.harness.floor_level``) (``lakefleet up``
    runs it in a thread at start; a failure is one log line, the run goes on)."""
    try:
        from evaluation.harness import baseline_levels, floor_level

        levels = baseline_levels(env)
        try:
            floor = floor_level(env, missions=levels["missions"])
        except (OSError, ValueError) as err:  # a damaged floor file: the run goes on without the line
            print(f"lakefleet up: no floor line ({type(err).__name__}: {err})", flush=True)
            floor = None
        if floor is not None:
            levels["floor"] = floor
        (run_dir / BASELINES_FILE).write_text(json.dumps(levels))
    except (OSError, ValueError, RuntimeError) as err:
        print(f"lakefleet up: baselines not computed ({type(err).__name__}: {err})", flush=True)


CURVE_FILE = "curve.png"  # in the run directory: the run's learning curve, redrawn as it goes
CURVE_EVERY_S = 60.0
CURVE_MAX_DOTS = 20_000  # the faint per-episode dots drawn at most (the window means use every episode)


class RunCurve:
    """``RUN/curve.png``: the final uncertainty of every finished episode (``RUN/metrics.csv``) against the
    run's minutes, its mean per window, and greedy's level and the floor (``RUN/baselines.json``) as
    horizontal lines. ``update`` reads only the rows appended since the last call, then redraws the picture
    (matplotlib's Agg canvas, no pyplot: safe off the main thread) and replaces the file whole."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self._reset()

    def _reset(self) -> None:
        self.offset = 0
        self.columns: tuple[int, int] | None = None  # wall_seconds' and final_uncertainty's positions
        self.t: list[float] = []
        self.y: list[float] = []

    def _read(self) -> None:
        path = self.run_dir / "metrics.csv"
        if not path.is_file():
            return
        with path.open("rb") as f:
            if f.seek(0, os.SEEK_END) < self.offset:  # a file shorter than what was read: another one, from the top
                self._reset()
            f.seek(self.offset)
            data = f.read()
        end = data.rfind(b"\n") + 1  # a row being written is read next time
        lines = data[:end].decode(errors="replace").splitlines()
        if self.columns is None and lines:
            header = next(csv.reader([lines.pop(0)]))
            if "wall_seconds" not in header or "final_uncertainty" not in header:
                raise ValueError(f"{path}: no wall_seconds or final_uncertainty column")
            self.columns = (header.index("wall_seconds"), header.index("final_uncertainty"))
        self.offset += end
        if self.columns is None:
            return
        for row in csv.reader(lines):
            try:
                t, y = float(row[self.columns[0]]), float(row[self.columns[1]])
            except (IndexError, ValueError):  # a row cut short by a crash: left out
                continue
            self.t.append(t)
            self.y.append(y)

    def update(self) -> Path | None:
        """Read the new episodes and redraw; the file written, or None before the first episode."""
        self._read()
        if not self.t:
            return None
        import numpy as np
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from learner.metrics import windowed

        t, y = np.asarray(self.t), np.asarray(self.y)
        minutes = t / 60.0
        window_s = 60.0 * max(1, int(np.ceil(t.max() / 3600.0)))  # at most ~60 windows an hour
        fig = Figure(figsize=(8, 4.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        stride = max(1, len(t) // CURVE_MAX_DOTS)
        ax.plot(minutes[::stride], y[::stride], ".", ms=2, alpha=0.25, color="C0",
                label=f"an episode ({len(t):,}{', every ' + str(stride) + 'th drawn' if stride > 1 else ''})")
        means = windowed(t, y, window_s)
        ax.plot([(w["start_s"] + w["end_s"]) / 120.0 for w in means], [w["mean"] for w in means], "-", lw=2,
                color="C0", label=f"mean per {window_s / 60:g} min")
        levels = read_baselines(self.run_dir)
        on = f"on {levels.get('missions', '?')} default mission{'s' if levels.get('missions') != 1 else ''}"
        for name, colour, style in (("greedy", "C3", "--"), ("floor", "k", ":")):
            if isinstance(levels.get(name), (int, float)):
                what = "the floor (best-known plans)" if name == "floor" else name
                ax.axhline(levels[name], color=colour, ls=style, lw=1.5, label=f"{what} {on}: {levels[name]:.4f}")
        ax.set_xlabel("minutes of training")
        ax.set_ylabel("final mean uncertainty of an episode")
        ax.set_title(f"{self.run_dir.name}: learning curve (lower is better)", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        fig.tight_layout()
        path = self.run_dir / CURVE_FILE
        partial = path.with_name(f".{CURVE_FILE}.partial")
        fig.savefig(partial, dpi=100, format="png")
        os.replace(partial, path)  # a reader never sees half a picture
        return path


class CurveUpdates:
    """``RunCurve`` redrawn every ``CURVE_EVERY_S`` in a thread of its own (the progress lines never wait on
    matplotlib); a failure is one log line (again only when it changes), never the launcher's end."""

    def __init__(self, run_dir: Path, every_s: float = CURVE_EVERY_S) -> None:
        self.curve = RunCurve(run_dir)
        self.every_s = every_s
        self.next = time.monotonic() + every_s
        self.thread: threading.Thread | None = None
        self.lock = threading.Lock()
        self.said = ""

    def _update(self) -> None:
        with self.lock:
            try:
                self.curve.update()
            except Exception as err:  # noqa: BLE001 - a picture must never stop the run
                line = f"lakefleet up: {CURVE_FILE} not updated ({type(err).__name__}: {err})"
                if line != self.said:
                    print(line, flush=True)
                    self.said = line

    def tick(self, now: float) -> None:
        if now < self.next or (self.thread is not None and self.thread.is_alive()):
            return
        self.next = now + self.every_s
        self.thread = threading.Thread(target=self._update, name="curve", daemon=True)
        self.thread.start()

    def final(self, timeout_s: float = 60.0) -> None:
        """The last picture, with every episode of the run (after its processes stopped)."""
        if self.thread is not None:
            self.thread.join(timeout_s)
        self._update()


def read_baselines(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((run_dir / BASELINES_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def progress_line(run_dir: Path, fresh: dict[str, dict[str, Any]] | None = None) -> str:
    fresh = fresh_reports(run_dir) if fresh is None else fresh

    def total(role: str, key: str) -> float:
        return sum(v["values"].get(key, 0.0) for k, v in fresh.items() if k.startswith(role))

    learner = fresh.get("learner-0", {}).get("values", {})
    episodes = recent_episodes(run_dir)
    reward = sum(float(r["reward"]) for r in episodes) / len(episodes) if episodes else float("nan")
    unc = sum(float(r["final_uncertainty"]) for r in episodes) / len(episodes) if episodes else float("nan")
    actors = sum(1 for k in fresh if k.startswith("actor"))
    return (f"actors {actors}  env steps/s {total('actor', 'env_steps_per_s'):7.0f}  "
            f"inserts/s {total('replay', 'inserts_per_s'):7.0f}  samples/s {total('replay', 'samples_per_s'):6.0f}  "
            f"updates/s {learner.get('updates_per_s', 0):5.1f}  updates {learner.get('updates', 0):.0f}  "
            f"version {learner.get('weights_version', 0):.0f}  replay {total('replay', 'size'):.0f}  "
            f"episodes {learner.get('episodes', 0):.0f}  reward {reward:7.3f}  final uncertainty {unc:.4f}"
            f"{_baselines_note(run_dir)}")


def _baselines_note(run_dir: Path) -> str:
    levels = read_baselines(run_dir)
    shown = [f"{name} {levels[name]:.4f}" for name in ("greedy", "rss", "floor") if name in levels]
    missions = levels.get("missions", "?")
    return f" ({', '.join(shown)} on {missions} mission{'' if missions == 1 else 's'})" if shown else ""
