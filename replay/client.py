"""The replay's client: how a learner consumes the sharded table, the one edge from the learner to the replay.

- ``Prefetcher``: a thread that keeps ``distributed.prefetch`` batches sampled across the shards ready
  (``SampleRequest`` queries, each shard giving its share of the batch, ``plan_counts``), following which shards
  are in rotation and probing a not-ready one again every ``PROBE_PERIOD_S``.
- ``combine``: the shards' replies joined as one store holding everything would have drawn them.
- ``PriorityRouter``: each sampled item's new priority ``|TD|`` back to the shard that holds it.

Sampling across shards as if they were one store:

A single proportional store draws item ``i`` with probability ``p_i / M`` (``p_i`` its priority^alpha,
``M`` the total mass). Across shards with masses ``M_s``: draw how many of the batch each shard gives from a
multinomial with probabilities ``M_s / M``, let each shard sample its count proportionally within itself
(probability ``p_i / M_s``), and the marginal of every draw is again ``p_i / M``. Importance weights use the
global probability ``(M_s / M) * (p_i / M_s)``, the total size ``N = sum N_s`` and the global minimum
probability ``min_s min_priority_s / M`` — exactly what one store holding everything would use.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime import transport
from common.runtime.shards import ShardSet
from replay.store import importance_weights

log = logging.getLogger("lakefleet.learner")
PROBE_PERIOD_S = 0.5  # how often the prefetcher asks a not-ready shard again




def plan_counts(masses: np.ndarray, batch_size: int, rng: np.random.Generator) -> np.ndarray:
    """How many of ``batch_size`` draws each shard gives: multinomial in the shards' masses ``(K,)``."""
    masses = np.asarray(masses, dtype=np.float64)
    total = masses.sum()
    if total <= 0:
        raise ValueError("masses: every shard is empty")
    return rng.multinomial(batch_size, masses / total)


@dataclass
class ShardedBatch:
    """A learner batch assembled from shard replies; ``shards``/``ids`` route the priorities back."""

    transitions: TransitionBatch
    weights: np.ndarray  # (B,) float32, normalised over all shards
    shards: np.ndarray  # (B,) int64, the shard each item came from
    ids: np.ndarray  # (B,) int64, its id in that shard
    probabilities: np.ndarray  # (B,) float64, global sampling probability


def combine(replies: list[wire.SampleReply], beta: float, masses: dict[int, float] | None = None,
            sizes: dict[int, int] | None = None, min_priorities: dict[int, float] | None = None) -> ShardedBatch:
    """Join shard replies into one batch with globally normalised importance weights.

    ``masses``/``sizes``/``min_priorities`` describe every shard (also those that gave nothing this time);
    by default the replies' own figures are used.
    """
    masses = dict(masses or {}) | {r.shard: r.total_priority for r in replies}
    sizes = dict(sizes or {}) | {r.shard: r.size for r in replies}
    min_priorities = dict(min_priorities or {}) | {r.shard: r.min_priority for r in replies if r.size > 0}
    total = sum(masses.values())
    n_total = sum(sizes.values())
    min_probability = min(min_priorities.values()) / total
    probabilities = np.concatenate([r.probabilities * (r.total_priority / total) for r in replies])
    weights = importance_weights(probabilities, n_total, min_probability, beta)
    return ShardedBatch(
        transitions=TransitionBatch.concatenate([r.batch for r in replies]),
        weights=np.asarray(weights, dtype=np.float32),
        shards=np.concatenate([np.full(len(r.ids), r.shard, dtype=np.int64) for r in replies]),
        ids=np.concatenate([r.ids for r in replies]),
        probabilities=probabilities,
    )


class Prefetcher(threading.Thread):
    """Fills a bounded queue with ``ShardedBatch``es sampled across the shards."""

    def __init__(self, session, run: str, shards: ShardSet | int, batch_size: int, beta, depth: int,
                 stop: threading.Event, rates, *, shape: wire.BatchShape, seed: int = 0, timeout: float = 5.0
) -> None:
        """``shards``: the run's ``ShardSet``, or a count for a fixed set ``0 .. shards-1``."""
        super().__init__(daemon=True, name="prefetcher")
        shards = ShardSet(None, run, shards) if isinstance(shards, int) else shards
        self.session, self.run_name, self.shards, self.batch_size = session, run, shards, batch_size
        self.beta = beta  # callable: the current importance exponent
        self.ready: queue.Queue[ShardedBatch] = queue.Queue(maxsize=depth)
        self.stop = stop
        self.rates = rates
        self.rng = np.random.default_rng(seed)
        self.timeout = timeout
        # what is known of each shard: its mass, size and smallest priority, from its replies (this thread) and
        # its status reports and joins (``heard``, ``follow``: zenoh's threads), all under ``_lock``
        self._lock = threading.Lock()
        self.masses = {k: 1.0 for k in shards.current()}  # unknown until the first replies: equal
        self.sizes = {k: 0 for k in shards.current()}
        self.min_priorities: dict[int, float] = {}
        # a shard that answered not-ready (below its min_fill share) has mass 0, so no batch draws from it;
        # it is asked again with a one-item probe at this time (monotonic), until it answers with its mass
        self.probe_at: dict[int, float] = {}
        self.request_id = 0
        self.waiting_s = 0.0
        self.shape = shape  # the transitions' shape, every reply is checked against it

    def follow(self, shard: int, added: bool) -> None:
        """A joined shard came (unknown mass: the mean of the others') or went (its data with it)."""
        with self._lock:
            if added:
                known = [m for m in self.masses.values() if m > 0]
                self.masses.setdefault(shard, float(np.mean(known)) if known else 1.0)
                self.sizes.setdefault(shard, 0)
            else:
                self.masses.pop(shard, None)
                self.sizes.pop(shard, None)
                self.min_priorities.pop(shard, None)

    def heard(self, shard: int, total_priority: float, size: int) -> None:
        """A shard's own status report: its mass and size (a shard the sampler held at mass 0 after a
        not-ready answer is drawn from again once it reports data). Ignored for a shard not followed."""
        with self._lock:
            if shard in self.masses and size > 0 and total_priority > 0:
                self.masses[shard] = float(total_priority)
                self.sizes[shard] = int(size)

    def _query(self, shard: int, count: int, beta: float) -> wire.SampleReply:
        self.request_id += 1
        request = wire.encode(wire.SampleRequest(self.request_id, int(count), beta))
        raw = transport.query_one(self.session, transport.keys.sample(self.run_name, shard), request, self.timeout)
        return wire.decode(raw, wire.SampleReply, shape=self.shape)

    def _learn(self, shard: int, reply: wire.SampleReply) -> None:
        with self._lock:
            self.masses[shard] = reply.total_priority
            self.sizes[shard] = reply.size
            self.min_priorities[shard] = reply.min_priority

    def _probe(self, shards: list[int], beta: float) -> None:
        """Ask each shard held at mass 0 whose probe time has come for one item: its reply gives the shard's
        mass and size (the item itself is dropped, so the batches' draws stay in proportion to the masses)."""
        now = time.monotonic()
        for shard in shards:
            with self._lock:
                held = self.masses.get(shard, 1.0) <= 0
            if not held or now < self.probe_at.get(shard, 0.0):
                continue
            try:
                reply = self._query(shard, 1, beta)
            except (TimeoutError, transport.QueryError, wire.WireError) as err:
                self.probe_at[shard] = now + PROBE_PERIOD_S
                log.debug("shard %d probed: %s", shard, err)
                continue
            self.rates.add("shard_probes")
            self._learn(shard, reply)

    def sample_once(self) -> ShardedBatch | None:
        shards = self.shards.current()
        beta = float(self.beta())
        self._probe(shards, beta)
        with self._lock:
            masses = np.array([self.masses.get(k, 1.0) for k in shards])
        if masses.sum() <= 0:
            masses = np.ones(len(shards))
        counts = plan_counts(masses, self.batch_size, self.rng)
        replies = []
        for shard, count in zip(shards, counts, strict=True):
            if count == 0:
                continue
            try:
                reply = self._query(shard, count, beta)
            except (TimeoutError, transport.QueryError, wire.WireError) as err:
                with self._lock:
                    others_hold_data = sum(self.sizes.values()) > 0
                if isinstance(err, transport.QueryError) and err.code == wire.REFUSAL_NOT_READY \
                        and others_hold_data:  # draw from the others until a probe says so
                    with self._lock:
                        self.masses[shard] = 0.0
                    self.probe_at[shard] = time.monotonic() + PROBE_PERIOD_S
                self.rates.add("sample_retries")
                log.debug("shard %d: %s", shard, err)
                return None
            replies.append(reply)
            self._learn(shard, reply)
        if not replies:
            return None
        self.rates.add("samples", self.batch_size)
        live = set(shards)  # a shard that left while this batch was drawn no longer counts in the weights
        with self._lock:
            masses = {k: m for k, m in self.masses.items() if k in live}
            sizes = {k: n for k, n in self.sizes.items() if k in live}
            min_priorities = {k: p for k, p in self.min_priorities.items() if k in live}
        return combine(replies, beta, masses, sizes, min_priorities)

    def run(self) -> None:
        while not self.stop.is_set():
            started = time.monotonic()
            batch = self.sample_once()
            if batch is None:
                time.sleep(0.05)  # replay not ready or rate limited: wait, do not overfit
                self.waiting_s += time.monotonic() - started
                continue
            while not self.stop.is_set():
                try:
                    self.ready.put(batch, timeout=0.1)
                    break
                except queue.Full:
                    continue


class PriorityRouter:
    """Sends each sampled item's new priority ``|TD|`` back to the shard that holds it (the shard adds eps);
    a publisher per shard, declared on first use on the training thread."""

    def __init__(self, service: Any) -> None:
        self.service = service  # a ``common.runtime.service.Service``: its session and run name
        self.publishers: dict[int, Any] = {}

    def send(self, batch: ShardedBatch, abs_td: np.ndarray) -> None:
        for shard in np.unique(batch.shards):
            mine = batch.shards == shard
            self._publisher(int(shard)).put(wire.encode(wire.PriorityUpdate(batch.ids[mine], abs_td[mine])))

    def _publisher(self, shard: int):
        pub = self.publishers.get(shard)
        if pub is None:
            pub = self.publishers[shard] = transport.declare_data_publisher(
                self.service.session, transport.keys.priorities(self.service.run, shard))
        return pub

    def close(self) -> None:
        transport.undeclare(*self.publishers.values())
