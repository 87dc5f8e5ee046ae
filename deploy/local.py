"""The in-process trainer: lakes + actor + prioritized replay + learner in one process.

The same components as the distributed system (``actors.actor.FleetActor``, ``replay.table.ReplayTable``,
``learner.update.DQNLearner``), wired in one loop; it is the reference the distributed run is checked against.
The actor acts with the learner's online network itself (no weight copies in one process).

Run directory: ``config.toml`` (resolved; ``--config`` reads it back), ``metrics.csv`` (one row per episode),
``checkpoints/ckpt-*.pt``, ``curves.png`` (reward and final uncertainty against episodes), ``rerun/local-0.rrd``
(``rerun`` other than ``off``, see ``common.view``: one episode in every ``rerun_every`` of lake 0,
the loss, mean Q and mean |TD| every ``RERUN_EVERY`` updates, every finished episode).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch

from actors.actor import EpisodeRecord
from actors.actor import build as build_actor
from common import view as viz
from common.config import TrainConfig, dump_toml
from common.lake.env import LakeBatch
from common.network import epsilon_at
from common.protocol import wire
from learner.checkpoint import PolicyKeeper, checkpoint_path, prune_checkpoints, save_checkpoint
from learner.metrics import MetricsWriter, beta_at, plot_curves
from learner.update import DQNLearner
from replay.client import combine
from replay.table import ReplayTable

RERUN_EVERY = 10  # updates between two logged losses


class LocalTrainer:
    """Everything of a run in one process; ``run()`` trains until ``config.episodes`` (or ``max_seconds``)."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, *, rerun: str = "off",
                 rerun_every: int = viz.DEFAULT_EVERY) -> None:
        self.config = config
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(dump_toml(config))
        self.recorder = viz.open_recording(rerun, self.out, "local", 0)
        self.recorder.send_layout(viz.layout(actors=[0], distributed=False))
        self.training = viz.TrainingLogger(self.recorder)
        self.lakes = viz.record_episodes(LakeBatch(config.lakes, config.env), self.recorder, actor=0,
                                         every=rerun_every)
        geometry = self.lakes.geometry
        self.geometry = geometry
        self.learner = DQNLearner.from_config(config, geometry)
        # and a planner on lakes of its own: demonstrations (``teacher_lakes``, ``teacher``, ``teacher_share``)
        self.actor, self.teacher = build_actor(config, self.lakes, self.learner.online, seed=config.seed,
                                               epsilon=0.0 if config.network.noisy else config.learner.epsilon_start)
        # the shards' replay table, holding all of the capacity (one table), sampled the way the learner samples
        self.table = ReplayTable.from_config(config, wire.BatchShape.of(geometry, config.env.n_agents), tables=1,
                                             seed=config.seed)
        self.store = self.table.store
        self.rng = np.random.default_rng(config.seed + 1)
        self.episodes = 0
        self.recent: deque[EpisodeRecord] = deque(maxlen=50)
        self.last_loss = float("nan")
        self.last_q = float("nan")
        self.start = time.perf_counter()
        self.keeper = PolicyKeeper(self.out / "policies", config.keep_every_minutes, self.start)

    @property
    def progress(self) -> float:
        return self.episodes / self.config.episodes

    def train_step(self) -> None:
        """One learner update from replay, priorities back."""
        reply = self.table.sample(self.config.learner.batch_size, self.rng)
        sample = combine([reply], beta_at(self.progress, self.config))
        result = self.learner.update_from_batch(self.geometry, sample.transitions, sample.weights)
        self.table.update(sample.ids, result.abs_td)
        self.last_loss, self.last_q = result.loss, result.mean_q
        if self.training and self.learner.updates % RERUN_EVERY == 0:
            self.training.log(self.learner.updates, time.perf_counter() - self.start,
                              {"loss": result.loss, "mean_q": result.mean_q, "mean_abs_td": result.mean_abs_td})

    def checkpoint(self) -> Path:
        path = checkpoint_path(self.out / "checkpoints", self.learner.updates)
        save_checkpoint(path, self.learner, {"episodes": self.episodes, "env_steps": self.actor.env_steps,
                                             "config": dataclasses.asdict(self.config)})
        prune_checkpoints(self.out / "checkpoints", self.config.keep_checkpoints)
        return path

    def run(self, max_seconds: float | None = None, show_progress: bool = True) -> dict[str, Any]:
        config = self.config
        metrics = MetricsWriter(self.out / "metrics.csv")
        owed = 0.0
        progress = _Progress(config.episodes, enabled=show_progress)
        stop = {"asked": False}

        def ask_to_stop(*_: Any) -> None:  # SIGTERM / SIGINT: finish the step, checkpoint, plot, return
            stop["asked"] = True

        previous = _install_stop_handlers(ask_to_stop)
        try:
            while self.episodes < config.episodes and not stop["asked"]:
                if max_seconds is not None and time.perf_counter() - self.start > max_seconds:
                    break
                if not config.network.noisy:
                    self.actor.epsilon = epsilon_at(self.progress, config.learner)
                if isinstance(self.lakes, viz.RecordedLakes):  # the recorded frames carry the update count
                    self.lakes.set_update(self.learner.updates)
                batch, priorities, finished = self.actor.step()
                if batch is not None:
                    self.table.insert(batch, priorities)
                stepped = self.lakes.n_lakes
                demo = self.teacher.step() if self.teacher is not None else None
                if demo is not None:
                    demos, demo_priorities, _ = demo  # the teacher's episodes are not the policy's
                    if demos is not None:
                        self.table.insert(demos, demo_priorities)
                    stepped += self.teacher.n_lakes
                if self.table.ready:
                    owed += config.updates_per_step * stepped
                    while owed >= 1.0:
                        self.train_step()
                        owed -= 1.0
                    self.keeper.maybe_keep(self.learner, time.perf_counter(), {"config": dataclasses.asdict(config),
                                                                               "episodes": self.episodes})
                for record in finished:
                    self.episodes += 1
                    self.recent.append(record)
                    self.training.episode(self.learner.updates, record, wall_s=time.perf_counter() - self.start)
                    self.training.log(self.learner.updates, time.perf_counter() - self.start,
                                      {"weights_version": self.learner.updates,
                                       "replay_fill/0": self.store.size / config.replay.capacity})
                    metrics.write({**dataclasses.asdict(record), "episode": self.episodes,
                                   "env_steps": self.actor.env_steps, "updates": self.learner.updates,
                                   "wall_seconds": round(time.perf_counter() - self.start, 3),
                                   "weights_version": self.learner.updates, "loss": self.last_loss,
                                   "mean_q": self.last_q})
                    if self.episodes % config.checkpoint_every_episodes == 0:
                        self.checkpoint()
                    progress.update(self.episodes, self.recent)
                    if self.episodes >= config.episodes:
                        break
        finally:
            _restore_handlers(previous)
            metrics.close()
            progress.close()
            final = self.checkpoint()
            self.recorder.close()
        plot_curves(self.out / "metrics.csv", self.out / "curves.png")
        return {"episodes": self.episodes, "updates": self.learner.updates, "env_steps": self.actor.env_steps,
                "checkpoint": str(final), "seconds": time.perf_counter() - self.start}


def _install_stop_handlers(handler) -> dict:
    """SIGTERM and SIGINT call ``handler`` (main thread only; elsewhere nothing is installed). A background
    shell job starts with SIGINT ignored, so SIGTERM is the way to stop one cleanly."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}


def _restore_handlers(previous: dict) -> None:
    import signal

    for sig, handler in previous.items():
        signal.signal(sig, handler)


class _Progress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self.bar = Progress(TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
                                TextColumn("{task.fields[stats]}"), TimeElapsedColumn())
            self.task = self.bar.add_task("episodes", total=total, stats="")
            self.bar.start()

    def update(self, episodes: int, recent: deque[EpisodeRecord]) -> None:
        if self.bar is None:
            return
        reward = np.mean([r.reward for r in recent])
        unc = np.mean([r.final_uncertainty for r in recent])
        self.bar.update(self.task, completed=episodes, stats=f"reward {reward:7.3f}  final uncertainty {unc:.4f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def configure_threads(threads: int | None = None) -> None:
    """Torch threads as asked (default 1: with other busy processes on the cores, OpenMP spin-waits make a
    2-thread update much slower than a 1-thread one), BLAS pinned to one thread."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    torch.set_num_threads(threads or 1)
