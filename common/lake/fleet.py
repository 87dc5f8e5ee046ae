"""The fleet's step for a batch of lakes, compiled: kinematics, collisions, sampling, rewards (the observations
are built by ``common.lake.obs.build_observations``).

Pure functions over the batch's state arrays (one leading lake axis); ``common.lake.env`` owns the state and
wraps these into the gymnasium environment and its vectorised form. Units: positions and distances in cells.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from common.lake.gp import gp_commit, gp_conditional, gp_extend, legacy_commit, legacy_reduction, window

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
def sample_fleet(model: int, lake: int, pos: np.ndarray, var: np.ndarray, gp_L: np.ndarray, gp_W: np.ndarray,
                 gp_pos: np.ndarray, gp_m: np.ndarray, cell_index: np.ndarray, nu: float, lengthscale: float,
                 noise: float, radius: float, alone: np.ndarray, win_idx: np.ndarray, win_k: np.ndarray,
                 n_win: np.ndarray, cov: np.ndarray, near: np.ndarray, v: np.ndarray) -> float:
    """Every boat of ``lake`` samples at its position. Writes into ``alone[i]`` the reduction of the map's
    sum that boat i's sample alone would make from the map before this step (Eq. 11), then adds the
    samples one after the other (boat order) and returns the fleet's total reduction.

    Scratch (one row per boat): ``win_idx, win_k, cov (A, n_water)``, ``near, v (A, max_samples)``."""
    n_agents = pos.shape[1]
    lv = var[lake]
    n_near = np.zeros(n_agents, dtype=np.int64)
    s = np.zeros(n_agents)
    for i in range(n_agents):
        x0 = pos[lake, i, 0]
        x1 = pos[lake, i, 1]
        n_win[i] = window(x0, x1, cell_index, radius, nu, lengthscale, win_idx[i], win_k[i])
        if model == MODEL_GP:
            n_near[i], s[i] = gp_conditional(gp_L[lake], gp_W[lake], gp_pos[lake], gp_m[lake], x0, x1, nu,
                                             lengthscale, noise, radius, win_idx[i], win_k[i], n_win[i], cov[i],
                                             near[i], v[i])
            red = 0.0
            for w in range(n_win[i]):
                red += min(lv[win_idx[i, w]], cov[i, w] * cov[i, w] / s[i])
            alone[i] = red
        else:
            alone[i] = legacy_reduction(lv, win_idx[i], win_k[i], n_win[i])
    total = 0.0
    m0 = gp_m[lake]
    for i in range(n_agents):
        x0 = pos[lake, i, 0]
        x1 = pos[lake, i, 1]
        if model == MODEL_GP:
            # condition boat i's sample also on this step's earlier samples, then add it
            for k in range(i):
                n_near[i], s[i] = gp_extend(gp_L[lake], gp_W[lake], gp_pos[lake], m0 + k, x0, x1, nu, lengthscale,
                                            win_idx[i], n_win[i], cov[i], near[i], v[i], n_near[i], s[i], noise)
            total += gp_commit(lv, gp_L[lake], gp_W[lake], gp_pos[lake], m0 + i, x0, x1, n_win[i], n_near[i], s[i],
                               win_idx[i], cov[i], near[i], v[i])
        else:
            total += legacy_commit(lv, win_idx[i], win_k[i], n_win[i])
    if model == MODEL_GP:
        gp_m[lake] = m0 + n_agents
    return total


@njit(cache=True)
def fleet_step(lakes: np.ndarray, actions: np.ndarray, model: int, coupled: bool, headings: np.ndarray,
               step_length: float, nav: np.ndarray, pos: np.ndarray, moves: np.ndarray, collisions: np.ndarray,
               var: np.ndarray, gp_L: np.ndarray, gp_W: np.ndarray, gp_pos: np.ndarray, gp_m: np.ndarray,
               cell_index: np.ndarray, nu: float, lengthscale: float, noise: float, radius: float,
               normaliser: float, distance_weight: float, d_min: float, d_max: float, collision_reward: float,
               rewards: np.ndarray, collided: np.ndarray, win_idx: np.ndarray, win_k: np.ndarray,
               n_win: np.ndarray, cov: np.ndarray, near: np.ndarray, v: np.ndarray) -> None:
    """Advance the lakes listed in ``lakes`` by one fleet step with ``actions (B, n_agents)``.

    Writes per-boat ``rewards (B, n_agents)`` and ``collided (B, n_agents)`` for those lakes.
    """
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
        total = sample_fleet(model, lake, pos, var, gp_L, gp_W, gp_pos, gp_m, cell_index, nu, lengthscale, noise,
                             radius, alone, win_idx, win_k, n_win, cov, near, v)
        # rewards (Eq. 12): uncertainty term minus crowding penalty, or the collision reward
        for i in range(n_agents):
            crowd = 0.0
            for j in range(n_agents):
                if j != i:
                    d = math.sqrt((pos[lake, i, 0] - pos[lake, j, 0]) ** 2 + (pos[lake, i, 1] - pos[lake, j, 1]) ** 2)
                    crowd += min(1.0, max(0.0, (d_max - d) / (d_max - d_min)))
            term = (total / n_agents if coupled else alone[i]) / normaliser
            if model == MODEL_GP:
                if collided[lake, i]:
                    rewards[lake, i] = collision_reward
                else:
                    rewards[lake, i] = term - distance_weight * crowd
            else:
                # the public code adds the three terms
                hit = 1.0 if collided[lake, i] else 0.0
                rewards[lake, i] = term + collision_reward * hit - distance_weight * crowd


@njit(cache=True)
def greedy_headings(lake: int, model: int, headings: np.ndarray, step_length: float, nav: np.ndarray,
                    pos: np.ndarray, var: np.ndarray, gp_L: np.ndarray, gp_W: np.ndarray, gp_pos: np.ndarray,
                    gp_m: np.ndarray, cell_index: np.ndarray, nu: float, lengthscale: float, noise: float,
                    radius: float, win_idx: np.ndarray, win_k: np.ndarray, cov: np.ndarray, near: np.ndarray,
                    v: np.ndarray, saved_var: np.ndarray, out: np.ndarray) -> None:
    """The greedy rule for ``lake``: boats choose in order, each the safe heading whose sample would reduce
    the map's uncertainty sum most, given the samples already taken and those the boats before it chose this
    step. Ties go to the lowest heading index; a boat with no safe heading gets heading 0 (it will collide and
    sample where it is). Writes ``out (n_agents,)``.

    The chosen samples are added tentatively (GP rows ``gp_m..gp_m + i``, which the next real samples
    overwrite: ``gp_commit`` clears a row before writing it) and the map is put back from ``saved_var``, so
    the lake's state is unchanged afterwards. Scratch: ``win_idx, win_k, cov, saved_var (n_water,)``,
    ``near, v (max_samples,)``."""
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
            n_win = window(t0, t1, cell_index, radius, nu, lengthscale, win_idx, win_k)
            if model == MODEL_GP:
                _, s = gp_conditional(gp_L[lake], gp_W[lake], gp_pos[lake], m0 + i, t0, t1, nu, lengthscale,
                                      noise, radius, win_idx, win_k, n_win, cov, near, v)
                gain = 0.0
                for w in range(n_win):
                    gain += min(lv[win_idx[w]], cov[w] * cov[w] / s)
            else:
                gain = legacy_reduction(lv, win_idx, win_k, n_win)
            if gain > best_gain:
                best, best_gain, x0, x1 = h, gain, t0, t1
        out[i] = best
        n_win = window(x0, x1, cell_index, radius, nu, lengthscale, win_idx, win_k)
        if model == MODEL_GP:
            n_near, s = gp_conditional(gp_L[lake], gp_W[lake], gp_pos[lake], m0 + i, x0, x1, nu, lengthscale,
                                       noise, radius, win_idx, win_k, n_win, cov, near, v)
            gp_commit(lv, gp_L[lake], gp_W[lake], gp_pos[lake], m0 + i, x0, x1, n_win, n_near, s, win_idx, cov,
                      near, v)
        else:
            legacy_commit(lv, win_idx, win_k, n_win)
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
