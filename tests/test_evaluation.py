"""Evaluation: scenario files, the baseline policies, the planners' rollouts on copies, the harness."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json

import numpy as np
import pytest

from common.lake.env import LakeEnv
from common.policy_file import load_policy
from evaluation import harness, tables
from evaluation.policies import make_policy
from evaluation.scenarios import DEFAULT_SCENARIOS, default_scenarios, load_scenarios, parse_scenarios
from planners.baselines import Greedy, OfflineGA, RandomSafeSearch, RandomWandering, RecedingHorizon
from planners.genetic import GASettings, optimise
from planners.rollouts import (
    DEATH_PENALTY,
    PlanEvaluator,
    copy_lake_state,
    follow,
    random_safe_plan,
    random_safe_plans,
    safe_mask,
)

TINY_GA = GASettings(population=12, generations=6, elite=1)


def lake_with_island(height: int = 14, width: int = 12) -> np.ndarray:
    grid = np.zeros((height, width), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    grid[5:8, 4:7] = 0  # an island, so that straight lines hit land inside the lake too
    return grid


@pytest.fixture
def small_file(tmp_path):
    """A scenario file on a 14x12 lake with an island, 3 boats, 25-step missions."""
    map_path = tmp_path / "island.npy"
    np.save(map_path, lake_with_island())
    raw = {"map": str(map_path), "model": "gp", "n_agents": 3, "env": {"distance_budget": 24.0},
           "scenarios": [{"start": [[2, 2], [11, 9], [3, 9]], "ground_truth_seed": 3},
                         {"start": [[10, 2], [2, 5], [9, 8]], "ground_truth_seed": 11}]}
    path = tmp_path / "small.json"
    path.write_text(json.dumps(raw))
    return path


def mission_env(scenario_file, index: int = 0, model: str | None = None, **extra) -> LakeEnv:
    settings = dataclasses.replace(scenario_file.settings(model=model), **extra)
    env = LakeEnv(**dataclasses.asdict(settings))
    env.reset(options=scenario_file.scenarios[index].reset_options())
    return env


def play(env: LakeEnv, policy, seed: int = 0) -> tuple[float, dict]:
    policy.reset(env, np.random.default_rng(seed))
    obs, total = None, 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy.act(env, obs))
        total += reward
        if terminated or truncated:
            return total, info


def env_state(env: LakeEnv) -> dict[str, np.ndarray]:
    lakes = env.state
    names = ("pos", "moves", "collisions", "var", "gp_L", "gp_W", "gp_pos", "gp_m", "steps", "done")
    return {name: getattr(lakes, name).copy() for name in names}


# ----------------------------------------------------------------------------------------------------------
# scenario files


def test_default_scenarios_ship_ten_valid_missions():
    scenarios = load_scenarios()
    assert DEFAULT_SCENARIOS.is_file() and len(scenarios.scenarios) == 10
    assert scenarios.map == "ypacarai_58x38" and scenarios.n_agents == 4
    assert json.loads(DEFAULT_SCENARIOS.read_text())["scenarios"] == default_scenarios()["scenarios"]
    assert len({s.ground_truth_seed for s in scenarios.scenarios}) == 10


@pytest.mark.parametrize("change, message", [
    (lambda raw: raw["scenarios"][1].__setitem__("start", [[0, 0], [11, 9], [3, 9]]),
     r"scenarios\[1\]\.start\[0\]: cell \[0, 0\] is on land"),
    (lambda raw: raw["scenarios"][1].__setitem__("start", [[2, 2], [11, 9]]),
     r"scenarios\[1\]\.start: expected 3"),
    (lambda raw: raw["scenarios"][0].__setitem__("start", [[2, 2], [2, 2], [3, 9]]),
     r"scenarios\[0\]\.start\[1\]: .* taken"),
    (lambda raw: raw["scenarios"][1].__setitem__("start", [[2, 2], [11, 9], [3, 99]]),
     r"scenarios\[1\]\.start\[2\]: .* off the"),
    (lambda raw: raw["scenarios"][1].pop("ground_truth_seed"), r"scenarios\[1\]\.ground_truth_seed: missing"),
    (lambda raw: raw["scenarios"][0].__setitem__("ground_truth_seed", -4),
     r"scenarios\[0\]\.ground_truth_seed: must be an integer >= 0"),
    (lambda raw: raw["scenarios"][1].__setitem__("colour", "red"), r"scenarios\[1\]\.colour: unknown field"),
    (lambda raw: raw["env"].__setitem__("lengthscale", -1), r"env\.lengthscale"),
    (lambda raw: raw["env"].__setitem__("wind", 3), r"env\.wind: unknown"),
    (lambda raw: raw.__setitem__("model", "exact"), r"model: must be one of"),
    (lambda raw: raw.__setitem__("scenarios", []), r"scenarios: expected a non-empty list"),
])
def test_bad_scenario_files_are_refused_naming_index_and_field(small_file, change, message):
    raw = json.loads(small_file.read_text())
    change(raw)
    with pytest.raises(ValueError, match=message):
        parse_scenarios(raw)


def test_unreadable_scenario_file_is_refused(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scenarios(bad)


# ----------------------------------------------------------------------------------------------------------
# baselines


@pytest.mark.parametrize("policy_class", [RandomSafeSearch, RandomWandering])
def test_random_baselines_never_collide_when_a_safe_heading_exists(small_file, policy_class):
    scenarios = load_scenarios(small_file)
    for index in range(2):
        env = mission_env(scenarios, index, model="legacy", distance_budget=100.0)
        policy = policy_class()
        policy.reset(env, np.random.default_rng(index))
        while not env.done:
            safe = env.safe_headings()
            headings = policy.act(env, None)
            assert all(safe[i, h] for i, h in enumerate(headings) if safe[i].any())
            *_, info = env.step(headings)
        assert info["collisions"].sum() == 0


def test_random_wandering_goes_straight_until_land(small_file):
    env = mission_env(load_scenarios(small_file), model="legacy")
    policy = RandomWandering()
    policy.reset(env, np.random.default_rng(0))
    previous = None
    while not env.done:
        safe = env.safe_headings()
        headings = policy.act(env, None)
        if previous is not None:
            for i in range(len(headings)):
                if safe[i, previous[i]]:
                    assert headings[i] == previous[i]
                else:
                    assert headings[i] != previous[i]
        previous = headings
        env.step(headings)


def test_random_plans_are_safe_and_wander_straight(small_file):
    env = mission_env(load_scenarios(small_file))
    nav, start = env.state.nav, env.positions
    wander = np.array([True, False, True, True])
    plans = random_safe_plans(nav, start, 4, 25, 1.0, np.random.default_rng(3), wander)
    assert plans.shape == (4, 3, 25)
    for plan, wanders in zip(plans, wander, strict=True):
        pos = start.copy()
        for t in range(plan.shape[1]):
            safe = safe_mask(nav, pos, 1.0)
            assert safe[np.arange(3), plan[:, t]].all()
            if wanders and t:
                straight = safe[np.arange(3), plan[:, t - 1]]
                assert np.array_equal(plan[straight, t], plan[straight, t - 1])
            pos = follow(nav, pos, plan[:, t : t + 1], 1.0)
    fitness = PlanEvaluator(env.settings, capacity=4).fitness(env, plans)
    assert (fitness > DEATH_PENALTY).all()
    with pytest.raises(ValueError, match="25 left"):
        PlanEvaluator(env.settings, capacity=4).fitness(env, np.zeros((1, 3, 26), dtype=np.int64))


def test_kinematic_safe_mask_matches_the_env(small_file):
    env = mission_env(load_scenarios(small_file))
    rng = np.random.default_rng(1)
    for _ in range(15):
        assert np.array_equal(safe_mask(env.state.nav, env.positions, 1.0), env.safe_headings())
        env.step(rng.integers(0, 8, size=3))


# ----------------------------------------------------------------------------------------------------------
# rollouts on copies


def test_copied_batch_lakes_step_like_clones_mid_episode(small_file):
    scenarios = load_scenarios(small_file)
    env = mission_env(scenarios)
    rng = np.random.default_rng(2)
    for _ in range(6):
        env.step(rng.integers(0, 8, size=3))
    plans = np.stack([random_safe_plan(env.state.nav, env.positions, 12, 1.0, rng, wander=k % 2 == 0)
                      for k in range(4)])
    plans[3, 0, :] = 6  # boat 0 heads west for 12 steps on a 12-wide map: a colliding plan
    evaluator = PlanEvaluator(env.settings, capacity=4, kernel_cutoff=None)  # exact: bit-identical rollouts
    fitness = evaluator.fitness(env, plans)
    fast = PlanEvaluator(env.settings, capacity=4).fitness(env, plans)  # the planners' default cutoff
    np.testing.assert_allclose(fast, fitness, atol=1e-8)
    for k, plan in enumerate(plans):
        clone, total, collided = env.clone(), 0.0, False
        for t in range(plan.shape[1]):
            _, reward, _, _, info = clone.step(plan[:, t])
            total += reward
            collided = bool(info["collisions"].sum() > env.state.collisions.sum())
            if collided:
                break
        if collided:
            assert fitness[k] == DEATH_PENALTY
        else:
            assert fitness[k] == pytest.approx(total, abs=1e-12)
            np.testing.assert_array_equal(evaluator.batch.state.var[k], clone.state.var[0])
    assert fitness[3] == DEATH_PENALTY
    # a second, partial copy: every lake starts from the env again
    again = evaluator.fitness(env, plans[:2])
    np.testing.assert_array_equal(again, fitness[:2])


def test_copy_lake_state_refuses_a_different_fleet(small_file):
    scenarios = load_scenarios(small_file)
    env = mission_env(scenarios)
    other = PlanEvaluator(dataclasses.replace(env.settings, n_agents=2), capacity=2)
    with pytest.raises(ValueError, match="different"):
        copy_lake_state(env, other.batch)


def test_ga_improves_fitness_and_beats_random_safe_search(small_file):
    scenarios = load_scenarios(small_file)
    ga_returns, rss_returns = [], []
    for index in range(2):
        env = mission_env(scenarios, index)
        policy = OfflineGA(env.settings, GASettings(population=16, generations=12, elite=1))
        ga_return, info = play(env, policy, seed=index)
        history = policy.result.history
        assert all(b >= a for a, b in zip(history, history[1:], strict=False))  # elitism: never worse
        assert history[-1] > history[0]
        assert ga_return == pytest.approx(policy.result.fitness, abs=1e-7)  # the plan plays as evaluated
        assert info["collisions"].sum() == 0
        ga_returns.append(ga_return)
        rss_returns.append(play(mission_env(scenarios, index), RandomSafeSearch(), seed=index)[0])
    assert np.mean(ga_returns) > np.mean(rss_returns)


def test_ga_is_reproducible_from_its_generator():
    def evaluate(plans):
        return (plans == 2).sum(axis=(1, 2)).astype(float)  # count of "east" headings

    initial = np.zeros((6, 2, 10), dtype=np.int64)
    first = optimise(evaluate, initial, TINY_GA, np.random.default_rng(5))
    second = optimise(evaluate, initial, TINY_GA, np.random.default_rng(5))
    assert first.history == second.history and np.array_equal(first.plan, second.plan)
    assert first.history[-1] > first.history[0]


def test_receding_horizon_plans_on_copies_only(small_file):
    env = mission_env(load_scenarios(small_file))
    twin = env.clone()
    policy = RecedingHorizon(env.settings, horizon=4, ga=TINY_GA)
    policy.reset(env, np.random.default_rng(0))
    for _ in range(5):
        before = env_state(env)
        headings = policy.act(env, None)
        after = env_state(env)
        for name in before:
            np.testing.assert_array_equal(before[name], after[name], err_msg=name)
        assert env.safe_headings()[np.arange(3), headings].all()
        _, r1, *_ = env.step(headings)
        _, r2, *_ = twin.step(headings)  # the live episode is the one an untouched twin would have had
        assert r1 == r2
    np.testing.assert_array_equal(env.state.var, twin.state.var)
    assert policy.evaluations > 0


def test_greedy_takes_the_argmax_heading(small_file):
    settings = dataclasses.replace(load_scenarios(small_file).settings(), n_agents=2, distance_weight=0.0)
    env = LakeEnv(**dataclasses.asdict(settings))
    # two boats side by side after a few moves, so that boat 1's best heading depends on boat 0's choice
    env.reset(options={"start": [[2, 2], [2, 3]], "ground_truth_seed": 0})
    for headings in ([3, 3], [2, 4], [4, 2]):
        env.step(np.array(headings))
    policy = Greedy()
    policy.reset(env, np.random.default_rng(0))
    chosen = policy.act(env, None)
    safe = env.safe_headings()

    def alone(h0: int) -> float:  # boat 0's own reduction: its reward times the normaliser (no crowding term)
        *_, info = env.clone().step(np.array([h0, np.flatnonzero(safe[1])[0]]))
        return info["rewards"][0] * env.normaliser

    def fleet(h1: int) -> float:  # the fleet's reduction with boat 0's choice fixed
        clone = env.clone()
        clone.step(np.array([chosen[0], h1]))
        return env.uncertainty.sum() - clone.uncertainty.sum()

    gains0 = {h: alone(h) for h in np.flatnonzero(safe[0])}
    gains1 = {h: fleet(h) for h in np.flatnonzero(safe[1])}
    assert chosen[0] == max(gains0, key=gains0.get)
    assert chosen[1] == max(gains1, key=gains1.get)
    assert len(set(np.round(list(gains1.values()), 9))) > 1  # a real choice, not a tie


def test_make_policy_refuses_unknown_specs(small_file):
    settings = load_scenarios(small_file).settings()
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("astar", settings)
    with pytest.raises(ValueError, match="drl:"):
        make_policy("drl:/nonexistent/checkpoint.pt", settings)


@pytest.mark.parametrize("kind", ["checkpoint", "policy"])
def test_drl_policy_acts_greedily_over_the_safe_headings(small_file, tmp_path, kind):
    import torch

    from common.config import LearnerConfig, NetworkConfig
    from learner import checkpoint
    from learner.update import DQNLearner

    env = mission_env(load_scenarios(small_file))
    obs_shape = tuple(env.observation_space.shape[1:])
    learner = DQNLearner(NetworkConfig(kind="ego", hidden=16), LearnerConfig(), obs_shape, seed=0)
    save = checkpoint.save_checkpoint if kind == "checkpoint" else checkpoint.save_policy
    path = save(tmp_path / "checkpoint_000000001.pt", learner)
    policy = make_policy(f"drl:{path}", env.settings)
    policy.reset(env, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    unsafe_preferred = 0
    for _ in range(25):
        obs = env.state.observations(env._index)[0]
        with torch.no_grad():
            learner.online.set_noise(False)
            q = learner.online(torch.from_numpy(obs)).numpy().astype(np.float16 if kind == "policy" else np.float32)
        safe = env.safe_headings()
        expected = np.array([max(np.flatnonzero(s), key=lambda h, row=row: row[h])
                             for s, row in zip(safe, q, strict=True)])
        chosen = policy.act(env, obs)
        if kind == "checkpoint":  # the float16 policy file may break near-ties differently; both are safe
            np.testing.assert_array_equal(chosen, expected)
        assert safe[np.arange(len(chosen)), chosen].all()
        unsafe_preferred += int((~safe[np.arange(len(chosen)), q.argmax(axis=1)]).sum())
        env.step(np.array([rng.choice(np.flatnonzero(s)) for s in safe]))
    assert unsafe_preferred > 0  # the mask mattered: the raw argmax would have driven onto land


@pytest.mark.parametrize("kind", ["checkpoint", "policy"])
def test_a_file_older_than_a_network_setting_loads_as_the_code_then_built_it(small_file, tmp_path, kind):
    """A file saved before ``noise_in``, ``quantiles`` and ``mask_unsafe`` existed means noise in every layer,
    an expected-value head and no mask, whatever today's defaults are: its network is rebuilt so, and gives
    the saved network's Q-values."""
    import torch

    from common.config import LearnerConfig, NetworkConfig
    from common.network import build_network
    from learner import checkpoint
    from learner.update import DQNLearner

    env = mission_env(load_scenarios(small_file))
    obs_shape = tuple(env.observation_space.shape[1:])
    then = NetworkConfig(kind="ego", hidden=16, noise_in="all", quantiles=0, mask_unsafe=False)
    learner = DQNLearner(then, LearnerConfig(average_horizon=0), obs_shape, seed=0)
    save = checkpoint.save_checkpoint if kind == "checkpoint" else checkpoint.save_policy
    path = save(tmp_path / "checkpoint_000000001.pt", learner)
    contents = torch.load(path, weights_only=True)
    saved = contents["learner"]["network_config"] if kind == "checkpoint" else contents["network_config"]
    for key in ("noise_in", "quantiles", "mask_unsafe"):
        del saved[key]
    torch.save(contents, path)

    policy = make_policy(f"drl:{path}", env.settings)
    # rebuilt with noise in every layer (the same learned tensors, sigmas included) and without the mask
    assert (set(policy.network.state_dict()), policy.mask_unsafe) == (set(learner.online.state_dict()), False)
    obs = torch.from_numpy(env.state.observations(env._index)[0])
    with torch.no_grad():
        learner.online.set_noise(False)
        expected = learner.online(obs).numpy()
        got = policy.network(obs).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-2, atol=1e-3)  # float16 weights in a policy file
    if kind == "checkpoint":
        restored = DQNLearner.from_state(contents["learner"])
        assert restored.network_config == then
    # the filled-in value matters: these weights do not fit a network with noise in the output layers only
    other = build_network(NetworkConfig(kind="ego", hidden=16, noise_in="output"), obs_shape)
    with pytest.raises(RuntimeError):
        other.load_state_dict(load_policy(path)["weights"])


def test_drl_policy_refuses_a_damaged_file_with_one_line(small_file, tmp_path):
    from common.config import LearnerConfig, NetworkConfig
    from learner import checkpoint
    from learner.update import DQNLearner

    settings = load_scenarios(small_file).settings()
    learner = DQNLearner(NetworkConfig(kind="ego", hidden=16), LearnerConfig(), (4, 14, 12), seed=0)
    path = checkpoint.save_policy(tmp_path / "policy.pt", learner)
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(ValueError, match="cannot read it"):
        make_policy(f"drl:{path}", settings)


# ----------------------------------------------------------------------------------------------------------
# the harness


def evaluate(small_file, out, policies="rss,rw,greedy,ga,rh3", workers=1, model=None):
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    argv = ["--policies", policies, "--scenarios", str(small_file), "--out", str(out),
            "--workers", str(workers), "--ga-population", "8", "--ga-generations", "3",
            "--rh-population", "6", "--rh-generations", "2", "--quiet"]
    if model:
        argv += ["--model", model]
    assert harness.run(parser.parse_args(argv)) == 0


def read_csv(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_harness_writes_steps_summary_and_figures_that_agree(small_file, tmp_path):
    out = tmp_path / "run"
    evaluate(small_file, out, model="legacy")
    steps = read_csv(out / "steps.csv")
    assert list(steps[0]) == list(tables.STEP_COLUMNS) == ["policy", "mission", "step", "cumulative_reward",
                                                            "uncertainty", "distance", "collisions", "rmse"]
    paths = read_csv(out / "paths.csv")
    assert list(paths[0]) == ["policy", "mission", "step", "boat", "row", "col"]
    assert len(paths) == 3 * len(steps)  # 3 boats at every step
    summary = {row["policy"]: row for row in read_csv(out / "summary.csv")}
    required = ["policy", "aer_mean", "aer_std", "uncertainty_mean", "uncertainty_std", "distance_mean",
                "distance_std", "rmse_mean", "rmse_std", "collisions_mean", "seconds_mean"]
    assert list(next(iter(summary.values())))[:11] == required
    assert list(summary) == ["rss", "rw", "greedy", "ga", "rh3"]
    for policy, row in summary.items():
        runs = {}
        for step in steps:
            if step["policy"] == policy:
                runs.setdefault(step["mission"], []).append(step)
        assert sorted(runs) == ["0", "1"]
        finals = [rows[-1] for rows in runs.values()]
        assert all(int(r["step"]) == 25 for r in finals) and all(len(rows) == 26 for rows in runs.values())
        for column, metric in (("cumulative_reward", "aer"), ("uncertainty", "uncertainty"), ("rmse", "rmse"),
                               ("collisions", "collisions")):
            values = [float(r[column]) for r in finals]
            assert float(row[f"{metric}_mean"]) == pytest.approx(np.mean(values), abs=1e-12)
            assert float(row[f"{metric}_std"]) == pytest.approx(np.std(values, ddof=1), abs=1e-12)
        distances = [np.mean([float(r["distance"]) for r in rows[1:]]) for rows in runs.values()]
        assert float(row["distance_mean"]) == pytest.approx(np.mean(distances), abs=1e-12)
        assert float(row["seconds_mean"]) > 0
    assert "| greedy |" in (out / "summary.md").read_text()
    for figure in ("paths.png", "curves.png"):
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image
    from matplotlib import colormaps

    pixels = (matplotlib.image.imread(out / "paths.png")[..., :3] * 255).round().reshape(-1, 3)
    for end in (0.0, 1.0):  # the uncertainty's colours (under the paths, and the colour bar's ends)
        colour = np.array(colormaps["viridis"](end)[:3]) * 255
        assert (np.abs(pixels - colour).max(axis=1) <= 3).sum() > 50, end
    missions = json.loads((out / "missions.json").read_text())
    assert len(missions) == 10 and {m["policy"] for m in missions} == set(summary)


def test_harness_is_deterministic_across_runs_and_workers(small_file, tmp_path):
    evaluate(small_file, tmp_path / "a", policies="rss,rw,ga,rh2")
    evaluate(small_file, tmp_path / "b", policies="rss,rw,ga,rh2", workers=2)
    for name in ("steps.csv", "paths.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    a = read_csv(tmp_path / "a" / "summary.csv")
    b = read_csv(tmp_path / "b" / "summary.csv")
    for row_a, row_b in zip(a, b, strict=True):
        for key in ("aer_mean", "uncertainty_mean", "rmse_mean", "distance_mean"):
            assert row_a[key] == row_b[key]


def test_the_in_process_evaluation_plays_every_policy_on_one_thread(small_file, tmp_path, monkeypatch):
    """``--workers 1`` (the default) plays in this process: a network and a planner act with torch and the
    BLAS pools on one thread, as in a worker process, and this process's thread count is back after."""
    import torch
    from threadpoolctl import threadpool_info

    from common.config import LearnerConfig, NetworkConfig
    from evaluation.policies import NetworkPolicy
    from learner import checkpoint
    from learner.update import DQNLearner

    shape = tuple(mission_env(load_scenarios(small_file)).observation_space.shape[1:])
    network = checkpoint.save_policy(tmp_path / "net.pt", DQNLearner(NetworkConfig(kind="ego", hidden=16),
                                                                      LearnerConfig(), shape, seed=0))
    seen: list[tuple[str, int, int]] = []
    for cls in (Greedy, NetworkPolicy):
        def act(self, env, observation, original=cls.act):
            if env.steps == 0:  # once a mission: the BLAS scan costs milliseconds
                blas = max([pool["num_threads"] for pool in threadpool_info()] or [1])
                seen.append((type(self).__name__, torch.get_num_threads(), blas))
            return original(self, env, observation)

        monkeypatch.setattr(cls, "act", act)
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # what torch takes on a 2-core machine by default
    try:
        evaluate(small_file, tmp_path / "out", policies=f"greedy,drl:{network}")
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    assert sorted(seen) == [("Greedy", 1, 1)] * 2 + [("NetworkPolicy", 1, 1)] * 2, seen
    assert after == 2
    summary = {row["policy"]: row for row in read_csv(tmp_path / "out" / "summary.csv")}
    assert 0 < float(summary["drl"]["seconds_mean"]) <= float(summary["drl"]["wall_seconds_mean"]) * 1.05 + 1e-3


def test_harness_compares_two_network_files_in_one_run(small_file, tmp_path):
    """Two ``drl:`` files, one run: a row each, told apart by their stems, each row what that file plays alone
    (same missions, same seeds); the same file twice is refused."""
    from common.config import LearnerConfig, NetworkConfig
    from learner import checkpoint
    from learner.update import DQNLearner

    shape = tuple(mission_env(load_scenarios(small_file)).observation_space.shape[1:])
    paths = []
    for seed, name in ((0, "first"), (1, "second")):
        learner = DQNLearner(NetworkConfig(kind="ego", hidden=16), LearnerConfig(), shape, seed=seed)
        paths.append(checkpoint.save_policy(tmp_path / f"{name}.pt", learner))
    evaluate(small_file, tmp_path / "both", policies=f"greedy,drl:{paths[0]},drl:{paths[1]}", model="legacy")
    both = {row["policy"]: row for row in read_csv(tmp_path / "both" / "summary.csv")}
    assert list(both) == ["greedy", "drl:first", "drl:second"]
    for path, label in zip(paths, ("drl:first", "drl:second"), strict=True):
        evaluate(small_file, tmp_path / label[4:], policies=f"drl:{path}", model="legacy")
        (alone,) = read_csv(tmp_path / label[4:] / "summary.csv")
        assert alone["policy"] == "drl"
        for key in ("aer_mean", "uncertainty_mean", "rmse_mean"):
            assert both[label][key] == alone[key]
    assert both["drl:first"]["aer_mean"] != both["drl:second"]["aer_mean"]  # two different networks
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    with pytest.raises(ValueError, match="listed twice"):
        harness.run(parser.parse_args(["--policies", f"drl:{paths[0]},drl:{paths[0]}", "--scenarios",
                                       str(small_file), "--out", str(tmp_path / "twice"), "--quiet"]))


def test_policy_labels_tell_network_files_apart():
    from evaluation.policies import policy_labels

    assert policy_labels(["greedy", "drl:runs/a/minute-0080.0.pt"]) == ["greedy", "drl"]
    assert policy_labels(["drl:pretrained", "drl:x/policy.pt", "drl:y/policy.pt", "rss"]) == [
        "drl:pretrained", "drl:policy", "drl:policy-2", "rss"]


def test_one_mission_is_said_in_the_singular_and_a_figure_of_no_mission_is_refused(small_file, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    common = ["--policies", "rss", "--scenarios", str(small_file), "--limit", "1", "--quiet", "--rerun", "off"]
    with pytest.raises(ValueError, match=r"--figure-scenario: must be a scenario index in \[0, 1\)"):
        harness.run(parser.parse_args([*common, "--out", str(tmp_path / "none"), "--figure-scenario", "9"]))
    assert not (tmp_path / "none").exists()  # refused before anything is written
    assert harness.run(parser.parse_args([*common, "--out", str(tmp_path / "one")])) == 0
    printed = capsys.readouterr().out
    assert "1 mission in " in printed and "1 scenario, 3 boats" in printed, printed
    assert (tmp_path / "one" / "paths.png").is_file()
    assert [harness.plural(n, "mission") for n in (0, 1, 2)] == ["0 missions", "1 mission", "2 missions"]


def test_mission_seed_depends_on_policy_and_scenario():
    assert harness.mission_seed("rss", 0) == harness.mission_seed("rss", 0)
    assert len({harness.mission_seed(p, k) for p in ("rss", "rw") for k in range(5)}) == 10


def test_harness_main_reports_bad_input(tmp_path, capsys):
    assert harness.main(["--policies", "rss,astar", "--out", str(tmp_path / "x")]) == 2
    assert "unknown policy 'astar'" in capsys.readouterr().err
