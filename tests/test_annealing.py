"""The offline optimiser (``planners.annealing``, specs ``sa`` / ``saN``): its objective against slow twins
written from the definition, its incremental bookkeeping against a recomputation, and its plans in LakeEnv."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import env_settings
from common.lake.env import LakeEnv
from common.lake.gp import LEGACY_FACTOR, matern_matrix, posterior_variance_dense
from common.lake.maps import load_map
from evaluation.policies import check_spec, make_policy
from evaluation.scenarios import load_scenarios
from planners import annealing
from planners.annealing import AnnealSettings, PlanObjective, anneal
from planners.rollouts import random_safe_plans

SCENARIOS = load_scenarios(None)


def _mission(model: str, index: int = 0):
    settings = SCENARIOS.settings(model=model)
    scenario = SCENARIOS.scenarios[index]
    return settings, np.asarray(scenario.start, dtype=float), scenario


def _objective(settings) -> PlanObjective:
    return PlanObjective(load_map(settings.map), settings.model, settings.nu, settings.lengthscale, settings.noise,
                         settings.step_length)


def _env_positions(settings, start, plan) -> tuple[np.ndarray, LakeEnv]:
    """Every sample position ``(A * (T + 1), 2)`` (boat-major) by stepping a real LakeEnv, and the env."""
    env = LakeEnv(settings=settings)
    _, info = env.reset(seed=0, options={"start": start.astype(int).tolist()})
    trail = [info["positions"].copy()]
    for t in range(plan.shape[1]):
        _, _, _, _, info = env.step(plan[:, t])
        trail.append(info["positions"].copy())
    assert int(info["collisions"].sum()) == 0
    return np.stack(trail, axis=1).reshape(-1, 2), env


def _legacy_twin(nav, samples, settings) -> float:
    cells = np.argwhere(nav == 1).astype(float)
    k = matern_matrix(cells, samples, settings.nu, settings.lengthscale)
    d = np.sqrt(((cells[:, None] - samples[None]) ** 2).sum(-1))
    kernel_sum = np.where(d <= annealing.LEGACY_RADIUS * settings.lengthscale, k, 0.0).sum(axis=1)
    return float(np.maximum(0.0, 1.0 - LEGACY_FACTOR * kernel_sum).sum())


def _gp_twin(nav, samples, settings, table: bool = True) -> float:
    """Each water cell's variance from a dense solve over its nearest ``GP_NEAREST`` samples within
    ``GP_RADIUS`` lengthscales (ties: lower sample index), the kernel read linearly in squared distance from
    values at multiples of ``TABLE_STEP`` squared lengthscales (``table=False``: the exact kernel, Eq. 4's
    dense solve)."""
    radius = annealing.GP_RADIUS * settings.lengthscale
    step = annealing.TABLE_STEP * settings.lengthscale**2
    grid = np.arange(int((2 * radius) ** 2 / step) + 2) * step
    values = matern_matrix(np.zeros((1, 2)), np.stack([np.sqrt(grid), 0 * grid], 1), settings.nu,
                           settings.lengthscale)[0]
    total = 0.0
    for cell in np.argwhere(nav == 1).astype(float):
        d = np.sqrt(((samples - cell) ** 2).sum(-1))
        near = np.flatnonzero(d <= radius)
        near = near[np.lexsort((near, d[near]))][: annealing.GP_NEAREST]
        if not len(near):
            total += 1.0
        elif not table:
            total += posterior_variance_dense(cell[None], samples[near], settings.nu, settings.lengthscale,
                                              settings.noise)[0]
        else:
            x = samples[near]
            k_dd = np.interp(((x[:, None] - x[None]) ** 2).sum(-1), grid, values) + settings.noise * np.eye(len(x))
            k_xd = np.interp(((x - cell) ** 2).sum(-1), grid, values)
            total += max(0.0, 1.0 - k_xd @ np.linalg.solve(k_dd, k_xd))
    return total


def _plan(settings, start, seed: int) -> np.ndarray:
    nav = load_map(settings.map)
    return random_safe_plans(nav, start, 1, settings.max_steps, settings.step_length, np.random.default_rng(seed),
                             True)[0]


@pytest.mark.parametrize("model", ["legacy", "gp"])
def test_objective_matches_its_definition_and_the_env(model):
    settings, start, _ = _mission(model)
    objective = _objective(settings)
    nav = load_map(settings.map)
    for seed in (1, 2):
        plan = _plan(settings, start, seed)
        samples, env = _env_positions(settings, start, plan)
        np.testing.assert_array_equal(objective.positions(start, plan).reshape(-1, 2), samples)
        value = objective.value(start, plan)
        twin = _legacy_twin(nav, samples, settings) if model == "legacy" else _gp_twin(nav, samples, settings)
        assert value == pytest.approx(twin, abs=1e-8), (value, twin)
        # and as a proxy it is close to the env's exact metric
        exact = env.unwrapped.state.var[0].sum()
        assert abs(value - exact) / nav.size < (2e-5 if model == "legacy" else 1e-4), (value, exact)


def test_gp_twin_detects_a_narrower_local_gp():
    """Positive control of the gp twin's tolerance: a local GP over 6 samples instead of 12 differs by more."""
    settings, start, _ = _mission("gp")
    nav = load_map(settings.map)
    plan = _plan(settings, start, 1)
    samples, _ = _env_positions(settings, start, plan)
    value = _objective(settings).value(start, plan)
    saved = annealing.GP_NEAREST
    try:
        annealing.GP_NEAREST = 6
        narrow = _gp_twin(nav, samples, settings)
    finally:
        annealing.GP_NEAREST = saved
    assert abs(value - narrow) > 1e-2


@pytest.mark.parametrize("model", ["legacy", "gp"])
def test_chain_bookkeeping_matches_a_recomputation(model):
    """The incremental objective after thousands of accepted moves equals the objective recomputed from
    scratch for the plan it returns, and the plan stays collision-free."""
    settings, start, _ = _mission(model, 1)
    objective = _objective(settings)
    plan = _plan(settings, start, 3)
    before = objective.value(start, plan)
    t0 = objective.temperature(start, plan, seed=1)
    best_plan, best, _, stats = objective.chain(start, plan, 20_000, 0.3 * t0, 0.3 * t0 * 1e-3, seed=2)
    assert stats[:, 2].sum() > 1000  # moves were accepted (else nothing is tested)
    assert best < before
    assert best == pytest.approx(objective.value(start, best_plan), abs=1e-8)
    _env_positions(settings, start, best_plan)  # asserts 0 collisions in LakeEnv


def test_anneal_is_deterministic_per_seed():
    settings, start, _ = _mission("legacy", 2)
    objective = _objective(settings)
    seeds = [_plan(settings, start, 4)]
    budget = AnnealSettings(moves=5_000)
    a, _ = anneal(objective, start, seeds, budget, seed=11)
    b, _ = anneal(objective, start, seeds, budget, seed=11)
    c, _ = anneal(objective, start, seeds, budget, seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)  # positive control: the seed matters


def test_seed_plan_on_land_is_refused():
    settings, start, _ = _mission("legacy")
    objective = _objective(settings)
    plan = np.zeros((settings.n_agents, settings.max_steps), dtype=np.int64)  # all north: into the shore
    with pytest.raises(ValueError, match="onto land"):
        objective.chain(start, plan, 10, 1.0, 1.0, seed=0)


@pytest.mark.parametrize("model", ["legacy", "gp"])
def test_sa_policy_beats_its_lawnmower_seed_in_the_env(model):
    """``sa1`` played through LakeEnv: no collision, and less uncertainty than the lawnmower it starts from."""
    settings = env_settings(SCENARIOS.settings(model=model), track_rmse=False)
    scenario = SCENARIOS.scenarios[3]
    results = {}
    for spec in ("lawnmower", "sa1"):
        policy = make_policy(spec, settings)
        env = LakeEnv(settings=settings)
        obs, info = env.reset(seed=0, options={"start": scenario.start})
        policy.reset(env, np.random.default_rng(5))
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy.act(env, obs))
            done = terminated or truncated
        assert int(info["collisions"].sum()) == 0
        results[spec] = info["mean_uncertainty"]
        if spec == "sa1":
            assert policy.report()["uncertainty"] == pytest.approx(info["mean_uncertainty"], abs=1e-12)
    assert results["sa1"] < (0.9 if model == "legacy" else 0.97) * results["lawnmower"], results


def test_annealer_specs():
    for spec in ("sa", "sa1", "sa60", "lawnmower"):
        check_spec(spec)
    for spec in ("sa0", "sax", "sa-5", "lawn"):
        with pytest.raises(ValueError, match="unknown policy"):
            check_spec(spec)
    assert make_policy("sa", SCENARIOS.settings()).name == "sa"
    assert make_policy("sa60", SCENARIOS.settings()).anneal.starts == 3
