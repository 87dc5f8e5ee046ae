"""The lake as a PettingZoo ParallelEnv: PettingZoo's own API and seeding tests, step-by-step agreement with a
plain LakeEnv, the end of an episode, the global state and refused actions."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import parallel_api_test, parallel_seed_test

from common.config import EnvSettings
from common.lake.env import LakeEnv
from common.lake.parallel import LakeParallelEnv

SETTINGS = EnvSettings(distance_budget=10.0)  # 11 steps an episode at most
BOATS = [f"boat_{i}" for i in range(SETTINGS.n_agents)]


def random_actions(rng: np.random.Generator) -> np.ndarray:
    """Any heading, collisions included (so episodes also end by termination)."""
    return rng.integers(0, 8, size=SETTINGS.n_agents)


def test_pettingzoo_parallel_api_and_seed_tests_pass(capsys):
    env = LakeParallelEnv(settings=SETTINGS)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=50)
        parallel_seed_test(lambda: LakeParallelEnv(settings=SETTINGS), num_cycles=50)
    assert "Passed Parallel API test" in capsys.readouterr().out
    # the API test warns (rather than fails) on most faults; the one expected warning is its unknown option
    messages = [str(w.message) for w in caught]
    assert messages and all("ignoring ['options']" in m for m in messages), messages


def test_spaces_are_one_boats_share_of_the_lakes():
    env = LakeParallelEnv(settings=SETTINGS)
    lake_space = env.lake.observation_space
    assert env.possible_agents == BOATS and env.agents == []
    for i, agent in enumerate(BOATS):
        space = env.observation_space(agent)
        assert space is env.observation_space(agent)
        assert space.shape == (4, 58, 38) and space.dtype == np.float32
        assert np.array_equal(space.low, lake_space.low[i]) and np.array_equal(space.high, lake_space.high[i])
        assert env.action_space(agent) == gym.spaces.Discrete(8) and env.action_space(agent) is env.action_space(agent)
    assert env.state_space.shape == (2 + SETTINGS.n_agents, 58, 38) and env.state_space.dtype == np.float32
    with pytest.raises(ValueError, match="boat_4"):
        env.observation_space("boat_4")


def shore_start() -> list[list[int]]:
    """Four water cells whose northern neighbour is land: heading north there collides every step."""
    nav = LakeEnv(settings=SETTINGS).geometry.nav
    rows, cols = np.nonzero((nav[1:] == 1) & (nav[:-1] == 0))
    return [[int(r) + 1, int(c)] for r, c in zip(rows[:SETTINGS.n_agents], cols[:SETTINGS.n_agents], strict=True)]


@pytest.mark.parametrize("seed, to_shore", [(0, False), (7, False), (1, True)])
def test_reproduces_a_plain_lake_env_step_by_step(seed, to_shore):
    """Random headings (the episode is truncated) and boats driven into the shore (it is terminated)."""
    options = {"start": shore_start()} if to_shore else None
    env, reference = LakeParallelEnv(settings=SETTINGS), LakeEnv(settings=SETTINGS)
    obs, infos = env.reset(seed=seed, options=options)
    ref_obs, ref_info = reference.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    steps, ref_terminated, ref_truncated = 0, False, False
    while True:
        assert set(obs) == set(BOATS) == set(infos)
        for i, agent in enumerate(BOATS):
            assert obs[agent].dtype == np.float32 and np.array_equal(obs[agent], ref_obs[i])
            assert env.observation_space(agent).contains(obs[agent])
            assert np.array_equal(infos[agent]["position"], ref_info["positions"][i])
            assert infos[agent]["collisions"] == ref_info["collisions"][i]
            assert infos[agent]["water_uncertainty"] == ref_info["water_uncertainty"]
            assert infos[agent]["step"] == ref_info["step"] == steps
        if not env.agents:
            break
        actions = np.zeros(SETTINGS.n_agents, dtype=np.int64) if to_shore else random_actions(rng)
        obs, rewards, terminations, truncations, infos = env.step(
            {agent: int(actions[i]) for i, agent in enumerate(BOATS)})
        before = ref_info["collisions"]
        ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info = reference.step(actions)
        steps += 1
        assert [rewards[a] for a in BOATS] == ref_info["rewards"].tolist()
        assert np.mean([rewards[a] for a in BOATS]) == pytest.approx(ref_reward, abs=1e-12)
        assert terminations == dict.fromkeys(BOATS, ref_terminated)
        assert truncations == dict.fromkeys(BOATS, ref_truncated)
        assert [infos[a]["collided"] for a in BOATS] == (ref_info["collisions"] > before).tolist()
        assert not to_shore or all(infos[a]["collided"] for a in BOATS)
    assert (ref_terminated, ref_truncated) == ((True, False) if to_shore else (False, True))
    assert steps == (2 if to_shore else SETTINGS.max_steps)  # ashore: 4 collisions a step, ended past 5


def test_reset_options_reach_the_lake():
    start = [[20, 10], [22, 12], [25, 15], [30, 20]]
    options = {"start": start, "ground_truth_seed": 5}
    env, reference = LakeParallelEnv(settings=SETTINGS), LakeEnv(settings=SETTINGS)
    obs, infos = env.reset(seed=1, options=options)
    ref_obs, _ = reference.reset(seed=1, options=options)
    assert [infos[a]["cell"].tolist() for a in BOATS] == start
    assert all(np.array_equal(obs[a], ref_obs[i]) for i, a in enumerate(BOATS))
    assert np.array_equal(env.lake.ground_truth, reference.ground_truth)
    with pytest.raises(ValueError, match="ground_truth_seed"):
        env.reset(options={"ground_truth_seed": -1})


def test_episode_end_empties_agents_with_every_boat_flagged():
    env = LakeParallelEnv(settings=SETTINGS)
    env.reset(seed=3)
    steps = 0
    while env.agents:
        before = list(env.agents)
        _, rewards, terminations, truncations, infos = env.step(dict.fromkeys(before, 2))
        steps += 1
        assert set(rewards) == set(terminations) == set(truncations) == set(infos) == set(before)
    assert env.agents == [] and steps <= SETTINGS.max_steps
    assert all(terminations[a] or truncations[a] for a in BOATS)
    assert len(set(terminations.values())) == 1 and len(set(truncations.values())) == 1  # fleet-wide flags
    assert env.state().shape == env.state_space.shape  # the final state stays readable
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=3)
    assert env.agents == BOATS


def test_state_holds_the_map_the_uncertainty_and_each_boat():
    env, reference = LakeParallelEnv(settings=SETTINGS), LakeEnv(settings=SETTINGS)
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    env.reset(seed=2)
    ref_obs, _ = reference.reset(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(4):
        state = env.state()
        assert env.state_space.contains(state)
        # the reference is read off the lake's own observation: nav and uncertainty are every boat's channels 0
        # and 1, boat i's cell is the one-hot of its channel 2
        assert np.array_equal(state[0], ref_obs[0, 0]) and np.array_equal(state[1], ref_obs[0, 1])
        for i in range(SETTINGS.n_agents):
            assert np.array_equal(state[2 + i], ref_obs[i, 2])
        actions = random_actions(rng)
        env.step({a: int(actions[i]) for i, a in enumerate(BOATS)})
        ref_obs, *_ = reference.step(actions)


def test_bad_actions_are_refused_naming_the_agent():
    env = LakeParallelEnv(settings=SETTINGS)
    with pytest.raises(ValueError, match="boat_0 is not alive"):
        env.step(dict.fromkeys(BOATS, 0))  # before reset no boat is alive
    env.reset(seed=0)
    good = dict.fromkeys(BOATS, 4)
    for bad, match in [({**good, "boat_2": 8}, r"actions\['boat_2'\]: must be an integer heading in \[0, 8\)"),
                       ({**good, "boat_1": -1}, r"actions\['boat_1'\]"),
                       ({**good, "boat_3": 2.0}, r"actions\['boat_3'\]"),
                       ({**good, "boat_0": True}, r"actions\['boat_0'\]"),
                       ({**good, "boat_9": 0}, "'boat_9': no such agent"),
                       ({a: 4 for a in BOATS if a != "boat_1"}, "no action for boat_1")]:
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    assert env.lake.steps == 0  # nothing refused moved the lake
    _, rewards, *_ = env.step({**good, "boat_2": np.int64(7)})  # positive control: a good action is taken
    assert env.lake.steps == 1 and set(rewards) == set(BOATS)
    while env.agents:
        env.step(good)
    with pytest.raises(ValueError, match="boat_3 is not alive"):
        env.step({"boat_3": 0})


def test_seeding_is_deterministic():
    first, second = LakeParallelEnv(settings=SETTINGS), LakeParallelEnv(settings=SETTINGS)
    runs = []
    for env in (first, second, first):
        obs, infos = env.reset(seed=11)
        trace = [(obs, infos)]
        while env.agents:
            trace.append(env.step(dict.fromkeys(env.agents, 1)))
        runs.append(trace)
    assert data_equivalence(runs[0], runs[1]) and data_equivalence(runs[0], runs[2])
    other, _ = first.reset(seed=12)
    assert not data_equivalence(runs[0][0][0], other)


def test_render_draws_the_lake_in_rgb():
    env = LakeParallelEnv(render_mode="rgb_array", settings=SETTINGS)
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (58, 38, 3) and image.dtype == np.uint8
    assert LakeParallelEnv(settings=SETTINGS).render() is None
    env.close()
