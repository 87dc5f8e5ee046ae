"""Flooding: many senders against the replay shards. Memory stays bounded and nothing is dropped silently.

A training run (``lakefleet up``: learner, two shards, one real actor) is flooded by four extra senders that
put valid transitions as fast as zenoh lets them (and now and then a bad message). Halfway one shard is
stopped outright (SIGSTOP) until every sender has been held in one put to it for longer than zenoh's default
5 s BLOCK ``wait_before_close``, then resumed. The test samples the resident memory of every process
meanwhile. A shard's insert queue is bounded, so the backpressure must reach the senders (their puts block,
and the put each was held in returns only once the shard is resumed) instead of piling up in anyone's
memory, and in the end the counters must balance exactly: transitions sent = transitions inserted, bad
messages sent = rejects counted, no message missing from any sender's sequence. Every wait is on an event
(counters, the senders' own reports of the put they are in) with a deadline that only bounds a hang: a
loaded machine makes the test slower, not red. The flood's speed is ``lakefleet bench pipeline``'s.

Past its inbox's hard bound a shard leaves the messages in zenoh's queue, and once that is full the senders'
puts block: a shard the rate limiter does not hold refuses nothing. A rate-limited shard
(``replay.samples_per_insert > 0``: a slow learner holds the inserts) must not leave zenoh's receiving
threads held, since the learner's sample queries need them: while it waits it takes everything, refuses past
the bound and counts it (per sender), so the balance is: transitions sent = inserted + refused. Under three
such senders it keeps answering the learner's sample queries
(``test_rate_limited_shard_keeps_serving_many_senders``): before the refusal, its receive threads all
blocked in the insert callback and the queries starved. Real actors never meet the bound (they wait on the
shard's flow signal); these raw senders can.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from common.runtime import transport
from tests.test_fuzz import REPO, Stack, processes_of, tiny_lake, tiny_settings, wait_until

N_FLOODERS = 4
SHARDS = 2
MESSAGE = 64  # transitions per flood message, as an actor's
HELD_S = 6.0  # each sender is held in one put to the stopped shard this long: past zenoh's default 5 s
# BLOCK wait_before_close (a lower bound on a wait: a loaded machine only waits longer)
MEMORY_BOUND_MB = 64  # no process grows more during the flood: zenoh's queues and the inboxes are bounded
HANG_S = 240.0  # bounds a hang; every wait returns as soon as what it waits for holds
CONTROL_PUTS = 100  # puts a sender must complete before the stall and after it (it was not held then)

FLOODER = r"""
import json, os, signal, sys, threading, time
import numpy as np
sys.path.insert(0, {repo!r})
from common.protocol import wire
from common.runtime import transport
from tests.test_fuzz import transitions

stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint({port})])
publishers = [transport.declare_data_publisher(session, transport.keys.insert({run!r}, k)) for k in range({shards})]
for publisher in publishers:
    assert transport.wait_matched(publisher, 60)
rng = np.random.default_rng({index})
batches = [transitions({message}, rng) for _ in range(8)]
priorities = np.ones({message}, dtype=np.float32)
sent, bad, seq, puts = 0, [0] * {shards}, [0] * {shards}, 0
longest, done_at = 0.0, []
live = (0, -1, 0.0)  # (puts completed, the shard of the put in progress or -1, when that put began)


def report():  # from its own thread (a blocked put lets it run): what the test waits on, every 0.1 s
    while not stop:
        with open({out!r} + ".live.tmp", "w") as f:
            json.dump(list(live), f)  # one tuple, swapped whole by the main thread: never half updated
        os.replace({out!r} + ".live.tmp", {out!r} + ".live")
        time.sleep(0.1)


threading.Thread(target=report, daemon=True).start()
while not stop:
    shard = puts % {shards}
    payload = wire.encode(wire.Transitions({actor_id}, seq[shard], 0, priorities, batches[puts % 8]))
    began = time.monotonic()
    live = (puts, shard, began)
    if puts % 97 == 0:  # now and then a bad message: it must be counted, not stored
        publishers[shard].put(b"\x93not a message")
        bad[shard] += 1
    publishers[shard].put(payload)
    longest = max(longest, time.monotonic() - began)
    seq[shard] += 1
    sent += {message}
    puts += 1
    done_at.append(round(time.monotonic(), 3))  # the clock is the machine's: the test reads the same one
    live = (puts, -1, 0.0)
with open({out!r}, "w") as f:
    json.dump({{"sent": sent, "bad": bad, "puts": puts, "longest_put_s": longest, "done_at": done_at,
               "seq": seq}}, f)
transport.close_session(session)  # its last puts leave zenoh's queue before the link closes
"""


class MemorySampler(threading.Thread):
    """Resident memory of every process of the run (and the flooders) every ``period`` s: ``pid -> [(t, MB)]``."""

    def __init__(self, run_dir: Path, extra: list[int], period: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.run_dir, self.extra, self.period = run_dir, extra, period
        self.samples: dict[int, list[tuple[float, float]]] = {}
        self.names: dict[int, str] = {}
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            now = time.monotonic()
            procs = processes_of(self.run_dir) + [psutil.Process(pid) for pid in self.extra
                                                  if psutil.pid_exists(pid)]
            for proc in procs:
                try:
                    rss = proc.memory_info().rss / 2**20
                    if proc.pid not in self.names:
                        self.names[proc.pid] = _role(proc.cmdline())
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    continue
                self.samples.setdefault(proc.pid, []).append((now, rss))
            self.done.wait(self.period)


def _role(cmdline: list[str]) -> str:
    text = " ".join(cmdline)
    for role in ("learner", "replay", "actor"):
        if f"deploy.cli {role}" in text:
            index = text.split("--shard " if role == "replay" else "--id ")[-1].split()[0] if role != "learner" else "0"
            return f"{role}-{index}"
    if "supervisord" in text:
        return "supervisord"
    if "transport.keys.insert" in text:
        return "flooder"
    return "lakefleet-up" if "deploy.cli up" in text else "other"


def _start_flooders(tmp_path: Path, port: int, run: str, count: int,
                    shards: int = SHARDS) -> tuple[list[subprocess.Popen], list[Path]]:
    outs = [tmp_path / f"flooder-{i}.json" for i in range(count)]
    procs = [subprocess.Popen([sys.executable, "-c", FLOODER.format(
        repo=str(REPO), port=port, run=run, shards=shards, index=i, actor_id=100 + i, message=MESSAGE,
        out=str(out))], cwd=REPO) for i, out in enumerate(outs)]
    return procs, outs


def _live(outs: list[Path]) -> list[tuple[int, int, float]] | None:
    """Each flooder's latest report ``(puts completed, shard of the put in progress or -1, when it began)``,
    or None while one has not reported yet."""
    reports = []
    for out in outs:
        try:
            puts, shard, began = json.loads(Path(f"{out}.live").read_text())
        except (OSError, ValueError):
            return None
        reports.append((int(puts), int(shard), float(began)))
    return reports


def _each_put(outs: list[Path], more: int, than: list[int]) -> bool:
    """Every flooder has completed ``more`` puts past its count in ``than``."""
    live = _live(outs)
    return live is not None and all(puts >= before + more for (puts, _, _), before in zip(live, than, strict=True))


def _held(outs: list[Path], shard: int, held_s: float) -> list[int] | None:
    """The put each flooder is in, when every one has been in a put to ``shard`` for ``held_s`` or longer."""
    live, now = _live(outs), time.monotonic()
    if live is None or not all(k == shard and now - began >= held_s for _, k, began in live):
        return None
    return [puts for puts, _, _ in live]


@pytest.mark.slow
def test_flood_with_a_stalled_shard_blocks_the_senders_and_loses_nothing(tmp_path):
    lake = tiny_lake(tmp_path)
    settings = tiny_settings(lake, **{"distributed.message_size": MESSAGE})
    flooders: list[subprocess.Popen] = []
    with Stack(tmp_path / "run", settings, actors=1, shards=SHARDS) as stack:
        wait_until(lambda: stack.value("learner-0", "updates") > 0 and stack.value("actor-0", "sent") > 0, HANG_S,
                   "the stack to train")
        flooders, outs = _start_flooders(tmp_path, stack.port, stack.run_dir.name, N_FLOODERS)
        sampler = MemorySampler(stack.run_dir, [p.pid for p in flooders])
        sampler.start()
        try:
            wait_until(lambda: all(stack.value(f"replay-{k}", "inserts") > 20_000 for k in range(SHARDS)), HANG_S,
                       "the flood to reach the shards")
            flood_start = time.monotonic()  # memory is compared from here on, after start-up
            # the control: unstalled, every sender completes puts (to both shards, in turn)
            start_puts = [puts for puts, _, _ in _live(outs) or [(0, -1, 0.0)] * N_FLOODERS]
            wait_until(lambda: _each_put(outs, CONTROL_PUTS, start_puts), HANG_S, "the senders' puts before the stall")
            shard = psutil.Process(int(stack.status()["replay-0"]["pid"]))
            shard.suspend()  # a stalled shard: it takes nothing, its queue and socket buffers fill
            try:
                report_at = stack.status()["replay-0"]["time"]
                held: list[int] = []
                wait_until(lambda: bool(held.extend(_held(outs, 0, HELD_S) or []) or held), HANG_S,
                           f"every sender held in a put to the stopped shard for {HELD_S:.0f} s")
                assert stack.status()["replay-0"]["time"] == report_at, "shard 0 went on reporting: not stopped"
                resumed_at = time.monotonic()  # the held puts may return only after this
            finally:
                shard.resume()
            # the control after: resumed, the senders go on
            wait_until(lambda: _each_put(outs, CONTROL_PUTS, held), HANG_S, "the senders' puts after the stall")
            queues = max(stack.value(f"replay-{k}", "queue") for k in range(SHARDS))
            for proc in flooders:
                proc.send_signal(signal.SIGTERM)
            for proc in flooders:
                assert proc.wait(timeout=HANG_S) == 0
            flood_end = time.monotonic()
            assert all(p.is_running() for p in processes_of(stack.run_dir))
            code = stack.stop()
        finally:
            sampler.done.set()
            for proc in flooders:
                if proc.poll() is None:
                    proc.kill()
    final = stack.values()
    floods = [json.loads(out.read_text()) for out in outs]
    assert code == 0 and stack.problems() == []

    growth = {}  # process -> (RSS when the flood had started, peak during it, growth), MB
    for pid, samples in sampler.samples.items():
        during = [mb for t, mb in samples if flood_start <= t <= flood_end]
        if len(during) >= 4:
            growth[f"{sampler.names[pid]}:{pid}"] = (during[0], max(during), max(during) - during[0])
    sent = final["actor-0"]["sent"] + sum(f["sent"] for f in floods)
    inserted = sum(final[f"replay-{k}"]["inserts"] for k in range(SHARDS))
    rejected = sum(final[f"replay-{k}"]["rejected"] for k in range(SHARDS))
    missing = sum(final[f"replay-{k}"].get("missing_messages", 0) for k in range(SHARDS))
    refused = sum(final[f"replay-{k}"].get("refused_inserts", 0) for k in range(SHARDS))
    bad_sent = sum(sum(f["bad"]) for f in floods)
    released = [round(f["done_at"][p] - resumed_at, 3) for f, p in zip(floods, held, strict=True)]
    print(f"\nflood: sent {sent:.0f} transitions, inserted {inserted:.0f}, refused at the bound {refused:.0f}, "
          f"bad sent {bad_sent}, rejected {rejected:.0f}, missing messages {missing:.0f}; queue after {queues:.0f}; "
          f"held puts {held} returned {released} s after the resume; longest puts "
          f"{[round(f['longest_put_s'], 1) for f in floods]} s")
    at_start = sum(final[f"replay-{k}"].get("missing_at_start", 0) for k in range(SHARDS))
    print(f"  missing at the start of a sender's stream: {at_start:.0f}")
    lost_at_end = []  # (flooder, shard, messages it numbered after the last one the shard got)
    for k in range(SHARDS):  # what each shard still took while it stopped (its settle), and what it rejected
        log = (stack.run_dir / "logs" / f"replay-{k}.log").read_text()
        print(f"  replay-{k}:", [line.split("stopping: ")[-1] for line in log.splitlines() if "stopping: " in line])
        print(f"  replay-{k} rejects:", [line.split("WARNING ")[-1][:160] for line in log.splitlines()
                                         if "bad input" in line and "not valid msgpack" not in line])
        last = [line.split("(id: seq): ")[-1] for line in log.splitlines() if "(id: seq): " in line]
        seen = dict(tuple(int(x) for x in item.split(": ")) for item in last[-1].split(", ")) if last else {}
        lost_at_end += [(i, k, f["seq"][k] - 1 - seen.get(100 + i, -1)) for i, f in enumerate(floods)
                        if f["seq"][k] - 1 != seen.get(100 + i, -1)]
    print(f"  messages lost at the end of a flooder's stream (flooder, shard, count): {lost_at_end}")
    for name, (first, peak, grew) in sorted(growth.items()):
        print(f"  {name:>22}: RSS {first:7.1f} MB -> peak {peak:7.1f} MB (+{grew:.1f})")
    print("  final:", {name: {k: v for k, v in values.items() if not k.endswith("_per_s")}
                       for name, values in final.items()})

    # backpressure: each sender was held (above) in a put to the stopped shard, and that put returned only
    # once the shard was resumed: the shard's resumption released it, not a closed link or a dropped message
    assert all(f["done_at"][p] >= resumed_at for f, p in zip(floods, held, strict=True)), released
    # memory: no process grew by more than a bounded amount while the flood went on (a queue that is not
    # bounded grows by the flood's megabytes a second)
    assert growth and all(grew < MEMORY_BOUND_MB for _, _, grew in growth.values()), growth
    # nothing dropped silently: every transition sent was inserted or refused and counted, every bad message
    # counted
    assert missing == 0 and at_start == 0 and lost_at_end == []
    assert inserted + refused == sent, (inserted, refused, sent)
    assert refused == 0  # not rate-limited: the senders waited instead (the rate-limited test below refuses)
    assert rejected == bad_sent


# ----------------------------------------------------------------------------------------------------------
# A rate-limited shard under many senders

RATE_LIMITED_SENDERS = 3  # one alone keeps the shard going; two are already enough to deadlock it

SHARD_HOST = r"""
import json, sys, threading, time
sys.path.insert(0, {repo!r})
from common.protocol import wire
from common.runtime import transport
from common.config import TrainConfig, load_config
from common.runtime.service import Rates
from replay.service import ShardServer
from tests.test_fuzz import SHAPE

config = load_config(TrainConfig, overrides={{"replay.shards": 1, "replay.capacity": 20000, "replay.min_fill": 256,
                                              "replay.samples_per_insert": 8.0, "learner.batch_size": 64}})
rates = Rates()
server = ShardServer(config, 0, SHAPE, rates=rates)
session = transport.open_session(listen=[transport.endpoint({port})])
entities = server.serve(session, {run!r})  # as the shard's process serves it

def report():  # from its own thread: drain() does not return while the rate limiter holds a message
    while True:
        with open({out!r} + ".tmp", "w") as f:
            json.dump(dict(rates.totals), f)
        import os
        os.replace({out!r} + ".tmp", {out!r})
        time.sleep(0.2)

threading.Thread(target=report, daemon=True).start()
while True:
    server.drain(timeout=0.05)
"""

SAMPLER = r"""
import sys, time
sys.path.insert(0, {repo!r})
from common.protocol import wire
from common.runtime import transport
session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint({port})])
request = 0
while True:  # the learner's side: sample as fast as the shard allows
    request += 1
    try:
        transport.query_one(session, transport.keys.sample({run!r}, 0),
                            wire.encode(wire.SampleRequest(request, 64, 0.5)), timeout=2.0)
    except (transport.QueryError, TimeoutError):
        time.sleep(0.01)
"""


@pytest.mark.slow
def test_rate_limited_shard_keeps_serving_many_senders(tmp_path):
    port, run, out = transport.free_port(), "flood", tmp_path / "shard.json"
    host = subprocess.Popen([sys.executable, "-c", SHARD_HOST.format(repo=str(REPO), port=port, run=run,
                                                                      out=str(out))], cwd=REPO)
    procs = [host]
    try:
        wait_until(out.exists, HANG_S, "the shard to start")
        procs.append(subprocess.Popen([sys.executable, "-c", SAMPLER.format(repo=str(REPO), port=port, run=run)],
                                      cwd=REPO))
        flooders, _ = _start_flooders(tmp_path, port, run, RATE_LIMITED_SENDERS, shards=1)
        procs += flooders

        def totals() -> dict[str, float]:
            return json.loads(out.read_text())

        wait_until(lambda: totals().get("samples", 0) > 0, HANG_S, "the first samples")
        # the senders reach the inbox's bound: refused and counted ...
        wait_until(lambda: totals().get("refused_inserts", 0) > 0, HANG_S, "the first refusal at the bound")
        before = totals()
        # ... and past it the shard goes on answering the learner's samples and taking inserts (deadlocked,
        # its receive threads blocked in the insert callback, it answered none)
        wait_until(lambda: all(totals().get(k, 0) >= before.get(k, 0) + more
                               for k, more in (("samples", 20), ("inserts", 64))), HANG_S,
                   "samples and inserts after the refusal")
        after = totals()
        print(f"\nrate-limited shard, {RATE_LIMITED_SENDERS} senders, after the first refusal: "
              f"{after['inserts'] - before.get('inserts', 0):.0f} inserts, "
              f"{after['samples'] - before.get('samples', 0):.0f} samples, {after['refused_inserts']:.0f} refused")
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(timeout=10)
