"""The lake environment: maps, kinematics, both uncertainty models against references, rewards, ground truth,
the vectorised form, determinism and bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from common.config import EnvSettings
from common.lake.env import HEADINGS, LakeBatch, LakeEnv, ground_truth
from common.lake.gp import (
    Kernel,
    Samples,
    Window,
    gp_conditional,
    legacy_map_dense,
    legacy_normaliser,
    matern,
    matern_matrix,
    posterior_variance_dense,
    single_sample_reduction,
)
from common.lake.maps import load_map, validate_map
from common.lake.obs import build_observations


def open_water(height: int = 14, width: int = 12) -> np.ndarray:
    grid = np.zeros((height, width), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    return grid


@pytest.fixture
def small_map(tmp_path):
    path = tmp_path / "open.npy"
    np.save(path, open_water())
    return str(path)


def rollout(env: LakeEnv, rng: np.random.Generator, p_random: float = 0.3) -> tuple[list[np.ndarray], dict]:
    """Mostly-safe random headings, sometimes any heading (so boats collide and resample in place)."""
    samples = [env.positions.copy()]
    info: dict = {}
    while True:
        safe = env.safe_headings()
        actions = np.array(
            [rng.integers(8) if rng.random() < p_random or not s.any() else rng.choice(np.flatnonzero(s)) for s in safe]
        )
        _, _, terminated, truncated, info = env.step(actions)
        samples.append(env.positions.copy())
        if terminated or truncated:
            return samples, info


# ----------------------------------------------------------------------------------------------------------
# maps


def test_builtin_maps_load_with_their_water_counts():
    for name, shape, water in [("ypacarai_58x38", (58, 38), 827), ("ypacarai_75x60", (75, 60), 1723),
                               ("ypacarai_150x121", (150, 121), 6636)]:
        grid = load_map(name)
        assert grid.shape == shape and int(grid.sum()) == water


def test_user_maps_load_from_csv_txt_and_npy(tmp_path):
    grid = open_water(6, 5)
    np.savetxt(tmp_path / "m.csv", grid, delimiter=",", fmt="%.18e")
    np.savetxt(tmp_path / "m.txt", grid, fmt="%d")
    np.save(tmp_path / "m.npy", grid)
    for name in ("m.csv", "m.txt", "m.npy"):
        assert np.array_equal(load_map(str(tmp_path / name)), grid)


def test_bad_maps_are_refused_saying_why():
    with pytest.raises(ValueError, match="binary"):
        validate_map(np.array([[0, 2], [1, 1]]))
    with pytest.raises(ValueError, match="no water"):
        validate_map(np.zeros((4, 4)))
    split = np.zeros((5, 7))
    split[1:4, 1:3] = 1
    split[1:4, 4:6] = 1
    with pytest.raises(ValueError, match="8-connected"):
        validate_map(split)
    diagonal = np.eye(4)  # touching corners are one 8-connected region
    assert validate_map(diagonal).sum() == 4
    with pytest.raises(ValueError, match="neither a built-in"):
        load_map("no_such_map")


# ----------------------------------------------------------------------------------------------------------
# kinematics


def test_headings_are_unit_vectors_clockwise_from_north():
    assert HEADINGS.shape == (8, 2)
    np.testing.assert_allclose(np.linalg.norm(HEADINGS, axis=1), 1.0)
    np.testing.assert_allclose(HEADINGS[0], [-1, 0])
    np.testing.assert_allclose(HEADINGS[2], [0, 1])
    np.testing.assert_allclose(HEADINGS[4], [1, 0])
    np.testing.assert_allclose(HEADINGS[6], [0, -1])
    np.testing.assert_allclose(HEADINGS[1], [-math.sqrt(0.5), math.sqrt(0.5)])


def test_moves_add_step_length_times_heading_and_land_stops_the_boat(small_map):
    env = LakeEnv(map=small_map, n_agents=2, step_length=1.0)
    env.reset(seed=0, options={"start": [[5, 5], [1, 1]]})
    np.testing.assert_array_equal(env.positions, [[5, 5], [1, 1]])
    _, _, _, _, info = env.step([3, 0])  # boat 0 SE, boat 1 N into the border
    np.testing.assert_allclose(env.positions[0], [5 + math.sqrt(0.5), 5 + math.sqrt(0.5)])
    np.testing.assert_array_equal(env.positions[1], [1, 1])
    np.testing.assert_array_equal(info["collisions"], [0, 1])
    np.testing.assert_array_equal(env.cells[0], [5, 5])  # floor of 5.707
    env.step([7, 4])  # back NW: exactly home again
    np.testing.assert_array_equal(env.positions, [[5, 5], [2, 1]])


def test_half_steps_and_off_grid_moves(tmp_path):
    grid = np.ones((4, 4), dtype=np.uint8)  # water up to the edge: leaving the grid is a collision
    path = tmp_path / "full.npy"
    np.save(path, grid)
    env = LakeEnv(map=str(path), n_agents=1, step_length=0.5)
    env.reset(seed=0, options={"start": [[0, 0]]})
    _, _, _, _, info = env.step([0])
    assert info["collisions"][0] == 1 and np.array_equal(env.positions[0], [0, 0])
    env.step([4])
    np.testing.assert_array_equal(env.positions[0], [0.5, 0])
    np.testing.assert_array_equal(env.cells[0], [0, 0])


def test_episode_truncates_after_budget_and_terminates_on_collisions(small_map):
    env = LakeEnv(map=small_map, n_agents=1)
    env.reset(seed=0, options={"start": [[3, 3]]})
    steps = 0
    while True:
        a = 4 if steps % 2 == 0 else 0  # S, N, S, N: never collides
        _, _, terminated, truncated, _ = env.step([a])
        steps += 1
        if terminated or truncated:
            break
    assert steps == 101 and truncated and not terminated
    with pytest.raises(RuntimeError):
        env.step([0])
    env = LakeEnv(map=small_map, n_agents=2, max_collisions=5)
    env.reset(seed=0, options={"start": [[1, 1], [1, 2]]})
    for k in range(6):  # noqa: B007 - k is checked after the loop
        _, _, terminated, _, info = env.step([0, 0])  # both into the north border
        if terminated:
            break
    assert terminated and info["collisions"].sum() == 6 and k == 2


def test_distance_budget_with_fractional_step_length(small_map):
    env = LakeEnv(map=small_map, n_agents=1, step_length=0.1, distance_budget=2.0)
    env.reset(seed=0, options={"start": [[4, 4]]})
    for steps in range(1, 100):
        _, _, _, truncated, _ = env.step([4 if steps % 20 < 10 else 0])
        if truncated:
            break
    assert steps == 21 == env.settings.max_steps


# ----------------------------------------------------------------------------------------------------------
# uncertainty models against their references


@pytest.mark.parametrize("nu", [0.5, 1.5, 2.5])
@pytest.mark.parametrize("lengthscale", [0.75, 2.0])
def test_gp_map_matches_direct_dense_solve(nu, lengthscale):
    env = LakeEnv(nu=nu, lengthscale=lengthscale, max_collisions=1000)
    env.reset(seed=int(nu * 10 + lengthscale))
    samples, _ = rollout(env, np.random.default_rng(3), p_random=0.35)
    assert env.settings.max_steps == len(samples) - 1  # collisions included, the whole budget ran
    reference = posterior_variance_dense(env.geometry.water_cells, np.concatenate(samples), nu, lengthscale,
                                         env.settings.noise)
    np.testing.assert_allclose(env.state.var[0], reference, atol=1e-8, rtol=0)
    unc = env.uncertainty
    assert np.all(unc[env.geometry.nav == 0] == 0)


def test_gp_map_stays_right_when_a_boat_resamples_one_place_many_times(small_map):
    env = LakeEnv(map=small_map, n_agents=2, max_collisions=10_000)
    env.reset(seed=0, options={"start": [[1, 1], [6, 6]]})
    samples = [env.positions.copy()]
    for t in range(60):
        env.step([0, 2 if t % 2 else 6])  # boat 0 hits the border every step
        samples.append(env.positions.copy())
    reference = posterior_variance_dense(env.geometry.water_cells, np.concatenate(samples), 1.5, 0.75, 1e-4)
    np.testing.assert_allclose(env.state.var[0], reference, atol=1e-8, rtol=0)


def _conditional_row_by_row(L, W, pos, m, x, kernel, win_idx, win_k):
    """gp_conditional's arithmetic written the plain way (plain Python floats): the samples within the radius,
    the forward substitution one row at a time, the covariances one row of W at a time."""
    near = [j for j in range(m) if (pos[j, 0] - x[0]) ** 2 + (pos[j, 1] - x[1]) ** 2 <= kernel.radius ** 2]
    v = [matern(math.sqrt((pos[j, 0] - x[0]) ** 2 + (pos[j, 1] - x[1]) ** 2), kernel.nu, kernel.lengthscale)
         for j in near]
    s = 1.0 + kernel.noise
    for t, j in enumerate(near):
        acc = v[t]
        for u in range(t):
            acc -= float(L[j, near[u]]) * v[u]
        acc /= float(L[j, j])
        v[t] = acc
        s -= acc * acc
    cov = [float(k) for k in win_k]
    for t, j in enumerate(near):
        for w, a in enumerate(win_idx):
            cov[w] -= float(W[j, a]) * v[t]
    return near, v, cov, max(s, kernel.noise)


@pytest.mark.parametrize("seed", range(4))
def test_gp_conditional_kernels_give_the_bits_of_the_row_by_row_loops(seed):
    """The compiled conditional works several rows at a time; its results must be exactly (==) those of the
    row-by-row loops, for every count of nearby samples modulo 8 (random factors, not a real GP's)."""
    rng = np.random.default_rng(seed)
    n_water, size = 60, 48
    kernel = Kernel(1.5, 2.0, 1e-4, 5.0)
    counts = []
    for m in range(size):
        L = np.tril(rng.normal(size=(size, size))) + 4 * np.eye(size)
        W = rng.normal(size=(size, n_water))
        pos = rng.uniform(0, 3, size=(size, 2))  # within the radius of x ...
        pos[4::5] += 20.0  # ... but every fifth, far away: m -> every near count from 0 to 38
        x = rng.uniform(0, 3, size=2)
        n_win = int(rng.integers(0, n_water))
        win = Window(np.zeros(n_water, dtype=np.int64), np.zeros(n_water), np.zeros(n_water),
                     np.zeros(size, dtype=np.int64), np.zeros(size))
        win.idx[:n_win] = rng.choice(n_water, size=n_win, replace=False)
        win.k[:n_win] = rng.uniform(0, 1, size=n_win)
        n_near, s = gp_conditional(Samples(L, W, pos), m, float(x[0]), float(x[1]), kernel, win, n_win)
        near, v, cov, s_ref = _conditional_row_by_row(L, W, pos, m, x, kernel, win.idx[:n_win], win.k[:n_win])
        assert n_near == len(near) and list(win.near[:n_near]) == near
        assert list(win.v[:n_near]) == v and list(win.cov[:n_win]) == cov and s == s_ref
        counts.append(n_near)
    # the blocked passes ran in every combination (positive control of the loop sizes)
    assert {n % 8 for n in counts if n >= 8} == set(range(8)) and max(counts) >= 16


def test_legacy_map_matches_dense_reference():
    env = LakeEnv(model="legacy", max_collisions=1000)
    env.reset(seed=5)
    samples, info = rollout(env, np.random.default_rng(1))
    reference = legacy_map_dense(env.geometry.water_cells, np.concatenate(samples), 1.5, 0.75)
    np.testing.assert_allclose(env.state.var[0], reference, atol=1e-9, rtol=0)
    assert info["mean_uncertainty"] == pytest.approx(reference.sum() / (58 * 38))


def test_normalisers():
    assert legacy_normaliser(1.5, 0.75, 1e-12) == pytest.approx(1.78604, abs=1e-4)
    lattice = np.stack(np.meshgrid(np.arange(-20, 21), np.arange(-20, 21), indexing="ij"), -1).reshape(-1, 2)
    k = matern_matrix(np.zeros((1, 2)), lattice, 1.5, 0.75)[0]
    assert single_sample_reduction(1.5, 0.75, 1e-4, 1e-12) == pytest.approx((k**2).sum() / (1 + 1e-4), rel=1e-9)


def test_matern_closed_forms_match_bessel_definition():
    from scipy.special import gamma, kv

    for nu in (0.5, 1.5, 2.5):
        for d in (0.1, 0.75, 2.3):
            z = math.sqrt(2 * nu) * d / 0.75
            bessel = 2 ** (1 - nu) / gamma(nu) * z**nu * kv(nu, z)
            assert matern(d, nu, 0.75) == pytest.approx(bessel, rel=1e-10)


# ----------------------------------------------------------------------------------------------------------
# rewards on hand-built cases


def reduction_alone(cells, previous_samples, new_sample, settings: EnvSettings) -> float:
    before = posterior_variance_dense(cells, previous_samples, settings.nu, settings.lengthscale, settings.noise)
    after = posterior_variance_dense(cells, np.vstack([previous_samples, new_sample]), settings.nu,
                                     settings.lengthscale, settings.noise)
    return float(before.sum() - after.sum())


def test_decoupled_reward_is_own_reduction_minus_crowding(small_map):
    env = LakeEnv(map=small_map, n_agents=2)
    env.reset(seed=0, options={"start": [[4, 4], [4, 7]]})  # 3 cells apart
    start = env.positions.copy()
    _, reward, _, _, info = env.step([0, 0])  # both north: still 3 apart
    cells, s = env.geometry.water_cells, env.settings
    crowd = 0.25 * (5 - 3) / (5 - 2)
    for i in range(2):
        own = reduction_alone(cells, start, env.positions[i][None], s) / env.normaliser
        assert info["rewards"][i] == pytest.approx(own - crowd, abs=1e-10)
    assert reward == pytest.approx(info["rewards"].mean())


def test_collided_boat_gets_collision_reward(small_map):
    env = LakeEnv(map=small_map, n_agents=2, collision_reward=-1.0)
    env.reset(seed=0, options={"start": [[1, 3], [8, 8]]})
    _, _, _, _, info = env.step([0, 0])
    assert info["rewards"][0] == -1.0 and info["rewards"][1] > 0


def test_legacy_reward_adds_the_three_terms(small_map):
    env = LakeEnv(map=small_map, n_agents=2, model="legacy")
    env.reset(seed=0, options={"start": [[1, 3], [1, 5]]})
    before = env.state.var[0].copy()
    _, _, _, _, info = env.step([0, 2])  # boat 0 collides (stays at (1, 3)), boat 1 east to (1, 6)
    cells = env.geometry.water_cells
    d = 3.0
    crowd = 0.25 * (5 - d) / 3
    for i, hit in ((0, 1.0), (1, 0.0)):
        k = matern_matrix(cells, env.positions[i][None], 1.5, 0.75)[:, 0]
        own = np.minimum(before, 0.75 * k).sum() / legacy_normaliser(1.5, 0.75, 1e-9)
        assert info["rewards"][i] == pytest.approx(own - hit - crowd, abs=1e-9)


def test_coupled_reward_shares_the_fleet_reduction(small_map):
    env = LakeEnv(map=small_map, n_agents=2, reward="coupled")
    env.reset(seed=0, options={"start": [[3, 3], [8, 8]]})
    before = env.state.var[0].sum()
    _, _, _, _, info = env.step([4, 4])
    total = (before - env.state.var[0].sum()) / env.normaliser
    np.testing.assert_allclose(info["rewards"], [total / 2, total / 2], atol=1e-12)  # 5+ cells apart


# ----------------------------------------------------------------------------------------------------------
# observations, info, ground truth


def test_observation_channels(small_map):
    env = LakeEnv(map=small_map, n_agents=3)
    obs, info = env.reset(seed=0, options={"start": [[2, 2], [2, 3], [5, 5]]})
    assert obs.shape == (3, 4, 14, 12) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[:, 0], np.broadcast_to(env.geometry.nav, (3, 14, 12)))
    np.testing.assert_allclose(obs[0, 1], env.uncertainty.astype(np.float32))
    assert obs[1, 2, 2, 3] == 1 and obs[1, 2].sum() == 1
    assert obs[1, 3, 2, 2] == 1 and obs[1, 3, 5, 5] == 1 and obs[1, 3].sum() == 2
    assert set(info) >= {"mean_uncertainty", "water_uncertainty", "positions", "collisions", "distance", "rewards"}
    assert info["distance"] == pytest.approx((1 + math.hypot(3, 3) + math.hypot(3, 2)) / 3)


def test_acting_and_learning_observations_come_from_one_builder_and_match_a_plain_loop():
    """``LakeBatch`` observations (acting) and ``build_observations`` (learning, from a transition's compact
    form) are one builder now; here both are held to the channels written out cell by cell, with two boats
    on one cell (the others' channel counts them)."""
    batch = LakeBatch(3, map="ypacarai_58x38", n_agents=3)
    batch.reset(seed=4)
    state = batch.state
    state.pos[1, 2] = state.pos[1, 1]  # boats 1 and 2 of lake 1 share a cell
    rng = np.random.default_rng(0)
    state.var[:] = rng.random(state.var.shape)
    lakes = np.array([2, 1])
    obs = state.observations(lakes)
    nav, water = state.geometry.nav, state.geometry.water_flat
    height, width = nav.shape
    for k, lake in enumerate(lakes):
        for i in range(3):
            want = np.zeros((4, height, width))
            want[0] = nav
            for w, f in enumerate(water):
                want[1, f // width, f % width] = state.var[lake, w]
            for j in range(3):
                r, c = int(state.pos[lake, j, 0] // 1), int(state.pos[lake, j, 1] // 1)
                want[2 if j == i else 3, r, c] += 1.0
            np.testing.assert_allclose(obs[k, i], want.astype(np.float32), err_msg=f"lake {lake} boat {i}")
    assert obs[1, 0, 3].max() == 2.0  # the shared cell counted twice for boat 0
    cells = np.floor(state.pos[lakes]).astype(np.int64)
    learned = build_observations(state.geometry, state.var[lakes].repeat(3, 0), cells.repeat(3, 0),
                                 np.tile(np.arange(3), 2))
    np.testing.assert_array_equal(learned.reshape(obs.shape), obs)
    reused = np.full((6, 4, height, width), 7.0, dtype=np.float32)  # a buffer holding an older batch
    build_observations(state.geometry, state.var[lakes].repeat(3, 0), cells.repeat(3, 0), np.tile(np.arange(3), 2),
                       out=reused)
    np.testing.assert_array_equal(reused.reshape(obs.shape), obs)  # every cell written again
    strided = np.zeros((6, 4, height, 2 * width), dtype=np.float32)[..., ::2]
    with pytest.raises(ValueError, match="out: expected a C-contiguous"):
        build_observations(state.geometry, state.var[lakes].repeat(3, 0), cells.repeat(3, 0),
                           np.tile(np.arange(3), 2), out=strided)


def test_ground_truth_is_z_scored_on_water_and_seeded():
    nav = load_map("ypacarai_58x38")
    fields = [ground_truth(nav, np.random.default_rng(s)) for s in range(20)]
    for f in fields:
        water = f[nav == 1]
        assert abs(water.mean()) < 1e-12 and water.std() == pytest.approx(1.0)
        assert np.all(f[nav == 0] == 0)
    assert np.array_equal(fields[3], ground_truth(nav, np.random.default_rng(3)))
    assert not np.array_equal(fields[3], fields[4])
    # positive and negative peaks: both signs reach well beyond one std somewhere
    assert np.mean([f.max() > 1 and f.min() < -1 for f in fields]) > 0.5
    env = LakeEnv()
    env.reset(seed=1, options={"ground_truth_seed": 7})
    gt_a = env.ground_truth
    env.reset(seed=2, options={"ground_truth_seed": 7})
    assert np.array_equal(gt_a, env.ground_truth)


def test_rmse_matches_direct_regression(small_map):
    env = LakeEnv(map=small_map, n_agents=2, track_rmse=True)
    env.reset(seed=0)
    cells_seen = [env.cells.copy()]
    for a in ([4, 2], [4, 2], [3, 5]):
        _, _, _, _, info = env.step(a)
        cells_seen.append(env.cells.copy())
    x = np.concatenate(cells_seen).astype(float)
    y = env.ground_truth[x[:, 0].astype(int), x[:, 1].astype(int)]
    s = env.settings
    cells = env.geometry.water_cells
    k_dd = matern_matrix(x, x, s.nu, s.rmse_lengthscale) + s.noise * np.eye(len(x))
    mean = matern_matrix(cells, x, s.nu, s.rmse_lengthscale) @ np.linalg.solve(k_dd, y)
    truth = env.ground_truth[cells[:, 0], cells[:, 1]]
    assert info["rmse"] == pytest.approx(np.sqrt(np.mean((mean - truth) ** 2)), rel=1e-8)


# ----------------------------------------------------------------------------------------------------------
# gymnasium, vectorised form, determinism


def test_passes_gymnasium_checker_and_is_registered():
    env = LakeEnv()
    check_env(env, skip_render_check=True)
    made = gym.make("lakefleet/Lake-v0", n_agents=2)
    assert made.unwrapped.settings.n_agents == 2
    assert isinstance(made.unwrapped.settings, EnvSettings)
    made.reset(seed=0)
    made.step(made.action_space.sample())


def test_same_seed_same_episode_bit_for_bit():
    runs = []
    for _ in range(2):
        env = LakeEnv(track_rmse=True, max_collisions=1000)
        obs, _ = env.reset(seed=11)
        rng = np.random.default_rng(0)
        trace = [obs]
        for _ in range(30):
            obs, reward, *_, info = env.step(rng.integers(0, 8, 4))
            trace += [obs, np.array([reward, info["rmse"]])]
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("model", ["gp", "legacy"])
def test_batch_matches_single_environments_lake_for_lake(model):
    n_lakes, seed = 3, 20
    batch = LakeBatch(n_lakes, model=model, distance_budget=15)
    singles = [LakeEnv(model=model, distance_budget=15) for _ in range(n_lakes)]
    obs_b, _ = batch.reset(seed=seed)
    obs_s = [env.reset(seed=seed + b)[0] for b, env in enumerate(singles)]
    np.testing.assert_array_equal(obs_b, np.stack(obs_s))
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(40):
        actions = rng.integers(0, 8, (n_lakes, 4))
        obs_b, reward, terminated, truncated, info = batch.step(actions)
        for b, env in enumerate(singles):
            obs, single_reward, term, trunc, single_info = env.step(actions[b])
            assert reward[b] == single_reward
            assert (term, trunc) == (terminated[b], truncated[b])
            if term or trunc:  # SAME_STEP: the last step is in final_obs / final_info, the top level is reset
                assert info["_final_obs"][b] and info["_final_info"][b]
                np.testing.assert_array_equal(info["final_obs"][b], obs)
                np.testing.assert_array_equal(info["final_info"]["rewards"][b], single_info["rewards"])
                assert info["final_info"]["mean_uncertainty"][b] == single_info["mean_uncertainty"]
                np.testing.assert_array_equal(info["final_info"]["uncertainty_water"][b], env.state.var[0])
                obs, reset_info = env.reset()
                assert info["mean_uncertainty"][b] == reset_info["mean_uncertainty"]
                finished += 1
            else:
                assert "final_obs" not in info or not info["_final_obs"][b]
                np.testing.assert_array_equal(info["rewards"][b], single_info["rewards"])
                assert info["mean_uncertainty"][b] == single_info["mean_uncertainty"]
            np.testing.assert_array_equal(obs_b[b], obs)
    assert finished >= 3


def test_batch_is_a_gymnasium_vector_env_with_same_step_autoreset():
    from gymnasium.vector import AutoresetMode, VectorEnv

    batch = LakeBatch(2, distance_budget=3.0)
    assert isinstance(batch, VectorEnv) and batch.num_envs == 2
    assert batch.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = batch.reset(seed=1)
    assert batch.observation_space.contains(obs)
    assert batch.observation_space.shape == (2, *batch.single_observation_space.shape)
    actions = batch.action_space.sample()
    assert actions.shape == (2, batch.n_agents)
    for _ in range(4):  # 4 steps > the budget of 3: both lakes end together and restart
        obs, reward, terminated, truncated, info = batch.step(np.zeros((2, batch.n_agents), dtype=np.int64))
        assert reward.shape == (2,) and info["rewards"].shape == (2, batch.n_agents)
        assert batch.observation_space.contains(obs)
    assert truncated.all() and info["_final_obs"].all() and info["final_info"]["_episode_length"].all()
    np.testing.assert_array_equal(info["final_info"]["episode_length"], [4, 4])
    np.testing.assert_array_equal(info["step"], [0, 0])  # the new episodes' first info


def test_a_lake_snapshot_restores_the_state_bit_for_bit(small_map):
    """Snapshot a lake mid-episode, go on, restore: the state arrays are the snapshot's again and the same
    headings give the same rewards; restored into another lake of a batch, that lake plays the same too."""
    env = LakeEnv(map=small_map, n_agents=3)
    env.reset(seed=4)
    rng = np.random.default_rng(2)
    for _ in range(5):
        env.step(rng.integers(0, 8, 3))
    snap = env.state.snapshot(0)
    plan = rng.integers(0, 8, (6, 3))
    first = [env.step(h)[4]["rewards"] for h in plan]
    after = env.state.snapshot(0)
    assert not np.array_equal(after["var"], snap["var"])  # positive control: the state moved on
    env.state.restore(0, snap)
    for name, value in snap.items():
        np.testing.assert_array_equal(env.state.snapshot(0)[name], value, err_msg=name)
    again = [env.step(h)[4]["rewards"] for h in plan]
    np.testing.assert_array_equal(np.array(first), np.array(again))
    batch = LakeBatch(3, map=small_map, n_agents=3)
    batch.reset(seed=0)
    assert batch.state.compatible(env.state)
    batch.state.restore(np.array([1]), snap)
    rewards = [batch.state.step(np.repeat(h[None], 3, axis=0), np.array([1]))[1].copy() for h in plan]
    np.testing.assert_array_equal(np.array(rewards), np.array(first))


# ----------------------------------------------------------------------------------------------------------
# bad input


def test_bad_actions_are_refused_and_nothing_changes(small_map):
    env = LakeEnv(map=small_map, n_agents=2)
    env.reset(seed=0)
    state = (env.positions.copy(), env.state.var.copy(), env.steps)
    for bad, field in (([0, 8], "actions"), ([0, -1], "actions"), ([0], "actions"), ([0.0, 1.0], "dtype"),
                       ([[0, 1]], "shape")):
        with pytest.raises(ValueError, match=field):
            env.step(bad)
    assert np.array_equal(state[0], env.positions) and np.array_equal(state[1], env.state.var)
    assert state[2] == env.steps


def test_bad_start_cells_are_refused(small_map):
    env = LakeEnv(map=small_map, n_agents=2)
    env.reset(seed=0, options={"start": [[3, 3], [4, 4]]})
    before = env.positions.copy()
    for start, why in (([[0, 0], [4, 4]], "land"), ([[3, 3], [40, 4]], "off the"), ([[3, 3], [3, 3]], "distinct"),
                       ([[3, 3]], "one per boat"), ([[3.5, 3], [4, 4]], "integers")):
        with pytest.raises(ValueError, match=r"options\['start'\].*" + why):
            env.reset(options={"start": start})
    assert np.array_equal(before, env.positions)
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"begin": [[3, 3], [4, 4]]})


@pytest.mark.parametrize("field,value", [("lengthscale", -1.0), ("nu", 1.0), ("n_agents", 0), ("model", "exact"),
                                         ("noise", 0.0), ("max_collisions", -1), ("reward", "shared"),
                                         ("d_max", 1.0), ("map", "nowhere.csv")])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field if field != "map" else "map"):
        LakeEnv(**{field: value})
    with pytest.raises(ValueError, match="unknown environment setting"):
        LakeEnv(lenghtscale=1.0)


# ----------------------------------------------------------------------------------------------------------
# the movement rule's test and the greedy rule


def test_safe_headings_are_exactly_the_moves_that_do_not_collide(tmp_path):
    grid = open_water(9, 8)
    grid[4, 3:5] = 0  # an island, so boats meet land on every side
    np.save(tmp_path / "island.npy", grid)
    rng = np.random.default_rng(3)
    env = LakeEnv(map=str(tmp_path / "island.npy"), n_agents=3)
    for episode in range(3):
        env.reset(seed=episode)
        for _ in range(15):
            safe = env.safe_headings()
            for heading in range(8):  # oracle: step a copy with that heading for every boat and see who collides
                twin = env.clone()
                *_, info = twin.step(np.full(3, heading))
                collided = info["collisions"] > env.state.collisions[0]
                np.testing.assert_array_equal(safe[:, heading], ~collided)
            env.step(np.array([rng.choice(np.flatnonzero(s)) if s.any() else 0 for s in safe]))
    batch = LakeBatch(3, map=str(tmp_path / "island.npy"), n_agents=3)
    batch.reset(seed=5)
    twin = LakeEnv(map=str(tmp_path / "island.npy"), n_agents=3)
    twin.reset(seed=6)
    np.testing.assert_array_equal(batch.safe_headings()[1], twin.safe_headings())


def test_heading_masks_pack_into_one_byte_and_back():
    from common.lake.fleet import pack_headings, unpack_headings

    masks = np.random.default_rng(0).random((50, 3, 8)) < 0.5
    bits = pack_headings(masks)
    assert bits.dtype == np.uint8 and bits.shape == (50, 3)
    np.testing.assert_array_equal(unpack_headings(bits), masks)
    assert pack_headings(np.eye(8, dtype=bool)).tolist() == [1, 2, 4, 8, 16, 32, 64, 128]


def check_greedy_by_brute_force(env: LakeEnv, history: list[np.ndarray], chosen: np.ndarray) -> None:
    """The greedy rule by brute force: for each boat in order, every safe heading's reduction of the map's sum
    from a direct dense solve (gp) or the dense legacy map, given every sample so far (``history``) and the
    targets of the boats before it. ``chosen[i]`` must be safe and within 1e-9 of the best (exact ties are
    broken by rounding), or 0 when no heading is safe; the next boats are conditioned on it."""
    s, cells = env.settings, env.geometry.water_cells
    samples = list(history)

    def total(points: list[np.ndarray]) -> float:
        if s.model == "gp":
            return float(posterior_variance_dense(cells, np.array(points), s.nu, s.lengthscale, s.noise).sum())
        return float(legacy_map_dense(cells, np.array(points), s.nu, s.lengthscale).sum())

    for i, safe in enumerate(env.safe_headings()):
        if not safe.any():
            assert chosen[i] == 0
            samples.append(env.positions[i])
            continue
        before = total(samples)
        gains = {int(h): before - total(samples + [np.round(env.positions[i] + s.step_length * HEADINGS[h], 12)])
                 for h in np.flatnonzero(safe)}
        assert int(chosen[i]) in gains, f"boat {i}: heading {chosen[i]} is not safe"
        assert gains[int(chosen[i])] >= max(gains.values()) - 1e-9, f"boat {i}: {chosen[i]} of {gains}"
        samples.append(np.round(env.positions[i] + s.step_length * HEADINGS[chosen[i]], 12))


@pytest.mark.parametrize("model", ["gp", "legacy"])
def test_greedy_rule_matches_a_brute_force_search_and_leaves_the_lake_unchanged(tmp_path, model):
    grid = open_water(11, 10)
    grid[5, 4:6] = 0
    np.save(tmp_path / "lake.npy", grid)
    rng = np.random.default_rng(11)
    env = LakeEnv(map=str(tmp_path / "lake.npy"), n_agents=3, model=model)
    compared, refused = 0, False
    for episode in range(2):
        env.reset(seed=episode)
        history = [p.copy() for p in env.positions]  # every sample: each boat after reset and each step
        for _ in range(12):
            before = (env.state.var.copy(), env.state.gp_m.copy(), env.state.pos.copy())
            fast = env.greedy_headings()
            np.testing.assert_array_equal(env.state.var, before[0])  # nothing of the lake moved
            np.testing.assert_array_equal(env.state.gp_m, before[1])
            np.testing.assert_array_equal(env.state.pos, before[2])
            check_greedy_by_brute_force(env, history, fast)
            compared += 1
            other = [h for h in np.flatnonzero(env.safe_headings()[0]) if h != fast[0]]
            if other and not refused:  # positive control: the check does fail a choice that is not the best
                wrong = fast.copy()
                for h in other:
                    wrong[0] = h
                    try:
                        check_greedy_by_brute_force(env, history, wrong)
                    except AssertionError:
                        refused = True
                        break
            # move on with random safe headings half the time, so the states are not only greedy's own
            safe = env.safe_headings()
            step = fast if rng.random() < 0.5 else np.array([rng.choice(np.flatnonzero(s)) for s in safe])
            env.step(step)
            history += [p.copy() for p in env.positions]
    assert compared == 24 and refused


@pytest.mark.parametrize("name", ["ypacarai_58x38", "ypacarai_75x60"])
def test_lake_geometry_without_a_lake_matches_the_lakes_own(name: str) -> None:
    from common.lake.env import lake_geometry

    settings = EnvSettings(map=name)
    geometry = lake_geometry(settings)
    lakes = LakeBatch(1, map=name)
    assert geometry.shape == lakes.geometry.shape
    np.testing.assert_array_equal(geometry.water_flat, lakes.geometry.water_flat)
    nav = load_map(name)  # the oracle: the map's own water cells
    np.testing.assert_array_equal(geometry.water_cells, np.argwhere(nav == 1))


def test_render_draws_water_land_and_the_boats() -> None:
    env = LakeEnv(render_mode="rgb_array")
    env.reset(seed=3)
    image = env.render()
    nav = load_map("ypacarai_58x38")
    assert image.shape == (*nav.shape, 3) and image.dtype == np.uint8
    assert (image[nav == 0] == 0).all()  # land is black
    cells = env.state.cells()[0]
    assert all(tuple(image[r, c]) == (255, 255, 0) for r, c in cells)  # boats are yellow
    water = nav.astype(bool).copy()
    water[cells[:, 0], cells[:, 1]] = False
    assert (image[water][:, 1] == 60).all() and (image[water][:, 2] >= 80).all()
    assert LakeEnv().render() is None  # no render mode: nothing drawn


def test_gymnasium_make_and_make_vec_build_the_lake() -> None:
    env = gym.make("lakefleet/Lake-v0", n_agents=3)
    obs, _ = env.reset(seed=1)
    assert obs.shape[0] == 3
    vec = gym.make_vec("lakefleet/Lake-v0", num_envs=2, vectorization_mode="vector_entry_point", n_agents=3)
    assert isinstance(vec, LakeBatch) and vec.num_envs == 2
    obs, _ = vec.reset(seed=1)
    assert obs.shape[:2] == (2, 3)
    single, _ = LakeEnv(n_agents=3).reset(seed=1)  # lake 0 of the batch is the single env with the same seed
    np.testing.assert_array_equal(obs[0], single)


def test_the_lake_takes_a_settings_object_and_keywords_alike():
    """``LakeBatch(n, settings)`` / ``LakeEnv(settings=...)`` (what the roles pass: their config's ``env``) step
    exactly as the keyword form (Gymnasium's ``make``) does; keywords beside an object change those fields;
    anything but ``EnvSettings`` is refused naming the argument."""
    settings = EnvSettings(n_agents=2, distance_budget=12, model="legacy")
    by_object, by_keywords = LakeBatch(2, settings), LakeBatch(2, n_agents=2, distance_budget=12, model="legacy")
    assert by_object.settings == by_keywords.settings == settings
    a, _ = by_object.reset(seed=4)
    b, _ = by_keywords.reset(seed=4)
    actions = np.zeros((2, 2), dtype=np.int64)
    for _ in range(3):
        a = by_object.step(actions)[0]
        b = by_keywords.step(actions)[0]
    assert np.array_equal(a, b)
    assert LakeEnv(settings=settings, distance_budget=30).settings.distance_budget == 30
    assert LakeEnv(settings=settings, distance_budget=30).settings.model == "legacy"
    for bad in ({"n_agents": 2}, "legacy"):
        with pytest.raises(ValueError, match="settings: expected EnvSettings"):
            LakeBatch(1, bad)


def test_allowed_headings_is_the_safe_set_or_everything_on_numpy_and_torch() -> None:
    """The one masking rule every role applies, against a loop over boats written here, on arrays and tensors."""
    import torch

    from common.lake.fleet import allowed_headings

    rng = np.random.default_rng(4)
    safe = rng.random((5, 3, 8)) < 0.3
    safe[0, 0] = False  # a boat with no safe heading
    safe[1, 2] = True
    expected = np.array([[s if s.any() else np.ones(8, bool) for s in lake] for lake in safe])
    assert np.array_equal(allowed_headings(safe), expected)
    assert torch.equal(allowed_headings(torch.from_numpy(safe)), torch.from_numpy(expected))
    assert not np.array_equal(allowed_headings(safe), safe)  # positive control: the boat with none differs
