"""The distributed pipeline, measured in one run (ratios are what to quote):

1. insert path vs raw Zenoh: a second process puts messages of one encoded 64-transition size; raw =
   a subscriber that only counts them, lakefleet = the shard as its process serves it (``ShardServer.serve``:
   zenoh's queue taken by the shard's thread, decode + validate + store insert). The sender floods (it
   ignores the shard's flow signal: past the inbox's bound its puts block until the shard takes more); a
   last row has it wait on the flow signal as actors do.
2. learner fed over Zenoh vs from a local store: the same compact learner on the 58x38 lake, batches from a
   shard process through the prefetcher vs sampled in-process.
3. actor scaling: env-steps/s of 1..cores actor processes (each a ``FleetActor`` on 4 lakes, compact
   network, one thread) against N x one actor.
4. bytes per transition on the wire (f16 and u8 uncertainty), encode and decode transitions/s of a
   64-transition message with its crc32 (the speed ``tests/test_wire.py`` no longer asserts), weights broadcast
   (encode + query) for the compact and paper networks.
5. CPU share of each role in a short ``lakefleet up`` on the default lake (not with ``--quick``: the
   stack's start-up would be most of that run, and the test suite starts that same stack in its own tests).

``--quick`` (the test suite's run) also shortens the timing windows: its figures say that each part runs.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import TrainConfig, load_config
from common.protocol import wire
from common.runtime import transport

REPO = Path(__file__).resolve().parents[1]

_SENDER = r"""
import sys, time, numpy as np
sys.path.insert(0, {repo!r})
from common.protocol import wire
from common.runtime import transport
session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint({port})])
pub = transport.declare_data_publisher(session, {key!r})
assert transport.wait_matched(pub, 10)
# a few distinct messages, encoded before timing (by the benchmark): the receiver's work is what is measured
payloads = [open(path, "rb").read() for path in {paths!r}]
accepting = [True]
def on_flow(_key, payload):  # the shard's flow signal, as an actor follows it (--flow only)
    accepting[0] = bool(wire.decode(payload, wire.FlowSignal).accepting)
flow = transport.subscribe(session, {flow_key!r}, on_flow) if {flow_key!r} else None
deadline = time.monotonic() + {seconds}
n = 0
while time.monotonic() < deadline:
    if not accepting[0]:
        time.sleep(0.0005)
        continue
    pub.put(payloads[n % 8])
    n += 1
# after the messages, on the same link; a blocking put (a dropping one is lost when the queue is full), sent
# three times a fifth of a second apart (the receiver takes the first) so that the close below cannot race it
for _ in range(3):
    transport.put(session, {key!r} + "/end", b"END")
    time.sleep(0.2)
print(n)
transport.close_session(session)  # END leaves the queue before the link closes
"""


def random_batch(n: int, rng: np.random.Generator, n_water: int = 827, n_agents: int = 4):
    from common.protocol.transition import TransitionBatch

    cells = np.stack([rng.integers(0, 58, (n, n_agents)), rng.integers(0, 38, (n, n_agents))], -1).astype(np.int16)
    return TransitionBatch(uncertainty=rng.random((n, n_water)).astype(np.float16), cells=cells,
                           agent=rng.integers(0, n_agents, n).astype(np.int16),
                           action=rng.integers(0, 8, n).astype(np.uint8), reward=rng.normal(size=n).astype(np.float32),
                           next_uncertainty=rng.random((n, n_water)).astype(np.float16), next_cells=cells,
                           discount=np.full(n, 0.99, dtype=np.float32), safe=np.full(n, 0xFF, np.uint8),
                           next_safe=np.full(n, 0xFF, np.uint8), demo=np.zeros(n, np.uint8))


def _config(**overrides: Any) -> TrainConfig:
    return load_config(TrainConfig, overrides={"network.kind": "compact", **overrides})


def insert_throughput(seconds: float) -> list[dict[str, Any]]:
    # a capacity that wraps within the run: the steady state of a full shard (no first-touch page faults)
    config = _config(**{"replay.capacity": 16_384, "replay.shards": 1})
    shape = wire.BatchShape(827, 4, (58, 38))
    rng = np.random.default_rng(0)
    actor_batch, _ = _an_actors_message()
    kinds = {"64 unrelated maps": [random_batch(64, rng) for _ in range(8)],
             "an actor's messages": [actor_batch.take(np.roll(np.arange(64), k)) for k in range(8)]}
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for kind, batches in kinds.items():
            paths = []
            for k, batch in enumerate(batches):
                paths.append(str(Path(folder) / f"{len(rows)}-{k}.msg"))
                Path(paths[-1]).write_bytes(wire.encode(wire.Transitions(0, k, 0, np.ones(64, np.float32), batch)))
            rows += _insert_rates(config, shape, seconds, kind, paths)
        # the same messages from a sender that waits on the shard's flow signal, as actors do (its ratio: to
        # the raw run just before it)
        rows += _insert_rates(config, shape, seconds, "an actor's messages", paths, flow=True)[1:]
    return rows


END_GRACE_S = 10.0  # after the sender exits, how long its END may take to arrive once no message comes any more


def _insert_rates(config: TrainConfig, shape: wire.BatchShape, seconds: float, kind: str,
                  paths: list[str], flow: bool = False) -> list[dict[str, Any]]:
    from replay.service import ShardServer

    rows = []
    for raw in (True, False):
        port = transport.free_port()
        session = transport.open_session(listen=[transport.endpoint(port)])
        key = transport.keys.insert("bench", 0)
        flow_key = transport.keys.flow("bench", 0) if flow and not raw else ""
        done = threading.Event()
        received = [0]
        from common.runtime.service import Rates

        server = ShardServer(config, 0, shape, queue_messages=16, rates=Rates())

        def on_raw(_key: str, _payload: bytes, received=received) -> None:
            received[0] += 1

        # the shard as its process serves it (insert messages from zenoh's queue, taken by this thread)
        entities = [transport.subscribe(session, key, on_raw)] if raw else server.serve(session, "bench")
        entities.append(transport.subscribe(session, key + "/end", lambda _k, _p, done=done: done.set()))
        code = _SENDER.format(repo=str(REPO), port=port, key=key, raw=raw, seconds=seconds, paths=paths,
                              flow_key=flow_key)
        sender = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            started, idle_since, seen = None, None, 0
            while not done.is_set():
                inserted = server.drain(timeout=0.05)
                now = time.monotonic()
                if started is None and (received[0] or inserted):
                    started = now
                count = received[0] + int(server.rates.totals.get("inserts", 0))
                if count != seen:  # still draining a backlog
                    seen, idle_since = count, None
                if sender.poll() is not None and idle_since is None:
                    idle_since = now  # the sender is gone and nothing came since: its END is on the way
                if idle_since is not None and (sender.returncode or now - idle_since > END_GRACE_S):
                    raise RuntimeError(f"the benchmark's sender exited ({sender.returncode}) and its END "
                                       f"did not arrive within {END_GRACE_S} s of the last message")
            server.drain(timeout=0.2)
            elapsed = time.monotonic() - (started or time.monotonic())
            sender.wait(timeout=30)
        finally:  # an error must not leave the session's threads (and the process) running
            if sender.poll() is None:
                sender.kill()
            for entity in entities:
                entity.undeclare()
            session.close()
        count = received[0] * 64 if raw else int(server.rates.totals.get("inserts", 0))
        path = "lakefleet insert path (decode+store)" + (", sender follows the flow signal" if flow else "")
        rows.append({"what": f"{'raw zenoh' if raw else path}, {kind}",
                     "transitions_per_s": count / max(elapsed, 1e-9), "messages": count // 64})
    rows[1]["ratio_to_raw"] = rows[1]["transitions_per_s"] / rows[0]["transitions_per_s"]
    return rows


# Local and zenoh-fed updates alternate in rounds of about this many updates (about a second each): the
# machine's drift falls on both sides alike, and the shorter the rounds, the less the ratio spreads between
# repeated runs (rounds of 50 spread it several times more than rounds of 25).
FEED_ROUND_UPDATES = 25


def learner_feed(updates: int, rounds: int | None = None) -> list[dict[str, Any]]:
    """Compact learner on 58x38: batches from a local store vs from a shard process over Zenoh, ``updates``
    of each, taken in ``rounds`` alternating rounds (local, zenoh, local, ...; by default rounds of
    ``FEED_ROUND_UPDATES``) so that the machine's drift over the run (another tenant, turbo, the allocator's
    state) falls on both sides; each rate is the updates over the summed time of its rounds."""
    rounds = rounds or max(1, updates // FEED_ROUND_UPDATES)
    import torch

    from common.lake.env import lake_geometry
    from learner.update import DQNLearner
    from replay.client import Prefetcher
    from replay.store import PrioritizedStore, importance_weights

    torch.set_num_threads(1)
    config = _config(**{"replay.shards": 1})
    geometry = lake_geometry()
    rng = np.random.default_rng(0)
    fill = [random_batch(512, rng) for _ in range(8)]
    learner = DQNLearner(config.network, config.learner, geometry.obs_shape, seed=0)
    store = PrioritizedStore(10_000, 827, 4, seed=0)
    for b in fill:
        store.insert(b, np.ones(len(b)))
    learner.update_from_batch(geometry, store.get(store.sample_indices(64, rng)[0]), np.ones(64))

    def local_round(n: int) -> float:  # as the in-process trainer: the shard's draw, combine's weights
        start = time.perf_counter()
        for _ in range(n):
            ids, probabilities = store.sample_indices(64, rng)
            weights = importance_weights(probabilities, store.size, store.min_probability, 0.6)
            result = learner.update_from_batch(geometry, store.get(ids), weights)
            store.update_priorities(ids, result.abs_td + 1e-6)
        return time.perf_counter() - start

    # the same over Zenoh: a shard process answering sample queries
    from common.config import dump_toml

    run_dir = Path(tempfile.mkdtemp(prefix="lakefleet-bench-"))
    (run_dir / "config.toml").write_text(dump_toml(dataclasses.replace(
        config, replay=dataclasses.replace(config.replay, min_fill=64, capacity=10_000))))
    port = transport.free_port()
    session = transport.open_session(listen=[transport.endpoint(port)])
    shard = subprocess.Popen([sys.executable, "-m", "deploy.cli", "replay", "--run-dir", str(run_dir), "--shard", "0",
                              "--connect", transport.endpoint(port)], cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    stop = threading.Event()
    try:
        pub = transport.declare_data_publisher(session, transport.keys.insert(run_dir.name, 0))
        assert transport.wait_matched(pub, 30)
        for k, b in enumerate(fill):
            pub.put(wire.encode(wire.Transitions(0, k, 0, np.ones(len(b), dtype=np.float32), b)))
        from common.runtime.service import Rates

        prefetcher = Prefetcher(session, run_dir.name, 1, 64, lambda: 0.6, 4, stop, Rates(),
                                shape=wire.BatchShape.of(geometry, 4))
        prefetcher.start()
        prio = transport.declare_data_publisher(session, transport.keys.priorities(run_dir.name, 0))
        prefetcher.ready.get(timeout=60)

        def zenoh_round(n: int) -> float:
            start = time.perf_counter()
            for _ in range(n):
                batch = prefetcher.ready.get(timeout=30)
                result = learner.update_from_batch(geometry, batch.transitions, batch.weights)
                prio.put(wire.encode(wire.PriorityUpdate(batch.ids, result.abs_td + 1e-6)))
            return time.perf_counter() - start

        sizes = [updates // rounds + (k < updates % rounds) for k in range(rounds)]
        local_s = zenoh_s = 0.0
        for n in sizes:
            local_s += local_round(n)
            zenoh_s += zenoh_round(n)
    finally:
        stop.set()
        shard.terminate()
        shard.wait(timeout=30)
        session.close()
        shutil.rmtree(run_dir, ignore_errors=True)
    local, remote = updates / local_s, updates / zenoh_s
    return [{"what": "learner fed from a local store", "updates_per_s": local},
            {"what": "learner fed over zenoh (prefetched)", "updates_per_s": remote, "ratio_to_local": remote / local,
             "rounds": rounds}]


_ACTOR_LOOP = r"""
import sys, time, torch
sys.path.insert(0, {repo!r})
from threadpoolctl import threadpool_limits
threadpool_limits(1); torch.set_num_threads(1)
from common.config import NetworkConfig, TrainConfig
from common.lake.env import LakeBatch
from common.network import build_network
from actors.actor import FleetActor
lakes = LakeBatch(4)
network = build_network(NetworkConfig(kind="compact"), lakes.geometry.obs_shape)
actor = FleetActor.from_config(lakes, network, TrainConfig(), seed={seed})
for _ in range(20): actor.step()
start = time.perf_counter(); n = 0
while time.perf_counter() - start < {seconds}:
    actor.step(); n += 4
print(n / (time.perf_counter() - start))
"""


def actor_scaling(seconds: float, most: int | None = None) -> list[dict[str, Any]]:
    """Actor processes 1 .. ``most`` (default: one per core) side by side, each stepping 4 lakes."""
    rows = []
    single = None
    for n in range(1, (most or os.cpu_count() or 1) + 1):
        procs = [subprocess.Popen([sys.executable, "-c", _ACTOR_LOOP.format(repo=str(REPO), seed=i, seconds=seconds)],
                                  cwd=REPO, stdout=subprocess.PIPE, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"}) for i in range(n)]
        rates = [float(p.communicate(timeout=120)[0].strip().splitlines()[-1]) for p in procs]
        total = sum(rates)
        single = single or total
        rows.append({"actors": n, "env_steps_per_s": total, "per_actor": total / n, "scaling": total / (n * single)})
    return rows


@functools.cache  # one actor run serves the insert and the bytes tables
def _an_actors_message():
    """The first ``distributed.message_size`` transitions an actor of the default config sends (its lakes,
    its n-step folding, a fresh network), as ``ActorNode.flush`` cuts them."""
    from actors.actor import FleetActor
    from common.lake.env import LakeBatch
    from common.network import build_network
    from common.protocol.transition import TransitionBatch

    config = load_config(TrainConfig)
    lakes = LakeBatch(config.lakes, config.env)
    network = build_network(config.network, lakes.geometry.obs_shape)
    actor = FleetActor.from_config(lakes, network, config, epsilon=0.5, seed=0)
    parts, count = [], 0
    while count < config.distributed.message_size:
        batch, _priorities, _episodes = actor.step()
        if batch is not None:
            parts.append(batch)
            count += len(batch)
    batch = TransitionBatch.concatenate(parts)
    return batch.take(np.arange(config.distributed.message_size)), config


def codec_speed(batch, repeats: int = 200) -> list[dict[str, Any]]:
    """Encode and decode transitions/s of one message of ``batch`` (with its crc32), each codec."""
    shape = wire.BatchShape(batch.uncertainty.shape[1], batch.cells.shape[1], (58, 38))
    message = wire.Transitions(0, 0, 0, np.ones(len(batch), dtype=np.float32), batch)
    rows = []
    for codec in ("f16", "u8"):
        payload = wire.encode(message, uncertainty_codec=codec, checksum=True)
        wire.decode(payload, wire.Transitions, shape=shape)  # compiled before it is timed
        started = time.perf_counter()
        for _ in range(repeats):
            wire.encode(message, uncertainty_codec=codec, checksum=True)
        encode_s = (time.perf_counter() - started) / repeats
        started = time.perf_counter()
        for _ in range(repeats):
            wire.decode(payload, wire.Transitions, shape=shape)
        decode_s = (time.perf_counter() - started) / repeats
        rows.append({"what": f"encode, {len(batch)} unrelated maps ({codec}, crc32)", "value": len(batch) / encode_s,
                     "unit": "transitions/s"})
        rows.append({"what": f"decode, {len(batch)} unrelated maps ({codec}, crc32)", "value": len(batch) / decode_s,
                     "unit": "transitions/s"})
    return rows


def wire_and_weights() -> list[dict[str, Any]]:
    from common.config import NetworkConfig
    from common.lake.env import lake_geometry
    from common.network import build_network, state_to_arrays

    rng = np.random.default_rng(0)
    batch = random_batch(64, rng)
    rows = []
    for codec in ("f16", "u8"):
        message = wire.Transitions(0, 0, 0, np.ones(64, dtype=np.float32), batch)
        size = len(wire.encode(message, uncertainty_codec=codec))
        rows.append({"what": f"bytes per transition on the wire ({codec}, 64 unrelated maps)", "value": size / 64})
    rows += codec_speed(batch)
    actor_batch, config = _an_actors_message()
    for codec in ("f16", "u8"):
        message = wire.Transitions(0, 0, 0, np.ones(len(actor_batch), dtype=np.float32), actor_batch)
        size = len(wire.encode(message, uncertainty_codec=codec))
        rows.append({"what": f"bytes per transition on the wire ({codec}, an actor's message: {config.lakes} lakes x "
                             f"{config.env.n_agents} boats, n_step {config.learner.n_step})",
                     "value": size / len(actor_batch)})
    port = transport.free_port()
    server = transport.open_session(listen=[transport.endpoint(port)])
    client = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
    transport.wait_for_peers(client, 1)
    latest = {"payload": b""}
    responder = transport.declare_responder(server, "lakefleet/bench/weights/latest", lambda _p: latest["payload"])
    try:
        for kind in ("compact", "paper"):
            network = build_network(NetworkConfig(kind=kind), lake_geometry().obs_shape)
            start = time.perf_counter()
            latest["payload"] = wire.encode(wire.Weights.build(1, kind, state_to_arrays(network, np.float16)))
            encode_s = time.perf_counter() - start
            time.sleep(0.2)
            start = time.perf_counter()
            raw = transport.query_one(client, "lakefleet/bench/weights/latest", b"", timeout=30)
            message = wire.decode(raw, wire.Weights)
            fetch_s = time.perf_counter() - start
            del message
            rows.append({"what": f"weights broadcast, {kind} network (float16)", "value": len(raw) / 1e6,
                         "unit": "MB", "encode_ms": 1e3 * encode_s, "fetch_decode_ms": 1e3 * fetch_s})
    finally:
        responder.undeclare()
        client.close()
        server.close()
    return rows


def _learner_updates(run_dir: Path) -> float:
    try:
        return float(json.loads((run_dir / "status" / "learner-0.json").read_text())["values"].get("updates", 0))
    except (OSError, ValueError, KeyError):
        return 0.0


def cpu_shares(seconds: float, min_fill: int = 500) -> list[dict[str, Any]]:
    """Each role's CPU share and memory in a default ``lakefleet up`` (compact network, one actor), measured
    for ``seconds`` from the learner's first update on (``min_fill`` transitions first)."""
    import psutil

    run_dir = Path(tempfile.mkdtemp(prefix="lakefleet-bench-up-")) / "run"
    up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--duration",
                           str(seconds + 180), "--network", "compact", "--actors", "1", "--rerun", "off",
                           "--set", f"replay.min_fill={min_fill}"],
                          cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120  # measured from the learner's first updates on: every role is at work
    while not _learner_updates(run_dir) and time.monotonic() < deadline and up.poll() is None:
        time.sleep(0.5)
    procs = {}
    for proc in psutil.process_iter(["cmdline"]):
        cmd = " ".join(proc.info["cmdline"] or [])
        if str(run_dir) in cmd and " deploy.cli " in cmd and " up " not in cmd:
            role = cmd.split(" deploy.cli ")[1].split()[0]
            ident = cmd.split("--shard ")[1].split()[0] if "--shard" in cmd else cmd.split("--id ")[1].split()[0] \
                if "--id" in cmd else "0"
            procs[f"{role}-{ident}"] = proc
    for proc in procs.values():
        proc.cpu_percent(None)
    time.sleep(seconds)
    rows = []
    for name, proc in sorted(procs.items()):
        try:
            rows.append({"process": name, "cpu_percent": proc.cpu_percent(None),
                         "rss_mb": proc.memory_info().rss / 1e6})
        except psutil.NoSuchProcess:
            continue
    status = {p.stem: json.loads(p.read_text())["values"] for p in (run_dir / "status").glob("*.json")}
    up.send_signal(signal.SIGTERM)
    up.wait(timeout=120)
    shutil.rmtree(run_dir.parent, ignore_errors=True)
    for row in rows:
        values = status.get(row["process"], {})
        for key in ("env_steps_per_s", "inserts_per_s", "samples_per_s", "updates_per_s"):
            if values.get(key):
                row[key] = values[key]
    return rows


def run(quick: bool = False) -> dict[str, list[dict[str, Any]]]:
    seconds = 1.5 if quick else 8.0
    tables = {
        "insert path vs raw zenoh (64-transition messages, 58x38, 4 boats)": insert_throughput(seconds),
        "learner updates/s: zenoh vs local store (compact network, batch 64)": learner_feed(40 if quick else 300),
        # --quick: one actor process only
        "actor scaling (processes x 4 lakes, compact network, one thread each)": actor_scaling(
            seconds, most=1 if quick else None),
        "wire and weights": wire_and_weights(),
    }
    if not quick:
        tables["CPU share per role (lakefleet up, default lake, compact, 1 actor)"] = cpu_shares(seconds * 2)
    return tables
