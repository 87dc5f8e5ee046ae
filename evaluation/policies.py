"""The policies compared in section 5.3 of the paper, plus a greedy yardstick, behind one interface.

A policy is reset at the start of a mission and then asked for one heading per boat each step::

    policy.reset(env, rng)              # after env.reset(options=scenario); rng: the mission's generator
    headings = policy.act(env, obs)     # (n_agents,) int64; the harness then calls env.step(headings)

``act`` may read the live env (``safe_headings()``, positions, ``clone()``, its state arrays) but never
steps it; planners roll out on copies (``evaluation.rollouts``). ``policy.report()`` gives plain numbers
about the work done (GA evaluations, fitness history).

Specs (``make_policy``):

``rss``     random safe search: each boat picks uniformly among the headings that keep it on water.
``rw``      random wandering: keep the heading until the next move would hit land, then a random safe
            heading other than the current one (and other than its reverse, when another is safe, so the
            boat does not retrace its steps: the paper's "avoid going back in its footsteps").
``ga``      offline GA: at reset, optimise the whole joint plan (boats x steps) on copies of the mission
            (fitness = the episode's return, death penalty for colliding plans), then play it.
``rhH``     receding horizon (e.g. ``rh5``, ``rh10``): each step, a GA optimises the next ``H`` joint headings
            from a copy of the current state; the first is executed. The population is seeded with the
            previous step's best plan shifted by one step, and random-wandering / random-safe plans.
``greedy``  each boat in turn takes the safe heading whose sample would reduce the map's uncertainty most,
            given the samples the boats before it have chosen this step (exact GP / legacy arithmetic).
``drl:PATH`` the trained Q-network of a learner checkpoint or policy file, greedy with the noise off (mean
            weights), over the safe headings when it was trained so (``network.mask_unsafe``).
            ``drl:pretrained`` and ``drl:pretrained-legacy`` are the policies shipped with the package
            (``learner/pretrained``: trained on the gp and the legacy model).

GA budgets: ``DEFAULT_OFFLINE_GA`` (population 100 x 120 generations) and ``DEFAULT_RECEDING_GA``
(population 32 x 16 generations per step); measured costs are in ``evaluation/README.md``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from common.config import EnvSettings
from common.lake.env import LakeEnv
from evaluation.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA, GASettings, optimise
from evaluation.rollouts import (
    DEATH_PENALTY,
    PlanEvaluator,
    follow,
    pick_heading,
    random_safe_plan,
    random_safe_plans,
)

BASELINES = ("rss", "rw", "ga", "rh5", "rh10", "greedy")


class Policy(Protocol):
    name: str

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None: ...

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray: ...

    def report(self) -> dict[str, Any]: ...


class RandomSafeSearch:
    """``rss``: a uniformly random safe heading per boat and step."""

    name = "rss"

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        return np.array([pick_heading(safe, -1, self.rng) for safe in env.safe_headings()], dtype=np.int64)

    def report(self) -> dict[str, Any]:
        return {}


class RandomWandering:
    """``rw``: straight lines, a new random safe heading when the current one would hit land."""

    name = "rw"

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        self.rng = rng
        self.heading = np.full(env.settings.n_agents, -1, dtype=np.int64)

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        for i, safe in enumerate(env.safe_headings()):
            self.heading[i] = pick_heading(safe, int(self.heading[i]), self.rng)
        return self.heading.copy()

    def report(self) -> dict[str, Any]:
        return {}


def seed_plans(env: LakeEnv, n_plans: int, horizon: int, rng: np.random.Generator) -> np.ndarray:
    """Collision-free starting plans ``(n_plans, n_agents, horizon)`` from the env's positions: three in four
    random wandering, the rest random safe search."""
    wander = np.arange(n_plans) % 4 != 3
    return random_safe_plans(env.state.nav, env.positions, n_plans, horizon, env.settings.step_length, rng,
                             wander)


class OfflineGA:
    """``ga``: one GA over the whole mission's joint plan, run at reset; ``act`` plays the plan."""

    name = "ga"

    def __init__(self, settings: EnvSettings, ga: GASettings = DEFAULT_OFFLINE_GA) -> None:
        self.ga = ga
        self.evaluator = PlanEvaluator(settings, ga.population)

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        horizon = env.settings.max_steps - env.steps
        initial = seed_plans(env, self.ga.population, horizon, rng)
        self.result = optimise(lambda plans: self.evaluator.fitness(env, plans), initial, self.ga, rng)
        self.plan = self.result.plan
        self.t = 0

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        headings = self.plan[:, min(self.t, self.plan.shape[1] - 1)].copy()
        self.t += 1
        return headings

    def report(self) -> dict[str, Any]:
        return {"fitness": self.result.fitness, "evaluations": self.result.evaluations,
                "fleet_steps": self.evaluator.fleet_steps,
                "history": [round(h, 6) for h in self.result.history]}


class RecedingHorizon:
    """``rhH``: a GA over the next ``horizon`` steps from a copy of the current state, every step."""

    def __init__(self, settings: EnvSettings, horizon: int, ga: GASettings = DEFAULT_RECEDING_GA) -> None:
        if horizon < 1:
            raise ValueError(f"rh{horizon}: the horizon must be at least 1 step")
        self.name = f"rh{horizon}"
        self.horizon = horizon
        self.ga = ga
        self.evaluator = PlanEvaluator(settings, ga.population)

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        self.rng = rng
        self.previous: np.ndarray | None = None
        self.evaluations = 0
        self.deaths = 0  # steps where every plan of the final population collided

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        horizon = max(1, min(self.horizon, env.settings.max_steps - env.steps))
        initial = seed_plans(env, self.ga.population, horizon, self.rng)
        if self.previous is not None and self.previous.shape[1] > 1:
            # the last step's best plan, shifted one step, with a wandering continuation at the end
            keep = min(self.previous.shape[1] - 1, horizon)
            prefix = self.previous[:, 1 : keep + 1]
            nav, step = env.state.nav, env.settings.step_length
            end = follow(nav, env.positions, prefix, step)
            rest = random_safe_plan(nav, end, horizon - keep, step, self.rng, wander=True,
                                    heading=prefix[:, -1])
            initial[0] = np.concatenate([prefix, rest], axis=1)
        result = optimise(lambda plans: self.evaluator.fitness(env, plans), initial, self.ga, self.rng)
        self.evaluations += result.evaluations
        self.previous = result.plan
        headings = result.plan[:, 0].copy()
        if result.fitness <= DEATH_PENALTY:
            self.deaths += 1
            for i, safe in enumerate(env.safe_headings()):
                if not safe[headings[i]]:
                    headings[i] = pick_heading(safe, -1, self.rng)
        return headings

    def report(self) -> dict[str, Any]:
        return {"evaluations": self.evaluations, "fleet_steps": self.evaluator.fleet_steps,
                "all_plans_collided_steps": self.deaths}


class Greedy:
    """``greedy``: boats choose in order; each takes the safe heading with the largest reduction of the map's
    uncertainty sum, conditioned on the samples the boats before it chose this step. Ties go to the lowest
    heading index; a boat with no safe heading takes heading 0 (and collides). The rule itself lives with the
    lake (``LakeEnv.greedy_headings``, compiled): the actors' teacher lakes use the same one."""

    name = "greedy"

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        pass

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        return env.greedy_headings()

    def report(self) -> dict[str, Any]:
        return {}


class NetworkPolicy:
    """``drl:PATH``: argmax of the checkpoint's online Q-network for each boat's observation, noise off."""

    name = "drl"

    def __init__(self, path: str | Path, settings: EnvSettings) -> None:
        try:
            import torch

            from common.config import NetworkConfig
            from common.network import build_network
            from learner.checkpoint import load_policy
        except ImportError as err:
            raise ValueError(f"drl:{path}: the network code is not available ({err})") from None
        if not Path(path).is_file():
            raise ValueError(f"drl:{path}: no such checkpoint file")
        self.torch = torch
        try:
            policy = load_policy(path)
        except ValueError as err:
            raise ValueError(f"drl:{err}") from None
        obs_shape = tuple(int(x) for x in policy["obs_shape"])
        from common.lake.env import lake_geometry

        lake = tuple(lake_geometry(settings).shape)
        if tuple(obs_shape[1:]) != lake:
            raise ValueError(f"drl:{path}: the network takes a {obs_shape[1]}x{obs_shape[2]} lake (rows x "
                             f"columns), the missions' map {settings.map} is {lake[0]}x{lake[1]}")
        # load_policy fills in the settings a file predates as the code then behaved (a network saved before
        # masks existed was trained to avoid land by itself, one saved before noise_in was noisy everywhere)
        config = NetworkConfig(**policy["network_config"])
        self.mask_unsafe = config.mask_unsafe
        self.network = build_network(config, obs_shape)
        self.network.load_state_dict(policy["weights"])
        self.network.set_noise(False)
        self.network.eval()
        self.obs_shape = obs_shape
        self.path = str(path)

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        want = tuple(env.observation_space.shape[1:])
        if want != self.obs_shape:
            raise ValueError(f"drl:{self.path}: the network takes observations {self.obs_shape}, "
                             f"the lake gives {want}")

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            q = self.network(self.torch.as_tensor(observation, dtype=self.torch.float32)).numpy()
        if self.mask_unsafe:  # as it was trained: only headings that keep the boat on water
            safe = env.safe_headings()
            q = np.where(safe | ~safe.any(axis=1, keepdims=True), q, -np.inf)
        return q.argmax(axis=1).astype(np.int64)

    def report(self) -> dict[str, Any]:
        return {"checkpoint": self.path}


def policy_label(spec: str) -> str:
    """The name a spec is reported under (``drl:runs/x.pt`` -> ``drl``), and the name its missions' seeds
    are drawn for (``harness.mission_seed``)."""
    return "drl" if spec.startswith("drl:") else spec


def policy_labels(specs: list[str]) -> list[str]:
    """The names an evaluation reports ``specs`` under, one each, all different: ``policy_label``'s, except
    that several ``drl:`` specs are told apart by the shipped policy's name or the file's stem
    (``drl:pretrained``, ``drl:minute-0080.0``; ``-2``, ``-3`` after a stem already taken). A spec listed twice
    is refused."""
    if len(set(specs)) != len(specs):
        raise ValueError(f"policies: a policy is listed twice ({','.join(specs)})")
    several = sum(spec.startswith("drl:") for spec in specs) > 1
    labels: list[str] = []
    for spec in specs:
        label = f"drl:{Path(spec[4:]).stem}" if several and spec.startswith("drl:") else policy_label(spec)
        if label in labels:
            label = next(f"{label}-{k}" for k in range(2, len(specs) + 2) if f"{label}-{k}" not in labels)
        labels.append(label)
    return labels


def check_spec(spec: str) -> None:
    """Refuse an unknown policy spec (without building anything)."""
    if spec in ("rss", "rw", "ga", "greedy") or re.fullmatch(r"rh[1-9]\d*", spec):
        return
    if spec.startswith("drl:") and len(spec) > 4:
        return
    raise ValueError(f"policies: unknown policy {spec!r} "
                     "(known: rss, rw, ga, rhH e.g. rh5, greedy, drl:PATH, drl:pretrained, drl:pretrained-legacy)")


def resolve_policy_path(name: str) -> Path:
    """The file behind ``drl:NAME``: a shipped policy (``pretrained``: the gp model's, ``pretrained-legacy``:
    the legacy model's; ``learner/pretrained``) or a path."""
    from learner.pretrained import PRETRAINED, pretrained_path

    return pretrained_path(name) if name in PRETRAINED else Path(name)


def make_policy(spec: str, settings: EnvSettings, offline_ga: GASettings = DEFAULT_OFFLINE_GA,
                receding_ga: GASettings = DEFAULT_RECEDING_GA) -> Policy:
    """Build the policy named by ``spec`` for missions with ``settings``."""
    check_spec(spec)
    if spec == "rss":
        return RandomSafeSearch()
    if spec == "rw":
        return RandomWandering()
    if spec == "ga":
        return OfflineGA(settings, offline_ga)
    if spec == "greedy":
        return Greedy()
    if spec.startswith("rh"):
        return RecedingHorizon(settings, int(spec[2:]), receding_ga)
    return NetworkPolicy(resolve_policy_path(spec[4:]), settings)
