"""The planners: policies that decide by searching the lake itself, with no trained network, used by the
evaluation (as baselines and the floor's optimiser) and by the actors' teacher lakes alike.

A planner is reset at the start of a mission and then asked for one heading per boat each step::

    planner.reset(env, rng)              # after env.reset(options=scenario); rng: the mission's generator
    headings = planner.act(env, obs)     # (n_agents,) int64; the caller then calls env.step(headings)

``act`` may read the live env (``safe_headings()``, positions, ``clone()``, its state arrays) but never steps
it; planners roll out on copies (``planners.rollouts``). ``report()`` gives plain numbers about the work done
(GA evaluations, fitness history). The specs that name them (``rss``, ``rw``, ``ga``, ``rhH``, ``lawnmower``,
``sa``/``saN``, ``greedy``) are listed with the network's in ``evaluation.policies``.
"""

from __future__ import annotations

import re
from typing import Any, Protocol

import numpy as np

from common.config import EnvSettings
from common.lake.env import LakeEnv
from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA, GASettings, optimise
from planners.rollouts import (
    DEATH_PENALTY,
    PlanEvaluator,
    follow,
    pick_heading,
    random_safe_plan,
    random_safe_plans,
)

ANNEALER_SPEC = re.compile(r"sa([1-9]\d*)?")  # sa, or saN with a budget of N seconds
ANNEALER_SECONDS = 10  # the budget of ``sa``


def annealer_seconds(spec: str) -> int | None:
    """The budget in seconds of an ``sa`` / ``saN`` spec; ``None`` for other specs."""
    match = ANNEALER_SPEC.fullmatch(spec)
    return None if match is None else int(match.group(1) or ANNEALER_SECONDS)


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


class OfflineAnnealer:
    """``sa`` / ``saN``: at reset, the lawnmower's variants (best first) seed ``planners.annealing.anneal``
    over the whole mission's plan; the policy plays the better, by exact U, of the annealed plan and the best
    seed. ``seconds`` sets the budget (``MOVES_PER_SECOND[model]`` moves a second); from 30 seconds on the
    moves split over three chains (the three best seeds) and a reheated chain from the best of them."""

    def __init__(self, settings: EnvSettings, seconds: int = ANNEALER_SECONDS) -> None:
        from planners.annealing import MOVES_PER_SECOND, AnnealSettings
        from planners.lawnmower import Lawnmower

        if seconds < 1:
            raise ValueError(f"sa{seconds}: the budget must be at least 1 second")
        self.name = "sa" if seconds == ANNEALER_SECONDS else f"sa{seconds}"
        self.lawnmower = Lawnmower(settings)
        several = seconds >= 30
        self.anneal = AnnealSettings(moves=int(seconds * MOVES_PER_SECOND[settings.model]),
                                     starts=3 if several else 1, reheat=0.25 if several else 0.0)
        self.evaluator = PlanEvaluator(settings, 1, kernel_cutoff=None)
        self.objective = None

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        from planners.annealing import PlanObjective, anneal

        s = env.settings
        if self.objective is None:
            self.objective = PlanObjective(env.state.nav, s.model, s.nu, s.lengthscale, s.noise, s.step_length)
        self.lawnmower.reset(env, rng)
        order = np.argsort(self.lawnmower.scores, kind="stable")
        seeds = [self.lawnmower.plans[k] for k in order]
        plan, self.result = anneal(self.objective, env.positions, seeds, self.anneal, int(rng.integers(2**31)))
        found = float(self.evaluator.uncertainty(env, plan[None])[0])
        seeded = float(self.lawnmower.scores[order[0]])  # the lawnmower replayed its variants exactly
        self.plan = plan if found <= seeded else seeds[0]
        self.result.update(uncertainty=min(found, seeded), seed_uncertainty=seeded)
        self.first_step = env.steps

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        return self.plan[:, env.steps - self.first_step].copy()

    def report(self) -> dict[str, Any]:
        return dict(getattr(self, "result", {}))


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
