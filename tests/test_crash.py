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
from tests.test_resume import read_status

REPO = Path(__file__).resolve().parents[1]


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
                "distributed.status_period_s=0.5", "distributed.checkpoint_every_updates=20",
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
    """``up --resume`` trains on from the state the first run stopped with: the learner's first update starts
    from the newest checkpoint's networks, Adam moments and generators (digests the learner takes of the state
    that update uses, against digests computed here from the file), each shard serves its snapshot's contents
    (as loaded, and still the oldest part of what it holds when the second run stops)."""
    from tests.test_resume import Up, checkpoint_digests, reported_digests, wait_for

    tiny_lake(tmp_path, (9, 9))
    run_dir = tmp_path / "run"
    settings = [f'env.map="{tmp_path / "lake.npy"}"', "env.n_agents=2", "env.distance_budget=15", "lakes=2",
                "replay.min_fill=100", "replay.capacity=200000", "distributed.weights_every=10",
                "distributed.checkpoint_every_updates=10", "distributed.status_period_s=0.5"]
    sets = [arg for s in settings for arg in ("--set", s)]
    checkpoints = run_dir / "checkpoints"

    def newest() -> Path | None:
        found = sorted(checkpoints.glob("checkpoint_*.pt"))  # zero-padded names: the last is the newest
        return found[-1] if found else None

    # the first run: stopped (as Ctrl-C does) once it checkpointed 20 updates and both shards hold data
    first = Up("--out", str(run_dir), "--network", "compact", "--actors", "1", *sets, log=tmp_path / "first.out")
    try:
        wait_for(lambda: newest() is not None and int(newest().stem.split("_")[1]) >= 20
                 and all(value(read_status(run_dir), f"replay-{k}", "size") > 0 for k in range(2)),
                 "the first run to checkpoint 20 updates", first.alive)
    finally:
        assert first.stop() == 0
    before = read_status(run_dir)
    # the oracles, read from the files before the second run: the newest checkpoint, the shards' snapshots
    saved_path = newest()
    saved = torch.load(saved_path, map_location="cpu", weights_only=True)["learner"]
    assert saved["updates"] == value(before, "learner-0", "updates") >= 20  # the shutdown checkpoint
    expected = checkpoint_digests(saved)
    snapshots = []
    for k in range(2):
        with np.load(run_dir / "replay" / f"shard-{k}.npz") as data:
            snapshots.append({name: data[name] for name in data.files if data[name].ndim > 0})
    # positive control: the first run's own first update started elsewhere (a fresh learner), so a second run
    # that trained fresh weights would not match
    assert reported_digests(before["learner-0"]["values"])["online"] != expected["online"]

    second = Up("--resume", str(run_dir), log=tmp_path / "second.out")
    try:
        def trained_on() -> bool:
            status = read_status(run_dir)
            fresh = all(status[n]["pid"] != before[n]["pid"] for n in ("learner-0", "replay-0", "replay-1"))
            return fresh and "first_update_online_digest" in status["learner-0"]["values"] \
                and value(status, "learner-0", "updates") >= saved["updates"] + 10 \
                and value(status, "learner-0", "episodes") > value(before, "learner-0", "episodes") \
                and all("restored_digest" in status[f"replay-{k}"]["values"]
                        and value(status, f"replay-{k}", "size") > len(snapshots[k]["reward"]) for k in range(2))

        wait_for(trained_on, "the resumed run to train 10 updates and take new transitions", second.alive)
    finally:
        assert second.stop() == 0
    after = read_status(run_dir)
    resumed = after["learner-0"]["values"]
    # restore proven on the state the learner trained on: its first update started from the checkpoint's
    assert resumed["resumed_checkpoint"] == int(saved_path.stem.split("_")[1])
    assert resumed["first_update_from"] == saved["updates"]
    assert set(expected) == {"online", "target", "averaged", "optimizer", "rng"}
    assert reported_digests(resumed) == expected
    changed = {k: v.numpy() + (1.0 if i == 0 else 0.0) for i, (k, v) in enumerate(saved["online"].items())}
    assert expected["online"] != fingerprint(changed)  # positive control: the digest can differ
    for k in range(2):
        shard = after[f"replay-{k}"]["values"]
        # each shard's contents as loaded equal its snapshot file
        assert shard["restored_size"] == len(snapshots[k]["reward"]) > 0  # one reward per stored item
        assert shard["restored_digest"] == fingerprint(snapshots[k])
        # and they are what it went on serving: the oldest items of the store it snapshotted when stopped
        # (nothing was evicted: the store is far from full), all but their priorities, which the learner moved
        with np.load(run_dir / "replay" / f"shard-{k}.npz") as data:
            final = {name: data[name] for name in data.files}
        assert int(final["size"]) < int(final["capacity"]) and int(final["rows_written"]) <= int(final["row_capacity"])
        assert int(final["size"]) > len(snapshots[k]["reward"])  # it took more in the second run
        for name, old in snapshots[k].items():
            if name not in ("writes", "priorities_alpha"):
                np.testing.assert_array_equal(final[name][:len(old)], old, err_msg=f"shard {k}: {name}")
    assert value(after, "learner-0", "weights_version") >= value(before, "learner-0", "weights_version")
    assert value(after, "learner-0", "episodes") > value(before, "learner-0", "episodes")
