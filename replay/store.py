"""Proportional prioritized replay (Schaul et al. 2016): the store one replay shard holds.

Each fleet step is stored once. A transition's uncertainty maps (~97% of its bytes) live as **rows** in a
ring of ``row_capacity`` float16 rows; the transitions (**items**, Reverb's word) hold their few small fields
and two references into the rows. An insert writes the distinct maps of its batch once (a step's boats share
their lake's map; a step's next map is a later step's map: an actor's 64-transition message of the
defaults has ~30 rows), so a transition costs ~1 KB instead of ~3.4 KB. Rows are numbered as written
(``rows_written`` counts them); row ``q`` sits at ``q % row_capacity`` and lives while
``q >= rows_written - row_capacity``. Items are written FIFO into ``capacity`` slots, and the items of one
insert refer only to its own rows, so the items are also in the order of their rows: when new rows push an
insert's first row out of the ring, its items go too (oldest first), and the store holds fewer than
``capacity`` items. ``rows_per_transition`` sets the ring against the capacity: 2 (the default here) never
evicts early, whatever the batches; ``replay.rows_per_transition`` (0.5) fits the actors' messages.

Slot ``i`` has priority ``p_i = |TD_i| + eps``: actors and the learner give ``|TD|`` and the store adds its
``eps`` (the one place it is added), so no transition has priority 0. It is sampled with probability
``P(i) = p_i**alpha / sum_j p_j**alpha``; the store keeps ``p_i**alpha`` in a sum / min / max tree
(``replay.sumtree``). A batch is sampled stratified: the total mass is cut into ``batch_size`` equal segments
and one uniform draw is taken in each. Importance weights are ``w_i = (N * P(i))**-beta / max_j w_j``, the max
coming from the smallest stored probability.

Item ids are ``generation * capacity + slot``; a slot's generation counts its overwrites (and evictions), so
an id names one transition and goes stale when its slot is overwritten or its rows are. Priority updates for
stale ids are dropped.

Everything that changes the store validates its whole input first and raises ``ValueError`` naming the field;
a refused call leaves the store as it was.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from common.protocol.transition import MAP_FIELDS, MapRows, TransitionBatch, finite_within, unit_f16
from replay.sumtree import PriorityTree

STATE_VERSION = 3  # 2: safe-heading masks and the demonstration flag; 3: the maps as shared rows
_SCALARS = ("version", "capacity", "row_capacity", "n_water", "n_agents", "alpha", "eps", "size", "cursor",
            "rows_written")
ITEM_FIELDS = tuple(f for f in TransitionBatch.field_names() if f not in MAP_FIELDS)
# an item's references to its rows: its key (the lowest row it or a later item of its insert refers to),
# and its two maps' offsets from the key
_REFS = {"row_key": np.int64, "uncertainty_row": np.int32, "next_uncertainty_row": np.int32}
ROWS = "uncertainty_rows"  # the live rows in a state_dict, oldest first
_ROW_ITEM = np.dtype(TransitionBatch.DTYPES["uncertainty"]).itemsize  # bytes of one map cell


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


def _item_shapes(n_agents: int) -> dict[str, tuple[int, ...]]:
    """Shape of one item in each item column (everything but the maps)."""
    shapes = {"cells": (n_agents, 2), "next_cells": (n_agents, 2)}
    return {name: shapes.get(name, ()) for name in ITEM_FIELDS}


def row_capacity_for(capacity: int, rows_per_transition: float) -> int:
    """Rows a store of ``capacity`` items keeps for ``rows_per_transition`` (at least the 2 one item needs)."""
    return max(2, math.ceil(capacity * rows_per_transition))


def item_bytes(n_agents: int) -> int:
    """Bytes of one item's columns and row references."""
    columns = sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(TransitionBatch.DTYPES[name]).itemsize
                  for name, shape in _item_shapes(n_agents).items())
    return columns + sum(np.dtype(t).itemsize for t in _REFS.values())


def transition_bytes(n_water: int, n_agents: int, rows_per_transition: float = 2.0) -> int:
    """Bytes a stored transition takes in the columns, its share of the rows included (no tree or
    bookkeeping): ``rows_per_transition`` rows of ``n_water`` float16 per transition."""
    return round(item_bytes(n_agents) + rows_per_transition * n_water * _ROW_ITEM)


def storage_bytes(capacity: int, n_water: int, n_agents: int, rows_per_transition: float = 2.0) -> int:
    """Bytes a ``PrioritizedStore`` of ``capacity`` takes: item columns, rows, trees and slot generations."""
    rows = row_capacity_for(capacity, rows_per_transition) * n_water * _ROW_ITEM
    generations = capacity * np.dtype(np.int64).itemsize
    return capacity * item_bytes(n_agents) + rows + PriorityTree.bytes_for(capacity) + generations


class PrioritizedStore:
    """A FIFO store of ``capacity`` transitions sampled in proportion to ``priority**alpha``.

    n_water: water cells of the lake (length of an uncertainty row); n_agents: boats; grid_shape: (H, W),
    when given the cells of inserted transitions must lie on it; seed: for the store's own sampling rng;
    rows_per_transition: map rows kept per item slot (see the module docstring; 2 never evicts early).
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
        rows_per_transition: float = 2.0,
    ) -> None:
        for name, value in (("capacity", capacity), ("n_water", n_water), ("n_agents", n_agents)):
            if not (isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name}: must be an integer >= 1 (got {value!r})")
        if not (isinstance(alpha, int | float) and 0 <= alpha <= 1):
            raise ValueError(f"alpha: must be in [0, 1] (got {alpha!r})")
        if not (isinstance(eps, int | float) and math.isfinite(eps) and eps > 0):
            raise ValueError(f"eps: must be a finite number > 0 (got {eps!r})")
        if not (isinstance(rows_per_transition, int | float) and 0 < rows_per_transition <= 2):
            raise ValueError(f"rows_per_transition: must be in (0, 2] (got {rows_per_transition!r})")
        self.capacity = int(capacity)
        self.row_capacity = row_capacity_for(self.capacity, rows_per_transition)
        self.n_water = int(n_water)
        self.n_agents = int(n_agents)
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.grid_shape = None if grid_shape is None else (int(grid_shape[0]), int(grid_shape[1]))
        self._rng = np.random.default_rng(seed)
        self._columns = {
            name: np.zeros((self.capacity, *shape), dtype=TransitionBatch.DTYPES[name])
            for name, shape in _item_shapes(self.n_agents).items()
        }
        self._refs = {name: np.zeros(self.capacity, dtype=dtype) for name, dtype in _REFS.items()}
        self._rows = np.zeros((self.row_capacity, self.n_water), dtype=TransitionBatch.DTYPES["uncertainty"])
        self._rows_written = 0  # rows ever written: the next row's number
        # Times each slot has been written (or its item evicted); the current occupant has generation writes - 1.
        self._writes = np.zeros(self.capacity, dtype=np.int64)
        self._tree = PriorityTree(self.capacity)
        self._size = 0  # live items: the ``size`` slots before ``cursor`` (ring order), oldest first
        self._cursor = 0  # next slot to write

    # ------------------------------------------------------------------------------------------------------
    # Read-only views.

    @property
    def size(self) -> int:
        """Transitions stored."""
        return self._size

    @property
    def rows(self) -> int:
        """Map rows the stored transitions refer to (from the oldest one's insert on)."""
        if self._size == 0:
            return 0
        return self._rows_written - int(self._refs["row_key"][self._oldest_slot()])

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
        """Bytes held by the item columns, rows, trees and slot generations."""
        return (sum(c.nbytes for c in self._columns.values()) + sum(r.nbytes for r in self._refs.values())
                + self._rows.nbytes + self._tree.nbytes + self._writes.nbytes)

    def _oldest_slot(self) -> int:
        return (self._cursor - self._size) % self.capacity

    def _live_slots(self) -> np.ndarray:
        """The stored items' slots, oldest first."""
        return (self._oldest_slot() + np.arange(self._size, dtype=np.int64)) % self.capacity

    # ------------------------------------------------------------------------------------------------------
    # Writing.

    def insert(self, batch: TransitionBatch, priorities: np.ndarray | None = None, *,
               validated: bool = False) -> np.ndarray:
        """Append ``N`` transitions FIFO; returns their ``(N,)`` int64 item ids.

        validated: the caller has just run ``batch.validate`` with this store's ``n_water``, ``n_agents``
        and ``grid_shape`` (a shard, on what ``wire.decode`` returned), so it is not run twice.

        priorities: ``(N,)`` finite ``|TD| >= 0`` (the store adds ``eps`` and raises to ``alpha``); None gives
        every new transition the current max priority. The batch's maps are stored once each
        (``batch.maps()``). When ``N`` exceeds the capacity, or its distinct maps the row capacity, it goes
        in as consecutive parts, so only the newest stay (the ids of the others are returned already stale).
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
        maps = batch.maps()
        if self.takes_whole(n, len(maps.rows)):
            return self._insert(batch, maps, scaled)
        part = max(1, min(self.capacity, self.row_capacity // 2))  # an item has at most 2 rows of its own
        return np.concatenate([self._insert(batch.take(np.arange(lo, min(lo + part, n))),
                                            None, scaled[lo:lo + part]) for lo in range(0, n, part)])

    def takes_whole(self, n: int, rows: int) -> bool:
        """Whether ``insert`` writes ``n`` transitions carrying ``rows`` map rows in one part; a larger insert
        goes in as consecutive parts, so only its newest items stay."""
        return n <= self.capacity and rows <= self.row_capacity

    def _insert(self, batch: TransitionBatch, maps: MapRows | None, scaled: np.ndarray) -> np.ndarray:
        """One part: at most ``capacity`` items and ``row_capacity`` rows (``maps`` None: found here)."""
        maps = batch.maps() if maps is None else maps
        rows, u, nu = _rows_in_item_order(maps)
        n, r = len(batch), len(rows)
        base = self._rows_written
        start = base % self.row_capacity
        if start + r <= self.row_capacity:  # the common case: no wrap, a slice
            self._rows[start:start + r] = rows
        else:
            self._rows[(base + np.arange(r, dtype=np.int64)) % self.row_capacity] = rows
        self._rows_written = base + r
        self._evict_items_before(self._rows_written - self.row_capacity)
        # an item's key: the lowest row it or any later item of this insert refers to; keys then grow along
        # the ring, so the items whose rows are gone are always the oldest ones
        key = _suffix_min_of_pairs(u, nu)
        slots = (self._cursor + np.arange(n, dtype=np.int64)) % self.capacity
        # the items' slots: a slice where they do not wrap (the common case; numpy writes a slice faster)
        where = slice(self._cursor, self._cursor + n) if self._cursor + n <= self.capacity else slots
        ids = self._writes[where] * self.capacity + slots
        self._writes[where] += 1
        for name, column in self._columns.items():
            column[where] = getattr(batch, name)
        refs = self._refs
        refs["row_key"][where] = base + key
        refs["uncertainty_row"][where] = u - key
        refs["next_uncertainty_row"][where] = nu - key
        self._tree.set(slots, scaled)
        self._cursor = int((self._cursor + n) % self.capacity)
        self._size = min(self.capacity, self._size + n)
        return ids

    def _evict_items_before(self, first_live_row: int) -> None:
        """Drop the stored items whose key is older than ``first_live_row`` (the oldest ones)."""
        key = self._refs["row_key"]
        if self._size == 0 or key[self._oldest_slot()] >= first_live_row:
            return  # the common case, in O(1)
        oldest = self._oldest_slot()
        head = min(self._size, self.capacity - oldest)  # the live slots up to the end of the arrays ...
        dead = int(np.searchsorted(key[oldest:oldest + head], first_live_row))
        if dead == head:  # ... and the ones that wrap to slot 0
            dead += int(np.searchsorted(key[:self._size - head], first_live_row))
        slots = (oldest + np.arange(dead, dtype=np.int64)) % self.capacity
        self._tree.set(slots, np.zeros(dead))
        self._writes[slots] += 1  # their ids go stale: an update must not bring them back
        self._size -= dead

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
        if not finite_within(priorities, 0.0):  # one pass; then name the problem
            if not np.all(np.isfinite(priorities)):
                raise ValueError("priorities: contains NaN or infinite values")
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

    def get(self, ids: np.ndarray) -> TransitionBatch:
        """Copies of the transitions of ``(K,)`` item ids; ``ValueError`` if an id is stale or unissued."""
        ids = self._checked_ids(ids)
        slots = ids % self.capacity
        if np.any(ids // self.capacity != self._writes[slots] - 1):
            raise ValueError("ids: stale (the slot has been overwritten)")
        return self._gather(slots)

    def _gather(self, slots: np.ndarray) -> TransitionBatch:
        base = self._refs["row_key"][slots]
        maps = {name: self._rows[(base + self._refs[f"{name}_row"][slots]) % self.row_capacity]
                for name in MAP_FIELDS}
        return TransitionBatch(**{name: column[slots] for name, column in self._columns.items()}, **maps)

    def priorities(self, ids: np.ndarray) -> np.ndarray:
        """Stored ``p**alpha`` of ``(K,)`` item ids (a stale id gives the newcomer's): ``(K,)`` float64."""
        ids = self._checked_ids(ids)
        return self._tree.values(ids % self.capacity)

    # ------------------------------------------------------------------------------------------------------
    # Snapshots.

    def state_dict(self) -> dict[str, np.ndarray | int | float]:
        """The store's contents as plain numpy arrays and scalars (copies), for snapshots.

        Holds the stored items only (``size`` of them, oldest first), their ``p**alpha``
        (``priorities_alpha``), the rows they refer to (``uncertainty_rows``, oldest first, the last one
        numbered ``rows_written - 1``) and every slot's generation (``writes``). The sampling rng is not
        included.
        """
        live = self._live_slots()
        rows = self.rows
        state: dict[str, np.ndarray | int | float] = {
            "version": STATE_VERSION,
            "capacity": self.capacity,
            "row_capacity": self.row_capacity,
            "n_water": self.n_water,
            "n_agents": self.n_agents,
            "alpha": self.alpha,
            "eps": self.eps,
            "size": self._size,
            "cursor": self._cursor,
            "rows_written": self._rows_written,
            "writes": self._writes.copy(),
            "priorities_alpha": self._tree.values(live),
            ROWS: self._rows[(self._rows_written - rows + np.arange(rows, dtype=np.int64)) % self.row_capacity],
        }
        for name, column in {**self._columns, **self._refs}.items():
            state[name] = column[live]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Replace the contents with a ``state_dict()``; ``ValueError`` (store untouched) if it is unfit."""
        self._check_state(state)
        n, cursor, written = int(state["size"]), int(state["cursor"]), int(state["rows_written"])
        rows = np.asarray(state[ROWS])
        # Everything is checked: from here on nothing can fail halfway.
        live = (cursor - n + np.arange(n, dtype=np.int64)) % self.capacity
        for name, column in {**self._columns, **self._refs}.items():
            column[:] = 0
            column[live] = state[name]
        self._rows[:] = 0
        self._rows[(written - len(rows) + np.arange(len(rows), dtype=np.int64)) % self.row_capacity] = rows
        self._rows_written = written
        self._writes[:] = state["writes"]
        leaves = np.zeros(self.capacity, dtype=np.float64)
        leaves[live] = np.asarray(state["priorities_alpha"], dtype=np.float64)
        self._tree.set_all(leaves)
        self._size, self._cursor = n, cursor

    def _check_state(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"state: expected a dict, got {type(state).__name__}")
        if "version" in state and _number(state["version"]) and int(state["version"]) != STATE_VERSION:
            raise ValueError(f"version: expected {STATE_VERSION}, got {state['version']!r} (a store state of "
                             "another format: it cannot be loaded)")
        expected = set(_SCALARS) | {"writes", "priorities_alpha", ROWS} | set(self._columns) | set(self._refs)
        missing, unknown = sorted(expected - set(state)), sorted(set(state) - expected)
        if missing:
            raise ValueError(f"{missing[0]}: missing from the state")
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown field in the state")
        for name in _SCALARS:
            if not _number(state[name]):
                raise ValueError(f"{name}: expected a number, got {type(state[name]).__name__}")
        for name in ("capacity", "row_capacity", "n_water", "n_agents", "alpha"):
            if float(state[name]) != float(getattr(self, name)):
                raise ValueError(f"{name}: the state has {state[name]!r}, this store {getattr(self, name)!r}")
        size, cursor, written = state["size"], state["cursor"], state["rows_written"]
        if int(size) != size or not 0 <= size <= self.capacity:
            raise ValueError(f"size: must be an integer in [0, {self.capacity}] (got {size!r})")
        if int(cursor) != cursor or not 0 <= cursor < self.capacity:
            raise ValueError(f"cursor: must be an integer in [0, {self.capacity}) (got {cursor!r})")
        if int(written) != written or written < 0:
            raise ValueError(f"rows_written: must be an integer >= 0 (got {written!r})")
        n, written = int(size), int(written)
        shapes = {"priorities_alpha": (n,), **{k: (n,) for k in self._refs},
                  **{k: (n, *shape) for k, shape in _item_shapes(self.n_agents).items()},
                  "writes": (self.capacity,), ROWS: (None, self.n_water)}
        dtypes = {"writes": np.int64, "priorities_alpha": np.float64, ROWS: TransitionBatch.DTYPES["uncertainty"],
                  **_REFS, **TransitionBatch.DTYPES}
        for name, shape in shapes.items():
            value = state[name]
            if not isinstance(value, np.ndarray):
                raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
            if value.dtype != dtypes[name]:
                raise ValueError(f"{name}: expected dtype {np.dtype(dtypes[name])}, got {value.dtype}")
            if value.ndim != len(shape) or any(w not in (None, g) for w, g in zip(shape, value.shape, strict=True)):
                raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")
        rows = state[ROWS]
        if len(rows) > min(self.row_capacity, written):
            raise ValueError(f"{ROWS}: {len(rows)} rows, more than the ring holds or were written")
        if not unit_f16(rows):
            raise ValueError(f"{ROWS}: values must be finite and lie in [0, 1]")
        live = (int(cursor) - n + np.arange(n, dtype=np.int64)) % self.capacity
        if n and state["writes"][live].min() < 1:
            raise ValueError(f"cursor: with size {n} it puts stored items in slots never written (writes)")
        base = state["row_key"]
        if n and (base[0] != written - len(rows) or np.any(np.diff(base) < 0)):
            raise ValueError("row_key: must start at the first stored row and never decrease")
        for name in ("uncertainty_row", "next_uncertainty_row"):
            if n and (state[name].min() < 0 or np.any(base + state[name] >= written)):
                raise ValueError(f"{name}: refers to rows that are not stored")
        # the small fields, checked as a batch would be (the maps, checked above, stand in as zero rows)
        blank = np.broadcast_to(np.zeros(self.n_water, dtype=TransitionBatch.DTYPES["uncertainty"]),
                                (n, self.n_water))
        items = TransitionBatch(**{name: state[name] for name in ITEM_FIELDS}, uncertainty=blank,
                                next_uncertainty=blank)
        items.validate(self.n_water, self.n_agents, self.grid_shape, maps_checked=True)
        scaled = state["priorities_alpha"]
        if n and not (np.all(np.isfinite(scaled)) and scaled.min() > 0):
            raise ValueError("priorities_alpha: must be finite and > 0")


def _rows_in_item_order(maps: MapRows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows ``maps`` refers to, renumbered in the order the items first refer to them (item 0's map,
    its next map, item 1's, ...; a row nobody refers to is left out): ``(rows (R, n_water), uncertainty_row
    (N,), next_uncertainty_row (N,))``. Without shared maps an item's rows then come right after the previous
    item's, so a ring of twice the capacity holds every item's rows for as long as the item stays.
    One pass (``_first_reference_order``); ``_rows_in_item_order_reference`` is its numpy twin."""
    order, u, nu, in_place = _first_reference_order(maps.uncertainty_row, maps.next_uncertainty_row,
                                                    len(maps.rows))
    return (maps.rows if in_place else maps.rows[order]), u, nu


def _rows_in_item_order_reference(maps: MapRows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    refs = np.stack([maps.uncertainty_row, maps.next_uncertainty_row], axis=1).reshape(-1).astype(np.int64)
    used, first = np.unique(refs, return_index=True)
    in_order = used[np.argsort(first, kind="stable")]
    rank = np.empty(len(maps.rows), dtype=np.int64)
    rank[in_order] = np.arange(len(in_order))
    return maps.rows[in_order], rank[maps.uncertainty_row], rank[maps.next_uncertainty_row]


def _suffix_min_of_pairs_reference(u: np.ndarray, nu: np.ndarray) -> np.ndarray:
    return np.minimum.accumulate(np.minimum(u, nu)[::-1])[::-1]


@njit(cache=True, nogil=True)
def _suffix_min_of_pairs(u, nu):  # pragma: no cover - compiled
    # key[k] = min(u[k:], nu[k:]): the lowest row item k or a later item of the insert refers to
    key = np.empty(u.shape[0], np.int64)
    low = np.iinfo(np.int64).max
    for k in range(u.shape[0] - 1, -1, -1):
        low = min(low, u[k], nu[k])
        key[k] = low
    return key


@njit(cache=True, nogil=True)
def _first_reference_order(u, nu, n_rows):  # pragma: no cover - compiled
    # the rows (indices in [0, n_rows), checked by the caller's decoder) in the order items first name
    # them, each item's references renumbered; in_place: that order is 0..n_rows-1 (the rows as they are)
    rank = np.full(n_rows, -1, np.int64)
    order = np.empty(n_rows, np.int64)
    new_u = np.empty(u.shape[0], np.int64)
    new_nu = np.empty(u.shape[0], np.int64)
    seen = 0
    for k in range(u.shape[0]):
        for which in range(2):
            row = u[k] if which == 0 else nu[k]
            if rank[row] < 0:
                rank[row] = seen
                order[seen] = row
                seen += 1
            if which == 0:
                new_u[k] = rank[row]
            else:
                new_nu[k] = rank[row]
    in_place = seen == n_rows
    for j in range(seen):
        in_place = in_place and order[j] == j
    return order[:seen], new_u, new_nu, in_place


def _number(value: Any) -> bool:
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    return isinstance(value, int | float | np.number) and not isinstance(value, bool)
