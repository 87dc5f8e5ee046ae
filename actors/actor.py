"""The actor: steps a batch of lakes with a copy of the policy; its adder turns the steps into transitions.

Acme's split: an actor *selects actions and observes*; what it observes goes to its adder
(``actors.adder.NStepAdder``: n-step returns, bootstrapping, initial priorities ``|TD|`` from the actor's
own Q estimates), which hands out compact transitions (``common.protocol.transition.TransitionBatch``).

Headings: with ``mask_unsafe`` (``network.mask_unsafe``, the default) the policy picks only among the headings
that keep the boat on water (``LakeBatch.safe_headings``), and the bootstrap max over ``Q(s', .)`` runs over
the safe headings of ``s'`` too. A *teacher* actor (``teacher``: a planner of ``actors.teachers``, e.g.
``GreedyTeacher()``) takes the planner's headings instead and flags its transitions as demonstrations; it
still computes Q for the priorities.

The same class serves the in-process trainer (sharing the learner's network) and the actor processes
(which load broadcast weights with ``load_weights``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from actors.adder import FleetState, NStepAdder
from actors.teachers import Teacher, TeacherClock, make_teacher
from common.lake.env import LakeBatch
from common.lake.fleet import allowed_headings, pack_headings
from common.network import QNetwork, load_arrays, noise_off
from common.protocol.transition import TransitionBatch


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


class FleetActor:
    """Acts on ``lakes`` with ``network``; ``step()`` returns the transitions completed so far."""

    def __init__(self, lakes: LakeBatch, network: QNetwork, *, gamma: float, n_step: int, mask_unsafe: bool,
                 epsilon: float = 0.0, seed: int = 0, device: str = "cpu", teacher: Teacher | None = None) -> None:
        self.lakes = lakes
        self.network = network
        self.mask_unsafe = mask_unsafe
        self.teacher = teacher
        self.gamma = gamma
        self.n_step = n_step
        self.epsilon = epsilon  # epsilon-greedy (plain network); 0 with noisy layers
        self.device = device
        self.rng = np.random.default_rng(seed)
        self.generator = torch.Generator(device=device)
        self.generator.manual_seed(seed)
        self.weights_version = 0
        self.env_steps = 0  # fleet steps, summed over lakes
        n_lakes, n_agents = lakes.n_lakes, lakes.n_agents
        self.obs, _ = lakes.reset(seed=seed)
        self.adder = NStepAdder(n_lakes, n_agents, gamma=gamma, n_step=n_step, demo=self.teacher is not None)

    @classmethod
    def from_config(cls, lakes: LakeBatch, network: QNetwork, config, *, epsilon: float = 0.0, seed: int = 0,
                    teacher: Teacher | None = None) -> FleetActor:
        """The actor a run's ``config`` (``TrainConfig``) describes: its discount, n-step and masking."""
        return cls(lakes, network, gamma=config.learner.gamma, n_step=config.learner.n_step,
                   mask_unsafe=config.network.mask_unsafe, epsilon=epsilon, seed=seed,
                   device=config.learner.device, teacher=teacher)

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
        return np.where(allowed_headings(safe), q, -np.inf)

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
        """One fleet step in every lake. Returns ``(transitions, initial priorities |TD|, finished episodes)``."""
        lakes = self.lakes
        n_lakes, n_agents = lakes.n_lakes, lakes.n_agents
        shape = self.obs.shape
        safe_now = lakes.safe_headings()  # (B, A, 8)
        q = self._q_values(self.obs.reshape(-1, *shape[2:])).reshape(n_lakes, n_agents, -1)
        q_safe = self._masked(q, safe_now)
        self.adder.bootstrap(q_safe.max(axis=2))  # the transitions completed last step end at these states
        if self.teacher is not None:
            actions = self.teacher.headings(lakes)
        else:
            actions = q_safe.argmax(axis=2)
            if self.epsilon > 0:
                self._explore(actions, safe_now)
        unc_now, cells_now = lakes.compact()
        bits_now = pack_headings(safe_now)
        q_taken = np.take_along_axis(q, actions[..., None], axis=2)[..., 0]
        obs, _, terminated, truncated, info = lakes.step(actions)
        self.env_steps += n_lakes
        unc_next, cells_next = lakes.compact()
        bits_next = pack_headings(lakes.safe_headings())
        finished: list[EpisodeRecord] = []
        ended = terminated | truncated
        last = info.get("final_info", {})  # the finished episodes' last step (SAME_STEP autoreset)
        rewards = np.where(ended[:, None], last["rewards"], info["rewards"]) if ended.any() else info["rewards"]
        for lake in range(n_lakes):
            start = FleetState(unc_now[lake].astype(np.float16), cells_now[lake].astype(np.int16), bits_now[lake])
            self.adder.add(lake, start, actions[lake], rewards[lake], q_taken[lake])
            if ended[lake]:
                final_safe = last["safe_headings"][lake]
                final = FleetState(last["uncertainty_water"][lake].astype(np.float16),
                                   last["cells"][lake].astype(np.int16), pack_headings(final_safe))
                q_final = None
                if not terminated[lake]:  # truncated: bootstrap from the final state
                    q_final = self._masked(self._q_values(info["final_obs"][lake]), final_safe).max(axis=1)
                self.adder.end_episode(lake, final, bool(terminated[lake]), q_final)
                finished.append(EpisodeRecord(
                    lake=lake, reward=float(last["episode_return"][lake]), length=int(last["episode_length"][lake]),
                    final_uncertainty=float(last["mean_uncertainty"][lake]),
                    final_water_uncertainty=float(last["water_uncertainty"][lake]),
                    collisions=int(last["collisions"][lake].sum()), distance=float(last["distance"][lake]),
                    weights_version=self.weights_version))
            else:
                self.adder.advance(lake, FleetState(unc_next[lake].astype(np.float16),
                                                    cells_next[lake].astype(np.int16), bits_next[lake]))
        self.obs = obs
        batch, td = self.adder.take()
        if batch is None:
            return None, None, finished
        return batch, td, finished

    def finish(self) -> tuple[TransitionBatch | None, np.ndarray | None, int]:
        """When the actor stops: the transitions completed by the last step (they wait for the max Q at the
        lakes' current states: one more forward pass gives it) and the number of transitions dropped, those of
        the last ``n_step - 1`` steps at most of each lake, whose n-step return is not complete
        (``NStepAdder.unfinished``). Returns ``(transitions, initial priorities |TD|, dropped)``."""
        if self.adder.waiting:
            shape = self.obs.shape
            q = self._q_values(self.obs.reshape(-1, *shape[2:])).reshape(shape[0], shape[1], -1)
            self.adder.bootstrap(self._masked(q, self.lakes.safe_headings()).max(axis=2))
        batch, td = self.adder.take()
        return batch, td, self.adder.unfinished()

    def _explore(self, actions: np.ndarray, safe: np.ndarray) -> None:
        """Epsilon-greedy (plain network): replace headings by uniformly random (safe, when masking) ones."""
        allowed = allowed_headings(safe) if self.mask_unsafe else np.ones_like(safe)
        flat_allowed = allowed.reshape(-1, allowed.shape[-1])
        flat_actions = actions.reshape(-1)
        for k in np.flatnonzero(self.rng.random(actions.size) < self.epsilon):
            flat_actions[k] = self.rng.choice(np.flatnonzero(flat_allowed[k]))


class TeacherLakes:
    """A run's teacher lakes (``teacher_lakes``, ``teacher``, ``teacher_share``): a teacher ``FleetActor`` on
    lakes of its own, following the planner ``teacher`` names, and the clock that decides when it steps. The
    actor processes and the in-process trainer both step their policy lakes, then this."""

    def __init__(self, config, network: QNetwork, *, seed: int, planner_seed: int) -> None:
        self.lakes = LakeBatch(config.teacher_lakes, config.env)
        self.planner = make_teacher(config.teacher, self.lakes, planner_seed)
        self.actor = FleetActor.from_config(self.lakes, network, config, seed=seed, teacher=self.planner)
        self.clock = TeacherClock(config.teacher_share)

    @classmethod
    def from_config(cls, config, network: QNetwork, *, seed: int, planner_seed: int) -> TeacherLakes | None:
        """The teacher lakes ``config`` (``TrainConfig``) asks for, or ``None`` when it asks for none (``build``
        gives the seeds)."""
        if not config.teacher_lakes:
            return None
        return cls(config, network, seed=seed, planner_seed=planner_seed)

    @property
    def n_lakes(self) -> int:
        return self.lakes.n_lakes

    def step(self) -> tuple[TransitionBatch | None, np.ndarray | None, list[EpisodeRecord]] | None:
        """One fleet step of the teacher lakes if the clock says it is due (``FleetActor.step``'s result, the
        transitions flagged as demonstrations), else ``None``; the step's time goes on the clock."""
        if not self.clock.due():
            return None
        started = time.perf_counter()
        out = self.actor.step()
        self.clock.add(time.perf_counter() - started)
        return out


TEACHER_SEED_OFFSET = 7_777_777  # the teacher lakes' generator: apart from the policy lakes' of the same seed


def build(config, lakes: LakeBatch, network: QNetwork, *, seed: int,
          epsilon: float = 0.0) -> tuple[FleetActor, TeacherLakes | None]:
    """What ``config`` (``TrainConfig``) makes of an actor, for the actor process and the in-process trainer
    alike: the policy lakes' ``FleetActor`` (generator ``seed``, exploring with ``epsilon`` when the network has
    no noise) and the teacher lakes ``config`` asks for (or ``None``), whose generator is ``seed +
    TEACHER_SEED_OFFSET`` and whose planner's is ``seed``."""
    actor = FleetActor.from_config(lakes, network, config, epsilon=epsilon, seed=seed)
    teacher = TeacherLakes.from_config(config, network, seed=seed + TEACHER_SEED_OFFSET, planner_seed=seed)
    return actor, teacher
