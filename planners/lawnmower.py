"""``lawnmower``: the boustrophedon survey field teams fly today, one band of the lake per boat.

A plan is ``(n_agents, n_steps)`` int64 headings (indices into ``common.lake.fleet.HEADINGS``, clockwise from
north, north = decreasing row); boat ``i`` takes ``plan[i, t]`` at step ``t``. Units are cells; a cell
``(r, c)`` is the position ``(r, c)``; one move is one cell (``step_length`` 1).

``lawnmower_plan(nav, start, n_steps, axis=, spacing=, offset=)`` builds one plan:

- ``nav (H, W)`` 0/1 (1 = water), ``start (n_agents, 2)`` int cells ``(row, col)`` on water.
- Moves use only the four axis headings N=0, E=2, S=4, W=6, so boats stay on integer cells and travel over
  4-connected water. The fleet's water is the water 4-connected to some boat's start.
- The fleet's water is cut into ``n_agents`` bands of (nearly) equal water area: for ``axis=0`` a band is a
  range of rows and its sweep lines are rows, for ``axis=1`` columns. A band's lines are swept in passes: the
  first takes every ``spacing``-th line starting ``offset`` lines into the band, the second the lines
  ``spacing // 2`` further on, in the opposite order (on the way back), then the remaining lines, if any.
- Boats are assigned to bands minimising the total shortest-path distance (4-connected, over water) from
  each start to the nearest end of its band's first or last line of the first pass
  (``scipy.optimize.linear_sum_assignment``); the boat starts its band at that end.
- A line may hold several water segments (an irregular shore): the boat takes them in order, entering the
  line at the end nearer to it (boustrophedon). Between segments and lines it follows a shortest path. A
  segment the boat cannot reach (another 4-connected region) is skipped.
- When a boat has swept its whole band before ``n_steps``, it keeps going to the nearest cell the fleet has
  visited least (every boat's sweep counted, and the extra moves of the boats before it), over and over.
- A boat whose cell has no water 4-neighbour cannot move along an axis; it alternates SE (3) and NW (7),
  which keep it inside its cell (SE from an integer cell stays in that cell, NW brings it back exactly).
- Every move keeps its boat on water: a plan never collides.

``LAWNMOWER_VARIANTS``: the ``(axis, spacing, offset)`` triples the policy tries (both axes, spacing 2 and 3).

``Lawnmower(settings)`` is the policy (the interface of ``evaluation.policies``): at ``reset`` it builds
every variant's plan for the steps the episode has left from the boats' cells, scores each by the exact U
it leaves (``PlanEvaluator.uncertainty`` with ``kernel_cutoff=None``: the map's uncertainty summed over water
divided by the grid's cell count, as ``LakeEnv`` reports it in ``info["mean_uncertainty"]``), and plays the
best (ties: the first in the list). Deterministic: the generator is not used. ``report()`` names the chosen
variant and every variant's U. It needs ``step_length`` 1 and boats on integer cells at ``reset``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage, sparse
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import shortest_path

from common.config import EnvSettings
from common.lake.env import LakeEnv
from planners.rollouts import PlanEvaluator

NORTH, EAST, SOUTH, WEST = 0, 2, 4, 6  # the axis headings (indices into HEADINGS)
HOVER = (3, 7)  # SE then NW: stays in the cell of an integer position, and comes back to it exactly
# (axis, spacing, offset): both axes, every 2nd line (both phases) and every 3rd line (all three phases)
LAWNMOWER_VARIANTS: tuple[tuple[int, int, int], ...] = tuple(
    (axis, spacing, offset) for axis in (0, 1) for spacing, offset in ((2, 0), (2, 1), (3, 0), (3, 1), (3, 2))
)
_HEADING_OF = {(-1, 0): NORTH, (0, 1): EAST, (1, 0): SOUTH, (0, -1): WEST}


class _Water:
    """The 4-connected water graph of a map: cell index <-> (row, col), shortest paths."""

    def __init__(self, nav: np.ndarray) -> None:
        water = np.asarray(nav) == 1
        self.shape = water.shape
        self.cells = np.argwhere(water).astype(np.int64)  # (n, 2), row-major order
        self.index = np.full(water.shape, -1, dtype=np.int64)
        self.index[water] = np.arange(len(self.cells))
        a = np.concatenate([self.index[:, :-1][water[:, :-1] & water[:, 1:]],
                            self.index[:-1, :][water[:-1, :] & water[1:, :]]])
        b = np.concatenate([self.index[:, 1:][water[:, :-1] & water[:, 1:]],
                            self.index[1:, :][water[:-1, :] & water[1:, :]]])
        n = len(self.cells)
        self.graph = sparse.csr_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
        labels, _ = ndimage.label(water)  # 4-connected regions
        self.region = labels[water]  # (n,) region label of each water cell

    def paths_from(self, source: int | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (moves, ``inf`` unreachable) and predecessors (-9999: none) from ``source``."""
        dist, pred = shortest_path(self.graph, method="D", directed=False, unweighted=True, indices=source,
                                   return_predecessors=True)
        return dist, pred

    @staticmethod
    def path(pred: np.ndarray, target: int) -> list[int]:
        """The cells after the source up to ``target`` (empty when ``target`` is the source)."""
        out = []
        while target >= 0:
            out.append(int(target))
            target = int(pred[target])
        out.reverse()
        return out[1:]


def _check(nav: np.ndarray, start: np.ndarray, n_steps: int, axis: int, spacing: int, offset: int) -> None:
    if nav.ndim != 2:
        raise ValueError(f"nav: expected an (H, W) 0/1 grid, got shape {nav.shape}")
    if start.ndim != 2 or start.shape[1] != 2 or len(start) < 1:
        raise ValueError(f"start: expected (n_agents, 2) cells (row, col), got shape {start.shape}")
    for r, c in start:
        if not (0 <= r < nav.shape[0] and 0 <= c < nav.shape[1]) or nav[r, c] != 1:
            raise ValueError(f"start: cell {[int(r), int(c)]} is not a water cell of the map")
    if axis not in (0, 1):
        raise ValueError(f"axis: must be 0 (rows) or 1 (columns), got {axis!r}")
    if spacing < 1:
        raise ValueError(f"spacing: must be at least 1 line, got {spacing!r}")
    if offset < 0:
        raise ValueError(f"offset: must be >= 0, got {offset!r}")
    if n_steps < 0:
        raise ValueError(f"n_steps: must be >= 0, got {n_steps!r}")


def _bands(line_of: np.ndarray, n_lines: int, n_bands: int) -> list[tuple[int, int]]:
    """``n_bands`` ranges ``[lo, hi)`` of lines holding (nearly) equal numbers of the cells ``line_of``."""
    counts = np.bincount(line_of, minlength=n_lines)
    cum = np.concatenate([[0], np.cumsum(counts)])
    total = cum[-1]
    cuts = [int(np.argmin(np.abs(cum - k * total / n_bands))) for k in range(1, n_bands)]
    edges = np.maximum.accumulate(np.array([0, *cuts, n_lines]))
    return [(int(edges[k]), int(edges[k + 1])) for k in range(n_bands)]


def _passes(lo: int, hi: int, spacing: int, offset: int) -> list[list[int]]:
    """The band's lines in passes: every ``spacing``-th line from ``lo + offset``, then ``spacing // 2`` further
    on, then the other phases; every line of the band belongs to one pass."""
    shifts = [0, spacing // 2, *range(spacing)]
    phases = list(dict.fromkeys((offset + s) % spacing for s in shifts))
    return [[r for r in range(lo, hi) if (r - lo) % spacing == phase] for phase in phases]


def lawnmower_plan(nav: np.ndarray, start: np.ndarray, n_steps: int, *, axis: int, spacing: int,
                   offset: int) -> np.ndarray:
    """The lawnmower plan ``(n_agents, n_steps)`` int64 of the module docstring."""
    nav = np.asarray(nav)
    start = np.asarray(start, dtype=np.int64)
    n_steps = int(n_steps)
    _check(nav, start, n_steps, axis, spacing, offset)
    water = _Water(nav)
    n_agents = len(start)
    sources = water.index[start[:, 0], start[:, 1]]
    regions = water.region[sources]
    fleet = np.isin(water.region, regions)  # the water some boat can reach
    line_of = water.cells[:, axis]
    along = water.cells[:, 1 - axis]
    n_lines = nav.shape[axis]

    # every line's water segments (fleet water only), as (first, last) cell indices along the line
    segments: dict[int, list[tuple[int, int]]] = {}
    grid_index = water.index if axis == 0 else water.index.T
    for line in np.unique(line_of[fleet]):
        cols = np.sort(along[fleet & (line_of == line)])
        breaks = np.flatnonzero(np.diff(cols) > 1)
        firsts = np.concatenate([[cols[0]], cols[breaks + 1]])
        lasts = np.concatenate([cols[breaks], [cols[-1]]])
        segments[int(line)] = [(int(grid_index[line, a]), int(grid_index[line, b])) for a, b in zip(firsts, lasts,
                                                                                                       strict=True)]
    bands = _bands(line_of[fleet], n_lines, n_agents)
    band_passes = [[[r for r in p if r in segments] for p in _passes(lo, hi, spacing, offset)] for lo, hi in bands]
    dist0, _ = water.paths_from(sources)
    dist0 = np.atleast_2d(dist0)
    big = 4.0 * len(water.cells) + 1.0

    def ends(passes: list[list[int]]) -> tuple[list[int], list[int]]:
        first = next((p for p in passes if p), [])
        if not first:
            return [], []
        head, tail = segments[first[0]], segments[first[-1]]
        return [head[0][0], head[-1][1]], [tail[0][0], tail[-1][1]]

    def reach(boat: int, cells: list[int]) -> float:
        return float(min(dist0[boat, cells], default=0.0)) if cells else 0.0

    cost = np.zeros((n_agents, n_agents))
    for k, passes in enumerate(band_passes):
        head, tail = ends(passes)
        for i in range(n_agents):
            cost[i, k] = min(reach(i, head + tail), big) if head else 0.0
    boats, assigned = linear_sum_assignment(cost)
    band_of = dict(zip(boats.tolist(), assigned.tolist(), strict=True))

    paths: list[list[int]] = []
    for i in range(n_agents):
        passes = band_passes[band_of[i]]
        head, tail = ends(passes)
        if head and reach(i, tail) < reach(i, head):  # start at the band's far end: every pass reversed
            passes = [p[::-1] for p in passes]
        order = [line for k, p in enumerate(passes) for line in (p if k % 2 == 0 else p[::-1])]
        paths.append(_sweep(water, int(sources[i]), order, segments, n_steps))

    visits = np.zeros(len(water.cells), dtype=np.int64)
    for path in paths:
        np.add.at(visits, path, 1)
    plan = np.zeros((n_agents, n_steps), dtype=np.int64)
    for i, path in enumerate(paths):
        if len(path) - 1 < n_steps:
            extra = _pad(water, path, visits, n_steps)
            np.add.at(visits, extra, 1)
            path = path + extra
        if len(path) == 1:  # no water 4-neighbour: stay in the cell
            plan[i] = np.resize(np.array(HOVER), n_steps)
            continue
        steps = water.cells[path[1 : n_steps + 1]] - water.cells[path[:n_steps]]
        plan[i] = [_HEADING_OF[(int(dr), int(dc))] for dr, dc in steps]
    return plan


def _sweep(water: _Water, source: int, order: list[int], segments: dict[int, list[tuple[int, int]]],
           n_steps: int) -> list[int]:
    """The cells ``[source, ...]`` of a boat sweeping the lines ``order`` (at least ``n_steps`` moves, or
    all of them)."""
    path = [source]
    for line in order:
        if len(path) - 1 >= n_steps:
            break
        dist, pred = water.paths_from(path[-1])
        segs = [s for s in segments[line] if np.isfinite(dist[s[0]])]
        if not segs:
            continue
        if dist[segs[-1][1]] < dist[segs[0][0]]:  # enter at the nearer end
            segs = [(b, a) for a, b in segs[::-1]]
        for k, (a, b) in enumerate(segs):
            if k:
                dist, pred = water.paths_from(path[-1])
            path += water.path(pred, a)
            here, there = water.cells[a], water.cells[b]
            span = int(np.abs(there - here).sum())  # a segment is a straight run of water along its line
            unit = (there - here) // max(span, 1)
            path += [int(water.index[tuple(here + unit * j)]) for j in range(1, span + 1)]
            if len(path) - 1 >= n_steps:
                break
    return path


def _pad(water: _Water, path: list[int], visits: np.ndarray, n_steps: int) -> list[int]:
    """Moves after a finished sweep: to the nearest cell the fleet visited least, again and again, until the
    path has ``n_steps`` moves; ``visits`` (every cell's visits by the fleet so far) is not changed."""
    extra: list[int] = []
    here = path[-1]
    region = water.region == water.region[here]
    if region.sum() < 2:
        return extra
    counts = visits.copy()
    while len(path) - 1 + len(extra) < n_steps:
        dist, pred = water.paths_from(here)
        ok = region & np.isfinite(dist)
        ok[here] = False
        least = counts[ok].min()
        candidates = np.flatnonzero(ok & (counts == least))
        target = int(candidates[np.argmin(dist[candidates])])
        leg = water.path(pred, target)
        np.add.at(counts, leg, 1)
        extra += leg
        here = target
    return extra[: n_steps - (len(path) - 1)]


class Lawnmower:
    """``lawnmower``: the best of ``LAWNMOWER_VARIANTS`` by exact U, planned at reset and played open loop."""

    name = "lawnmower"

    def __init__(self, settings: EnvSettings,
                 variants: tuple[tuple[int, int, int], ...] = LAWNMOWER_VARIANTS) -> None:
        if settings.step_length != 1.0:
            raise ValueError(f"step_length: the lawnmower moves one cell a step, got {settings.step_length}")
        if not variants:
            raise ValueError("variants: at least one (axis, spacing, offset) is needed")
        self.settings = settings
        self.variants = tuple(tuple(int(x) for x in v) for v in variants)
        self.evaluator = PlanEvaluator(settings, len(self.variants), kernel_cutoff=None)
        self.plan = np.zeros((settings.n_agents, 0), dtype=np.int64)
        self.first_step = 0
        self.scores = np.zeros(0)
        self.best = 0

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        positions = env.positions
        if not np.array_equal(positions, np.round(positions)):
            raise ValueError("lawnmower: the boats must be on integer cells at reset")
        n_steps = env.settings.max_steps - env.steps
        nav = env.state.nav
        cells = positions.astype(np.int64)
        plans = np.stack([lawnmower_plan(nav, cells, n_steps, axis=a, spacing=s, offset=o)
                          for a, s, o in self.variants])
        self.plans = plans  # every variant's plan, (n_variants, n_agents, n_steps): seeds for the annealer
        self.scores = self.evaluator.uncertainty(env, plans)
        self.best = int(np.argmin(self.scores))  # ties: the first
        self.plan = plans[self.best]
        self.first_step = env.steps

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        return self.plan[:, env.steps - self.first_step].copy()

    def report(self) -> dict[str, Any]:
        if len(self.scores) != len(self.variants):  # not reset yet
            return {}
        axis, spacing, offset = self.variants[self.best]
        return {"variant": {"axis": axis, "spacing": spacing, "offset": offset},
                "uncertainty": float(self.scores[self.best]),
                "variants": [{"axis": a, "spacing": s, "offset": o, "uncertainty": float(u)}
                             for (a, s, o), u in zip(self.variants, self.scores, strict=True)]}
