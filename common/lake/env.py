"""The lake: a gymnasium environment for a fleet of boats reducing a GP's uncertainty, and its vectorised form.

Rules (units: cells; a cell ``(r, c)`` is the point with integer coordinates ``(r, c)``):

- Positions are continuous ``(row, col)``; a start cell ``[r, c]`` is the position ``(r, c)``. A move adds
  ``step_length * HEADINGS[action]`` (rounded to 12 decimals, so that floating-point noise never moves a
  boat into a neighbouring cell). The cell of a position is its floor.
- ``HEADINGS`` is ``(8, 2)`` unit ``(d_row, d_col)`` vectors, index = action, clockwise from north:
  ``N, NE, E, SE, S, SW, W, NW``; north is row 0's side (decreasing row).
- A move whose target cell is land or off the grid leaves the boat in place and counts one collision.
  Every move, collided or not, adds ``step_length`` to the boat's travelled distance.
- After ``reset`` and after every step every boat samples at its position (in boat order). ``reset`` may first
  apply samples taken before the episode (``options["samples"]``, water cells ``[row, col]``, in order): the
  mission so far, when a fleet re-plans from mid-mission. They shape the map the episode starts from, so the
  first step's rewards are reductions from it; the RMSE regression sees only the episode's own samples.
- Truncated when the fleet's mean travelled distance exceeds ``distance_budget`` (101 steps by default);
  terminated when the fleet's total collisions exceed ``max_collisions``.
- ``model="gp"``: the uncertainty map is the GP posterior variance on water cells (see ``common.lake.gp``);
  ``model="legacy"``: the public code's shortcut.
- Reward of boat ``i`` (Eq. 11-12): ``U_i / normaliser - distance_weight * sum_j clip((d_max - d_ij) /
  (d_max - d_min), 0, 1)``, or ``collision_reward`` if it collided. ``U_i`` is the reduction of the map's
  sum that boat i's sample alone would have made from the previous step's map. The GP normaliser is the
  reduction one sample makes on an empty, land-free lattice (``common.lake.gp.single_sample_reduction``, 1.561 at
  the defaults); the legacy one is the public code's constant (1.786). In the legacy model the three
  terms are added (``U_i / norm + collision_reward * collided - crowding``), as the public code does.
  ``reward="coupled"`` replaces ``U_i`` by the fleet's total reduction divided by ``n_agents``.
- ``step`` returns the mean of the boats' rewards as ``reward`` (so an episode's return is the paper's
  AER); ``info["rewards"]`` holds the per-boat rewards ``(n_agents,)``.
- Ground truth: ``1-5`` positive minus ``1-5`` negative Shekel peaks ``1 / (0.1 + |x - a|^2)`` with the map
  scaled to ``[0, 1]^2`` (``x = (r / (H - 1), c / (W - 1))``), z-scored over the water cells, drawn from the
  lake's generator (or from ``options["ground_truth_seed"]``). A sample reads it at the boat's cell.

``LakeBatch`` steps ``B`` lakes at once with the same compiled code (lake ``b`` seeded with ``seed + b``
behaves exactly like ``LakeEnv`` seeded with ``seed + b``): a Gymnasium vector environment that resets
finished lakes in the same step (``SAME_STEP``), the finished episode's last observation and info in
``info["final_obs"]`` / ``info["final_info"]`` (see the class). ``LakeState`` (``common.lake.state``) is the
state both wrap: public, documented, with ``snapshot``/``restore`` for planners that roll copies forward.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from common.config import EnvSettings, env_settings
from common.lake.fleet import HEADING_NAMES, HEADINGS
from common.lake.obs import LakeGeometry
from common.lake.state import LakeState, ground_truth, lake_geometry

__all__ = ["HEADINGS", "HEADING_NAMES", "LakeEnv", "LakeBatch", "LakeState", "ground_truth", "lake_geometry",
           "EnvSettings"]


def _observation_space(s: EnvSettings, shape: tuple[int, int]) -> gym.spaces.Box:
    high = float(max(1, s.n_agents - 1))
    return gym.spaces.Box(0.0, high, shape=(s.n_agents, 4, *shape), dtype=np.float32)


class LakeEnv(gym.Env):
    """## Description

    A fleet of ``n_agents`` autonomous surface vehicles (default 4) samples the water of a lake (default Lake
    Ypacarai on a 58x38 grid). Every sample shrinks the uncertainty of a Gaussian-process model of the water
    (Matern kernel); the fleet must leave as little uncertainty as possible within a distance budget.
    ``gymnasium.make("lakefleet/Lake-v0", **settings)``; many lakes at once: ``LakeBatch`` (a ``VectorEnv``,
    ``gymnasium.make_vec("lakefleet/Lake-v0", num_envs=N)``). Settings are the fields of
    ``common.config.EnvSettings``; a bad one is a ``ValueError`` naming it.

    ## Action Space

    ``MultiDiscrete([8] * n_agents)``: one heading per boat, clockwise from north (decreasing row):
    N, NE, E, SE, S, SW, W, NW. A move is ``step_length`` cells along the heading.

    ## Observation Space

    ``Box(0, max(1, n_agents - 1), (n_agents, 4, H, W), float32)``, one image per boat (the shared policy's
    input): the navigation map (1 on water), the uncertainty map (in [0, 1]), the boat's own position, the
    other boats' positions (a count per cell, hence the bound) (``common.lake.obs``).

    ## Rewards

    The scalar reward is the mean of the boats' rewards (so the return is the paper's AER); ``info["rewards"]``
    holds each boat's: the uncertainty reduction its own sample made, normalised, minus ``distance_weight``
    times its crowding of the other boats (between ``d_min`` and ``d_max`` cells), or ``collision_reward`` for
    a boat whose move would have left the water (``reward="coupled"``: the fleet's reduction, shared).

    ## Starting State

    Boats start on random open-water cells (or ``options["start"]``, one ``(row, col)`` per boat) with the
    prior uncertainty, or with the uncertainty left by samples taken before (``options["samples"]``, water
    cells ``[row, col]``); the episode's water-quality field is drawn from the env's generator (or
    ``options["ground_truth_seed"]``).

    ## Episode End

    Terminated when the fleet's collisions exceed ``max_collisions``; truncated when the boats' mean distance
    exceeds ``distance_budget`` (101 steps by default).

    ## Arguments

    ``render_mode``: None or ``"rgb_array"`` (the uncertainty map with the boats); ``**settings``: any field
    of ``EnvSettings`` (``map``, ``n_agents``, ``model`` = "gp" | "legacy", ``distance_budget``, ...).

    ## Version History

    - v0: the lake of lakefleet 0.1 (exact GP posterior variance, decoupled rewards).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, settings: EnvSettings | None = None, **overrides: Any) -> None:
        self.settings = env_settings(settings, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.state = LakeState(1, self.settings)
        self._index = np.zeros(1, dtype=np.int64)
        self.observation_space = _observation_space(self.settings, self.state.nav.shape)
        self.action_space = gym.spaces.MultiDiscrete([len(HEADINGS)] * self.settings.n_agents)
        self._started = False

    # -- gymnasium API -----------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = self.state.check_options(options)
        if options.get("start") is not None:
            self.state.check_start(options["start"])  # refuse before touching any state
        if options.get("samples") is not None:
            self.state.check_samples(options["samples"])
        super().reset(seed=seed)
        self.state.reset_lake(0, self.np_random, options)
        self._started = True
        return self.state.observations(self._index)[0], self._info(np.zeros(self.settings.n_agents))

    def step(self, actions: Any):
        if not self._started or self.state.done[0]:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        a = self.state.check_actions(actions, (self.settings.n_agents,))
        rewards = self.state.step(a[None, :], self._index)[0].copy()
        terminated = bool(self.state.terminated()[0])
        truncated = bool(self.state.truncated()[0])
        self.state.done[0] = terminated or truncated
        obs = self.state.observations(self._index)[0]
        return obs, float(rewards.mean()), terminated, truncated, self._info(rewards)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        lakes = self.state
        image = np.zeros((lakes.height, lakes.width, 3), dtype=np.uint8)
        unc = lakes.uncertainty_map(0)
        image[..., 2] = (lakes.nav * (80 + 175 * unc)).astype(np.uint8)
        image[..., 1] = (lakes.nav * 60).astype(np.uint8)
        for r, c in lakes.cells()[0]:
            image[r, c] = (255, 255, 0)
        return image

    # -- extras ------------------------------------------------------------------------------------------
    def _info(self, rewards: np.ndarray) -> dict[str, Any]:
        info = {key: value[0] for key, value in self.state.metrics().items()}
        for key in ("mean_uncertainty", "water_uncertainty", "distance", "rmse"):
            if key in info:
                info[key] = float(info[key])
        info["rewards"] = np.asarray(rewards, dtype=np.float64)
        info["step"] = int(self.state.steps[0])
        return info

    @property
    def geometry(self) -> LakeGeometry:
        return self.state.geometry

    @property
    def ground_truth(self) -> np.ndarray:
        """The current episode's water-quality field ``(H, W)`` (0 on land)."""
        return self.state.truth[0].copy()

    @property
    def uncertainty(self) -> np.ndarray:
        """The current uncertainty map ``(H, W)`` float64 (0 on land)."""
        return self.state.uncertainty_map(0)

    @property
    def positions(self) -> np.ndarray:
        return self.state.pos[0].copy()

    @property
    def cells(self) -> np.ndarray:
        return self.state.cells()[0]

    @property
    def steps(self) -> int:
        return int(self.state.steps[0])

    @property
    def done(self) -> bool:
        return bool(self.state.done[0])

    @property
    def normaliser(self) -> float:
        return self.state.normaliser

    def safe_headings(self) -> np.ndarray:
        """``(n_agents, 8)`` bool: which headings keep each boat on water this step."""
        return self.state.safe_headings()[0]

    def greedy_headings(self) -> np.ndarray:
        """``(n_agents,)`` int64: the greedy rule's headings now (see ``common.lake.fleet.greedy_headings``); the
        lake is left as it was."""
        return self.state.greedy(0)

    def clone(self) -> LakeEnv:
        """An independent copy (state, generator and all): stepping it leaves this one untouched."""
        return copy.deepcopy(self)


class LakeBatch(VectorEnv):
    """``n_lakes`` lakes stepped together with the same compiled code (what an actor uses): a Gymnasium vector
    environment with autoreset mode ``SAME_STEP`` (``metadata["autoreset_mode"]``).

    ``reset(seed=, options=)`` -> ``obs (B, A, 4, H, W), info``; lake ``b`` is seeded with ``seed + b`` (or
    ``seed[b]``) and behaves exactly like ``LakeEnv().reset(seed=seed + b)``. ``step(actions (B, A))`` ->
    ``obs, reward (B,), terminated (B,), truncated (B,), info``: ``reward`` is each lake's ``LakeEnv`` reward
    (the mean over its boats), the boats' own rewards are ``info["rewards"] (B, A)``. A lake whose episode
    ended is reset in the same step, as Gymnasium's ``SAME_STEP`` mode has it: its ``obs`` row and its top-level
    ``info`` entries are the new episode's first, and the finished episode's last observation and info are
    ``info["final_obs"]`` (an object array, ``None`` for the lakes that go on) and ``info["final_info"]`` (a
    dict of arrays with a leading lake axis), with the masks ``info["_final_obs"]`` and
    ``info["_final_info"]``. ``final_info`` holds the metrics of ``LakeEnv``'s info, the boats' ``rewards``
    and, of the final state, ``uncertainty_water (n,)``, ``cells (A, 2)`` and ``safe_headings (A, 8)``, plus
    ``episode_return`` and ``episode_length``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, n_lakes: int, settings: EnvSettings | None = None, **overrides: Any) -> None:
        if not isinstance(n_lakes, int | np.integer) or isinstance(n_lakes, bool) or n_lakes < 1:
            raise ValueError(f"n_lakes: must be an integer >= 1, got {n_lakes!r}")
        self.settings = env_settings(settings, **overrides)
        self.num_envs = self.n_lakes = int(n_lakes)
        self.state = LakeState(self.n_lakes, self.settings)
        self._all = np.arange(self.n_lakes, dtype=np.int64)
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(self.n_lakes)]
        self.single_observation_space = _observation_space(self.settings, self.state.nav.shape)
        self.single_action_space = gym.spaces.MultiDiscrete([len(HEADINGS)] * self.settings.n_agents)
        self.observation_space = batch_space(self.single_observation_space, self.n_lakes)
        self.action_space = batch_space(self.single_action_space, self.n_lakes)
        self.episode_returns = np.zeros(self.n_lakes)
        self._started = False

    @property
    def geometry(self) -> LakeGeometry:
        return self.state.geometry

    @property
    def n_agents(self) -> int:
        return self.settings.n_agents

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | list[dict[str, Any] | None] | None = None):
        """Reset every lake; lake ``b`` is seeded with ``seed + b`` (or ``seed[b]``). ``options`` is one dict
        for all lakes or a list with one per lake. Returns ``(obs (B, A, 4, H, W), info)``."""
        per_lake = options if isinstance(options, list) else [options] * self.n_lakes
        if len(per_lake) != self.n_lakes:
            raise ValueError(f"options: expected {self.n_lakes} entries (one per lake), got {len(per_lake)}")
        checked = [self.state.check_options(o) for o in per_lake]
        for o in checked:
            if o.get("start") is not None:
                self.state.check_start(o["start"])
            if o.get("samples") is not None:
                self.state.check_samples(o["samples"])
        if seed is not None:
            seeds = list(seed) if isinstance(seed, list | tuple | np.ndarray) else [int(seed) + b for b in self._all]
            if len(seeds) != self.n_lakes:
                raise ValueError(f"seed: expected {self.n_lakes} seeds, got {len(seeds)}")
            self._rngs = [seeding.np_random(int(s))[0] for s in seeds]
        for b in range(self.n_lakes):
            self.state.reset_lake(b, self._rngs[b], checked[b])
        self.episode_returns[:] = 0.0
        self._started = True
        return self.state.observations(self._all), self._info(np.zeros((self.n_lakes, self.n_agents)))

    def step(self, actions: Any):
        """Step every lake with ``actions (B, n_agents)``; lakes whose episode ended are reset (see the class
        docstring). Returns ``obs, reward (B,), terminated (B,), truncated (B,), info``."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        a = self.state.check_actions(actions, (self.n_lakes, self.n_agents))
        rewards = self.state.step(a, self._all).copy()
        reward = rewards.mean(axis=1)
        terminated = self.state.terminated()
        truncated = self.state.truncated()
        self.episode_returns += reward
        ended = terminated | truncated
        done = np.flatnonzero(ended)
        final_obs = final_info = None
        if len(done):
            final_obs = np.full(self.n_lakes, None, dtype=object)
            last = self.state.observations(done)
            for k, b in enumerate(done):
                final_obs[b] = last[k]
            final_info = self._final_info(rewards, done, ended)
            for b in done:
                self.state.reset_lake(int(b), self._rngs[b], {})
            self.episode_returns[done] = 0.0
            rewards[done] = 0.0  # the top-level info of a reset lake is its new episode's
        info = self._info(rewards)
        if final_obs is not None:
            info.update(final_obs=final_obs, _final_obs=ended.copy(), final_info=final_info,
                        _final_info=ended.copy())
        return self.state.observations(self._all), reward, terminated, truncated, info

    def _info(self, rewards: np.ndarray) -> dict[str, Any]:
        info: dict[str, Any] = dict(self.state.metrics())
        info["rewards"] = rewards
        info["step"] = self.state.steps.copy()
        return info

    def _final_info(self, rewards: np.ndarray, done: np.ndarray, ended: np.ndarray) -> dict[str, Any]:
        """The finished lakes' last info, as arrays over every lake (zeros elsewhere) with ``_key`` masks."""
        values = {**self._info(rewards), "uncertainty_water": self.state.var, "cells": self.state.cells(),
                  "safe_headings": self.state.safe_headings(), "episode_return": self.episode_returns,
                  "episode_length": self.state.steps}
        out: dict[str, Any] = {}
        for key, value in values.items():
            value = np.asarray(value)
            kept = np.zeros_like(value)
            kept[done] = value[done]
            out[key] = kept
            out[f"_{key}"] = ended.copy()
        return out

    def safe_headings(self) -> np.ndarray:
        """``(B, n_agents, 8)`` bool: which headings keep each boat on water now."""
        return self.state.safe_headings()

    def greedy_headings(self) -> np.ndarray:
        """``(B, n_agents)`` int64: the greedy rule's headings in every lake (``LakeEnv.greedy_headings``)."""
        return np.stack([self.state.greedy(b) for b in range(self.n_lakes)])

    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        """The current compact observation: uncertainty on water ``(B, n_water)`` float64, cells ``(B, A, 2)``."""
        return self.state.var.copy(), self.state.cells()

    def observations(self) -> np.ndarray:
        return self.state.observations(self._all)


def make_lake_batch(num_envs: int = 1, **settings: Any) -> LakeBatch:
    """``gymnasium.make_vec("lakefleet/Lake-v0", num_envs=N, vectorization_mode="vector_entry_point")``:
    ``N`` lakes stepped together by the compiled code (``LakeBatch``), not ``N`` copies of ``LakeEnv``."""
    settings.pop("render_mode", None)  # the batch draws nothing
    return LakeBatch(int(num_envs), **settings)


if "lakefleet/Lake-v0" not in gym.registry:
    gym.register(id="lakefleet/Lake-v0", entry_point="common.lake.env:LakeEnv",
                 vector_entry_point="common.lake.env:make_lake_batch")
