"""Bad input against a running stack, and bad settings at start.

A fuzzer session joins a training run (``lakefleet up``: learner, two shards, one actor) and sends, to every
key a process listens on, random bytes, truncated, bit-flipped and oversized payloads, msgpack with huge
declared sizes, deep nesting and extension types, wrong format versions and kinds, missing and extra fields,
wrong types, dtypes and shapes, NaN/inf and out-of-range values. Each case is first checked against the
decoder (plus the role's own checks) here, so the test knows exactly how many rejects each process must count.
Nothing may crash or restart, every bad message must show in its process's ``rejected`` counter exactly once,
the bad queries must get error replies (not silence), and the valid traffic beside them must go on and balance
(every transition the actor sent is in a shard, no sequence gaps).

The helpers at the top (a tiny lake, ``lakefleet up`` in a subprocess, the status files) are shared with
``test_flood.py``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import psutil
import pytest

from common.protocol import codec as codecs
from common.protocol import wire
from common.protocol.transition import TransitionBatch
from common.runtime import transport
from tests import wire_oracle

REPO = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------------------------------------
# A tiny stack (shared with test_flood.py)

TINY_GRID = (10, 9)  # water inside a one-cell shore: 8 x 7 = 56 water cells
N_AGENTS = 2
SHAPE = wire.BatchShape(56, N_AGENTS, TINY_GRID)


def tiny_lake(directory: Path, shape: tuple[int, int] = TINY_GRID) -> Path:
    """``directory/lake.npy``: water inside a one-cell shore."""
    grid = np.zeros(shape, dtype=np.uint8)
    grid[1:-1, 1:-1] = 1
    path = directory / "lake.npy"
    np.save(path, grid)
    return path


def tiny_settings(lake: Path, **extra: Any) -> list[str]:
    """``--set`` values of a run that trains in seconds on one core (compact network, 2 boats, 2 lakes)."""
    settings: dict[str, Any] = {
        "env.map": f'"{lake}"', "env.n_agents": N_AGENTS, "env.distance_budget": 20, "lakes": 2,
        "network.kind": '"compact"', "learner.device": '"cpu"', "replay.min_fill": 200, "replay.capacity": 20000,
        "distributed.weights_every": 20, "distributed.status_period_s": 0.5,
    }
    settings.update(extra)
    return [f"{key}={value}" for key, value in settings.items()]


def wait_until(condition: Callable[[], bool], timeout: float, what: str, period: float = 0.2) -> float:
    """Poll ``condition`` until it holds; returns the seconds it took, fails the test naming ``what``."""
    started = time.monotonic()
    while not condition():
        if time.monotonic() - started > timeout:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(period)
    return time.monotonic() - started


def processes_of(run_dir: Path) -> list[psutil.Process]:
    """Every process whose command line names ``run_dir`` (supervisord and the roles)."""
    found = []
    for proc in psutil.process_iter(["cmdline"]):
        try:
            if any(str(run_dir) in part for part in proc.info["cmdline"] or []):
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


class Stack:
    """``lakefleet up`` in a subprocess with a known seed port; ``stop()`` (or leaving the ``with``) ends it."""

    def __init__(self, run_dir: Path, settings: list[str], actors: int, shards: int) -> None:
        self.run_dir = run_dir.resolve()
        self.port = transport.free_port()
        command = [sys.executable, "-m", "deploy.cli", "up", "--out", str(self.run_dir), "--actors", str(actors),
                   "--shards", str(shards), "--set", f"distributed.port={self.port}"]
        for setting in settings:
            command += ["--set", setting]
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.output = (self.run_dir.parent / f"{self.run_dir.name}-up.out").open("w")
        self.proc = subprocess.Popen(command, cwd=REPO, stdout=self.output, stderr=subprocess.STDOUT)
        self.code: int | None = None

    def __enter__(self) -> Stack:
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()

    def status(self) -> dict[str, dict[str, Any]]:
        """``name -> {"pid", "time", "values"}`` of each process's latest report."""
        out = {}
        for path in (self.run_dir / "status").glob("*.json"):
            try:
                out[path.stem] = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                continue
        return out

    def values(self) -> dict[str, dict[str, float]]:
        return {name: report["values"] for name, report in self.status().items()}

    def value(self, name: str, key: str) -> float:
        return float(self.values().get(name, {}).get(key, 0.0))

    def stop(self, timeout: float = 90.0) -> int:
        if self.code is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.code = self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.code = -9
            for proc in processes_of(self.run_dir):  # nothing may outlive the launcher; clean up if it did
                try:
                    proc.kill()
                except psutil.NoSuchProcess:
                    pass
            self.output.close()
        return self.code

    def problems(self) -> list[str]:
        """Log lines that say something crashed, failed in a handler or restarted."""
        bad = []
        for log in sorted((self.run_dir / "logs").glob("*.log")):
            for line in log.read_text(errors="replace").splitlines():
                if "Traceback" in line or "handler failed" in line or "not expected" in line:
                    bad.append(f"{log.name}: {line}")
        return bad


# ----------------------------------------------------------------------------------------------------------
# The fuzz cases

WRONG_VALUES: tuple[Any, ...] = (None, True, "x", 1.5, -1, 2**64 - 1, [], {}, b"\x00", math.nan, math.inf)
OTHER_DTYPES = ("<f8", ">f4", ">f2", "|O", "<U4", "bogus", "<i8", "|b1", "<c8", "|u1", "<f2")


def pack(value: Any) -> bytes:
    return msgpack.packb(value, use_bin_type=True)


def byte_cases(valid: bytes, rng: np.random.Generator) -> list[bytes]:
    """Payloads broken below the level of fields: bytes, truncations, flips, msgpack framing."""
    cases = [b"", b"\x00", b"\xc1", b"garbage", valid + b"\x00", valid + valid]
    cases += [rng.bytes(int(n)) for n in rng.integers(1, 4096, 30)]
    cases += [valid[:int(cut)] for cut in np.unique(rng.integers(1, len(valid), 30))]
    for at in rng.integers(0, len(valid), 30):
        flipped = bytearray(valid)
        flipped[at] ^= int(rng.integers(1, 256))
        cases.append(bytes(flipped))
    # huge declared sizes: bin32, str32, array32, map32 of 4 GiB / 4 G entries with (almost) nothing after
    cases += [b"\xc6\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff", b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff",
              b"\xc6\x7f\xff\xff\xff" + b"x" * 64, b"\x81\xa1v\xc6\xff\xff\xff\xf0"]
    cases += [b"\x91" * 5000 + b"\xc0", b"\x81\xa1k" * 3000 + b"\xc0"]  # deep nesting
    cases += [b"\xd4\x01\x00", b"\xc7\x05\x01hello", pack({"v": wire.FORMAT_VERSION, "kind": "x" * 300})]
    cases += [pack(v) for v in ([1, 2], 5, "x", b"x", None, 1.5, True, list(range(100)),
                                {str(i): i for i in range(codecs.MAX_MAP_LEN + 1)})]
    return cases


def _paths(value: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """The key path of every map entry, depth first."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield (*prefix, key)
            yield from _paths(item, (*prefix, key))


def _get(value: dict, path: tuple) -> Any:
    for key in path:
        value = value[key]
    return value


def _with(valid: dict, path: tuple, new: Any = None, *, delete: bool = False) -> bytes:
    copy = msgpack.unpackb(pack(valid), raw=False)
    parent = _get(copy, path[:-1])
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = new
    return pack(copy)


def _is_array(value: Any) -> bool:
    return isinstance(value, dict) and value.keys() == {"dtype", "shape", "data"}


def _array_cases(valid: dict, path: tuple) -> list[bytes]:
    array = _get(valid, path)
    dtype, shape, data = array["dtype"], array["shape"], array["data"]
    itemsize = np.dtype(dtype).itemsize
    n = shape[0] if shape else 1
    variants: list[dict] = [{**array, "dtype": d} for d in OTHER_DTYPES if d != dtype]
    for bad_shape in ([], [1] * (codecs.MAX_NDIM + 1), [*shape, 1], [2**40, *shape[1:]], [2**31, 2**31],
                      [-1, *shape[1:]], [n + 1, *shape[1:]], [1] * (codecs.MAX_LIST_LEN + 1), [1.5], ["1"]):
        variants.append({**array, "shape": bad_shape})
    variants += [{**array, "data": data[:-1]}, {**array, "data": data + b"\x00"}, {**array, "data": b""},
                 {**array, "data": data.decode("latin-1")}]
    if shape:  # a consistent but wrong shape: one more row / column, with the data to match
        wider = [*shape[:-1], shape[-1] + 1]
        variants.append({**array, "shape": wider, "data": bytes(math.prod(wider) * itemsize)})
        longer = [n + 1, *shape[1:]]
        variants.append({**array, "shape": longer, "data": data + bytes(math.prod(shape[1:]) * itemsize)})
    values = np.frombuffer(data, dtype=dtype).copy()
    if values.size:
        poisons = (math.nan, math.inf, -math.inf, -1.0, 0.0, 2.0, 1e30) if values.dtype.kind == "f" else (
            np.iinfo(values.dtype).max, np.iinfo(values.dtype).min, 8, 99)
        for poison in poisons:
            poisoned = values.copy()
            with np.errstate(over="ignore", invalid="ignore"):
                poisoned[0] = poison
            variants.append({**array, "data": poisoned.tobytes()})
    return [_with(valid, path, variant) for variant in variants]


def structure_cases(valid_payload: bytes) -> list[bytes]:
    """Payloads that are msgpack maps but wrong in their fields."""
    valid = msgpack.unpackb(valid_payload, raw=False)
    own = valid["kind"]
    cases = [_with(valid, ("v",), v) for v in (0, 1, 2, wire.FORMAT_VERSION - 1, wire.FORMAT_VERSION + 1, -1, "1",
                                               1.0, None, True, 2**40)]
    cases += [_with(valid, ("kind",), k) for k in (*(k for k in wire.MESSAGE_TYPES if k != own), "", "X", 7, None)]
    cases += [_with(valid, ("crc32",), c) for c in (0, 12345, "x", -1)]
    cases += [pack({**valid, "extra": 1}), pack({**valid, b"extra": 1}), pack({**valid, 7: 1})]
    for path in _paths(valid):
        if path in (("v",), ("kind",)):
            continue
        current = _get(valid, path)
        cases.append(_with(valid, path, delete=True))
        cases += [_with(valid, path, wrong) for wrong in WRONG_VALUES
                  if type(wrong) is not type(current) or wrong != current]
        if isinstance(current, dict) and not _is_array(current):
            cases.append(_with(valid, (*path, "zz_extra"), 1))
            cases.append(_with(valid, (*path, "bad key!"), 1.0))
            cases.append(_with(valid, (*path, b"raw"), 1))  # a bytes key (msgpack's strict_map_key allows it)
        if _is_array(current):
            cases += _array_cases(valid, path)
    return cases


def decoder_rejects(expect: type, payload: bytes) -> bool:
    """Whether ``wire.decode`` refuses ``payload`` (with a ``WireError``; any other exception fails the test)."""
    try:
        wire.decode(payload, expect, shape=SHAPE)
    except wire.WireError:
        return True
    return False


def transitions(n: int, rng: np.random.Generator) -> TransitionBatch:
    cells = np.stack([rng.integers(1, TINY_GRID[0] - 1, (n, N_AGENTS)),
                      rng.integers(1, TINY_GRID[1] - 1, (n, N_AGENTS))], -1).astype(np.int16)
    return TransitionBatch(
        uncertainty=rng.random((n, SHAPE.n_water)).astype(np.float16), cells=cells,
        agent=rng.integers(0, N_AGENTS, n).astype(np.int16), action=rng.integers(0, 8, n).astype(np.uint8),
        reward=rng.normal(size=n).astype(np.float32),
        next_uncertainty=rng.random((n, SHAPE.n_water)).astype(np.float16), next_cells=cells,
        discount=np.full(n, 0.99, dtype=np.float32), safe=rng.integers(0, 256, n).astype(np.uint8),
        next_safe=rng.integers(0, 256, n).astype(np.uint8), demo=rng.integers(0, 2, n).astype(np.uint8))


BATCH_LIMIT = 64  # learner.batch_size of the run: the largest sample a shard serves
GAP_SENDER = 4242  # an actor id of nobody else: its messages 0 and 3 make one gap of two
ALIEN_SIGNATURE = "0123456789abcdef"  # a WeightsVersion for some other network: the actor must refuse it
NEVER_ISSUED = 2**40  # no shard of the test's run issues an id this large (capacity x writes is far below)


def role_rule(target: str, message: dict[str, Any]) -> str | None:
    """What the receiving role refuses beyond the wire's rules, on the oracle's reading of a valid message.

    ``None`` for a message the role takes (it is then not sent by the stack test: a valid insert would be
    stored, a valid sample request served)."""
    if target == "priorities" and len(message["ids"]) and int(message["ids"].max()) >= NEVER_ISSUED:
        return "priorities: an id the shard never issued"
    if target == "sample" and message["batch_size"] > BATCH_LIMIT:
        return "sample_request.batch_size: more than learner.batch_size"
    if target == "weights_version":  # every valid announcement here carries the alien signature
        return "weights_version: another network's signature"
    return None


def base_payloads() -> dict[str, tuple[type, bytes]]:
    """``target -> (kind, a valid payload)``: what each mutation starts from. Targets: ``insert``,
    ``priorities``, ``sample`` (a shard), ``episodes`` and ``join`` (the learner), ``weights_version`` and
    ``flow`` (an actor), ``join_reply`` and ``stop`` (what a joining host reads; judged against the decoder, not
    sent to the stack)."""
    batch = transitions(4, np.random.default_rng(0))
    return {
        "insert": (wire.Transitions, wire.encode(wire.Transitions(99, 0, 0, np.ones(4, np.float32), batch))),
        "insert_u8": (wire.Transitions, wire.encode(wire.Transitions(99, 0, 0, np.ones(4, np.float32), batch),
                                                    uncertainty_codec="u8", checksum=True)),
        "priorities": (wire.PriorityUpdate, wire.encode(wire.PriorityUpdate(np.array([2**60, 2**61]),
                                                                            np.array([0.5, 1.0])))),
        "sample": (wire.SampleRequest, wire.encode(wire.SampleRequest(1, 16, 0.5))),
        "episodes": (wire.EpisodeReport, wire.encode(wire.EpisodeReport(99, 1, 1.0, 10, 0.5, 0.25, 0, 3.0, 2, 40))),
        "flow": (wire.FlowSignal, wire.encode(wire.FlowSignal(0, 1, 3))),
        "stop": (wire.Stop, wire.encode(wire.Stop("launcher"))),
        "weights_version": (wire.WeightsVersion, wire.encode(wire.WeightsVersion(5, "compact", ALIEN_SIGNATURE))),
        "join": (wire.JoinRequest, wire.encode(wire.JoinRequest("fuzz-host", 1, 1))),
        "join_reply": (wire.JoinReply, wire.encode(wire.JoinReply("run-1", np.frombuffer(b"seed = 3\n", np.uint8),
                                                                  4, 1, 5, 2, 1))),
    }


def mutations(seed: int = 0) -> dict[str, tuple[type, list[bytes]]]:
    """``target -> (kind, every mutated payload)``, good and bad alike (the oracle tells which is which)."""
    rng = np.random.default_rng(seed)
    return {target: (expect, byte_cases(payload, rng) + structure_cases(payload))
            for target, (expect, payload) in base_payloads().items()}


def judged(seed: int = 0) -> dict[str, list[tuple[bytes, str | None, str | None]]]:
    """``target -> [(payload, the wire rule it breaks, the role's rule it breaks)]``, from the oracle alone."""
    out: dict[str, list[tuple[bytes, str | None, str | None]]] = {}
    for target, (expect, payloads) in mutations(seed).items():
        rows = []
        for payload in payloads:
            rule, message = wire_oracle.broken_rule(expect.KIND, payload, SHAPE)
            rows.append((payload, rule, None if rule else role_rule(target.removesuffix("_u8"), message)))
        out[target] = rows
    return out


def fuzz_corpus(seed: int = 0) -> dict[str, list[bytes]]:
    """``target -> bad payloads``: every mutation the oracle says its receiver must refuse. Targets as in
    ``base_payloads``, the u8 inserts among the inserts, and ``weights_query`` (the learner's weights/latest
    takes no payload: anything at all is bad)."""
    corpus = {target: [payload for payload, rule, role in rows if rule or role]
              for target, rows in judged(seed).items()}
    corpus["insert"] += corpus.pop("insert_u8")
    for target in ("join_reply", "stop"):  # a joining host's input: the decoder agreement covers it, no role of
        corpus.pop(target)  # the stack reads it
    sample = base_payloads()["sample"][1]
    corpus["weights_query"] = [c for c in byte_cases(sample, np.random.default_rng(seed)) + structure_cases(sample)
                               if c]
    return corpus


def test_the_base_payloads_are_valid_by_both_the_decoder_and_the_oracle():
    for target, (expect, payload) in base_payloads().items():
        wire.decode(payload, expect, shape=SHAPE)
        assert wire_oracle.broken_rule(expect.KIND, payload, SHAPE)[0] is None, target


def test_the_decoder_agrees_with_the_independent_oracle_on_every_mutation():
    """Each mutation is judged by ``tests/wire_oracle.py`` (the format's rules restated from its
    documentation); the decoder must refuse exactly those the oracle names a broken rule for, and accept the
    rest (the mutations that keep a message valid: a flipped bit in a float's mantissa, a beta of 1.5 -> no,
    1 -> yes, ...). Both directions are checked, so a decoder that began to accept a bad value fails here."""
    disagreements, rules, accepted = [], {}, 0
    for target, rows in judged().items():
        expect = base_payloads()[target][0]
        for payload, rule, _ in rows:
            rejected = decoder_rejects(expect, payload)
            if rejected != (rule is not None):
                error = ""
                try:
                    wire.decode(payload, expect, shape=SHAPE)
                except wire.WireError as err:
                    error = str(err)
                disagreements.append((target, rule, error, payload[:60]))
            if rule is None:
                accepted += 1
            else:
                rules[rule] = rules.get(rule, 0) + 1
    assert not disagreements, disagreements[:10]
    assert len(rules) >= 40, sorted(rules)  # the mutations reach many distinct rules
    assert accepted >= 20, accepted  # and some keep the message valid: the decoder's positive controls


def test_the_fuzz_corpus_is_large():
    sizes = {target: len(cases) for target, cases in fuzz_corpus().items()}
    assert all(size >= 100 for size in sizes.values()), sizes
    assert sum(sizes.values()) >= 1500, sizes


def test_oversized_payload_is_refused_before_unpacking():
    with pytest.raises(wire.WireError, match="MAX_MESSAGE_BYTES"):
        wire.decode(b"\x00" * (codecs.MAX_MESSAGE_BYTES + 1), wire.Transitions, shape=SHAPE)


# ----------------------------------------------------------------------------------------------------------
# The stack under fuzz


@pytest.mark.slow
def test_stack_counts_every_bad_message_and_keeps_training(tmp_path):
    corpus = fuzz_corpus()
    oversized = b"\x00" * (codecs.MAX_MESSAGE_BYTES + 1)  # past wire's limit, within zenoh's (which is 4 KiB more)
    lake = tiny_lake(tmp_path)
    with Stack(tmp_path / "run", tiny_settings(lake), actors=1, shards=2) as stack:
        wait_until(lambda: stack.value("learner-0", "updates") > 0 and stack.value("actor-0", "weights_version") > 0
                   and all(stack.value(f"replay-{k}", "inserts") > 0 for k in (0, 1)), 120, "the stack to train")
        before = stack.values()
        pids = {name: report["pid"] for name, report in stack.status().items()}
        assert all(v.get("rejected", 0) == 0 for v in before.values()), before
        run = stack.run_dir.name
        session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(stack.port)])
        started = time.monotonic()
        replies = {"error": 0, "other": 0}
        try:
            puts = [(transport.keys.insert(run, k), corpus["insert"] + ([oversized] if k == 0 else []))
                    for k in (0, 1)]
            puts += [(transport.keys.priorities(run, k), corpus["priorities"]) for k in (0, 1)]
            puts += [(transport.keys.episodes(run, 99), corpus["episodes"]),
                     (transport.keys.weights_version(run), corpus["weights_version"]),
                     (transport.keys.flow(run, 0), corpus["flow"])]
            for key, payloads in puts:
                publisher = transport.declare_data_publisher(session, key)
                assert transport.wait_matched(publisher, 20), key
                for payload in payloads:
                    publisher.put(payload)
                publisher.undeclare()
            queries = [(transport.keys.sample(run, k), corpus["sample"]) for k in (0, 1)]
            queries += [(transport.keys.weights_latest(run), corpus["weights_query"]),
                        (transport.keys.join(run), corpus["join"])]
            for key, payloads in queries:
                for payload in payloads:
                    try:
                        transport.query_one(session, key, payload, timeout=10)
                        replies["other"] += 1
                    except transport.QueryError:
                        replies["error"] += 1
                    except TimeoutError:
                        replies["other"] += 1
            sent_s = time.monotonic() - started
        finally:
            session.close()
        shard_cases = len(corpus["insert"]) + len(corpus["priorities"]) + len(corpus["sample"])
        expected = {"replay-0": shard_cases + 1, "replay-1": shard_cases,
                    "learner-0": len(corpus["episodes"]) + len(corpus["weights_query"]) + len(corpus["join"]),
                    "actor-0": len(corpus["weights_version"]) + len(corpus["flow"])}

        def counted() -> dict[str, float]:
            return {name: stack.value(name, "rejected") for name in expected}

        wait_until(lambda: all(counted()[n] >= expected[n] for n in expected), 60, f"the rejects {expected}")
        reported = {name: stack.status()[name]["time"] for name in expected}
        wait_until(lambda: all(stack.status()[n]["time"] > reported[n] + 1.0 for n in expected), 30,
                   "two more reports of each process")  # ... in which nothing may be counted twice
        during = stack.values()
        assert counted() == expected
        assert replies == {"error": len(corpus["sample"]) * 2 + len(corpus["weights_query"]) + len(corpus["join"]),
                           "other": 0}
        # the training traffic went on while the fuzzer ran, and no valid message was lost
        for name, key in (("actor-0", "sent"), ("replay-0", "inserts"), ("replay-1", "inserts"),
                          ("learner-0", "updates"), ("actor-0", "weights_version")):
            assert during[name].get(key, 0) > before[name].get(key, 0), (name, key)
        assert {name: report["pid"] for name, report in stack.status().items()} == pids  # nothing restarted
        # a real gap: a sender whose messages 1 and 2 never arrive; shard 0 counts them, `lakefleet status`
        # shows them (the positive control of the zero-gap check below)
        session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(stack.port)])
        try:
            publisher = transport.declare_data_publisher(session, transport.keys.insert(run, 0))
            assert transport.wait_matched(publisher, 20)
            rng = np.random.default_rng(7)
            for seq in (0, 3):
                publisher.put(wire.encode(wire.Transitions(GAP_SENDER, seq, 0, np.ones(4, np.float32),
                                                           transitions(4, rng))))
            publisher.undeclare()
        finally:
            transport.close_session(session)
        wait_until(lambda: stack.value("replay-0", "missing_messages") == 2, 30, "the gap to be counted")
        shown = subprocess.run([sys.executable, "-m", "deploy.cli", "status", str(stack.run_dir)], cwd=REPO,
                               capture_output=True, text=True, timeout=60, env={**os.environ, "COLUMNS": "250"})
        row = next(line for line in shown.stdout.splitlines() if "replay-0" in line)
        assert [cell.strip() for cell in row.split("│") if cell.strip()][-1] == "2", row  # the missing msgs column
        code = stack.stop()
    final = stack.values()
    total = sum(len(c) for c in corpus.values()) + len(corpus["insert"]) + len(corpus["priorities"]) \
        + len(corpus["sample"]) + 1
    print(f"fuzz: {total} bad messages ({ {t: len(c) for t, c in corpus.items()} }, the shard targets twice, "
          f"+1 oversized) sent in {sent_s:.1f} s; rejects {expected}")
    assert code == 0
    assert stack.problems() == []
    inserted = final["replay-0"]["inserts"] + final["replay-1"]["inserts"]
    refused = {name: final[name].get("refused_inserts", 0) for name in ("replay-0", "replay-1")}
    assert inserted == final["actor-0"]["sent"] + 8, (inserted, final["actor-0"]["sent"], refused)  # + the gap's
    assert final["replay-0"].get("seq_gaps", 0) == 1 and final["replay-1"].get("seq_gaps", 0) == 0


# ----------------------------------------------------------------------------------------------------------
# Bad settings stop a process at start, naming the field


BAD_CONFIGS = [
    ("[learner]\nlr = -1\n", "learner.lr"),
    ("[replay]\ncapacty = 5\n", "replay.capacty"),
    ("lakes = \"four\"\n", "lakes"),
    ("[env]\nn_agents = 0\n", "env.n_agents"),
    ("[distributed]\nport = 70000\n", "distributed.port"),
    ("[replay\nalpha = 0.5\n", "config file"),
]


def test_bad_settings_stop_up_train_and_a_role_at_start_naming_the_field(tmp_path):
    """``lakefleet up --config bad.toml``, ``train --local --set ...`` and a role process: each exits non-zero
    before starting anything, with the field in stderr and no traceback (run side by side: each is mostly
    interpreter start-up)."""
    runs: list[tuple[str, list[str], Path | None]] = []
    for i, (toml, field) in enumerate(BAD_CONFIGS):
        bad = tmp_path / f"bad{i}.toml"
        bad.write_text(toml)
        out = tmp_path / f"run{i}"
        runs.append((field, ["up", "--config", str(bad), "--network", "compact", "--out", str(out),
                             "--duration", "1"], out))
    runs.append(("learner.lr", ["train", "--local", "--set", "learner.lr=-1", "--out", str(tmp_path / "local")],
                 tmp_path / "local"))
    runs.append(("replay.alpha", ["replay", "--run-dir", str(tmp_path), "--shard", "0", "--set", "replay.alpha=2"],
                 None))
    procs = [subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _, args, _ in runs]
    for (field, args, out), proc in zip(runs, procs, strict=True):
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode != 0, args
        assert field in stderr and "Traceback" not in stderr, (args, stderr)
        assert out is None or not out.exists(), args  # refused before anything started
