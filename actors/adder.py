"""The adder (Acme's word): what writes an actor's experience to replay, as n-step transitions with their
initial priorities.

Per lake it keeps the steps of the current episode that have no n-step return yet. A step taken from state
``s_t`` completes when ``n`` steps have followed it, or when its episode ends:

    R        = sum_{k < K} gamma**k r_{t+k}          (K = n, or the K < n steps left when the episode ended)
    discount = gamma**K                              (0 when the episode terminated: no bootstrap; when it
                                                      was truncated, the budget ran out, we bootstrap)
    s'       = s_{t+K}                               (the final state of an ended episode)
    priority = |R + discount * max_{a safe} Q(s', a) - Q(s_t, a_t)|

``Q(s_t, a_t)`` is the value the actor acted on. ``max Q(s')`` comes from the actor's next forward pass over
the lakes (``bootstrap``), or for an ended episode from a forward of its final observation
(``end_episode``), so a transition leaves one step after it completes and acting costs one forward per step.
The replay store adds its ``eps`` to these priorities.

Usage, once per fleet step of the actor::

    adder.bootstrap(q_max)                         # (B, A) max safe Q at the lakes' current states
    ... act, step the lakes ...
    adder.add(lake, start, actions, rewards, q_taken)              # for every lake
    adder.end_episode(lake, final, terminated, q_final_max)        # the lakes whose episode ended
    adder.advance(lake, next_state)                                # the others
    batch, priorities = adder.take()

and once when the actor stops: ``bootstrap`` at the lakes' current states, ``take`` (the complete steps go
out), ``unfinished()`` (the steps still short of n, which are dropped and counted).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from common.protocol.transition import TransitionBatch


@dataclass(frozen=True)
class FleetState:
    """The compact state of one lake that a transition stores: the map and where every boat is."""

    uncertainty: np.ndarray  # (n_water,) float16
    cells: np.ndarray  # (n_agents, 2) int16
    safe: np.ndarray  # (n_agents,) uint8, each boat's safe headings as a bitmask


@dataclass(frozen=True)
class _Step:
    start: FleetState
    actions: np.ndarray  # (A,)
    rewards: np.ndarray  # (A,)
    q_taken: np.ndarray  # (A,)


class NStepAdder:
    """n-step folding, bootstrapping and initial priorities for ``n_lakes`` lakes of ``n_agents`` boats."""

    def __init__(self, n_lakes: int, n_agents: int, *, gamma: float, n_step: int, demo: bool = False) -> None:
        if n_step < 1:
            raise ValueError(f"n_step: must be >= 1, got {n_step}")
        self.n_agents = n_agents
        self.gamma = float(gamma)
        self.n_step = int(n_step)
        self.demo = demo  # the steps are a teacher's: flag every transition as a demonstration
        self._pending: list[deque[_Step]] = [deque() for _ in range(n_lakes)]
        # complete transitions waiting for max Q(s') from the next forward pass: (lake, step, R, s', discount)
        self._waiting: list[tuple[int, _Step, np.ndarray, FleetState, float]] = []
        # complete transitions with their max Q(s'), ready to leave: (step, R, s', discount, q_next)
        self._ready: list[tuple[_Step, np.ndarray, FleetState, float, np.ndarray]] = []
        self._agents = np.arange(n_agents, dtype=np.int16)

    def add(self, lake: int, start: FleetState, actions: np.ndarray, rewards: np.ndarray,
            q_taken: np.ndarray) -> None:
        """One fleet step of ``lake`` from ``start``: headings ``(A,)``, rewards ``(A,)``, ``Q(s, a)`` ``(A,)``."""
        self._pending[lake].append(_Step(start, np.array(actions), np.array(rewards, dtype=np.float64),
                                         np.array(q_taken, dtype=np.float64)))

    def advance(self, lake: int, state: FleetState) -> None:
        """``lake``'s episode goes on at ``state``: the oldest step completes if ``n`` steps followed it."""
        queue = self._pending[lake]
        if len(queue) == self.n_step:
            ret, horizon = self._n_step_return(queue)
            self._waiting.append((lake, queue.popleft(), ret, state, self.gamma**horizon))

    def end_episode(self, lake: int, final: FleetState, terminated: bool, q_final_max: np.ndarray | None) -> None:
        """``lake``'s episode ended at ``final``: every pending step completes. ``q_final_max`` ``(A,)`` is
        the max safe Q at ``final`` (unused, and may be None, when ``terminated``)."""
        queue = self._pending[lake]
        q_next = np.zeros(self.n_agents) if terminated else np.asarray(q_final_max, dtype=np.float64)
        while queue:
            ret, horizon = self._n_step_return(queue)
            discount = 0.0 if terminated else self.gamma**horizon
            self._ready.append((queue.popleft(), ret, final, discount, q_next))

    def bootstrap(self, q_max: np.ndarray) -> None:
        """``q_max`` ``(B, A)``: the max safe Q at every lake's current state, which is the next state of the
        transitions completed by the last ``advance``."""
        for lake, step, ret, state, discount in self._waiting:
            self._ready.append((step, ret, state, discount, np.asarray(q_max[lake], dtype=np.float64)))
        self._waiting = []

    def take(self) -> tuple[TransitionBatch | None, np.ndarray | None]:
        """The transitions ready to leave (one per boat and step) and their priorities ``|TD|`` ``(N,)``."""
        if not self._ready:
            return None, None
        items, self._ready = self._ready, []
        n_agents = self.n_agents
        count = len(items) * n_agents
        starts = [step.start for step, *_ in items]
        nexts = [item[2] for item in items]

        def per_boat(arrays: list[np.ndarray]) -> np.ndarray:  # one lake state for each of its boats
            return np.repeat(np.stack(arrays), n_agents, axis=0)

        batch = TransitionBatch(
            uncertainty=per_boat([s.uncertainty for s in starts]),
            cells=per_boat([s.cells for s in starts]),
            agent=np.tile(self._agents, len(items)),
            action=np.concatenate([step.actions for step, *_ in items]).astype(np.uint8),
            reward=np.concatenate([item[1] for item in items]).astype(np.float32),
            next_uncertainty=per_boat([s.uncertainty for s in nexts]),
            next_cells=per_boat([s.cells for s in nexts]),
            discount=np.repeat(np.array([item[3] for item in items], dtype=np.float32), n_agents),
            safe=np.concatenate([s.safe for s in starts]).astype(np.uint8),
            next_safe=np.concatenate([s.safe for s in nexts]).astype(np.uint8),
            demo=np.full(count, 1 if self.demo else 0, dtype=np.uint8),
        )
        q_taken = np.concatenate([step.q_taken for step, *_ in items])
        q_next = np.concatenate([item[4] for item in items])
        td = batch.reward.astype(np.float64) + batch.discount.astype(np.float64) * q_next - q_taken
        return batch, np.abs(td)

    @property
    def waiting(self) -> int:
        """Complete steps waiting for ``bootstrap`` (one per lake whose last ``advance`` completed one)."""
        return len(self._waiting)

    def unfinished(self) -> int:
        """The transitions (one per boat) of the steps that have no n-step return yet: at most ``n - 1`` per
        lake, the last steps of its episode. An actor that stops drops them (their return is not known)."""
        return sum(len(queue) for queue in self._pending) * self.n_agents

    def _n_step_return(self, queue: deque[_Step]) -> tuple[np.ndarray, int]:
        ret = np.zeros(self.n_agents)
        for k, step in enumerate(queue):
            ret += self.gamma**k * step.rewards
        return ret, len(queue)
