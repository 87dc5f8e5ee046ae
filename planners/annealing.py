"""The offline optimiser ``sa``: simulated annealing over the whole mission's joint plan.

For the paper's metric the uncertainty a plan leaves does not depend on what the boats measure nor on the
order of the samples (legacy: a cell ends at ``max(0, 1 - 0.75 sum_s k(s, cell))``; gp: the posterior
variance ignores the observed values), so the best policy for a mission is a plan optimised at reset from the
starts and the map alone, then played.

The plan
--------
``plan (n_agents, T)`` int64 headings (``common.lake.fleet.HEADINGS``). Boat ``i`` samples at its positions
``pos[i, 0..T]``: ``pos[i, 0]`` its start, ``pos[i, t + 1] = round(pos[i, t] + step_length * HEADINGS[plan[i, t]],
12)``, exactly the env's arithmetic (``fleet.fleet_step``), so a plan replays in ``LakeEnv`` to the same
positions. A plan whose move would put a boat on land or off the grid is never accepted: every plan the
annealer holds is collision-free.

The objective (lower is better), the sum of the final uncertainty over water cells:

``legacy``  ``sum_a max(0, 1 - 0.75 S_a)``, ``S_a = sum_s k(|s - a|)`` over samples ``s`` within
            ``LEGACY_RADIUS`` lengthscales of cell ``a``: an incremental form (adding or removing a sample
            touches the cells within that radius).
``gp``      ``sum_a var_a`` with ``var_a`` the posterior variance of cell ``a`` given only the samples within
            ``GP_RADIUS`` lengthscales of it, its ``GP_NEAREST`` nearest where there are more (a local GP, one
            small Cholesky solve per cell, the kernel read from a table linear in squared distance); moving a
            sample recomputes the cells near its old and new position, found through per-cell linked lists.

Both are proxies of the env's exact U, computed only to rank plans; the planner's result is replayed
exactly (``rollouts.PlanEvaluator.uncertainty``) and the policy plays the best of its seeds and its result.

The moves (one boat ``i`` a move, positions recomputed from the first changed heading until they meet
the old path again, so a move that keeps the end point costs only the samples it moves):

``change``    one heading replaced (the rest of the path translates);
``swap``      two headings up to ``SWAP_REACH`` steps apart exchanged (the samples between them move);
``reverse``   a window of up to ``WINDOW`` headings reversed (end point kept);
``rotate``    a heading moved to another place of a window (the samples between move by its vector);
``bump``      an opposite pair ``(h, reverse h)`` within a window replaced by another opposite pair (the
              stretch between them moves sideways; end point kept);
``redraw``    a run of up to ``REDRAW`` headings drawn anew.

Schedule: exponential cooling from ``T0`` to ``T0 * COOLING_END`` over the chain's iterations; ``T0`` is
``START_TEMPERATURE`` times the median worsening of ``CALIBRATION_MOVES`` random moves from the seed.
The budget is counted in moves, not seconds: ``saN`` runs ``N * MOVES_PER_SECOND[model]`` moves (a fixed
rate, so a mission's plan is the same on any machine and any load); ``sa`` is ``sa10``. The moves split
over ``starts`` chains, each from its own seed plan, and a final reheated chain from the best of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from common.lake.fleet import HEADINGS, N_HEADINGS, POSITION_DECIMALS
from common.lake.gp import LEGACY_FACTOR, matern

LEGACY_RADIUS = 8.0  # lengthscales (6 cells at the default 0.75): k = 1.5e-5 there at nu 1.5
GP_RADIUS = 4.0  # lengthscales (3 cells)
SWAP_REACH = 8
WINDOW = 12
REDRAW = 4
# move kinds, and their probabilities per model
MOVES = ("change", "swap", "reverse", "rotate", "bump", "redraw")
# The two moves that translate the rest of a path (change, redraw) touch some 50 samples where the others
# touch a few: the gp objective, dearer a sample, spends fewer of its proposals on them.
MOVE_WEIGHTS = {"legacy": np.array([0.06, 0.26, 0.18, 0.2, 0.24, 0.06]),
                "gp": np.array([0.02, 0.28, 0.2, 0.22, 0.26, 0.02])}
CALIBRATION_MOVES = 400
START_TEMPERATURE = 0.3
COOLING_END = 1e-3
MOVES_PER_SECOND = {"legacy": 60_000, "gp": 14_000}  # the budget's unit: moves a "second" of ``saN``
TABLE_STEP = 4.5e-4  # squared lengthscales: the gp objective reads the kernel from a table at these steps
GP_NEAREST = 12  # a cell's local GP conditions on at most its 12 nearest samples
REVERSE = np.array([(h + N_HEADINGS // 2) % N_HEADINGS for h in range(N_HEADINGS)], dtype=np.int64)
OBJ_LEGACY = 1
OBJ_GP = 0


@dataclass(frozen=True)
class AnnealSettings:
    """One planner run: ``moves`` in all over ``starts`` chains and a reheated chain (``reheat`` of the
    moves), the objective's radii and the schedule."""

    moves: int
    starts: int = 1
    reheat: float = 0.0
    start_temperature: float = START_TEMPERATURE
    cooling_end: float = COOLING_END


# ----------------------------------------------------------------------------------------------------------
# Compiled core.


@njit(cache=True)
def _seed(seed: int) -> None:
    np.random.seed(seed)


@njit(cache=True)
def _positions(start: np.ndarray, plan: np.ndarray, headings: np.ndarray, step: float, out: np.ndarray) -> None:
    """``out (n_agents, T + 1, 2)`` the positions of ``plan`` from ``start (n_agents, 2)``."""
    n_agents, horizon = plan.shape
    for i in range(n_agents):
        out[i, 0, 0] = start[i, 0]
        out[i, 0, 1] = start[i, 1]
        for t in range(horizon):
            a = plan[i, t]
            out[i, t + 1, 0] = round(out[i, t, 0] + step * headings[a, 0], POSITION_DECIMALS)
            out[i, t + 1, 1] = round(out[i, t, 1] + step * headings[a, 1], POSITION_DECIMALS)


@njit(cache=True)
def _on_water(x0: float, x1: float, nav: np.ndarray) -> bool:
    r = int(math.floor(x0))
    c = int(math.floor(x1))
    return 0 <= r < nav.shape[0] and 0 <= c < nav.shape[1] and nav[r, c] == 1


@njit(cache=True)
def _legacy_patch(x0: float, x1: float, sign: float, radius: float, nu: float, lengthscale: float,
                  cell_index: np.ndarray, S: np.ndarray, stamp: np.ndarray, mark: int, touched: np.ndarray,
                  n_touched: int, saved: np.ndarray) -> int:
    """Add ``sign * k`` of a sample at ``(x0, x1)`` to ``S`` on the water cells within ``radius``, saving each
    cell's value the first time ``mark`` touches it; returns the touched count."""
    height, width = cell_index.shape
    r_lo = max(0, int(math.floor(x0 - radius)))
    r_hi = min(height - 1, int(math.ceil(x0 + radius)))
    c_lo = max(0, int(math.floor(x1 - radius)))
    c_hi = min(width - 1, int(math.ceil(x1 + radius)))
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            idx = cell_index[r, c]
            if idx < 0:
                continue
            d = math.sqrt((r - x0) ** 2 + (c - x1) ** 2)
            if d > radius:
                continue
            if stamp[idx] != mark:
                stamp[idx] = mark
                saved[idx] = S[idx]
                touched[n_touched] = idx
                n_touched += 1
            S[idx] += sign * matern(d, nu, lengthscale)
    return n_touched


@njit(cache=True)
def _legacy_value(s: float) -> float:
    return max(0.0, 1.0 - LEGACY_FACTOR * s)


@njit(cache=True, inline="always")
def _k2(d2: float, table: np.ndarray, per_step: float) -> float:
    """The kernel at squared distance ``d2`` (cells) from ``table`` (values at ``d2 = j / per_step``), linear
    interpolation; 0 beyond the table."""
    u = d2 * per_step
    j = int(u)
    if j >= table.shape[0] - 1:
        return 0.0
    f = u - j
    return table[j] + f * (table[j + 1] - table[j])


def kernel_table(radius: float, nu: float, lengthscale: float) -> np.ndarray:
    """Kernel values at squared distances (cells) ``0, step, 2 step ...`` up to ``radius**2`` (and one past),
    ``step = TABLE_STEP * lengthscale**2``. The gp objective takes ``2 * GP_RADIUS`` lengthscales: two samples
    near one cell are at most that far apart."""
    step = TABLE_STEP * lengthscale * lengthscale
    from common.lake.gp import matern_matrix

    d = np.sqrt(np.arange(int(radius * radius / step) + 2) * step)
    return matern_matrix(np.zeros((1, 2)), np.stack([d, np.zeros_like(d)], 1), nu, lengthscale)[0]


@njit(cache=True)
def _local_variance(a0: float, a1: float, radius: float, table: np.ndarray, per_step: float, noise: float,
                    flat: np.ndarray, head: np.ndarray, nxt: np.ndarray, width: int, height: int,
                    near: np.ndarray, K: np.ndarray, kv: np.ndarray) -> float:
    """Posterior variance at the point ``(a0, a1)`` given the samples within ``radius`` of it (found through
    the per-cell lists ``head``/``nxt`` over ``flat (N, 2)`` sample positions), its ``GP_NEAREST`` nearest
    where there are more; ``near`` and ``kv`` hold ``N`` entries, ``K`` ``GP_NEAREST`` squared."""
    n = 0
    r_lo = max(0, int(math.floor(a0 - radius)))
    r_hi = min(height - 1, int(math.floor(a0 + radius)))
    c_lo = max(0, int(math.floor(a1 - radius)))
    c_hi = min(width - 1, int(math.floor(a1 + radius)))
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            s = head[r * width + c]
            while s >= 0:
                d2 = (flat[s, 0] - a0) ** 2 + (flat[s, 1] - a1) ** 2
                if d2 <= radius * radius:
                    near[n] = s
                    kv[n] = _k2(d2, table, per_step)
                    n += 1
                s = nxt[s]
    if n == 0:
        return 1.0
    if n > GP_NEAREST:  # keep the GP_NEAREST nearest (ties: the lower sample index), a function of the state
        for i in range(GP_NEAREST):
            best = i
            for j in range(i + 1, n):
                if kv[j] > kv[best] or (kv[j] == kv[best] and near[j] < near[best]):
                    best = j
            swap_sample = near[i]
            near[i] = near[best]
            near[best] = swap_sample
            swap_k = kv[i]
            kv[i] = kv[best]
            kv[best] = swap_k
        n = GP_NEAREST
    # Cholesky of K = k(near, near) + noise I, in place (lower triangle), then var = 1 - |L^-1 kv|^2
    for i in range(n):
        si = near[i]
        for j in range(i + 1):
            sj = near[j]
            if i == j:
                v = 1.0 + noise
            else:
                v = _k2((flat[si, 0] - flat[sj, 0]) ** 2 + (flat[si, 1] - flat[sj, 1]) ** 2, table,
                         per_step)
            for k in range(j):
                v -= K[i, k] * K[j, k]
            if i == j:
                K[i, i] = math.sqrt(v)
            else:
                K[i, j] = v / K[j, j]
    total = 0.0
    for i in range(n):
        v = kv[i]
        for k in range(i):
            v -= K[i, k] * kv[k]
        kv[i] = v / K[i, i]
        total += kv[i] * kv[i]
    return max(0.0, 1.0 - total)


@njit(cache=True)
def _list_remove(s: int, cell: int, head: np.ndarray, nxt: np.ndarray, prv: np.ndarray) -> None:
    if prv[s] >= 0:
        nxt[prv[s]] = nxt[s]
    else:
        head[cell] = nxt[s]
    if nxt[s] >= 0:
        prv[nxt[s]] = prv[s]
    nxt[s] = -1
    prv[s] = -1


@njit(cache=True)
def _list_insert(s: int, cell: int, head: np.ndarray, nxt: np.ndarray, prv: np.ndarray) -> None:
    nxt[s] = head[cell]
    prv[s] = -1
    if head[cell] >= 0:
        prv[head[cell]] = s
    head[cell] = s


@njit(cache=True)
def _cell_of(x0: float, x1: float, width: int) -> int:
    return int(math.floor(x0)) * width + int(math.floor(x1))


@njit(cache=True)
def _mark_near(x0: float, x1: float, radius: float, cell_index: np.ndarray, stamp: np.ndarray, mark: int,
               touched: np.ndarray, n_touched: int) -> int:
    height, width = cell_index.shape
    r_lo = max(0, int(math.ceil(x0 - radius)))
    r_hi = min(height - 1, int(math.floor(x0 + radius)))
    c_lo = max(0, int(math.ceil(x1 - radius)))
    c_hi = min(width - 1, int(math.floor(x1 + radius)))
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            idx = cell_index[r, c]
            if idx >= 0 and stamp[idx] != mark and (r - x0) ** 2 + (c - x1) ** 2 <= radius * radius:
                stamp[idx] = mark
                touched[n_touched] = idx
                n_touched += 1
    return n_touched


@njit(cache=True)
def _propose(plan_row: np.ndarray, kind: int, new_row: np.ndarray) -> tuple[int, int]:
    """Write a changed copy of one boat's headings into ``new_row``; return the changed span ``(lo, hi)``
    (``lo > hi``: no change)."""
    horizon = plan_row.shape[0]
    for t in range(horizon):
        new_row[t] = plan_row[t]
    if kind == 0:  # change one heading
        t = np.random.randint(horizon)
        g = (plan_row[t] + 1 + np.random.randint(N_HEADINGS - 1)) % N_HEADINGS
        new_row[t] = g
        return t, t
    if kind == 1:  # swap two headings
        t1 = np.random.randint(horizon)
        t2 = t1 + 1 + np.random.randint(SWAP_REACH)
        if t2 >= horizon or plan_row[t1] == plan_row[t2]:
            return 1, 0
        new_row[t1] = plan_row[t2]
        new_row[t2] = plan_row[t1]
        return t1, t2
    if kind == 2:  # reverse a window
        t1 = np.random.randint(horizon)
        t2 = min(horizon - 1, t1 + 1 + np.random.randint(WINDOW - 1))
        if t2 <= t1:
            return 1, 0
        for k in range(t2 - t1 + 1):
            new_row[t1 + k] = plan_row[t2 - k]
        return t1, t2
    if kind == 3:  # rotate: a heading moves to another place of a window
        t1 = np.random.randint(horizon)
        t2 = min(horizon - 1, t1 + 1 + np.random.randint(WINDOW - 1))
        if t2 <= t1:
            return 1, 0
        if np.random.random() < 0.5:  # the heading at t2 goes to t1
            new_row[t1] = plan_row[t2]
            for k in range(t1 + 1, t2 + 1):
                new_row[k] = plan_row[k - 1]
        else:  # the heading at t1 goes to t2
            for k in range(t1, t2):
                new_row[k] = plan_row[k + 1]
            new_row[t2] = plan_row[t1]
        return t1, t2
    if kind == 4:  # bump: an opposite pair replaced by another
        t1 = np.random.randint(horizon)
        want = REVERSE[plan_row[t1]]
        found = 0
        t2 = -1
        for k in range(t1 + 1, min(horizon, t1 + WINDOW + 1)):
            if plan_row[k] == want:
                found += 1
                if np.random.randint(found) == 0:  # uniform among the matches
                    t2 = k
        if t2 < 0:
            return 1, 0
        g = (plan_row[t1] + 1 + np.random.randint(N_HEADINGS - 1)) % N_HEADINGS
        new_row[t1] = g
        new_row[t2] = REVERSE[g]
        return t1, t2
    # redraw a short run
    t1 = np.random.randint(horizon)
    t2 = min(horizon - 1, t1 + np.random.randint(REDRAW))
    for k in range(t1, t2 + 1):
        new_row[k] = np.random.randint(N_HEADINGS)
    return t1, t2


@njit(cache=True)
def _choose_kind(cumulative: np.ndarray) -> int:
    u = np.random.random()
    for k in range(cumulative.shape[0]):
        if u < cumulative[k]:
            return k
    return cumulative.shape[0] - 1


@njit(cache=True)
def _chain(objective: int, plan: np.ndarray, pos: np.ndarray, nav: np.ndarray, cell_index: np.ndarray,
           water_rc: np.ndarray, headings: np.ndarray, step: float, nu: float, lengthscale: float, noise: float,
           radius: float, table: np.ndarray, cumulative: np.ndarray, iterations: int, t_start: float, t_end: float,
           calibrate: np.ndarray, best_plan: np.ndarray, stats: np.ndarray) -> float:
    """Anneal ``plan (A, T)`` in place (``pos (A, T + 1, 2)`` its positions); keep the best plan seen in
    ``best_plan`` and return its objective. With ``len(calibrate) > 0`` no move is accepted: the first moves'
    objective changes are written there instead (``nan`` for a refused move). ``stats``: proposed, refused
    (land), accepted, improved counts, per move kind ``(n_kinds, 4)``."""
    n_agents, horizon = plan.shape
    n_water = water_rc.shape[0]
    height, width = nav.shape
    n_samples = n_agents * (horizon + 1)
    per_step = 1.0 / (TABLE_STEP * lengthscale * lengthscale)
    flat = pos.reshape(n_samples, 2)
    # the objective's state
    S = np.zeros(n_water)  # legacy: kernel sums
    var = np.ones(n_water)  # gp: local variances
    stamp = np.zeros(n_water, dtype=np.int64)
    touched = np.zeros(n_water, dtype=np.int64)
    saved = np.zeros(n_water)
    fresh = np.zeros(n_water)
    head = np.full(height * width, -1, dtype=np.int64)
    nxt = np.full(n_samples, -1, dtype=np.int64)
    prv = np.full(n_samples, -1, dtype=np.int64)
    near = np.zeros(n_samples, dtype=np.int64)
    K = np.zeros((GP_NEAREST, GP_NEAREST))
    kv = np.zeros(n_samples)
    mark = 1
    current = 0.0
    if objective == OBJ_LEGACY:
        for s in range(n_samples):
            _legacy_patch(flat[s, 0], flat[s, 1], 1.0, radius, nu, lengthscale, cell_index, S, stamp, mark,
                          touched, 0, saved)
            mark += 1
        for a in range(n_water):
            current += _legacy_value(S[a])
    else:
        for s in range(n_samples):
            _list_insert(s, _cell_of(flat[s, 0], flat[s, 1], width), head, nxt, prv)
        for a in range(n_water):
            var[a] = _local_variance(water_rc[a, 0], water_rc[a, 1], radius, table, per_step, noise, flat, head,
                                     nxt, width, height, near, K, kv)
            current += var[a]
    best = current
    best_plan[:, :] = plan
    new_row = np.zeros(horizon, dtype=np.int64)
    new_pos = np.zeros((horizon + 1, 2))
    old_pos = np.zeros((horizon + 1, 2))
    changed = np.zeros(horizon + 1, dtype=np.int64)
    n_cal = calibrate.shape[0]
    ratio = t_end / t_start if t_start > 0 else 1.0
    for it in range(iterations):
        temperature = t_start * ratio ** (it / max(1, iterations - 1))
        i = np.random.randint(n_agents)
        kind = _choose_kind(cumulative)
        lo, hi = _propose(plan[i], kind, new_row)
        if lo > hi:
            if it < n_cal:
                calibrate[it] = np.nan
            continue
        stats[kind, 0] += 1
        # the new positions, from the first changed heading until the path meets the old one again
        base = i * (horizon + 1)
        n_changed = 0
        ok = True
        x0 = flat[base + lo, 0]
        x1 = flat[base + lo, 1]
        for k in range(lo + 1, horizon + 1):
            a = new_row[k - 1]
            x0 = round(x0 + step * headings[a, 0], POSITION_DECIMALS)
            x1 = round(x1 + step * headings[a, 1], POSITION_DECIMALS)
            if k > hi and x0 == flat[base + k, 0] and x1 == flat[base + k, 1]:
                break
            if not _on_water(x0, x1, nav):
                ok = False
                break
            if x0 != flat[base + k, 0] or x1 != flat[base + k, 1]:
                changed[n_changed] = k
                new_pos[n_changed, 0] = x0
                new_pos[n_changed, 1] = x1
                n_changed += 1
        if not ok:
            stats[kind, 1] += 1
            if it < n_cal:
                calibrate[it] = np.nan
            continue
        mark += 1
        n_touched = 0
        for c in range(n_changed):
            s = base + changed[c]
            old_pos[c, 0] = flat[s, 0]
            old_pos[c, 1] = flat[s, 1]
        if objective == OBJ_LEGACY:
            for c in range(n_changed):
                n_touched = _legacy_patch(old_pos[c, 0], old_pos[c, 1], -1.0, radius, nu, lengthscale, cell_index,
                                          S, stamp, mark, touched, n_touched, saved)
                n_touched = _legacy_patch(new_pos[c, 0], new_pos[c, 1], 1.0, radius, nu, lengthscale, cell_index,
                                          S, stamp, mark, touched, n_touched, saved)
            delta = 0.0
            for w in range(n_touched):
                a = touched[w]
                delta += _legacy_value(S[a]) - _legacy_value(saved[a])
        else:
            for c in range(n_changed):
                s = base + changed[c]
                n_touched = _mark_near(old_pos[c, 0], old_pos[c, 1], radius, cell_index, stamp, mark, touched,
                                       n_touched)
                n_touched = _mark_near(new_pos[c, 0], new_pos[c, 1], radius, cell_index, stamp, mark, touched,
                                       n_touched)
                old_cell = _cell_of(old_pos[c, 0], old_pos[c, 1], width)
                new_cell = _cell_of(new_pos[c, 0], new_pos[c, 1], width)
                flat[s, 0] = new_pos[c, 0]
                flat[s, 1] = new_pos[c, 1]
                if old_cell != new_cell:
                    _list_remove(s, old_cell, head, nxt, prv)
                    _list_insert(s, new_cell, head, nxt, prv)
            delta = 0.0
            for w in range(n_touched):
                a = touched[w]
                v = _local_variance(water_rc[a, 0], water_rc[a, 1], radius, table, per_step, noise, flat, head,
                                    nxt, width, height, near, K, kv)
                fresh[w] = v
                delta += v - var[a]
        if it < n_cal:
            calibrate[it] = delta
            accept = False
        else:
            accept = delta <= 0.0 or (temperature > 0.0 and np.random.random() < math.exp(-delta / temperature))
        if accept:
            stats[kind, 2] += 1
            current += delta
            for k in range(lo, hi + 1):
                plan[i, k] = new_row[k]
            if objective == OBJ_LEGACY:
                for c in range(n_changed):
                    flat[base + changed[c], 0] = new_pos[c, 0]
                    flat[base + changed[c], 1] = new_pos[c, 1]
            else:
                for w in range(n_touched):
                    var[touched[w]] = fresh[w]
            if current < best - 1e-12:
                stats[kind, 3] += 1
                best = current
                best_plan[:, :] = plan
        else:  # put the objective's state back
            if objective == OBJ_LEGACY:
                for w in range(n_touched):
                    S[touched[w]] = saved[touched[w]]
            else:
                for c in range(n_changed):
                    s = base + changed[c]
                    old_cell = _cell_of(old_pos[c, 0], old_pos[c, 1], width)
                    new_cell = _cell_of(new_pos[c, 0], new_pos[c, 1], width)
                    flat[s, 0] = old_pos[c, 0]
                    flat[s, 1] = old_pos[c, 1]
                    if old_cell != new_cell:
                        _list_remove(s, new_cell, head, nxt, prv)
                        _list_insert(s, old_cell, head, nxt, prv)
    return best


# ----------------------------------------------------------------------------------------------------------
# The planner over plain arrays.


class PlanObjective:
    """The annealer's objective for one lake (map, model, kernel, step length): ``value(start, plan)``."""

    def __init__(self, nav: np.ndarray, model: str, nu: float, lengthscale: float, noise: float,
                 step_length: float) -> None:
        if model not in ("gp", "legacy"):
            raise ValueError(f"model: the annealer knows gp and legacy, not {model!r}")
        self.nav = np.ascontiguousarray(nav, dtype=np.int64)
        self.cell_index = np.full(self.nav.shape, -1, dtype=np.int64)
        water = np.argwhere(self.nav == 1)
        self.cell_index[water[:, 0], water[:, 1]] = np.arange(len(water))
        self.water_rc = water.astype(np.float64)
        self.model = model
        self.kind = OBJ_LEGACY if model == "legacy" else OBJ_GP
        self.radius = (LEGACY_RADIUS if model == "legacy" else GP_RADIUS) * float(lengthscale)
        self.nu, self.lengthscale, self.noise = float(nu), float(lengthscale), float(noise)
        self.step = float(step_length)
        self.headings = np.ascontiguousarray(HEADINGS)
        self.table = kernel_table(2.0 * self.radius, self.nu, self.lengthscale)

    def positions(self, start: np.ndarray, plan: np.ndarray) -> np.ndarray:
        out = np.zeros((plan.shape[0], plan.shape[1] + 1, 2))
        _positions(np.asarray(start, dtype=np.float64), np.ascontiguousarray(plan, dtype=np.int64), self.headings,
                   self.step, out)
        return out

    def collision_free(self, start: np.ndarray, plan: np.ndarray) -> bool:
        pos = self.positions(start, plan)
        cells = np.floor(pos).astype(np.int64)
        h, w = self.nav.shape
        inside = (cells[..., 0] >= 0) & (cells[..., 0] < h) & (cells[..., 1] >= 0) & (cells[..., 1] < w)
        return bool(inside.all() and (self.nav[cells[..., 0], cells[..., 1]] == 1).all())

    def value(self, start: np.ndarray, plan: np.ndarray) -> float:
        """The objective (sum over water cells of the final uncertainty proxy) of a collision-free joint plan,
        computed from scratch (a chain of no moves)."""
        return self.chain(start, plan, 0, 1.0, 1.0, seed=0)[1]

    def chain(self, start: np.ndarray, plan: np.ndarray, iterations: int, t_start: float, t_end: float,
              seed: int, calibrate: int = 0) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """One annealing chain from ``plan``: ``(best plan, its objective, calibration deltas, stats)``."""
        plan = np.array(plan, dtype=np.int64, order="C")
        if not self.collision_free(start, plan):
            raise ValueError("plan: the seed plan moves a boat onto land")
        pos = self.positions(start, plan)
        best_plan = plan.copy()
        deltas = np.full(calibrate, np.nan)
        stats = np.zeros((len(MOVES), 4), dtype=np.int64)
        weights = MOVE_WEIGHTS[self.model]
        cumulative = np.cumsum(weights / weights.sum())
        _seed(int(seed) % (2**32))
        best = _chain(self.kind, plan, pos, self.nav, self.cell_index, self.water_rc, self.headings, self.step,
                      self.nu, self.lengthscale, self.noise, self.radius, self.table, cumulative,
                      int(iterations) if not calibrate else int(calibrate), float(t_start), float(t_end), deltas,
                      best_plan, stats)
        return best_plan, float(best), deltas, stats

    def temperature(self, start: np.ndarray, plan: np.ndarray, seed: int) -> float:
        """The median worsening of ``CALIBRATION_MOVES`` random moves from ``plan`` (none applied)."""
        _, _, deltas, _ = self.chain(start, plan, 0, 1.0, 1.0, seed, calibrate=CALIBRATION_MOVES)
        worse = deltas[np.isfinite(deltas) & (deltas > 0)]
        return float(np.median(worse)) if len(worse) else 1e-3


def anneal(objective: PlanObjective, start: np.ndarray, seeds: list[np.ndarray], settings: AnnealSettings,
           seed: int) -> tuple[np.ndarray, dict]:
    """The planner: ``settings.starts`` chains from the first seed plans (cycling through ``seeds``), then a
    reheated chain from the best, over ``settings.moves`` moves in all. Returns the best plan and a report."""
    rng = np.random.default_rng(seed)
    starts = max(1, settings.starts)
    reheat_moves = int(settings.moves * settings.reheat) if settings.reheat > 0 else 0
    per_chain = max(1, (settings.moves - reheat_moves) // starts)
    results = []
    for k in range(starts):
        plan = seeds[k % len(seeds)]
        t0 = settings.start_temperature * objective.temperature(start, plan, int(rng.integers(2**31)))
        best_plan, best, _, stats = objective.chain(start, plan, per_chain, t0, t0 * settings.cooling_end,
                                                    int(rng.integers(2**31)))
        results.append((best, best_plan, stats))
    best, best_plan, _ = min(results, key=lambda r: r[0])
    chains = [round(r[0], 6) for r in results]
    if reheat_moves:
        t0 = 0.3 * settings.start_temperature * objective.temperature(start, best_plan, int(rng.integers(2**31)))
        plan, value, _, _ = objective.chain(start, best_plan, reheat_moves, t0, t0 * settings.cooling_end,
                                            int(rng.integers(2**31)))
        if value < best:
            best, best_plan = value, plan
    return best_plan, {"objective": best, "chains": chains, "moves": settings.moves}
