"""The replay table: the capacity split, its refusals (typed), the rate limiter's accounting, and the one
sampling path (a table's reply joined by ``combine``) against the importance-weight formula."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import ReplayConfig
from common.protocol import wire
from replay.client import combine
from replay.table import ReplayTable, table_capacity
from tests.test_distributed import SHAPE, transitions


@pytest.mark.parametrize("capacity,tables", [(10, 3), (1000, 2), (7, 7), (5, 1)])
def test_capacity_split_covers_the_capacity_and_differs_by_at_most_one(capacity: int, tables: int) -> None:
    replay = ReplayConfig(capacity=capacity, shards=tables)
    parts = [table_capacity(replay, k, tables) for k in range(tables)]
    assert sum(parts) == capacity and max(parts) - min(parts) <= 1 and parts == sorted(parts, reverse=True)


def test_a_table_refuses_with_codes_until_filled_and_when_the_actors_lag() -> None:
    replay = ReplayConfig(capacity=1000, shards=2, min_fill=40, samples_per_insert=1.0)
    table = ReplayTable(replay, SHAPE, index=1, batch_size=8, message_size=8)
    rng = np.random.default_rng(0)
    table.insert(transitions(19, rng), np.ones(19))
    assert table.refusal(8) == wire.REFUSAL_NOT_READY  # 19 < this table's share of min_fill (20)
    table.insert(transitions(1, rng), np.ones(1))
    assert table.refusal(8) is None  # positive control
    while table.refusal(8) is None:
        table.sample(8, rng)
    assert table.refusal(8) == wire.REFUSAL_RATE_LIMITED
    assert table.limiter.samples > 0 and table.limiter.inserts == 20


def test_one_sampling_path_gives_the_single_store_weights() -> None:
    replay = ReplayConfig(capacity=500, shards=1, alpha=0.6, eps=1e-3, rows_per_transition=2.0)  # random maps
    table = ReplayTable(replay, SHAPE, tables=1, batch_size=32)
    rng = np.random.default_rng(3)
    td = rng.exponential(size=300)
    table.insert(transitions(300, rng), td)
    beta = 0.7
    batch = combine([table.sample(32, np.random.default_rng(1))], beta)
    mass = (td + 1e-3) ** 0.6  # what a proportional store holds for |TD|: eps added, then alpha
    p = mass / mass.sum()
    slot = batch.ids % 500
    np.testing.assert_allclose(batch.probabilities, p[slot], rtol=1e-10)
    want = (300 * p[slot]) ** -beta / (300 * p.min()) ** -beta
    np.testing.assert_allclose(batch.weights, want, rtol=1e-5)
    applied = table.update(batch.ids, np.zeros(32))
    assert applied == 32 and np.allclose(table.store.priorities(batch.ids), 1e-3**0.6)
