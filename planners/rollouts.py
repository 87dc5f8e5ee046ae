"""Rollouts for the planners: many joint plans evaluated in parallel from one environment state.

A joint plan is ``(n_agents, H)`` int64 headings (boat ``i`` takes ``plan[i, t]`` at step ``t``). Its fitness
is the return over its ``H`` steps (the sum of the env's scalar reward, the mean over boats), or
``DEATH_PENALTY`` when any boat's move hits land (the paper's death penalty for colliding plans). A colliding
plan stops being stepped at its first collision, which saves the rest of its rollout.

``copy_lake_state`` copies the state of a ``LakeEnv`` (its only lake) into lakes of a ``LakeBatch``, so that
a population of plans starts from the live episode's state without deep-copying the env per plan. It reaches
into the environment's ``_Lakes`` arrays (leading lake axis): positions, moves, collisions, the uncertainty
map, the GP factor rows ``gp_L, gp_W, gp_pos`` (only the ``gp_m`` rows in use: rows beyond are overwritten
by ``gp_commit`` before they are read), step counts, done flags and the ground truth.

Kinematics without an env (``safe_mask``, ``move``) repeat the env's rules (``common/lake/env.py``): a move adds
``step_length * HEADINGS[a]`` rounded to ``POSITION_DECIMALS``; its target cell (the floor) must be water.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from common.config import EnvSettings
from common.lake.env import HEADINGS, LakeBatch, LakeEnv
from common.lake.fleet import N_HEADINGS, POSITION_DECIMALS, safe_headings

DEATH_PENALTY = -1000.0  # fitness of a plan in which any boat hits land
# Rollouts drop kernel values below this (the env's default is 1e-9): at nu 1.5, l 0.75 the GP's locality
# radius shrinks from 10.4 to 7.2 cells, so a rollout touches about half the cells, while a 101-step return
# moves far too little to reorder plans (checked on the default scenarios): they rank as in the exact env.
ROLLOUT_KERNEL_CUTOFF = 9.9e-7
REVERSE = (np.arange(N_HEADINGS) + N_HEADINGS // 2) % N_HEADINGS  # heading index -> opposite heading


def move(positions: np.ndarray, headings: np.ndarray, step_length: float) -> np.ndarray:
    """Targets ``(..., 2)`` of moving ``positions (..., 2)`` one step along ``headings (...)``; no land
    check."""
    return np.round(positions + step_length * HEADINGS[headings], POSITION_DECIMALS)


def safe_mask(nav: np.ndarray, positions: np.ndarray, step_length: float) -> np.ndarray:
    """``(n, 8)`` bool: which headings keep a boat at each of ``positions (n, 2)`` on water (the env's rule,
    ``common.lake.fleet.safe_headings``)."""
    return safe_headings(nav, positions, step_length)


def random_safe_plans(nav: np.ndarray, start: np.ndarray, n_plans: int, horizon: int, step_length: float,
                      rng: np.random.Generator, wander: np.ndarray | bool,
                      heading: np.ndarray | None = None) -> np.ndarray:
    """Collision-free joint plans ``(n_plans, n_agents, horizon)`` from positions ``start (n_agents, 2)``.

    Plan ``k`` wanders when ``wander[k]`` (a bool for all): keep the heading (initially ``heading``, default
    none) while it is safe, then a random safe heading other than the current one and its reverse when there
    is such a heading (random wandering); otherwise a uniformly random safe heading each step (random safe
    search). A boat with no safe heading takes heading 0 (and collides).
    """
    n_agents = start.shape[0]
    wander = np.broadcast_to(np.asarray(wander, dtype=bool), (n_plans,))[:, None].repeat(n_agents, axis=1)
    pos = np.repeat(np.asarray(start, dtype=np.float64)[None], n_plans, axis=0).reshape(-1, 2)
    flat_wander = wander.reshape(-1)
    current = np.full(n_plans * n_agents, -1, dtype=np.int64)
    if heading is not None:
        current[:] = np.tile(np.asarray(heading, dtype=np.int64), n_plans)
    rows = np.arange(n_plans * n_agents)
    plans = np.zeros((n_plans * n_agents, horizon), dtype=np.int64)
    for t in range(horizon):
        safe = safe_mask(nav, pos, step_length)
        current = _pick_headings(safe, np.where(flat_wander, current, -1), rng)
        plans[:, t] = current
        ok = safe[rows, current]
        pos[ok] = move(pos[ok], current[ok], step_length)
    return plans.reshape(n_plans, n_agents, horizon)


def random_safe_plan(nav: np.ndarray, start: np.ndarray, horizon: int, step_length: float,
                     rng: np.random.Generator, wander: bool, heading: np.ndarray | None = None) -> np.ndarray:
    """One plan ``(n_agents, horizon)`` of ``random_safe_plans``."""
    return random_safe_plans(nav, start, 1, horizon, step_length, rng, wander, heading)[0]


def _pick_headings(safe: np.ndarray, current: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``pick_heading`` for many boats at once: ``safe (n, 8)``, ``current (n,)`` (-1: none)."""
    n = len(current)
    has = current >= 0
    keep = has & safe[np.arange(n), np.maximum(current, 0)]
    allowed = safe.copy()
    turn = has & ~keep
    fresh = allowed.copy()
    fresh[turn, current[turn]] = False
    fresh[turn, REVERSE[current[turn]]] = False
    use_fresh = turn & fresh.any(axis=1)
    allowed[use_fresh] = fresh[use_fresh]
    scores = rng.random((n, N_HEADINGS)) * allowed  # uniform among the allowed headings
    choice = np.where(allowed.any(axis=1), scores.argmax(axis=1), 0)
    return np.where(keep, current, choice)


def follow(nav: np.ndarray, start: np.ndarray, plan: np.ndarray, step_length: float) -> np.ndarray:
    """Positions ``(n_agents, 2)`` after playing ``plan (n_agents, T)`` from ``start`` (a blocked move
    stays put)."""
    pos = np.array(start, dtype=np.float64)
    index = np.arange(len(pos))
    for t in range(plan.shape[1]):
        ok = safe_mask(nav, pos, step_length)[index, plan[:, t]]
        pos[ok] = move(pos[ok], plan[ok, t], step_length)
    return pos


def pick_heading(safe: np.ndarray, current: int, rng: np.random.Generator) -> int:
    """Random wandering's rule for one boat (``current = -1``: none yet, pick any safe heading)."""
    if current >= 0 and safe[current]:
        return current
    choices = np.flatnonzero(safe)
    if current >= 0:
        fresh = [h for h in choices if h != current and h != REVERSE[current]]
        if fresh:
            choices = np.asarray(fresh)
    if len(choices) == 0:
        return 0
    return int(choices[rng.integers(len(choices))])


def copy_lake_state(env: LakeEnv, batch: LakeBatch, lakes: np.ndarray | None = None) -> None:
    """Copy ``env``'s state into ``lakes`` of ``batch`` (default: every lake) through the lake state's
    ``snapshot``/``restore``. Settings must agree (the RMSE regression is not copied: rollout batches are
    built with ``track_rmse=False``)."""
    if not batch.state.compatible(env.state):
        raise ValueError("copy_lake_state: the env and the batch have different maps, fleets or models")
    batch.state.restore(np.arange(batch.n_lakes) if lakes is None else lakes, env.state.snapshot(0))


def rollout_settings(settings: EnvSettings, kernel_cutoff: float | None = ROLLOUT_KERNEL_CUTOFF) -> EnvSettings:
    """The settings of a rollout batch: the mission's, without the RMSE regression, and with the GP's
    locality cutoff raised to ``kernel_cutoff`` (``None``: the mission's own, exact rollouts)."""
    cutoff = settings.kernel_cutoff if kernel_cutoff is None else max(settings.kernel_cutoff, kernel_cutoff)
    return dataclasses.replace(settings, track_rmse=False, kernel_cutoff=cutoff)


class PlanEvaluator:
    """Evaluates up to ``capacity`` joint plans at once from the state of a live env (which it never steps).

    ``fitness(env, plans (P, n_agents, H))`` -> ``(P,)`` float64; ``rollouts`` and ``fleet_steps`` count the
    work. ``kernel_cutoff``: see ``rollout_settings`` (``None`` for rollouts bit-identical to the env's).

    ``uncertainty(env, plans)`` -> ``(P,)`` float64: the paper's metric U (the map's uncertainty summed over
    water cells divided by the grid's cell count, the env's ``info["mean_uncertainty"]``) after each plan.
    Built with ``kernel_cutoff=None`` it is exactly what ``LakeEnv`` reports after stepping the plan.
    """

    def __init__(self, settings: EnvSettings, capacity: int,
                 kernel_cutoff: float | None = ROLLOUT_KERNEL_CUTOFF) -> None:
        self.settings = settings
        self.capacity = int(capacity)
        self.batch = LakeBatch(self.capacity, rollout_settings(settings, kernel_cutoff))
        self.rollouts = 0
        self.fleet_steps = 0

    def fitness(self, env: LakeEnv, plans: np.ndarray) -> np.ndarray:
        return self._in_chunks(env, plans, self._fitness_chunk)

    def _in_chunks(self, env: LakeEnv, plans: np.ndarray, score) -> np.ndarray:
        """``score(env, chunk)`` over chunks of at most ``capacity`` plans, after checking their shape."""
        plans = np.asarray(plans, dtype=np.int64)
        if plans.ndim != 3 or plans.shape[1] != self.settings.n_agents:
            raise ValueError(f"plans: expected shape (P, {self.settings.n_agents}, H), got {plans.shape}")
        n_plans, _, horizon = plans.shape
        left = self.settings.max_steps - env.steps
        if horizon > left:  # the GP factor has room for the episode's samples only
            raise ValueError(f"plans: {horizon} steps, but the episode has {left} left")
        out = np.empty(n_plans)
        for lo in range(0, n_plans, self.capacity):
            out[lo : lo + self.capacity] = score(env, plans[lo : lo + self.capacity])
        return out

    def _fitness_chunk(self, env: LakeEnv, plans: np.ndarray) -> np.ndarray:
        n_plans, n_agents, horizon = plans.shape
        lakes = self.batch.state
        index = np.arange(n_plans, dtype=np.int64)
        copy_lake_state(env, self.batch, None if n_plans == self.capacity else index)
        returns = np.zeros(n_plans)
        alive = np.ones(n_plans, dtype=bool)
        actions = np.zeros((self.capacity, n_agents), dtype=np.int64)
        for t in range(horizon):
            active = index[alive]
            if len(active) == 0:
                break
            actions[active] = plans[active, :, t]
            rewards = lakes.step(actions, active)
            self.fleet_steps += len(active)
            returns[active] += rewards[active].mean(axis=1)
            hit = lakes.collided[active].any(axis=1)
            alive[active[hit]] = False
        self.rollouts += n_plans
        return np.where(alive, returns, DEATH_PENALTY)

    def uncertainty(self, env: LakeEnv, plans: np.ndarray) -> np.ndarray:
        """U ``(P,)`` float64 (the env's ``info["mean_uncertainty"]``) at the end of each joint plan
        ``(P, n_agents, H)`` played from ``env``'s current state. No death penalty: a plan that collides is
        stepped on (a blocked boat stays put and samples again), and stops, as the env's episode does, at the
        step where the fleet's collisions exceed ``max_collisions``; its U is the map's then. ``H`` must not
        exceed the steps the episode has left."""
        return self._in_chunks(env, plans, self._uncertainty_chunk)

    def _uncertainty_chunk(self, env: LakeEnv, plans: np.ndarray) -> np.ndarray:
        n_plans, n_agents, horizon = plans.shape
        lakes = self.batch.state
        index = np.arange(n_plans, dtype=np.int64)
        copy_lake_state(env, self.batch, None if n_plans == self.capacity else index)
        going = ~lakes.terminated()[index]
        actions = np.zeros((self.capacity, n_agents), dtype=np.int64)
        for t in range(horizon):
            active = index[going]
            if len(active) == 0:
                break
            actions[active] = plans[active, :, t]
            lakes.step(actions, active)
            self.fleet_steps += len(active)
            going[active] = ~lakes.terminated()[active]
        self.rollouts += n_plans
        return lakes.var[index].sum(axis=1) / (lakes.height * lakes.width)
