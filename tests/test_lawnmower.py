"""The lawnmower baseline (``planners.lawnmower``) and the exact plan scorer ``PlanEvaluator.uncertainty``."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import EnvSettings
from common.lake.env import LakeEnv
from common.lake.fleet import safe_headings
from common.lake.maps import BUILTIN_MAPS, load_map
from evaluation.scenarios import load_scenarios
from planners.baselines import RandomSafeSearch
from planners.lawnmower import LAWNMOWER_VARIANTS, Lawnmower, lawnmower_plan
from planners.rollouts import PlanEvaluator, follow, move, random_safe_plans

AXIS_HEADINGS = {0, 2, 4, 6}


def unsafe_moves(nav: np.ndarray, start: np.ndarray, plans: np.ndarray) -> int:
    """How many moves of ``plans (P, n_agents, T)`` from ``start`` would leave the water (the env's rule,
    ``safe_headings``); a blocked boat stays put."""
    n_plans, n_agents, horizon = plans.shape
    pos = np.repeat(np.asarray(start, dtype=np.float64)[None], n_plans, axis=0).reshape(-1, 2)
    flat = plans.reshape(-1, horizon)
    rows = np.arange(len(pos))
    bad = 0
    for t in range(horizon):
        ok = safe_headings(nav, pos, 1.0)[rows, flat[:, t]]
        bad += int((~ok).sum())
        pos[ok] = move(pos[ok], flat[ok, t], 1.0)
    return bad


def replay(settings: EnvSettings, start: np.ndarray, plan: np.ndarray, seed: int = 0) -> dict:
    """The final info of ``LakeEnv`` stepping ``plan (n_agents, T)`` from ``start`` (until it ends)."""
    env = LakeEnv(settings=settings)
    _, info = env.reset(seed=seed, options={"start": np.asarray(start).tolist(), "ground_truth_seed": seed})
    for t in range(plan.shape[1]):
        _, _, terminated, truncated, info = env.step(plan[:, t])
        if terminated or truncated:
            break
    return info


def random_starts(nav: np.ndarray, n_agents: int, rng: np.random.Generator) -> np.ndarray:
    water = np.argwhere(nav == 1)
    return water[rng.choice(len(water), size=n_agents, replace=False)]


@pytest.mark.parametrize("map_name", list(BUILTIN_MAPS))
def test_plans_are_collision_free_on_every_shipped_map(map_name):
    nav = load_map(map_name)
    rng = np.random.default_rng(7)
    replayed = 0
    for n_agents in (1, 2, 4, 6):
        settings = EnvSettings(map=map_name, n_agents=n_agents, model="legacy", track_rmse=False)
        for _ in range(2):
            start = random_starts(nav, n_agents, rng)
            plans = np.stack([lawnmower_plan(nav, start, settings.max_steps, axis=a, spacing=s, offset=o)
                              for a, s, o in LAWNMOWER_VARIANTS])
            assert plans.shape == (len(LAWNMOWER_VARIANTS), n_agents, settings.max_steps)
            assert plans.dtype == np.int64
            assert set(np.unique(plans)) <= AXIS_HEADINGS
            assert unsafe_moves(nav, start, plans) == 0
            # the plans differ (a variant is not a copy of another), and boats do move
            assert len({p.tobytes() for p in plans}) > 1
            # one variant per start set through the real env: no collision, every boat where the plan says
            k = replayed % len(LAWNMOWER_VARIANTS)
            info = replay(settings, start, plans[k])
            assert info["step"] == settings.max_steps
            assert info["collisions"].sum() == 0
            np.testing.assert_array_equal(info["positions"], follow(nav, start, plans[k], 1.0))
            np.testing.assert_array_equal(info["positions"], np.round(info["positions"]))  # on integer cells
            replayed += 1
    # positive control: a plan sending a boat north from the northernmost water cell is caught by both checks
    top = np.argwhere(nav == 1)[0]
    bad = np.zeros((1, 1, 3), dtype=np.int64)
    assert unsafe_moves(nav, top[None], bad) == 3
    settings = EnvSettings(map=map_name, n_agents=1, model="legacy", track_rmse=False)
    assert replay(settings, top[None], bad[0])["collisions"].sum() == 3


def test_small_lakes_pad_the_budget_and_an_isolated_boat_stays_in_its_cell(tmp_path):
    grid = np.zeros((9, 10), dtype=np.uint8)
    grid[1:8, 1:9] = 1
    grid[3:5, 4:6] = 0  # an island
    grid[8, 9] = 1  # a cell touching the lake only at a corner: no water 4-neighbour
    path = tmp_path / "small.npy"
    np.save(path, grid)
    nav = load_map(str(path))
    start = np.array([[1, 1], [7, 8], [8, 9]])
    settings = EnvSettings(map=str(path), n_agents=3, model="gp", distance_budget=150, track_rmse=False)
    for axis, spacing, offset in LAWNMOWER_VARIANTS:
        plan = lawnmower_plan(nav, start, settings.max_steps, axis=axis, spacing=spacing, offset=offset)
        assert plan.shape == (3, settings.max_steps)
        assert set(np.unique(plan[:2])) <= AXIS_HEADINGS
        assert set(np.unique(plan[2])) == {3, 7}  # the isolated boat hovers (SE, NW)
        info = replay(settings, start, plan)
        assert info["step"] == settings.max_steps and info["collisions"].sum() == 0
        np.testing.assert_array_equal(np.floor(info["positions"][2]), [8, 9])
        # the two free boats sweep every water cell of the lake within the 151 steps
        assert visited(settings, start, plan) == {tuple(c) for c in np.argwhere(nav == 1)}
    # positive control for the coverage check: a 10-step plan does not see the whole lake
    short = lawnmower_plan(nav, start, 10, axis=0, spacing=2, offset=0)
    assert short.shape == (3, 10)
    assert len(visited(settings, start, short)) < int(nav.sum())


def visited(settings: EnvSettings, start: np.ndarray, plan: np.ndarray) -> set[tuple[int, int]]:
    """The cells the boats of a ``LakeEnv`` occupy while it plays ``plan``."""
    env = LakeEnv(settings=settings)
    env.reset(seed=0, options={"start": start.tolist()})
    seen = {tuple(int(x) for x in c) for c in env.cells}
    for t in range(plan.shape[1]):
        env.step(plan[:, t])
        seen |= {tuple(int(x) for x in c) for c in env.cells}
    return seen


def test_bad_inputs_are_refused():
    nav = load_map("ypacarai_58x38")
    water = np.argwhere(nav == 1)[:2]
    assert lawnmower_plan(nav, water, 5, axis=1, spacing=2, offset=0).shape == (2, 5)  # control
    with pytest.raises(ValueError, match="axis"):
        lawnmower_plan(nav, water, 5, axis=2, spacing=2, offset=0)
    with pytest.raises(ValueError, match="start"):
        lawnmower_plan(nav, np.array([[0, 0], [1, 1]]), 5, axis=0, spacing=2, offset=0)
    with pytest.raises(ValueError, match="step_length"):
        Lawnmower(EnvSettings(step_length=0.5))


@pytest.mark.parametrize("model", ["gp", "legacy"])
def test_uncertainty_equals_the_env_after_each_plan(model):
    settings = EnvSettings(n_agents=3, model=model, distance_budget=40, track_rmse=False)
    rng = np.random.default_rng(3)
    env = LakeEnv(settings=settings)
    env.reset(seed=5, options={"start": [[30, 20], [20, 10], [40, 25]]})
    for _ in range(4):  # from a mid-episode state
        env.step(random_safe_plans(env.state.nav, env.positions, 1, 1, 1.0, rng, False)[0, :, 0])
    left = settings.max_steps - env.steps
    plans = random_safe_plans(env.state.nav, env.positions, 6, left, 1.0, rng, np.arange(6) % 2 == 0)
    crash = np.zeros((1, 3, left), dtype=np.int64)  # everybody north, into the shore, again and again
    # boat 1 north until it hits the shore twice, then back south the way it came: 2 collisions, played out
    pos, k = env.positions[1], 0
    while safe_headings(env.state.nav, pos, 1.0)[0]:
        pos, k = move(pos, 0, 1.0), k + 1
    assert k + 2 <= left
    bump = plans[:1].copy()
    bump[0, 1] = np.r_[np.zeros(k + 2, dtype=np.int64), np.full(left - k - 2, 4)]
    plans = np.concatenate([plans, crash, bump])
    evaluator = PlanEvaluator(settings, capacity=3, kernel_cutoff=None)  # 8 plans: chunks of 3, 3, 2
    got = evaluator.uncertainty(env, plans)
    assert got.shape == (8,) and got.dtype == np.float64
    oracle, collisions, ended = [], [], []
    for plan in plans:
        copy = env.clone()
        info = {}
        for t in range(left):
            _, _, terminated, truncated, info = copy.step(plan[:, t])
            if terminated or truncated:
                break
        oracle.append(info["mean_uncertainty"])
        collisions.append(int(info["collisions"].sum()))
        ended.append(bool(terminated))
    np.testing.assert_allclose(got, oracle, rtol=0, atol=1e-12)
    assert collisions[:6] == [0] * 6  # the random safe plans never collide ...
    assert collisions[6] > settings.max_collisions and ended[6]  # ... the crash plan does, and ends the episode
    assert collisions[7] == 2 and not ended[7]  # the bump plan collides and is played to its end
    assert len(set(np.round(oracle, 9))) == len(oracle)  # the scores tell the plans apart
    # a shorter horizon scores the map after those steps; the live env is untouched
    before = env.uncertainty.copy()
    short = evaluator.uncertainty(env, plans[:2, :, :5])
    copy = env.clone()
    for t in range(5):
        _, _, _, _, info = copy.step(plans[0, :, t])
    assert abs(short[0] - info["mean_uncertainty"]) <= 1e-12
    np.testing.assert_array_equal(env.uncertainty, before)
    assert not np.array_equal(copy.uncertainty, before)  # control: stepping does change the map
    with pytest.raises(ValueError, match="left"):
        evaluator.uncertainty(env, np.zeros((1, 3, left + 1), dtype=np.int64))


@pytest.mark.parametrize("model", ["legacy", "gp"])
def test_the_policy_plays_the_variant_with_the_lowest_exact_uncertainty(model):
    scenarios = load_scenarios(None)
    settings = scenarios.settings(model=model, track_rmse=False)
    scenario = scenarios.scenarios[0]
    options = {"start": [list(c) for c in scenario.start], "ground_truth_seed": scenario.ground_truth_seed}
    env = LakeEnv(settings=settings)
    obs, info = env.reset(seed=1, options=options)
    policy = Lawnmower(settings)
    policy.reset(env, np.random.default_rng(0))
    report = policy.report()
    start = np.array(scenario.start)
    exact = []
    for axis, spacing, offset in LAWNMOWER_VARIANTS:
        plan = lawnmower_plan(env.state.nav, start, settings.max_steps, axis=axis, spacing=spacing, offset=offset)
        final = replay(settings, start, plan, seed=scenario.ground_truth_seed)
        assert final["collisions"].sum() == 0
        exact.append(final["mean_uncertainty"])
    np.testing.assert_allclose([v["uncertainty"] for v in report["variants"]], exact, rtol=0, atol=1e-12)
    assert max(exact) - min(exact) > 1e-4  # the choice matters
    best = int(np.argmin(exact))
    assert tuple(report["variant"].values()) == LAWNMOWER_VARIANTS[best]
    while True:
        obs, _, terminated, truncated, info = env.step(policy.act(env, obs))
        if terminated or truncated:
            break
    assert info["collisions"].sum() == 0
    assert abs(info["mean_uncertainty"] - min(exact)) <= 1e-12
    again = Lawnmower(settings)
    env.reset(seed=2, options=options)
    again.reset(env, np.random.default_rng(99))
    np.testing.assert_array_equal(again.plan, policy.plan)  # deterministic


def play(policy, settings: EnvSettings, scenario, seed: int) -> float:
    env = LakeEnv(settings=settings)
    obs, info = env.reset(seed=seed, options={"start": [list(c) for c in scenario.start],
                                              "ground_truth_seed": scenario.ground_truth_seed})
    policy.reset(env, np.random.default_rng(seed))
    while True:
        obs, _, terminated, truncated, info = env.step(policy.act(env, obs))
        if terminated or truncated:
            return info["mean_uncertainty"]


def test_lawnmower_leaves_less_uncertainty_than_random_safe_search():
    scenarios = load_scenarios(None)
    settings = scenarios.settings(model="legacy", track_rmse=False)
    lawnmower = Lawnmower(settings)
    for k, scenario in enumerate(scenarios.scenarios[:3]):
        mine = play(lawnmower, settings, scenario, k)
        rss = play(RandomSafeSearch(), settings, scenario, k)
        assert mine < rss, (k, mine, rss)
