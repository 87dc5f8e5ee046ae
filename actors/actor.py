"""The actor: steps a batch of lakes with a copy of the policy and turns the steps into transitions.

Acme's split: an actor *selects actions and observes*; what it observes leaves as compact n-step
transitions (``common.transition.TransitionBatch``) with initial priorities from its own Q estimates,

    priority = |R + discount * max_{a safe} Q(s', a) - Q(s, a)| + eps,

where ``R`` is the discounted n-step return and ``discount`` is ``gamma**n`` (``gamma**k`` when the budget ran
out after ``k < n`` steps: we bootstrap on truncation) or 0 when the episode terminated (too many
collisions: no bootstrap). ``Q(s', .)`` comes from the next step's forward pass, so a transition leaves one
step after it completes, and acting costs one forward per step.

Headings: with ``mask_unsafe`` (``network.mask_unsafe``, the default) the policy picks only among the headings
that keep the boat on water (``LakeBatch.safe_headings``), and the max over ``Q(s', .)`` runs over the safe
headings of ``s'`` too. A *teacher* actor (``teacher=True``) takes the greedy planner's headings instead
(``LakeBatch.greedy_headings``) and flags its transitions as demonstrations; it still computes Q for the
priorities.

The same class serves the in-process trainer (sharing the learner's network) and the actor processes
(which load broadcast weights with ``load_weights``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from common.env import LakeBatch
from common.fleet import pack_headings
from common.network import QNetwork, load_arrays, noise_off
from common.transition import TransitionBatch


@dataclass(frozen=True)
class EpisodeRecord:
    """One finished episode of one lake."""

    lake: int
    reward: float  # the return of the mean reward (the paper's AER)
    length: int
    final_uncertainty: float  # mean over the whole grid (the paper's metric)
    final_water_uncertainty: float
    collisions: int
    distance: float
    weights_version: int


@dataclass
class _Pending:
    """A step of one lake waiting for its n-step return: the state it started from and what happened."""

    uncertainty: np.ndarray  # (n_water,) float16
    cells: np.ndarray  # (A, 2) int16
    safe: np.ndarray  # (A,) uint8 safe-heading bits
    actions: np.ndarray  # (A,)
    rewards: np.ndarray  # (A,)
    q_taken: np.ndarray  # (A,) Q(s, a) when acting


class FleetActor:
    """Acts on ``lakes`` with ``network``; ``step()`` returns the transitions completed so far."""

    def __init__(self, lakes: LakeBatch, network: QNetwork, *, gamma: float = 0.99, n_step: int = 1,
                 priority_eps: float = 1e-6, epsilon: float = 0.0, seed: int = 0, device: str = "cpu",
                 mask_unsafe: bool = True, teacher: bool = False) -> None:
        self.lakes = lakes
        self.network = network
        self.mask_unsafe = mask_unsafe
        self.teacher = teacher
        self.gamma = gamma
        self.n_step = n_step
        self.priority_eps = priority_eps
        self.epsilon = epsilon  # epsilon-greedy (plain network); 0 with noisy layers
        self.device = device
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        self.weights_version = 0
        self.env_steps = 0  # fleet steps, summed over lakes
        n_lakes, n_agents = lakes.n_lakes, lakes.n_agents
        self.obs, _ = lakes.reset(seed=seed)
        self._pending: list[deque[_Pending]] = [deque() for _ in range(n_lakes)]
        # transitions complete but waiting for Q(s') from the next forward pass
        self._waiting: list[tuple[int, _Pending, np.ndarray, tuple, float]] = []
        self._agent_index = np.arange(n_agents, dtype=np.int16)

    # -- weights ---------------------------------------------------------------------------------------
    def load_weights(self, arrays: dict[str, np.ndarray], version: int) -> None:
        load_arrays(self.network, arrays)
        self.weights_version = int(version)

    # -- acting ----------------------------------------------------------------------------------------
    @torch.no_grad()
    def _q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q ``(N, 8)`` for obs ``(N, 4, H, W)``, with a fresh noise sample."""
        self.network.reset_noise(self.generator)
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        return self.network(x).cpu().numpy().astype(np.float64)

    def _masked(self, q: np.ndarray, safe: np.ndarray) -> np.ndarray:
        """``q`` with the unsafe headings at -inf (when masking; a boat with no safe heading keeps all)."""
        if not self.mask_unsafe:
            return q
        keep = safe | ~safe.any(axis=-1, keepdims=True)
        return np.where(keep, q, -np.inf)

    @torch.no_grad()
    def greedy_actions(self, obs: np.ndarray, safe: np.ndarray | None = None) -> np.ndarray:
        """Greedy headings with the noise off (evaluation). obs ``(N, 4, H, W)``, safe ``(N, 8)`` bool (the
        boats' safe headings; required when masking) -> ``(N,)``."""
        with noise_off(self.network):
            x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
            q = self.network(x).cpu().numpy().astype(np.float64)
        if self.mask_unsafe:
            if safe is None:
                raise ValueError("safe: the policy picks only safe headings; pass the boats' safe headings")
            q = self._masked(q, np.asarray(safe, dtype=bool))
        return q.argmax(axis=1)

    def step(self) -> tuple[TransitionBatch | None, np.ndarray | None, list[EpisodeRecord]]:
        """One fleet step in every lake. Returns ``(transitions, priorities, finished episodes)``."""
        lakes = self.lakes
        n_lakes, n_agents = lakes.n_lakes, lakes.n_agents
        shape = self.obs.shape
        safe_now = lakes.safe_headings()  # (B, A, 8)
        q = self._q_values(self.obs.reshape(-1, *shape[2:])).reshape(n_lakes, n_agents, -1)
        q_safe = self._masked(q, safe_now)
        # 1. transitions whose next state is the current one get their priorities now
        out: list[tuple[int, _Pending, np.ndarray, tuple, float, np.ndarray]] = []
        for lake, start, ret, nxt, discount in self._waiting:
            out.append((lake, start, ret, nxt, discount, q_safe[lake].max(axis=1)))
        self._waiting = []
        # 2. act
        if self.teacher:
            actions = lakes.greedy_headings()
        else:
            actions = q_safe.argmax(axis=2)
            if self.epsilon > 0:
                explore = np.flatnonzero(self.rng.random(actions.size) < self.epsilon)
                allowed = (safe_now | ~safe_now.any(axis=-1, keepdims=True)) if self.mask_unsafe else \
                    np.ones_like(safe_now)
                flat_allowed = allowed.reshape(-1, allowed.shape[-1])
                flat_actions = actions.reshape(-1)
                for k in explore:
                    flat_actions[k] = self.rng.choice(np.flatnonzero(flat_allowed[k]))
        unc_now, cells_now = lakes.compact()
        bits_now = pack_headings(safe_now)
        q_taken = np.take_along_axis(q, actions[..., None], axis=2)[..., 0]
        obs, rewards, terminated, truncated, info = lakes.step(actions)
        self.env_steps += n_lakes
        unc_next, cells_next = lakes.compact()
        bits_next = pack_headings(lakes.safe_headings())
        finished: list[EpisodeRecord] = []
        final_index = {int(b): k for k, b in enumerate(info["final_lakes"])}
        for lake in range(n_lakes):
            queue = self._pending[lake]
            queue.append(_Pending(unc_now[lake].astype(np.float16), cells_now[lake].astype(np.int16),
                                  bits_now[lake], actions[lake].copy(), rewards[lake].copy(), q_taken[lake].copy()))
            if lake in final_index:
                k = final_index[lake]
                final_safe = info["final_safe_headings"][k]
                final = (info["final_uncertainty_water"][k].astype(np.float16),
                         info["final_cells"][k].astype(np.int16), pack_headings(final_safe))
                # flush every pending step of the finished episode
                bootstrap = not terminated[lake]
                q_final = None
                if bootstrap:
                    q_final = self._masked(self._q_values(info["final_observation"][k]), final_safe).max(axis=1)
                while queue:
                    ret, horizon = self._n_step_return(queue)
                    discount = self.gamma**horizon if bootstrap else 0.0
                    q_next = q_final if bootstrap else np.zeros(n_agents)
                    out.append((lake, queue.popleft(), ret, final, discount, q_next))
                finished.append(EpisodeRecord(
                    lake=lake, reward=float(info["episode_return"][k]), length=int(info["episode_length"][k]),
                    final_uncertainty=float(info["mean_uncertainty"][lake]),
                    final_water_uncertainty=float(info["water_uncertainty"][lake]),
                    collisions=int(info["collisions"][lake].sum()), distance=float(info["distance"][lake]),
                    weights_version=self.weights_version))
            elif len(queue) == self.n_step:
                ret, horizon = self._n_step_return(queue)
                nxt = (unc_next[lake].astype(np.float16), cells_next[lake].astype(np.int16), bits_next[lake])
                self._waiting.append((lake, queue.popleft(), ret, nxt, self.gamma**horizon))
        self.obs = obs
        if not out:
            return None, None, finished
        return (*self._assemble(out), finished)

    def _n_step_return(self, queue: deque[_Pending]) -> tuple[np.ndarray, int]:
        ret = np.zeros_like(queue[0].rewards)
        for k, step in enumerate(queue):
            ret += self.gamma**k * step.rewards
        return ret, len(queue)

    def _assemble(self, items: list) -> tuple[TransitionBatch, np.ndarray]:
        n_agents = self.lakes.n_agents
        count = len(items) * n_agents
        starts = [item[1] for item in items]
        rep = np.repeat
        batch = TransitionBatch(
            uncertainty=rep(np.stack([s.uncertainty for s in starts]), n_agents, axis=0),
            cells=rep(np.stack([s.cells for s in starts]), n_agents, axis=0),
            agent=np.tile(self._agent_index, len(items)),
            action=np.concatenate([s.actions for s in starts]).astype(np.uint8),
            reward=np.concatenate([item[2] for item in items]).astype(np.float32),
            next_uncertainty=rep(np.stack([item[3][0] for item in items]), n_agents, axis=0),
            next_cells=rep(np.stack([item[3][1] for item in items]), n_agents, axis=0),
            discount=rep(np.array([item[4] for item in items], dtype=np.float32), n_agents),
            safe=np.concatenate([s.safe for s in starts]).astype(np.uint8),
            next_safe=np.concatenate([item[3][2] for item in items]).astype(np.uint8),
            demo=np.full(count, 1 if self.teacher else 0, dtype=np.uint8),
        )
        q_taken = np.concatenate([s.q_taken for s in starts])
        q_next = np.concatenate([item[5] for item in items])
        td = batch.reward.astype(np.float64) + batch.discount.astype(np.float64) * q_next - q_taken
        assert len(batch) == count
        return batch, np.abs(td) + self.priority_eps
