"""What Rerun logging costs an actor: env-steps/s with logging off and on (``common.view``).

An actor is a ``FleetActor`` with the compact network on 4 lakes of the default 58x38 lake, one torch and one
BLAS thread, noisy layers (untrained: episodes end early on collisions, so more episodes begin than in a
trained run). ``on`` is ``--rerun save`` into a temporary run directory: lake 0's episodes, one in every
``every`` (default ``recording.DEFAULT_EVERY``), through ``record_episodes``. Both actors are built and seeded
alike and step in alternating blocks of the same steps (who goes first alternating too, so that a busy machine
slows both alike); the ratios are on / off per wall-clock second, per CPU second of the stepping thread and of
the whole process. ``logging_share_of_thread_cpu`` is the stepping thread's CPU time inside the logging itself
over its total: on a busy machine the ratios wander by a few percent, this share does not.

Also: the caller's cost per logged step (``EpisodeLogger`` alone, buffered columns) and the bytes on disk.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from actors.actor import FleetActor
from common import view as viz
from common.config import NetworkConfig, TrainConfig
from common.lake.env import LakeBatch, LakeEnv
from common.network import build_network

N_LAKES = 4


def _actor(lakes: Any) -> FleetActor:
    torch.manual_seed(0)
    network = build_network(NetworkConfig(kind="compact"), lakes.geometry.obs_shape)
    return FleetActor.from_config(lakes, network, TrainConfig(), seed=0)


def _block(actor: FleetActor, fleet_steps: int) -> np.ndarray:
    """``fleet_steps`` steps of ``actor``: ``[env steps, wall s, this thread's CPU s, the process's CPU s]``."""
    steps = actor.env_steps
    wall, thread, process = time.perf_counter(), time.thread_time(), time.process_time()
    for _ in range(fleet_steps):
        actor.step()
    return np.array([actor.env_steps - steps, time.perf_counter() - wall, time.thread_time() - thread,
                     time.process_time() - process])


def actor_rates(every: int, fleet_steps: int, rounds: int, folder: Path) -> dict[str, Any]:
    """Env-steps/s of an actor with logging off and with ``save`` at ``every``, in alternating blocks of
    ``fleet_steps`` steps. The two actors are seeded alike, so block k is the same work for both (the same
    episodes, the same GP sizes) but the logging. Rates per wall-clock second, per CPU second of the stepping
    thread (the training loop's own cost: robust on a busy machine) and per CPU second of the whole process
    (Rerun's encoder and writer threads included)."""
    recorder = viz.open_recording("save", folder / f"every-{every}", "actor", 0)
    recorded = viz.record_episodes(LakeBatch(N_LAKES), recorder, actor=0, every=every)
    spent = _time_calls(recorded, "_observe")  # every second the stepping thread spends on logging
    actors = {"off": _actor(LakeBatch(N_LAKES)), "on": _actor(recorded)}
    for actor in actors.values():
        _block(actor, 20)  # warm up (numba, torch, the colour maps)
    spent[0] = 0.0
    totals = {name: np.zeros(4) for name in actors}
    for k in range(rounds):
        for name in ("off", "on") if k % 2 == 0 else ("on", "off"):  # alternate who goes first
            totals[name] += _block(actors[name], fleet_steps)
    recorder.close()
    row: dict[str, Any] = {"every": every}
    for k, clock in ((1, "wall"), (2, "thread_cpu"), (3, "process_cpu")):
        off, on = (totals[name][0] / totals[name][k] for name in ("off", "on"))
        row[f"off_steps_per_{clock}_s"] = float(off)
        row[f"on_steps_per_{clock}_s"] = float(on)
        row[f"ratio_{clock}"] = float(on / off)
    # the logging's own share of the stepping thread: immune to a busy machine's noise, unlike the ratios
    row["logging_share_of_thread_cpu"] = float(spent[0] / totals["on"][2])
    row["lake0_episodes"] = actors["on"].lakes.episode
    row["file_MB"] = recorder.path.stat().st_size / 1e6
    return row


def _time_calls(obj: Any, name: str) -> list[float]:
    """Wrap ``obj.name`` to add its thread-CPU seconds to the returned one-element list."""
    original = getattr(obj, name)
    spent = [0.0]

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.thread_time()
        try:
            return original(*args, **kwargs)
        finally:
            spent[0] += time.thread_time() - start

    setattr(obj, name, timed)
    return spent


def logger_cost(folder: Path, steps: int = 202) -> dict[str, Any]:
    """Seconds per logged step of ``EpisodeLogger`` itself (the caller's thread), and bytes on disk."""
    env = LakeEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    maps, positions, rewards = [], [], []
    for _ in range(steps):
        if env.done:
            env.reset()
        safe = env.safe_headings()
        _, _, _, _, info = env.step(np.array([rng.choice(np.flatnonzero(s)) if s.any() else 0 for s in safe]))
        maps.append(env.uncertainty)
        positions.append(env.positions)
        rewards.append(info["rewards"])
    recorder = viz.open_recording("save", folder / "logger", "actor", 0)
    logger = viz.EpisodeLogger(recorder)
    viz.ground_truth_rgb(env.ground_truth, env.geometry.nav.astype(bool))  # colour maps (matplotlib) load once
    viz.uncertainty_rgb(maps[0], env.geometry.nav.astype(bool))
    start = time.perf_counter()
    for episode in range(0, steps, 101):
        logger.begin(env.geometry.nav, env.ground_truth, episode)
        for t in range(episode, min(episode + 101, steps)):
            logger.step(t - episode, maps[t], positions[t], rewards[t])
        logger.end({"return": 0.0})
    elapsed = time.perf_counter() - start
    recorder.close()
    return {"logged_steps": steps, "us_per_logged_step": elapsed / steps * 1e6,
            "bytes_per_logged_step": recorder.path.stat().st_size / steps}


def run(quick: bool = False) -> dict[str, list[dict[str, Any]]]:
    fleet_steps, rounds = (100, 4) if quick else (200, 12)
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1), tempfile.TemporaryDirectory(prefix="lakefleet-bench-viz-") as tmp:
            folder = Path(tmp)
            rates = [actor_rates(viz.DEFAULT_EVERY, fleet_steps, rounds, folder)]
            if not quick:
                rates.append(actor_rates(1, fleet_steps, rounds, folder))
            cost = [logger_cost(folder)]
    finally:
        torch.set_num_threads(torch_threads)
    return {f"actor env-steps/s, Rerun logging off vs save (compact network, {N_LAKES} lakes, 1 thread)": rates,
            "EpisodeLogger per logged step": cost}


if __name__ == "__main__":
    from bench.report import print_table

    for title, rows in run().items():
        print_table(title, rows)
