"""The replay table (Reverb's word): the replay's whole policy, declared once by ``common.config.ReplayConfig``
and built here, for a shard process (``replay.service``) and the in-process trainer (``deploy.local``) alike.

    capacity      ``replay.capacity`` split over ``tables`` tables (one per shard; the remainder goes to the
                  first ones); the in-process trainer has one table holding all of it
    sampler       proportional: item ``i`` with probability ``(|TD_i| + eps)**alpha / M`` (``replay.alpha``,
                  ``replay.eps``; the store adds eps, nowhere else does), stratified over the mass ``M``
    remover       FIFO (the oldest slot is overwritten); each step's maps are stored once as rows in a ring of
                  ``replay.rows_per_transition`` rows per slot, and an item whose rows left it goes too
    rate limiter  ``replay.samples_per_insert`` sampled per inserted transition (0: off), after this table's
                  share of ``replay.min_fill``, with a tolerance of a few batches or messages
    weights       importance weights ``(N P(i))**-beta``, normalised over all tables together
                  (``replay.client.combine``; beta annealed by the learner, ``replay.beta_*``)

Sampling has one path: ``sample(count, rng)`` answers what a shard answers a ``SampleRequest`` with (a
``wire.SampleReply``), and every learner, in process or not, joins replies with ``replay.client.combine``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import ReplayConfig
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from replay.store import PrioritizedStore


@dataclass
class RateLimiter:
    """Samples-per-insert ratio with a tolerance (``buffer``, in sampled transitions), after ``min_size``."""

    samples_per_insert: float
    min_size: int
    buffer: float
    inserts: int = 0
    samples: int = 0

    def _diff(self) -> float:
        return max(0, self.inserts - self.min_size) * self.samples_per_insert - self.samples

    def can_insert(self, n: int) -> bool:
        if self.samples_per_insert <= 0 or self.inserts + n <= self.min_size:
            return True
        return self._diff() + n * self.samples_per_insert <= self.buffer

    def can_sample(self, n: int, size: int) -> bool:
        if size < max(self.min_size, 1):
            return False
        return self.samples_per_insert <= 0 or self._diff() - n >= -self.buffer


def rows_per_transition(replay: ReplayConfig, n_agents: int, message_size: int) -> float:
    """Map rows a table keeps per slot: ``replay.rows_per_transition``, or when 0 the most an actor's
    messages need, ``2 / n_agents + 4 / message_size`` (see ``ReplayConfig``), at most 2."""
    if replay.rows_per_transition > 0:
        return float(replay.rows_per_transition)
    return min(2.0, 2.0 / n_agents + 4.0 / message_size)


def table_capacity(replay: ReplayConfig, index: int, tables: int) -> int:
    """Table ``index``'s slice of ``replay.capacity`` over ``tables`` tables (the remainder to the first ones)."""
    return replay.capacity // tables + (1 if index < replay.capacity % tables else 0)


class ReplayTable:
    """One table: a ``PrioritizedStore`` and its rate limiter, as ``ReplayConfig`` declares them.

    shape: the transitions' ``wire.BatchShape``; index, tables: which of how many tables share the capacity
    (default: one per ``replay.shards``); batch_size, message_size: what the rate limiter's tolerance is made
    of (a few of the learner's batches or the actors' messages)."""

    def __init__(self, replay: ReplayConfig, shape: wire.BatchShape, *, index: int = 0, tables: int | None = None,
                 batch_size: int = 64, message_size: int = 64, seed: int = 0) -> None:
        tables = replay.shards if tables is None else tables
        if not 0 <= index < tables:
            raise ValueError(f"index: must be in [0, {tables}), got {index}")
        self.index = index
        self.store = PrioritizedStore(table_capacity(replay, index, tables), shape.n_water, shape.n_agents,
                                      alpha=replay.alpha, eps=replay.eps, grid_shape=shape.grid_shape, seed=seed,
                                      rows_per_transition=rows_per_transition(replay, shape.n_agents, message_size))
        spi = replay.samples_per_insert
        buffer = max(4.0 * batch_size, 8.0 * spi * message_size)
        self.limiter = RateLimiter(spi, -(-replay.min_fill // tables), buffer)

    @classmethod
    def from_config(cls, config, shape: wire.BatchShape, *, index: int = 0, tables: int | None = None,
                    seed: int = 0) -> ReplayTable:
        """The table a run's ``config`` (``TrainConfig``) describes: its replay settings, with the learner's batch
        size and the actors' message size (which the rate limiter's buffer and the rows per transition
        follow), for the shard processes and the in-process trainer alike."""
        return cls(config.replay, shape, index=index, tables=tables, batch_size=config.learner.batch_size,
                   message_size=config.distributed.message_size, seed=seed)

    @property
    def size(self) -> int:
        return self.store.size

    @property
    def ready(self) -> bool:
        """Filled past this table's share of ``min_fill``."""
        return self.store.size >= max(self.limiter.min_size, 1)

    def can_insert(self, n: int) -> bool:
        return self.limiter.can_insert(n)

    def insert(self, batch: TransitionBatch, td_abs: np.ndarray | None, *, validated: bool = False) -> np.ndarray:
        """Store ``batch`` with initial priorities ``|TD|`` (None: the current max); returns the item ids."""
        ids = self.store.insert(batch, td_abs, validated=validated)
        self.limiter.inserts += len(batch)
        return ids

    def update(self, ids: np.ndarray, td_abs: np.ndarray) -> int:
        """New priorities ``|TD|`` for sampled ids; returns how many applied (the others were overwritten)."""
        return self.store.update_priorities(ids, td_abs)

    def refusal(self, count: int) -> str | None:
        """Why ``count`` samples cannot be taken now (``wire.REFUSAL_*``), or None when they can."""
        if not self.ready:
            return wire.REFUSAL_NOT_READY
        if not self.limiter.can_sample(count, self.store.size):
            return wire.REFUSAL_RATE_LIMITED
        return None

    def sample(self, count: int, rng: np.random.Generator, request_id: int = 0) -> wire.SampleReply:
        """``count`` items drawn by priority, as a shard answers a ``SampleRequest``; call after ``refusal``."""
        ids, probabilities = self.store.sample_indices(count, rng)
        reply = wire.SampleReply(request_id, self.index, ids, probabilities, self.store.total_priority,
                                 self.store.min_priority, self.store.size, self.store.get(ids))
        self.limiter.samples += count
        return reply

    def state_dict(self) -> dict:
        state = self.store.state_dict()
        state["limiter_inserts"] = self.limiter.inserts
        state["limiter_samples"] = self.limiter.samples
        return state

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        limiter = (int(state.pop("limiter_inserts", 0)), int(state.pop("limiter_samples", 0)))
        self.store.load_state_dict(state)
        self.limiter.inserts, self.limiter.samples = limiter
