"""The genetic algorithm over joint plans, shared by the offline GA and the receding-horizon planner.

An individual is a joint plan flattened boat-major: gene ``i * H + t`` is boat ``i``'s heading at step ``t``
(an integer in ``[0, 8)``). DEAP supplies the individuals, tournament selection and integer mutation
(``tools.mutUniformInt``, not bit flips); the operators written here respect the plan's structure:

- crossover (``cx_boats``): each boat's whole plan comes from one parent or the other (boats move
  independently, so a child of two collision-free parents is collision-free), then a two-point crossover
  inside one boat's plan;
- mutation (``mutate``): uniform integer mutation of single headings, and swaps of two consecutive
  headings of one boat (the boat reaches the same cell two steps later, so the rest of its path is kept).

One generation (elitist ``eaSimple``): the ``elite`` best survive unchanged; the rest are tournament
winners, mated with probability ``cxpb`` and mutated with probability ``mutpb``; only changed individuals
are evaluated again, all of them in one batch (``evaluate(plans (P, A, H)) -> (P,)``).

DEAP draws from Python's ``random`` module: ``optimise`` seeds it from the caller's numpy generator, so a
run is reproducible from that generator alone.
"""

from __future__ import annotations

import dataclasses
import random
from collections.abc import Callable

import numpy as np
from deap import base, creator, tools


def _check(ok: bool, field: str, value: object, why: str) -> None:
    if not ok:
        raise ValueError(f"{field}: {why} (got {value!r})")


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_num(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)


if not hasattr(creator, "PlanFitness"):
    creator.create("PlanFitness", base.Fitness, weights=(1.0,))
if not hasattr(creator, "Plan"):
    creator.create("Plan", list, fitness=creator.PlanFitness)


@dataclasses.dataclass(frozen=True)
class GASettings:
    """One GA run's budget and operators."""

    population: int = 100
    generations: int = 100
    cxpb: float = 0.7  # probability that a pair of tournament winners is mated
    mutpb: float = 0.5  # probability that an individual is mutated
    gene_mutation: float = 1.0  # expected uniformly-resampled headings per mutated individual
    swap_mutation: float = 1.0  # expected shuffles of a short run of one boat's headings per mutation
    shuffle_length: int = 4  # longest shuffled run (2 = swaps of consecutive headings)
    tournament: int = 3
    elite: int = 2

    def __post_init__(self) -> None:
        _check(_is_int(self.population) and self.population >= 4, "population", self.population,
               "must be an integer >= 4")
        _check(_is_int(self.generations) and self.generations >= 0, "generations", self.generations,
               "must be an integer >= 0")
        for name in ("cxpb", "mutpb"):
            value = getattr(self, name)
            _check(_is_num(value) and 0 <= value <= 1, name, value, "must be in [0, 1]")
        for name in ("gene_mutation", "swap_mutation"):
            value = getattr(self, name)
            _check(_is_num(value) and value >= 0, name, value, "must be a number >= 0")
        _check(_is_int(self.tournament) and self.tournament >= 1, "tournament", self.tournament,
               "must be an integer >= 1")
        _check(_is_int(self.elite) and 0 <= self.elite < self.population, "elite", self.elite,
               "must be an integer in [0, population)")


# the product's two GA budgets (``evaluation.policies``; what they cost: docs/evaluation.md)
DEFAULT_OFFLINE_GA = GASettings(population=100, generations=120, cxpb=0.7, mutpb=0.9, gene_mutation=0.5,
                                swap_mutation=3.0, shuffle_length=4, tournament=3, elite=2)
DEFAULT_RECEDING_GA = GASettings(population=32, generations=16, cxpb=0.7, mutpb=0.9, gene_mutation=0.5,
                                 swap_mutation=1.0, shuffle_length=4, tournament=3, elite=2)


@dataclasses.dataclass
class GAResult:
    """The best plan ``(n_agents, H)``, its fitness, and the best fitness after each generation
    (``history[0]`` is the initial population's)."""

    plan: np.ndarray
    fitness: float
    history: list[float]
    evaluations: int


def cx_boats(ind1: list, ind2: list, n_agents: int, horizon: int) -> tuple[list, list]:
    """Swap whole boat plans (each boat with probability 1/2), then a two-point crossover inside one boat."""
    for i in range(n_agents):
        if random.random() < 0.5:
            lo, hi = i * horizon, (i + 1) * horizon
            ind1[lo:hi], ind2[lo:hi] = ind2[lo:hi], ind1[lo:hi]
    if horizon >= 2:
        i = random.randrange(n_agents)
        a, b = sorted(random.sample(range(horizon + 1), 2))
        lo, hi = i * horizon + a, i * horizon + b
        ind1[lo:hi], ind2[lo:hi] = ind2[lo:hi], ind1[lo:hi]
    return ind1, ind2


def mutate(ind: list, n_agents: int, horizon: int, settings: GASettings) -> tuple[list]:
    """Integer mutation of headings plus shuffles of short runs of one boat's headings (see the module
    docstring)."""
    size = n_agents * horizon
    tools.mutUniformInt(ind, low=0, up=7, indpb=min(1.0, settings.gene_mutation / size))
    if horizon >= 2:
        n_shuffles = _poisson(settings.swap_mutation)
        for _ in range(n_shuffles):
            length = random.randint(2, min(settings.shuffle_length, horizon))
            i = random.randrange(n_agents)
            lo = i * horizon + random.randrange(horizon - length + 1)
            run = ind[lo : lo + length]
            random.shuffle(run)
            ind[lo : lo + length] = run
    return (ind,)


def _poisson(mean: float) -> int:
    """A Poisson draw from Python's ``random`` (Knuth's method; the means here are small)."""
    limit, k, p = np.exp(-mean), 0, random.random()
    while p > limit:
        k += 1
        p *= random.random()
    return k


def _clone(ind: list) -> list:
    twin = creator.Plan(ind)
    if ind.fitness.valid:
        twin.fitness.values = ind.fitness.values
    return twin


def optimise(evaluate: Callable[[np.ndarray], np.ndarray], initial: np.ndarray, settings: GASettings,
             rng: np.random.Generator) -> GAResult:
    """Run the GA from the plans ``initial (P0, n_agents, H)`` (repeated or cut to ``settings.population``).

    ``evaluate(plans (P, n_agents, H)) -> (P,)`` fitness, higher is better.
    """
    random.seed(int(rng.integers(2**63)))
    initial = np.asarray(initial, dtype=np.int64)
    _, n_agents, horizon = initial.shape
    toolbox = base.Toolbox()
    toolbox.register("mate", cx_boats, n_agents=n_agents, horizon=horizon)
    toolbox.register("mutate", mutate, n_agents=n_agents, horizon=horizon, settings=settings)
    toolbox.register("select", tools.selTournament, tournsize=settings.tournament)
    toolbox.register("clone", _clone)  # DEAP's default deepcopy is most of the GA's own time

    def to_plans(individuals: list) -> np.ndarray:
        return np.asarray(individuals, dtype=np.int64).reshape(len(individuals), n_agents, horizon)

    def assess(individuals: list) -> int:
        todo = [ind for ind in individuals if not ind.fitness.valid]
        if todo:
            for ind, value in zip(todo, evaluate(to_plans(todo)), strict=True):
                ind.fitness.values = (float(value),)
        return len(todo)

    picks = [initial[k % len(initial)] for k in range(settings.population)]
    population = [creator.Plan(p.reshape(-1).tolist()) for p in picks]
    evaluations = assess(population)
    best = tools.selBest(population, 1)[0]
    history = [best.fitness.values[0]]
    n_children = settings.population - settings.elite
    for _ in range(settings.generations):
        elite = [toolbox.clone(ind) for ind in tools.selBest(population, settings.elite)]
        children = [toolbox.clone(ind) for ind in toolbox.select(population, n_children)]
        for k in range(1, len(children), 2):
            if random.random() < settings.cxpb:
                toolbox.mate(children[k - 1], children[k])
                del children[k - 1].fitness.values, children[k].fitness.values
        for child in children:
            if random.random() < settings.mutpb:
                toolbox.mutate(child)
                del child.fitness.values
        evaluations += assess(children)
        population = elite + children
        best = tools.selBest(population, 1)[0]
        history.append(best.fitness.values[0])
    return GAResult(plan=to_plans([best])[0], fitness=best.fitness.values[0], history=history,
                    evaluations=evaluations)
