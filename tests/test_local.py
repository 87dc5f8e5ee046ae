"""``lakefleet train --local`` through the command line, as a process: a short run ends with its metrics (one
row per episode), its progress line and a checkpoint that loads with ``weights_only=True`` and holds the state
the run ended with; SIGINT or SIGTERM in the middle of a run stops it cleanly (``deploy/local.py``: finish the
step, checkpoint, plot, return; exit status 0) with a final checkpoint of where it stopped."""

from __future__ import annotations

import csv
import os
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import TrainConfig, load_config
from learner.checkpoint import checkpoint_path
from learner.update import DQNLearner

REPO = Path(__file__).resolve().parents[1]
HANG_S = 300.0  # bounds a hang only: a loaded 2-core machine takes minutes where an idle one takes seconds


def _lake(directory: Path) -> Path:
    grid = np.zeros((10, 9), dtype=np.uint8)
    grid[1:-1, 1:-1] = 1  # water inside a one-cell shore
    path = directory / "lake.npy"
    np.save(path, grid)
    return path


def _command(tmp_path: Path, episodes: int) -> list[str]:
    settings = [f'env.map="{_lake(tmp_path)}"', "env.n_agents=2", "env.distance_budget=20", "lakes=2",
                "teacher_lakes=0", "replay.min_fill=32", "keep_every_minutes=0", "checkpoint_every_episodes=100000"]
    command = [sys.executable, "-m", "deploy.cli", "train", "--local", "--network", "compact", "--episodes",
               str(episodes), "--out", str(tmp_path / "run"), "--rerun", "off"]
    for setting in settings:
        command += ["--set", setting]
    return command


def _metrics(run: Path) -> list[dict[str, str]]:
    try:
        with (run / "metrics.csv").open() as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def _only_checkpoint(run: Path) -> tuple[Path, dict]:
    """The run's one checkpoint (checkpoint_every_episodes is far away: it is the final one), read as a resume would."""
    paths = sorted((run / "checkpoints").glob("checkpoint_*.pt"))
    assert len(paths) == 1, paths
    return paths[0], torch.load(paths[0], map_location="cpu", weights_only=True)


def _check_final_checkpoint(run: Path, rows: list[dict[str, str]], stdout: str) -> dict:
    """The checkpoint holds the state the run ended with: its episodes are the metrics rows, its updates and
    steps at least the last row's; it restores into a learner whose weights are the file's."""
    path, contents = _only_checkpoint(run)
    state, extra = contents["learner"], contents["extra"]
    assert path == checkpoint_path(run / "checkpoints", state["updates"])
    assert extra["episodes"] == len(rows)
    assert state["updates"] >= int(rows[-1]["updates"]) > 0
    assert extra["env_steps"] >= int(rows[-1]["env_steps"])
    learner = DQNLearner.from_state(state)
    assert learner.updates == state["updates"]
    for name, tensor in learner.online.state_dict().items():
        assert torch.equal(tensor, state["online"][name]), name
    done = re.search(r"done: (\d+) episodes?, (\d+) updates, (\d+) fleet steps .*checkpoint (\S+)", stdout)
    assert done, stdout[-2000:]
    assert (int(done[1]), int(done[2]), Path(done[4])) == (len(rows), state["updates"], path)
    assert (run / "curves.png").stat().st_size > 0
    return contents


def test_train_local_through_the_cli_writes_its_episodes_and_a_loadable_checkpoint(tmp_path: Path) -> None:
    result = subprocess.run(_command(tmp_path, episodes=2), cwd=REPO, capture_output=True, text=True,
                            timeout=2 * HANG_S, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    run = tmp_path / "run"
    rows = _metrics(run)
    assert [int(r["episode"]) for r in rows] == [1, 2]
    assert all(int(r["length"]) == 21 for r in rows)  # distance budget 20, one cell a step: 21 steps
    contents = _check_final_checkpoint(run, rows, result.stdout)
    # it ended at its last episode: nothing trained after the last row
    assert contents["learner"]["updates"] == int(rows[-1]["updates"])
    assert contents["extra"]["env_steps"] == int(rows[-1]["env_steps"])
    # the resolved settings it wrote read back as what was asked
    config = load_config(TrainConfig, run / "config.toml", {})
    assert (config.episodes, config.lakes, config.env.n_agents, config.network.kind) == (2, 2, 2, "compact")
    assert contents["extra"]["config"]["episodes"] == 2
    # the progress line: episodes done of the total, and the mean reward and final uncertainty of the episodes
    progress = re.search(r"(\d+)/(\d+) reward\s+(\S+)\s+final uncertainty (\S+)", result.stdout)
    assert progress, result.stdout[-2000:]
    assert (int(progress[1]), int(progress[2])) == (2, 2)
    assert float(progress[3]) == pytest.approx(statistics.fmean(float(r["reward"]) for r in rows), abs=6e-4)
    assert float(progress[4]) == pytest.approx(statistics.fmean(float(r["final_uncertainty"]) for r in rows),
                                               abs=6e-5)


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_a_local_run_cleanly_with_a_final_checkpoint(tmp_path: Path, stop: signal.Signals) -> None:
    episodes = 1_000_000  # far more than it gets through: only the signal ends it
    process = subprocess.Popen(_command(tmp_path, episodes), cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    run = tmp_path / "run"
    try:
        deadline = time.monotonic() + HANG_S
        # the event: training has begun (episodes written, learner updates made), so the handlers are in place
        while not (rows := _metrics(run)) or int(rows[-1]["updates"]) == 0:
            assert process.poll() is None, process.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "the run wrote no trained episode"
            time.sleep(0.2)
        assert process.poll() is None  # positive control: it was still training when the signal came
        process.send_signal(stop)
        stdout, stderr = process.communicate(timeout=HANG_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr[-3000:]
    rows = _metrics(run)
    assert 0 < len(rows) < episodes
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))  # every row complete, in order
    _check_final_checkpoint(run, rows, stdout)
