"""The actor against an independent fold of what the lakes did: n-step returns and discounts (truncation
bootstraps with gamma^k, termination does not), the safe-heading masks, initial priorities, the teacher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from actors.actor import FleetActor
from actors.teachers import GreedyTeacher
from common.config import NetworkConfig
from common.lake.env import LakeBatch
from common.lake.fleet import pack_headings
from common.network import build_network
from common.protocol.transition import TransitionBatch

GAMMA = 0.9


class LoggedLakes(LakeBatch):
    """A ``LakeBatch`` that writes down every step: the state before, the headings, what came back."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.log: list[dict] = []

    def step(self, actions):
        before = {"unc": self.state.var.astype(np.float16), "cells": self.state.cells().astype(np.int16),
                  "safe": self.safe_headings(), "actions": np.array(actions).copy()}
        obs, reward, terminated, truncated, info = super().step(actions)
        after = {"unc": self.state.var.astype(np.float16), "cells": self.state.cells().astype(np.int16),
                 "safe": self.safe_headings()}
        rewards = info["rewards"].copy()
        for b in np.flatnonzero(terminated | truncated):  # a finished lake's next state is its final one
            last = info["final_info"]
            after["unc"][b] = last["uncertainty_water"][b]
            after["cells"][b] = last["cells"][b]
            after["safe"][b] = last["safe_headings"][b]
            rewards[b] = last["rewards"][b]
        self.log.append({"before": before, "after": after, "rewards": rewards,
                         "terminated": terminated.copy(), "truncated": truncated.copy()})
        return obs, reward, terminated, truncated, info


def lake_map(tmp_path: Path) -> str:
    grid = np.zeros((9, 8), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    grid[4, 3] = 0
    np.save(tmp_path / "lake.npy", grid)
    return str(tmp_path / "lake.npy")


def expected_transitions(log: list[dict], n_lakes: int, n_agents: int, n_step: int) -> dict:
    """Every complete n-step transition of the log, listed under (start uncertainty, cells, boat): a boat that
    collides resamples where it is, so two states can round to the same float16 map."""
    out: dict[tuple, list[dict]] = {}
    for lake in range(n_lakes):
        starts = []  # step indices of this lake's current episode
        for t, record in enumerate(log):
            starts.append(t)
            done = bool(record["terminated"][lake] or record["truncated"][lake])
            ready = starts if done else (starts[:1] if len(starts) == n_step else [])
            for t0 in ready:
                steps = range(t0, t + 1)
                last = log[t]
                for i in range(n_agents):
                    ret = sum(GAMMA ** (s - t0) * log[s]["rewards"][lake, i] for s in steps)
                    discount = 0.0 if last["terminated"][lake] else GAMMA ** len(steps)
                    first = log[t0]["before"]
                    key = (first["unc"][lake].tobytes(), first["cells"][lake].tobytes(), i)
                    out.setdefault(key, []).append({
                        "action": first["actions"][lake, i], "reward": ret, "discount": discount,
                        "safe": pack_headings(first["safe"][lake, i]), "next_unc": last["after"]["unc"][lake],
                        "next_cells": last["after"]["cells"][lake],
                        "next_safe": pack_headings(last["after"]["safe"][lake, i])})
            if done:
                starts = []
            elif len(starts) == n_step:
                starts = starts[1:]
    return out


def run_actor(actor: FleetActor, steps: int) -> tuple[TransitionBatch, np.ndarray]:
    batches, priorities = [], []
    for _ in range(steps):
        batch, prio, _ = actor.step()
        if batch is not None:
            batches.append(batch)
            priorities.append(prio)
    return TransitionBatch.concatenate(batches), np.concatenate(priorities)


@pytest.mark.parametrize("n_step", [1, 3])
def test_transitions_are_the_n_step_fold_of_what_the_lakes_did(tmp_path, n_step):
    """Collisions allowed (no masks) and a low collision limit, so episodes both terminate and truncate."""
    lakes = LoggedLakes(3, map=lake_map(tmp_path), n_agents=2, distance_budget=6.0, max_collisions=1)
    torch.manual_seed(0)  # the network's initial weights, so the run is the same every time
    net = build_network(NetworkConfig(kind="ego", noisy=False, mask_unsafe=False), (4, 9, 8))
    actor = FleetActor(lakes, net, gamma=GAMMA, n_step=n_step, epsilon=0.5, seed=1, mask_unsafe=False)
    batch, _ = run_actor(actor, 40)
    expected = expected_transitions(lakes.log, 3, 2, n_step)
    terminated = sum(r["terminated"].sum() for r in lakes.log)
    truncated_only = sum((r["truncated"] & ~r["terminated"]).sum() for r in lakes.log)
    assert terminated > 0 and truncated_only > 0  # both endings happened
    # every expected transition has come out but those of the last step (waiting for the next Q)
    count = sum(len(v) for v in expected.values())
    assert count - len(batch) <= 3 * 2 and len(batch) > 100

    def same(k: int, want: dict) -> bool:
        return (batch.action[k] == want["action"] and abs(batch.reward[k] - want["reward"]) <= 1e-5
                and abs(batch.discount[k] - want["discount"]) <= 1e-6 and batch.safe[k] == want["safe"]
                and batch.next_safe[k] == want["next_safe"]
                and np.array_equal(batch.next_uncertainty[k], want["next_unc"])
                and np.array_equal(batch.next_cells[k], want["next_cells"]))

    for k in range(len(batch)):
        key = (batch.uncertainty[k].tobytes(), batch.cells[k].tobytes(), int(batch.agent[k]))
        candidates = expected.get(key, [])
        match = next((j for j, want in enumerate(candidates) if same(k, want)), None)
        assert match is not None, f"transition {k} is none of the {len(candidates)} expected from its state"
        candidates.pop(match)
    assert not batch.demo.any()
    assert (batch.discount == 0).any() and np.isclose(batch.discount, GAMMA**n_step).any()
    if n_step > 1:  # the last steps of a truncated episode bootstrap after fewer steps, with gamma^k
        assert np.isclose(batch.discount, GAMMA).any()


def test_masked_actor_only_takes_safe_headings_and_priorities_use_the_safe_max(tmp_path):
    lakes = LoggedLakes(4, map=lake_map(tmp_path), n_agents=3, distance_budget=8.0)
    torch.manual_seed(1)
    net = build_network(NetworkConfig(kind="ego", noisy=False), (4, 9, 8))
    actor = FleetActor(lakes, net, gamma=GAMMA, n_step=1, mask_unsafe=True, seed=2)
    batch, priorities = run_actor(actor, 30)
    for record in lakes.log:
        taken = np.take_along_axis(record["before"]["safe"], record["before"]["actions"][..., None], axis=2)[..., 0]
        assert taken.all(), "an unsafe heading was taken"
    assert sum(r["terminated"].sum() for r in lakes.log) == 0  # no collision, ever
    # priorities: |r + d max_{safe'} Q(s') - Q(s, a)| with the (deterministic) network, one by one
    from common.lake.obs import build_observations

    geometry = lakes.geometry
    with torch.no_grad():
        q = net(torch.from_numpy(build_observations(geometry, batch.uncertainty, batch.cells, batch.agent))).numpy()
        q_next = net(torch.from_numpy(build_observations(geometry, batch.next_uncertainty, batch.next_cells,
                                                         batch.agent))).numpy()
    for k in range(len(batch)):
        safe_next = [h for h in range(8) if batch.next_safe[k] >> h & 1]
        target = batch.reward[k] + batch.discount[k] * max(q_next[k, h] for h in safe_next)
        assert priorities[k] == pytest.approx(abs(target - q[k, batch.action[k]]), rel=1e-3, abs=1e-4)


def test_teacher_actor_takes_the_greedy_headings_and_flags_demonstrations(tmp_path):
    lakes = LoggedLakes(2, map=lake_map(tmp_path), n_agents=2, distance_budget=8.0)
    twin = LakeBatch(2, map=lake_map(tmp_path), n_agents=2, distance_budget=8.0)
    net = build_network(NetworkConfig(kind="ego"), (4, 9, 8))
    actor = FleetActor(lakes, net, gamma=GAMMA, n_step=2, mask_unsafe=True, seed=3, teacher=GreedyTeacher())
    twin.reset(seed=3)
    batch, _ = run_actor(actor, 20)
    for record in lakes.log:  # the twin follows the greedy rule by itself and stays in step
        np.testing.assert_array_equal(record["before"]["actions"], twin.greedy_headings())
        twin.step(record["before"]["actions"])
    assert batch.demo.all() and len(batch) > 0


def test_pending_transitions_go_out_as_whole_messages_and_the_remainder_waits() -> None:
    from actors.service import message_parts

    rng = np.random.default_rng(11)
    for _ in range(300):
        count, size, everything = int(rng.integers(0, 400)), int(rng.integers(1, 80)), bool(rng.integers(2))
        parts, rest = message_parts(count, size, everything)
        sent = [int(i) for part in parts for i in part]
        assert sent + [int(i) for i in rest] == list(range(count))  # every transition once, in order
        if everything:
            assert len(rest) == 0 and all(len(p) == size for p in parts[:-1])
            assert len(parts) == -(-count // size)  # ceil: the last message carries the short remainder
        else:
            assert all(len(p) == size for p in parts)  # only whole messages go out
            assert len(rest) == count % size and len(parts) == count // size


# ----------------------------------------------------------------------------------------------------------
# Ape-X epsilons: what reaches each actor of a run, and how it acts with it


class ActionLog:
    """The lakes of an actor, writing down the headings each step was given."""

    def __init__(self, lakes) -> None:
        self._lakes = lakes
        self.actions: list[np.ndarray] = []

    def __getattr__(self, name: str):
        return getattr(self._lakes, name)

    def step(self, actions):
        self.actions.append(np.array(actions))
        return self._lakes.step(actions)


def off_greedy(actor: FleetActor, steps: int) -> tuple[int, float, float]:
    """Step ``actor``; returns how many headings differed from the greedy ones, and the mean and variance
    of that count for an actor exploring with ``epsilon``: a random allowed heading (one of ``k``) differs
    from the greedy one with probability ``epsilon (1 - 1 / k)``."""
    log = ActionLog(actor.lakes)
    actor.lakes = log
    differ, mean, var = 0, 0.0, 0.0
    for _ in range(steps):
        obs, safe = actor.obs, log.safe_headings()
        greedy = actor.greedy_actions(obs.reshape(-1, *obs.shape[2:]), safe.reshape(-1, safe.shape[-1]))
        actor.step()
        differ += int((log.actions[-1].reshape(-1) != greedy).sum())
        allowed = (safe | ~safe.any(axis=-1, keepdims=True)).reshape(-1, safe.shape[-1]).sum(axis=1)
        p = actor.epsilon * (1 - 1 / allowed)
        mean, var = mean + float(p.sum()), var + float((p * (1 - p)).sum())
    actor.lakes = log._lakes
    return differ, mean, var


def test_each_actor_of_a_run_explores_with_its_ape_x_epsilon(tmp_path):
    """The actor node (``actors.service.ActorNode``, on a real session of the run) of index i of N, with a
    plain network (``network.noisy = false``), explores with ``base ** (1 + 7 i / (N - 1))`` (Ape-X; base
    alone for N = 1), computed here; with noisy layers with none. The actors of N = 3 are then stepped and
    their headings off the greedy ones counted against that epsilon (the processes' own reports of it are
    checked in ``tests/test_conservation.py``)."""
    import argparse
    import signal

    from actors.service import ActorNode
    from common.runtime.service import Service, add_service_arguments
    from tests.test_conservation import LearnerSide, make_run

    base = 0.4
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}  # a Service takes them
    try:
        for noisy in (False, True):
            run_dir = (tmp_path / f"noisy-{str(noisy).lower()}").resolve()
            config = make_run(run_dir, **{"network.noisy": noisy, "distributed.ape_x_epsilon": base})
            learner = LearnerSide(config, run_dir.name)
            parser = argparse.ArgumentParser()
            add_service_arguments(parser)
            service = Service("actor", 0, parser.parse_args(
                ["--run-dir", str(run_dir), "--connect", f"tcp/127.0.0.1:{config.distributed.port}"]))
            try:
                for n_actors in (1, 2, 3):
                    for index in range(n_actors):
                        node = ActorNode(service, index, n_actors)
                        expected = 0.0 if noisy else base ** (1 + (7 * index / (n_actors - 1) if n_actors > 1 else 0))
                        assert node.actor.epsilon == pytest.approx(expected, rel=1e-12, abs=0), (noisy, n_actors, index)
                        if n_actors == 3 and not noisy:
                            differ, mean, var = off_greedy(node.actor, 60)
                            assert abs(differ - mean) <= 5 * var**0.5 + 1, (index, differ, mean, var)
                        service.stop.set()  # as on SIGTERM: nothing stepped here is for a shard (none is up)
                        node.close()
                        service.stop.clear()
            finally:
                service.stop.set()
                service.close()
                learner.close()
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
