"""The in-process trainer of a policy for any lake: one network over a changing pool of missions.

``lakefleet train --local --general`` trains one ``ego`` network with a fixed coarse view
(``network.ego_reach`` > 0, so its layers fit any map) on a pool of ``GeneralSettings.pool`` tasks at once.
A task is a lake, a fleet size and a budget:

- one anchor task that never leaves: Ypacaraí's 58x38 grid, 4 boats, 100 cells (the paper's mission, where
  the general policy must stay level with the specialist ``drl:pretrained``);
- the others drawn: a procedural lake (``generated:SEED``, ``common.lake.generator``, seeds below the held-out
  ones) or, with ``shipped_share``, one of the shipped 58x38 and 75x60 grids; a fleet of 1-8 boats; a budget
  of ``default_budget(map)`` times a factor in ``budget_range``.

Every ``rotate_every`` finished episodes the oldest drawn task leaves the pool with its replay table and a
fresh one comes in, so over a run the network meets hundreds of lakes. Each task keeps its own prioritized
table (``replay.table.ReplayTable``; a transition's compact observation indexes its own lake's water cells,
so tables cannot mix lakes): a learner update samples one table, chosen with probability proportional to its
size, and sends the priorities back to it. The actors, tables and learner are the distributed system's
(the same builders as ``deploy.local.LocalTrainer``); only the pool is new. The distributed stack
(``lakefleet up``) still trains on one lake.

``init`` (``--init drl:pretrained``) starts from a specialist's weights widened to the fixed view
(``common.network.widen_coarse_view``): it then acts on the anchor exactly as the specialist does and learns
the other lakes from there; that start is kept as ``RUN/policies/minute-0000.0.pt``. Kept policies go to
``RUN/policies/minute-*.pt`` as in every run; ``python -m learner.export RUN general`` ships one as
``drl:pretrained-general``.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from actors.actor import EpisodeRecord, FleetActor
from common.config import TrainConfig, _check, dump_toml
from common.lake.env import LakeBatch
from common.lake.generator import HELDOUT_SEEDS
from common.lake.maps import default_budget, load_map
from common.protocol import wire
from learner.checkpoint import PolicyKeeper, checkpoint_path, prune_checkpoints, save_checkpoint, save_policy
from learner.metrics import MetricsWriter, beta_at
from learner.update import DQNLearner
from replay.client import combine
from replay.table import ReplayTable

ANCHOR = ("ypacarai_58x38", 4, 100.0)
SHIPPED = ("ypacarai_58x38", "ypacarai_75x60")


@dataclasses.dataclass(frozen=True)
class GeneralSettings:
    """The pool of missions a general policy trains on."""

    pool: int = 8  # tasks at once, the anchor included
    lakes_per_task: int = 2  # lakes stepped side by side in each task
    agents: tuple[int, int] = (1, 8)  # fleet sizes drawn, both ends included
    budget_range: tuple[float, float] = (0.6, 1.4)  # the budget: default_budget(map) times a factor in this range
    shipped_share: float = 0.2  # chance that a drawn task is on a shipped map rather than a generated lake
    rotate_every: int = 40  # finished episodes between two replacements of the oldest drawn task
    anchor: tuple[str, int, float] = ANCHOR  # the task that never leaves: map, boats, budget (cells)
    reach: int = 12  # the network's coarse view, blocks each way (12 blocks of 5: any lake up to 61 cells)

    def __post_init__(self) -> None:
        _check(self.pool >= 2, "pool", self.pool, "must be >= 2 (the anchor and one drawn task)")
        _check(self.lakes_per_task >= 1, "lakes_per_task", self.lakes_per_task, "must be >= 1")
        _check(1 <= self.agents[0] <= self.agents[1], "agents", self.agents, "must be 1 <= low <= high")
        _check(0 < self.budget_range[0] <= self.budget_range[1], "budget_range", self.budget_range,
               "must be 0 < low <= high")
        _check(0.0 <= self.shipped_share <= 1.0, "shipped_share", self.shipped_share, "must be in [0, 1]")
        _check(self.rotate_every >= 1, "rotate_every", self.rotate_every, "must be >= 1")
        _check(self.reach >= 1, "reach", self.reach, "must be >= 1")


@dataclasses.dataclass
class Task:
    """One mission of the pool: its lakes, the actor stepping them and the table holding what they made."""

    name: str
    lakes: LakeBatch
    actor: FleetActor
    table: ReplayTable
    episodes: int = 0


class GeneralTrainer:
    """Trains one network on the pool; ``run(max_seconds)`` until the episodes or the time run out."""

    def __init__(self, config: TrainConfig, out_dir: str | Path, settings: GeneralSettings = GeneralSettings(),
                 init: str | None = None) -> None:
        if config.network.kind != "ego":
            raise ValueError(f"network.kind: a general policy needs the ego network (got {config.network.kind!r})")
        config = dataclasses.replace(config, network=dataclasses.replace(config.network, ego_reach=settings.reach))
        self.config = config
        self.settings = settings
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.toml").write_text(dump_toml(config))
        (self.out / "general.json").write_text(_json(dataclasses.asdict(settings)))
        self.rng = np.random.default_rng(config.seed + 1)
        anchor_shape = (4, *load_map(ANCHOR[0]).shape)
        self.learner = DQNLearner(config.network, config.learner, anchor_shape, seed=config.seed)
        if init is not None:
            self._start_from(init, anchor_shape)
        self.tasks: list[Task] = [self._task(*settings.anchor)]
        while len(self.tasks) < settings.pool:
            self.tasks.append(self._task(*self._draw()))
        self.episodes = 0
        self.recent: deque[EpisodeRecord] = deque(maxlen=50)
        self.start = time.perf_counter()
        self.keeper = PolicyKeeper(self.out / "policies", config.keep_every_minutes, self.start)
        self.lakes_seen = len(self.tasks)
        self.updates_by_task: dict[str, int] = {}  # which tables the updates sampled, by task name
        if init is not None:  # the start itself, to measure what the training on many lakes adds
            save_policy(self.out / "policies" / "minute-0000.0.pt", self.learner,
                        {"config": dataclasses.asdict(config), "episodes": 0, "minute": 0.0, "updates": 0,
                         "general": dataclasses.asdict(settings), "init": init})

    # -- the pool ----------------------------------------------------------------------------------------
    def _draw(self) -> tuple[str, int, float]:
        if self.rng.random() < self.settings.shipped_share:
            spec = str(self.rng.choice(SHIPPED))
        else:
            spec = f"generated:{int(self.rng.integers(0, HELDOUT_SEEDS[0]))}"
        low, high = self.settings.agents
        n_agents = int(self.rng.integers(low, high + 1))
        budget = default_budget(load_map(spec)) * float(self.rng.uniform(*self.settings.budget_range))
        return spec, n_agents, round(budget, 1)

    def _task(self, spec: str, n_agents: int, budget: float) -> Task:
        env = dataclasses.replace(self.config.env, map=spec, n_agents=n_agents, distance_budget=budget)
        lakes = LakeBatch(self.settings.lakes_per_task, env)
        seed = int(self.rng.integers(0, 2**31))
        config = dataclasses.replace(self.config, env=env)
        actor = FleetActor.from_config(lakes, self.learner.online, config, seed=seed)
        table = ReplayTable.from_config(config, wire.BatchShape.of(lakes.geometry, n_agents),
                                        tables=self.settings.pool, seed=seed)
        return Task(name=f"{spec} x{n_agents} budget {budget:g}", lakes=lakes, actor=actor, table=table)

    def _rotate(self) -> None:
        """The oldest drawn task (position 1: the anchor stays at 0) leaves, a fresh one comes in last."""
        self.tasks.pop(1)
        self.tasks.append(self._task(*self._draw()))
        self.lakes_seen += 1

    def _start_from(self, spec: str, anchor_shape: tuple[int, int, int]) -> None:
        import torch

        from common.config import NetworkConfig
        from common.network import widen_coarse_view
        from common.policy_file import load_policy
        from evaluation.policies import resolve_policy_path

        name = spec.removeprefix("drl:")
        policy = load_policy(resolve_policy_path(name))
        network = NetworkConfig(**policy["network_config"])
        weights = {k: torch.as_tensor(v).float() for k, v in policy["weights"].items()}
        if network.ego_reach == 0:
            if tuple(policy["obs_shape"]) != anchor_shape:
                raise ValueError(f"init: {spec} was trained on a {policy['obs_shape']} lake, not the anchor's")
            weights = widen_coarse_view(weights, network, anchor_shape, self.settings.reach)
            network = dataclasses.replace(network, ego_reach=self.settings.reach)
        if network != self.config.network:
            raise ValueError(f"init: {spec}'s network settings differ from the run's ({network} vs "
                             f"{self.config.network})")
        for net in (self.learner.online, self.learner.target, self.learner.averaged):
            if net is not None:
                net.load_state_dict(weights)

    # -- training ----------------------------------------------------------------------------------------
    def train_step(self, beta: float) -> None:
        sizes = np.array([t.table.size if t.table.ready else 0 for t in self.tasks], dtype=np.float64)
        if sizes.sum() <= 0:
            return
        task = self.tasks[int(self.rng.choice(len(self.tasks), p=sizes / sizes.sum()))]
        reply = task.table.sample(self.config.learner.batch_size, self.rng)
        sample = combine([reply], beta)
        result = self.learner.update_from_batch(task.lakes.geometry, sample.transitions, sample.weights)
        task.table.update(sample.ids, result.abs_td)
        self.updates_by_task[task.name] = self.updates_by_task.get(task.name, 0) + 1

    def checkpoint(self) -> Path:
        path = checkpoint_path(self.out / "checkpoints", self.learner.updates)
        save_checkpoint(path, self.learner, {"episodes": self.episodes, "config": dataclasses.asdict(self.config),
                                             "general": dataclasses.asdict(self.settings)})
        prune_checkpoints(self.out / "checkpoints", self.config.keep_checkpoints)
        return path

    def run(self, max_seconds: float | None = None, log_every: int = 50) -> dict[str, Any]:
        config = self.config
        metrics = MetricsWriter(self.out / "metrics.csv")
        owed, since_rotation = 0.0, 0
        try:
            while self.episodes < config.episodes:
                if max_seconds is not None and time.perf_counter() - self.start > max_seconds:
                    break
                finished_now: list[tuple[Task, EpisodeRecord]] = []
                for task in self.tasks:
                    batch, priorities, finished = task.actor.step()
                    if batch is not None:
                        task.table.insert(batch, priorities)
                    finished_now += [(task, record) for record in finished]
                    owed += config.updates_per_step * task.lakes.n_lakes
                beta = beta_at(self.episodes / config.episodes, config)
                while owed >= 1.0:
                    self.train_step(beta)
                    owed -= 1.0
                self.keeper.maybe_keep(self.learner, time.perf_counter(),
                                       {"config": dataclasses.asdict(config), "episodes": self.episodes,
                                        "general": dataclasses.asdict(self.settings)})
                for task, record in finished_now:
                    self.episodes += 1
                    since_rotation += 1
                    task.episodes += 1
                    self.recent.append(record)
                    metrics.write({**dataclasses.asdict(record), "episode": self.episodes, "task": task.name,
                                   "updates": self.learner.updates,
                                   "wall_seconds": round(time.perf_counter() - self.start, 3)})
                    if self.episodes % log_every == 0:
                        print(f"{time.perf_counter() - self.start:7.0f} s  episode {self.episodes}  updates "
                              f"{self.learner.updates}  lakes seen {self.lakes_seen}  final uncertainty "
                              f"(last 50) {np.mean([r.final_uncertainty for r in self.recent]):.4f}", flush=True)
                    if self.episodes % config.checkpoint_every_episodes == 0:
                        self.checkpoint()
                if since_rotation >= self.settings.rotate_every:
                    since_rotation = 0
                    self._rotate()
        finally:
            metrics.close()
            final = self.checkpoint()
        return {"episodes": self.episodes, "updates": self.learner.updates, "lakes_seen": self.lakes_seen,
                "checkpoint": str(final), "seconds": time.perf_counter() - self.start}


def _json(values: dict[str, Any]) -> str:
    import json

    return json.dumps(values, indent=1) + "\n"
