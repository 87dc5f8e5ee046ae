"""The DQN update against a slow per-transition reference, the target copy, saving and checkpoints."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch

from common.config import LearnerConfig, NetworkConfig
from common.lake.obs import LakeGeometry, build_observations
from common.network import QNetwork, noise_off
from common.protocol.transition import TransitionBatch
from learner.checkpoint import (
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)
from learner.update import DQNLearner

SHAPE = (4, 12, 10)
NET = NetworkConfig(kind="paper", hidden=32, noise_in="all")  # noise in every layer: the references' hardest case


def _learner(seed: int = 0, network: NetworkConfig = NET, shape: tuple[int, int, int] = SHAPE,
             **settings: object) -> DQNLearner:
    return DQNLearner(network, LearnerConfig(**settings), shape, seed=seed)


def _batch(n: int = 40, seed: int = 1, terminal: bool = False) -> dict[str, np.ndarray]:
    """40 transitions: the update's noisy layers form their weights, the one-by-one reference does not."""
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.random((n, *SHAPE), dtype=np.float32),
        "actions": rng.integers(0, 8, n),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_obs": rng.random((n, *SHAPE), dtype=np.float32),
        "discounts": np.zeros(n, np.float32) if terminal else np.full(n, 0.99, np.float32),
        "weights": rng.uniform(0.2, 1.0, n).astype(np.float32),
    }


def _frozen_copies(learner: DQNLearner) -> tuple[QNetwork, QNetwork]:
    """Online and target nets carrying the noise sample that the learner's next update will draw."""
    online, target = copy.deepcopy(learner.online), copy.deepcopy(learner.target)
    generator = torch.Generator().set_state(learner.generator.get_state())
    online.reset_noise(generator)
    target.reset_noise(generator)
    return online, target


def _reference_td(online: QNetwork, target: QNetwork, batch: dict[str, np.ndarray],
                  double: bool, next_safe: np.ndarray | None = None) -> np.ndarray:
    """TD errors one transition at a time, in plain python; the max over the headings of ``next_safe[i]``
    (every heading when None or when none is safe)."""
    tds = []
    with torch.no_grad():
        for i in range(len(batch["actions"])):
            s = torch.from_numpy(batch["obs"][i : i + 1])
            s_next = torch.from_numpy(batch["next_obs"][i : i + 1])
            q_next_target = target(s_next)[0]
            allowed = [h for h in range(8) if next_safe is None or not next_safe[i].any() or next_safe[i, h]]
            if double:
                q_next_online = online(s_next)[0]
                best = max(allowed, key=lambda h: float(q_next_online[h]))
                bootstrap = float(q_next_target[best])
            else:
                bootstrap = max(float(q_next_target[h]) for h in allowed)
            y = float(batch["rewards"][i]) + float(batch["discounts"][i]) * bootstrap
            tds.append(float(online(s)[0, int(batch["actions"][i])]) - y)
    return np.array(tds)


@pytest.mark.parametrize("double", [True, False])
def test_td_and_priorities_match_the_reference(double: bool) -> None:
    learner = _learner(double_dqn=double)
    learner.update(**_batch(seed=5))  # move away from the initial weights first
    batch = _batch()
    online, target = _frozen_copies(learner)
    td = _reference_td(online, target, batch, double)
    result = learner.update(**batch)
    assert result.abs_td.dtype == np.float64 and result.abs_td.shape == (40,)
    np.testing.assert_allclose(result.abs_td, np.abs(td), rtol=1e-4, atol=1e-5)
    assert result.mean_abs_td == pytest.approx(np.abs(td).mean(), rel=1e-4)
    # the two targets really differ on these nets, so each test pins its own rule
    other = _reference_td(online, target, batch, not double)
    assert not np.allclose(td, other)


@pytest.mark.parametrize("double", [True, False])
def test_target_maximises_over_the_safe_headings_only(double: bool) -> None:
    learner = _learner(double_dqn=double)
    learner.update(**_batch(seed=5))
    batch = _batch()
    rng = np.random.default_rng(9)
    next_safe = rng.random((40, 8)) < 0.4
    next_safe[:3] = False  # a boat with no safe heading: the max runs over every heading
    online, target = _frozen_copies(learner)
    td = _reference_td(online, target, batch, double, next_safe)
    result = learner.update(**batch, next_safe=next_safe)
    np.testing.assert_allclose(result.abs_td, np.abs(td), rtol=1e-4, atol=1e-5)
    assert not np.allclose(td, _reference_td(online, target, batch, double))  # the masks mattered


def _reference_munchausen_td(online: QNetwork, target: QNetwork, batch: dict[str, np.ndarray], alpha: float,
                             tau: float, clip: float, safe: np.ndarray,
                             next_safe: np.ndarray) -> tuple[np.ndarray, list]:
    """Munchausen TD errors one transition at a time with python floats (Vieillard et al. 2020, Eq. 2 with the
    log-policy clipped to [clip, 0]), the softmax over the safe headings only; also each clipped bonus's raw value."""
    def log_policy(q: list[float], allowed: list[int]) -> dict[int, float]:
        top = max(q[h] / tau for h in allowed)
        log_z = top + math.log(sum(math.exp(q[h] / tau - top) for h in allowed))
        return {h: q[h] / tau - log_z for h in allowed}

    tds, raw = [], []
    with torch.no_grad():
        for i in range(len(batch["actions"])):
            s = torch.from_numpy(batch["obs"][i : i + 1])
            s_next = torch.from_numpy(batch["next_obs"][i : i + 1])
            q_next = [float(v) for v in target(s_next)[0]]
            allowed_next = [h for h in range(8) if not next_safe[i].any() or next_safe[i, h]]
            log_pi_next = log_policy(q_next, allowed_next)
            soft = sum(math.exp(log_pi_next[h]) * (q_next[h] - tau * log_pi_next[h]) for h in allowed_next)
            q_now = [float(v) for v in target(s)[0]]
            a = int(batch["actions"][i])
            allowed = [h for h in range(8) if not safe[i].any() or safe[i, h]]
            # the replay holds only headings taken, and a taken heading is safe (or none was)
            assert a in allowed
            raw.append(tau * log_policy(q_now, allowed)[a])
            bonus = alpha * min(0.0, max(clip, raw[-1]))
            y = float(batch["rewards"][i]) + bonus + float(batch["discounts"][i]) * soft
            tds.append(float(online(s)[0, a]) - y)
    return np.array(tds), raw


@pytest.mark.parametrize(("tau", "clip"), [(0.03, -0.05), (0.3, -0.6)])
def test_munchausen_td_matches_the_reference(tau: float, clip: float) -> None:
    learner = _learner(munchausen=0.9, munchausen_tau=tau, munchausen_clip=clip)
    learner.update(**_batch(seed=5))
    batch = _batch()
    rng = np.random.default_rng(9)
    safe, next_safe = rng.random((40, 8)) < 0.5, rng.random((40, 8)) < 0.4
    safe[np.arange(40), batch["actions"]] = True
    safe[:2], next_safe[:3] = False, False  # no safe heading: the softmax runs over every heading
    online, target = _frozen_copies(learner)
    td, raw = _reference_munchausen_td(online, target, batch, 0.9, tau, clip, safe, next_safe)
    result = learner.update(**batch, safe=safe, next_safe=next_safe)
    np.testing.assert_allclose(result.abs_td, np.abs(td), rtol=1e-4, atol=1e-5)
    assert any(r < clip for r in raw) and any(clip < r < 0 for r in raw)  # the clip bit and let pass
    # positive control: the plain double-DQN target gives other TD errors on the same nets and batch
    assert not np.allclose(td, _reference_td(online, target, batch, True, next_safe), atol=1e-3)


def test_munchausen_settings_are_checked_by_name() -> None:
    for name, value in (("munchausen", 1.5), ("munchausen", -0.1), ("munchausen_tau", 0.0),
                        ("munchausen_clip", 0.0)):
        with pytest.raises(ValueError, match=name):
            LearnerConfig(**{name: value})
    LearnerConfig(munchausen=0.9, munchausen_tau=0.03, munchausen_clip=-1.0)  # the paper's values pass


QNET = dataclasses.replace(NET, quantiles=5)


def _reference_quantile_update(online: QNetwork, target: QNetwork, batch: dict[str, np.ndarray], double: bool,
                               next_safe: np.ndarray) -> tuple[np.ndarray, float]:
    """QR-DQN one transition at a time in python floats (Dabney et al. 2018, quantile Huber loss with kappa 1):
    the TD error of the means and the importance-weighted loss."""
    tds, losses = [], []
    with torch.no_grad():
        for i in range(len(batch["actions"])):
            s = torch.from_numpy(batch["obs"][i : i + 1])
            s_next = torch.from_numpy(batch["next_obs"][i : i + 1])
            z = [float(v) for v in online.quantile_values(*online.inputs(s))[0, int(batch["actions"][i])]]
            n = len(z)
            z_next = target.quantile_values(*target.inputs(s_next))[0]
            chooser = online.quantile_values(*online.inputs(s_next))[0] if double else z_next
            allowed = [h for h in range(8) if not next_safe[i].any() or next_safe[i, h]]
            best = max(allowed, key=lambda h: sum(float(v) for v in chooser[h]) / n)
            y = [float(batch["rewards"][i]) + float(batch["discounts"][i]) * float(v) for v in z_next[best]]
            loss = 0.0
            for j in range(n):
                level = (2 * j + 1) / (2 * n)
                for k in range(n):
                    u = y[k] - z[j]
                    huber = 0.5 * u * u if abs(u) <= 1 else abs(u) - 0.5
                    loss += abs(level - (1.0 if u < 0 else 0.0)) * huber / n
            losses.append(float(batch["weights"][i]) * loss)
            tds.append(sum(z) / n - sum(y) / n)
    return np.array(tds), float(np.mean(losses))


@pytest.mark.parametrize("double", [True, False])
def test_quantile_td_and_loss_match_the_reference(double: bool) -> None:
    learner = _learner(network=QNET, double_dqn=double)
    learner.update(**_batch(seed=5))
    batch = _batch()
    batch["rewards"] *= 3.0  # target quantiles on both sides of the Huber threshold
    rng = np.random.default_rng(9)
    next_safe = rng.random((40, 8)) < 0.4
    next_safe[:3] = False  # no safe heading: every heading is allowed
    online, target = _frozen_copies(learner)
    td, loss = _reference_quantile_update(online, target, batch, double, next_safe)
    result = learner.update(**batch, next_safe=next_safe)
    np.testing.assert_allclose(result.abs_td, np.abs(td), rtol=1e-4, atol=1e-5)
    assert result.loss == pytest.approx(loss, rel=1e-4)
    # positive controls: the other chooser, and the expected-value loss on the same means, differ
    other_td, other_loss = _reference_quantile_update(online, target, batch, not double, next_safe)
    assert not np.allclose(td, other_td, atol=1e-3)
    assert loss != pytest.approx(np.mean(batch["weights"] * td**2), rel=1e-2)


def test_quantile_head_adds_the_margin_loss_of_the_means() -> None:
    """With demonstrations, the loss is the reference quantile loss plus demo_weight * J_E of the means."""
    learner = _learner(network=QNET, demo_weight=0.7, margin=0.8)
    learner.update(**_batch(seed=5))
    batch = _batch()
    rng = np.random.default_rng(4)
    safe = rng.random((40, 8)) < 0.6
    safe[np.arange(40), batch["actions"]] = True
    demo = rng.random(40) < 0.5
    online, target = _frozen_copies(learner)
    _, quantile_loss = _reference_quantile_update(online, target, batch, True, np.ones((40, 8), bool))
    with torch.no_grad():
        q = online(torch.from_numpy(batch["obs"])).numpy()
    terms = [max(q[i, h] + (0.0 if h == a else 0.8) for h in range(8) if safe[i, h]) - q[i, a] if demo[i] else 0.0
             for i, a in enumerate(int(x) for x in batch["actions"])]
    assert max(terms) > 0  # not vacuous
    expected = quantile_loss + 0.7 * np.mean(batch["weights"] * np.array(terms))
    assert learner.update(**batch, safe=safe, demo=demo).loss == pytest.approx(expected, rel=1e-4)


def test_quantile_head_learns_the_quantiles_of_a_random_reward() -> None:
    """One state, terminal transitions, reward 4 in two of every ten and 0 otherwise: each output settles
    where the expected quantile Huber loss of its level is lowest under that two-point law, found here by a
    grid search (levels 0.1-0.9 miss the law's step at 0.8, so each minimum is unique)."""
    learner = _learner(network=dataclasses.replace(QNET, noisy=False), lr=3e-3)
    obs = np.repeat(np.random.default_rng(2).random((1, *SHAPE), dtype=np.float32), 10, axis=0)
    rewards = np.array([4.0] * 2 + [0.0] * 8, np.float32)
    for _ in range(120):
        learner.update(obs, np.zeros(10, np.int64), rewards, obs, np.zeros(10, np.float32), np.ones(10, np.float32))
    with torch.no_grad():
        learned = learner.online.quantile_values(*learner.online.inputs(torch.from_numpy(obs[:1])))[0, 0].numpy()
    grid = np.linspace(-1.0, 5.0, 6001)

    def expected_loss(level: float, value: np.ndarray) -> np.ndarray:
        total = np.zeros_like(value)
        for reward, p in ((0.0, 0.8), (4.0, 0.2)):
            u = reward - value
            huber = np.where(np.abs(u) <= 1, 0.5 * u**2, np.abs(u) - 0.5)
            total += p * np.abs(level - (u < 0)) * huber
        return total

    oracle = np.array([grid[np.argmin(expected_loss(level, grid))] for level in (2 * np.arange(5) + 1) / 10])
    assert oracle[-1] - oracle[0] > 3.0  # the law's spread is large: a head learning the mean cannot pass
    np.testing.assert_allclose(learned, oracle, atol=0.05)


def test_distributional_head_settings_are_checked_by_name() -> None:
    for value in (1, -2, 2.5, "8", 257):
        with pytest.raises(ValueError, match="quantiles"):
            NetworkConfig(quantiles=value)
    NetworkConfig(quantiles=0)
    NetworkConfig(quantiles=32)  # the positive controls
    with pytest.raises(ValueError, match="munchausen"):
        _learner(network=QNET, munchausen=0.9)
    _learner(network=QNET)


def test_large_margin_loss_on_demonstrations_matches_dqfd() -> None:
    learner = _learner(demo_weight=0.7, margin=0.8)
    learner.update(**_batch(seed=5))
    batch = _batch()
    rng = np.random.default_rng(4)
    safe = rng.random((40, 8)) < 0.6
    safe[np.arange(40), batch["actions"]] = True  # a demonstrated heading is a safe one
    demo = rng.random(40) < 0.5
    online, target = _frozen_copies(learner)
    td = _reference_td(online, target, batch, double=True)
    with torch.no_grad():
        q = online(torch.from_numpy(batch["obs"])).numpy()
    margin_terms = []
    for i in range(40):
        a = int(batch["actions"][i])
        best = max(q[i, h] + (0.0 if h == a else 0.8) for h in range(8) if safe[i, h])
        margin_terms.append(best - q[i, a] if demo[i] else 0.0)
    expected = np.mean(batch["weights"] * td**2) + 0.7 * np.mean(batch["weights"] * np.array(margin_terms))
    assert np.array(margin_terms).max() > 0  # the term is not vacuous on these nets
    result = learner.update(**batch, safe=safe, demo=demo)
    assert result.loss == pytest.approx(expected, rel=1e-4)
    plain = _learner(demo_weight=0.0)
    plain.update(**_batch(seed=5))
    assert plain.update(**batch, safe=safe, demo=demo).loss == pytest.approx(np.mean(batch["weights"] * td**2),
                                                                             rel=1e-4)


@pytest.mark.parametrize("updates", [0, 3, 10, 25])
def test_demo_decay_steps_like_a_constant_weight_of_the_linear_schedule(updates: int) -> None:
    """After ``u`` updates with ``demo_decay=D``, one step equals a step with the constant weight
    ``w * max(0, 1 - u / D)``, written here by hand (0 once ``u >= D``): same loss, same weights after."""
    batch = _batch(seed=3)
    rng = np.random.default_rng(6)
    safe = rng.random((40, 8)) < 0.6
    safe[np.arange(40), batch["actions"]] = True
    demo = rng.random(40) < 0.5
    expected_weight = 0.7 * max(0.0, 1.0 - updates / 10)

    def stepped(**settings: object) -> tuple[DQNLearner, float]:
        learner = _learner(margin=0.8, **settings)
        learner.update(**_batch(seed=5))
        learner.updates = updates  # where the schedule stands; the nets and Adam are the same in both
        return learner, learner.update(**batch, safe=safe, demo=demo).loss

    decayed, decayed_loss = stepped(demo_weight=0.7, demo_decay=10)
    constant, constant_loss = stepped(demo_weight=expected_weight)
    assert decayed_loss == pytest.approx(constant_loss, rel=1e-6)
    assert _same(decayed.online, constant.online)
    # positive control: the margin term moves this step, so a wrong weight would show
    other, other_loss = stepped(demo_weight=expected_weight + 0.3)
    assert other_loss != pytest.approx(constant_loss, rel=1e-6) and not _same(other.online, constant.online)


def test_demo_decay_must_be_a_non_negative_integer() -> None:
    with pytest.raises(ValueError, match="demo_decay"):
        LearnerConfig(demo_decay=-1)
    with pytest.raises(ValueError, match="demo_decay"):
        LearnerConfig(demo_decay=2.5)


@pytest.mark.parametrize("updates", [0, 4, 10, 25])
def test_lr_decay_steps_like_adam_at_the_linear_schedules_rate(updates: int) -> None:
    """After ``u`` updates with ``lr_decay=D``, one step equals Adam's step at the rate
    ``1e-3 + (1e-4 - 1e-3) * min(1, u / D)``, written here by hand, set on a constant-rate learner's optimizer."""
    batch = _batch(seed=3)
    expected_lr = 1e-3 + (1e-4 - 1e-3) * min(1.0, updates / 10)

    def stepped(lr: float | None, **settings: object) -> DQNLearner:
        learner = _learner(lr=1e-3, **({"lr_decay": 0} | settings))  # constant unless the call decays it
        learner.update(**_batch(seed=5))  # Adam's moments are the same in both
        learner.updates = updates
        if lr is not None:
            for group in learner.optimizer.param_groups:
                group["lr"] = lr
        learner.update(**batch)
        return learner

    decayed = stepped(None, lr_decay=10, lr_end=1e-4)
    assert _same(decayed.online, stepped(expected_lr).online)
    # positive control: another rate moves the weights elsewhere
    assert not _same(decayed.online, stepped(expected_lr * 1.5).online)


def test_lr_schedule_settings_are_checked_by_name() -> None:
    assert LearnerConfig(lr_decay=100, lr_end=1e-5).lr_end == 1e-5  # positive control
    with pytest.raises(ValueError, match="lr_decay"):
        LearnerConfig(lr_decay=-1)
    with pytest.raises(ValueError, match="lr_end"):
        LearnerConfig(lr_end=0.0)


def test_a_falling_rate_must_not_rise() -> None:
    """With the schedule on (the default), an ``lr`` set below ``lr_end`` alone is refused by name rather than
    left to climb to ``lr_end``; a constant rate or an ``lr_end`` set with it is accepted."""
    with pytest.raises(ValueError, match=r"lr_end: must be <= lr \(5e-05\)"):
        LearnerConfig(lr=5e-5)
    assert LearnerConfig(lr=5e-5, lr_decay=0).lr == 5e-5  # positive controls
    assert LearnerConfig(lr=5e-5, lr_end=1e-5).lr_end == 1e-5
    assert LearnerConfig(lr=1e-4).lr_end == 1e-4  # deploy/paper.toml's lr equals the default lr_end


def test_weighted_mse_loss_is_mean_of_weight_times_square() -> None:
    learner = _learner()
    batch = _batch()
    td = _reference_td(*_frozen_copies(learner), batch, double=True)
    result = learner.update(**batch)
    assert result.loss == pytest.approx(np.mean(batch["weights"] * td**2), rel=1e-4)


def test_huber_loss_option() -> None:
    learner = _learner(loss="huber")
    batch = _batch()
    batch["rewards"] *= 3.0  # some |td| above 1, some below
    td = _reference_td(*_frozen_copies(learner), batch, double=True)
    assert np.any(np.abs(td) > 1) and np.any(np.abs(td) < 1)
    huber = np.where(np.abs(td) <= 1, 0.5 * td**2, np.abs(td) - 0.5)
    result = learner.update(**batch)
    assert result.loss == pytest.approx(np.mean(batch["weights"] * huber), rel=1e-4)


def test_zero_discount_does_not_bootstrap() -> None:
    learner = _learner()
    batch = _batch(terminal=True)
    online, _ = _frozen_copies(learner)
    with torch.no_grad():
        actions = torch.from_numpy(batch["actions"])[:, None]
        q = online(torch.from_numpy(batch["obs"])).gather(1, actions)[:, 0]
    result = learner.update(**batch)
    np.testing.assert_allclose(result.abs_td, np.abs(q.numpy() - batch["rewards"]), rtol=1e-5, atol=1e-6)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    pairs = zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    return all(torch.equal(x, y) for x, y in pairs)


def test_target_is_copied_every_target_update_updates_and_not_before() -> None:
    learner = _learner(target_update=3, lr=1e-3)
    initial = copy.deepcopy(learner.target)
    batch = _batch()
    for _ in range(2):
        learner.update(**batch)
        assert _same(learner.target, initial) and not _same(learner.target, learner.online)
    learner.update(**batch)
    assert learner.updates == 3 and _same(learner.target, learner.online)
    copied = copy.deepcopy(learner.target)
    learner.update(**batch)
    assert _same(learner.target, copied) and not _same(learner.target, learner.online)


def test_gradient_clipping_bounds_the_norm() -> None:
    learner = _learner(grad_clip=0.1)
    batch = _batch()
    batch["rewards"] *= 100.0
    result = learner.update(**batch)
    grads = [p.grad for p in learner.online.parameters() if p.grad is not None]
    assert result.grad_norm > 0.1
    assert float(torch.nn.utils.get_total_norm(grads)) <= 0.1 * (1 + 1e-4)


@pytest.mark.parametrize("noisy", [False, True])
def test_loss_decreases_on_a_fixed_batch(noisy: bool) -> None:
    learner = _learner(network=dataclasses.replace(NET, noisy=noisy), lr=1e-3)
    batch = _batch(n=16, terminal=True)  # pure regression of Q(s, a) onto r
    losses = [learner.update(**batch).loss for _ in range(50)]
    # the weight noise (sigma still near its initial value after 50 steps) keeps the noisy net's loss higher
    assert np.mean(losses[-5:]) < (0.85 if noisy else 0.1) * np.mean(losses[:5])


def _geometry_and_transitions(n: int = 8) -> tuple[LakeGeometry, TransitionBatch]:
    nav = np.zeros(SHAPE[1:], np.uint8)
    nav[1:-1, 1:-1] = 1
    geometry = LakeGeometry.from_map(nav)
    rng = np.random.default_rng(3)
    cells = geometry.water_cells[rng.integers(0, geometry.n_water, (n, 4))].astype(np.int16)
    next_cells = geometry.water_cells[rng.integers(0, geometry.n_water, (n, 4))].astype(np.int16)
    batch = TransitionBatch(
        uncertainty=rng.random((n, geometry.n_water)).astype(np.float16),
        cells=cells,
        agent=rng.integers(0, 4, n).astype(np.int16),
        action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.normal(size=n).astype(np.float32),
        next_uncertainty=rng.random((n, geometry.n_water)).astype(np.float16),
        next_cells=next_cells,
        discount=np.full(n, 0.99, np.float32),
        safe=np.full(n, 0xFF, np.uint8),
        next_safe=np.full(n, 0xFF, np.uint8),
        demo=np.zeros(n, np.uint8),
    )
    batch.validate(geometry.n_water, 4, geometry.shape)
    return geometry, batch


@pytest.mark.parametrize(("kind", "quantiles"), [("paper", 0), ("ego", 0), ("ego", 5)])
def test_update_from_batch_equals_update_on_built_observations(kind: str, quantiles: int) -> None:
    """The learner's path (for ``ego``: the views straight from the compact batch, no full maps) against
    ``update`` on the full observations: the same TD errors and the same weights after the step."""
    geometry, batch = _geometry_and_transitions()
    weights = np.ones(len(batch), np.float32)
    network = dataclasses.replace(NET, kind=kind, quantiles=quantiles)
    a, b = _learner(network=network), _learner(network=network)
    from_batch = a.update_from_batch(geometry, batch, weights)
    obs = build_observations(geometry, batch.uncertainty, batch.cells, batch.agent)
    next_obs = build_observations(geometry, batch.next_uncertainty, batch.next_cells, batch.agent)
    direct = b.update(obs, batch.action, batch.reward, next_obs, batch.discount, weights)
    if kind == "paper":  # the same full maps: bit for bit
        np.testing.assert_array_equal(from_batch.abs_td, direct.abs_td)
    else:  # the coarse view's block sums in float64 there, float32 integral images here
        np.testing.assert_allclose(from_batch.abs_td, direct.abs_td, rtol=1e-4, atol=1e-5)
    assert from_batch.abs_td.max() > 0.01  # not vacuous: the TD errors are not all zero
    for name, value in a.online.state_dict().items():
        torch.testing.assert_close(value, b.online.state_dict()[name], rtol=1e-4, atol=1e-5, msg=name)


# ----------------------------------------------------------------------------------------------------------
# Saving and checkpoints.


def _assert_same_learners(a: DQNLearner, b: DQNLearner) -> None:
    assert a.updates == b.updates
    assert _same(a.online, b.online) and _same(a.target, b.target)
    state_a, state_b = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    assert state_a.keys() == state_b.keys()
    for key in state_a:
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(state_a[key][name], state_b[key][name])


def test_state_dict_round_trip_continues_identically() -> None:
    a = _learner(seed=0)
    for seed in range(3):
        a.update(**_batch(seed=seed))
    b = _learner(seed=99)
    b.load_state_dict(a.state_dict())
    _assert_same_learners(a, b)
    batch = _batch(seed=10)
    np.testing.assert_array_equal(a.update(**batch).abs_td, b.update(**batch).abs_td)
    assert torch.equal(a.generator.get_state(), b.generator.get_state())  # the noise draws go on alike
    assert a.rng.random() == b.rng.random()


def test_checkpoint_round_trip_restores_outputs_optimizer_and_counters(tmp_path) -> None:
    a = _learner(seed=0)
    for seed in range(2):
        a.update(**_batch(seed=seed))
    path = save_checkpoint(checkpoint_path(tmp_path, 7), a, extra={"episode": 7, "returns": [1.5, 2.0]})
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint_000000007.pt"]  # no temp file left
    raw = torch.load(path, weights_only=True)
    assert raw["learner"]["network_config"]["kind"] == "paper"
    b = _learner(seed=5)
    contents = load_checkpoint(path, b)
    assert contents["extra"] == {"episode": 7, "returns": [1.5, 2.0]}
    _assert_same_learners(a, b)
    obs = torch.from_numpy(_batch()["obs"])
    with torch.no_grad(), noise_off(a.online), noise_off(b.online):
        assert torch.equal(a.online(obs), b.online(obs))
    batch = _batch(seed=4)
    np.testing.assert_array_equal(a.update(**batch).abs_td, b.update(**batch).abs_td)
    rebuilt = DQNLearner.from_state(contents["learner"])  # built from the configs the file carries
    assert rebuilt.updates == 2 and rebuilt.network_config == NET
    assert rebuilt.config == a.config and rebuilt.obs_shape == SHAPE


def test_checkpoint_of_another_shape_is_refused(tmp_path) -> None:
    path = save_checkpoint(tmp_path / "small.pt", _learner())
    other = _learner(shape=(4, 14, 10))
    with pytest.raises(ValueError, match=r"trunk\.0\.weight_mu.*\(32, 384\).*\(32, 512\)"):
        load_checkpoint(path, other)


def test_failed_write_leaves_previous_checkpoint_and_no_temp_file(tmp_path, monkeypatch) -> None:
    learner = _learner()
    path = save_checkpoint(tmp_path / "c.pt", learner, extra={"n": 1})

    def broken_save(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        save_checkpoint(path, learner, extra={"n": 2})
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]
    assert load_checkpoint(path)["extra"] == {"n": 1}


def test_extra_must_be_plain_values(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"extra\.when"):
        save_checkpoint(tmp_path / "c.pt", _learner(), extra={"when": object()})


def test_latest_and_pruning_follow_the_index(tmp_path) -> None:
    learner = _learner()
    for index in (3, 10, 2, 40):
        save_checkpoint(checkpoint_path(tmp_path, index), learner)
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    assert latest_checkpoint(tmp_path) == checkpoint_path(tmp_path, 40)
    removed = prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in removed) == ["checkpoint_000000002.pt", "checkpoint_000000003.pt"]
    kept = sorted(p.name for p in tmp_path.iterdir())
    assert kept == ["checkpoint_000000010.pt", "checkpoint_000000040.pt", "notes.txt"]
    assert latest_checkpoint(tmp_path / "missing") is None


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_update_runs_on_its_device_and_loads_into_cpu(device: str) -> None:
    """``learner.device`` reaches the networks, the noise generator and the update; the state it saves restores
    onto the CPU (``from_state(device="cpu")``, a CUDA checkpoint on a CPU host) with its weights, Adam's moments
    and its count, whatever device the state says it was saved on."""
    learner = _learner(device=device)
    assert learner.device.type == device and learner.generator.device.type == device
    nets = [learner.online, learner.target] + ([learner.averaged] if learner.averaged is not None else [])
    assert {t.device.type for net in nets for t in [*net.parameters(), *net.buffers()]} == {device}
    result = learner.update(**_batch())
    assert result.abs_td.shape == (40,) and np.isfinite(result.abs_td).all()
    state = learner.state_dict()
    # as a CUDA learner's state says it (on a CUDA host this is the state as it is): the device argument wins
    from_cuda = {**state, "learner_config": {**state["learner_config"], "device": "cuda"}, "torch_rng_device": "cuda"}
    for saved in (state, from_cuda):
        cpu = DQNLearner.from_state(saved, device="cpu")
        assert cpu.updates == 1 and cpu.device.type == "cpu" and cpu.generator.device.type == "cpu"
        assert {p.device.type for p in cpu.online.parameters()} == {"cpu"}
        for name, tensor in state["online"].items():
            assert torch.equal(cpu.online.state_dict()[name], tensor.cpu()), name
        moments = [s["exp_avg"] for s in cpu.optimizer.state_dict()["state"].values()]
        saved_moments = [s["exp_avg"] for s in state["optimizer"]["state"].values()]
        assert len(moments) == len(saved_moments) > 0
        for moment, saved_moment in zip(moments, saved_moments, strict=True):
            assert moment.device.type == "cpu" and torch.equal(moment, saved_moment.cpu())


def test_compare_windows_and_plots_runs_against_wall_clock(tmp_path, capsys) -> None:
    """``lakefleet compare``: per-window means equal a direct mean over the episodes that ended in each
    window; the PNG is written; a run without metrics.csv is a clear error."""
    from deploy.cli import main
    from learner.metrics import METRIC_COLUMNS, MetricsWriter, read_series, windowed

    rng = np.random.default_rng(3)
    walls = {}
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        writer = MetricsWriter(tmp_path / name / "metrics.csv")
        walls[name] = np.sort(rng.uniform(0, 1000, 200))
        for k, t in enumerate(walls[name]):
            writer.write({c: 0 for c in METRIC_COLUMNS} | {"episode": k + 1, "wall_seconds": t,
                                                            "final_uncertainty": 0.3 - t / 1e4})
        writer.close()
    rows = windowed(*read_series(tmp_path / "a" / "metrics.csv"), window_s=300.0)
    t = walls["a"]
    for row in rows:
        inside = (t >= row["start_s"]) & (t < row["end_s"])
        assert row["episodes"] == inside.sum()
        assert row["mean"] == pytest.approx(np.mean(0.3 - t[inside] / 1e4))
    assert sum(r["episodes"] for r in rows) == 200
    png = tmp_path / "cmp.png"
    assert main(["compare", f"one={tmp_path / 'a'}", str(tmp_path / "b"), "--out", str(png)]) == 0
    assert png.stat().st_size > 1000
    out = capsys.readouterr().out
    assert "one" in out and "b " in out
    assert main(["compare", str(tmp_path / "missing"), "--out", str(png)]) == 2
    assert "no metrics.csv" in capsys.readouterr().err


def test_resume_falls_back_past_damaged_checkpoints_to_the_newest_valid(tmp_path) -> None:
    from learner.checkpoint import load_newest_valid

    older, newer = _learner(seed=1), _learner(seed=2)
    older.update(**_batch(seed=3))  # an optimizer step, so the restored state differs from a fresh learner's
    save_checkpoint(checkpoint_path(tmp_path, 1), older)
    save_checkpoint(checkpoint_path(tmp_path, 2), newer)
    truncated = checkpoint_path(tmp_path, 3)
    truncated.write_bytes(checkpoint_path(tmp_path, 2).read_bytes()[:5000])  # a kill in the middle of a write
    checkpoint_path(tmp_path, 4).write_bytes(b"not a checkpoint at all")
    # positive control: with the damaged ones gone, the newest (index 2) is the one restored
    fresh = _learner(seed=9)
    path, _, skipped = load_newest_valid(tmp_path, fresh)
    assert path == checkpoint_path(tmp_path, 2) and [p for p, _ in skipped] == [checkpoint_path(tmp_path, 4),
                                                                                 truncated]
    _assert_same_learners(fresh, newer)
    checkpoint_path(tmp_path, 2).write_bytes(b"\0" * 100)  # now the newest whole one is damaged too
    fresh = _learner(seed=9)
    path, contents, skipped = load_newest_valid(tmp_path, fresh)
    assert path == checkpoint_path(tmp_path, 1) and len(skipped) == 3
    assert all("cannot read it as a checkpoint" in reason for _, reason in skipped)
    _assert_same_learners(fresh, older)  # the oracle: the learner that wrote it, weights and optimizer alike
    checkpoint_path(tmp_path, 1).write_bytes(b"")
    assert load_newest_valid(tmp_path, _learner(seed=9))[0] is None


# ----------------------------------------------------------------------------------------------------------
# The learner's real path with its masks: replay -> wire -> combine -> update_from_batch.


def _headings_of(bits: np.ndarray) -> np.ndarray:
    """``(N,)`` uint8 bitmasks -> ``(N, 8)`` bool, bit h = heading h (written here, not the code's unpacking)."""
    return np.array([[(int(b) >> h) & 1 == 1 for h in range(8)] for b in bits])


def _masked_transitions(n: int = 48, seed: int = 11) -> tuple[LakeGeometry, TransitionBatch]:
    """Transitions on a lake with an island whose safe headings at s and s' are random bitmasks with some
    headings unsafe: the taken heading safe at s, a few boats at s' with no safe heading at all, the
    demonstrations half of them."""
    nav = np.zeros(SHAPE[1:], np.uint8)
    nav[1:-1, 1:-1] = 1
    nav[4:7, 3:6] = 0
    geometry = LakeGeometry.from_map(nav)
    rng = np.random.default_rng(seed)
    action = rng.integers(0, 8, n).astype(np.uint8)
    safe = rng.random((n, 8)) < 0.5
    safe[np.arange(n), action] = True
    next_safe = rng.random((n, 8)) < 0.4
    next_safe[:4] = False
    weights = (1 << np.arange(8)).astype(np.uint16)
    batch = TransitionBatch(
        uncertainty=rng.random((n, geometry.n_water)).astype(np.float16),
        cells=geometry.water_cells[rng.integers(0, geometry.n_water, (n, 4))].astype(np.int16),
        agent=rng.integers(0, 4, n).astype(np.int16),
        action=action,
        reward=rng.normal(size=n).astype(np.float32),
        next_uncertainty=rng.random((n, geometry.n_water)).astype(np.float16),
        next_cells=geometry.water_cells[rng.integers(0, geometry.n_water, (n, 4))].astype(np.int16),
        discount=np.where(rng.random(n) < 0.1, 0.0, 0.9**3).astype(np.float32),
        safe=(safe * weights).sum(1).astype(np.uint8),
        next_safe=(next_safe * weights).sum(1).astype(np.uint8),
        demo=(rng.random(n) < 0.5).astype(np.uint8),
    )
    batch.validate(geometry.n_water, 4, geometry.shape)
    return geometry, batch


def _sampled_from_replay(geometry: LakeGeometry, batch: TransitionBatch, count: int):
    """What the learner trains on: the transitions inserted into a replay table, sampled as a shard answers a
    ``SampleRequest``, sent over the wire and joined by ``combine``; with the inserted index of every item."""
    from common.config import ReplayConfig
    from common.protocol import wire
    from replay.client import combine
    from replay.table import ReplayTable

    shape = wire.BatchShape.of(geometry, 4)
    table = ReplayTable(ReplayConfig(capacity=256, min_fill=1), shape, tables=1, seed=3)
    ids = table.insert(batch, np.random.default_rng(5).uniform(0.1, 2.0, len(batch)))
    assert table.refusal(count) is None
    reply = wire.decode(wire.encode(table.sample(count, np.random.default_rng(6))), wire.SampleReply, shape=shape)
    sample = combine([reply], beta=0.6)
    index = np.array([int(np.flatnonzero(ids == i)[0]) for i in sample.ids])
    return sample, index


def _reference_masked_update(online: QNetwork, target: QNetwork, obs: torch.Tensor, next_obs: torch.Tensor,
                             batch: TransitionBatch, weights: np.ndarray, config: LearnerConfig,
                             safe: np.ndarray, next_safe: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
    """The update's TD errors and loss from the networks' outputs, written from docs/agent.md: the target's
    max (double DQN: the online argmax; Munchausen: the softmax) over the headings safe at s', the large-margin
    term's max (and Munchausen's log-policy of a) over those safe at s; a boat with no safe heading: all.
    The loss keeps its graph through ``online``'s parameters."""
    def allowed(mask: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(mask | ~mask.any(axis=1, keepdims=True))

    a = torch.from_numpy(batch.action.astype(np.int64))
    r, d = torch.from_numpy(batch.reward), torch.from_numpy(batch.discount)
    w, e = torch.from_numpy(weights), torch.from_numpy(batch.demo.astype(bool))
    s_ok, next_ok = allowed(safe), allowed(next_safe)
    q = online(obs)
    q_a = q[torch.arange(len(a)), a]
    with torch.no_grad():
        q_next_target = target(next_obs)
        if config.munchausen > 0:
            tau = config.munchausen_tau
            log_pi_next = torch.log_softmax((q_next_target / tau).masked_fill(~next_ok, -math.inf), dim=1)
            soft = torch.where(next_ok, log_pi_next.exp() * (q_next_target - tau * log_pi_next), 0.0).sum(1)
            log_pi = torch.log_softmax((target(obs) / tau).masked_fill(~s_ok, -math.inf), dim=1)
            bonus = config.munchausen * (tau * log_pi[torch.arange(len(a)), a]).clamp(config.munchausen_clip, 0.0)
            y = r + bonus + d * soft
        elif config.double_dqn:
            best = online(next_obs).masked_fill(~next_ok, -math.inf).argmax(1)
            y = r + d * q_next_target[torch.arange(len(a)), best]
        else:
            y = r + d * q_next_target.masked_fill(~next_ok, -math.inf).max(1).values
    td = q_a - y
    margins = torch.full_like(q, config.margin)
    margins[torch.arange(len(a)), a] = 0.0
    j_e = (q + margins).masked_fill(~s_ok, -math.inf).max(1).values - q_a
    loss = (w * td**2).mean() + config.demo_weight * (w * torch.where(e, j_e, 0.0)).mean()
    return td.detach().numpy(), loss


@pytest.mark.parametrize("target", ["double", "max", "munchausen"])
def test_learner_path_applies_the_mask_of_s_and_of_s_prime_where_each_belongs(target: str) -> None:
    """The learner's own path (a replay table's sample over the wire, ``combine``, ``update_from_batch``) with
    safe headings at s and s' that differ and leave some headings out: its priorities, loss and gradient equal
    the reference's, which takes the target's max over S(s') and the large-margin max over S(s). Positive
    controls: the reference with the masks swapped, with S(s') ignored or with S(s) ignored gives other numbers."""
    settings = {"double": {}, "max": {"double_dqn": False},
                "munchausen": {"munchausen": 0.9, "munchausen_tau": 0.3, "munchausen_clip": -0.6}}[target]
    learner = _learner(demo_weight=0.7, margin=0.8, **settings)
    learner.update(**_batch(seed=5))  # move away from the initial weights (and the target from the online net)
    learner.target.load_state_dict(learner.online.state_dict())
    learner.update(**_batch(seed=6))
    geometry, stored = _masked_transitions()
    sample, index = _sampled_from_replay(geometry, stored, 40)
    batch = sample.transitions
    assert np.array_equal(batch.safe, stored.safe[index]) and np.array_equal(batch.demo, stored.demo[index])
    safe, next_safe = _headings_of(stored.safe)[index], _headings_of(stored.next_safe)[index]
    assert (~safe).any() and (~next_safe).any() and (safe != next_safe).any()  # masks that matter

    online, target_net = _frozen_copies(learner)
    obs = torch.from_numpy(build_observations(geometry, stored.uncertainty, stored.cells, stored.agent)[index])
    next_obs = torch.from_numpy(build_observations(geometry, stored.next_uncertainty, stored.next_cells,
                                                   stored.agent)[index])

    def reference(s_mask: np.ndarray, next_mask: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
        return _reference_masked_update(online, target_net, obs, next_obs, batch, sample.weights, learner.config,
                                        s_mask, next_mask)

    td, loss = reference(safe, next_safe)
    online.zero_grad()
    loss.backward()
    result = learner.update_from_batch(geometry, batch, sample.weights)

    np.testing.assert_allclose(result.abs_td, np.abs(td), rtol=1e-4, atol=1e-5)
    assert result.loss == pytest.approx(float(loss), rel=1e-5)
    gradients = dict(online.named_parameters())
    for name, parameter in learner.online.named_parameters():
        torch.testing.assert_close(parameter.grad, gradients[name].grad, rtol=1e-4, atol=1e-6, msg=name)
    everything = np.ones_like(safe)
    for wrong in ((next_safe, safe), (safe, everything), (everything, next_safe), (safe, safe),
                  (next_safe, next_safe)):
        other_td, other_loss = reference(*wrong)
        assert not np.allclose(np.abs(other_td), result.abs_td, rtol=1e-3, atol=1e-4) \
            or abs(float(other_loss) - result.loss) > 1e-3 * abs(result.loss), "a wrong mask gives the same update"
