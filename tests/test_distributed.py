"""The distributed system with real parts: sharded sampling against one store, shards served over real
Zenoh sessions on 127.0.0.1, a second process sending transitions, and the whole stack through the launcher."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from common.config import TrainConfig, load_config
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime import transport
from replay.client import Prefetcher, combine, plan_counts
from replay.service import ShardServer
from replay.store import PrioritizedStore, importance_weights
from replay.table import RateLimiter
from tests.test_fuzz import processes_of, tiny_lake

REPO = Path(__file__).resolve().parents[1]
N_WATER, N_AGENTS, GRID = 30, 2, (8, 7)
SHAPE = wire.BatchShape(N_WATER, N_AGENTS, GRID)

HANG_S = 120.0  # bounds a hang only


def transitions(n: int, rng: np.random.Generator, start: int = 0) -> TransitionBatch:
    """``n`` random transitions; ``reward`` holds a running index so each one is recognisable."""
    cells = np.stack([rng.integers(0, GRID[0], (n, N_AGENTS)), rng.integers(0, GRID[1], (n, N_AGENTS))], -1)
    return TransitionBatch(
        uncertainty=rng.random((n, N_WATER)).astype(np.float16),
        cells=cells.astype(np.int16),
        agent=rng.integers(0, N_AGENTS, n).astype(np.int16),
        action=rng.integers(0, 8, n).astype(np.uint8),
        reward=np.arange(start, start + n, dtype=np.float32),
        next_uncertainty=rng.random((n, N_WATER)).astype(np.float16),
        next_cells=cells.astype(np.int16),
        discount=np.full(n, 0.99, dtype=np.float32),
        safe=np.full(n, 0xFF, dtype=np.uint8),
        next_safe=np.full(n, 0xFF, dtype=np.uint8),
        demo=np.zeros(n, dtype=np.uint8),
    )


def fingerprint(arrays: dict) -> float:
    """The status reports' digest as documented (``common.runtime.service.digest``), written out here:
    SHA-256 over ``name:dtype:shape;`` and the bytes of each array in name order, its first 48 bits."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[name]))
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode() + a.tobytes())
    return float(int(h.hexdigest()[:12], 16))


def small_config(**overrides) -> TrainConfig:
    # ``transitions`` gives every transition maps of its own, so the shards keep two rows a slot (plain FIFO)
    flat = {"replay.capacity": 400, "replay.shards": 2, "replay.min_fill": 1, "replay.rows_per_transition": 2.0,
            **overrides}
    return load_config(TrainConfig, overrides=flat)


def reply_from(store: PrioritizedStore, shard: int, count: int, rng) -> wire.SampleReply:
    ids, probabilities = store.sample_indices(count, rng)
    return wire.SampleReply(0, shard, ids, probabilities, store.total_priority, store.min_priority, store.size,
                            store.get(ids))


# ----------------------------------------------------------------------------------------------------------
# sharded sampling = one store


def test_sharded_sampling_has_the_single_store_distribution_and_weights():
    rng = np.random.default_rng(0)
    shards = [PrioritizedStore(100, N_WATER, N_AGENTS, alpha=0.4, seed=s) for s in range(3)]
    single = PrioritizedStore(300, N_WATER, N_AGENTS, alpha=0.4, seed=9)
    sizes = (37, 80, 55)  # unequal shards, unequal masses
    start = 0
    for store, n in zip(shards, sizes, strict=True):
        batch = transitions(n, rng, start)
        priorities = rng.exponential(size=n) + 0.01
        store.insert(batch, priorities)
        single.insert(batch, priorities)
        start += n
    masses = np.array([s.total_priority for s in shards])
    counts = np.zeros(start)
    for _ in range(3000):
        plan = plan_counts(masses, 64, rng)
        replies = [reply_from(store, k, int(c), rng) for k, (store, c) in enumerate(zip(shards, plan, strict=True))
                   if c]
        batch = combine(replies, beta=0.6)
        np.add.at(counts, batch.transitions.reward.astype(int), 1)
        # importance weights exactly as one store holding everything computes them
        single_p = single.priorities(np.arange(start)) / single.total_priority
        expected = importance_weights(single_p[batch.transitions.reward.astype(int)], start,
                                      single_p.min(), 0.6)
        np.testing.assert_allclose(batch.weights, expected, rtol=1e-5)
    p = single.priorities(np.arange(start)) / single.total_priority
    _, p_value = stats.chisquare(counts, p * counts.sum())
    assert p_value > 1e-3


def test_rate_limiter_holds_the_ratio():
    limiter = RateLimiter(samples_per_insert=2.0, min_size=10, buffer=20)
    assert limiter.can_insert(10) and not limiter.can_sample(1, size=5)
    limiter.inserts = 30  # 20 beyond min fill: 40 samples are owed
    assert not limiter.can_insert(11)  # actors are 20 inserts ahead of the learner: hold them
    assert limiter.can_sample(60, size=30)
    limiter.samples = 61
    assert not limiter.can_sample(1, size=30)  # the learner is ahead: it waits
    assert RateLimiter(0.0, 1, 0).can_insert(10**6)


# ----------------------------------------------------------------------------------------------------------
# shards over real Zenoh sessions


@pytest.fixture
def sessions():
    port = transport.free_port()
    server = transport.open_session(listen=[transport.endpoint(port)])
    client = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
    assert transport.wait_for_peers(client, 1)
    yield server, client, port
    client.close()
    server.close()


def serve(session, server: ShardServer, run: str):
    return server.serve(session, run)  # as the shard's process serves it


def test_learner_prefetcher_samples_shards_over_zenoh_and_stale_updates_drop(sessions):
    server_session, client, _ = sessions
    config = small_config(**{"replay.capacity": 40})
    import threading

    from common.runtime.service import Rates

    rates = Rates()
    shards = [ShardServer(config, k, SHAPE, seed=k, rates=rates if k == 0 else None) for k in range(2)]
    entities = [e for s in shards for e in serve(server_session, s, "t1")]
    rng = np.random.default_rng(1)
    for k, shard in enumerate(shards):
        shard.store.insert(transitions(20, rng, 100 * k), rng.exponential(size=20) + 0.1)

    stop = threading.Event()
    prefetcher = Prefetcher(client, "t1", 2, 16, lambda: 0.6, 2, stop, Rates(), seed=0, shape=SHAPE)
    try:
        batch = None
        for _ in range(50):
            batch = prefetcher.sample_once()
            if batch is not None:
                break
            time.sleep(0.1)
        assert batch is not None and len(batch.transitions) == 16
        assert set(batch.shards) <= {0, 1}
        # every item came from the shard it names, byte-identical
        for shard, item_id, reward in zip(batch.shards, batch.ids, batch.transitions.reward, strict=True):
            assert shards[shard].store.get(np.array([item_id])).reward[0] == reward
        # overwrite shard 0 completely, then send priorities for the old ids: all stale, nothing applied
        old_ids = batch.ids[batch.shards == 0]
        shards[0].store.insert(transitions(20, rng, 500), np.ones(20))
        before = shards[0].store.state_dict()["priorities_alpha"].copy()
        pub = transport.declare_data_publisher(client, transport.keys.priorities("t1", 0))
        assert transport.wait_matched(pub)
        pub.put(wire.encode(wire.PriorityUpdate(old_ids, np.full(len(old_ids), 50.0))))
        # wait for the message itself (counted as stale on arrival), not a fixed sleep: it did arrive
        deadline = time.monotonic() + 20
        while rates.totals.get("stale_updates", 0) < len(old_ids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rates.totals.get("stale_updates", 0) == len(old_ids) and rates.totals.get("priority_updates", 0) == 0
        np.testing.assert_array_equal(before, shards[0].store.state_dict()["priorities_alpha"])
        # positive control: an update for ids the shard holds now, sent the same way, is applied
        fresh = np.unique(shards[0].table.sample(4, np.random.default_rng(3)).ids)
        pub.put(wire.encode(wire.PriorityUpdate(fresh, np.full(len(fresh), 50.0))))
        while rates.totals.get("priority_updates", 0) < len(fresh) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rates.totals.get("priority_updates", 0) == len(fresh)
        assert not np.array_equal(before, shards[0].store.state_dict()["priorities_alpha"])
        pub.undeclare()
    finally:
        stop.set()
        for e in entities:
            e.undeclare()



def test_a_shard_that_was_not_ready_is_sampled_once_it_fills(sessions):
    """A shard below its min_fill share answers not-ready and drops out of the draws (mass 0) while the other
    shard serves; once it holds enough, the prefetcher's probe finds it and batches draw from it again."""
    server_session, client, _ = sessions
    import threading

    from common.runtime.service import Rates

    config = small_config(**{"replay.capacity": 400, "replay.min_fill": 40})  # a shard's share: 20
    shards = [ShardServer(config, k, SHAPE, seed=k) for k in range(2)]
    entities = [e for s in shards for e in serve(server_session, s, "t5")]
    rng = np.random.default_rng(4)
    shards[0].store.insert(transitions(30, rng, 0), np.ones(30))
    shards[1].store.insert(transitions(5, rng, 500), np.ones(5))  # below its share of min_fill
    rates = Rates()
    prefetcher = Prefetcher(client, "t5", 2, 16, lambda: 0.6, 2, threading.Event(), rates, seed=0, shape=SHAPE)
    try:
        # the control: while shard 1 is not ready, every batch comes from shard 0 alone
        drawn = []
        deadline = time.monotonic() + 30
        while len(drawn) < 5 and time.monotonic() < deadline:
            batch = prefetcher.sample_once()
            if batch is not None:
                drawn.append(set(batch.shards.tolist()))
        assert len(drawn) == 5 and all(d == {0} for d in drawn), drawn
        assert prefetcher.masses[1] == 0.0
        shards[1].store.insert(transitions(30, rng, 600), np.full(30, 3.0))  # now it holds 35 > 20
        from_1 = 0
        deadline = time.monotonic() + 10
        while from_1 == 0 and time.monotonic() < deadline:
            batch = prefetcher.sample_once()
            if batch is not None:
                from_1 += int((batch.shards == 1).sum())
        assert from_1 > 0, "the filled shard never came back into the draws"
        assert rates.totals.get("shard_probes", 0) >= 1 and prefetcher.sizes[1] == 35
    finally:
        for e in entities:
            e.undeclare()

SENDER = r"""
import sys, numpy as np
sys.path.insert(0, {repo!r})
from common.protocol import wire
from common.runtime import transport
from tests.test_distributed import transitions
session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint({port})])
pub = transport.declare_data_publisher(session, transport.keys.insert("t2", 0))
assert transport.wait_matched(pub, 10)
rng = np.random.default_rng(5)
for seq in range({n_messages}):
    batch = transitions(32, rng, 32 * seq)
    message = wire.Transitions(7, seq, 3, np.full(32, 0.5, dtype=np.float32), batch)
    pub.put(wire.encode(message, checksum=True))
transport.close_session(session)  # the last puts leave zenoh's queue first
"""


def test_every_transition_sent_arrives_once_byte_identical(sessions):
    server_session, _, port = sessions
    config = small_config(**{"replay.capacity": 10_000, "replay.shards": 1})
    n_messages = 60
    # this raw sender does not wait on the flow signal: an inbox that holds every message means none is refused
    shard = ShardServer(config, 0, SHAPE, seed=0, queue_messages=n_messages)
    entities = serve(server_session, shard, "t2")
    code = SENDER.format(repo=str(REPO), port=port, n_messages=n_messages)
    sender = subprocess.Popen([sys.executable, "-c", code], cwd=REPO)
    try:
        deadline = time.monotonic() + 60
        while shard.store.size < 32 * n_messages and time.monotonic() < deadline:
            shard.drain(timeout=0.1)
        assert sender.wait(timeout=30) == 0
        shard.drain(timeout=0.2)
    finally:
        if sender.poll() is None:
            sender.kill()
        for e in entities:
            e.undeclare()
    assert shard.store.size == 32 * n_messages and shard.bad_input.total == 0
    expected = TransitionBatch.concatenate([transitions(32, rng, 32 * s) for rng in [np.random.default_rng(5)]
                                            for s in range(n_messages)])
    stored = shard.store.get(np.arange(shard.store.size))
    order = np.argsort(stored.reward)
    for name in TransitionBatch.field_names():
        assert getattr(stored, name)[order].tobytes() == getattr(expected, name).tobytes(), name


def test_a_full_inbox_refuses_and_counts_per_sender_and_the_gap_is_not_missing() -> None:
    from common.runtime.service import Rates

    rates = Rates()
    shard = ShardServer(small_config(**{"replay.capacity": 1000}), 0, SHAPE, seed=0, rates=rates, queue_messages=1)
    bound = shard.hard_bound  # 8 messages; the inbox holds twice as many
    rng = np.random.default_rng(4)

    def message(sender: int, seq: int) -> bytes:
        return wire.encode(wire.Transitions(sender, seq, 0, np.ones(4, dtype=np.float32), transitions(4, rng)))

    def drain_all() -> None:
        while len(shard.inbox):
            shard.drain(timeout=0.2)

    decodes: list[int] = []
    original_decode = shard._decode
    shard._decode = lambda payload: decodes.append(1) or original_decode(payload)
    for seq in range(bound + 3):  # nobody drains: the last three of sender 5 find the inbox at its bound
        shard.receive(message(5, seq))
    assert shard.refused_by_sender == {5: 3} and rates.totals["refused_inserts"] == 12
    # past the bound a sender holding less than its share (queue_messages) is let in, so one that follows
    # the flow signal is not refused because another floods; at twice the bound everyone is refused
    for sender in range(20, 20 + bound):
        shard.receive(message(sender, 0))
    assert shard.refused_by_sender == {5: 3} and len(shard.inbox) == 2 * shard.hard_bound
    shard.receive(message(13, 0))  # a sender whose first message is refused
    assert shard.refused_by_sender == {5: 3, 13: 1}
    drain_all()
    assert shard.store.size == 4 * 2 * bound
    # every message was decoded once, as it arrived (a refused one too: to count a bad one as bad input)
    assert len(decodes) == (bound + 3) + bound + 1
    shard._decode = original_decode
    shard.receive(message(5, bound + 3))  # the next one: the refused three are the only gap
    shard.receive(message(9, 0))
    drain_all()
    assert shard.store.size == 4 * (2 * bound + 2)
    assert rates.totals.get("missing_messages", 0) == 0 and rates.totals.get("seq_gaps", 0) == 0
    shard.receive(message(9, 3))  # positive control: two messages of sender 9 never arrived
    drain_all()
    assert rates.totals["missing_messages"] == 2 and rates.totals["seq_gaps"] == 1
    assert shard.status()["refused_from_5"] == 3
    # a sender's first message to a fresh shard is number 0 (senders 5 and 9 above: nothing missing at the
    # start); one whose first arrival is number 3 lost three while its link formed, which no gap between two
    # arrivals shows
    shard.receive(message(13, 1))  # its refused message 0 is counted already: not missing at the start
    drain_all()
    assert rates.totals.get("missing_at_start", 0) == 0
    shard.receive(message(11, 3))
    drain_all()
    assert rates.totals["missing_at_start"] == 3 and rates.totals["missing_messages"] == 2
    # a restored shard cannot tell those from what its previous process took: it counts none
    restored = ShardServer(small_config(**{"replay.capacity": 1000}), 0, SHAPE, seed=0, rates=Rates())
    restored.restored = {"restored_size": 4.0, "restored_digest": 1.0}
    restored.receive(message(11, 3))
    restored.drain(timeout=0.2)
    assert restored.store.size == 4 and restored.rates.totals.get("missing_at_start", 0) == 0



def test_a_stopping_shard_takes_what_still_arrives_before_it_lets_go(sessions) -> None:
    """``settle`` (a shard's shutdown, before it undeclares its insert subscription): the flow signal says
    stop at once, and messages that still come in (a socket's backlog after a flood) are inserted until none
    has come for ``quiet_s``; a sender that never stops is given up on after ``most_s``. The messages come
    over zenoh, into the shard as its process serves it (the process itself: ``tests/test_conservation.py``).

    Nothing here reads a clock: each sender puts its next message only once the shard holds the one before,
    so the shard can only hold them all if it went on taking past each one; the quiet windows are generous
    against a loaded machine's pauses, and the give-up case has a window it cannot reach."""
    import threading

    server_session, client, _ = sessions
    # room for every message below (a full shard overwrites: its size would stop counting what came in)
    shard = ShardServer(small_config(**{"replay.capacity": 8000}), 0, SHAPE, seed=0, queue_messages=4)
    assert shard.store.capacity >= 400 * 4
    entities = serve(server_session, shard, "t6")
    publisher = transport.declare_data_publisher(client, transport.keys.insert("t6", 0))
    assert transport.wait_matched(publisher)
    signals: list[int] = []
    closing = threading.Event()

    def on_flow(_key: str, payload: bytes) -> None:
        signals.append(wire.decode(payload, wire.FlowSignal).accepting)
        if not signals[-1]:
            closing.set()

    flow = transport.subscribe(client, transport.keys.flow("t6", 0), on_flow)
    rng = np.random.default_rng(6)
    messages = [wire.encode(wire.Transitions(5, seq, 0, np.ones(4, dtype=np.float32), transitions(4, rng)))
                for seq in range(400)]
    sent = [0]

    def paced(count: int, until: threading.Event) -> threading.Thread:
        """Put the next ``count`` messages (or until ``until``), each once the shard holds the one before (a
        message the shard never takes ends the sender after HANG_S: the assertions then say what is missing)."""
        def send() -> None:
            for _ in range(count):
                if until.is_set():
                    return
                held = shard.store.size
                publisher.put(messages[sent[0]])
                sent[0] += 1
                deadline = time.monotonic() + HANG_S
                while shard.store.size < held + 4 and not until.is_set():
                    if time.monotonic() > deadline:
                        return
                    time.sleep(0.002)
        thread = threading.Thread(target=send, daemon=True)
        thread.start()
        return thread

    never = threading.Event()
    try:
        shard.drain(timeout=0.05)  # the control: a running shard accepts, and says so
        assert shard.accepting
        assert shard.settle(quiet_s=0.3, most_s=60.0)  # nothing arrives: it lets go once quiet
        assert closing.wait(60.0) and not shard.accepting
        assert 1 in signals and signals[-1] == 0
        # ten messages, each sent once the one before is in: all inserted, so it went on past each arrival
        thread = paced(10, never)
        # quiet for 10 s: a loaded machine may pause the sender between two messages, not for that long
        assert shard.settle(quiet_s=10.0, most_s=300.0)
        thread.join(timeout=HANG_S)
        assert shard.store.size == 40 == 4 * sent[0]
        # a sender that keeps going: with a quiet window it cannot reach, settle gives up at most_s and says
        # so, having taken what came meanwhile
        stop = threading.Event()
        endless = paced(len(messages) - sent[0], stop)
        assert not shard.settle(quiet_s=1e6, most_s=2.0)
        stop.set()
        endless.join(timeout=HANG_S)
        assert sent[0] > 10
        # the control: once the sender stopped, the same shard settles, with everything sent inserted
        assert shard.settle(quiet_s=0.3, most_s=60.0)
        assert shard.store.size == 4 * sent[0]
    finally:
        never.set()
        shard.stop_serving(entities)
        flow.undeclare()
        publisher.undeclare()


def test_shard_drops_bad_messages_and_keeps_serving(sessions):
    server_session, client, _ = sessions
    shard = ShardServer(small_config(), 0, SHAPE, seed=0)
    entities = serve(server_session, shard, "t3")
    pub = transport.declare_data_publisher(client, transport.keys.insert("t3", 0))
    assert transport.wait_matched(pub)
    good = wire.Transitions(1, 0, 0, np.ones(4, dtype=np.float32), transitions(4, np.random.default_rng(0)))
    for payload in (b"garbage", wire.encode(good)[:-5], wire.encode(good)):
        pub.put(payload)
    deadline = time.monotonic() + 10
    while shard.store.size < 4 and time.monotonic() < deadline:
        shard.drain(timeout=0.1)
    assert shard.store.size == 4 and shard.bad_input.total == 2
    with pytest.raises(transport.QueryError):
        transport.query_one(client, transport.keys.sample("t3", 0), b"\x00\x01", timeout=5)
    reply = wire.decode(transport.query_one(client, transport.keys.sample("t3", 0),
                                            wire.encode(wire.SampleRequest(1, 3, 0.5))), wire.SampleReply, shape=SHAPE)
    assert len(reply.ids) == 3
    pub.undeclare()
    for e in entities:
        e.undeclare()


def test_shard_snapshot_round_trip_and_corrupt_snapshot_is_skipped(tmp_path):
    shard = ShardServer(small_config(), 0, SHAPE, seed=0)
    shard.store.insert(transitions(15, np.random.default_rng(2)), np.ones(15))
    path = tmp_path / "shard-0.npz"
    shard.snapshot(path)
    other = ShardServer(small_config(), 0, SHAPE, seed=0)
    assert other.restore(path) and other.store.size == 15
    np.testing.assert_array_equal(other.store.get(np.arange(15)).reward, shard.store.get(np.arange(15)).reward)
    with np.load(path) as data:  # the oracle: the file's own arrays
        saved = {name: data[name] for name in data.files if data[name].ndim > 0}
    assert other.status()["restored_size"] == 15
    assert other.status()["restored_digest"] == fingerprint(saved)
    saved["reward"] = saved["reward"] + 1.0  # positive control: the digest tells a changed row apart
    assert other.status()["restored_digest"] != fingerprint(saved)
    # a snapshot of the previous format (version 2: every transition with its own two maps) is refused with
    # a message naming the version, and the shard starts empty
    with np.load(path) as data:
        old = {name: data[name] for name in data.files}
    old["version"] = np.array(2)
    old_path = tmp_path / "shard-old.npz"
    np.savez(old_path, **old)
    refused = ShardServer(small_config(), 0, SHAPE, seed=0)
    with caplog_records() as records:
        assert not refused.restore(old_path) and refused.store.size == 0
    assert any("version: expected 3, got 2" in r.getMessage() for r in records)
    assert refused.status()["restore_failures"] == 1
    path.write_bytes(path.read_bytes()[:200])
    third = ShardServer(small_config(), 0, SHAPE, seed=0)
    assert not third.restore(path) and third.store.size == 0
    assert third.status()["restore_failures"] == 1 and "restored_digest" not in third.status()


@contextlib.contextmanager
def caplog_records():
    """The log records of the replay shard (``replay.service``) written inside the block."""
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    logger = logging.getLogger("lakefleet.replay")
    logger.addHandler(handler)
    try:
        yield records
    finally:
        logger.removeHandler(handler)


# ----------------------------------------------------------------------------------------------------------
# the whole stack through the launcher


@pytest.mark.slow
def test_stack_end_to_end_through_the_launcher(tmp_path):
    tiny_lake(tmp_path, (10, 9))
    run_dir = tmp_path / "run"
    settings = [f'env.map="{tmp_path / "lake.npy"}"', "env.n_agents=2", "env.distance_budget=20",
                "replay.min_fill=200", "replay.capacity=20000", "distributed.weights_every=20",
                "distributed.status_period_s=1.0", "lakes=2", "distributed.message_size=5", "learner.n_step=1"]
    # 6 transitions every step (n = 1: 4 from the lakes, 2 from the teacher's lake) do not fill whole 5-transition
    # messages: the remainder waits for the next step (sent at once, as a 1-transition message, it went to one
    # shard and the whole messages to the other for as long as that phase held)
    command = [sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--duration", "30",
               "--network", "compact", "--actors", "1", "--shards", "2"]
    for s in settings:
        command += ["--set", s]
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    status = {p.stem: json.loads(p.read_text())["values"] for p in (run_dir / "status").glob("*.json")}
    assert {"learner-0", "replay-0", "replay-1", "actor-0"} <= set(status)
    assert status["replay-0"]["size"] > 0 and status["replay-1"]["size"] > 0
    inserts = [status[f"replay-{k}"]["inserts"] for k in range(2)]
    assert min(inserts) >= 0.8 * max(inserts), inserts  # the round robin shares the inserts
    actor = status["actor-0"]
    # whole messages only (the last one, on close, may be short): the old flush averaged 3.1 transitions here
    assert actor["sent"] / actor["sent_messages"] >= 4.9, (actor["sent"], actor["sent_messages"])
    assert status["learner-0"]["updates"] > 0
    assert status["actor-0"]["weights_version"] > 0
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert rows and all(0 < float(r["final_uncertainty"]) <= 1 for r in rows[-10:])
    assert max(float(r["weights_version"]) for r in rows) > 0
    assert list((run_dir / "checkpoints").glob("*.pt"))
    time.sleep(1.0)
    assert processes_of(run_dir) == []
    assert "network compact" in proc.stdout and "env steps/s" in proc.stdout
    levels = json.loads((run_dir / "baselines.json").read_text())  # greedy and rss on the run's own lake
    assert 0 < levels["greedy"] < levels["rss"] <= 1, levels
    assert f"greedy {levels['greedy']:.4f}, rss {levels['rss']:.4f}" in proc.stdout  # beside the run's own level
    assert "floor" not in levels  # no floor for a lake of the test's own
    from PIL import Image

    with Image.open(run_dir / "curve.png") as curve:  # the run's learning curve, drawn once more at the end
        curve.verify()
    assert f"learning curve: {run_dir / 'curve.png'}" in proc.stdout
    shown = subprocess.run([sys.executable, "-m", "deploy.cli", "status", str(run_dir)], cwd=REPO,
                           capture_output=True, text=True, timeout=60, env={**os.environ, "COLUMNS": "200"})
    assert shown.returncode == 0, shown.stderr
    for name in ("learner-0", "replay-0", "replay-1", "actor-0", "refused msgs", "missing msgs", "waited %"):
        assert name in shown.stdout, name
    verdict = [line for line in shown.stdout.splitlines()
                if line.startswith(("learner-bound: ", "actor-bound: ", "balanced: "))]
    assert len(verdict) == 1 and "on the flow signal" in verdict[0], shown.stdout
    size = status["replay-0"]["size"]  # the oracle: the shard's own report (its JSON status file)
    size = f"{size:,.0f}" if size >= 100 else f"{size:.3g}"
    assert size in shown.stdout
    missing = subprocess.run([sys.executable, "-m", "deploy.cli", "status", str(tmp_path / "nothing")], cwd=REPO,
                             capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "does not exist" in missing.stderr


@pytest.mark.slow
def test_rate_limited_stack_with_two_actors_keeps_learning(tmp_path):
    """samples_per_insert > 0 with two actors: the limiter holds whichever side runs ahead (the shards hold
    inserts and the actors wait on the flow signal, or the shards refuse samples and the learner waits), the
    ratio holds, and the learner keeps sampling to its budget of updates (the insert callback never blocks the
    threads its queries need). A budget of updates, not seconds: a loaded machine is slower, not failing."""
    tiny_lake(tmp_path, (10, 9))
    run_dir = tmp_path / "run"
    settings = [f'env.map="{tmp_path / "lake.npy"}"', "env.n_agents=2", "env.distance_budget=20", "lakes=2",
                "replay.min_fill=200", "replay.samples_per_insert=4.0", "distributed.status_period_s=1.0",
                # small messages: a shard's inbox (16 messages) holds ~500 transitions, not the ~2,000 of 64-transition
                # ones that 30 s of two actors send, so the actors do meet the flow signal
                "distributed.message_size=16"]
    command = [sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--updates", "600",
               "--network", "compact", "--actors", "2", "--shards", "2", "--rerun", "off"]
    for s in settings:
        command += ["--set", s]
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = list(csv.DictReader((run_dir / "learner.csv").open()))
    updates = np.array([float(r["updates"]) for r in rows])
    assert updates.max() >= 600, "the learner stalled before its budget"
    status = {p.stem: json.loads(p.read_text())["values"] for p in (run_dir / "status").glob("*.json")}
    inserts = sum(status[f"replay-{k}"].get("inserts", 0) for k in range(2))
    samples = sum(status[f"replay-{k}"].get("samples", 0) for k in range(2))
    assert all(status[f"replay-{k}"].get("samples", 0) > 0 for k in range(2)), status  # both shards are sampled
    assert samples / max(inserts - 200, 1) == pytest.approx(4.0, rel=0.5)  # the ratio held
    held = {"actors waited on the flow signal (s)": sum(status[f"actor-{i}"].get("flow_wait_s", 0) for i in range(2)),
            "shards held inserts (s)": sum(status[f"replay-{k}"].get("blocked_s", 0) for k in range(2)),
            "shards refused samples": sum(status[f"replay-{k}"].get("refused_samples", 0) for k in range(2))}
    assert sum(held.values()) > 0, held  # the limiter acted on one side or the other


def test_a_bad_message_is_counted_as_bad_whether_the_inbox_has_room_or_not() -> None:
    """A message is decoded as it arrives: a bad body behind a good header is rejected then, never queued; met
    by a full inbox, a bad one counts as bad input and only a good one as refused."""
    from common.runtime.service import Rates

    rates = Rates()
    shard = ShardServer(small_config(**{"replay.capacity": 1000}), 0, SHAPE, seed=0, rates=rates, queue_messages=1)
    rng = np.random.default_rng(6)

    def message(seq: int, reward: float = 0.0) -> bytes:
        batch = transitions(4, rng)
        batch.reward[:] = reward
        return wire.encode(wire.Transitions(2, seq, 0, np.ones(4, dtype=np.float32), batch))

    shard.receive(message(0, np.inf))  # an infinite reward: the header is fine
    assert len(shard.inbox) == 0 and shard.bad_input.counts == {"transitions.batch.reward": 1}
    for seq in range(1, shard.hard_bound + 1):  # fill the inbox to its bound with good messages
        shard.receive(message(seq))
    assert len(shard.inbox) == shard.hard_bound
    shard.receive(message(99, np.nan))  # a bad one at a full inbox: bad input, not refused
    assert shard.bad_input.counts["transitions.batch.reward"] == 2 and not shard.refused_by_sender
    shard.receive(message(shard.hard_bound + 1))  # a good one: refused (the positive control)
    assert shard.refused_by_sender == {2: 1} and rates.totals["refused_inserts"] == 4
    while len(shard.inbox):
        shard.drain(timeout=0.2)
    assert shard.store.size == 4 * shard.hard_bound


def test_a_shard_inserts_the_queued_messages_together_and_a_bad_one_alone_is_rejected() -> None:
    """Messages queued when the shard takes one go into the store as one batch: the store ends as a shard fed
    one message at a time leaves it, with the same counts and numbering; a bad message among them is
    rejected on its own and the others go in."""
    from common.runtime.service import Rates

    rng = np.random.default_rng(8)
    payloads = []
    for seq in range(6):
        batch = transitions(5, rng)
        if seq == 3:
            batch.action[0] = 9  # not a heading
        payloads.append(wire.encode(wire.Transitions(1, seq, 0, rng.random(5).astype(np.float32), batch)))
    shards = []
    for together in (True, False):
        rates = Rates()
        shard = ShardServer(small_config(**{"replay.capacity": 1000}), 0, SHAPE, seed=0, rates=rates,
                            queue_messages=8)
        for payload in payloads:
            shard.receive(payload)
            if not together:
                shard.drain(timeout=0.05)
        inserts: list[int] = []

        def counted(batch, *args, inserts=inserts, original=shard.table.insert, **kwargs):
            inserts.append(len(batch))
            return original(batch, *args, **kwargs)

        shard.table.insert = counted
        if together:
            shard.drain(timeout=0.05)
        shards.append((shard, rates, inserts))
    (grouped, grouped_rates, calls), (single, single_rates, _) = shards
    assert calls == [25]  # the five good messages in one insert
    assert grouped.bad_input.counts == single.bad_input.counts == {"transitions.batch.action": 1}
    for key in ("inserts", "seq_gaps", "missing_messages"):
        assert grouped_rates.totals.get(key) == single_rates.totals.get(key), key
    assert grouped_rates.totals["inserts"] == 25 and grouped_rates.totals["seq_gaps"] == 1  # seq 3 is missing
    a, b = grouped.table.state_dict(), single.table.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
