"""The lake as a PettingZoo ``ParallelEnv``: one ``LakeEnv`` seen boat by boat, for MARL libraries (MAPPO,
QMIX, ...) that train on PettingZoo's parallel API.

Agents are ``"boat_0" .. "boat_{n-1}"`` (``boat_i`` is boat ``i`` of the lake: row ``i`` of ``LakeEnv``'s
observation, entry ``i`` of its action and of ``info["rewards"]``). Every boat lives for the whole episode:
the lake's ``terminated`` / ``truncated`` are fleet-wide, so every boat gets the same flags and the episode's
end empties ``agents`` at once.

    env = LakeParallelEnv(distance_budget=10)
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from common.config import EnvSettings
from common.lake.env import HEADINGS, LakeEnv

__all__ = ["LakeParallelEnv", "agent_name"]

LAKE_OPTIONS = ("start", "ground_truth_seed", "samples")


def agent_name(boat: int) -> str:
    """The PettingZoo name of boat ``boat``: ``"boat_<boat>"``."""
    return f"boat_{boat}"


class LakeParallelEnv(ParallelEnv[str, np.ndarray, int]):
    """``LakeEnv`` as a PettingZoo ``ParallelEnv``; ``lake`` is the wrapped ``LakeEnv``.

    Built like ``LakeEnv``: ``LakeParallelEnv(render_mode=None, settings=EnvSettings(...), **fields)``.

    ``observation_space(agent)``: ``Box(0, max(1, n_agents - 1), (4, H, W), float32)``, the boat's own row of
    ``LakeEnv``'s observation (nav, uncertainty, own cell, other boats' cells; ``common.lake.obs``).
    ``action_space(agent)``: ``Discrete(8)``, a heading clockwise from north (``common.lake.env.HEADINGS``).

    ``reset(seed=None, options=None)`` -> ``(obs, infos)``, dicts keyed by agent. ``options`` takes the lake's
    ``start`` (one ``[row, col]`` per boat, in boat order), ``ground_truth_seed`` and ``samples`` (cells
    sampled before the episode, ``LakeEnv.reset``); other keys are ignored
    with a ``UserWarning`` (PettingZoo's API test resets with an option no env knows).

    ``step(actions)`` with one action per live agent -> ``(obs, rewards, terminations, truncations, infos)``,
    dicts keyed by the agents that acted. ``rewards[boat_i]`` is boat ``i``'s own reward (``LakeEnv``'s
    ``info["rewards"][i]``; their mean is ``LakeEnv``'s reward). ``ValueError`` naming the agent for an agent
    that is not alive or does not exist, a live agent without an action, or an action that is not an integer
    in ``[0, 8)``; nothing is stepped then. ``RuntimeError`` for a step before ``reset`` or, with no actions,
    after the end.

    ``infos[boat_i]``: the boat's ``position`` ``(2,) float64`` (row, col), ``cell`` ``(2,) int64``,
    ``collisions`` so far, ``collided`` (this step), ``travelled`` (cells), and the fleet's ``distance`` (mean
    pairwise distance between boats, cells), ``mean_uncertainty`` (over the grid), ``water_uncertainty``
    (over the water), ``rmse`` (only with ``track_rmse``) and ``step``.

    ``state()``: the global state for a centralised critic, ``(2 + n_agents, H, W) float32`` in ``[0, 1]``
    (``state_space``): channel 0 the navigation map (1 on water), 1 the uncertainty map (0 on land),
    ``2 + i`` a one-hot of boat ``i``'s cell; after the end, the final state.
    """

    metadata = {"name": "lakefleet_v0", "render_modes": ["rgb_array"], "render_fps": 10, "is_parallelizable": True}

    def __init__(self, render_mode: str | None = None, settings: EnvSettings | None = None, **overrides: Any) -> None:
        self.lake = LakeEnv(render_mode=render_mode, settings=settings, **overrides)
        self.render_mode = render_mode
        self.settings = self.lake.settings
        n, (height, width) = self.settings.n_agents, self.lake.geometry.shape
        self.possible_agents = [agent_name(i) for i in range(n)]
        self.agents: list[str] = []
        fleet_space = self.lake.observation_space
        self.observation_spaces = {
            a: gym.spaces.Box(fleet_space.low[i], fleet_space.high[i], dtype=np.float32)
            for i, a in enumerate(self.possible_agents)
        }
        self.action_spaces = {a: gym.spaces.Discrete(len(HEADINGS)) for a in self.possible_agents}
        self.state_space = gym.spaces.Box(0.0, 1.0, shape=(2 + n, height, width), dtype=np.float32)
        self._boat = {a: i for i, a in enumerate(self.possible_agents)}
        self._started = False

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self.observation_spaces[self._known(agent, "agent")]

    def action_space(self, agent: str) -> gym.spaces.Discrete:
        return self.action_spaces[self._known(agent, "agent")]

    # -- PettingZoo API ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        ignored = sorted(set(options) - set(LAKE_OPTIONS))
        if ignored:
            warnings.warn(f"options: ignoring {ignored} (the lake takes {', '.join(LAKE_OPTIONS)})", stacklevel=2)
        obs, info = self.lake.reset(seed=seed, options={k: v for k, v in options.items() if k in LAKE_OPTIONS})
        self._started = True
        self.agents = list(self.possible_agents)
        return self._split(obs), self._infos(info)

    def step(self, actions: dict[str, Any]):
        headings = self._check_actions(actions)
        if not self.agents:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset()")
        obs, _, terminated, truncated, info = self.lake.step(headings)
        acting = self.agents
        rewards = {a: float(info["rewards"][self._boat[a]]) for a in acting}
        terminations = dict.fromkeys(acting, terminated)
        truncations = dict.fromkeys(acting, truncated)
        out = self._split(obs), rewards, terminations, truncations, self._infos(info)
        if terminated or truncated:
            self.agents = []
        return out

    def state(self) -> np.ndarray:
        if not self._started:
            raise RuntimeError("state() called before reset()")
        lake = self.lake
        out = np.zeros(self.state_space.shape, dtype=np.float32)
        out[0] = lake.geometry.nav
        out[1] = lake.uncertainty
        boats = np.arange(self.settings.n_agents)
        cells = lake.cells
        out[2 + boats, cells[:, 0], cells[:, 1]] = 1.0
        return out

    def render(self) -> np.ndarray | None:
        return self.lake.render()

    def close(self) -> None:
        self.lake.close()

    # -- helpers -----------------------------------------------------------------------------------------
    def _known(self, agent: Any, field: str) -> str:
        if agent not in self._boat:
            raise ValueError(f"{field} {agent!r}: no such agent (agents are boat_0 .. "
                             f"boat_{self.settings.n_agents - 1})")
        return agent

    def _check_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as ``(n_agents,)`` int64 headings in boat order, or a ``ValueError`` naming the agent."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions: expected a dict {{agent: heading}}, got {type(actions).__name__}")
        headings = np.zeros(self.settings.n_agents, dtype=np.int64)
        for agent, action in actions.items():
            self._known(agent, "actions: agent")
            if agent not in self.agents:
                raise ValueError(f"actions[{agent!r}]: {agent} is not alive (the episode ended or has not "
                                 "started; call reset())")
            a = np.asarray(action)
            if a.shape != () or a.dtype.kind not in "iu" or not 0 <= int(a) < len(HEADINGS):
                raise ValueError(f"actions[{agent!r}]: must be an integer heading in [0, {len(HEADINGS)}), "
                                 f"got {action!r}")
            headings[self._boat[agent]] = int(a)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for {missing[0]} (every live agent acts each step)")
        return headings

    def _split(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {a: obs[self._boat[a]] for a in self.agents}

    def _infos(self, info: dict[str, Any]) -> dict[str, dict[str, Any]]:
        fleet = {key: info[key] for key in ("distance", "mean_uncertainty", "water_uncertainty", "rmse", "step")
                 if key in info}
        state = self.lake.state
        travelled = state.moves[0] * self.settings.step_length
        cells = self.lake.cells
        out = {}
        for a in self.agents:
            i = self._boat[a]
            out[a] = {"position": info["positions"][i].copy(), "cell": cells[i].copy(),
                      "collisions": int(info["collisions"][i]), "collided": bool(state.collided[0, i]),
                      "travelled": float(travelled[i]), **fleet}
        return out
