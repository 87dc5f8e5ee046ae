"""A replay shard process: one ``PrioritizedStore`` (a slice of the capacity) served over Zenoh.

    lakefleet/<run>/replay/<k>/insert      actors put ``wire.Transitions``        -> bounded queue -> store
                                           (past the bound: refused and counted per sender, never blocking)
    lakefleet/<run>/replay/<k>/sample      queryable: ``SampleRequest`` -> ``SampleReply`` (or an error reply
                                           refused rate-limited / not-ready: the learner waits and retries)
    lakefleet/<run>/replay/<k>/priorities  the learner puts ``PriorityUpdate``; ids of overwritten slots drop

The shard's replay policy is its ``replay.table.ReplayTable`` (capacity share, sampler, FIFO remover, rate
limiter), declared by ``ReplayConfig``. Rate control (Reverb's sample-to-insert ratio): with
``replay.samples_per_insert > 0`` the shard holds inserts while the learner lags and refuses samples while
the actors lag (the learner waits rather than overfit). Below ``min_fill`` (this shard's share) it inserts
freely and refuses samples.

Flow control: the shard's own thread takes insert messages from zenoh's queue (``transport.Inbound``), never a
zenoh callback; it publishes ``replay/<k>/flow`` (a ``wire.FlowSignal``: ``accepting`` while its inbox is below
``queue_messages``), refuses and counts only past the inbox's bounds, and ``settle``s before it stops
(docs/architecture.md#flow-control).

Every message is decoded and validated as it is taken, before it is queued or refused
(``common.protocol.wire``); a bad one is dropped, counted (as bad input, never as refused) and logged at a
limited rate, and the shard keeps serving.

The store is snapshotted to ``RUN/replay/shard-<k>.npz`` every ``distributed.shard_snapshot_s`` seconds and on
shutdown, atomically; on start the latest is restored (a corrupt or mismatched snapshot is reported and
skipped, never half-loaded).
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np

from common.config import TrainConfig
from common.lake.env import lake_geometry
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.service import Service, add_service_arguments, digest, read_config, refuse_usage
from replay.table import ReplayTable, table_capacity

log = logging.getLogger("lakefleet.replay")
GROUP_MESSAGES = 8  # queued messages inserted as one batch (``ShardServer.drain``)
NAP_FIRST_S, NAP_MOST_S = 0.0002, 0.02  # an idle shard looks at zenoh's queue after these (``ShardServer._next``)
SETTLE_QUIET_S = 0.5  # a stopping shard lets go of its subscription after this long without a message ...
SETTLE_MOST_S = 10.0  # ... or after this long in all (supervisord waits 30 s before it kills)


def shard_capacity(config: TrainConfig, shard: int) -> int:
    """This shard's slice of ``replay.capacity`` (the remainder goes to the first shards)."""
    return table_capacity(config.replay, shard, config.replay.shards)


class ShardServer:
    """The shard's logic, independent of the process: ``serve`` declares its keys, ``drain`` (the shard's own
    thread) takes the insert messages and inserts them, and zenoh's threads call ``on_priorities`` and
    ``on_sample``. Arrivals are handled on the draining thread only, so their state takes no lock; the table
    is under ``lock``, shared with the sample queries."""

    def __init__(self, config: TrainConfig, shard: int, shape: wire.BatchShape, *, seed: int = 0,
                 rates=None, bad_input: BadInputCounter | None = None, queue_messages: int = 16) -> None:
        self.config = config
        self.shard = shard
        self.shape = shape
        # a joined shard (index >= replay.shards, from `lakefleet up --join`) holds a declared shard's share:
        # the last one's (its capacity and min_fill slices)
        declared = config.replay.shards
        self.table = ReplayTable.from_config(config, shape, index=min(shard, declared - 1), tables=declared, seed=seed)
        self.store, self.limiter = self.table.store, self.table.limiter
        self.lock = threading.Lock()
        self.high_water = queue_messages
        self.hard_bound = 8 * queue_messages  # past it a sender holding high_water queued messages is refused
        # (sender, its decoded message), oldest first; past twice the bound anyone is refused
        self.inbox: collections.deque[tuple[int, wire.Transitions]] = collections.deque()
        self._queued_by: dict[int, int] = {}  # sender -> its messages in the inbox
        self.flow_publisher = None  # set by ``serve``: where ``publish_flow`` puts the signal
        self.inbound: transport.Inbound | None = None  # set by ``serve``: zenoh's queue of insert messages
        self._nap = NAP_FIRST_S  # how long ``_next`` sleeps before it looks at zenoh's queue again
        self._flow_sent = (None, 0.0)
        self.rates = rates
        self.bad_input = bad_input or BadInputCounter(f"replay-{shard}", logger=log)
        self.rng = np.random.default_rng(seed + 7919 * shard)
        self.last_seq: dict[int, int] = {}
        self.restored: dict[str, float] = {}  # what a restore loaded: its size and a digest of every array
        # messages refused at the inbox's hard bound, per sender: counted, and their sequence numbers kept so
        # that the gap they leave is not also counted as missing
        self.refused_by_sender: dict[int, int] = {}
        self._refused_seqs: dict[int, list[int]] = {}
        self.last_arrival = time.monotonic()  # when a message last arrived (any payload, good or bad)
        self.last_arrived: dict[int, int] = {}  # sender -> the highest message number it sent that came
        self.closing = False  # set by ``settle``: the flow signal says "not accepting" from then on

    def _count(self, name: str, n: float = 1) -> None:
        if self.rates is not None:
            self.rates.add(name, n)

    def serve(self, session, run: str) -> list:
        """Declare the shard's keys on ``session`` (see the module docstring); returns the entities, to
        undeclare. Insert messages queue in zenoh's FIFO (as long as the inbox's hard bound) for ``drain``."""
        k = self.shard
        self.flow_publisher = transport.declare_data_publisher(session, transport.keys.flow(run, k))
        self.inbound = transport.Inbound(session, transport.keys.insert(run, k), self.hard_bound)
        return [self.inbound, self.flow_publisher,
                transport.subscribe(session, transport.keys.priorities(run, k), self.on_priorities),
                transport.declare_responder(session, transport.keys.sample(run, k), self.on_sample)]

    def stop_serving(self, entities: list) -> None:
        """Undeclare what ``serve`` declared, after taking what zenoh still queued into the inbox (``drain``
        inserts it from there); no flow signals from then on."""
        self._pull()
        self.inbound = self.flow_publisher = None
        for entity in entities:
            entity.undeclare()

    def _pull(self, everything: bool = False) -> int:
        """Move what zenoh queued into the inbox, as much as fits below its hard bound: past it the messages
        stay in zenoh's queue, and once that is full its receiving thread waits (the senders' puts block:
        backpressure, nothing refused). ``everything``: all that is queued, refusing past the bound
        (``receive``): while the shard waits on its rate limiter, which only the learner's sample queries
        free, and those need zenoh's receiving threads. Returns how many it took."""
        if self.inbound is None:
            return 0
        payloads = self.inbound.take(2 * self.hard_bound if everything else self.hard_bound - len(self.inbox))
        for payload in payloads:
            self.receive(payload)
        return len(payloads)

    # -- arrivals (the draining thread) ----------------------------------------------------------------
    def receive(self, payload: bytes) -> None:
        """A message arrived (``_pull`` hands in each it takes from zenoh's queue; tests hand them in
        directly): decoded and checked at once (a bad one is rejected and counted, never queued or refused),
        then queued, or refused past the inbox's bound."""
        self.last_arrival = time.monotonic()
        if (message := self._checked(payload)) is None:
            return
        sender, seq = message.actor_id, message.seq
        self.last_arrived[sender] = max(seq, self.last_arrived.get(sender, -1))  # inserted or refused
        mine = self._queued_by.get(sender, 0)
        # past the bound (a sender ignoring the flow signal, while the rate limiter holds the shard) a sender
        # holding its share is refused; past twice the bound, anyone
        queued = len(self.inbox)
        if queued >= 2 * self.hard_bound or (queued >= self.hard_bound and mine >= self.high_water):
            self._refuse(sender, seq, len(message.batch))
            return
        self.inbox.append((sender, message))
        self._queued_by[sender] = mine + 1

    def _checked(self, payload: bytes) -> wire.Transitions | None:
        """``payload`` decoded in full; None (rejected and counted) when bad."""
        try:
            return self._decode(payload)
        except wire.WireError as err:
            self.bad_input.reject(err)
            return None

    def _decode(self, payload: bytes) -> wire.Transitions:
        return wire.decode(payload, wire.Transitions, shape=self.shape)  # priorities: finite and >= 0

    def _refuse(self, sender: int, seq: int, transitions: int) -> None:
        """Count a message refused at the inbox's bound."""
        self.refused_by_sender[sender] = self.refused_by_sender.get(sender, 0) + 1
        self._refused_seqs.setdefault(sender, []).append(seq)
        self._count("refused_inserts", transitions)
        self._count("refused_messages")
        if sum(self.refused_by_sender.values()) in (1, 10, 100, 1000) or self.refused_by_sender[sender] % 10_000 == 0:
            log.warning("inbox full (%d messages): refused transitions from sender %d (%d messages so far); "
                        "it does not wait on the flow signal replay/<k>/flow", self.hard_bound, sender,
                        self.refused_by_sender[sender])

    def on_priorities(self, _key: str, payload: bytes) -> None:
        try:
            message = wire.decode(payload, wire.PriorityUpdate)
            if len(message.priorities) and not np.all(message.priorities >= 0):
                raise wire.WireError("priority_update.priorities", "must be >= 0 (|TD|)")
            with self.lock:
                applied = self.table.update(message.ids, message.priorities)
        except ValueError as err:  # WireError, or ids the store refuses
            self.bad_input.reject(err)
            return
        self._count("priority_updates", applied)
        self._count("stale_updates", len(message.ids) - applied)

    def on_sample(self, payload: bytes) -> bytes:
        try:
            request = wire.decode(payload, wire.SampleRequest)
            if request.batch_size > self.config.learner.batch_size:  # the most the learner asks one shard for
                raise wire.WireError("sample_request.batch_size",
                                     f"must be <= learner.batch_size={self.config.learner.batch_size}")
        except wire.WireError as err:
            self.bad_input.reject(err)  # counted, logged at a limited rate: the error reply adds no log line
            raise transport.Refusal(wire.REFUSAL_BAD_REQUEST, str(err)) from None
        with self.lock:
            refusal = self.table.refusal(request.batch_size)
            if refusal is not None:
                self._count("refused_samples")
                raise transport.Refusal(refusal)
            reply = self.table.sample(request.batch_size, self.rng, request.request_id)
        self._count("samples", request.batch_size)
        return wire.encode(reply)

    # -- main thread ----------------------------------------------------------------------------------
    def drain(self, timeout: float = 0.05, stop: threading.Event | None = None) -> int:
        """Insert queued messages (waiting on the rate limiter); returns transitions inserted.

        What is queued when a message is taken goes in with it, up to ``GROUP_MESSAGES`` (each was decoded
        and checked as it arrived: a bad one was rejected alone), inserted as one batch (a store insert's cost
        hardly grows with its size up to a few hundred transitions, and under load the inbox holds
        several). The store ends up as it would have after inserting them one at a time (the tests compare
        the two)."""
        inserted = 0
        deadline = time.monotonic() + timeout
        while True:
            if (first := self._next(deadline)) is None:
                self.publish_flow()
                return inserted
            taken = [first]
            while len(taken) < GROUP_MESSAGES and self.inbox:
                taken.append(self.inbox.popleft())
            for sender, _ in taken:
                self._queued_by[sender] -= 1
                if not self._queued_by[sender]:
                    del self._queued_by[sender]
            self.publish_flow()
            inserted += self._insert([message for _, message in taken], stop)
            if time.monotonic() >= deadline:
                return inserted

    def _next(self, deadline: float) -> tuple[int, wire.Transitions] | None:
        """The oldest message in the inbox, waiting for one until ``deadline``; None when none came. With
        zenoh's queue (``serve``) it is looked at again after 0.2 ms, then, while nothing comes, twice as
        long each time up to 20 ms (``_nap``, kept across calls, so an idle shard wakes a few tens of times a
        second instead of spinning on the CPU the other roles need); a message resets it. Without it (a shard fed by
        ``receive`` calls) nothing can come while it waits: None at once."""
        while True:
            self._pull()
            if self.inbox:
                self._nap = NAP_FIRST_S
                return self.inbox.popleft()
            remaining = deadline - time.monotonic()
            if self.inbound is None or remaining <= 0:
                return None
            time.sleep(min(self._nap, remaining))
            self._nap = min(2 * self._nap, NAP_MOST_S)

    def _insert(self, messages: list[wire.Transitions], stop: threading.Event | None) -> int:
        """Insert decoded messages in their order, as one batch when the rate limiter takes them all at once
        (else one at a time, each waiting for its turn); count them and their senders' numbering."""
        n = sum(len(m.batch) for m in messages)
        rows = sum(len(m.batch.maps().rows) for m in messages)
        waited = time.monotonic()
        with self.lock:
            # as one batch only when the store takes it in one part (a larger one goes in as parts of another
            # size than the messages', which would keep other items than inserting them one by one)
            whole = len(messages) > 1 and self.store.takes_whole(n, rows) and self.table.can_insert(n)
            if whole:
                self.table.insert(TransitionBatch.concatenate([m.batch for m in messages]),
                                  np.concatenate([m.priorities for m in messages]).astype(np.float64), validated=True)
        for message in messages:
            if not whole:
                self._insert_one(message, stop)
            self._count("inserts", len(message.batch))
            self._follow_numbering(message)
        self._count("blocked_s", time.monotonic() - waited)
        return n

    def _insert_one(self, message: wire.Transitions, stop: threading.Event | None) -> None:
        n = len(message.batch)
        while True:
            with self.lock:
                # shutting down, it goes in regardless: the final snapshot keeps it
                if self.table.can_insert(n) or (stop is not None and stop.is_set()):
                    self.table.insert(message.batch, message.priorities.astype(np.float64), validated=True)
                    return
            self.publish_flow()
            time.sleep(0.002)  # the learner lags: hold this message (and, through the flow signal, the actors)
            self._pull(everything=True)  # what arrives meanwhile goes to the inbox (refused past its bound),
            # not left in zenoh's queue, whose receiving threads the learner's sample queries need

    def _follow_numbering(self, message: wire.Transitions) -> None:
        """Count the gaps in a sender's message numbers that no refusal explains."""
        previous = self.last_seq.get(message.actor_id)
        # a sender numbers its messages to each shard from 0, so a fresh shard's first message from it
        # comes after number -1; a restored shard cannot tell what came before it from the ones its
        # previous process took, so its first message from a sender starts the count
        start = previous is None
        if start and self.restored:
            previous = message.seq - 1
        elif start:
            previous = -1
        if message.seq != previous + 1:
            pending = self._refused_seqs.get(message.actor_id, [])  # the refused messages in between are
            refused = sum(previous < q < message.seq for q in pending)  # counted already
            self._refused_seqs[message.actor_id] = [q for q in pending if q > message.seq]
            unexplained = message.seq - previous - 1 - refused
            if unexplained:
                self._count("seq_gaps")
            if unexplained > 0:  # sent but never received: a link that died with them, or (at the start)
                # dropped them while it formed
                self._count("missing_at_start" if start else "missing_messages", unexplained)
        self.last_seq[message.actor_id] = message.seq

    def settle(self, stop: threading.Event | None = None, quiet_s: float = SETTLE_QUIET_S,
               most_s: float = SETTLE_MOST_S) -> bool:
        """Before the shard lets go of its insert subscription: tell the senders to stop (the flow signal says
        not accepting), then go on taking what still arrives (messages in flight, a backlog in the sockets,
        which a flood fills: megabytes) until nothing has come for ``quiet_s`` and the inbox is empty, for at
        most ``most_s`` (a sender that ignores the signal). Returns whether it settled."""
        self.closing = True
        self.publish_flow(force=True)
        began, taken = time.monotonic(), 0
        while time.monotonic() < began + most_s:
            taken += self.drain(timeout=0.02, stop=stop)
            quiet = time.monotonic() - max(self.last_arrival, began) >= quiet_s
            if quiet and not self.inbox:
                log.info("stopping: inserted %d transitions that were queued or still arriving, in %.2f s",
                         taken, time.monotonic() - began)
                last = sorted(self.last_arrived.items())
                log.info("the last message that came from each sender (id: seq): %s",
                         ", ".join(f"{sender}: {seq}" for sender, seq in last) or "none")
                return True
        return False

    @property
    def accepting(self) -> bool:
        return not self.closing and len(self.inbox) < self.high_water

    def publish_flow(self, force: bool = False) -> None:
        """Tell the actors whether to send here (every 20 ms, and at once when it changes)."""
        if self.flow_publisher is None:
            return
        accepting = self.accepting
        now = time.monotonic()
        last, when = self._flow_sent
        if force or accepting != last or now - when >= 0.02:
            signal = wire.FlowSignal(self.shard, int(accepting), len(self.inbox))
            try:
                self.flow_publisher.put(wire.encode(signal))
            except Exception as err:  # noqa: BLE001 - a lost signal must not stop the shard (actors time out)
                log.warning("flow signal not sent: %s", err)
            self._flow_sent = (accepting, now)

    def status(self) -> dict[str, float]:
        with self.lock:
            values = {"size": self.store.size, "capacity": self.store.capacity, "rows": self.store.rows,
                      "row_capacity": self.store.row_capacity,
                      "total_priority": self.store.total_priority, "queue": len(self.inbox)}
        values.update({f"refused_from_{sender}": float(n) for sender, n in self.refused_by_sender.items()})
        values.update(self.restored)
        return values

    # -- snapshots -------------------------------------------------------------------------------------
    def snapshot(self, path: Path) -> bool:
        """Write the table to ``path`` through a temporary file renamed over it when complete; a failed write
        (a full disk) is logged and counted (``snapshot_failures``), the previous snapshot left as it was."""
        with self.lock:
            state = self.table.state_dict()
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with tmp.open("wb") as f:
                np.savez(f, **{k: np.asarray(v) for k, v in state.items()})
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            log.error("snapshot %s not written (%s); the previous one is kept", path, err)
            self._count("snapshot_failures")
            return False
        return True

    def restore(self, path: Path) -> bool:
        """Load a snapshot; a corrupt or mismatched file is reported (logged, ``restore_failures`` in the
        status) and skipped, the store left empty. After a restore the status carries ``restored_size`` and
        ``restored_digest`` (``digest`` of the store's arrays as loaded), to compare with the file's."""
        if not path.exists():
            return False
        try:
            with np.load(path, allow_pickle=False) as data:
                state = {k: data[k] for k in data.files}
            for key, value in list(state.items()):
                if value.ndim == 0:
                    state[key] = value.item()
            with self.lock:
                self.table.load_state_dict(state)
                loaded = self.table.state_dict()
        except Exception as err:  # noqa: BLE001 - np.load and zipfile raise many kinds for a damaged file
            log.error("snapshot %s not restored: %s: %s", path, type(err).__name__, err)
            self.restored = {"restore_failures": 1.0}
            return False
        arrays = {k: v for k, v in loaded.items() if isinstance(v, np.ndarray) and v.ndim > 0}
        self.restored = {"restored_size": float(self.store.size), "restored_digest": digest(arrays)}
        log.info("restored %d transitions from %s", self.store.size, path)
        return True


def snapshot_path(run_dir: Path, shard: int) -> Path:
    return run_dir / "replay" / f"shard-{shard}.npz"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lakefleet replay", description="a replay shard process")
    add_service_arguments(parser)
    parser.add_argument("--shard", type=int, required=True)
    parser.add_argument("--joined", action="store_true",
                        help="a shard a joining host adds (`lakefleet up --join`): its index, handed out by the "
                             "learner, is replay.shards or more")
    args = parser.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
    try:  # the shard index is checked before the process joins the run (or writes anything)
        shards = read_config(args).replay.shards
    except ValueError as err:
        refuse_usage(f"lakefleet replay: error: {err}")
    if args.joined and args.shard < shards:
        refuse_usage(f"lakefleet replay: error: --shard: a joined shard's index is {shards} or more (the run "
                     f"declares 0..{shards - 1}), got {args.shard}")
    if not args.joined and not 0 <= args.shard < shards:
        refuse_usage(f"lakefleet replay: error: --shard: must be in [0, {shards}), got {args.shard}")
    service = Service("replay", args.shard, args)
    config = service.config
    geometry = lake_geometry(config.env)
    shape = wire.BatchShape.of(geometry, config.env.n_agents)
    server = ShardServer(config, args.shard, shape, seed=config.seed, rates=service.rates,
                         bad_input=service.bad_input)
    path = snapshot_path(service.run_dir, args.shard)
    server.restore(path)
    service.extra_status = server.status
    entities = server.serve(service.session, service.run)
    period = config.distributed.shard_snapshot_s
    next_snapshot = [time.monotonic() + period]

    def step() -> None:
        server.drain(timeout=0.05, stop=service.stop)
        if period > 0 and time.monotonic() >= next_snapshot[0]:
            server.snapshot(path)
            next_snapshot[0] = time.monotonic() + period

    try:
        service.loop(step)
    finally:
        if not server.settle(stop=service.stop):
            log.warning("insert messages still arriving after %.0f s of stopping: the rest is dropped uncounted",
                        SETTLE_MOST_S)
        server.stop_serving(entities)
        while server.drain(timeout=0.01, stop=service.stop):
            pass
        server.snapshot(path)
        service.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
