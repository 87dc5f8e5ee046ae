"""Sampling across replay shards as if they were one store.

A single proportional store draws item ``i`` with probability ``p_i / M`` (``p_i`` its priority^alpha,
``M`` the total mass). Across shards with masses ``M_s``: draw how many of the batch each shard gives from a
multinomial with probabilities ``M_s / M``, let each shard sample its count proportionally within itself
(probability ``p_i / M_s``), and the marginal of every draw is again ``p_i / M``. Importance weights use the
global probability ``(M_s / M) * (p_i / M_s)``, the total size ``N = sum N_s`` and the global minimum
probability ``min_s min_priority_s / M`` — exactly what one store holding everything would use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.protocol import wire
from common.protocol.transition import TransitionBatch
from replay.store import importance_weights


def plan_counts(masses: np.ndarray, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """How many of ``batch_size`` draws each shard gives: multinomial in the shards' masses ``(K,)``."""
    masses = np.asarray(masses, dtype=np.float64)
    total = masses.sum()
    if total <= 0:
        raise ValueError("masses: every shard is empty")
    return rng.multinomial(batch_size, masses / total)


@dataclass
class ShardedBatch:
    """A learner batch assembled from shard replies; ``shards``/``ids`` route the priorities back."""

    transitions: TransitionBatch
    weights: np.ndarray  # (B,) float32, normalised over all shards
    shards: np.ndarray  # (B,) int64, the shard each item came from
    ids: np.ndarray  # (B,) int64, its id in that shard
    probabilities: np.ndarray  # (B,) float64, global sampling probability


def combine(replies: list[wire.SampleReply], beta: float, masses: dict[int, float] | None = None,
            sizes: dict[int, int] | None = None, min_priorities: dict[int, float] | None = None) -> ShardedBatch:
    """Join shard replies into one batch with globally normalised importance weights.

    ``masses``/``sizes``/``min_priorities`` describe every shard (also those that gave nothing this time);
    by default the replies' own figures are used.
    """
    masses = dict(masses or {}) | {r.shard: r.total_priority for r in replies}
    sizes = dict(sizes or {}) | {r.shard: r.size for r in replies}
    min_priorities = dict(min_priorities or {}) | {r.shard: r.min_priority for r in replies if r.size > 0}
    total = sum(masses.values())
    n_total = sum(sizes.values())
    min_probability = min(min_priorities.values()) / total
    probabilities = np.concatenate([r.probabilities * (r.total_priority / total) for r in replies])
    weights = importance_weights(probabilities, n_total, min_probability, beta)
    return ShardedBatch(
        transitions=TransitionBatch.concatenate([r.batch for r in replies]),
        weights=np.asarray(weights, dtype=np.float32),
        shards=np.concatenate([np.full(len(r.ids), r.shard, dtype=np.int64) for r in replies]),
        ids=np.concatenate([r.ids for r in replies]),
        probabilities=probabilities,
    )
