"""Transport over real zenoh sessions on 127.0.0.1: puts, queries, liveliness, a mesh through one seed, and
a second process sending wire messages that all arrive intact."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.protocol import wire
from common.protocol.keys import keys
from common.protocol.transition import TransitionBatch
from common.runtime import transport

REPO = Path(__file__).resolve().parents[1]
RUN = "test"
N_WATER, N_AGENTS, GRID = 827, 4, (58, 38)
SHAPE = wire.BatchShape(N_WATER, N_AGENTS, GRID)


HANG_S = 60.0  # every wait below returns as soon as what it waits for holds: this only bounds a hang


def poll(condition: Callable[[], bool], timeout: float = HANG_S) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


@pytest.fixture
def pair() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A session listening on a free loopback port and one connected to it."""
    port = transport.free_port()
    listener = transport.open_session(listen=[transport.endpoint(port)])
    connector = None
    try:
        connector = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
        assert transport.wait_for_peers(connector, 1, timeout=HANG_S)
        yield listener, connector
    finally:
        if connector is not None:
            connector.close()
        listener.close()


# ------------------------------------------------------------------------------------------------ the keys


def test_key_layout():
    assert keys.insert("r1", 0) == "lakefleet/r1/replay/0/insert"
    assert keys.sample("r1", 2) == "lakefleet/r1/replay/2/sample"
    assert keys.priorities("r1", 2) == "lakefleet/r1/replay/2/priorities"
    assert keys.weights_latest("r1") == "lakefleet/r1/weights/latest"
    assert keys.weights_version("r1") == "lakefleet/r1/weights/version"
    assert keys.status("r1", "actor", 7) == "lakefleet/r1/status/actor/7"
    assert keys.alive("r1", "learner", 0) == "lakefleet/r1/alive/learner/0"
    assert keys.role_and_id(keys.alive("r1", "replay", 3)) == ("replay", 3)
    assert zenoh.KeyExpr(keys.alive_all("r1")).intersects(keys.alive("r1", "actor", 1))
    assert not zenoh.KeyExpr(keys.weights_latest("r1")).intersects(keys.weights_version("r1"))


@pytest.mark.parametrize("run", ["", "a/b", "*", "**", "$x", "a?b", "-lead"])
def test_keys_refuse_bad_chunks(run: str):
    with pytest.raises(ValueError, match="run"):
        keys.insert(run, 0)


def test_keys_refuse_bad_indices():
    for shard in (-1, True, 1.0, "0"):
        with pytest.raises(ValueError, match="shard"):
            keys.insert("r", shard)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.role_and_id("lakefleet/r/weights/latest")


@pytest.mark.parametrize("listen, connect", [
    (["tcp/0.0.0.0:7461"], None),
    (["tcp/[::]:7461"], None),
    (None, ["tcp/10.1.2.3:7461"]),
    (None, ["udp/127.0.0.1:7461"]),
    ("tcp/127.0.0.1:7461", None),
])
def test_open_session_refuses_non_loopback_endpoints(listen, connect):
    with pytest.raises(ValueError, match="listen|connect"):
        transport.open_session(listen=listen, connect=connect)


# ---------------------------------------------------------------------------------------------- in process


def test_blocking_puts_between_two_sessions_all_arrive_in_order(pair):
    listener, connector = pair
    received: list[bytes] = []
    subscriber = transport.subscribe(listener, keys.insert(RUN, 0), lambda key, data: received.append(data))
    publisher = transport.declare_data_publisher(connector, keys.insert(RUN, 0))
    assert publisher.congestion_control == zenoh.CongestionControl.BLOCK
    assert transport.wait_matched(publisher)
    sent = [i.to_bytes(4, "little") * 8750 for i in range(200)]  # 35 KB each
    for payload in sent:
        publisher.put(payload)
    assert poll(lambda: len(received) == len(sent))
    assert received == sent
    subscriber.undeclare()


def test_an_inbound_queue_keeps_what_arrives_until_taken_and_when_full_holds_the_sender(pair):
    """``transport.Inbound`` (a shard's insert key): samples wait in zenoh's FIFO for ``take``, oldest first,
    ``most`` at a time, and ``take`` never waits. While nobody takes, a full FIFO holds the sender's puts
    (backpressure): the sender's puts stop short of the last one, and stay stopped; once taken, every message
    arrives, in order: nothing was dropped, and the sender finishes."""
    listener, connector = pair
    with pytest.raises(ValueError, match="capacity"):
        transport.Inbound(listener, keys.insert(RUN, 1), 0)
    inbound = transport.Inbound(listener, keys.insert(RUN, 0), 8)
    assert inbound.take(5) == []  # nothing queued: at once
    publisher = transport.declare_data_publisher(connector, keys.insert(RUN, 0))
    assert transport.wait_matched(publisher)
    sent = [i.to_bytes(4, "little") * 8750 for i in range(1500)]  # 35 KB each: 52 MB, more than the sockets hold
    done, puts = threading.Event(), [0]

    def send() -> None:
        for payload in sent:
            publisher.put(payload)
            puts[0] += 1
        done.set()

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    # wait until the sender has stopped (no put returned for a while) or finished: a held sender stops for
    # good, an unheld one runs to the end (a pause of a loaded machine only makes the check below wait more)
    deadline, seen, still = time.monotonic() + HANG_S, -1, 0
    while not done.is_set() and still < 10 and time.monotonic() < deadline:
        still = still + 1 if puts[0] == seen else 0
        seen = puts[0]
        time.sleep(0.1)
    assert not done.is_set() and puts[0] < len(sent), "the sender finished while nobody took: nothing held it"
    received = inbound.take(3)
    assert received == sent[:3]  # oldest first, at most ``most``
    deadline = time.monotonic() + HANG_S
    while len(received) < len(sent) and time.monotonic() < deadline:
        taken = inbound.take(100)
        received += taken
        if not taken:
            time.sleep(0.001)
    assert done.wait(HANG_S) and received == sent  # the positive control: taking let the sender finish
    inbound.undeclare()


def test_a_refusal_reaches_the_querier_with_its_code(pair):
    listener, connector = pair

    def respond(payload: bytes) -> bytes:
        if payload == b"wait":
            raise transport.Refusal(wire.REFUSAL_RATE_LIMITED, "the actors lag")
        raise transport.Refusal(wire.REFUSAL_NOT_READY)

    responder = transport.declare_responder(listener, keys.sample(RUN, 1), respond)
    querier = connector.declare_querier(keys.sample(RUN, 1))
    assert transport.wait_matched(querier)
    for payload, code in ((b"wait", wire.REFUSAL_RATE_LIMITED), (b"x", wire.REFUSAL_NOT_READY)):
        with pytest.raises(transport.QueryError) as refused:
            transport.query_one(connector, keys.sample(RUN, 1), payload)
        assert refused.value.code == code
    assert "the actors lag" in str(refused.value) or code == wire.REFUSAL_NOT_READY
    with pytest.raises(ValueError, match="code"):
        transport.Refusal("maybe later")
    responder.undeclare()


def test_queryable_answers_a_get(pair):
    listener, connector = pair

    def respond(payload: bytes) -> bytes:
        request = wire.decode(payload, wire.SampleRequest)
        if request.batch_size > 100:
            raise ValueError("too many")
        n = request.batch_size
        return wire.encode(wire.PriorityUpdate(ids=np.arange(n), priorities=np.ones(n)))

    responder = transport.declare_responder(listener, keys.sample(RUN, 0), respond)
    querier = connector.declare_querier(keys.sample(RUN, 0))
    assert transport.wait_matched(querier)
    reply = transport.query_one(connector, keys.sample(RUN, 0), wire.encode(wire.SampleRequest(1, 5, 0.4)))
    assert wire.decode(reply, wire.PriorityUpdate).ids.tolist() == [0, 1, 2, 3, 4]
    with pytest.raises(transport.QueryError, match="ValueError: too many") as failed:
        transport.query_one(connector, keys.sample(RUN, 0), wire.encode(wire.SampleRequest(2, 500, 0.4)))
    assert failed.value.code is None  # a failure, not a refusal
    with pytest.raises(TimeoutError):  # nobody answers this key
        transport.query_one(connector, keys.sample(RUN, 9), b"", timeout=0.5)
    responder.undeclare()
    querier.undeclare()


def test_a_query_gives_up_after_its_own_timeout_and_a_longer_one_still_gets_its_late_answer(pair):
    """Two queries to a queryable that holds them unanswered: the one with a short timeout raises TimeoutError
    while the one with a long timeout, sent before it, still waits (each query keeps its own timeout, neither
    the default's); answered after the first gave up, the second returns that answer. Ordered by events, not
    measured: the only clock is the one a timeout is."""
    listener, connector = pair
    held = listener.declare_queryable(keys.weights_latest(RUN))  # queries wait in its channel until answered
    querier = connector.declare_querier(keys.weights_latest(RUN))
    assert transport.wait_matched(querier)
    late: dict[str, object] = {}

    def ask_long() -> None:
        try:
            late["reply"] = transport.query_one(connector, keys.weights_latest(RUN), b"long", timeout=10 * HANG_S)
        except Exception as err:  # noqa: BLE001 - reported to the test below
            late["error"] = err

    asker = threading.Thread(target=ask_long, daemon=True)
    asker.start()
    queries: list[zenoh.Query] = []

    def arrived() -> bool:
        query = held.try_recv()
        if query is not None:
            queries.append(query)
        return bool(queries)

    assert poll(arrived)
    assert transport.payload_bytes(queries[0].payload) == b"long"
    started = time.monotonic()
    with pytest.raises(TimeoutError, match="no reply"):
        transport.query_one(connector, keys.weights_latest(RUN), b"short", timeout=0.3)
    # it waited for its timeout (a lower bound: a loaded machine only waits longer) ...
    assert time.monotonic() - started >= 0.3 - 0.02
    # ... while the long query still waits: the short one's timeout was its own
    assert asker.is_alive() and late == {}
    queries[0].reply(keys.weights_latest(RUN), b"late answer")
    queries[0].drop()  # finalised: the querier stops waiting for more replies
    asker.join(HANG_S)
    assert late == {"reply": b"late answer"}
    held.undeclare()
    querier.undeclare()


def test_liveliness_token_appears_and_disappears(pair):
    listener, connector = pair
    events: list[tuple[str, int, bool]] = []
    watcher = transport.watch_alive(listener, RUN, lambda role, id, up: events.append((role, id, up)))
    other_run = transport.declare_alive(connector, "other", "actor", 1)
    token = transport.declare_alive(connector, RUN, "actor", 3)
    assert poll(lambda: transport.list_alive(listener, RUN) == {("actor", 3)})
    token.undeclare()
    assert poll(lambda: transport.list_alive(listener, RUN) == set())
    shard_token = transport.declare_alive(connector, RUN, "replay", 0)
    assert poll(lambda: transport.list_alive(listener, RUN) == {("replay", 0)})
    connector.close()  # closing the session drops its tokens
    assert poll(lambda: transport.list_alive(listener, RUN) == set())
    assert poll(lambda: len(events) == 4)
    assert events == [("actor", 3, True), ("actor", 3, False), ("replay", 0, True), ("replay", 0, False)]
    del shard_token, other_run
    watcher.undeclare()


def test_peers_meet_through_one_seed_with_gossip():
    port = transport.free_port()
    seed = transport.open_session(listen=[transport.endpoint(port)])
    sessions = [seed]
    try:
        for _ in range(2):  # each listens on an OS-chosen port and knows only the seed
            sessions.append(transport.open_session(listen=[transport.endpoint(0)],
                                                   connect=[transport.endpoint(port)]))
        actor, shard = sessions[1], sessions[2]
        assert poll(lambda: len(actor.info.peers_zid()) == 2 and len(shard.info.peers_zid()) == 2)
        received: list[bytes] = []
        transport.subscribe(shard, keys.insert(RUN, 0), lambda key, payload: received.append(payload))
        publisher = transport.declare_data_publisher(actor, keys.insert(RUN, 0))
        assert transport.wait_matched(publisher)
        publisher.put(b"hello")
        assert poll(lambda: received == [b"hello"])
    finally:
        for session in reversed(sessions):
            session.close()


def test_open_session_refuses_in_a_forked_child(pair):
    pid = os.fork()
    if pid == 0:  # the child: must never return into pytest
        code = 1
        try:
            transport.open_session(listen=[transport.endpoint(0)])
        except RuntimeError:
            code = 0
        except BaseException:  # noqa: BLE001 - the child reports any other failure by its exit code
            code = 2
        os._exit(code)
    deadline = time.monotonic() + HANG_S
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            pytest.fail("forked child hung")
        time.sleep(0.02)
    assert os.waitstatus_to_exitcode(status) == 0


# ----------------------------------------------------------------------------------------- two processes

TRANSITIONS_PER_MESSAGE = 10  # ~33.7 KB per message with n_water = 827


def make_message(seq: int) -> wire.Transitions:
    """The ``seq``-th message of the sender: content fixed by ``seq``, so the receiver can rebuild it."""
    rng = np.random.default_rng(seq % 16)
    n = TRANSITIONS_PER_MESSAGE
    cells = np.stack([rng.integers(0, GRID[0], (n, N_AGENTS)), rng.integers(0, GRID[1], (n, N_AGENTS))], -1)
    batch = TransitionBatch(
        uncertainty=rng.random((n, N_WATER)).astype(np.float16), cells=cells.astype(np.int16),
        agent=rng.integers(0, N_AGENTS, n).astype(np.int16), action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.standard_normal(n).astype(np.float32),
        next_uncertainty=rng.random((n, N_WATER)).astype(np.float16),
        next_cells=cells.astype(np.int16), discount=np.full(n, 0.97, np.float32),
        safe=rng.integers(0, 256, n).astype(np.uint8), next_safe=rng.integers(0, 256, n).astype(np.uint8),
        demo=rng.integers(0, 2, n).astype(np.uint8),
    )
    return wire.Transitions(actor_id=1, seq=seq, weights_version=seq // 10,
                            priorities=rng.random(n).astype(np.float32), batch=batch)


def run_sender(port: int, count: int) -> None:
    """The second process: connect, send ``count`` messages, wait for the receiver's ack, close."""
    session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
    acked = threading.Event()
    ack = transport.subscribe(session, f"{keys.run(RUN)}/ack", lambda key, payload: acked.set())
    publisher = transport.declare_data_publisher(session, keys.insert(RUN, 0))
    if not transport.wait_matched(publisher, timeout=HANG_S):
        sys.exit("sender: no subscriber")
    for seq in range(count):
        publisher.put(wire.encode(make_message(seq), checksum=True))
    ok = acked.wait(2 * HANG_S)
    ack.undeclare()
    session.close()
    sys.exit(0 if ok else "sender: no ack")


@pytest.fixture
def receiver() -> Iterator[tuple[zenoh.Session, int]]:
    port = transport.free_port()
    session = transport.open_session(listen=[transport.endpoint(port)])
    try:
        yield session, port
    finally:
        session.close()


def test_second_process_sends_35kb_messages_that_all_arrive_intact(receiver):
    """Every message a second process puts arrives once, in order, byte for byte what it built (the receiver
    rebuilds each from its sequence number). Its speed is `lakefleet bench pipeline`'s raw Zenoh row."""
    session, port = receiver
    count = 300
    arrivals: list[bytes] = []
    subscriber = transport.subscribe(session, keys.insert(RUN, 0), lambda key, payload: arrivals.append(payload))
    child = subprocess.Popen(
        [sys.executable, "-c", f"import test_transport; test_transport.run_sender({port}, {count})"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{REPO / 'tests'}"},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        assert poll(lambda: len(arrivals) >= count or child.poll() is not None, timeout=2 * HANG_S)
        assert len(arrivals) == count, child.communicate(timeout=HANG_S)[0] if child.poll() is not None else ""
        transport.put(session, f"{keys.run(RUN)}/ack", b"ok")
        output, _ = child.communicate(timeout=2 * HANG_S)
        assert child.returncode == 0, output
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        subscriber.undeclare()
    for seq, payload in enumerate(arrivals):
        message = wire.decode(payload, wire.Transitions, shape=SHAPE)  # verifies the crc32
        assert message.seq == seq
        assert payload == wire.encode(make_message(seq), checksum=True)  # every byte as built
