"""An actor process: steps ``lakes`` lakes with its own copy of the policy, sends transitions to the shards.

- One torch thread and one BLAS thread (threadpoolctl): actors are spread over the cores, one each.
- Noisy layers sampled at every step; in epsilon mode actor ``i`` of ``N`` explores with
  ``ape_x_epsilon ** (1 + 7 i / (N - 1))`` (Ape-X). Headings that would hit land are never picked
  (``network.mask_unsafe``).
- ``teacher_lakes`` > 0: the actor also steps that many lakes with a planner (``teacher``: greedy, or
  receding horizon ``rhH``; ``actors.teachers``); their transitions go out flagged as demonstrations (same
  messages, same shards), their episodes are counted, not reported. With ``teacher_share`` > 0 they step
  only while they have taken at most that share of the actor's time (an expensive planner).
- Transitions are grouped into messages of ``distributed.message_size`` and sent round-robin to the shards
  whose flow signal accepts, through BLOCK publishers; the actor waits (drops nothing) while none accepts or
  none subscribes (docs/architecture.md#flow-control).
- Weights: the learner announces each version (``weights/version``). A background thread notices a newer
  version and downloads it from ``weights/latest``; the stepping loop looks every
  ``distributed.weights_check_every`` steps and swaps the new weights in if they arrived — it never waits for
  them. At start it fetches the current weights before acting (so a restarted actor acts with the current
  policy). The version it acts with goes into every message and status report.
- Each finished episode is reported on ``lakefleet/<run>/episodes/<id>`` (a ``wire.EpisodeReport``).
- Counted, so a lost transition shows (docs/architecture.md#flow-control): ``produced`` (the transitions its
  adders completed, policy and teacher lakes), ``sent`` and ``unsent`` (stopping while no shard takes them):
  produced = sent + unsent. On close the transitions the last step completed go out too, and those of each
  lake's last ``n_step - 1`` steps at most, whose n-step return is not complete, are dropped and counted as
  ``unfinished``: boats x (``env_steps`` + ``demo_steps``) = produced + unfinished.
- Rerun (``--rerun``, ``common.view``): one episode in every ``--rerun-every`` of lake 0 is logged under
  ``actors/<id>/episode`` (``RUN/rerun/actor-<id>.rrd``, and live when the run serves).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time
from typing import Any

import numpy as np
import torch

from actors.actor import EpisodeRecord
from actors.actor import build as build_actor
from common import view as viz
from common.lake.env import LakeBatch
from common.network import build_network, state_to_arrays
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.service import Service, add_service_arguments
from common.runtime.shards import ShardSet

log = logging.getLogger("lakefleet.actor")
FLOW_STALE_S = 2.0
# stopping, an actor waits this long in all for a shard to accept its last messages (a shard full for a moment
# takes them; a settling one never does), then counts the rest as unsent
STOP_WAIT_S = 5.0


def ape_x_epsilon(index: int, n_actors: int, base: float) -> float:
    if n_actors <= 1:
        return base
    return base ** (1 + 7 * index / (n_actors - 1))


class WeightsFetcher(threading.Thread):
    """Downloads announced weights in the background; ``take()`` hands over the newest, if any."""

    def __init__(self, session, run: str, stop: threading.Event, rates, *, signature: str | None = None,
                 bad_input: BadInputCounter | None = None) -> None:
        super().__init__(daemon=True, name="weights")
        self.session, self.run_name, self.stop, self.rates = session, run, stop, rates
        self.signature = signature  # this actor's network: announcements of another are not for it
        self.bad_input = bad_input or BadInputCounter("weights", logger=log)
        self.announced = -1
        self.have = -1
        self._ready: wire.Weights | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self.subscriber = transport.subscribe(session, transport.keys.weights_version(run), self.on_version)

    def _ours(self, message, kind: str):
        """``message`` (``Weights`` or ``WeightsVersion``), or ``WireError`` when it is another network's."""
        if self.signature is not None and message.signature != self.signature:
            raise wire.WireError(f"{kind}.signature", "does not match this actor's network")
        return message

    def on_version(self, _key: str, payload: bytes) -> None:
        try:
            message = self._ours(wire.decode(payload, wire.WeightsVersion), "weights_version")
        except wire.WireError as err:
            self.bad_input.reject(err)
            return
        if message.version > self.announced:
            self.announced = message.version
            self._wake.set()

    def fetch(self, timeout: float = 10.0) -> wire.Weights | None:
        """The learner's current weights, or None: no answer, or one refused and counted as bad input (it does
        not decode, or it is another network's: its signature is not this actor's)."""
        try:
            raw = transport.query_one(self.session, transport.keys.weights_latest(self.run_name), b"", timeout)
        except (TimeoutError, transport.QueryError) as err:
            log.debug("weights fetch failed: %s", err)
            return None
        try:
            message = self._ours(wire.decode(raw, wire.Weights), "weights")
        except wire.WireError as err:
            self.bad_input.reject(err)
            return None
        self.rates.add("weights_downloads")
        self.rates.add("weights_bytes", len(raw))
        return message

    def run(self) -> None:
        while not self.stop.is_set():
            self._wake.wait(timeout=1.0)
            self._wake.clear()
            if self.announced <= self.have:
                continue
            message = self.fetch()
            if message is not None and message.version > self.have:
                with self._lock:
                    self._ready = message
                    self.have = message.version

    def take(self) -> wire.Weights | None:
        with self._lock:
            message, self._ready = self._ready, None
        return message


class ActorNode:
    def __init__(self, service: Service, index: int, n_actors: int, *, rerun: str = "off",
                 rerun_every: int = viz.DEFAULT_EVERY) -> None:
        self.service = service
        self.index = index
        config = self.config = service.config
        self.recorder = viz.open_recording(rerun, service.run_dir, "actor", index)
        self.lakes = viz.record_episodes(LakeBatch(config.lakes, config.env), self.recorder,
                                         actor=index, every=rerun_every)
        obs_shape = self.lakes.geometry.obs_shape
        self.network = build_network(config.network, obs_shape)
        epsilon = 0.0 if config.network.noisy else ape_x_epsilon(index, n_actors, config.distributed.ape_x_epsilon)
        seed = config.seed * 1000 + 17 * index + 1
        # and a planner on lakes of its own: demonstrations (``teacher_lakes``, ``teacher``, ``teacher_share``)
        self.actor, self.teacher = build_actor(config, self.lakes, self.network, seed=seed, epsilon=epsilon)
        run, session = service.run, service.session
        # the run's shards: the declared ones, and those a joining host added while they are up
        self.shards = ShardSet(session, run, config.replay.shards)
        self.publishers: dict[int, Any] = {}
        self.flow_subs: dict[int, Any] = {}
        self.flow: dict[int, tuple[bool, float]] = {}
        self._shards_seen = -1
        self._follow_shards()
        self.episode_pub = transport.declare_data_publisher(session, transport.keys.episodes(run, index))
        self.signature = wire.weights_signature(config.network.kind, state_to_arrays(self.network))
        self.fetcher = WeightsFetcher(session, run, service.stop, service.rates, signature=self.signature,
                                      bad_input=service.bad_input)
        self._wait_for_first_weights()
        self.fetcher.start()
        self.pending: list[tuple[TransitionBatch, np.ndarray]] = []
        self.pending_count = 0
        self.seq: dict[int, int] = {}  # per shard, so a shard can spot a lost message
        self.steps = 0
        self.give_up_at: float | None = None  # stopping: when ``_pick_shard`` stops waiting (``STOP_WAIT_S``)
        self.turn = index  # round robin over the shards in rotation, each actor starting elsewhere
        service.extra_status = self.status

    def _wait_for_first_weights(self) -> None:
        """Act with the learner's current weights from the first step (retrying until it answers)."""
        while not self.service.stop.is_set():
            message = self.fetcher.fetch(timeout=2.0)
            if message is not None:
                self._load(message)
                return
            log.info("waiting for the learner's weights")

    def _load(self, message: wire.Weights) -> None:
        if message.signature != self.signature:
            self.service.bad_input.reject(wire.WireError("weights.signature", "does not match this actor's network"))
            return
        self.actor.load_weights({k: np.asarray(v, dtype=np.float32) for k, v in message.arrays.items()},
                                message.version)
        if isinstance(self.lakes, viz.RecordedLakes):  # the recorded frames carry the weights' update
            self.lakes.set_update(message.version)
        self.fetcher.have = max(self.fetcher.have, message.version)

    def step(self) -> None:
        if self.steps % self.config.distributed.weights_check_every == 0:
            message = self.fetcher.take()
            if message is not None:
                self._load(message)
        batch, priorities, finished = self.actor.step()
        self.steps += 1
        self.service.rates.add("env_steps", self.lakes.n_lakes)
        self._queue(batch, priorities)
        demo = self.teacher.step() if self.teacher is not None else None
        if demo is not None:
            demos, demo_priorities, demo_episodes = demo  # not the policy's episodes: counted, not reported
            self.service.rates.add("demo_steps", self.teacher.n_lakes)
            self.service.rates.add("demo_episodes", len(demo_episodes))
            self._queue(demos, demo_priorities)
        if self.pending_count >= self.config.distributed.message_size:
            self.flush()
        for record in finished:
            self.report_episode(record)

    def _queue(self, batch: TransitionBatch | None, priorities: np.ndarray | None) -> None:
        if batch is not None:
            self.pending.append((batch, priorities))
            self.pending_count += len(batch)
            self.service.rates.add("produced", len(batch))

    def on_flow(self, _key: str, payload: bytes) -> None:
        try:
            message = wire.decode(payload, wire.FlowSignal)
        except wire.WireError as err:
            self.service.bad_input.reject(err)
            return
        self.flow[message.shard] = (bool(message.accepting), time.monotonic())

    def _accepting(self, shard: int) -> bool:
        accepting, when = self.flow.get(shard, (True, 0.0))
        return accepting or time.monotonic() - when > FLOW_STALE_S

    def _follow_shards(self) -> None:
        """Declare a publisher and a flow subscription for each shard that joined the rotation, drop those of
        shards that left it (on this thread: zenoh entities are not declared from its callbacks)."""
        if self.shards.version == self._shards_seen:
            return
        self._shards_seen = self.shards.version
        run, session = self.service.run, self.service.session
        current = self.shards.current()
        for k in current:
            if k not in self.publishers:
                self.publishers[k] = transport.declare_data_publisher(session, transport.keys.insert(run, k))
                self.flow_subs[k] = transport.subscribe(session, transport.keys.flow(run, k), self.on_flow)
        for k in [k for k in self.publishers if k not in current]:
            for entity in (self.publishers.pop(k), self.flow_subs.pop(k)):
                transport.undeclare(entity)
            self.flow.pop(k, None)

    def _pick_shard(self) -> int | None:
        """The next shard (round robin) that accepts; waits while none does. None when stopping and none
        accepted within ``STOP_WAIT_S`` of the stop."""
        started = time.monotonic()
        while True:
            self._follow_shards()
            rotation = self.shards.current()
            for offset in range(len(rotation)):
                shard = rotation[(self.turn + offset) % len(rotation)]
                if self._accepting(shard):
                    self.turn = (self.turn + offset + 1) % len(rotation)
                    if time.monotonic() - started > 0.001:
                        self.service.rates.add("flow_wait_s", time.monotonic() - started)
                    return shard
            if self.service.stop.is_set():
                if self.give_up_at is None:
                    self.give_up_at = time.monotonic() + STOP_WAIT_S
                if time.monotonic() >= self.give_up_at:
                    return None
            time.sleep(0.002)

    def flush(self, everything: bool = False) -> None:
        """Send what is pending as messages of ``message_size`` transitions, round robin over the shards.

        A remainder short of a whole message stays pending for the next step (``everything`` sends it too:
        on close). Sending it each time made a flush one whole message and one small one: ~60% more
        messages per transition (6 a step into 5-transition messages: 5, 1, 5, 1, ...), and the round robin
        gave one shard the whole messages and the other the scraps for as long as that phase held."""
        if not self.pending:
            return
        batch = TransitionBatch.concatenate([b for b, _ in self.pending])
        priorities = np.concatenate([p for _, p in self.pending]).astype(np.float32)
        parts, rest = message_parts(len(batch), self.config.distributed.message_size, everything)
        self.pending = [(batch.take(rest), priorities[rest])] if len(rest) else []
        self.pending_count = len(rest)
        for part in parts:
            while True:  # until a shard takes it, or stopping
                shard = self._pick_shard()
                if shard is None:
                    self.service.rates.add("unsent", len(part))  # stopping while every shard stayed full
                    break
                if not self._wait_for_shard(shard):
                    if self.service.stop.is_set():
                        self.service.rates.add("unsent", len(part))  # stopping, no shard to take it
                        break
                    continue  # that shard left the run (its host did): another one takes the message
                seq = self.seq.get(shard, 0)
                message = wire.Transitions(self.index, seq, self.actor.weights_version, priorities[part],
                                           batch.take(part))
                self.publishers[shard].put(wire.encode(message))  # BLOCK: waits when the shard is busy
                self.seq[shard] = seq + 1
                self.service.rates.add("sent", len(message.priorities))
                self.service.rates.add("sent_messages")
                break

    def _wait_for_shard(self, shard: int) -> bool:
        """Wait while nobody subscribes to ``shard``'s insert key (not up yet, or the link to it is down and
        zenoh is reconnecting): a put then goes nowhere. False if told to stop first, or if the shard left
        the rotation meanwhile (a joined shard whose host went)."""
        publisher = self.publishers[shard]
        if transport.is_matched(publisher):
            return True
        started = time.monotonic()
        while not transport.is_matched(publisher):
            if self.service.stop.is_set() or shard not in self.shards:
                return False
            time.sleep(0.02)
        self.service.rates.add("unmatched_wait_s", time.monotonic() - started)
        return True

    def report_episode(self, record: EpisodeRecord) -> None:
        report = wire.EpisodeReport(actor=self.index, env_steps=self.actor.env_steps, **dataclasses.asdict(record))
        self.episode_pub.put(wire.encode(report))
        self.service.rates.add("episodes")

    def status(self) -> dict[str, float]:
        return {"weights_version": self.actor.weights_version, "announced_version": self.fetcher.announced,
                "epsilon": self.actor.epsilon, "shards_in_rotation": len(self.shards)}

    def close(self) -> None:
        """The last transitions out (see the module docstring: what is dropped is counted), then leave."""
        for actor in (self.actor, self.teacher.actor if self.teacher is not None else None):
            if actor is not None:
                batch, priorities, unfinished = actor.finish()
                self._queue(batch, priorities)
                self.service.rates.add("unfinished", unfinished)
        self.flush(everything=True)
        self.shards.close()
        for entity in (*self.publishers.values(), self.episode_pub, self.fetcher.subscriber, *self.flow_subs.values()):
            transport.undeclare(entity)
        self.recorder.close()


def message_parts(count: int, size: int, everything: bool) -> tuple[list[np.ndarray], np.ndarray]:
    """Split ``count`` pending transitions into messages of ``size`` (indices in order) and the remainder
    that waits for more; with ``everything`` the remainder is a last, shorter message and nothing waits."""
    whole = count if everything else count - count % size
    index = np.arange(count)
    return [index[start:min(start + size, whole)] for start in range(0, whole, size)], index[whole:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lakefleet actor", description="an actor process")
    add_service_arguments(parser)
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--actors", type=int, default=1, help="how many actors the run has (for epsilons)")
    viz.add_rerun_arguments(parser)
    args = parser.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    torch.set_num_threads(1)
    service = Service("actor", args.id, args)
    node = ActorNode(service, args.id, args.actors, rerun=args.rerun, rerun_every=args.rerun_every)
    started = time.monotonic()
    try:
        service.loop(node.step)
    finally:
        node.close()
        service.close()
        log.info("stopped after %.0f s, %d fleet steps", time.monotonic() - started, node.actor.env_steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
