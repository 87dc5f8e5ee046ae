"""Sum, min and max trees over the slots of a replay store, vectorised over batches of slots.

The three trees share one layout: ``leaves`` (the smallest power of two >= capacity) leaves at positions
``leaves .. 2*leaves - 1`` of a flat array, node ``i`` has children ``2i`` and ``2i + 1``, the root is node 1.
A leaf holds a slot's scaled priority ``p**alpha`` (an empty slot: 0 in the sum tree, +inf in the min tree,
0 in the max tree). Updates walk each written leaf's path to the root and prefix-sum searches walk from the
root down, in numba kernels (far cheaper for a batch than a numpy loop over the levels); ``set_reference``
and ``find_reference`` are the vectorised numpy twins the tests hold them to.

Inner nodes are always recomputed from their two children, never adjusted by a difference, so the sum tree
does not drift however many updates it sees.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# A batch touching more than this fraction of the leaves rebuilds the trees level by level instead.
_REBUILD_FRACTION = 1 / 16


class PriorityTree:
    """Sum, min and max of the scaled priorities of ``capacity`` slots."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity: must be >= 1 (got {capacity})")
        self.capacity = int(capacity)
        self.depth = max(0, (self.capacity - 1).bit_length())
        self.leaves = 1 << self.depth
        self._sum = np.zeros(2 * self.leaves, dtype=np.float64)
        self._min = np.full(2 * self.leaves, np.inf, dtype=np.float64)
        self._max = np.zeros(2 * self.leaves, dtype=np.float64)

    @staticmethod
    def bytes_for(capacity: int) -> int:
        """Bytes the three trees take for ``capacity`` slots."""
        leaves = 1 << max(0, (int(capacity) - 1).bit_length())
        return 3 * 2 * leaves * np.dtype(np.float64).itemsize

    @property
    def nbytes(self) -> int:
        return self._sum.nbytes + self._min.nbytes + self._max.nbytes

    @property
    def total(self) -> float:
        """Sum of the leaves."""
        return float(self._sum[1])

    @property
    def min(self) -> float:
        """Smallest leaf of the filled slots (+inf when none)."""
        return float(self._min[1])

    @property
    def max(self) -> float:
        """Largest leaf of the filled slots (0 when none)."""
        return float(self._max[1])

    def values(self, slots: np.ndarray) -> np.ndarray:
        """Scaled priorities of ``slots``: ``(B,)`` float64."""
        return self._sum[np.asarray(slots, dtype=np.int64) + self.leaves]

    def set(self, slots: np.ndarray, values: np.ndarray) -> None:
        """Write ``values`` (``(B,)`` float64, > 0) into distinct ``slots`` (``(B,)`` int); fix the parents.

        ``values`` of 0 empty a slot (it then counts for neither the min nor the max).
        """
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        values = np.ascontiguousarray(values, dtype=np.float64)
        if slots.size == 0:
            return
        if slots.size > self.leaves * _REBUILD_FRACTION:
            self.set_reference(slots, values)
            return
        _set_paths(self._sum, self._min, self._max, self.leaves, slots, values)

    def set_reference(self, slots: np.ndarray, values: np.ndarray) -> None:
        """``set``, vectorised over the batch level by level in numpy (the twin the kernel is tested
        against, and the path for batches that rebuild the trees)."""
        slots = np.asarray(slots, dtype=np.int64)
        values = np.asarray(values, dtype=np.float64)
        if slots.size == 0:
            return
        nodes = slots + self.leaves
        self._sum[nodes] = values
        self._min[nodes] = np.where(values > 0, values, np.inf)
        self._max[nodes] = values
        if slots.size > self.leaves * _REBUILD_FRACTION:
            self._rebuild()
            return
        for _ in range(self.depth):
            nodes >>= 1  # duplicate parents all receive the same value, so no np.unique is needed
            left, right = 2 * nodes, 2 * nodes + 1
            self._sum[nodes] = self._sum[left] + self._sum[right]
            self._min[nodes] = np.minimum(self._min[left], self._min[right])
            self._max[nodes] = np.maximum(self._max[left], self._max[right])

    def set_all(self, values: np.ndarray) -> None:
        """Replace every leaf: ``values`` ``(n,)`` float64 for slots ``0 .. n-1``, the rest emptied."""
        values = np.asarray(values, dtype=np.float64)
        leaves = np.zeros(self.leaves, dtype=np.float64)
        leaves[: values.shape[0]] = values
        self._sum[self.leaves:] = leaves
        self._min[self.leaves:] = np.where(leaves > 0, leaves, np.inf)
        self._max[self.leaves:] = leaves
        self._rebuild()

    def _rebuild(self) -> None:
        for level in range(self.depth - 1, -1, -1):
            lo, hi = 1 << level, 1 << (level + 1)
            self._sum[lo:hi] = self._sum[hi: 2 * hi: 2] + self._sum[hi + 1: 2 * hi: 2]
            self._min[lo:hi] = np.minimum(self._min[hi: 2 * hi: 2], self._min[hi + 1: 2 * hi: 2])
            self._max[lo:hi] = np.maximum(self._max[hi: 2 * hi: 2], self._max[hi + 1: 2 * hi: 2])

    def find(self, mass: np.ndarray) -> np.ndarray:
        """``find_reference``, in a numba kernel."""
        mass = np.ascontiguousarray(mass, dtype=np.float64)
        return _find(self._sum, self.depth, self.leaves, mass)

    def find_reference(self, mass: np.ndarray) -> np.ndarray:
        """Slots whose cumulative-priority interval holds each of ``mass`` (``(B,)`` float64 in [0, total)).

        Slot ``i`` covers ``[sum of leaves before i, that + leaf i)``. A mass pushed onto an empty subtree by
        rounding is steered into its non-empty sibling, so an empty slot is never returned.
        Returns ``(B,)`` int64 slots.
        """
        mass = np.array(mass, dtype=np.float64)
        nodes = np.ones(mass.shape[0], dtype=np.int64)
        for _ in range(self.depth):
            left_mass = self._sum[2 * nodes]
            right_mass = self._sum[2 * nodes + 1]
            go_right = ((mass >= left_mass) & (right_mass > 0)) | (left_mass <= 0)
            mass -= np.where(go_right, left_mass, 0.0)
            nodes = 2 * nodes + go_right
        return nodes - self.leaves


@njit(cache=True, nogil=True)
def _set_paths(tree_sum, tree_min, tree_max, leaves, slots, values):  # pragma: no cover - compiled
    for k in range(slots.shape[0]):
        node = slots[k] + leaves
        value = values[k]
        tree_sum[node] = value
        tree_min[node] = value if value > 0 else np.inf
        tree_max[node] = value
    for k in range(slots.shape[0]):
        node = (slots[k] + leaves) >> 1
        while node >= 1:
            left = 2 * node
            tree_sum[node] = tree_sum[left] + tree_sum[left + 1]
            tree_min[node] = min(tree_min[left], tree_min[left + 1])
            tree_max[node] = max(tree_max[left], tree_max[left + 1])
            node >>= 1


@njit(cache=True, nogil=True)
def _find(tree_sum, depth, leaves, mass):  # pragma: no cover - compiled
    out = np.empty(mass.shape[0], dtype=np.int64)
    for k in range(mass.shape[0]):
        m = mass[k]
        node = 1
        for _ in range(depth):
            left_mass = tree_sum[2 * node]
            right_mass = tree_sum[2 * node + 1]
            go_right = (m >= left_mass and right_mass > 0) or left_mass <= 0
            if go_right:
                m -= left_mass
                node = 2 * node + 1
            else:
                node = 2 * node
        out[k] = node - leaves
    return out
