"""Several hosts, for real: the learner and the shards in one network namespace, the actor in another, joined
only by a veth pair (10.213.0.1/24 <-> 10.213.0.2/24, addresses that exist inside the two namespaces only) and
one authenticated Zenoh TCP endpoint, as deploy/README.md lays it out for real hosts.

While the run trains the link is cut (the actor side of the veth goes down) for a few seconds, then restored:
the run must go on with no crash (the same processes before and after), inserts must rise again, and in the
end the counters must balance. What was in flight at the cut: messages the actor handed to zenoh that had not
reached a shard. A cut shorter than zenoh's lease (10 s) keeps the session and TCP retransmits them, so the
balance is exact (actor ``sent`` = shard ``inserts``, no missing sequence numbers). Were a link to die with
messages on it, the shard would count them as ``missing_messages`` (a gap in the actor's sequence) and the
difference would be those messages, which is what the final check allows and nothing more.

Needs root and ``ip`` (iproute2); skipped with the reason otherwise. Everything is torn down in a finally.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.config import TrainConfig, dump_toml, load_config, parse_overrides
from tests.test_fuzz import REPO, tiny_lake, tiny_settings, wait_until

SUFFIX = f"{os.getpid() % 100000}"
NS_LEARNER, NS_ACTORS = f"lf-learner-{SUFFIX}", f"lf-actors-{SUFFIX}"
VETH_LEARNER, VETH_ACTORS = f"lfl{SUFFIX}", f"lfa{SUFFIX}"  # interface names: at most 15 characters
LEARNER_ADDR, ACTORS_ADDR = "10.213.0.1", "10.213.0.2"
SEED_PORT = 7461
SHARDS = 2
CUT_S = 4.0
MESSAGE = 64  # distributed.message_size (the default)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def _netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2's `ip` is not installed"
    probe = f"lf-probe-{SUFFIX}"
    result = _ip("netns", "add", probe, check=False)
    if result.returncode != 0:
        return f"`ip netns add` does not work here (root needed): {result.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


def _build_namespaces() -> None:
    _ip("netns", "add", NS_LEARNER)
    _ip("netns", "add", NS_ACTORS)
    _ip("link", "add", VETH_LEARNER, "netns", NS_LEARNER, "type", "veth", "peer", "name", VETH_ACTORS,
        "netns", NS_ACTORS)
    for ns, dev, addr in ((NS_LEARNER, VETH_LEARNER, LEARNER_ADDR), (NS_ACTORS, VETH_ACTORS, ACTORS_ADDR)):
        _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
        _ip("-n", ns, "link", "set", dev, "up")
        _ip("-n", ns, "link", "set", "lo", "up")


def _tear_down(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    for ns in (NS_LEARNER, NS_ACTORS):
        pids = _ip("netns", "pids", ns, check=False).stdout.split()
        for pid in pids:  # anything still inside a namespace of ours
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _ip("netns", "del", ns, check=False)  # deleting a namespace removes its end of the veth pair


class Host:
    """Starts role processes inside one namespace: ``lakefleet <role> ... --allow-remote --auth-file``."""

    def __init__(self, ns: str, run_dir: Path, auth: Path, logs: Path) -> None:
        self.ns, self.run_dir, self.auth, self.logs = ns, run_dir, auth, logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, role: str, *args: str) -> subprocess.Popen:
        command = ["ip", "netns", "exec", self.ns, sys.executable, "-m", "deploy.cli", role, "--run-dir",
                   str(self.run_dir), *args, "--allow-remote", "--auth-file", str(self.auth)]
        log = (self.logs / f"{name}.log").open("w")
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        self.procs[name] = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        return self.procs[name]


def _values(run_dir: Path) -> dict[str, dict[str, float]]:
    out = {}
    for path in (run_dir / "status").glob("*.json"):
        try:
            out[path.stem] = json.loads(path.read_text())["values"]
        except (OSError, json.JSONDecodeError, KeyError):
            continue
    return out


def _inserts(run_dir: Path) -> float:
    values = _values(run_dir)
    return sum(values.get(f"replay-{k}", {}).get("inserts", 0.0) for k in range(SHARDS))


@pytest.mark.slow
def test_learner_and_actor_hosts_over_an_authenticated_link_survive_a_cut(tmp_path):
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    run_dir, logs = tmp_path / "run", tmp_path / "logs"
    run_dir.mkdir()
    logs.mkdir()
    lake = tiny_lake(tmp_path)
    config = load_config(TrainConfig, overrides=parse_overrides(
        tiny_settings(lake, **{"replay.shards": SHARDS, "distributed.actors": 1})))
    (run_dir / "config.toml").write_text(dump_toml(config))  # each host reads the run's config.toml
    secret = {"learner-host": secrets.token_hex(16), "actor-host": secrets.token_hex(16)}
    auth = {}
    for host, first in (("learner", "learner-host"), ("actors", "actor-host")):
        path = tmp_path / f"auth-{host}"  # each host's copy lists itself first
        path.write_text("".join(f"{user}:{secret[user]}\n" for user in sorted(secret, key=lambda u: u != first)))
        path.chmod(0o600)
        auth[host] = path
    seed = f"tcp/{LEARNER_ADDR}:{SEED_PORT}"
    shard_endpoints = [f"tcp/{LEARNER_ADDR}:{SEED_PORT + 1 + k}" for k in range(SHARDS)]
    learner_host = Host(NS_LEARNER, run_dir, auth["learner"], logs)
    actor_host = Host(NS_ACTORS, run_dir, auth["actors"], logs)
    procs: list[subprocess.Popen] = []
    timings: dict[str, float] = {}
    try:
        _build_namespaces()
        started = time.monotonic()
        procs.append(learner_host.start("learner", "learner", "--listen", seed))
        for k in range(SHARDS):
            procs.append(learner_host.start(f"replay-{k}", "replay", "--shard", str(k), "--listen",
                                            shard_endpoints[k], "--connect", seed))
        # the actor dials the seed and every shard itself: zenoh re-dials listed endpoints after a link dies,
        # not the peers it learnt of by gossip
        connects = [arg for e in [seed, *shard_endpoints] for arg in ("--connect", e)]
        procs.append(actor_host.start("actor-0", "actor", "--id", "0", "--actors", "1", "--listen",
                                      f"tcp/{ACTORS_ADDR}:0", *connects))
        timings["start_s"] = wait_until(
            lambda: all(_values(run_dir).get(f"replay-{k}", {}).get("inserts", 0) > 0 for k in range(SHARDS))
            and _values(run_dir).get("learner-0", {}).get("updates", 0) > 0, 120, "transitions across the link")
        for proc in procs:
            cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode(errors="replace")
            assert not any(s in cmdline for s in secret.values())  # the passwords stay in the files
        pids = {name: proc.pid for name, proc in {**learner_host.procs, **actor_host.procs}.items()}

        time.sleep(2.0)
        before_cut = _values(run_dir)
        _ip("-n", NS_ACTORS, "link", "set", VETH_ACTORS, "down")
        cut_at = time.monotonic()
        time.sleep(1.5)  # what was on the wire lands first
        stalled_from = _inserts(run_dir)
        time.sleep(max(0.0, CUT_S - (time.monotonic() - cut_at)))
        during_cut = _inserts(run_dir) - stalled_from
        _ip("-n", NS_ACTORS, "link", "set", VETH_ACTORS, "up")
        restored_at = time.monotonic()
        at_restore = _inserts(run_dir)
        timings["cut_s"] = restored_at - cut_at
        timings["resume_s"] = wait_until(lambda: _inserts(run_dir) > at_restore + 4 * MESSAGE, 60,
                                         "inserts to rise after the link came back", period=0.1)
        version_at_restore = _values(run_dir)["actor-0"].get("weights_version", 0)
        timings["weights_s"] = wait_until(
            lambda: _values(run_dir)["actor-0"].get("weights_version", 0) > version_at_restore, 60,
            "the actor to load newer weights after the cut", period=0.1)
        time.sleep(2.0)
        assert all(proc.poll() is None for proc in procs), [p.args[-1] for p in procs if p.poll() is not None]
        assert {name: proc.pid for name, proc in {**learner_host.procs, **actor_host.procs}.items()} == pids

        # stop in the launcher's order: the actor (it flushes what it holds), the shards (they drain), the learner
        for group in (["actor-0"], [f"replay-{k}" for k in range(SHARDS)], ["learner"]):
            running = [{**learner_host.procs, **actor_host.procs}[name] for name in group]
            for proc in running:
                proc.send_signal(signal.SIGTERM)
            for proc in running:
                assert proc.wait(timeout=60) == 0, proc.args
        timings["total_s"] = time.monotonic() - started
    finally:
        _tear_down(procs)
    final = _values(run_dir)
    sent = final["actor-0"]["sent"]
    inserted = sum(final[f"replay-{k}"]["inserts"] for k in range(SHARDS))
    missing = sum(final[f"replay-{k}"].get("missing_messages", 0) for k in range(SHARDS))
    per_step = config.lakes * config.env.n_agents  # a message holds message_size .. message_size + this
    print(f"\nhosts: {timings}; inserts during the cut {during_cut:.0f} (before it {_sum(before_cut):.0f}); "
          f"actor sent {sent:.0f}, shards inserted {inserted:.0f}, missing messages {missing:.0f}")
    problems = [line for log in logs.glob("*.log") for line in log.read_text(errors="replace").splitlines()
                if "Traceback" in line or "handler failed" in line]
    assert problems == []
    assert during_cut == 0  # the cut was real: nothing crossed it
    # nothing lost silently: whatever was not inserted was counted missing by a shard, within what it can hold
    assert 0 <= sent - inserted <= missing * (MESSAGE + per_step)
    assert (sent == inserted) == (missing == 0)


def _sum(values: dict[str, dict[str, float]]) -> float:
    return sum(values.get(f"replay-{k}", {}).get("inserts", 0.0) for k in range(SHARDS))
