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
HANG_S = 300.0  # every deadline: it only bounds a hang (a loaded machine is slow, not wrong)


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
            and _values(run_dir).get("learner-0", {}).get("updates", 0) > 0, HANG_S, "transitions across the link")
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
        timings["resume_s"] = wait_until(lambda: _inserts(run_dir) > at_restore + 4 * MESSAGE, HANG_S,
                                         "inserts to rise after the link came back", period=0.1)
        version_at_restore = _values(run_dir)["actor-0"].get("weights_version", 0)
        timings["weights_s"] = wait_until(
            lambda: _values(run_dir)["actor-0"].get("weights_version", 0) > version_at_restore, HANG_S,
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
                assert proc.wait(timeout=HANG_S) == 0, proc.args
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


JOIN_PORT = 7481


def _up(ns: str, logs: Path, name: str, *args: str) -> subprocess.Popen:
    """``lakefleet up ...`` inside namespace ``ns``, its output in ``logs/name.log``."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "deploy.cli", "up", *args],
                            cwd=REPO, stdout=(logs / f"{name}.log").open("w"), stderr=subprocess.STDOUT, env=env)


@pytest.mark.slow
def test_a_second_host_joins_a_running_stack_with_one_command(tmp_path):
    """``lakefleet up --listen`` on the learner's host, ``lakefleet up --join`` on another: the joining host
    fetches the run's name and config from the learner, runs only its actor and shard, and shows up in the
    learner host's ``lakefleet status``; a wrong password and an unreachable endpoint fail with one line each
    (the same command with the right file is their positive control); the joined host leaving leaves the run
    going, and stopping the learner's host stops a joined one cleanly."""
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    logs = tmp_path / "logs"
    logs.mkdir()
    lake = tiny_lake(tmp_path)
    settings = [arg for s in tiny_settings(lake) for arg in ("--set", s)]
    secret = {"learner-host": secrets.token_hex(16), "joining-host": secrets.token_hex(16)}
    auth = {}
    for name, lines in (("learner", ["learner-host", "joining-host"]), ("joiner", ["joining-host", "learner-host"]),
                        ("stranger", ["nobody"])):
        path = tmp_path / f"auth-{name}"
        path.write_text("".join(f"{user}:{secret.get(user, 'not-the-password')}\n" for user in lines))
        path.chmod(0o600)
        auth[name] = str(path)
    endpoint = f"tcp/{LEARNER_ADDR}:{JOIN_PORT}"
    run_dir, joined_dir, again_dir = tmp_path / "run", tmp_path / "joined", tmp_path / "joined-again"
    common = ["--rerun", "off"]
    procs: list[subprocess.Popen] = []
    try:
        _build_namespaces()
        learner_host = _up(NS_LEARNER, logs, "learner-host", "--out", str(run_dir), "--listen", endpoint,
                           "--auth-file", auth["learner"], "--actors", "1", "--shards", "1", *common, *settings)
        procs.append(learner_host)
        wait_until(lambda: _values(run_dir).get("learner-0", {}).get("updates", 0) > 0
                   and _values(run_dir).get("replay-0", {}).get("inserts", 0) > 0, HANG_S,
                   "the learner's host to train")

        # one clear line for a wrong password and for an unreachable endpoint (tried side by side)
        failing = {
            "wrong-password": ["--join", endpoint, "--auth-file", auth["stranger"]],
            "unreachable": ["--join", f"tcp/{LEARNER_ADDR}:{JOIN_PORT + 50}", "--auth-file", auth["joiner"]],
        }
        tries = {name: subprocess.Popen(["ip", "netns", "exec", NS_ACTORS, sys.executable, "-m", "deploy.cli", "up",
                                         *args, "--actors", "1", "--out", str(tmp_path / name), *common],
                                        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for name, args in failing.items()}
        outcomes = {name: (proc.wait(timeout=HANG_S), *proc.communicate()) for name, proc in tries.items()}
        for name, want in (("wrong-password", "wrong password"), ("unreachable", "unreachable")):
            code, out, err = outcomes[name]
            lines = [line for line in err.splitlines() if line.strip()]
            assert code == 1 and len(lines) == 1 and want in lines[0] and "Traceback" not in err, (name, out, err)
            assert not (tmp_path / name / "supervisord.conf").exists()  # nothing was started
        assert _values(run_dir).get("learner-0", {}).get("hosts_joined", 0) == 0

        joiner = _up(NS_ACTORS, logs, "joiner", "--join", endpoint, "--auth-file", auth["joiner"], "--actors", "1",
                     "--shards", "1", "--out", str(joined_dir), *common)
        procs.append(joiner)
        # the joined actor (id 1) and shard (id 1): handed out by the learner, running in the other namespace,
        # their transitions stored, and both seen from the learner's host
        try:
            wait_until(lambda: _values(joined_dir).get("actor-1", {}).get("sent", 0) > 0
                       and _values(run_dir).get("replay-1", {}).get("inserts", 0) > 0
                       and _values(run_dir).get("actor-1", {}).get("sent", 0) > 0
                       and _values(run_dir).get("learner-0", {}).get("shards_in_rotation", 0) == 2
                       and _values(run_dir).get("actor-0", {}).get("shards_in_rotation", 0) == 2, HANG_S,
                       "the joined actor and shard to take part")
        except AssertionError as err:  # say which part did not come, and what the joined host's processes said
            keys = ("sent", "inserts", "shards_in_rotation", "updates")
            seen = {where: {name: {k: v[k] for k in keys if k in v} for name, v in _values(d).items()}
                    for where, d in (("learner host", run_dir), ("joined host", joined_dir))}
            tails = {log.name: log.read_text(errors="replace")[-1500:] for log in (joined_dir / "logs").glob("*.log")}
            raise AssertionError(f"{err}; status {seen}; joined host's logs {tails}") from None
        config_here = (run_dir / "config.toml").read_text()
        assert (joined_dir / "config.toml").read_text() == config_here  # fetched, not copied by hand
        assert json.loads((run_dir / "hosts.json").read_text())["hosts"][0]["actors"] == [1]
        # what must not happen is a learner stalled by the new shard: it trains on, sampling both shards (a
        # count, not a rate: both "hosts" share this machine's cores, so the joined processes slow it here)
        updates, samples = (_values(run_dir)["learner-0"]["updates"],
                            _values(run_dir).get("replay-1", {}).get("samples", 0))
        wait_until(lambda: _values(run_dir)["learner-0"]["updates"] > updates + 50
                   and _values(run_dir).get("replay-1", {}).get("samples", 0) > samples, HANG_S,
                   "the learner to train on, sampling the joined shard")
        shown = subprocess.run([sys.executable, "-m", "deploy.cli", "status", str(run_dir)], cwd=REPO,
                               capture_output=True, text=True, timeout=HANG_S, env={**os.environ, "COLUMNS": "250"})
        assert shown.returncode == 0, shown.stderr
        rows = {line.split("│")[1].strip(): line for line in shown.stdout.splitlines() if line.count("│") > 3}
        assert {"learner-0", "replay-0", "actor-0", "replay-1", "actor-1"} <= set(rows), shown.stdout
        assert "this host" in rows["actor-0"] and "this host" not in rows["actor-1"], shown.stdout

        # the joined host leaves: the run goes on, without its shard
        joiner.send_signal(signal.SIGTERM)
        assert joiner.wait(timeout=HANG_S) == 0
        updates = _values(run_dir)["learner-0"]["updates"]
        wait_until(lambda: _values(run_dir)["learner-0"].get("shards_in_rotation") == 1
                   and _values(run_dir)["learner-0"]["updates"] > updates + 50, HANG_S,
                   "the learner to train on after the joined host left")
        assert learner_host.poll() is None

        # a host joins again (new ids), then the learner's host stops the run: the joined host stops too
        again = _up(NS_ACTORS, logs, "joiner-again", "--join", endpoint, "--auth-file", auth["joiner"], "--actors",
                    "1", "--out", str(again_dir), *common)
        procs.append(again)
        wait_until(lambda: _values(again_dir).get("actor-2", {}).get("sent", 0) > 0, HANG_S, "the second join's actor")
        learner_host.send_signal(signal.SIGTERM)
        assert learner_host.wait(timeout=HANG_S) == 0
        assert again.wait(timeout=HANG_S) == 0
    finally:
        _tear_down(procs)
    said = (logs / "joiner-again.log").read_text()
    assert "the learner's host stops the run" in said, said[-2000:]
    problems = [f"{log}: {line}" for d in (run_dir, joined_dir, again_dir) for log in (d / "logs").glob("*.log")
                for line in log.read_text(errors="replace").splitlines() if "Traceback" in line]
    assert problems == []
    final = _values(run_dir)
    assert final["actor-1"]["sent"] > 0 and final["replay-1"]["inserts"] > 0
