"""Crash recovery with real processes: kill -9 each role of a running stack; supervisord restarts it and
training goes on, counters never go backwards, a restarted shard comes back from its snapshot; a resumed run
is proven restored by state (digests of the weights, the generators and every replay array, and the optimizer
step, compared with the checkpoint and snapshot files themselves), not by counters that carry over."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_distributed import fingerprint
from tests.test_fuzz import tiny_lake

REPO = Path(__file__).resolve().parents[1]


def read_status(run_dir: Path) -> dict[str, dict]:
    out = {}
    for path in (run_dir / "status").glob("*.json"):
        try:
            out[path.stem] = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    return out


class Watcher:
    """Samples every process's counters and checks they never go backwards."""

    COUNTERS = {"actor": ("env_steps", "sent", "weights_version"), "replay": ("inserts",),
                "learner": ("updates", "weights_version", "episodes")}

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.last: dict[tuple[str, str], float] = {}
        self.history: list[dict[str, dict]] = []

    def sample(self) -> dict[str, dict]:
        status = read_status(self.run_dir)
        for name, report in status.items():
            role = name.split("-")[0]
            for counter in self.COUNTERS.get(role, ()):
                value = report["values"].get(counter)
                if value is None:
                    continue
                key = (name, counter)
                assert value >= self.last.get(key, -1), f"{name} {counter} went back: {self.last[key]} -> {value}"
                self.last[key] = value
        self.history.append(status)
        return status

    def wait(self, condition, timeout: float = 60.0) -> dict[str, dict]:
        deadline = time.monotonic() + timeout
        while True:
            status = self.sample()
            try:
                if condition(status):
                    return status
            except KeyError:
                pass
            assert time.monotonic() < deadline, f"timed out waiting; last status {json.dumps(status)[:1500]}"
            time.sleep(0.5)


def value(status: dict, name: str, key: str) -> float:
    return status[name]["values"][key]


@pytest.mark.slow
def test_kill_each_role_and_training_goes_on(tmp_path):
    tiny_lake(tmp_path, (10, 9))
    run_dir = tmp_path / "run"
    settings = [f'env.map="{tmp_path / "lake.npy"}"', "env.n_agents=2", "env.distance_budget=20", "lakes=2",
                "replay.min_fill=200", "replay.capacity=200000", "distributed.weights_every=10",
                "distributed.status_period_s=0.5", "distributed.checkpoint_every=20",
                "distributed.shard_snapshot_s=2.0"]
    command = [sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--duration", "150",
               "--network", "compact", "--actors", "1", "--shards", "2"]
    for s in settings:
        command += ["--set", s]
    # its own process group, so the clean-up below can kill the launcher and what it started, and nothing else
    up = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                          start_new_session=True)
    watch = Watcher(run_dir)
    try:
        status = watch.wait(lambda s: value(s, "learner-0", "updates") > 30 and value(s, "replay-0", "size") > 0)
        # 1. an actor dies: it comes back (new pid), fetches the current weights first, keeps stepping
        pid = status["actor-0"]["pid"]
        steps = value(status, "actor-0", "env_steps")
        os.kill(pid, signal.SIGKILL)
        status = watch.wait(lambda s: s["actor-0"]["pid"] != pid and value(s, "actor-0", "env_steps") > steps + 50)
        assert value(status, "actor-0", "weights_version") > 0
        # 2. a shard dies: it restores its snapshot; what it lost is bounded by the snapshot period
        snapshot = run_dir / "replay" / "shard-0.npz"
        since = time.time()
        watch.wait(lambda s: snapshot.exists() and snapshot.stat().st_mtime > since)  # a snapshot made from now
        status = watch.sample()
        pid, size_before = status["replay-0"]["pid"], value(status, "replay-0", "size")
        rate = max(value(status, "replay-0", "inserts_per_s"), 1.0)
        os.kill(pid, signal.SIGKILL)
        status = watch.wait(lambda s: s["replay-0"]["pid"] != pid and value(s, "replay-0", "uptime_s") < 30
                            and value(s, "replay-0", "size") > 0)
        restored = value(status, "replay-0", "size")
        bound = rate * (2.0 + 3 * 0.5) + 64 * 16  # snapshot period + report lag, plus the bounded inbox
        assert size_before - restored <= bound, (size_before, restored, bound)
        # 3. the learner dies: it resumes from its checkpoint while the actors keep going
        status = watch.sample()
        pid, updates = status["learner-0"]["pid"], value(status, "learner-0", "updates")
        clock = value(status, "learner-0", "run_seconds")
        os.kill(pid, signal.SIGKILL)
        status = watch.wait(lambda s: s["learner-0"]["pid"] != pid and value(s, "learner-0", "updates") > updates + 20,
                            timeout=90)
        # its training clock (metrics.csv's wall_seconds, the kept policies' minutes) went on, not from zero
        assert value(status, "learner-0", "run_seconds") > clock > 0
        final = watch.wait(lambda s: value(s, "replay-1", "inserts") > 0)
        assert value(final, "actor-0", "weights_version") > 0
    finally:
        up.send_signal(signal.SIGTERM)
        try:
            up.wait(timeout=90)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)
            raise
    assert up.returncode == 0
    time.sleep(1.0)
    leftovers = subprocess.run(["pgrep", "-f", str(run_dir)], capture_output=True, text=True).stdout.split()
    assert leftovers == []


@pytest.mark.slow
def test_up_resume_continues_a_stopped_run(tmp_path):
    tiny_lake(tmp_path, (9, 9))
    run_dir = tmp_path / "run"
    settings = [f'env.map="{tmp_path / "lake.npy"}"', "env.n_agents=2", "env.distance_budget=15", "lakes=2",
                "replay.min_fill=100", "distributed.weights_every=10", "distributed.status_period_s=0.5"]
    first = [sys.executable, "-m", "deploy.cli", "up", "--out", str(run_dir), "--duration", "18", "--network",
             "compact", "--actors", "1"]
    for s in settings:
        first += ["--set", s]
    assert subprocess.run(first, cwd=REPO, capture_output=True, timeout=120).returncode == 0
    before = read_status(run_dir)
    updates = value(before, "learner-0", "updates")
    sizes = [value(before, f"replay-{k}", "size") for k in range(2)]
    assert updates > 0 and list((run_dir / "checkpoints").glob("*.pt"))
    # the oracles, read from the files before the second run: the newest checkpoint, the shards' snapshots
    newest = max((run_dir / "checkpoints").glob("checkpoint_*.pt"))  # zero-padded names: max is the newest
    saved = torch.load(newest, map_location="cpu", weights_only=True)["learner"]
    snapshots = []
    for k in range(2):
        with np.load(run_dir / "replay" / f"shard-{k}.npz") as data:
            snapshots.append({name: data[name] for name in data.files if data[name].ndim > 0})
    second = [sys.executable, "-m", "deploy.cli", "up", "--resume", str(run_dir), "--duration", "18"]
    assert subprocess.run(second, cwd=REPO, capture_output=True, timeout=120).returncode == 0
    after = read_status(run_dir)
    # restore proven by state, not by counters that carry over: weights, optimizer step, random generators
    resumed = after["learner-0"]["values"]
    assert resumed["resumed_checkpoint"] == int(newest.stem.split("_")[1])
    assert resumed["resumed_updates"] == saved["updates"]
    assert resumed["resumed_weights_digest"] == fingerprint({k: v.numpy() for k, v in saved["online"].items()})
    assert resumed["resumed_target_digest"] == fingerprint({k: v.numpy() for k, v in saved["target"].items()})
    assert resumed["resumed_optimizer_step"] == max(float(s["step"]) for s in saved["optimizer"]["state"].values())
    assert resumed["resumed_rng_digest"] == fingerprint(
        {"torch": saved["torch_rng"].numpy(), "numpy": np.frombuffer(saved["numpy_rng"].encode(), dtype=np.uint8)})
    changed = {k: v.numpy() + (1.0 if i == 0 else 0.0) for i, (k, v) in enumerate(saved["online"].items())}
    assert resumed["resumed_weights_digest"] != fingerprint(changed)  # positive control: the digest can differ
    for k in range(2):  # each shard's contents as loaded equal its snapshot file
        shard = after[f"replay-{k}"]["values"]
        assert shard["restored_size"] == len(snapshots[k]["reward"]) > 0  # one reward per stored item
        assert shard["restored_digest"] == fingerprint(snapshots[k])
    assert value(after, "learner-0", "updates") > updates
    assert value(after, "learner-0", "weights_version") >= value(before, "learner-0", "weights_version")
    for k in range(2):  # replay came back from the shutdown snapshots and grew
        assert value(after, f"replay-{k}", "size") >= sizes[k]
    assert value(after, "learner-0", "episodes") > value(before, "learner-0", "episodes")
