"""The fleet's step for a batch of lakes, compiled: kinematics, collisions, sampling, rewards (the observations
are built by ``common.lake.obs.build_observations``).

Pure functions over the batch's state arrays (one leading lake axis); ``common.lake.env`` owns the state and
wraps these into the gymnasium environment and its vectorised form. Units: positions and distances in cells.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from common.lake.gp import (
    Kernel,
    Samples,
    Window,
    gp_commit,
    gp_conditional,
    gp_extend,
    legacy_commit,
    legacy_reduction,
    window,
)

# Eight unit headings (d_row, d_col), clockwise from north; row 0 is the top (north) of the map.
_D = math.sqrt(0.5)
HEADINGS = np.array(
    [
        [-1.0, 0.0],  # 0 N
        [-_D, _D],  # 1 NE
        [0.0, 1.0],  # 2 E
        [_D, _D],  # 3 SE
        [1.0, 0.0],  # 4 S
        [_D, -_D],  # 5 SW
        [0.0, -1.0],  # 6 W
        [-_D, -_D],  # 7 NW
    ]
)
HEADINGS.setflags(write=False)
N_HEADINGS = len(HEADINGS)  # the action count of every policy and network
HEADING_NAMES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")

MODEL_GP = 0
MODEL_LEGACY = 1
POSITION_DECIMALS = 12  # positions are rounded so that e.g. a move there and back lands exactly home

# The kernels' arguments, in named bundles (numba passes a namedtuple's fields as its own arguments: no cost).
# ``common.lake.env.LakeState`` builds them once over its arrays, which the kernels update in place.
Lakes = namedtuple("Lakes", "pos moves collisions var gp_L gp_W gp_pos gp_m")
"""Every lake's state, one row per lake: ``pos (B, A, 2)`` float, ``moves, collisions (B, A)`` int64,
``var (B, n_water)`` the uncertainty map, the GP's ``gp_L (B, M, M)``, ``gp_W (B, M, n_water)``,
``gp_pos (B, M, 2)`` and ``gp_m (B,)`` samples taken (see ``common.lake.gp``)."""
Rules = namedtuple("Rules", "model nav cell_index headings step_length")
"""The movement and sampling rule: ``model`` (``MODEL_GP`` / ``MODEL_LEGACY``), ``nav (H, W)`` 1 on water,
``cell_index (H, W)`` a water cell's index (-1 on land), ``headings (8, 2)``, ``step_length`` in cells."""
# Kernel (the Matern kernel, the noise, the window's radius) comes from common.lake.gp, with Samples and Window
Payoff = namedtuple("Payoff", "coupled normaliser distance_weight d_min d_max collision_reward")
"""The reward (Eq. 12): the fleet's shared reduction (``coupled``) or each boat's own, over ``normaliser``;
the crowding penalty between ``d_min`` and ``d_max``; the collision reward."""
Scratch = namedtuple("Scratch", "win_idx win_k n_win cov near v")
"""Work space, one row per boat: ``win_idx, win_k, cov (A, n_water)``, ``n_win (A,)``, ``near, v (A, M)``."""


def safe_headings(nav: np.ndarray, positions: np.ndarray, step_length: float) -> np.ndarray:
    """The movement rule's test, vectorised: ``(..., 8)`` bool, which headings keep a boat at each of
    ``positions (..., 2)`` on water (the target cell is on the grid and navigable). ``fleet_step`` applies
    the same rule (same rounding) when it moves the boats."""
    positions = np.asarray(positions, dtype=np.float64)
    target = np.round(positions[..., None, :] + step_length * HEADINGS, POSITION_DECIMALS)
    cells = np.floor(target).astype(np.int64)
    height, width = nav.shape
    inside = (cells[..., 0] >= 0) & (cells[..., 0] < height) & (cells[..., 1] >= 0) & (cells[..., 1] < width)
    safe = np.zeros(inside.shape, dtype=bool)
    safe[inside] = nav[cells[inside][:, 0], cells[inside][:, 1]] == 1
    return safe


HEADING_BITS = (1 << np.arange(len(HEADINGS))).astype(np.uint8)  # heading h <-> bit h of a uint8


def allowed_headings(safe):
    """The headings a masked policy may take, the one rule every role applies: the safe ones, and every heading
    for a boat that has none (it collides whatever it does). ``safe`` ``(..., N_HEADINGS)`` bool, a numpy array
    or a torch tensor (the same rule on either; the result is of the same kind)."""
    anything = safe.any(-1, keepdims=True) if isinstance(safe, np.ndarray) else safe.any(-1, keepdim=True)
    return safe | ~anything


def pack_headings(mask: np.ndarray) -> np.ndarray:
    """``(..., 8)`` bool -> ``(...)`` uint8 with bit ``h`` set when heading ``h`` is in the mask."""
    return (np.asarray(mask, dtype=bool) * HEADING_BITS).sum(axis=-1, dtype=np.uint8)


def unpack_headings(bits: np.ndarray) -> np.ndarray:
    """``(...)`` uint8 -> ``(..., 8)`` bool; the inverse of ``pack_headings``."""
    return (np.asarray(bits, dtype=np.uint8)[..., None] & HEADING_BITS) != 0


@njit(cache=True)
def cell_of(p0: float, p1: float) -> tuple[int, int]:
    return int(math.floor(p0)), int(math.floor(p1))


@njit(cache=True)
def sample_fleet(lake: int, state: Lakes, rules: Rules, kernel: Kernel, alone: np.ndarray, scratch: Scratch) -> float:
    """Every boat of ``lake`` samples at its position. Writes into ``alone[i]`` the reduction of the map's
    sum that boat i's sample alone would make from the map before this step (Eq. 11), then adds the
    samples one after the other (boat order) and returns the fleet's total reduction."""
    pos, gp_m = state.pos, state.gp_m
    win_idx, win_k, n_win, cov, near, v = scratch
    gp = Samples(state.gp_L[lake], state.gp_W[lake], state.gp_pos[lake])
    model = rules.model
    n_agents = pos.shape[1]
    lv = state.var[lake]
    n_near = np.zeros(n_agents, dtype=np.int64)
    s = np.zeros(n_agents)
    for i in range(n_agents):
        win = Window(win_idx[i], win_k[i], cov[i], near[i], v[i])
        n_win[i] = window(pos[lake, i, 0], pos[lake, i, 1], rules.cell_index, kernel, win)
        if model == MODEL_GP:
            n_near[i], s[i] = gp_conditional(gp, gp_m[lake], pos[lake, i, 0], pos[lake, i, 1], kernel, win, n_win[i])
            red = 0.0
            for w in range(n_win[i]):
                red += min(lv[win_idx[i, w]], cov[i, w] * cov[i, w] / s[i])
            alone[i] = red
        else:
            alone[i] = legacy_reduction(lv, win, n_win[i])
    total = 0.0
    m0 = gp_m[lake]
    for i in range(n_agents):
        x0 = pos[lake, i, 0]
        x1 = pos[lake, i, 1]
        win = Window(win_idx[i], win_k[i], cov[i], near[i], v[i])
        if model == MODEL_GP:
            # condition boat i's sample also on this step's earlier samples, then add it
            for k in range(i):
                n_near[i], s[i] = gp_extend(gp, m0 + k, x0, x1, kernel, win, n_win[i], n_near[i], s[i])
            total += gp_commit(lv, gp, m0 + i, x0, x1, win, n_win[i], n_near[i], s[i])
        else:
            total += legacy_commit(lv, win, n_win[i])
    if model == MODEL_GP:
        gp_m[lake] = m0 + n_agents
    return total


@njit(cache=True)
def fleet_step(lakes: np.ndarray, actions: np.ndarray, state: Lakes, rules: Rules, kernel: Kernel, payoff: Payoff,
               rewards: np.ndarray, collided: np.ndarray, scratch: Scratch) -> None:
    """Advance the lakes listed in ``lakes`` by one fleet step with ``actions (B, n_agents)``.

    Writes per-boat ``rewards (B, n_agents)`` and ``collided (B, n_agents)`` for those lakes.
    """
    pos, moves, collisions = state.pos, state.moves, state.collisions
    nav, headings, step_length = rules.nav, rules.headings, rules.step_length
    d_min, d_max, distance_weight = payoff.d_min, payoff.d_max, payoff.distance_weight
    model = rules.model
    height, width = nav.shape
    n_agents = pos.shape[1]
    alone = np.zeros(n_agents)
    for lake in lakes:
        # kinematics: a move onto land or off the grid leaves the boat where it was and counts a collision
        for i in range(n_agents):
            a = actions[lake, i]
            t0 = round(pos[lake, i, 0] + step_length * headings[a, 0], POSITION_DECIMALS)
            t1 = round(pos[lake, i, 1] + step_length * headings[a, 1], POSITION_DECIMALS)
            r, c = cell_of(t0, t1)
            hit = r < 0 or c < 0 or r >= height or c >= width
            if not hit:
                hit = nav[r, c] == 0
            if hit:
                collisions[lake, i] += 1
                collided[lake, i] = True
            else:
                pos[lake, i, 0] = t0
                pos[lake, i, 1] = t1
                collided[lake, i] = False
            moves[lake, i] += 1
        total = sample_fleet(lake, state, rules, kernel, alone, scratch)
        # rewards (Eq. 12): uncertainty term minus crowding penalty, or the collision reward
        for i in range(n_agents):
            crowd = 0.0
            for j in range(n_agents):
                if j != i:
                    d = math.sqrt((pos[lake, i, 0] - pos[lake, j, 0]) ** 2 + (pos[lake, i, 1] - pos[lake, j, 1]) ** 2)
                    crowd += min(1.0, max(0.0, (d_max - d) / (d_max - d_min)))
            term = (total / n_agents if payoff.coupled else alone[i]) / payoff.normaliser
            if model == MODEL_GP:
                if collided[lake, i]:
                    rewards[lake, i] = payoff.collision_reward
                else:
                    rewards[lake, i] = term - distance_weight * crowd
            else:
                # the public code adds the three terms
                hit = 1.0 if collided[lake, i] else 0.0
                rewards[lake, i] = term + payoff.collision_reward * hit - distance_weight * crowd


@njit(cache=True)
def greedy_headings(lake: int, state: Lakes, rules: Rules, kernel: Kernel, scratch: Scratch, saved_var: np.ndarray,
                    out: np.ndarray) -> None:
    """The greedy rule for ``lake``: boats choose in order, each the safe heading whose sample would reduce
    the map's uncertainty sum most, given the samples already taken and those the boats before it chose this
    step. Ties go to the lowest heading index; a boat with no safe heading gets heading 0 (it will collide and
    sample where it is). Writes ``out (n_agents,)``.

    The chosen samples are added tentatively (GP rows ``gp_m..gp_m + i``, which the next real samples
    overwrite: ``gp_commit`` clears a row before writing it) and the map is put back from ``saved_var``
    ``(n_water,)``, so the lake's state is unchanged afterwards. It works in the scratch's first row."""
    pos, var, gp_m = state.pos, state.var, state.gp_m
    model, nav, cell_index, headings, step_length = rules
    win = Window(scratch.win_idx[0], scratch.win_k[0], scratch.cov[0], scratch.near[0], scratch.v[0])
    gp = Samples(state.gp_L[lake], state.gp_W[lake], state.gp_pos[lake])
    height, width = nav.shape
    n_agents = pos.shape[1]
    lv = var[lake]
    n_water = lv.shape[0]
    for w in range(n_water):
        saved_var[w] = lv[w]
    m0 = gp_m[lake]
    for i in range(n_agents):
        best = 0
        best_gain = -np.inf
        x0 = pos[lake, i, 0]
        x1 = pos[lake, i, 1]
        for h in range(headings.shape[0]):
            t0 = round(pos[lake, i, 0] + step_length * headings[h, 0], POSITION_DECIMALS)
            t1 = round(pos[lake, i, 1] + step_length * headings[h, 1], POSITION_DECIMALS)
            r, c = cell_of(t0, t1)
            if r < 0 or c < 0 or r >= height or c >= width or nav[r, c] == 0:
                continue
            n_win = window(t0, t1, cell_index, kernel, win)
            if model == MODEL_GP:
                _, s = gp_conditional(gp, m0 + i, t0, t1, kernel, win, n_win)
                gain = 0.0
                for w in range(n_win):
                    gain += min(lv[win.idx[w]], win.cov[w] * win.cov[w] / s)
            else:
                gain = legacy_reduction(lv, win, n_win)
            if gain > best_gain:
                best, best_gain, x0, x1 = h, gain, t0, t1
        out[i] = best
        n_win = window(x0, x1, cell_index, kernel, win)
        if model == MODEL_GP:
            n_near, s = gp_conditional(gp, m0 + i, x0, x1, kernel, win, n_win)
            gp_commit(lv, gp, m0 + i, x0, x1, win, n_win, n_near, s)
        else:
            legacy_commit(lv, win, n_win)
    for w in range(n_water):
        lv[w] = saved_var[w]


@njit(cache=True)
def mean_pairwise_distance(pos: np.ndarray, out: np.ndarray) -> None:
    """Mean distance over boat pairs for every lake (0 for a single boat)."""
    n_agents = pos.shape[1]
    for lake in range(pos.shape[0]):
        total = 0.0
        pairs = 0
        for i in range(n_agents):
            for j in range(i + 1, n_agents):
                total += math.sqrt((pos[lake, i, 0] - pos[lake, j, 0]) ** 2 + (pos[lake, i, 1] - pos[lake, j, 1]) ** 2)
                pairs += 1
        out[lake] = total / pairs if pairs else 0.0
