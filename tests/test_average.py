"""The moving average of the online weights (``learner.average_horizon``): against a hand-written average of
the weights a twin learner without it passes through, in policy files, kept policies and checkpoints."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from common.config import LearnerConfig, NetworkConfig
from common.policy_file import load_policy
from learner.checkpoint import PolicyKeeper, list_policies, load_checkpoint, save_checkpoint
from learner.update import DQNLearner

SHAPE = (4, 12, 10)
NET = NetworkConfig(kind="paper", hidden=32)


def _learner(seed: int = 0, **settings: object) -> DQNLearner:
    return DQNLearner(NET, LearnerConfig(**settings), SHAPE, seed=seed)


def _batch(seed: int, n: int = 16) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"obs": rng.random((n, *SHAPE), dtype=np.float32), "actions": rng.integers(0, 8, n),
            "rewards": rng.normal(size=n).astype(np.float32),
            "next_obs": rng.random((n, *SHAPE), dtype=np.float32),
            "discounts": np.full(n, 0.9, np.float32), "weights": np.ones(n, np.float32)}


def _arrays(network: torch.nn.Module) -> dict[str, np.ndarray]:
    return {name: p.detach().double().numpy().copy() for name, p in network.named_parameters()}


def test_the_average_follows_a_hand_written_moving_average_and_leaves_training_alone() -> None:
    horizon, steps = 3, 7
    averaging, plain = _learner(average_horizon=horizon), _learner(average_horizon=0)
    reference: dict[str, np.ndarray] = {}
    for t in range(1, steps + 1):
        batch = _batch(seed=t)
        averaging.update(**batch)
        plain.update(**batch)
        weights = _arrays(plain.online)
        step = max(1.0 / horizon, 1.0 / t)  # t = 1 copies; t = 2, 3: the plain mean; then 1/3
        reference = weights if t == 1 else {k: reference[k] + step * (weights[k] - reference[k]) for k in weights}
    # the average does not touch what is trained: the online weights are the twin's, bit for bit
    for name, value in _arrays(averaging.online).items():
        np.testing.assert_array_equal(value, _arrays(plain.online)[name])
    averaged = _arrays(averaging.averaged)
    for name, value in reference.items():
        np.testing.assert_allclose(averaged[name], value, rtol=1e-5, atol=1e-6)
    # positive control: after steps past the first the average is not the online weights
    online = _arrays(averaging.online)
    assert max(np.abs(averaged[k] - online[k]).max() for k in online) > 1e-4
    assert plain.averaged is None and plain.policy_network() is plain.online


def test_policy_files_hold_the_average_and_kept_policies_keep_the_online_weights_beside(tmp_path) -> None:
    learner = _learner(average_horizon=4)
    for t in range(5):
        learner.update(**_batch(seed=t))
    started = time.monotonic()
    keeper = PolicyKeeper(tmp_path / "avg", every_minutes=1.0, started=started)
    path = keeper.maybe_keep(learner, started + 61.0, {"note": "x"})  # a minute of training later
    assert path is not None and path.name == "minute-0001.0.pt"
    assert [p.name for _, p in list_policies(tmp_path / "avg")] == ["minute-0001.0.pt"]  # not the online twin
    kept, online = load_policy(path), load_policy(tmp_path / "avg" / "minute-0001.0-online.pt")
    for name, tensor in learner.averaged.state_dict().items():
        assert torch.equal(kept["weights"][name], tensor.half().float())
        assert torch.equal(online["weights"][name], learner.online.state_dict()[name].half().float())
    assert online["extra"]["updates"] == kept["extra"]["updates"] == 5
    # without the average: one file, the online weights (positive control of the two above)
    plain = _learner(average_horizon=0)
    for t in range(5):
        plain.update(**_batch(seed=t))
    started = time.monotonic()
    path = PolicyKeeper(tmp_path / "plain", 1.0, started).maybe_keep(plain, started + 61.0, {})
    assert sorted(p.name for p in (tmp_path / "plain").iterdir()) == ["minute-0001.0.pt"]
    for name, tensor in plain.online.state_dict().items():
        assert torch.equal(load_policy(path)["weights"][name], tensor.half().float())


def test_a_checkpoint_restores_the_average_and_acts_with_it(tmp_path) -> None:
    a = _learner(average_horizon=5)
    for t in range(4):
        a.update(**_batch(seed=t))
    path = save_checkpoint(tmp_path / "a.pt", a)
    b = _learner(seed=9, average_horizon=5)
    load_checkpoint(path, b)
    for name, tensor in a.averaged.state_dict().items():
        assert torch.equal(b.averaged.state_dict()[name], tensor)
        assert torch.equal(load_policy(path)["weights"][name], tensor)  # a checkpoint acts with its average
    batch = _batch(seed=20)
    a.update(**batch)
    b.update(**batch)  # and the restored one goes on averaging as the original does
    for name, tensor in a.averaged.state_dict().items():
        assert torch.equal(b.averaged.state_dict()[name], tensor)
    # a checkpoint written without the average: the average starts at its online weights
    plain = _learner(average_horizon=0)
    plain.update(**_batch(seed=1))
    older = save_checkpoint(tmp_path / "plain.pt", plain)
    c = _learner(seed=3, average_horizon=5)
    load_checkpoint(older, c)
    for name, tensor in plain.online.state_dict().items():
        assert torch.equal(c.averaged.state_dict()[name], tensor)
        assert torch.equal(load_policy(older)["weights"][name], tensor)


def test_average_horizon_is_checked_by_name() -> None:
    assert LearnerConfig(average_horizon=0).average_horizon == 0  # positive controls
    assert LearnerConfig(average_horizon=20_000).average_horizon == 20_000
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="average_horizon"):
            LearnerConfig(average_horizon=bad)
