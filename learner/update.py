"""The DQN update: double-DQN target over the safe headings, importance-weighted loss, a large-margin loss
on demonstrations, Adam, periodic hard target copy.

For a sampled batch of transitions ``(s, a, r, s', d)`` with ``d = gamma**n`` (0 when the episode
terminated), prioritized-replay importance weights ``w``, the safe headings ``S(s)``, ``S(s')`` and the
demonstration flags ``e`` (1: the heading came from the greedy teacher):

    a*  = argmax_{a' in S(s')} Q_online(s', a')      (double DQN; the plain variant: max over S(s') of Q_target)
    y   = r + d * Q_target(s', a*)
    td  = Q_online(s, a) - y
    J_E = max_{a' in S(s)} [Q_online(s, a') + margin * (a' != a)] - Q_online(s, a)   (DQfD, Hester et al. 2018)
    L   = mean_i( w_i * td_i**2 ) + demo_weight * mean_i( w_i * e_i * J_E,i )

With a distributional head (``network.quantiles`` N > 0; QR-DQN, Dabney et al. 2018) the online network
gives N quantiles ``z_j(s, a)`` at the levels ``tau_j = (2 j + 1) / (2 N)`` and Q is their mean; ``a*`` is
chosen on Q as above, the target quantiles are ``y_k = r + d * z_target,k(s', a*)``, and the TD term of the
loss is the quantile Huber loss (kappa 1, whatever ``loss`` says)

    rho(u, tau) = |tau - 1{u < 0}| * huber(u)     with u = y_k - z_j(s, a)
    L_TD,i = sum_j mean_k rho(u_jk, tau_j)

weighted by ``w`` as before. The priorities are ``|td|`` with ``td = Q(s, a) - mean_k y_k``, and the large-margin
term is ``J_E`` of the means, with ``demo_weight`` as it is. (Scaling it by N, to match the quantile loss's sum
over N outputs, held the policy near its greedy teacher: docs/experiments/2026-12-23-quantile-regression.md.) Munchausen
targets are not defined for it here (refused).

With ``munchausen`` (alpha) > 0 the target is Munchausen DQN's instead (``_munchausen_target``: the target
network's softmax policy gives a soft value at ``s'`` and a log-policy bonus for ``a``; no double-DQN argmax).
(``demo_weight`` times ``1 - updates / demo_decay``, floored at 0, when ``demo_decay`` is set.) Adam's step
size is ``lr``, or with ``lr_decay`` set ``lr + (lr_end - lr) * min(1, updates / lr_decay)``.

``td**2`` is Eq. 18 of the paper (Huber instead as an option). The large-margin term makes the teacher's
heading the best one by at least ``margin`` wherever the TD targets do not say otherwise; on the policy's own
transitions (``e = 0``) it is absent. Without masks (``network.mask_unsafe = false``) ``S`` is every heading.

Every update draws a fresh noise sample in both networks, takes one Adam step (optionally clipping the
gradient norm), and every ``target_update`` updates copies the online weights into the target network.
The new priorities are ``|td|`` (the replay store adds its ``eps``, the only place it is added).

With ``average_horizon`` N set, a third copy follows the online weights as a moving average (step
``max(1/N, 1/updates)``) and is what ``policy_network()`` returns for policy files: the online weights of a
constant-size step keep wandering around where the loss would settle, and their average sits nearer it.

``DQNLearner`` is saveable (Acme style): ``state_dict()`` returns everything a checkpoint holds (both
networks, the average when on, Adam, the update counter, RNG states, the configs as plain dicts) and
``load_state_dict()`` takes it back. Everything in it loads with ``torch.load(..., weights_only=True)``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from common.config import LearnerConfig, NetworkConfig, saved_network_values
from common.lake.fleet import allowed_headings, unpack_headings
from common.lake.obs import LakeGeometry
from common.network import (
    N_ACTIONS,
    build_network,
    check_state_shapes,
    quantile_levels,
    state_to_arrays,
)
from common.protocol.transition import TransitionBatch

ArrayLike = np.ndarray | torch.Tensor


@dataclasses.dataclass(frozen=True)
class UpdateResult:
    """What one update reports. ``abs_td`` is ``(B,)`` float64: the new priorities before the store's eps."""

    abs_td: np.ndarray
    loss: float
    mean_q: float  # mean of Q_online(s, a) over the batch
    mean_abs_td: float
    grad_norm: float  # total gradient norm before clipping


class DQNLearner:
    """Online and target Q-networks with their Adam optimizer.

    obs_shape: ``(4, H, W)``. ``seed`` fixes the initial weights, the noise samples and the epsilon-greedy
    draws of ``act`` (the learner owns its generators; the global RNGs are left alone).
    """

    def __init__(self, network_config: NetworkConfig, learner_config: LearnerConfig,
                 obs_shape: tuple[int, int, int], seed: int = 0, n_actions: int = N_ACTIONS) -> None:
        self.network_config = network_config
        self.config = learner_config
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.n_actions = n_actions
        self.seed = seed
        self.device = torch.device(learner_config.device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.online = build_network(network_config, self.obs_shape, n_actions)
        self.online.to(self.device)
        self.n_quantiles = network_config.quantiles
        if self.n_quantiles and learner_config.munchausen > 0:
            raise ValueError("munchausen: Munchausen targets are not defined for a distributional head "
                             f"(network.quantiles = {self.n_quantiles}); set one of them to 0")
        self.target = copy.deepcopy(self.online)
        self.target.requires_grad_(False)
        # the moving average of the online weights (learner.average_horizon), None when off
        self.averaged = None
        if learner_config.average_horizon > 0:
            self.averaged = copy.deepcopy(self.online)
            self.averaged.requires_grad_(False)
        # fused: one kernel steps all parameters, where the default CPU path loops over the tensors
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=learner_config.lr, fused=True)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.updates = 0

    # ------------------------------------------------------------------------------------------------------
    # The update.

    def update(self, obs: ArrayLike, actions: ArrayLike, rewards: ArrayLike, next_obs: ArrayLike,
               discounts: ArrayLike, weights: ArrayLike, *, next_safe: ArrayLike | None = None,
               safe: ArrayLike | None = None, demo: ArrayLike | None = None) -> UpdateResult:
        """One gradient step on a batch.

        obs, next_obs: ``(B, 4, H, W)`` float32; actions: ``(B,)`` int; rewards, discounts, weights: ``(B,)``;
        next_safe, safe: ``(B, 8)`` bool safe headings at ``s'`` and ``s`` (None: every heading);
        demo: ``(B,)`` bool, the transitions whose heading a teacher demonstrated (None: none).
        """
        inputs = self.online.inputs(self._floats(obs))
        next_inputs = self.online.inputs(self._floats(next_obs))
        return self.update_inputs(inputs, actions, rewards, next_inputs, discounts, weights, next_safe=next_safe,
                                  safe=safe, demo=demo)

    def update_inputs(self, inputs: tuple[torch.Tensor, ...], actions: ArrayLike, rewards: ArrayLike,
                      next_inputs: tuple[torch.Tensor, ...], discounts: ArrayLike, weights: ArrayLike, *,
                      next_safe: ArrayLike | None = None, safe: ArrayLike | None = None,
                      demo: ArrayLike | None = None) -> UpdateResult:
        """``update`` on what the layers read (``QNetwork.inputs`` of ``s`` and ``s'``): the views of
        ``s'`` serve both networks."""
        rewards, discounts, weights = self._floats(rewards), self._floats(discounts), self._floats(weights)
        actions = torch.as_tensor(actions, device=self.device).long()
        self.online.reset_noise(self.generator)
        self.target.reset_noise(self.generator)

        if self.n_quantiles:
            z_all = self.online.quantile_values(*inputs)  # (B, 8, N)
            z = z_all[torch.arange(z_all.shape[0], device=self.device), actions]  # (B, N): z_j(s, a)
            q_all = z_all.mean(dim=2)
        else:
            q_all = self.online.q_values(*inputs)
        q = q_all.gather(1, actions[:, None]).squeeze(1)  # Q(s, a)
        n = q_all.shape[0]
        with torch.no_grad():
            allowed = self._allowed(next_safe, n)
            if self.n_quantiles:
                target_z = self._quantile_target(next_inputs, rewards, discounts, allowed)  # (B, N)
                target_q = target_z.mean(dim=1)
            elif self.config.munchausen > 0:
                target_q = self._munchausen_target(inputs, next_inputs, actions, rewards, discounts, allowed,
                                                   self._allowed(safe, n))
            else:
                next_all = self.target.q_values(*next_inputs)
                best = self._next_headings(next_inputs, next_all, allowed)
                next_q = next_all.gather(1, best[:, None]).squeeze(1)
                target_q = rewards + discounts * next_q  # y = r + gamma^n Q_target(s', a*)
        td = q - target_q
        if self.n_quantiles:
            per_sample = self._quantile_loss(z, target_z)
        elif self.config.loss == "huber":
            per_sample = F.huber_loss(q, target_q, reduction="none", delta=1.0)
        else:
            per_sample = td.pow(2)
        loss = (weights * per_sample).mean()
        demo_weight = self.demo_weight()
        if demo is not None and demo_weight > 0:
            demo_t = torch.as_tensor(demo, device=self.device).bool()
            if bool(demo_t.any()):
                margins = torch.full_like(q_all, self.config.margin).scatter(1, actions[:, None], 0.0)
                best = (q_all + margins).masked_fill(~self._allowed(safe, n), -torch.inf).max(1).values
                large_margin = torch.where(demo_t, best - q, torch.zeros_like(q))
                loss = loss + demo_weight * (weights * large_margin).mean()

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        parameters = list(self.online.parameters())
        if self.config.lr_decay:
            for group in self.optimizer.param_groups:
                group["lr"] = self.learning_rate()
        if self.config.grad_clip > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(parameters, self.config.grad_clip)
        else:
            grad_norm = torch.nn.utils.get_total_norm([p.grad for p in parameters if p.grad is not None])
        self.optimizer.step()

        self.updates += 1
        if self.averaged is not None:
            self.average_step()
        if self.updates % self.config.target_update == 0:
            self.target.load_state_dict(self.online.state_dict())

        abs_td = td.detach().abs()
        return UpdateResult(
            abs_td=abs_td.cpu().numpy().astype(np.float64),
            loss=float(loss.detach()),
            mean_q=float(q.detach().mean()),
            mean_abs_td=float(abs_td.mean()),
            grad_norm=float(grad_norm),
        )

    def _quantile_target(self, next_inputs: tuple[torch.Tensor, ...], rewards: torch.Tensor,
                         discounts: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """The target quantiles ``(B, N)``: ``r + d * z_target(s', a*)``, ``a*`` the allowed heading of the
        largest mean (the online network's with ``double_dqn``, else the target's)."""
        next_z = self.target.quantile_values(*next_inputs)  # (B, 8, N)
        best = self._next_headings(next_inputs, next_z.mean(dim=2), allowed)
        chosen = next_z[torch.arange(next_z.shape[0], device=self.device), best]
        return rewards[:, None] + discounts[:, None] * chosen

    def _next_headings(self, next_inputs: tuple[torch.Tensor, ...], target_q: torch.Tensor,
                       allowed: torch.Tensor) -> torch.Tensor:
        """``a*`` ``(B,)``: the allowed heading at ``s'`` of the largest Q, the online network's with
        ``double_dqn`` (double DQN), else ``target_q``'s (the target network's, already computed)."""
        chooser = self.online.q_values(*next_inputs) if self.config.double_dqn else target_q
        return chooser.masked_fill(~allowed, -torch.inf).argmax(dim=1)

    def _quantile_loss(self, z: torch.Tensor, target_z: torch.Tensor) -> torch.Tensor:
        """The quantile Huber loss ``(B,)`` of quantiles ``z`` ``(B, N)`` against target samples ``target_z``
        ``(B, N)``: ``sum_j mean_k |tau_j - 1{u < 0}| huber(u)``, ``u = target_z[k] - z[j]``, kappa 1."""
        z_jk, target_jk = torch.broadcast_tensors(z[:, :, None], target_z[:, None, :])  # (B, N_j, N_k)
        u = target_jk - z_jk
        huber = F.huber_loss(z_jk, target_jk, reduction="none", delta=1.0)
        levels = quantile_levels(self.n_quantiles, self.device)[None, :, None]
        return ((levels - (u.detach() < 0).float()).abs() * huber).mean(dim=2).sum(dim=1)

    def _munchausen_target(self, inputs: tuple[torch.Tensor, ...], next_inputs: tuple[torch.Tensor, ...],
                           actions: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor,
                           next_allowed: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
        """The Munchausen target (``munchausen`` alpha > 0): with the target network's softmax policy
        ``pi = softmax(Q_target / tau)`` over the allowed headings,

            y = r + alpha * clip(tau * log pi(a|s), l0, 0) + d * sum_a' pi(a'|s') (Q_target(s', a') - tau log pi(a'|s'))

        The bonus rides on the first heading of an n-step transition only (its later rewards are summed into
        ``r`` by the actor). Unsafe headings have probability 0 and drop out of the sum."""
        tau, alpha = self.config.munchausen_tau, self.config.munchausen
        q_next, log_pi_next = self._target_log_policy(next_inputs, next_allowed)
        soft = torch.where(next_allowed, log_pi_next.exp() * (q_next - tau * log_pi_next), 0.0).sum(dim=1)
        log_pi = self._target_log_policy(inputs, allowed)[1].gather(1, actions[:, None]).squeeze(1)
        bonus = alpha * (tau * log_pi).clamp(min=self.config.munchausen_clip, max=0.0)
        return rewards + bonus + discounts * soft

    def _target_log_policy(self, inputs: tuple[torch.Tensor, ...],
                           allowed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``Q_target`` with the headings not allowed at -inf, and its softmax policy's log,
        ``log_softmax(Q_target / munchausen_tau)`` (-inf where not allowed)."""
        q = self.target.q_values(*inputs).masked_fill(~allowed, -torch.inf)
        return q, torch.log_softmax(q / self.config.munchausen_tau, dim=1)

    def average_step(self) -> None:
        """One step of the moving average: ``a += alpha * (w - a)`` with ``alpha = max(1/N, 1/updates)`` (the
        first update copies; until N updates it is the plain mean of the weights so far). ``update_inputs`` calls it
        after each optimizer step; ``lakefleet bench agent`` times it on its own."""
        alpha = max(1.0 / self.config.average_horizon, 1.0 / self.updates)
        with torch.no_grad():
            for mean, weight in zip(self.averaged.parameters(), self.online.parameters(), strict=True):
                mean.lerp_(weight, alpha)

    def policy_network(self) -> torch.nn.Module:
        """The network a policy file holds: the moving average when ``average_horizon`` is set, else the
        online network."""
        return self.online if self.averaged is None else self.averaged

    def demo_weight(self) -> float:
        """The large-margin loss's weight at this update: ``demo_weight``, falling linearly to 0 over the
        first ``demo_decay`` updates when that is set."""
        weight, decay = self.config.demo_weight, self.config.demo_decay
        return weight if decay == 0 else weight * max(0.0, 1.0 - self.updates / decay)

    def learning_rate(self) -> float:
        """Adam's step size at this update: ``lr``, moving linearly to ``lr_end`` over the first ``lr_decay``
        updates when that is set (then ``lr_end``)."""
        lr, decay = self.config.lr, self.config.lr_decay
        return lr if decay == 0 else lr + (self.config.lr_end - lr) * min(1.0, self.updates / decay)

    def _allowed(self, safe: ArrayLike | None, n: int) -> torch.Tensor:
        """``(n, n_actions)`` bool: the headings a max may run over (all, without masks or a safe one)."""
        if safe is None or not self.network_config.mask_unsafe:
            return torch.ones(n, self.n_actions, dtype=torch.bool, device=self.device)
        return allowed_headings(torch.as_tensor(safe, device=self.device).bool())

    def update_from_batch(self, geometry: LakeGeometry, batch: TransitionBatch,
                          weights: ArrayLike) -> UpdateResult:
        """``update`` on compact transitions: the network's inputs (for ``ego`` its views, without the full
        maps: ``QNetwork.inputs_from_compact``) and the masks are built here."""
        inputs = self.online.inputs_from_compact(geometry, batch.uncertainty, batch.cells, batch.agent, self.device)
        next_inputs = self.online.inputs_from_compact(geometry, batch.next_uncertainty, batch.next_cells,
                                                      batch.agent, self.device)
        return self.update_inputs(inputs, batch.action, batch.reward, next_inputs, batch.discount, weights,
                                  next_safe=unpack_headings(batch.next_safe), safe=unpack_headings(batch.safe),
                                  demo=batch.demo.astype(bool))

    # ------------------------------------------------------------------------------------------------------
    # Publishing weights.

    def weights(self, dtype: type = np.float16) -> dict[str, np.ndarray]:
        """The online network's weights as named arrays, for broadcasting to the actors."""
        return state_to_arrays(self.online, dtype)

    def _floats(self, x: ArrayLike) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    # ------------------------------------------------------------------------------------------------------
    # Saveable.

    def state_dict(self) -> dict[str, Any]:
        """Everything a checkpoint holds; tensors, plain numbers, strings and dicts only."""
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            **({} if self.averaged is None else {"averaged": self.averaged.state_dict()}),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "torch_rng": self.generator.get_state(),
            "torch_rng_device": self.device.type,
            "numpy_rng": json.dumps(self.rng.bit_generator.state),  # holds 128-bit integers: kept as text
            "network_config": dataclasses.asdict(self.network_config),
            "learner_config": dataclasses.asdict(self.config),
            "obs_shape": list(self.obs_shape),
            "n_actions": self.n_actions,
            "seed": self.seed,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore ``state_dict()``'s output. Raises ``ValueError`` naming a parameter whose shape differs.

        The configs in ``state`` are not applied (this learner keeps its own); the noise generator's state is
        restored only when it was saved on the same kind of device.
        """
        check_state_shapes(self.online.state_dict(), state["online"], "checkpoint online network")
        check_state_shapes(self.target.state_dict(), state["target"], "checkpoint target network")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        if self.averaged is not None:  # a checkpoint written without the average starts it at the online weights
            averaged = state.get("averaged", state["online"])
            check_state_shapes(self.averaged.state_dict(), averaged, "checkpoint averaged network")
            self.averaged.load_state_dict(averaged)
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        if state["torch_rng_device"] == self.device.type:  # a CPU generator state does not fit a CUDA one
            self.generator.set_state(state["torch_rng"])
        self.rng.bit_generator.state = json.loads(state["numpy_rng"])

    @classmethod
    def from_config(cls, config, geometry: LakeGeometry) -> DQNLearner:
        """The fresh learner a run's ``config`` (``TrainConfig``) describes on the lake ``geometry``: for the
        learner process and the in-process trainer alike."""
        return cls(config.network, config.learner, geometry.obs_shape, seed=config.seed)

    @classmethod
    def from_state(cls, state: dict[str, Any], device: str | None = None) -> DQNLearner:
        """A learner built from the configs stored in ``state`` and restored from it."""
        learner_values = dict(state["learner_config"])
        if device is not None:
            learner_values["device"] = device
        learner = cls(NetworkConfig(**saved_network_values(state["network_config"])), LearnerConfig(**learner_values),
                      tuple(state["obs_shape"]), seed=int(state["seed"]), n_actions=int(state["n_actions"]))
        learner.load_state_dict(state)
        return learner
