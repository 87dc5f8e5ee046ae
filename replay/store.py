"""Proportional prioritized replay (Schaul et al. 2016): the store one replay shard holds.

Transitions live in preallocated numpy columns with ``TransitionBatch``'s dtypes, written FIFO into
``capacity`` slots. Slot ``i`` has priority ``p_i = |TD_i| + eps``: actors and the learner give ``|TD|`` and
the store adds its ``eps`` (the one place it is added), so no transition has priority 0. It is
sampled with probability ``P(i) = p_i**alpha / sum_j p_j**alpha``; the store keeps ``p_i**alpha`` in a
sum / min / max tree (``replay.sumtree``). A batch is sampled stratified: the total mass is cut into
``batch_size`` equal segments and one uniform draw is taken in each. Importance weights are
``w_i = (N * P(i))**-beta / max_j w_j``, the max coming from the smallest stored probability.

Item ids are ``generation * capacity + slot``; a slot's generation counts its overwrites, so an id names one
transition and goes stale when its slot is overwritten. Priority updates for stale ids are dropped.

Everything that changes the store validates its whole input first and raises ``ValueError`` naming the field;
a refused call leaves the store as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.protocol.transition import TransitionBatch
from replay.sumtree import PriorityTree

STATE_VERSION = 2  # 2: safe-heading masks and the demonstration flag
_SCALARS = ("version", "capacity", "n_water", "n_agents", "alpha", "eps", "size", "cursor")


@dataclass
class SampledBatch:
    """A prioritized sample of ``B`` transitions."""

    ids: np.ndarray  # (B,) int64 item ids, for update_priorities
    probabilities: np.ndarray  # (B,) float64, P(i) = p_i**alpha / total within this store
    weights: np.ndarray  # (B,) float32 importance weights in (0, 1]
    transitions: TransitionBatch


def importance_weights(
    probabilities: np.ndarray, n_total: int, min_probability: float, beta: float
) -> np.ndarray:
    """Importance-sampling weights ``(N * P(i))**-beta / (N * P_min)**-beta``.

    probabilities: ``(B,)`` sampling probabilities P(i) in (0, 1]; n_total: transitions the probabilities are
    over (N, summed over shards for a global normalisation); min_probability: the smallest P over those N
    transitions; beta: exponent >= 0. Returns ``(B,)`` float32, 1 for the least likely transition.
    """
    probabilities = np.asarray(probabilities, dtype=np.float64)
    if not (isinstance(beta, int | float) and math.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta: must be a finite number >= 0 (got {beta!r})")
    if not (isinstance(n_total, int | np.integer) and n_total >= 1):
        raise ValueError(f"n_total: must be an integer >= 1 (got {n_total!r})")
    if not (math.isfinite(min_probability) and 0 < min_probability <= 1):
        raise ValueError(f"min_probability: must be in (0, 1] (got {min_probability!r})")
    if probabilities.size and not (np.all(probabilities > 0) and np.all(probabilities <= 1)):
        raise ValueError("probabilities: must lie in (0, 1]")
    weights = np.power(n_total * probabilities, -beta) / np.power(n_total * min_probability, -beta)
    return weights.astype(np.float32)


def td_priorities(td_errors: np.ndarray, eps: float) -> np.ndarray:
    """Priorities ``|TD| + eps`` of ``(B,)`` TD errors: ``(B,)`` float64, what the store keeps (before alpha)."""
    return np.abs(np.asarray(td_errors, dtype=np.float64)) + eps


def _row_shapes(n_water: int, n_agents: int) -> dict[str, tuple[int, ...]]:
    """Shape of one transition in each column."""
    return {
        "uncertainty": (n_water,),
        "cells": (n_agents, 2),
        "agent": (),
        "action": (),
        "reward": (),
        "next_uncertainty": (n_water,),
        "next_cells": (n_agents, 2),
        "discount": (),
        "safe": (),
        "next_safe": (),
        "demo": (),
    }


def transition_bytes(n_water: int, n_agents: int) -> int:
    """Bytes of one stored transition's columns (no tree or bookkeeping)."""
    return sum(
        int(np.prod(shape, dtype=np.int64)) * np.dtype(TransitionBatch.DTYPES[name]).itemsize
        for name, shape in _row_shapes(n_water, n_agents).items()
    )


def storage_bytes(capacity: int, n_water: int, n_agents: int) -> int:
    """Bytes a full ``PrioritizedStore`` of ``capacity`` takes: columns, trees and slot generations."""
    generations = capacity * np.dtype(np.int64).itemsize
    return capacity * transition_bytes(n_water, n_agents) + PriorityTree.bytes_for(capacity) + generations


class PrioritizedStore:
    """A FIFO store of ``capacity`` transitions sampled in proportion to ``priority**alpha``.

    n_water: water cells of the lake (length of an uncertainty row); n_agents: boats; grid_shape: (H, W),
    when given the cells of inserted transitions must lie on it; seed: for the store's own sampling rng.
    """

    def __init__(
        self,
        capacity: int,
        n_water: int,
        n_agents: int,
        *,
        alpha: float = 0.4,
        eps: float = 1e-6,
        grid_shape: tuple[int, int] | None = None,
        seed: int | None = None,
    ) -> None:
        for name, value in (("capacity", capacity), ("n_water", n_water), ("n_agents", n_agents)):
            if not (isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name}: must be an integer >= 1 (got {value!r})")
        if not (isinstance(alpha, int | float) and 0 <= alpha <= 1):
            raise ValueError(f"alpha: must be in [0, 1] (got {alpha!r})")
        if not (isinstance(eps, int | float) and math.isfinite(eps) and eps > 0):
            raise ValueError(f"eps: must be a finite number > 0 (got {eps!r})")
        self.capacity = int(capacity)
        self.n_water = int(n_water)
        self.n_agents = int(n_agents)
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.grid_shape = None if grid_shape is None else (int(grid_shape[0]), int(grid_shape[1]))
        self._rng = np.random.default_rng(seed)
        self._columns = {
            name: np.zeros((self.capacity, *shape), dtype=TransitionBatch.DTYPES[name])
            for name, shape in _row_shapes(self.n_water, self.n_agents).items()
        }
        # Times each slot has been written; the current occupant has generation writes - 1.
        self._writes = np.zeros(self.capacity, dtype=np.int64)
        self._tree = PriorityTree(self.capacity)
        self._size = 0
        self._cursor = 0  # next slot to write

    # ------------------------------------------------------------------------------------------------------
    # Read-only views.

    @property
    def size(self) -> int:
        """Transitions stored."""
        return self._size

    @property
    def total_priority(self) -> float:
        """Sum of ``p**alpha`` over the stored transitions."""
        return self._tree.total

    @property
    def max_priority(self) -> float:
        """Largest ``p**alpha`` stored; 1.0 when empty (what a transition inserted without priority gets)."""
        return self._tree.max if self._size else 1.0

    @property
    def min_priority(self) -> float:
        """Smallest ``p**alpha`` stored; +inf when empty."""
        return self._tree.min

    @property
    def min_probability(self) -> float:
        """Smallest sampling probability of a stored transition (``min_priority / total_priority``)."""
        if self._size == 0:
            raise ValueError("store is empty")
        return self.min_priority / self.total_priority

    @property
    def nbytes(self) -> int:
        """Bytes held by the columns, trees and slot generations."""
        return sum(c.nbytes for c in self._columns.values()) + self._tree.nbytes + self._writes.nbytes

    # ------------------------------------------------------------------------------------------------------
    # Writing.

    def insert(self, batch: TransitionBatch, priorities: np.ndarray | None = None, *,
               validated: bool = False) -> np.ndarray:
        """Append ``N`` transitions FIFO; returns their ``(N,)`` int64 item ids.

        validated: the caller has just run ``batch.validate`` with this store's ``n_water``, ``n_agents``
        and ``grid_shape`` (a shard, on what ``wire.decode`` returned), so it is not run twice.

        priorities: ``(N,)`` finite ``|TD| >= 0`` (the store adds ``eps`` and raises to ``alpha``); None gives
        every new transition the current max priority. When ``N > capacity`` only the last ``capacity`` are
        kept (the ids of the others are returned already stale).
        """
        if not isinstance(batch, TransitionBatch):
            raise ValueError(f"batch: expected a TransitionBatch, got {type(batch).__name__}")
        if not validated:
            batch.validate(self.n_water, self.n_agents, self.grid_shape)
        n = len(batch)
        if priorities is None:
            scaled = np.full(n, self.max_priority, dtype=np.float64)
        else:
            scaled = self._scaled_priorities(priorities, n)
        if n == 0:
            return np.zeros(0, dtype=np.int64)

        offsets = np.arange(n, dtype=np.int64)
        slots = (self._cursor + offsets) % self.capacity
        # Items of one batch that land on the same slot are a capacity apart: the k-th one is overwrite k.
        ids = (self._writes[slots] + offsets // self.capacity) * self.capacity + slots
        if n > self.capacity:
            np.add.at(self._writes, slots, 1)
        else:
            self._writes[slots] += 1

        keep = min(n, self.capacity)
        first = n - keep
        start = (self._cursor + first) % self.capacity
        head = min(keep, self.capacity - start)  # rows up to the end of the arrays, the rest wraps to slot 0
        for name, column in self._columns.items():
            values = getattr(batch, name)[first:]
            column[start: start + head] = values[:head]
            column[: keep - head] = values[head:]
        self._tree.set(slots[first:], scaled[first:])
        self._cursor = int((self._cursor + n) % self.capacity)
        self._size = min(self.capacity, self._size + n)
        return ids

    def update_priorities(self, ids: np.ndarray, priorities: np.ndarray) -> int:
        """Set new priorities (``(K,)`` finite ``|TD| >= 0``; the store adds ``eps``) for ``(K,)`` item ids.

        Stale ids (their slot was overwritten since) are dropped. When an id repeats, its last priority wins.
        Returns the number of entries applied (not stale). Raises ``ValueError`` for ids never issued.
        """
        ids = self._checked_ids(ids)
        scaled = self._scaled_priorities(priorities, ids.shape[0])
        slots = ids % self.capacity
        fresh = ids // self.capacity == self._writes[slots] - 1
        slots, scaled = slots[fresh], scaled[fresh]
        if slots.size:
            _, last_in_reversed = np.unique(slots[::-1], return_index=True)
            last = slots.size - 1 - last_in_reversed
            self._tree.set(slots[last], scaled[last])
        return int(fresh.sum())

    def _scaled_priorities(self, priorities: Any, n: int) -> np.ndarray:
        """``(|TD| + eps)**alpha`` after checking ``(n,)``, finite and >= 0."""
        try:
            priorities = np.asarray(priorities, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("priorities: expected an array of numbers") from None
        if priorities.shape != (n,):
            raise ValueError(f"priorities: expected shape ({n},), got {priorities.shape}")
        if not np.all(np.isfinite(priorities)):
            raise ValueError("priorities: contains NaN or infinite values")
        if n and priorities.min() < 0:
            raise ValueError(f"priorities: must be >= 0 (|TD|), got min {priorities.min()!r}")
        return np.power(priorities + self.eps, self.alpha)

    def _checked_ids(self, ids: Any) -> np.ndarray:
        """``(K,)`` int64 ids after checking each was issued by this store (stale is allowed)."""
        ids = np.asarray(ids)
        if ids.ndim != 1:
            raise ValueError(f"ids: expected a 1-D array, got shape {ids.shape}")
        if ids.size == 0:
            return np.zeros(0, dtype=np.int64)
        if not np.issubdtype(ids.dtype, np.integer):
            raise ValueError(f"ids: expected integers, got dtype {ids.dtype}")
        if ids.min() < 0 or ids.max() > np.iinfo(np.int64).max:
            raise ValueError("ids: out of range (negative or too large)")
        ids = ids.astype(np.int64)
        generation = ids // self.capacity
        if np.any(generation >= self._writes[ids % self.capacity]):
            raise ValueError("ids: out of range (never issued by this store)")
        return ids

    # ------------------------------------------------------------------------------------------------------
    # Reading.

    def sample_indices(
        self, batch_size: int, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Stratified prioritized sample: ``(ids (B,) int64, probabilities (B,) float64)``.

        Probabilities are ``p_i**alpha / total_priority`` within this store.
        """
        if not (isinstance(batch_size, int | np.integer) and batch_size >= 1):
            raise ValueError(f"batch_size: must be an integer >= 1 (got {batch_size!r})")
        if self._size == 0:
            raise ValueError("cannot sample from an empty store")
        rng = self._rng if rng is None else rng
        total = self._tree.total
        mass = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        slots = self._tree.find(mass)
        probabilities = self._tree.values(slots) / total
        ids = (self._writes[slots] - 1) * self.capacity + slots
        return ids, probabilities

    def sample(self, batch_size: int, beta: float, rng: np.random.Generator | None = None) -> SampledBatch:
        """Sample ``batch_size`` transitions with their ids, probabilities and importance weights.

        beta: importance-weight exponent (the learner anneals it); rng: defaults to the store's own.
        """
        if not (isinstance(beta, int | float) and math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta: must be a finite number >= 0 (got {beta!r})")
        ids, probabilities = self.sample_indices(batch_size, rng)
        weights = importance_weights(probabilities, self._size, self.min_probability, beta)
        slots = ids % self.capacity
        transitions = TransitionBatch(**{name: column[slots] for name, column in self._columns.items()})
        return SampledBatch(ids=ids, probabilities=probabilities, weights=weights, transitions=transitions)

    def get(self, ids: np.ndarray) -> TransitionBatch:
        """Copies of the transitions of ``(K,)`` item ids; ``ValueError`` if an id is stale or unissued."""
        ids = self._checked_ids(ids)
        slots = ids % self.capacity
        if np.any(ids // self.capacity != self._writes[slots] - 1):
            raise ValueError("ids: stale (the slot has been overwritten)")
        return TransitionBatch(**{name: column[slots] for name, column in self._columns.items()})

    def priorities(self, ids: np.ndarray) -> np.ndarray:
        """Stored ``p**alpha`` of ``(K,)`` item ids (a stale id gives the newcomer's): ``(K,)`` float64."""
        ids = self._checked_ids(ids)
        return self._tree.values(ids % self.capacity)

    # ------------------------------------------------------------------------------------------------------
    # Snapshots.

    def state_dict(self) -> dict[str, np.ndarray | int | float]:
        """The store's contents as plain numpy arrays and scalars (copies), for snapshots.

        Holds the stored rows only (``size`` of them), their ``p**alpha`` (``priorities_alpha``) and slot
        generations (``writes``). The sampling rng is not included.
        """
        n = self._size
        state: dict[str, np.ndarray | int | float] = {
            "version": STATE_VERSION,
            "capacity": self.capacity,
            "n_water": self.n_water,
            "n_agents": self.n_agents,
            "alpha": self.alpha,
            "eps": self.eps,
            "size": n,
            "cursor": self._cursor,
            "writes": self._writes[:n].copy(),
            "priorities_alpha": self._tree.values(np.arange(n)),
        }
        for name, column in self._columns.items():
            state[name] = column[:n].copy()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Replace the contents with a ``state_dict()``; ``ValueError`` (store untouched) if it is unfit."""
        self._check_state(state)
        n = int(state["size"])
        columns = {name: np.asarray(state[name]) for name in self._columns}
        TransitionBatch(**columns).validate(self.n_water, self.n_agents, self.grid_shape)
        # Everything is checked: from here on nothing can fail halfway.
        for name, column in self._columns.items():
            column[:n] = columns[name]
            column[n:] = 0
        self._writes[:n] = state["writes"]
        self._writes[n:] = 0
        self._tree.set_all(np.asarray(state["priorities_alpha"], dtype=np.float64))
        self._size = n
        self._cursor = int(state["cursor"])

    def _check_state(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"state: expected a dict, got {type(state).__name__}")
        expected = set(_SCALARS) | {"writes", "priorities_alpha"} | set(self._columns)
        missing, unknown = sorted(expected - set(state)), sorted(set(state) - expected)
        if missing:
            raise ValueError(f"{missing[0]}: missing from the state")
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown field in the state")
        for name in _SCALARS:
            value = state[name]
            if isinstance(value, np.ndarray) and value.ndim == 0:
                value = value.item()
            if not isinstance(value, int | float | np.number) or isinstance(value, bool):
                raise ValueError(f"{name}: expected a number, got {type(value).__name__}")
        if int(state["version"]) != STATE_VERSION:
            raise ValueError(f"version: expected {STATE_VERSION}, got {state['version']!r}")
        for name in ("capacity", "n_water", "n_agents", "alpha"):
            if float(state[name]) != float(getattr(self, name)):
                raise ValueError(f"{name}: the state has {state[name]!r}, this store {getattr(self, name)!r}")
        size, cursor = state["size"], state["cursor"]
        if int(size) != size or not 0 <= size <= self.capacity:
            raise ValueError(f"size: must be an integer in [0, {self.capacity}] (got {size!r})")
        n = int(size)
        if int(cursor) != cursor or not 0 <= cursor < self.capacity or (n < self.capacity and cursor != n):
            raise ValueError(f"cursor: inconsistent with size {n} (got {cursor!r})")
        shapes = {"writes": (), "priorities_alpha": (), **_row_shapes(self.n_water, self.n_agents)}
        dtypes = {"writes": np.int64, "priorities_alpha": np.float64, **TransitionBatch.DTYPES}
        for name, shape in shapes.items():
            value = state[name]
            if not isinstance(value, np.ndarray):
                raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
            if value.dtype != dtypes[name]:
                raise ValueError(f"{name}: expected dtype {np.dtype(dtypes[name])}, got {value.dtype}")
            if value.shape != (n, *shape):
                raise ValueError(f"{name}: expected shape {(n, *shape)}, got {value.shape}")
        if n and state["writes"].min() < 1:
            raise ValueError("writes: every stored slot must have been written at least once")
        scaled = state["priorities_alpha"]
        if n and not (np.all(np.isfinite(scaled)) and scaled.min() > 0):
            raise ValueError("priorities_alpha: must be finite and > 0")
