"""The transition: one boat's ``(obs, action, reward, next obs, discount)``, in compact form.

One network is shared by every boat, so each boat's step is one transition. Observations are compact
(see ``common.lake.obs``): the uncertainty on water cells as float16 plus every boat's cell. The n-step return is
folded in by the actor: ``reward`` is the discounted sum of the next n rewards and ``discount`` is
``gamma**n`` when the episode goes on (or was truncated: the budget ran out, we bootstrap) and 0 when it
terminated (too many collisions). The learner's target is ``reward + discount * Q_target(next_obs)``.

The safe headings (those that keep the boat on water, ``common.lake.fleet.safe_headings``) of the observing boat
travel as uint8 bitmasks (bit ``h`` = heading ``h``, ``common.lake.fleet.pack_headings``): ``safe`` at the first
state (the large-margin loss compares the demonstrated heading with these only) and ``next_safe`` at the
bootstrap state (the target's max runs over these only, as acting does). ``demo`` is 1 when the heading came
from a teacher (the greedy planner) rather than the policy.

``TransitionBatch.validate`` is the single check every consumer (replay store, wire decoder) runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
from numba import njit

from common.lake.fleet import N_HEADINGS

UNCERTAINTY_DTYPE = np.float16
CELL_DTYPE = np.int16


MAP_FIELDS = ("uncertainty", "next_uncertainty")  # the per-transition maps; the rest is a few bytes each


@dataclass(frozen=True)
class MapRows:
    """A batch's uncertainty maps as distinct rows: ``rows[uncertainty_row] == batch.uncertainty`` and
    ``rows[next_uncertainty_row] == batch.next_uncertainty``. A fleet step's boats share their lake's map and a
    step's next map is a later step's map, so an actor's message of 64 transitions has ~30 distinct maps.
    The wire sends a batch this way and the replay store keeps it this way (``replay.store``)."""

    rows: np.ndarray  # (R, n_water) float16
    uncertainty_row: np.ndarray  # (N,) int32 into rows
    next_uncertainty_row: np.ndarray  # (N,) int32 into rows


def distinct_rows(maps: np.ndarray, share: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(M, n_water)`` float16 -> ``rows (R, n_water)``, ``index (M,)`` int32 with ``rows[index] == maps``;
    ``share``: maps with equal bits share one row (in first-seen order), else ``R == M``."""
    if not share:
        return maps, np.arange(len(maps), dtype=np.int32)
    seen: dict[bytes, int] = {}
    first: list[int] = []
    index = np.empty(len(maps), dtype=np.int32)
    for i, row in enumerate(np.ascontiguousarray(maps)):
        j = seen.setdefault(row.tobytes(), len(first))
        if j == len(first):
            first.append(i)
        index[i] = j
    return maps[first], index


@dataclass
class TransitionBatch:
    """``N`` transitions. Shapes: ``n_water`` water cells, ``n_agents`` boats."""

    uncertainty: np.ndarray  # (N, n_water) float16
    cells: np.ndarray  # (N, n_agents, 2) int16
    agent: np.ndarray  # (N,) int16, the observing boat
    action: np.ndarray  # (N,) uint8, heading index
    reward: np.ndarray  # (N,) float32
    next_uncertainty: np.ndarray  # (N, n_water) float16
    next_cells: np.ndarray  # (N, n_agents, 2) int16
    discount: np.ndarray  # (N,) float32, gamma**n or 0 at termination
    safe: np.ndarray  # (N,) uint8, safe headings at the first state (bitmask)
    next_safe: np.ndarray  # (N,) uint8, safe headings at the bootstrap state (bitmask)
    demo: np.ndarray  # (N,) uint8, 1: the heading is a teacher's demonstration
    # the maps' distinct rows when known (the wire decoder sets them: the rows it received); not a field of
    # the transitions, so ``take`` and ``concatenate`` drop it and ``maps()`` finds the rows again
    map_rows: MapRows | None = field(default=None, repr=False, compare=False)

    DTYPES = {
        "uncertainty": UNCERTAINTY_DTYPE,
        "cells": CELL_DTYPE,
        "agent": np.int16,
        "action": np.uint8,
        "reward": np.float32,
        "next_uncertainty": UNCERTAINTY_DTYPE,
        "next_cells": CELL_DTYPE,
        "discount": np.float32,
        "safe": np.uint8,
        "next_safe": np.uint8,
        "demo": np.uint8,
    }

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return _FIELD_NAMES

    @classmethod
    def from_rows(cls, map_rows: MapRows, **arrays: np.ndarray) -> TransitionBatch:
        """A batch whose uncertainty maps are ``map_rows``' rows, gathered (read-only) when first read; every
        other field in ``arrays`` (a map given there is used as it is). What the wire decoder returns: a
        replay shard stores the rows and never reads the maps, which would cost two (N, n_water) copies."""
        if not arrays.keys() >= _SMALL_FIELDS:
            raise TypeError(f"from_rows: missing fields {sorted(_SMALL_FIELDS - arrays.keys())}")
        batch = cls.__new__(cls)
        batch.__dict__.update(arrays, map_rows=map_rows)
        return batch

    def __getattr__(self, name: str) -> np.ndarray:
        # only called when ``name`` is not set: a map of ``from_rows`` not read yet
        rows = self.__dict__.get("map_rows")
        if name not in MAP_FIELDS or rows is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        maps = np.take(rows.rows, rows.uncertainty_row if name == "uncertainty" else rows.next_uncertainty_row,
                       axis=0)
        maps.flags.writeable = False  # like every decoded array: copy it to write it
        self.__dict__[name] = maps
        return maps

    def _declared(self, name: str, indices_checked: bool = False) -> tuple[object, object, tuple[int, ...] | None]:
        """(value or rows, dtype, shape) of a field without gathering a map that is not read yet (its row
        indices range-checked unless ``indices_checked``)."""
        if name in MAP_FIELDS and name not in self.__dict__:
            rows = self.map_rows
            index = rows.uncertainty_row if name == "uncertainty" else rows.next_uncertainty_row
            if not (isinstance(rows.rows, np.ndarray) and rows.rows.ndim == 2 and isinstance(index, np.ndarray)
                    and index.ndim == 1 and index.dtype.kind in "iu"):
                return rows.rows, getattr(rows.rows, "dtype", None), getattr(rows.rows, "shape", None)
            if not indices_checked and len(index) and row_run(index, len(rows.rows)) == -1:  # what gathering
                raise ValueError(f"{name}: row indices must lie in [0, {len(rows.rows)})")  # it would index
            return rows.rows, rows.rows.dtype, (len(index), rows.rows.shape[1])
        value = getattr(self, name)
        return value, getattr(value, "dtype", None), getattr(value, "shape", None)

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self, n_water: int, n_agents: int, shape: tuple[int, int] | None = None, *,
                 maps_checked: bool = False) -> None:
        """Raise ``ValueError`` naming the first bad field. ``shape`` (H, W) bounds the cells when given;
        ``maps_checked``: the uncertainty values were checked already, and a ``from_rows`` batch's row indices
        (the wire checks its rows once per distinct map, and the indices into them)."""
        n = self.action.shape[0] if isinstance(self.action, np.ndarray) and self.action.ndim == 1 else None
        if n is None:
            raise ValueError(f"action: expected a 1-D array, got {getattr(self.action, 'shape', type(self.action))}")
        shapes = {"map": (n, n_water), "cells": (n, n_agents, 2), "one": (n,)}
        given = self.__dict__
        for name, kind, want_dtype in _CHECKED:
            if name in given:  # every field but a map of ``from_rows`` not read yet
                value = given[name]
                dtype, shape_ = getattr(value, "dtype", None), getattr(value, "shape", None)
            else:
                value, dtype, shape_ = self._declared(name, indices_checked=maps_checked)
            if not isinstance(value, np.ndarray):
                raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
            if dtype != want_dtype:
                raise ValueError(f"{name}: expected dtype {want_dtype}, got {dtype}")
            if shape_ != shapes[kind]:
                raise ValueError(f"{name}: expected shape {shapes[kind]}, got {shape_}")
        rows, cols = (int(shape[0]), int(shape[1])) if shape is not None else (-1, -1)
        if n and _value_problem(self.reward, self.discount, self.action, self.agent, self.demo,
                                self.cells.reshape(-1, 2), self.next_cells.reshape(-1, 2), N_HEADINGS,
                                n_agents, rows, cols):
            self.validate_values_reference(n_agents, shape)  # raises naming the field (the kernel only knows
            # that something is wrong); it and the kernel are held to agree in the tests
            raise AssertionError("the value kernel and its numpy twin disagree")  # pragma: no cover
        for name in ("uncertainty", "next_uncertainty"):
            if not maps_checked and not unit_f16(self._declared(name)[0]):  # a lazy map: all its rows
                raise ValueError(f"{name}: values must be finite and lie in [0, 1]")

    def validate_values_reference(self, n_agents: int, shape: tuple[int, int] | None = None) -> None:
        """The value checks of ``validate`` (all but the maps) in numpy: the twin of the one-pass kernel it
        runs, and what names the field once that kernel has found a problem."""
        n = len(self)
        for name in ("reward", "discount"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: contains NaN or infinite values")
        if n and self.action.max() >= N_HEADINGS:
            raise ValueError(f"action: heading index must be < {N_HEADINGS}, got {int(self.action.max())}")
        if n and (self.agent.min() < 0 or self.agent.max() >= n_agents):
            raise ValueError(
                f"agent: boat index must be in [0, {n_agents}), got {self.agent.min()}..{self.agent.max()}"
            )
        if n and (self.discount.min() < 0 or self.discount.max() > 1):
            raise ValueError("discount: values must lie in [0, 1]")
        if n and self.demo.max() > 1:
            raise ValueError(f"demo: must be 0 or 1, got {int(self.demo.max())}")
        if shape is not None and n:
            for name in ("cells", "next_cells"):
                if not cells_on_grid_reference(getattr(self, name), shape):
                    raise ValueError(f"{name}: cells must lie on the {shape[0]}x{shape[1]} grid")

    def maps(self) -> MapRows:
        """The uncertainty maps as distinct rows (``map_rows`` when set, else found by comparing bits), in the
        order the transitions first refer to them (transition 0's map, its next map, transition 1's, ...):
        the order a replay store keeps them in, so it writes them without reordering."""
        if self.map_rows is not None:
            return self.map_rows
        both = np.stack([self.uncertainty, self.next_uncertainty], axis=1)
        rows, index = distinct_rows(both.reshape(2 * len(self), both.shape[2]))
        return MapRows(rows, index[0::2], index[1::2])

    def take(self, index: np.ndarray) -> TransitionBatch:
        return TransitionBatch(**{name: getattr(self, name)[index] for name in self.field_names()})

    @classmethod
    def concatenate(cls, batches: list[TransitionBatch]) -> TransitionBatch:
        """The batches one after the other. When every one has its ``map_rows`` (decoded batches) the result
        keeps them, concatenated, so the maps are still gathered only when read."""
        if not batches or any(b.map_rows is None for b in batches):
            return cls(**{name: np.concatenate([getattr(b, name) for b in batches]) for name in cls.field_names()})
        parts = [b.map_rows for b in batches]
        offsets = np.cumsum([0] + [len(p.rows) for p in parts[:-1]]).astype(parts[0].uncertainty_row.dtype)
        rows = MapRows(np.concatenate([p.rows for p in parts]),
                       np.concatenate([p.uncertainty_row + o for p, o in zip(parts, offsets, strict=True)]),
                       np.concatenate([p.next_uncertainty_row + o for p, o in zip(parts, offsets, strict=True)]))
        return cls.from_rows(rows, **{name: np.concatenate([getattr(b, name) for b in batches])
                                      for name in _FIELD_NAMES if name not in MAP_FIELDS})

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in self.field_names())


_FIELD_NAMES = tuple(f.name for f in fields(TransitionBatch) if f.name != "map_rows")
_SMALL_FIELDS = frozenset(_FIELD_NAMES) - frozenset(MAP_FIELDS)  # a transition's few bytes: all but its maps
# what ``validate`` checks each field against: its dtype and its shape's kind, (N, n_water), (N, n_agents, 2)
# or (N,)
_CHECKED = tuple((name, "map" if name in MAP_FIELDS else "cells" if name.endswith("cells") else "one",
                  np.dtype(TransitionBatch.DTYPES[name])) for name in _FIELD_NAMES)


# The two element-wise checks of ``validate`` as one-pass kernels (every shard runs them on every message,
# where numpy would make several passes and temporaries). Each has its numpy twin below, which the tests hold
# it to. They keep the GIL (no ``nogil``): each is too short for another thread to use the time, and each
# release lets a waiting thread (a zenoh callback) take the GIL, which the caller then waits to get back
# (it slowed a shard's inserts, in ``lakefleet bench pipeline``, while they still ran in a zenoh callback).


def unit_f16(values: np.ndarray) -> bool:
    """Whether every float16 of ``values`` is finite and in [0, 1] (-0.0 counts as 0)."""
    return bool(_unit_f16_bits(np.ascontiguousarray(values).view(np.uint16).reshape(-1)))


def unit_f16_reference(values: np.ndarray) -> bool:
    # On the bit patterns, "finite and in [0, 1]" is "sign bit clear (or -0.0) and magnitude bits <= those
    # of 1.0" (NaN and inf are above); float16 arithmetic is slow in numpy.
    bits = values.view(np.uint16)
    return not (bits.size and (bits.max() > 0x8000 or (bits & 0x7FFF).max() > 0x3C00))


def finite_within(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> bool:
    """Whether every value of the float32 / float64 array ``values`` is finite and in ``[lo, hi]`` (None: no
    bound), in one pass."""
    return not _outside(np.ascontiguousarray(values).reshape(-1), -np.inf if lo is None else float(lo),
                        np.inf if hi is None else float(hi))


def finite_within_reference(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> bool:
    return bool(np.all(np.isfinite(values)) and (lo is None or not values.size or values.min() >= lo)
                and (hi is None or not values.size or values.max() <= hi))


def row_run(index: np.ndarray, n_rows: int) -> int:
    """For the non-empty row indices ``index``: -1 when one lies outside ``[0, n_rows)``, ``index[0]`` when
    they run ``index[0], index[0] + 1, ...`` (the maps are a slice of the rows: a view, no gather), else -2."""
    return int(_row_run(index, n_rows))


def cells_on_grid(cells: np.ndarray, shape: tuple[int, int]) -> bool:
    """Whether every ``(row, col)`` of the ``(..., 2)`` int16 ``cells`` lies on the ``shape`` grid."""
    return bool(_cells_in(np.ascontiguousarray(cells).reshape(-1, 2), int(shape[0]), int(shape[1])))


def cells_on_grid_reference(cells: np.ndarray, shape: tuple[int, int]) -> bool:
    return not (cells.size and (cells.min() < 0 or np.any(cells[..., 0] >= shape[0])
                                or np.any(cells[..., 1] >= shape[1])))


@njit(cache=True)
def _unit_f16_bits(bits):  # pragma: no cover - compiled
    # branch-free (a select and a max per element), so LLVM vectorises it; -0.0 (0x8000) counts as 0
    peak = np.uint16(0)
    for k in range(bits.shape[0]):
        b = bits[k]
        peak = max(peak, b if b != 0x8000 else np.uint16(0))
    return peak <= 0x3C00


@njit(cache=True)
def _outside(values, lo, hi):  # pragma: no cover - compiled
    for k in range(values.shape[0]):
        v = values[k]
        if not (np.isfinite(v) and v >= lo and v <= hi):  # NaN fails every comparison
            return True
    return False


@njit(cache=True)
def _row_run(index, n_rows):  # pragma: no cover - compiled
    # one pass instead of numpy's min, max and diff
    start = index[0]
    run = True
    for k in range(index.shape[0]):
        i = index[k]
        if i < 0 or i >= n_rows:
            return -1
        run = run and i == start + k
    return start if run else -2


@njit(cache=True)
def _cells_in(cells, rows, cols):  # pragma: no cover - compiled
    for k in range(cells.shape[0]):
        if cells[k, 0] < 0 or cells[k, 0] >= rows or cells[k, 1] < 0 or cells[k, 1] >= cols:
            return False
    return True


@njit(cache=True)
def _value_problem(reward, discount, action, agent, demo, cells, next_cells, n_headings, n_agents, rows,
                   cols):  # pragma: no cover - compiled
    # every value check of ``validate`` but the maps' in one pass (no numpy passes and temporaries, on every
    # message a shard takes); rows < 0: no grid to check the cells against
    for k in range(reward.shape[0]):
        r, d = reward[k], discount[k]
        if not (np.isfinite(r) and d >= 0 and d <= 1):  # NaN fails the comparisons
            return True
        if action[k] >= n_headings or agent[k] < 0 or agent[k] >= n_agents or demo[k] > 1:
            return True
    return rows >= 0 and not (_cells_in(cells, rows, cols) and _cells_in(next_cells, rows, cols))
