"""The policies compared in section 5.3 of the paper, plus a greedy yardstick, behind one interface.

A policy is reset at the start of a mission and then asked for one heading per boat each step::

    policy.reset(env, rng)              # after env.reset(options=scenario); rng: the mission's generator
    headings = policy.act(env, obs)     # (n_agents,) int64; the harness then calls env.step(headings)

``act`` may read the live env (``safe_headings()``, positions, ``clone()``, its state arrays) but never
steps it; planners roll out on copies (``planners.rollouts``). ``policy.report()`` gives plain numbers
about the work done (GA evaluations, fitness history).

Specs (``make_policy``):

``rss``     random safe search: each boat picks uniformly among the headings that keep it on water.
``rw``      random wandering: keep the heading until the next move would hit land, then a random safe
            heading other than the current one (and other than its reverse, when another is safe, so the
            boat does not retrace its steps: the paper's "avoid going back in its footsteps").
``ga``      offline GA: at reset, optimise the whole joint plan (boats x steps) on copies of the mission
            (fitness = the episode's return, death penalty for colliding plans), then play it.
``rhH``     receding horizon (e.g. ``rh5``, ``rh10``): each step, a GA optimises the next ``H`` joint headings
            from a copy of the current state; the first is executed. The population is seeded with the
            previous step's best plan shifted by one step, and random-wandering / random-safe plans.
``lawnmower`` coverage as field teams fly it: the water in one band per boat, each swept by parallel lines
            (every 2nd or 3rd row or column); the best of a few variants by exact U, planned at reset
            (``planners.lawnmower``).
``sa``, ``saN`` the offline optimiser: simulated annealing over the whole joint plan, seeded by the lawnmower
            variants, at reset (``planners.annealing``); ``N`` is its budget in seconds of moves (``sa`` =
            ``sa10``), counted in moves so that a mission's plan is the same on any machine.
``greedy``  each boat in turn takes the safe heading whose sample would reduce the map's uncertainty most,
            given the samples the boats before it have chosen this step (exact GP / legacy arithmetic).
``drl:PATH`` the trained Q-network of a learner checkpoint or policy file, greedy with the noise off (mean
            weights), over the safe headings when it was trained so (``network.mask_unsafe``).
            ``drl:pretrained`` and ``drl:pretrained-legacy`` are the policies shipped with the package
            (``common/pretrained``: trained on the gp and the legacy model).
``drlH:PATH`` (e.g. ``drl5:pretrained-legacy``) the same network with an ``H``-step look-ahead at every step
            (decision-time search, ``NetworkRollout``): each boat tries each of its safe headings on a copy of
            the lake, the fleet then plays the network's headings for ``H - 1`` steps, and the boat takes the
            heading with the best discounted own reward plus the network's value at the end. No GA, and a
            fraction of ``rh10``'s seconds a mission (docs/experiments/2026-12-25-network-search.md).

GA budgets: ``DEFAULT_OFFLINE_GA`` (population 100 x 120 generations) and ``DEFAULT_RECEDING_GA``
(population 32 x 16 generations per step); what they cost: docs/evaluation.md.
"""

from __future__ import annotations

import contextlib
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from common.config import EnvSettings
from common.lake.env import LakeEnv
from common.lake.fleet import N_HEADINGS, allowed_headings
from planners.baselines import (
    ANNEALER_SPEC,
    Greedy,
    OfflineAnnealer,
    OfflineGA,
    Policy,
    RandomSafeSearch,
    RandomWandering,
    RecedingHorizon,
    annealer_seconds,
)
from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA, GASettings
from planners.rollouts import ROLLOUT_KERNEL_CUTOFF

BASELINES = ("rss", "rw", "ga", "rh5", "rh10", "greedy", "lawnmower", "sa")


_ONE_THREAD = {"depth": 0}  # > 0: inside ``one_thread`` (or a process pinned to one thread, ``pin_one_thread``)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run the block on one thread: torch's intra-op pool (where torch is imported) and the OpenMP / BLAS
    pools (``threadpoolctl``), restored after. Every mission is played so (``harness.run_mission``), so the
    seconds a mission of ``lakefleet evaluate`` are one thread's whatever ``--workers``: torch's default of a
    thread per core spin-waits against the other processes of a busy machine. Nested blocks (and a process
    pinned by ``pin_one_thread``) set torch's pool only: ``threadpoolctl`` scans the loaded libraries, up to
    tens of milliseconds a call."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else 1
    if before != 1:
        torch.set_num_threads(1)
    _ONE_THREAD["depth"] += 1
    try:
        if _ONE_THREAD["depth"] == 1:
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=1):
                yield
        else:
            yield
    finally:
        _ONE_THREAD["depth"] -= 1
        if before != 1:
            torch.set_num_threads(before)


def pin_one_thread() -> None:
    """This whole process on one thread (a worker process of the evaluation): torch, OpenMP and BLAS."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    torch = sys.modules.get("torch")
    if torch is None:
        try:
            import torch
        except ImportError:
            torch = None
    if torch is not None:
        torch.set_num_threads(1)
    _ONE_THREAD["depth"] += 1


class NetworkPolicy:
    """``drl:PATH``: argmax of the checkpoint's online Q-network for each boat's observation, noise off."""

    name = "drl"

    def __init__(self, path: str | Path, settings: EnvSettings) -> None:
        try:
            import torch

            from common.config import NetworkConfig
            from common.network import build_network
            from common.policy_file import load_policy
        except ImportError as err:
            raise ValueError(f"drl:{path}: the network code is not available ({err})") from None
        if not Path(path).is_file():
            raise ValueError(f"drl:{path}: no such checkpoint file")
        self.torch = torch
        try:
            policy = load_policy(path)
        except ValueError as err:
            raise ValueError(f"drl:{err}") from None
        # the lake settings of the run that trained it, where the file carries them (a policy file or checkpoint
        # of a run does; the shipped ones too, also in common/pretrained/<model>.toml)
        trained = policy["extra"].get("config", {}).get("env", {}).get("model")
        if trained is not None and trained != settings.model:
            raise ValueError(other_model(f"drl:{path}", trained, settings.model))
        obs_shape = tuple(int(x) for x in policy["obs_shape"])
        from common.lake.env import lake_geometry

        # load_policy fills in the settings a file predates as the code then behaved (a network saved before
        # masks existed was trained to avoid land by itself, one saved before noise_in was noisy everywhere)
        config = NetworkConfig(**policy["network_config"])
        lake = tuple(lake_geometry(settings).shape)
        if config.kind == "ego" and config.ego_reach > 0:  # a fixed view: the layers fit any map
            obs_shape = (obs_shape[0], *lake)
        elif tuple(obs_shape[1:]) != lake:
            raise ValueError(f"drl:{path}: the network takes a {obs_shape[1]}x{obs_shape[2]} lake (rows x "
                             f"columns), the missions' map {settings.map} is {lake[0]}x{lake[1]}; a network "
                             "with network.ego_reach > 0 acts on any map")
        self.mask_unsafe = config.mask_unsafe
        self.network = build_network(config, obs_shape)
        self.network.load_state_dict(policy["weights"])
        self.network.set_noise(False)
        self.network.eval()
        self.obs_shape = obs_shape
        self.path = str(path)
        # the discount its Q-values were learned with (a file without its run's config: the default's)
        from common.config import LearnerConfig

        learner = policy["extra"].get("config", {}).get("learner", {})
        self.gamma = float(learner.get("gamma", LearnerConfig().gamma))

    def reset(self, env: LakeEnv, rng: np.random.Generator) -> None:
        want = tuple(env.observation_space.shape[1:])
        if want != self.obs_shape:
            raise ValueError(f"drl:{self.path}: the network takes observations {self.obs_shape}, "
                             f"the lake gives {want}")

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        with self.torch.no_grad():
            q = self.network(self.torch.as_tensor(observation, dtype=self.torch.float32)).numpy()
        return self.masked(q, env.safe_headings()).argmax(axis=1).astype(np.int64)

    def masked(self, q: np.ndarray, safe: np.ndarray) -> np.ndarray:
        """``q`` with the unsafe headings at ``-inf`` when the network was trained with masks, as it was trained:
        only headings that keep the boat on water (a boat with no safe heading keeps all)."""
        if not self.mask_unsafe:
            return q
        return np.where(allowed_headings(safe), q, -np.inf)

    def report(self) -> dict[str, Any]:
        return {"checkpoint": self.path}


class NetworkRollout(NetworkPolicy):
    """``drlH:PATH``: the network's greedy policy improved by an ``H``-step look-ahead at every step.

    For every boat ``i`` and every heading ``a`` safe for it, one copy of the lake (a ``LakeBatch`` lake, the
    state copied as the planners copy it) plays ``a`` for boat ``i`` and the network's own heading for the
    other boats, then ``H - 1`` more steps in which every boat takes the network's heading (greedy over its
    safe headings). The score of ``(i, a)`` is boat ``i``'s own discounted reward over those ``H`` steps (the
    env's decoupled reward, crowding penalty included) plus ``gamma**H`` times its network value
    ``max_a' Q`` at the end, ``gamma`` the discount the network learned with; a rollout that reaches the
    episode's end adds no value after it, and the horizon shrinks to the steps the episode has left. Each boat
    takes its best-scoring heading (ties: the lowest heading index); the boats choose independently, each
    assuming the others follow the network. ``H = 1`` is a one-step look-ahead, ``r + gamma max Q(s')`` with
    the exact reward.

    It costs ``H`` network passes over ``n_agents * 8 * n_agents`` observations and ``H`` fleet steps of
    ``n_agents * 8`` lakes per step (the views come from the lake's compact state, ``build_ego_views``, for
    the ``ego`` network). Rollouts use the planners' kernel cutoff (``rollouts.ROLLOUT_KERNEL_CUTOFF``;
    ``kernel_cutoff=None``: the mission's own, exact rollouts).
    A slow twin in ``tests/test_rollout_policy.py`` scores every heading with ``LakeEnv.clone()``.
    """

    def __init__(self, path: str | Path, settings: EnvSettings, horizon: int,
                 kernel_cutoff: float | None = ROLLOUT_KERNEL_CUTOFF) -> None:
        if horizon < 1:
            raise ValueError(f"drl{horizon}: the look-ahead horizon must be at least 1 step")
        super().__init__(path, settings)
        from common.lake.env import LakeBatch, lake_geometry
        from planners.rollouts import rollout_settings

        self.horizon = int(horizon)
        self.name = f"drl{self.horizon}"
        self.geometry = lake_geometry(settings)
        self.batch = LakeBatch(settings.n_agents * N_HEADINGS, rollout_settings(settings, kernel_cutoff))
        self.fleet_steps = 0

    def q_values(self, var: np.ndarray, cells: np.ndarray, agent: np.ndarray | None = None) -> np.ndarray:
        """Q ``(L, n_agents, 8)`` of every boat of ``L`` lakes from their uncertainty ``(L, n_water)`` and
        cells ``(L, n_agents, 2)``, noise off; with ``agent (L,)`` only that boat's of each lake, ``(L, 8)``."""
        lakes, boats = cells.shape[:2]
        if agent is None:
            return self.q_values(np.repeat(var, boats, axis=0), np.repeat(cells, boats, axis=0),
                                 np.tile(np.arange(boats), lakes)).reshape(lakes, boats, -1)
        with self.torch.no_grad():
            inputs = self.network.inputs_from_compact(self.geometry, var, cells, agent)
            return self.network.q_values(*inputs).numpy()

    def scores(self, env: LakeEnv) -> np.ndarray:
        """``(n_agents, 8)``: the look-ahead score of each boat's each heading now, ``-inf`` where unsafe
        (where the network was trained with masks)."""
        from planners.rollouts import copy_lake_state

        n = env.settings.n_agents
        state = self.batch.state
        safe_now = env.safe_headings()
        own = self.masked(self.q_values(env.state.var[:1], env.state.cells()[:1])[0], safe_now).argmax(axis=1)
        rows = np.arange(n * N_HEADINGS)
        boat = np.repeat(np.arange(n), N_HEADINGS)
        heading = np.tile(np.arange(N_HEADINGS), n)
        tried = safe_now[boat, heading] | (not self.mask_unsafe)
        actions = np.repeat(own[None], len(rows), axis=0)
        actions[rows, boat] = np.where(tried, heading, own[boat])
        copy_lake_state(env, self.batch)
        horizon = min(self.horizon, env.settings.max_steps - env.steps)
        total = np.zeros(len(rows))
        going = np.ones(len(rows), dtype=bool)
        discount = 1.0
        for t in range(horizon):
            rewards = state.step(actions, rows)
            self.fleet_steps += len(rows)
            total += np.where(going, discount * rewards[rows, boat], 0.0)
            discount *= self.gamma
            going &= ~(state.terminated() | state.truncated())
            if not going.any():
                break
            if t == horizon - 1:  # the leaf: only the deciding boat's value
                leaf = self.q_values(state.var, state.cells(), boat)
                value = self.masked(leaf, state.safe_headings()[rows, boat]).max(axis=1)
                total += np.where(going, discount * value, 0.0)
            else:
                actions = self.masked(self.q_values(state.var, state.cells()), state.safe_headings()).argmax(axis=2)
        return np.where(tried, total, -np.inf).reshape(n, N_HEADINGS)

    def act(self, env: LakeEnv, observation: np.ndarray) -> np.ndarray:
        return self.scores(env).argmax(axis=1).astype(np.int64)

    def report(self) -> dict[str, Any]:
        return {"checkpoint": self.path, "horizon": self.horizon, "fleet_steps": self.fleet_steps}


NETWORK_SPEC = re.compile(r"drl([1-9]\d*)?:(.+)")  # drl:PATH, or drlH:PATH with H >= 1


def network_spec(spec: str) -> tuple[int, str] | None:
    """``(horizon, path)`` of a network spec (``drl:PATH`` -> 0, ``drlH:PATH`` -> H), ``None`` for others."""
    match = NETWORK_SPEC.fullmatch(spec)
    return None if match is None else (int(match.group(1) or 0), match.group(2))


def policy_label(spec: str) -> str:
    """The name a spec is reported under (``drl:runs/x.pt`` -> ``drl``, ``drl5:pretrained`` -> ``drl5``), and
    the name its missions' seeds are drawn for (``harness.mission_seed``)."""
    return spec.split(":", 1)[0] if network_spec(spec) else spec


def policy_labels(specs: list[str]) -> list[str]:
    """The names an evaluation reports ``specs`` under, one each, all different: ``policy_label``'s, except
    that several ``drl:`` specs are told apart by the shipped policy's name or the file's stem
    (``drl:pretrained``, ``drl:minute-0080.0``; ``-2``, ``-3`` after a stem already taken). A spec listed twice
    is refused."""
    if len(set(specs)) != len(specs):
        raise ValueError(f"policies: a policy is listed twice ({','.join(specs)})")
    kinds = [policy_label(spec) for spec in specs]
    labels: list[str] = []
    for spec, kind in zip(specs, kinds, strict=True):
        parsed = network_spec(spec)
        several = parsed is not None and kinds.count(kind) > 1
        label = f"{kind}:{Path(parsed[1]).stem}" if several else kind
        if label in labels:
            label = next(f"{label}-{k}" for k in range(2, len(specs) + 2) if f"{label}-{k}" not in labels)
        labels.append(label)
    return labels


def check_spec(spec: str) -> None:
    """Refuse an unknown policy spec (without building anything)."""
    if spec in ("rss", "rw", "ga", "greedy", "lawnmower") or re.fullmatch(r"rh[1-9]\d*", spec):
        return
    if ANNEALER_SPEC.fullmatch(spec):
        return
    if network_spec(spec) is not None:
        return
    raise ValueError(f"policies: unknown policy {spec!r} (known: rss, rw, ga, rhH e.g. rh5, greedy, lawnmower, "
                     "sa, saN e.g. sa60, drl:PATH, "
                     "drl:pretrained, drl:pretrained-legacy, drlH:PATH e.g. drl5:pretrained)")


def other_model(spec: str, trained: str, model: str) -> str:
    """The refusal of a network trained on the uncertainty model ``trained`` for missions of ``model``."""
    from common.pretrained import PRETRAINED

    shipped = next(f"drl:{name}" for name, of in PRETRAINED.items() if of == model)
    return (f"{spec}: the network was trained on the {trained} model, the missions are of the {model} model "
            f"(play it with --model {trained}, or play {shipped} on the {model} model)")


def check_policy_model(name: str, model: str) -> None:
    """Refuse ``drl:NAME`` when NAME is a shipped policy of another uncertainty model than ``model`` (the
    missions'), before its file is loaded. (A policy file's own lake settings are checked as it is loaded.)"""
    from common.pretrained import PRETRAINED

    trained = PRETRAINED.get(name)
    if trained is not None and trained != model:
        raise ValueError(other_model(f"drl:{name}", trained, model))


def resolve_policy_path(name: str) -> Path:
    """The file behind ``drl:NAME``: a shipped policy (``pretrained``: the gp model's, ``pretrained-legacy``:
    the legacy model's; ``common/pretrained``) or a path."""
    from common.pretrained import PRETRAINED, pretrained_path

    return pretrained_path(name) if name in PRETRAINED else Path(name)


def make_policy(spec: str, settings: EnvSettings, offline_ga: GASettings = DEFAULT_OFFLINE_GA,
                receding_ga: GASettings = DEFAULT_RECEDING_GA) -> Policy:
    """Build the policy named by ``spec`` for missions with ``settings``."""
    check_spec(spec)
    if spec == "rss":
        return RandomSafeSearch()
    if spec == "rw":
        return RandomWandering()
    if spec == "ga":
        return OfflineGA(settings, offline_ga)
    if spec == "greedy":
        return Greedy()
    if spec == "lawnmower":
        from planners.lawnmower import Lawnmower

        return Lawnmower(settings)
    seconds = annealer_seconds(spec)
    if seconds is not None:
        return OfflineAnnealer(settings, seconds)
    if spec.startswith("rh"):
        return RecedingHorizon(settings, int(spec[2:]), receding_ga)
    horizon, name = network_spec(spec)  # type: ignore[misc]
    check_policy_model(name, settings.model)
    if horizon:
        return NetworkRollout(resolve_policy_path(name), settings, horizon)
    return NetworkPolicy(resolve_policy_path(name), settings)
