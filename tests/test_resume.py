"""The learner's checkpoints at the level of its process: what it trains on after a start is what it restored.

A learner process (``lakefleet learner``) is fed by a real replay shard process whose snapshot the test wrote
(no actors), over Zenoh on 127.0.0.1. Its status reports digests of the state its first update starts from,
taken on the learner that makes that update (``first_update_<name>_digest``: the online, target and averaged
weights, Adam's moments, the random generators); the test computes the same digests from the checkpoint file
itself (``torch.load(weights_only=True)``, ``fingerprint``), or from a freshly built learner.

- Every checkpoint damaged (empty, truncated, one that reads but lacks a key, so a load stops half way): the
  learner starts from scratch (a fresh learner's state, not the half-loaded one), says so in its log, counts
  the skipped files; the positive control, the same damaged files above an older good one, resumes from that.
- A checkpoint write that fails (a full disk: a file-size limit below a checkpoint's size) is counted, once per
  failed write, leaves no file behind, and training goes on; once the limit is lifted the next write works.

The helpers (``checkpoint_digests``, ``Up``, ``read_status``) are shared with ``test_crash.py``'s resume test.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.config import TrainConfig, dump_toml, load_config
from common.runtime import transport
from tests.test_distributed import GRID, N_AGENTS, fingerprint, transitions
from tests.test_fuzz import tiny_lake

REPO = Path(__file__).resolve().parents[1]
HANG_S = 300.0  # bounds a hang only; a loaded 2-core machine needs a minute to import torch at times


def checkpoint_digests(state: dict[str, Any]) -> dict[str, float]:
    """The ``first_update_<name>_digest`` values a learner holding ``state`` reports (a checkpoint file's
    ``"learner"`` entry as read here, or a ``DQNLearner.state_dict()``), computed with this suite's own
    ``fingerprint``: each network by parameter name, Adam's state as ``<index>.<exp_avg|exp_avg_sq|step>``,
    the generators as the torch state's bytes and the numpy state's JSON text."""
    out = {name: fingerprint({k: v.cpu().numpy() for k, v in state[name].items()})
           for name in ("online", "target", "averaged") if name in state}
    out["optimizer"] = fingerprint({f"{index}.{key}": value.cpu().numpy()
                                    for index, entry in state["optimizer"]["state"].items()
                                    for key, value in entry.items()})
    out["rng"] = fingerprint({"torch": state["torch_rng"].numpy(),
                              "numpy": np.frombuffer(state["numpy_rng"].encode(), dtype=np.uint8)})
    return out


def reported_digests(values: dict[str, float]) -> dict[str, float]:
    """The ``first_update_<name>_digest`` values of a learner's status, by name."""
    prefix, suffix = "first_update_", "_digest"
    return {k[len(prefix):-len(suffix)]: v for k, v in values.items() if k.startswith(prefix) and k.endswith(suffix)}


def read_status(run_dir: Path) -> dict[str, dict]:
    """``name -> {"pid", "time", "values", ...}`` of each process's latest report."""
    out = {}
    for path in (run_dir / "status").glob("*.json"):
        try:
            out[path.stem] = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    return out


def wait_for(condition: Callable[[], Any], what: str, alive: Callable[[], str | None] = lambda: None,
             timeout: float = HANG_S) -> Any:
    """Poll ``condition`` until it returns something true (returned); fails naming ``what`` when the deadline
    (a bound for a hang) passes or ``alive()`` says a process it needs ended."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            result = condition()
        except KeyError:
            result = None
        if result:
            return result
        dead = alive()
        assert dead is None, f"waiting for {what}: {dead}"
        assert time.monotonic() < deadline, f"timed out after {timeout:.0f} s waiting for {what}"
        time.sleep(0.2)


class Up:
    """``lakefleet up ARGS`` in its own process group (so a clean-up kills only what it started); ``stop()``
    sends SIGTERM, as Ctrl-C does, and returns the exit status."""

    def __init__(self, *args: str, log: Path) -> None:
        self.log = log.open("w")
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", *args], cwd=REPO, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def alive(self) -> str | None:
        return None if self.proc.poll() is None else f"lakefleet up exited with {self.proc.returncode}"

    def stop(self, timeout: float = HANG_S) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            raise
        finally:
            self.log.close()


# ----------------------------------------------------------------------------------------------------------
# A learner fed by one shard, no actors


def fed_run(tmp_path: Path, name: str, **overrides: Any) -> tuple[Path, TrainConfig]:
    """A run directory whose learner trains without actors: its config.toml (a tiny 8 x 7 lake, 2 boats, the
    compact network, one shard) and shard 0's snapshot holding 256 transitions."""
    from common.lake.env import lake_geometry
    from common.protocol import wire
    from replay.service import ShardServer, snapshot_path

    lake = tiny_lake(tmp_path, GRID)
    config = load_config(TrainConfig, overrides={
        "env.map": str(lake), "env.n_agents": N_AGENTS, "network.kind": "compact", "learner.device": "cpu",
        "replay.shards": 1, "replay.capacity": 1000, "replay.min_fill": 1, "replay.rows_per_transition": 2.0,
        "distributed.status_period_s": 0.5, "distributed.weights_every": 10, **overrides})
    run_dir = tmp_path / name
    run_dir.mkdir()
    (run_dir / "config.toml").write_text(dump_toml(config))
    shard = ShardServer(config, 0, wire.BatchShape.of(lake_geometry(config.env), N_AGENTS), seed=0)
    shard.store.insert(transitions(256, np.random.default_rng(0)), np.ones(256))
    assert shard.snapshot(snapshot_path(run_dir, 0))
    return run_dir, config


class FedLearner:
    """``lakefleet learner`` and ``lakefleet replay --shard 0`` on ``run_dir``, linked over 127.0.0.1;
    ``preexec`` runs in the learner's child before it starts (a file-size limit)."""

    def __init__(self, run_dir: Path, preexec: Callable[[], None] | None = None) -> None:
        self.run_dir = run_dir
        learner_at, shard_at = (transport.endpoint(transport.free_port()) for _ in range(2))
        base = [sys.executable, "-m", "deploy.cli"]
        self.logs = {name: (run_dir / f"{name}.out").open("w") for name in ("learner", "replay")}
        self.learner = subprocess.Popen([*base, "learner", "--run-dir", str(run_dir), "--listen", learner_at,
                                         "--rerun", "off"], cwd=REPO, stdout=self.logs["learner"],
                                        stderr=subprocess.STDOUT, preexec_fn=preexec)
        self.shard = subprocess.Popen([*base, "replay", "--run-dir", str(run_dir), "--shard", "0", "--listen",
                                       shard_at, "--connect", learner_at], cwd=REPO, stdout=self.logs["replay"],
                                      stderr=subprocess.STDOUT)

    def alive(self) -> str | None:
        for name, proc in (("learner", self.learner), ("replay", self.shard)):
            if proc.poll() is not None:
                return f"the {name} exited with {proc.returncode}: ...{self.log(name)[-2000:]}"
        return None

    def log(self, name: str = "learner") -> str:
        if not self.logs[name].closed:
            self.logs[name].flush()
        return (self.run_dir / f"{name}.out").read_text(errors="replace")

    def values(self) -> dict[str, float]:
        return read_status(self.run_dir)["learner-0"]["values"]

    def wait(self, condition: Callable[[dict[str, float]], Any], what: str) -> dict[str, float]:
        return wait_for(lambda: (lambda v: v if condition(v) else None)(self.values()), what, self.alive)

    def stop(self) -> dict[str, int]:
        """SIGTERM both (the learner first: its last updates' priorities reach a serving shard) and wait."""
        codes = {}
        for name, proc in (("learner", self.learner), ("replay", self.shard)):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                codes[name] = proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = proc.wait()
        for f in self.logs.values():
            f.close()
        return codes  # (a second call finds both ended)

    def __enter__(self) -> FedLearner:
        return self

    def __exit__(self, *_: Any) -> None:
        self.stop()


def trained(config: TrainConfig, updates: int, seed: int):
    """A learner of the run's shape after ``updates`` updates on random transitions (its own weights and Adam
    moments, none of a fresh learner's)."""
    from common.lake.env import lake_geometry
    from learner.update import DQNLearner

    geometry = lake_geometry(config.env)
    learner = DQNLearner(config.network, config.learner, geometry.obs_shape, seed=config.seed)
    rng = np.random.default_rng(seed)
    for _ in range(updates):
        batch = transitions(config.learner.batch_size, rng)
        learner.update_from_batch(geometry, batch, np.ones(config.learner.batch_size, dtype=np.float32))
    return learner


def test_a_learner_whose_checkpoints_are_all_damaged_starts_fresh_and_says_so(tmp_path):
    from common.lake.env import lake_geometry
    from learner.checkpoint import checkpoint_path, save_checkpoint
    from learner.update import DQNLearner

    damaged_dir, config = fed_run(tmp_path, "damaged")
    control_dir, _ = fed_run(tmp_path, "control")
    good, half = trained(config, 3, seed=1), trained(config, 5, seed=2)
    for run_dir in (damaged_dir, control_dir):
        folder = run_dir / "checkpoints"
        # one that reads and fits but lacks "updates": its load stops after the networks and Adam were loaded
        whole = save_checkpoint(checkpoint_path(folder, 40), half, {"episodes": 0})
        contents = torch.load(whole, map_location="cpu", weights_only=True)
        del contents["learner"]["updates"]
        torch.save(contents, whole)
        save_checkpoint(checkpoint_path(folder, 50), half, {"episodes": 0})
        data = checkpoint_path(folder, 50).read_bytes()
        checkpoint_path(folder, 50).write_bytes(data[:len(data) // 2])  # cut by a kill mid-write
        checkpoint_path(folder, 60).write_bytes(b"")  # killed before its first byte
    save_checkpoint(checkpoint_path(control_dir / "checkpoints", 3), good, {"episodes": 0})  # older, sound
    fresh = DQNLearner(config.network, config.learner, lake_geometry(config.env).obs_shape, seed=config.seed)
    expected_fresh = checkpoint_digests(fresh.state_dict())
    expected_half = checkpoint_digests(torch.load(checkpoint_path(damaged_dir / "checkpoints", 40),
                                                  map_location="cpu", weights_only=True)["learner"])
    expected_good = checkpoint_digests(torch.load(checkpoint_path(control_dir / "checkpoints", 3),
                                                  map_location="cpu", weights_only=True)["learner"])
    assert expected_half["online"] != expected_fresh["online"] != expected_good["online"]  # the digests can tell

    with FedLearner(damaged_dir) as damaged, FedLearner(control_dir) as control:
        started = damaged.wait(lambda v: "first_update_online_digest" in v and v["updates"] >= 3,
                               "the learner with damaged checkpoints to train")
        assert damaged.alive() is None
        damaged_log = damaged.log()
        damaged.stop()
        resumed = control.wait(lambda v: "first_update_online_digest" in v and v["updates"] >= 6,
                               "the learner with a good checkpoint to train")
        assert control.alive() is None
        control_log = control.log()
    # every damaged file was skipped, in both runs
    assert started["checkpoints_skipped"] == resumed["checkpoints_skipped"] == 3
    # damaged only: it says it starts from scratch, and trains a fresh learner's state, not the half-loaded one
    assert "no usable checkpoint" in damaged_log and "resumed from" not in damaged_log
    assert "resumed_checkpoint" not in started and started["first_update_from"] == 0
    assert reported_digests(started) == expected_fresh
    assert reported_digests(started)["online"] != expected_half["online"]
    # the positive control: the older good checkpoint is what its first update starts from
    assert "no usable checkpoint" not in control_log and "resumed from" in control_log
    assert resumed["resumed_checkpoint"] == 3 and resumed["first_update_from"] == good.updates == 3
    assert reported_digests(resumed) == expected_good


def _limit_file_size(limit: int) -> Callable[[], None]:
    def apply() -> None:  # in the child: a write past the limit fails (EFBIG), as on a full disk
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    return apply


def test_a_failed_checkpoint_write_is_counted_and_training_goes_on(tmp_path):
    from learner.checkpoint import checkpoint_index, list_checkpoints

    every = 5
    run_dir, _ = fed_run(tmp_path, "run", **{"distributed.checkpoint_every_updates": every, "keep_checkpoints": 1000,
                                             "keep_every_minutes": 0})
    folder = run_dir / "checkpoints"
    # a checkpoint (two networks, their average and Adam's moments: MBs) cannot be written under 1 MB; the
    # status files, logs and learner.csv of a short run can
    with FedLearner(run_dir, preexec=_limit_file_size(1_000_000)) as fed:
        failing = fed.wait(lambda v: v.get("checkpoint_failures", 0) >= 2 and v["updates"] >= 3 * every,
                           "two failed checkpoint writes")
        assert list_checkpoints(folder) == []  # a failed write is never renamed into place
        served = fed.wait(lambda v: v["updates"] >= failing["updates"] + 2 * every, "training to go on")
        assert served["weights_version"] > failing["weights_version"]  # and it went on publishing
        resource.prlimit(fed.learner.pid, resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
        wait_for(lambda: list_checkpoints(folder), "a checkpoint once the disk has room", fed.alive)
        assert fed.alive() is None
    final = read_status(run_dir)["learner-0"]["values"]
    written = [checkpoint_index(p) for p in list_checkpoints(folder)]
    assert sorted(p.name for p in folder.iterdir()) == [p.name for p in list_checkpoints(folder)]  # no tmp files
    first = written[0]
    # every scheduled write before the first good one failed, and each was counted once; each one after worked
    assert final["checkpoint_failures"] == len(range(every, first, every)) >= 2
    assert written == sorted({*range(first, int(final["updates"]) + 1, every), int(final["updates"])})
    for path in list_checkpoints(folder):  # each one whole, holding the update count it is named by
        contents = torch.load(path, map_location="cpu", weights_only=True)
        assert contents["learner"]["updates"] == checkpoint_index(path)
