"""The prioritized replay store, each behaviour checked against a plain numpy reference."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from common.protocol.transition import TransitionBatch
from replay.store import PrioritizedStore, importance_weights, storage_bytes, td_priorities
from replay.sumtree import PriorityTree, _set_paths

N_WATER, N_AGENTS, GRID = 13, 3, (6, 5)
P_THRESHOLD = 1e-3  # chi-square p-value below which sampling frequencies are declared wrong


def random_cells(n: int, n_agents: int, rng: np.random.Generator) -> np.ndarray:
    rows, cols = rng.integers(0, GRID[0], (n, n_agents)), rng.integers(0, GRID[1], (n, n_agents))
    return np.stack([rows, cols], axis=-1).astype(np.int16)


def random_batch(n: int, rng: np.random.Generator, n_water: int = N_WATER,
                 n_agents: int = N_AGENTS) -> TransitionBatch:
    return TransitionBatch(
        uncertainty=rng.random((n, n_water)).astype(np.float16),
        cells=random_cells(n, n_agents, rng),
        agent=rng.integers(0, n_agents, n).astype(np.int16),
        action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.normal(size=n).astype(np.float32),
        next_uncertainty=rng.random((n, n_water)).astype(np.float16),
        next_cells=random_cells(n, n_agents, rng),
        discount=rng.choice([0.0, 0.99], n).astype(np.float32),
        safe=rng.integers(0, 256, n).astype(np.uint8),
        next_safe=rng.integers(0, 256, n).astype(np.uint8),
        demo=rng.integers(0, 2, n).astype(np.uint8),
    )


EPS = 1e-6  # the store's default eps, which it adds to every |TD| it is given


def scaled(td_abs, alpha: float = 0.4) -> np.ndarray:
    """What the store keeps for ``|TD|``: ``(|TD| + eps)**alpha``."""
    return (np.asarray(td_abs, dtype=np.float64) + EPS) ** alpha


def make_store(capacity: int = 64, **kwargs) -> PrioritizedStore:
    return PrioritizedStore(capacity, N_WATER, N_AGENTS, grid_shape=GRID, seed=0, **kwargs)


def filled_store(n: int, capacity: int, seed: int = 1, alpha: float = 0.4):
    rng = np.random.default_rng(seed)
    store = make_store(capacity, alpha=alpha)
    batch = random_batch(n, rng)
    priorities = rng.exponential(size=n) + 1e-3
    ids = store.insert(batch, priorities)
    return store, batch, priorities, ids


def sample_counts(store: PrioritizedStore, ids: np.ndarray, draws: int, batch_size: int = 64) -> np.ndarray:
    rng = np.random.default_rng(123)
    got = np.concatenate([store.sample_indices(batch_size, rng)[0] for _ in range(draws // batch_size)])
    position = {int(i): k for k, i in enumerate(ids)}
    return np.bincount([position[int(i)] for i in got], minlength=len(ids))


def assert_states_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


# ----------------------------------------------------------------------------------------------------------
# Sampling


def test_sampling_frequencies_match_priorities_to_the_alpha():
    store, _, priorities, ids = filled_store(40, capacity=64)  # 24 empty slots must never come up
    expected = scaled(priorities) / np.sum(scaled(priorities))
    counts = sample_counts(store, ids, draws=64 * 800)
    assert counts.sum() == 64 * 800
    assert stats.chisquare(counts, expected * counts.sum()).pvalue > P_THRESHOLD


def test_sample_indices_is_the_stratified_inverse_cdf():
    store, _, priorities, ids = filled_store(200, capacity=256, seed=5)
    mass = scaled(priorities)
    for seed in range(5):
        got_ids, got_p = store.sample_indices(64, np.random.default_rng(seed))
        # Reference: one uniform draw per equal segment of the total mass, looked up in the cumulative sum.
        u = (np.arange(64) + np.random.default_rng(seed).random(64)) * (mass.sum() / 64)
        want = np.searchsorted(np.cumsum(mass), u, side="right")
        assert np.array_equal(got_ids, ids[want])
        np.testing.assert_allclose(got_p, mass[want] / mass.sum(), rtol=1e-12)


def sample(store: PrioritizedStore, count: int, beta: float, rng: np.random.Generator | None = None):
    """What a learner gets of ``count`` draws from one store, as a shard answers and ``combine`` weighs them:
    the ids and probabilities the store draws, its transitions for them, and their importance weights."""
    ids, probabilities = store.sample_indices(count, rng)
    weights = importance_weights(probabilities, store.size, store.min_probability, beta)
    return SimpleNamespace(ids=ids, probabilities=probabilities, weights=weights, transitions=store.get(ids))


def test_equal_priorities_and_full_batch_samples_every_item_once():
    store = make_store(32)
    ids = store.insert(random_batch(32, np.random.default_rng(0)), np.full(32, 0.5))
    got, _ = store.sample_indices(32, np.random.default_rng(9))
    assert np.array_equal(np.sort(got), np.sort(ids))


def test_probabilities_match_priorities():
    store, _, priorities, ids = filled_store(50, capacity=50)
    sampled = sample(store, 64, 0.6)
    position = np.searchsorted(ids, sampled.ids)
    np.testing.assert_allclose(sampled.probabilities, scaled(priorities[position]) / np.sum(scaled(priorities)),
                               rtol=1e-12)


def test_sample_fetches_the_stored_transitions():
    store, batch, _, ids = filled_store(30, capacity=32)
    sampled = sample(store, 64, 1.0)
    want = batch.take(np.searchsorted(ids, sampled.ids))
    for name in TransitionBatch.field_names():
        assert np.array_equal(getattr(sampled.transitions, name), getattr(want, name)), name
    sampled.transitions.validate(N_WATER, N_AGENTS, GRID)


@pytest.mark.parametrize("beta", [0.0, 0.6, 1.0])
def test_weights_match_the_formula(beta):
    store, _, priorities, ids = filled_store(70, capacity=100)
    sampled = sample(store, 64, beta)
    mass = scaled(priorities)
    p_all = mass / mass.sum()
    p = p_all[np.searchsorted(ids, sampled.ids)]
    w = (len(ids) * p) ** -beta
    w_max = (len(ids) * p_all.min()) ** -beta
    assert sampled.weights.dtype == np.float32
    np.testing.assert_allclose(sampled.weights, w / w_max, rtol=1e-6)
    assert np.all(sampled.weights <= 1.0)


def test_importance_weights_normalise_across_shards():
    rng = np.random.default_rng(2)
    p = rng.random(10) * 1e-3
    w = importance_weights(p, n_total=5000, min_probability=1e-5, beta=0.7)
    np.testing.assert_allclose(w, (5000 * p) ** -0.7 / (5000 * 1e-5) ** -0.7, rtol=1e-6)
    with pytest.raises(ValueError, match="beta"):
        importance_weights(p, 5000, 1e-5, beta=float("nan"))
    with pytest.raises(ValueError, match="min_probability"):
        importance_weights(p, 5000, 0.0, beta=0.5)


def test_empty_slots_are_never_sampled_even_with_extreme_priorities():
    rng = np.random.default_rng(11)
    store = make_store(1000, alpha=1.0)
    ids = store.insert(random_batch(700, rng), 10.0 ** rng.uniform(-6, 6, 700))
    got = np.concatenate([store.sample_indices(64, rng)[0] for _ in range(200)])
    assert np.all(np.isin(got, ids))


def test_a_store_of_one_slot():
    store = make_store(1)
    rng = np.random.default_rng(0)
    store.insert(random_batch(1, rng), np.array([2.0]))
    newest = store.insert(random_batch(1, rng))
    sampled = sample(store, 4, 1.0)
    assert np.array_equal(sampled.ids, np.repeat(newest, 4))
    np.testing.assert_array_equal(sampled.probabilities, 1.0)
    np.testing.assert_array_equal(sampled.weights, 1.0)


def test_sampling_an_empty_store_is_refused():
    with pytest.raises(ValueError, match="empty"):
        sample(make_store(), 8, 0.5)


# ----------------------------------------------------------------------------------------------------------
# Priorities


def test_updated_priorities_change_sampling_frequencies():
    store, _, priorities, ids = filled_store(20, capacity=32)
    rng = np.random.default_rng(4)
    new = rng.exponential(size=10) * 5 + 1e-3
    assert store.update_priorities(ids[:10], new) == 10
    current = priorities.copy()
    current[:10] = new
    np.testing.assert_allclose(store.priorities(ids), scaled(current), rtol=1e-12)
    counts = sample_counts(store, ids, draws=64 * 500)
    assert stats.chisquare(counts, scaled(current) / np.sum(scaled(current)) * counts.sum()).pvalue > P_THRESHOLD
    # A strong change the old distribution would fail the test for.
    old_expected = scaled(priorities) / np.sum(scaled(priorities)) * counts.sum()
    store.update_priorities(ids[:1], np.array([1e4]))
    counts = sample_counts(store, ids, draws=64 * 100)
    assert stats.chisquare(counts, old_expected / 5).pvalue < P_THRESHOLD


def test_repeated_id_in_an_update_keeps_the_last_priority():
    store, _, _, ids = filled_store(8, capacity=8)
    store.update_priorities(np.array([ids[3], ids[3], ids[3]]), np.array([1.0, 2.0, 3.0]))
    assert store.priorities(ids[3:4])[0] == pytest.approx(scaled(3.0))


def test_new_items_get_the_current_max_priority():
    store = make_store(16)
    rng = np.random.default_rng(0)
    first = store.insert(random_batch(3, rng))
    np.testing.assert_array_equal(store.priorities(first), 1.0)  # empty store: priority 1
    given = store.insert(random_batch(4, rng), np.array([0.2, 7.0, 3.0, 0.5]))
    assert store.max_priority == pytest.approx(scaled(7.0))
    later = store.insert(random_batch(5, rng))
    np.testing.assert_allclose(store.priorities(later), scaled(7.0), rtol=1e-12)
    # The max is over what is stored now: lower the largest ones and new items follow.
    lowered = np.concatenate([given[1:2], later])
    store.update_priorities(lowered, np.full(len(lowered), 0.1))
    assert store.max_priority == pytest.approx(scaled(3.0))
    np.testing.assert_allclose(store.priorities(store.insert(random_batch(2, rng))), scaled(3.0), rtol=1e-12)


def test_stale_ids_are_dropped_and_never_reach_the_newcomer():
    store, _, _, ids = filled_store(8, capacity=8)
    rng = np.random.default_rng(3)
    newer = store.insert(random_batch(3, rng), np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(newer % 8, ids[:3] % 8)  # same slots, new generation
    assert store.update_priorities(ids, np.full(8, 100.0)) == 5
    np.testing.assert_allclose(store.priorities(newer), scaled(np.array([1.0, 2.0, 3.0])), rtol=1e-12)
    with pytest.raises(ValueError, match="stale"):
        store.get(ids[:1])


def test_ids_never_issued_are_refused():
    store, _, _, ids = filled_store(5, capacity=8)
    for bad in ([-1], [6], [ids[0] + 8], [3.0]):
        with pytest.raises(ValueError, match="ids"):
            store.update_priorities(np.array(bad), np.ones(1))


def test_sumtree_totals_match_numpy_after_many_updates():
    rng = np.random.default_rng(8)
    tree = PriorityTree(1000)
    reference = np.zeros(1000)
    for _ in range(300):
        slots = rng.choice(1000, size=rng.integers(1, 80), replace=False)
        values = rng.exponential(size=slots.size) * 10.0 ** rng.integers(-3, 4)
        tree.set(slots, values)
        reference[slots] = values
    assert tree.total == pytest.approx(reference.sum(), rel=1e-12)
    assert tree.min == reference[reference > 0].min()
    assert tree.max == reference.max()
    tree.set_all(reference[:500])
    assert tree.total == pytest.approx(reference[:500].sum(), rel=1e-12)


@pytest.mark.parametrize("capacity", [1, 2, 37, 1000, 4096])
def test_sumtree_kernels_match_their_numpy_twins(capacity):
    """The numba ``set``/``find`` against the level-by-level numpy ``set_reference``/``find_reference``: the
    same trees bit for bit, the same slots, on random batches that also empty slots (value 0)."""
    rng = np.random.default_rng(capacity)
    fast, slow = PriorityTree(capacity), PriorityTree(capacity)
    for _ in range(200):
        size = int(rng.integers(1, max(2, capacity // 20) + 1))
        slots = rng.choice(capacity, size=min(size, capacity), replace=False)
        values = rng.exponential(size=slots.size) * 10.0 ** rng.integers(-3, 4)
        values[rng.random(slots.size) < 0.1] = 0.0
        # the kernel itself: ``set`` hands batches over 1/16 of the leaves to the numpy path
        _set_paths(fast._sum, fast._min, fast._max, fast.leaves, slots.astype(np.int64), values)
        slow.set_reference(slots, values)
        for a, b in ((fast._sum, slow._sum), (fast._min, slow._min), (fast._max, slow._max)):
            np.testing.assert_array_equal(a, b)
        if fast.total > 0:
            mass = np.concatenate([rng.random(64) * fast.total, [0.0, np.nextafter(fast.total, 0)]])
            found = fast.find(mass)
            np.testing.assert_array_equal(found, slow.find_reference(mass))
            assert np.all(fast.values(found) > 0)



@pytest.mark.parametrize("capacity", [1, 5, 8, 13])
def test_a_mass_on_a_boundary_goes_to_the_slot_that_starts_there(capacity: int) -> None:
    """Slot ``i`` covers ``[prefix_i, prefix_i + p_i)``: a mass equal to a prefix sum belongs to the slot that
    starts there, never the one that ends there (integer priorities: every prefix sum exact in float64). The
    oracle is numpy's ``searchsorted(..., side="right")`` on the cumulative sums, skipping empty slots."""
    rng = np.random.default_rng(capacity)
    tree = PriorityTree(capacity)
    values = rng.integers(0, 5, capacity).astype(np.float64)
    values[rng.integers(capacity)] = 3.0  # at least one slot with mass
    tree.set(np.arange(capacity), values)
    ends = np.cumsum(values)
    starts = ends - values
    mass = np.unique(starts[values > 0])  # each non-empty slot's first point, exactly
    expected = np.searchsorted(ends, mass, side="right")
    assert np.all(values[expected] > 0) and np.array_equal(expected, np.flatnonzero(values > 0))
    np.testing.assert_array_equal(tree.find(mass), expected)
    np.testing.assert_array_equal(tree.find_reference(mass), expected)
    # positive control: the slot that ends at a boundary is another one wherever a boundary follows a slot
    before = np.searchsorted(ends, mass, side="left")
    assert capacity == 1 or np.any(before != expected) or not np.any(mass > 0)

def test_store_totals_match_numpy_after_many_updates():
    store, _, priorities, ids = filled_store(300, capacity=300)
    rng = np.random.default_rng(6)
    current = priorities.copy()
    for _ in range(200):
        pick = rng.choice(300, size=64, replace=False)
        new = rng.exponential(size=64) + 1e-6
        store.update_priorities(ids[pick], new)
        current[pick] = new
    assert store.total_priority == pytest.approx(np.sum(scaled(current)), rel=1e-12)
    assert store.min_priority == pytest.approx(np.min(scaled(current)), rel=1e-15)
    assert store.max_priority == pytest.approx(np.max(scaled(current)), rel=1e-15)


# ----------------------------------------------------------------------------------------------------------
# Capacity and contents


@pytest.mark.parametrize("sizes", [[10, 10, 10, 10, 10], [7, 64], [100], [1] * 70, [25, 50, 3]])
def test_wraparound_keeps_the_newest_capacity_transitions(sizes):
    capacity = 48
    store = make_store(capacity)
    rng = np.random.default_rng(sum(sizes))
    batches, all_ids = [], []
    for n in sizes:
        batch = random_batch(n, rng)
        batches.append(batch)
        all_ids.append(store.insert(batch, rng.random(n) + 0.1))
    everything = TransitionBatch.concatenate(batches)
    ids = np.concatenate(all_ids)
    n_total = len(ids)
    assert store.size == min(capacity, n_total)
    assert len(np.unique(ids)) == n_total  # every id ever issued is distinct
    newest = np.arange(max(0, n_total - capacity), n_total)
    got = store.get(ids[newest])
    for name in TransitionBatch.field_names():
        assert getattr(got, name).tobytes() == getattr(everything, name)[newest].tobytes(), name
    # Every older id is stale: updates are dropped.
    older = ids[: max(0, n_total - capacity)]
    assert store.update_priorities(older, np.ones(len(older))) == 0
    assert store.update_priorities(ids[newest], np.ones(len(newest))) == len(newest)


def test_bad_transitions_are_refused_and_the_store_is_unchanged():
    store, _, _, _ = filled_store(20, capacity=32)
    before = store.state_dict()
    rng = np.random.default_rng(0)

    def spoiled(name, value):
        batch = random_batch(4, rng)
        setattr(batch, name, value(getattr(batch, name)))
        return batch

    cases = {
        "reward": spoiled("reward", lambda r: np.where(np.arange(4) == 2, np.nan, r).astype(np.float32)),
        "uncertainty": spoiled("uncertainty", lambda u: u.astype(np.float32)),
        "next_uncertainty": spoiled("next_uncertainty", lambda u: u[:, :-1]),
        "cells": spoiled("cells", lambda c: c + np.int16(GRID[0])),
        "action": spoiled("action", lambda a: np.full_like(a, 8)),
        "agent": spoiled("agent", lambda a: a[:3]),
        "discount": spoiled("discount", lambda d: d + np.float32(1.5)),
    }
    for field, batch in cases.items():
        with pytest.raises(ValueError, match=field):
            store.insert(batch, np.ones(4))
    for bad in (np.array([1.0, -1e-9, 1.0, 1.0]), np.array([1.0, -2.0, 1.0, 1.0]), np.array([np.nan] * 4),
                np.array([np.inf] * 4), np.ones(3), np.ones((4, 1))):
        with pytest.raises(ValueError, match="priorities"):
            store.insert(random_batch(4, rng), bad)
    with pytest.raises(ValueError, match="batch"):
        store.insert({"reward": np.zeros(4)})  # type: ignore[arg-type]
    assert_states_equal(before, store.state_dict())


def test_bad_priority_updates_are_refused_and_the_store_is_unchanged():
    store, _, _, ids = filled_store(20, capacity=32)
    before = store.state_dict()
    for bad in (np.array([1.0, -1.0]), np.array([np.nan, 1.0]), np.ones(3)):
        with pytest.raises(ValueError, match="priorities"):
            store.update_priorities(ids[:2], bad)
    with pytest.raises(ValueError, match="ids"):
        store.update_priorities(np.array([ids[0], 10_000]), np.ones(2))
    assert_states_equal(before, store.state_dict())


def test_inserting_an_empty_batch_changes_nothing():
    store, _, _, _ = filled_store(5, capacity=8)
    before = store.state_dict()
    assert store.insert(random_batch(0, np.random.default_rng(0)), np.ones(0)).shape == (0,)
    assert_states_equal(before, store.state_dict())


# ----------------------------------------------------------------------------------------------------------
# Snapshots


@pytest.mark.parametrize("n", [0, 13, 70])
def test_state_dict_round_trip(n):
    rng = np.random.default_rng(n)
    store = make_store(32)
    halves = (n // 2, n - n // 2)
    ids = np.concatenate([store.insert(random_batch(k, rng), rng.random(k) + 0.1) for k in halves])
    state = store.state_dict()
    assert all(isinstance(v, np.ndarray | int | float) for v in state.values())
    copy = make_store(32)
    copy.insert(random_batch(5, rng))  # contents to be replaced
    copy.load_state_dict(state)
    assert_states_equal(state, copy.state_dict())
    assert copy.total_priority == pytest.approx(store.total_priority, rel=1e-12)
    if n:
        live = ids[-min(n, 32):]
        a, b = sample(store, 16, 0.5, np.random.default_rng(1)), sample(copy, 16, 0.5, np.random.default_rng(1))
        assert np.array_equal(a.ids, b.ids) and np.array_equal(a.weights, b.weights)
        # Ids issued before the snapshot keep working, and later inserts keep the generations going.
        assert copy.update_priorities(live, np.ones(len(live))) == len(live)
        newer = copy.insert(random_batch(40, rng))
        assert copy.update_priorities(live, np.ones(len(live))) == 0
        assert len(np.intersect1d(newer, ids)) == 0


def test_load_state_dict_refuses_a_bad_state_without_half_loading():
    source, _, _, _ = filled_store(20, capacity=32, seed=2)
    target, _, _, _ = filled_store(10, capacity=32, seed=3)
    before = target.state_dict()
    good = source.state_dict()

    def broken(**changes):
        state = dict(good)
        state.update(changes)
        return state

    bad_uncertainty = good["uncertainty_rows"].copy()
    bad_uncertainty[-1, 0] = np.float16(np.nan)
    falling_key = good["row_key"].copy()
    falling_key[5] = falling_key[4] - 1
    beyond = good["next_uncertainty_row"].copy()
    beyond[-1] = good["rows_written"] - good["row_key"][-1]  # the row after the last one written
    cases = {
        "capacity": broken(capacity=64),
        "alpha": broken(alpha=0.6),
        "n_water": broken(n_water=N_WATER + 1),
        "size": broken(size=40),
        "cursor": broken(cursor=3),
        "writes": broken(writes=good["writes"].astype(np.int32)),
        "priorities_alpha": broken(priorities_alpha=-good["priorities_alpha"]),
        "reward": broken(reward=good["reward"][:-1]),
        "uncertainty_rows": broken(uncertainty_rows=bad_uncertainty),
        "row_key": broken(row_key=falling_key),
        "next_uncertainty_row": broken(next_uncertainty_row=beyond),
        "rows_written": broken(rows_written=-1),
        "row_capacity": broken(row_capacity=good["row_capacity"] + 1),
        "version": broken(version=2),
        "discount": {k: v for k, v in good.items() if k != "discount"},
        "extra": broken(extra=np.zeros(1)),
    }
    for field, state in cases.items():
        with pytest.raises(ValueError, match=field):
            target.load_state_dict(state)
    assert_states_equal(before, target.state_dict())


# ----------------------------------------------------------------------------------------------------------
# Each fleet step stored once: the maps as shared rows


def actor_batch(rng: np.random.Generator, lakes: int, steps: int, n_step: int, n_water: int = N_WATER,
                n_agents: int = N_AGENTS) -> TransitionBatch:
    """What an actor sends: ``steps`` fleet steps of ``lakes`` lakes, each boat's transition from its lake's
    map at step t to the map at t + n_step (so a step's boats share a map, and a map is a later step's next
    map)."""
    maps = rng.random((lakes, steps + n_step, n_water)).astype(np.float16)
    n = lakes * steps * n_agents
    batch = random_batch(n, rng, n_water, n_agents)
    lake, step = np.divmod(np.arange(n) // n_agents, steps)
    batch.uncertainty, batch.next_uncertainty = maps[lake, step], maps[lake, step + n_step]
    return batch


class ReferenceRowStore:
    """The shared-row store's contract, kept the slow way: every item with its own copy of its maps, and the
    rule spelled out. An insert writes its distinct maps (equal bits: one row) in the order its items first
    refer to them; the ring keeps the newest ``row_capacity`` rows; an item lives while it is among the newest
    ``capacity`` items and neither it nor a later item of its insert refers to a row that has left the ring.
    An insert of more items than the capacity or more distinct maps than the ring goes in as consecutive
    inserts of ``min(capacity, row_capacity // 2)`` items."""

    def __init__(self, capacity: int, row_capacity: int) -> None:
        self.capacity, self.row_capacity = capacity, row_capacity
        self.items: list[tuple[TransitionBatch, int, list[int]]] = []  # (one transition, its id, the row
        self.written = 0  # numbers it and the later items of its insert refer to)

    def insert(self, batch: TransitionBatch, ids: np.ndarray) -> None:
        distinct = {row.tobytes() for row in np.concatenate([batch.uncertainty, batch.next_uncertainty])}
        if len(batch) > self.capacity or len(distinct) > self.row_capacity:
            part = max(1, min(self.capacity, self.row_capacity // 2))
            for lo in range(0, len(batch), part):
                index = np.arange(lo, min(lo + part, len(batch)))
                self._insert(batch.take(index), ids[index])
        else:
            self._insert(batch, ids)

    def _insert(self, batch: TransitionBatch, ids: np.ndarray) -> None:
        number: dict[bytes, int] = {}
        refs = []
        for k in range(len(batch)):
            mine = []
            for row in (batch.uncertainty[k], batch.next_uncertainty[k]):
                if row.tobytes() not in number:
                    number[row.tobytes()] = self.written + len(number)
                mine.append(number[row.tobytes()])
            refs.append(mine)
        self.written += len(number)
        for k in range(len(batch)):
            later = [r for j in range(k, len(batch)) for r in refs[j]]
            self.items.append((batch.take(np.array([k])), int(ids[k]), later))

    def live(self) -> list[tuple[TransitionBatch, int]]:
        newest = self.items[-self.capacity:]
        return [(t, i) for t, i, refs in newest if min(refs) >= self.written - self.row_capacity]

    def dead_ids(self) -> list[int]:
        alive = {i for _, i in self.live()}
        return [i for _, i, _ in self.items if i not in alive]


@pytest.mark.parametrize("rows_per_transition, seed", [(2.0, 0), (0.5, 1), (0.3, 2), (0.1, 3), (0.05, 4)])
def test_shared_rows_keep_what_the_reference_keeps(rows_per_transition, seed):
    rng = np.random.default_rng(seed)
    store = make_store(40, rows_per_transition=rows_per_transition)
    reference = ReferenceRowStore(store.capacity, store.row_capacity)
    for _ in range(30):
        if rng.random() < 0.7:
            batch = actor_batch(rng, lakes=int(rng.integers(1, 4)), steps=int(rng.integers(1, 4)), n_step=2)
        else:  # maps nobody shares (a sample's, a flooder's), now and then one repeated
            batch = random_batch(int(rng.integers(1, 12)), rng)
            batch.next_uncertainty[0] = batch.uncertainty[-1]
        priorities = rng.random(len(batch)) + 0.1
        ids = store.insert(batch, priorities)
        reference.insert(batch, ids)
        live = reference.live()
        assert store.size == len(live)
        if live:
            got = store.get(np.array([i for _, i in live]))
            want = TransitionBatch.concatenate([t for t, _ in live])
            for name in TransitionBatch.field_names():
                assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), name
        dead = np.array(reference.dead_ids(), dtype=np.int64)
        assert store.update_priorities(dead, np.ones(len(dead))) == 0  # gone, and not brought back
        assert store.rows <= store.row_capacity
        if live:  # sampling only ever finds live items
            sampled, _ = store.sample_indices(64, rng)
            assert set(sampled.tolist()) <= {i for _, i in live}
    if rows_per_transition == 2.0:  # a ring of twice the capacity: plain FIFO, nothing evicted early
        assert store.size == store.capacity


def test_a_decoded_message_is_stored_as_the_rows_it_carried():
    from common.protocol import wire

    rng = np.random.default_rng(5)
    batch = actor_batch(rng, lakes=5, steps=3, n_step=3)  # 45 transitions (3 boats), 5 x 6 distinct maps
    shape = wire.BatchShape(N_WATER, N_AGENTS, GRID)
    message = wire.decode(wire.encode(wire.Transitions(1, 0, 0, np.ones(len(batch), np.float32), batch)),
                          wire.Transitions, shape=shape)
    assert message.batch.map_rows is not None and len(message.batch.map_rows.rows) == 30
    store = make_store(100, rows_per_transition=0.5)
    ids = store.insert(message.batch, message.priorities, validated=True)
    assert store.rows == 30 and store.size == 45
    got = store.get(ids)
    for name in TransitionBatch.field_names():
        assert getattr(got, name).tobytes() == getattr(batch, name).tobytes(), name


def test_storage_cost_of_the_lake():
    # 58x38 Ypacarai map: 827 water cells, 4 boats. An actor's message of the defaults (5 lakes x ~3 steps,
    # 3-step returns) has at most 2 / 4 + 4 / 64 distinct maps a transition, the rows a table keeps: under
    # 1,100 bytes a transition, 1e6 transitions in under 1.1 GiB (3.4 KB and 3.2 GiB when every transition
    # kept its own two maps).
    from common.config import TrainConfig
    from replay.table import rows_per_transition

    config = TrainConfig()
    rows = rows_per_transition(config.replay, config.env.n_agents, config.distributed.message_size)
    assert rows == 2 / 4 + 4 / 64
    assert storage_bytes(1_000_000, 827, 4, rows) / 1_000_000 <= 1100
    assert storage_bytes(1_000_000, 827, 4, rows) < 1.1 * 2**30
    store = PrioritizedStore(1000, 827, 4, rows_per_transition=rows)
    assert store.nbytes == storage_bytes(1000, 827, 4, rows)
    rng = np.random.default_rng(0)
    while store.size < store.capacity and store.rows < store.row_capacity - 40:  # actors' messages fill it
        store.insert(actor_batch(rng, lakes=5, steps=3, n_step=3, n_water=827, n_agents=4))
    for _ in range(40):  # ... and go on: it stays full, the old items going FIFO
        store.insert(actor_batch(rng, lakes=5, steps=3, n_step=3, n_water=827, n_agents=4))
        assert store.size >= 0.95 * store.capacity


def test_the_store_adds_eps_once_to_the_td_it_is_given():
    store = make_store(8, eps=0.01, alpha=0.5)
    ids = store.insert(random_batch(3, np.random.default_rng(0)), np.array([0.0, 1.0, 4.0]))
    np.testing.assert_allclose(store.priorities(ids), np.array([0.01, 1.01, 4.01]) ** 0.5, rtol=1e-12)
    store.update_priorities(ids[:1], np.array([0.0]))  # a TD of exactly 0 keeps the item sampleable
    assert store.priorities(ids[:1])[0] == pytest.approx(0.01**0.5)
    with pytest.raises(ValueError, match="priorities: must be >= 0"):
        store.update_priorities(ids[:1], np.array([-0.5]))


def test_td_priorities_add_eps():
    np.testing.assert_allclose(td_priorities(np.array([-2.0, 0.0, 0.5]), 1e-6), [2.000001, 1e-6, 0.500001])


def test_the_insert_kernels_match_their_numpy_twins():
    """The one-pass renumbering of an insert's rows (item order of first reference) and its suffix minimum
    against their numpy twins, on random references with shared, repeated and unused rows."""
    from common.protocol.transition import MapRows
    from replay.store import (
        _rows_in_item_order,
        _rows_in_item_order_reference,
        _suffix_min_of_pairs,
        _suffix_min_of_pairs_reference,
    )

    rng = np.random.default_rng(8)
    in_place = 0
    for _ in range(300):
        n_rows, n = int(rng.integers(1, 20)), int(rng.integers(1, 30))
        rows = rng.random((n_rows, 5)).astype(np.float16)
        if rng.random() < 0.3:  # an unshared sample's layout: item k's maps are rows 2k and 2k+1
            n_rows = 2 * n
            rows = rng.random((n_rows, 5)).astype(np.float16)
            u, nu = np.arange(0, n_rows, 2, dtype=np.int32), np.arange(1, n_rows, 2, dtype=np.int32)
        else:
            u, nu = (rng.integers(0, n_rows, n).astype(np.int32) for _ in range(2))
        maps = MapRows(rows, u, nu)
        fast, slow = _rows_in_item_order(maps), _rows_in_item_order_reference(maps)
        assert fast[0].tobytes() == slow[0].tobytes() and fast[0].shape == slow[0].shape
        assert np.array_equal(fast[1], slow[1]) and np.array_equal(fast[2], slow[2])
        in_place += fast[0] is rows
        assert np.array_equal(_suffix_min_of_pairs(fast[1], fast[2]), _suffix_min_of_pairs_reference(fast[1], fast[2]))
    assert in_place  # the no-copy case was met


@pytest.mark.parametrize("seed", range(3))
def test_decoded_messages_stored_as_one_batch_leave_the_store_as_one_at_a_time(seed: int) -> None:
    """A shard inserts the messages queued together as their concatenation. That concatenation keeps the
    rows they carried (nothing gathered), reads back as the messages' transitions one after the other, and
    leaves the store in the state (items, rows, keys, trees, generations) that inserting them one at a time
    leaves, through many wraps of the items and the rows."""
    from common.protocol import wire

    rng = np.random.default_rng(seed)
    shape = wire.BatchShape(N_WATER, N_AGENTS, GRID)
    one_by_one, grouped = make_store(96, rows_per_transition=0.5), make_store(96, rows_per_transition=0.5)
    for _ in range(12):
        messages = []
        for _ in range(int(rng.integers(1, 4))):
            batch = actor_batch(rng, lakes=int(rng.integers(1, 3)), steps=int(rng.integers(1, 4)), n_step=2)
            payload = wire.encode(wire.Transitions(0, 0, 0, rng.random(len(batch)).astype(np.float32), batch))
            messages.append(wire.decode(payload, wire.Transitions, shape=shape))
        for m in messages:
            one_by_one.insert(m.batch, m.priorities.astype(np.float64), validated=True)
        joined = TransitionBatch.concatenate([m.batch for m in messages])
        assert joined.map_rows is not None and "uncertainty" not in vars(joined)
        assert len(joined.map_rows.rows) == sum(len(m.batch.map_rows.rows) for m in messages)
        eager = TransitionBatch.concatenate([TransitionBatch(**{f: getattr(m.batch, f) for f in
                                                                TransitionBatch.field_names()}) for m in messages])
        assert eager.map_rows is None  # the positive control: plain batches concatenate field by field
        for name in TransitionBatch.field_names():
            assert getattr(joined, name).tobytes() == getattr(eager, name).tobytes(), name
        grouped.insert(joined, np.concatenate([m.priorities for m in messages]).astype(np.float64))
        assert_states_equal(one_by_one.state_dict(), grouped.state_dict())
    assert one_by_one.state_dict()["rows_written"] > one_by_one.row_capacity  # the rows wrapped


def test_an_actors_message_carries_its_rows_in_the_order_the_store_keeps_them() -> None:
    """The encoder writes a message's shared rows in the order its transitions first refer to them, which is
    the store's order: the store writes them as they came (no reordering gather). A batch whose rows come
    in another order is reordered (the positive control)."""
    from common.protocol import wire
    from common.protocol.transition import MapRows
    from replay.store import _rows_in_item_order

    rng = np.random.default_rng(9)
    batch = actor_batch(rng, lakes=3, steps=4, n_step=2)
    shape = wire.BatchShape(N_WATER, N_AGENTS, GRID)
    message = wire.decode(wire.encode(wire.Transitions(1, 0, 0, np.ones(len(batch), np.float32), batch)),
                          wire.Transitions, shape=shape)
    maps = message.batch.map_rows
    rows, u, nu = _rows_in_item_order(maps)
    assert rows is maps.rows and np.array_equal(u, maps.uncertainty_row)
    flipped = MapRows(maps.rows[::-1], len(maps.rows) - 1 - maps.uncertainty_row,
                      len(maps.rows) - 1 - maps.next_uncertainty_row)
    rows, u, nu = _rows_in_item_order(flipped)
    assert rows is not flipped.rows and np.array_equal(rows, maps.rows) and np.array_equal(u, maps.uncertainty_row)
