"""The planners a run's teacher lakes follow (``teacher``, ``teacher_lakes``, ``teacher_share``).

A teacher lake is stepped by a planner instead of the policy; its transitions are flagged as demonstrations,
which the learner's large-margin loss pulls the policy towards (``learner.demo_weight``). Three planners:

- ``greedy`` (the default): the lake's compiled greedy rule (``LakeBatch.greedy_headings``), cheap enough to
  step with every step of the actor's own lakes.
- ``rhH`` (``rh5``, ``rh10``, ...): the receding-horizon GA planner of the evaluation (``evaluation.policies``,
  ``DEFAULT_RECEDING_GA``) on each teacher lake, one plan search per fleet step, some hundreds of times
  greedy's cost (each planner's seconds a mission: docs/results.md). It plays far better than greedy, but in
  lockstep it would slow an actor many-fold; an actor gives it a share of its time instead (``TeacherClock``).

- ``saN`` (``sa`` = ``sa10``): the offline optimiser of the evaluation (``planners.annealing``), one
  plan of the whole episode when the lake starts one (N seconds' worth of moves), then followed; give it a
  ``teacher_share`` as for ``rhH``, since one plan blocks the actor for its budget.

The planner reads a mirror ``LakeEnv`` of each teacher lake (``LakeState.snapshot``/``restore``) and never
steps the batch itself; the actor steps it with the headings returned.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Protocol

import numpy as np

from common.config import TEACHER_PATTERN, TEACHER_RULE
from common.lake.env import LakeBatch, LakeEnv


class Teacher(Protocol):
    name: str

    def headings(self, lakes: LakeBatch) -> np.ndarray:
        """``(n_lakes, n_agents)`` int64: the planner's headings for every lake of ``lakes`` now."""
        ...


class GreedyTeacher:
    """The greedy rule: each boat in turn takes the safe heading whose sample reduces the map most."""

    name = "greedy"

    def headings(self, lakes: LakeBatch) -> np.ndarray:
        return lakes.greedy_headings()


class MirroredTeacher:
    """A planner of the evaluation on each lake of a batch, through a mirror ``LakeEnv`` per lake: one planner
    (and what it keeps between steps) per lake, reset when its lake starts a new episode. Subclasses set
    ``name`` and build ``planners`` (``reset(env, rng)``, ``act(env, obs)``)."""

    replans_every_step = True  # plan_searches counts every step's search (else one a new episode)

    def __init__(self, lakes: LakeBatch, planners: list, seed: int) -> None:
        settings = dataclasses.replace(lakes.settings, track_rmse=False)
        self.planners = planners
        self.mirrors = [LakeEnv(settings=settings) for _ in range(lakes.n_lakes)]
        self.rngs = [np.random.default_rng([seed, b]) for b in range(lakes.n_lakes)]
        self.plan_searches = 0

    def headings(self, lakes: LakeBatch) -> np.ndarray:
        out = np.zeros((lakes.n_lakes, lakes.n_agents), dtype=np.int64)
        for b, (planner, mirror) in enumerate(zip(self.planners, self.mirrors, strict=True)):
            mirror.state.restore(0, lakes.state.snapshot(b))
            fresh = mirror.steps == 0  # a new episode (the batch resets a finished lake in the same step)
            if fresh:
                planner.reset(mirror, self.rngs[b])
            out[b] = planner.act(mirror, None)
            self.plan_searches += 1 if (self.replans_every_step or fresh) else 0
        return out


class RecedingHorizonTeacher(MirroredTeacher):
    """``rhH`` on each lake of a batch: one planner (and its plan of the previous step) per lake, restarted
    when its lake starts a new episode."""

    def __init__(self, lakes: LakeBatch, horizon: int, seed: int) -> None:
        from planners.baselines import RecedingHorizon  # the planner and its GA (DEAP) only where asked for

        self.name = f"rh{horizon}"
        settings = dataclasses.replace(lakes.settings, track_rmse=False)
        super().__init__(lakes, [RecedingHorizon(settings, horizon) for _ in range(lakes.n_lakes)], seed)


class PlanTeacher(MirroredTeacher):
    """``sa`` / ``saN`` on each lake of a batch: when its lake starts an episode, the offline optimiser
    (``planners.baselines.OfflineAnnealer``, N seconds' worth of moves) plans the whole episode from the
    starts, and the lake follows that plan to the end."""

    replans_every_step = False

    def __init__(self, lakes: LakeBatch, seconds: int, seed: int) -> None:
        from planners.baselines import OfflineAnnealer  # the optimiser only where asked for

        settings = dataclasses.replace(lakes.settings, track_rmse=False)
        super().__init__(lakes, [OfflineAnnealer(settings, seconds) for _ in range(lakes.n_lakes)], seed)
        self.name = self.planners[0].name


def make_teacher(spec: str, lakes: LakeBatch, seed: int = 0) -> Teacher:
    """The planner ``spec`` (``TrainConfig.teacher``: ``greedy``, ``rhH`` or ``saN``) names, for the lakes
    ``lakes``."""
    match = TEACHER_PATTERN.fullmatch(spec) if isinstance(spec, str) else None
    if match is None:
        raise ValueError(f"teacher: {TEACHER_RULE} (got {spec!r})")
    if spec.startswith("sa"):
        from planners.baselines import annealer_seconds

        return PlanTeacher(lakes, annealer_seconds(spec), seed)
    if match.group(1) is None:
        return GreedyTeacher()
    return RecedingHorizonTeacher(lakes, int(match.group(1)), seed)


class TeacherClock:
    """When the teacher lakes step. ``share`` 0: with every step of the actor's own lakes. ``share`` in
    (0, 1): only while the time spent stepping them stays within ``share`` of the time since the clock
    started (an expensive planner then costs that share of the actor, whatever its speed)."""

    def __init__(self, share: float, now: float | None = None) -> None:
        self.share = float(share)
        self.start = time.perf_counter() if now is None else now
        self.spent = 0.0

    def due(self, now: float | None = None) -> bool:
        if self.share <= 0:
            return True
        now = time.perf_counter() if now is None else now
        return self.spent <= self.share * (now - self.start)

    def add(self, seconds: float) -> None:
        self.spent += seconds
