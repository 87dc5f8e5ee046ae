"""``drlH:PATH``, the network with an H-step look-ahead (``evaluation.policies.NetworkRollout``), against a
slow twin written from its definition: every boat's every heading played on ``LakeEnv.clone()``, the network
read from full observations, one heading at a time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.config import LearnerConfig, NetworkConfig
from evaluation.policies import (
    NetworkRollout,
    check_spec,
    make_policy,
    network_spec,
    policy_label,
    policy_labels,
)
from evaluation.scenarios import load_scenarios
from learner import checkpoint
from learner.update import DQNLearner
from tests.test_evaluation import mission_env, small_file  # noqa: F401 - the fixture

GAMMA = 0.7  # not the default, so that a policy reading the wrong discount fails


def network_file(env, tmp_path, mask_unsafe: bool = True):
    obs_shape = tuple(env.observation_space.shape[1:])
    learner = DQNLearner(NetworkConfig(kind="ego", hidden=16, mask_unsafe=mask_unsafe),
                         LearnerConfig(gamma=GAMMA, average_horizon=0), obs_shape, seed=3)
    path = checkpoint.save_checkpoint(tmp_path / "checkpoint_000000001.pt", learner,
                                      {"config": {"learner": {"gamma": GAMMA}}})
    learner.online.set_noise(False)
    return path, learner.online


def twin_scores(env, network, horizon: int, mask_unsafe: bool) -> np.ndarray:
    """The look-ahead's scores by their definition, on clones of the live env."""
    import torch

    def q_of(e):
        with torch.no_grad():
            q = network(torch.from_numpy(e.state.observations(e._index)[0])).numpy().astype(np.float64)
        safe = e.safe_headings()
        if mask_unsafe:
            q = np.where(safe | ~safe.any(axis=1, keepdims=True), q, -np.inf)
        return q

    n = env.settings.n_agents
    own = q_of(env).argmax(axis=1)
    safe_now = env.safe_headings()
    out = np.full((n, 8), -np.inf)
    for boat in range(n):
        for heading in range(8):
            if mask_unsafe and not safe_now[boat, heading]:
                continue
            clone = env.clone()
            actions = own.copy()
            actions[boat] = heading
            total, discount = 0.0, 1.0
            for t in range(horizon):
                _, _, terminated, truncated, info = clone.step(actions)
                total += discount * info["rewards"][boat]
                discount *= GAMMA
                if terminated or truncated:
                    break
                q = q_of(clone)
                if t == horizon - 1:
                    total += discount * q[boat].max()
                actions = q.argmax(axis=1)
            out[boat, heading] = total
    return out


@pytest.mark.parametrize(("model", "horizon", "mask_unsafe"),
                         [("gp", 1, True), ("gp", 4, True), ("legacy", 3, True), ("legacy", 2, False)])
def test_look_ahead_scores_every_heading_as_its_slow_twin(small_file, tmp_path, model, horizon, mask_unsafe):  # noqa: F811
    scenarios = load_scenarios(small_file)
    env = mission_env(scenarios, 0, model=model)
    path, network = network_file(env, tmp_path, mask_unsafe)
    policy = NetworkRollout(path, env.settings, horizon, kernel_cutoff=None)  # exact rollouts, as the twin's
    assert policy.gamma == GAMMA
    policy.reset(env, np.random.default_rng(0))
    rng = np.random.default_rng(5)
    checked = 0
    while not env.done:
        left = env.settings.max_steps - env.steps
        if env.steps % 4 == 0 or left <= horizon:  # some states, and every one where the horizon is cut
            got, want = policy.scores(env), twin_scores(env, network, horizon, mask_unsafe)
            np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
            np.testing.assert_allclose(got[np.isfinite(got)], want[np.isfinite(want)], rtol=1e-6, atol=1e-6)
            np.testing.assert_array_equal(policy.act(env, None), want.argmax(axis=1))
            checked += 1
            # positive control: the scores tell headings apart (not one constant the twin would share)
            assert len(np.unique(np.round(want[np.isfinite(want)], 6))) > 3
        safe = env.safe_headings()
        env.step(np.array([rng.choice(np.flatnonzero(s)) for s in safe]))
    assert checked >= 6


def test_look_ahead_chooses_a_safe_heading_and_reads_no_other_discount(small_file, tmp_path):  # noqa: F811
    """Masked headings are never chosen; a file without its run's config is scored with the default discount."""
    scenarios = load_scenarios(small_file)
    env = mission_env(scenarios, 1, model="legacy")
    obs_shape = tuple(env.observation_space.shape[1:])
    learner = DQNLearner(NetworkConfig(kind="ego", hidden=16), LearnerConfig(average_horizon=0), obs_shape, seed=1)
    path = checkpoint.save_policy(tmp_path / "bare.pt", learner)
    policy = make_policy(f"drl2:{path}", env.settings)
    assert isinstance(policy, NetworkRollout) and policy.gamma == LearnerConfig().gamma
    policy.reset(env, np.random.default_rng(0))
    while not env.done:
        chosen = policy.act(env, None)
        assert env.safe_headings()[np.arange(len(chosen)), chosen].all()
        env.step(chosen)
    assert env.state.collisions.sum() == 0
    assert policy.report()["fleet_steps"] > 0


def test_look_ahead_specs_are_parsed_and_bad_ones_refused(small_file, tmp_path):  # noqa: F811
    assert network_spec("drl:a.pt") == (0, "a.pt")
    assert network_spec("drl12:pretrained") == (12, "pretrained")
    assert network_spec("greedy") is None and network_spec("drl5:") is None
    assert policy_label("drl5:runs/x/minute-0060.0.pt") == "drl5"
    assert policy_labels(["drl5:a/policy.pt", "drl5:b/other.pt", "drl:a/policy.pt"]) == [
        "drl5:policy", "drl5:other", "drl"]
    for bad in ("drl0:pretrained", "drl5:", "drlx:pretrained", "drl-5:pretrained"):
        with pytest.raises(ValueError, match="unknown policy"):
            check_spec(bad)
    check_spec("drl5:pretrained")  # positive control
    settings = load_scenarios(small_file).settings()
    with pytest.raises(ValueError, match="drl:"):
        make_policy("drl3:/nonexistent/checkpoint.pt", settings)
    with pytest.raises(ValueError, match="at least 1 step"):
        NetworkRollout("unused.pt", settings, 0)


def test_evaluate_plays_a_look_ahead_policy_beside_the_network(small_file, tmp_path):  # noqa: F811
    import argparse

    from evaluation import harness

    env = mission_env(load_scenarios(small_file))
    path, _ = network_file(env, tmp_path)
    parser = argparse.ArgumentParser()
    harness.add_arguments(parser)
    out = tmp_path / "eval"
    assert harness.run(parser.parse_args(["--policies", f"drl:{path},drl3:{path}", "--scenarios", str(small_file),
                                          "--out", str(out), "--workers", "1", "--quiet"])) == 0
    missions = json.loads((out / "missions.json").read_text())
    assert sorted({m["policy"] for m in missions}) == ["drl", "drl3"]
    assert all(m["collisions"] == 0 and m["steps"] == 25 for m in missions)
    assert {m["report"].get("horizon") for m in missions} == {None, 3}


def test_bench_learning_plays_each_kept_policy_with_and_without_the_search(small_file, tmp_path):  # noqa: F811
    """``lakefleet bench learning --search H --skip-training``: every kept policy gives a ``drl`` and a ``drlH``
    row, each equal to that spec's own evaluation on the same missions."""
    import argparse
    import csv

    from bench import learning

    env = mission_env(load_scenarios(small_file))
    path, _ = network_file(env, tmp_path)
    out = tmp_path / "bench"
    (out / "run" / "policies").mkdir(parents=True)
    for minute in ("0005.0", "0010.0"):
        (out / "run" / "policies" / f"minute-{minute}.pt").write_bytes(path.read_bytes())
    parser = argparse.ArgumentParser()
    learning.add_arguments(parser)
    args = parser.parse_args(["--out", str(out), "--scenarios", str(small_file), "--skip-training", "--search", "2"])
    learning.run(args)
    with (out / "curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["policy"], r["minute"]) for r in rows[:4]] == [("drl", "5.0"), ("drl", "10.0"), ("drl2", "5.0"),
                                                               ("drl2", "10.0")]
    scenarios = load_scenarios(small_file)
    for name, row in (("drl", rows[0]), ("drl2", rows[2])):
        alone = learning.evaluate_spec(f"{name}:{path}", scenarios, scenarios.model)
        assert float(row["uncertainty_mean"]) == pytest.approx(alone["uncertainty_mean"], rel=1e-12)
    assert rows[0]["uncertainty_mean"] != rows[2]["uncertainty_mean"]  # the search changed the play
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["search"] == 2 and summary["searched_final_uncertainty"] == float(rows[3]["uncertainty_mean"])
    with pytest.raises(ValueError, match="--search"):
        learning.run(parser.parse_args(["--out", str(out), "--scenarios", str(small_file), "--skip-training",
                                        "--search", "-1"]))


def test_bench_baselines_leave_out_every_network_row(tmp_path):
    """``--baselines SUMMARY.csv`` takes the planners' rows; the network's, searched or not, are measured by the
    bench itself."""
    from bench.learning import read_baselines

    summary = tmp_path / "summary.csv"
    summary.write_text("policy,uncertainty_mean\nrh10,0.0382\ngreedy,0.0605\ndrl,0.0409\ndrl5,0.0363\n"
                       "drl10:pretrained,0.0338\nga,0.058\n")
    assert sorted(read_baselines(summary)) == ["ga", "rh10"]
