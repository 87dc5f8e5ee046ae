"""Learning: the compact network, trained in process for 400 episodes (under a minute on 2 cores), beats random
safe search; and the distributed stack does, for a budget of updates.

The lake is a small open rectangle with a land border and an island (``SMALL_LAKE``), two boats, a short
distance budget. The trained greedy policy (noise off) and a random safe search (a uniformly random heading
among those that keep the boat on water) run from the same fixed starts and ground truths.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import TrainConfig, load_config, parse_overrides
from common.lake.env import LakeEnv
from deploy.local import LocalTrainer, configure_threads

SMALL_LAKE = (12, 10)  # rows, cols, land border included
ISLAND = 2  # side of the square island in the middle, cells
N_AGENTS = 2
DISTANCE_BUDGET = 30.0
EVAL_EPISODES = 20
EVAL_SEED = 10_000  # evaluation episode k resets with seed EVAL_SEED + k (start cells and ground truth)

# What the test trains with (one torch thread). No teacher (teacher_lakes=0): this test is the proof that
# reinforcement learning alone learns, where the distributed test below runs the defaults (a greedy teacher's
# demonstrations among them). The paper's lr 1e-4, gamma 0.99 and target copy every 1000 updates learn too
# little in a minute to clear the bar; a higher lr, a shorter horizon (gamma 0.9: the reward of a heading
# comes almost at once), a target copy every 250 updates and one update per 4 lake steps (data is cheap,
# updates are not) clear it on every seed tried. The budget is the 400 episodes (about 3,000 updates), however
# long a loaded machine takes for them.
TRAIN_SETTINGS = [
    "network.kind='compact'",
    f"env.n_agents={N_AGENTS}",
    f"env.distance_budget={DISTANCE_BUDGET}",
    "episodes=400",
    "lakes=8",
    "updates_per_step=0.25",
    "learner.lr=1e-3",
    "learner.gamma=0.9",
    "learner.target_update=250",
    "replay.min_fill=500",
    "checkpoint_every_episodes=100000",
    "teacher_lakes=0",
    "seed=0",
]

Policy = Callable[[LakeEnv, np.ndarray], np.ndarray]


def small_lake_map(path: Path) -> Path:
    """Write the test lake as a ``.npy`` 0/1 grid (1 = water) and return its path."""
    rows, cols = SMALL_LAKE
    nav = np.zeros(SMALL_LAKE, dtype=np.uint8)
    nav[1:-1, 1:-1] = 1
    r, c = rows // 2 - ISLAND // 2, cols // 2 - ISLAND // 2
    nav[r : r + ISLAND, c : c + ISLAND] = 0
    np.save(path, nav)
    return path


def random_safe_search(seed: int) -> Policy:
    """Every boat takes a uniformly random heading among those that keep it on water."""
    rng = np.random.default_rng(seed)

    def act(env: LakeEnv, obs: np.ndarray) -> np.ndarray:
        safe = env.safe_headings()
        return np.array([rng.choice(np.flatnonzero(s)) if s.any() else 0 for s in safe], dtype=np.int64)

    return act


def rollouts(env_settings: dict, policy: Policy) -> tuple[np.ndarray, np.ndarray]:
    """Final water uncertainty and collisions ``(EVAL_EPISODES,)`` of ``policy`` from the fixed starts."""
    uncertainty, collisions = np.zeros(EVAL_EPISODES), np.zeros(EVAL_EPISODES, dtype=np.int64)
    for k in range(EVAL_EPISODES):
        env = LakeEnv(**env_settings)
        obs, info = env.reset(seed=EVAL_SEED + k)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy(env, obs))
            done = terminated or truncated
        uncertainty[k], collisions[k] = info["water_uncertainty"], int(info["collisions"].sum())
    return uncertainty, collisions


@pytest.fixture
def one_thread():
    """Train as the trainer does on a shared machine (one torch thread); restore the count afterwards."""
    before = torch.get_num_threads()
    configure_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
def test_compact_network_learns_to_beat_random_safe_search(tmp_path: Path, one_thread: None) -> None:
    lake = small_lake_map(tmp_path / "small_lake.npy")
    config = load_config(TrainConfig, None, parse_overrides([f"env.map='{lake}'", *TRAIN_SETTINGS]))
    start = time.perf_counter()
    trainer = LocalTrainer(config, tmp_path / "run")
    result = trainer.run(show_progress=False)
    assert result["episodes"] == 400  # the whole budget
    trained = f"{result['episodes']} episodes, {result['updates']} updates in {time.perf_counter() - start:.0f} s"

    env_settings = {"map": str(lake), "n_agents": N_AGENTS, "distance_budget": DISTANCE_BUDGET}
    drl, drl_collisions = rollouts(env_settings,
                                   lambda env, obs: trainer.actor.greedy_actions(obs, env.safe_headings()))
    rss, _ = rollouts(env_settings, random_safe_search(seed=0))

    summary = (f"greedy DRL {drl.mean():.3f} vs random safe search {rss.mean():.3f} mean final water "
               f"uncertainty; DRL collisions {drl_collisions.tolist()} ({trained})")
    print(summary)  # shown with pytest -rP or -s
    # 0.75 sits above the worst seed tried, with room for another CPU's arithmetic
    assert drl.mean() <= 0.75 * rss.mean(), summary
    assert drl_collisions.sum() <= EVAL_EPISODES // 2, summary  # rare: < 1% of the 62 moves of an episode


# The distributed stack, as `lakefleet up` starts it with its defaults (ego network, masks, n-step, teacher):
# the same small lake, real processes (learner, one shard, one actor) until the learner made
# DISTRIBUTED_UPDATES updates (a budget in work: a loaded machine takes longer, not fewer), then its final
# checkpoint against random safe search from the same starts. 1,876 updates (a 45-s run on a 2-core machine)
# left 0.183 against the bar of 0.49; the budget keeps most of that margin.
DISTRIBUTED_UPDATES = 1200
HANG_S = 900  # bounds a hang only


@pytest.mark.slow
def test_distributed_stack_learns_to_beat_random_safe_search(tmp_path: Path) -> None:
    import subprocess
    import sys

    from learner.checkpoint import latest_checkpoint

    lake = small_lake_map(tmp_path / "small_lake.npy")
    run_dir = tmp_path / "run"
    settings = [f"env.map='{lake}'", f"env.n_agents={N_AGENTS}", f"env.distance_budget={DISTANCE_BUDGET}",
                "replay.min_fill=500", "distributed.status_period_s=1.0", "seed=0"]
    command = [sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--updates",
               str(DISTRIBUTED_UPDATES), "--actors", "1", "--shards", "1", "--rerun", "off"]
    for setting in settings:
        command += ["--set", setting]
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run(command, cwd=repo, capture_output=True, text=True, timeout=HANG_S)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    final = latest_checkpoint(run_dir / "checkpoints")
    assert final is not None, "the learner wrote no checkpoint"

    from evaluation.policies import make_policy

    env_settings = {"map": str(lake), "n_agents": N_AGENTS, "distance_budget": DISTANCE_BUDGET}
    policy = make_policy(f"drl:{final}", LakeEnv(**env_settings).settings)
    drl, drl_collisions = rollouts(env_settings, lambda env, obs: policy.act(env, obs))
    rss, _ = rollouts(env_settings, random_safe_search(seed=0))
    updates = torch.load(final, weights_only=True)["learner"]["updates"]
    assert updates >= DISTRIBUTED_UPDATES  # the final checkpoint holds the whole budget
    summary = (f"distributed greedy DRL {drl.mean():.3f} vs random safe search {rss.mean():.3f} mean final "
               f"water uncertainty; DRL collisions {drl_collisions.tolist()} ({updates} updates)")
    print(summary)
    assert drl.mean() <= 0.75 * rss.mean(), summary
    assert drl_collisions.sum() == 0, summary  # the policy only takes headings that keep it on water
