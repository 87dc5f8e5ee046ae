"""Conservation at both ends, and a shard process's settle, on real processes over real Zenoh (127.0.0.1).

The roles are started with the command lines ``lakefleet up`` gives supervisord (``deploy.hosts.supervisord_conf``),
without supervisord; the test's own session stands in for the learner: it listens on the run's seed endpoint
and answers ``weights/latest`` with the learner's ``WeightsServer``.

- Actors against shards (``test_every_transition_the_actors_produced_is_held_or_refused_by_the_shards``): what
  each actor produced is derived here from what its lakes did (its fleet steps and the episodes it reported,
  the n-step tail that the adder's contract drops), not from its ``sent`` counter, and must equal what the
  shards hold plus what they refused plus what the actor counted unsent; and each actor acts with its Ape-X
  epsilon.
- A stopping shard process (``test_a_stopping_shard_process_says_so_and_takes_what_was_still_coming``): frozen
  (SIGSTOP) while messages are sent to it, then told to stop; it must signal "not accepting", take every
  message that was still coming, log that it settled, and end with counters that balance.

No assertion reads a clock: the waits are on counters, files and signals, and their deadlines only bound a hang.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.config import TrainConfig, dump_toml, load_config
from common.lake.env import lake_geometry
from common.protocol import wire
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.service import Rates
from deploy import viewer
from deploy.hosts import supervisord_conf
from tests.test_fuzz import REPO, SHAPE, tiny_lake, transitions, wait_until

HANG_S = 600.0  # deadlines that only bound a hang (a loaded 2-core machine has taken minutes to start a role)


# ----------------------------------------------------------------------------------------------------------
# A run's roles as `lakefleet up` starts them, and the learner's side of the weights


def make_run(run_dir: Path, **settings: Any) -> TrainConfig:
    """``run_dir/config.toml`` for the tiny lake with ``settings`` (dotted keys), on a free seed port."""
    run_dir.mkdir(parents=True, exist_ok=True)
    values: dict[str, Any] = {
        "env.map": str(tiny_lake(run_dir)), "env.n_agents": SHAPE.n_agents, "lakes": 2, "teacher_lakes": 0,
        "network.kind": "compact", "network.hidden": 16, "learner.device": "cpu",
        "replay.capacity": 200_000, "distributed.status_period_s": 0.5, "distributed.port": transport.free_port(),
    }
    values.update(settings)
    config = load_config(TrainConfig, None, values)
    (run_dir / "config.toml").write_text(dump_toml(config))
    return config


def role_commands(config: TrainConfig, run_dir: Path) -> dict[str, list[str]]:
    """``program name -> argv`` of the run's supervisord configuration (no Rerun recording)."""
    conf = supervisord_conf(config, run_dir, python=sys.executable, rerun=viewer.plan_stack("off"))
    return {name: shlex.split(command) for name, command in re.findall(r"\[program:(\S+)\]\ncommand=(.*)\n", conf)}


class Role:
    """One role's process; its output goes to ``run_dir/logs/<name>.log``."""

    def __init__(self, name: str, argv: list[str], run_dir: Path) -> None:
        self.name = name
        self.log_path = run_dir / "logs" / f"{name}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._out = self.log_path.open("w")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(argv, cwd=REPO, stdout=self._out, stderr=subprocess.STDOUT, env=env)

    def stop(self) -> int:
        """SIGTERM, then wait for it to end by itself (its clean shutdown is what is tested)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=HANG_S)
        self._out.close()
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._out.close()

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def final_values(run_dir: Path, name: str) -> dict[str, float]:
    """The last status report of process ``name`` (``role-id``): what it wrote as it closed."""
    return json.loads((run_dir / "status" / f"{name}.json").read_text())["values"]


def reported(run_dir: Path, name: str, key: str) -> float:
    try:
        return float(final_values(run_dir, name).get(key, 0.0))
    except (OSError, ValueError, KeyError):
        return 0.0


class LearnerSide:
    """The test's session on the run's seed endpoint, serving weights as the learner does."""

    def __init__(self, config: TrainConfig, run: str) -> None:
        from learner.service import WeightsServer
        from learner.update import DQNLearner

        self.session = transport.open_session(listen=[transport.endpoint(config.distributed.port)])
        self.service = types.SimpleNamespace(session=self.session, run=run, rates=Rates(),
                                             bad_input=BadInputCounter("learner-0"))
        self.weights = WeightsServer(self.service, config.network.kind, config.distributed.weights_dtype)
        learner = DQNLearner(config.network, config.learner, lake_geometry(config.env).obs_shape, seed=0)
        self.weights.publish(1, learner)

    def close(self) -> None:
        self.weights.close()
        self.session.close()


# ----------------------------------------------------------------------------------------------------------
# Actors: what they produced, against what the shards hold or refused


def expected_counts(env_steps: int, lengths: dict[int, list[int]], n_lakes: int, boats: int,
                    n_step: int) -> tuple[int, int]:
    """``(produced, unfinished)`` of an actor whose ``n_lakes`` lakes took ``env_steps`` lake-steps in all and
    finished episodes of ``lengths[lake]`` steps: every step gives one transition per boat once its n-step
    return is complete (n steps later, or when its episode ends); at close the steps of each lake's current
    episode short of n, at most ``n_step - 1``, are dropped (the adder's contract, actors/adder.py)."""
    assert env_steps % n_lakes == 0, env_steps
    per_lake = env_steps // n_lakes
    unfinished = 0
    for lake in range(n_lakes):
        current = per_lake - sum(lengths.get(lake, []))
        assert current >= 0, (lake, per_lake, lengths)
        unfinished += min(current, n_step - 1) * boats
    return per_lake * n_lakes * boats - unfinished, unfinished


def test_every_transition_the_actors_produced_is_held_or_refused_by_the_shards(tmp_path):
    """Two actor processes, two shard processes; the actors are stopped (SIGTERM) while they step, then the
    shards. Messages of 23 transitions, so an actor nearly always has a short remainder pending at close (it
    must go out), and episodes of a few steps, so every lake ends episodes and is mid-episode at close."""
    n_actors, base = 2, 0.4
    config = make_run(tmp_path / "run", **{
        "replay.shards": 2, "distributed.actors": n_actors, "distributed.message_size": 23,
        "network.noisy": False, "distributed.ape_x_epsilon": base, "env.distance_budget": 6})
    run_dir = (tmp_path / "run").resolve()
    run = run_dir.name
    commands = role_commands(config, run_dir)
    assert sorted(commands) == ["actor-0", "actor-1", "learner", "replay-0", "replay-1"]
    learner = LearnerSide(config, run)
    episodes: list[dict[str, float]] = []
    lock = threading.Lock()

    def on_episode(_key: str, payload: bytes) -> None:
        with lock:
            episodes.append(wire.decode(payload, wire.EpisodeReport).as_floats())

    episode_sub = transport.subscribe(learner.session, transport.keys.episodes_all(run), on_episode)
    shards = [Role(f"replay-{k}", commands[f"replay-{k}"], run_dir) for k in range(2)]
    actors: list[Role] = []
    try:
        actors = [Role(f"actor-{i}", commands[f"actor-{i}"], run_dir) for i in range(n_actors)]

        def going() -> bool:  # every actor sent to both shards and finished episodes in both its lakes
            with lock:
                lakes_done = {(int(e["actor"]), int(e["lake"])) for e in episodes}
            return all(reported(run_dir, f"actor-{i}", "sent_messages") >= 4 for i in range(n_actors)) and \
                len(lakes_done) == n_actors * config.lakes

        for role in shards + actors:  # a role that died at start fails here, naming its log
            assert role.proc.poll() is None, role.log()
        wait_until(going, HANG_S, "both actors sending and ending episodes")
        for role in actors:
            assert role.stop() == 0, role.log()
        for role in shards:
            assert role.stop() == 0, role.log()
    finally:
        for role in shards + actors:
            role.kill()
        episode_sub.undeclare()
        learner.close()

    produced_total = 0
    for i in range(n_actors):
        values = final_values(run_dir, f"actor-{i}")
        with lock:
            mine = [e for e in episodes if int(e["actor"]) == i]
        assert len(mine) == values["episodes"]  # every episode it finished was reported, once
        lengths: dict[int, list[int]] = {}
        for record in mine:
            lengths.setdefault(int(record["lake"]), []).append(int(record["length"]))
        produced, unfinished = expected_counts(int(values["env_steps"]), lengths, config.lakes,
                                               config.env.n_agents, config.learner.n_step)
        # the actor's own counters agree with what its lakes did
        assert (values["produced"], values["unfinished"]) == (produced, unfinished), (i, values)
        assert values.get("unsent", 0) == 0  # the shards were up until it had stopped
        assert values["sent"] == produced
        produced_total += produced
        # Ape-X: actor i of N explores with base ** (1 + 7 i / (N - 1)) (network.noisy = false)
        assert values["epsilon"] == pytest.approx(base ** (1 + 7 * i / (n_actors - 1)), rel=1e-12)
    held = refused = 0
    for k in range(2):
        values = final_values(run_dir, f"replay-{k}")
        assert values["inserts"] > 0  # the round robin reached both shards
        assert values["size"] == values["inserts"]  # room for all: what was inserted is what it holds
        assert values.get("missing_messages", 0) == 0 and values.get("missing_at_start", 0) == 0
        assert values["rejected"] == 0
        held += int(values["size"])
        refused += int(values.get("refused_inserts", 0))
    assert held + refused == produced_total


# ----------------------------------------------------------------------------------------------------------
# A stopping shard process settles

SENDER_ID = 9


def test_a_stopping_shard_process_says_so_and_takes_what_was_still_coming(tmp_path):
    """The shard process (``replay.service.main``) is frozen while ``late`` messages are sent to it, so they
    are still in the sockets and zenoh's queue when it is told to stop (SIGTERM, then SIGCONT). Its flow
    signal must say "not accepting" after it had said "accepting", every message sent must be in its final
    counters, and its log must say it settled, with the last message that came from the sender."""
    config = make_run(tmp_path / "run", **{"replay.shards": 1, "distributed.actors": 1})
    run_dir = (tmp_path / "run").resolve()
    run = run_dir.name
    session = transport.open_session(listen=[transport.endpoint(config.distributed.port)])
    flow: list[int] = []
    closing = threading.Event()

    def on_flow(_key: str, payload: bytes) -> None:
        accepting = wire.decode(payload, wire.FlowSignal).accepting
        flow.append(accepting)
        if not accepting and 1 in flow:
            closing.set()

    flow_sub = transport.subscribe(session, transport.keys.flow(run, 0), on_flow)
    publisher = transport.declare_data_publisher(session, transport.keys.insert(run, 0))
    shard = Role("replay-0", role_commands(config, run_dir)["replay-0"], run_dir)
    rng = np.random.default_rng(3)
    early, late = 5, 150
    payloads = [wire.encode(wire.Transitions(SENDER_ID, seq, 0, np.ones(4, dtype=np.float32), transitions(4, rng)))
                for seq in range(early + late)]
    try:
        assert transport.wait_matched(publisher, HANG_S), shard.log()
        for payload in payloads[:early]:
            publisher.put(payload)
        # the control: a running shard takes them and says it accepts
        wait_until(lambda: reported(run_dir, "replay-0", "inserts") == 4 * early and 1 in flow, HANG_S,
                   "the early messages inserted")
        assert not closing.is_set()
        shard.proc.send_signal(signal.SIGSTOP)
        sender = threading.Thread(target=lambda: [publisher.put(p) for p in payloads[early:]])
        sender.start()
        # frozen no longer than zenoh lets a blocked put wait (5 s) before it closes the link: if the buffers
        # are full the rest goes while it settles
        sender.join(timeout=2.0)
        shard.proc.send_signal(signal.SIGTERM)
        shard.proc.send_signal(signal.SIGCONT)
        sender.join(timeout=HANG_S)
        assert not sender.is_alive()
        assert shard.stop() == 0, shard.log()
    finally:
        shard.kill()
        flow_sub.undeclare()
        publisher.undeclare()
        session.close()
    assert closing.is_set(), f"the stopping shard never said it was not accepting (flow signals: {flow})"
    values = final_values(run_dir, "replay-0")
    assert values["inserts"] + values.get("refused_inserts", 0) == 4 * (early + late), values
    assert values["size"] == values["inserts"] and values.get("missing_messages", 0) == 0
    log = shard.log()
    assert "stopping: inserted" in log, log
    assert f"the last message that came from each sender (id: seq): {SENDER_ID}: {early + late - 1}" in log, log
