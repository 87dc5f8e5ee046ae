"""Benchmark of the prioritized replay store: insert, sample and priority-update rates, and memory.

``run()`` fills a store to capacity with actor-like messages of the lake's size (64 transitions: the fleet
steps of 5 lakes, 3-step returns, so a lake-step's boats share its maps, as an actor's do), then times each
operation for a share of ``seconds``. Memory is the store's bytes per transition it holds, and what a store
of 1e6 takes, with the rows a table keeps by default (``replay.table.rows_per_transition``). Rows are
``{"name", "value", "unit"}`` dicts; ``lakefleet bench`` prints them.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from common.config import TrainConfig
from common.protocol.transition import TransitionBatch
from replay.store import PrioritizedStore, storage_bytes, transition_bytes
from replay.table import rows_per_transition


def _actor_like(n: int, n_water: int, n_agents: int, rng: np.random.Generator, lakes: int = 5,
                n_step: int = 3) -> TransitionBatch:
    """``n`` transitions as an actor sends them: consecutive fleet steps of ``lakes`` lakes, each boat's from
    its lake's map at step t to the map at t + n_step."""
    groups = -(-n // n_agents)  # lake-steps, ``lakes`` a step
    steps = -(-groups // lakes)
    maps = rng.random((lakes, steps + n_step, n_water), dtype=np.float32).astype(np.float16)
    step, lake = np.divmod(np.arange(n) // n_agents, lakes)
    batch = _random_transitions(n, n_water, n_agents, rng)
    batch.uncertainty, batch.next_uncertainty = maps[lake, step], maps[lake, step + n_step]
    return batch


def _random_transitions(n: int, n_water: int, n_agents: int, rng: np.random.Generator) -> TransitionBatch:
    cells = rng.integers(0, 38, (n, n_agents, 2)).astype(np.int16)
    return TransitionBatch(
        uncertainty=rng.random((n, n_water), dtype=np.float32).astype(np.float16),
        cells=cells,
        agent=rng.integers(0, n_agents, n).astype(np.int16),
        action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.normal(size=n).astype(np.float32),
        next_uncertainty=rng.random((n, n_water), dtype=np.float32).astype(np.float16),
        next_cells=cells,
        discount=np.full(n, 0.99, dtype=np.float32),
        safe=np.full(n, 0xFF, dtype=np.uint8),
        next_safe=np.full(n, 0xFF, dtype=np.uint8),
        demo=np.zeros(n, dtype=np.uint8),
    )


def _rate(step: Callable[[], int], seconds: float) -> float:
    """Items per second of ``step`` (returns the items it handled), run for about ``seconds``."""
    step()  # warm-up
    items, start = 0, time.perf_counter()
    while True:
        items += step()
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return items / elapsed


def run(n_water: int = 827, n_agents: int = 4, capacity: int = 100_000, seconds: float = 2.0,
        quick: bool = False) -> list[dict]:
    """Measure the store; about ``seconds`` of timing after filling it (which takes well under a second).
    ``quick``: a tenth of the capacity and half a second."""
    if quick:
        capacity, seconds = capacity // 10, min(seconds, 0.5)
    rng = np.random.default_rng(0)
    config = TrainConfig()
    rows_per_slot = rows_per_transition(config.replay, n_agents, config.distributed.message_size)
    store = PrioritizedStore(capacity, n_water, n_agents, seed=0, rows_per_transition=rows_per_slot)
    message = {size: _actor_like(size, n_water, n_agents, rng) for size in (64, 256)}
    priorities = {size: rng.exponential(size=size) + 1e-6 for size in (64, 256)}
    for _ in range(-(-capacity // 64)):
        store.insert(message[64], priorities[64])
    held = store.size
    share = seconds / 5

    def insert(size: int) -> Callable[[], int]:
        return lambda: len(store.insert(message[size], priorities[size]))

    def sample() -> int:  # what a shard does for a SampleRequest: the draw and the transitions it sends
        ids, _ = store.sample_indices(64)
        return len(store.get(ids))

    def sample_indices() -> int:
        return len(store.sample_indices(64)[0])

    rows = [
        {"name": "replay.insert_rate_msg64", "value": _rate(insert(64), share), "unit": "transitions/s"},
        {"name": "replay.insert_rate_msg256", "value": _rate(insert(256), share), "unit": "transitions/s"},
        {"name": "replay.sample_rate_batch64", "value": _rate(sample, share) / 64, "unit": "batches/s"},
        {"name": "replay.sample_indices_rate_batch64", "value": _rate(sample_indices, share) / 64,
         "unit": "batches/s"},
    ]
    ids = store.sample_indices(64)[0]  # sampled after the last insert, so none is stale
    new_priorities = rng.exponential(size=64) + 1e-6
    update_rate = _rate(lambda: store.update_priorities(ids, new_priorities), share) / 64
    rows += [
        {"name": "replay.update_priorities_rate_batch64", "value": update_rate, "unit": "batches/s"},
        {"name": "replay.rows_per_transition", "value": rows_per_slot, "unit": "rows"},
        {"name": "replay.bytes_per_transition_columns", "value": transition_bytes(n_water, n_agents, rows_per_slot),
         "unit": "bytes"},
        {"name": "replay.bytes_per_transition", "value": store.nbytes / held, "unit": "bytes"},
        {"name": "replay.held_fraction", "value": held / capacity, "unit": "of capacity"},
        {"name": "replay.memory_capacity_1e6",
         "value": storage_bytes(1_000_000, n_water, n_agents, rows_per_slot) / 2**30, "unit": "GiB"},
        {"name": "replay.capacity", "value": capacity, "unit": "transitions"},
    ]
    return rows


if __name__ == "__main__":
    for row in run():
        print(f"{row['name']:40s} {row['value']:14.1f} {row['unit']}")
