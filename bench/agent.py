"""Benchmark of the agent: network size and cost, policy latency and learner update rate.

For each network kind and CPU thread count (and once on CUDA when there is a GPU) ``run()`` reports:

    parameters       learnable scalars of the Q-network
    macs_per_forward multiply-adds of one observation's forward pass (FLOPs ~= 2x)
    forward_ms       latency of one fleet step: fresh noise + Q of a batch of 4 observations of 58x38
    updates_per_s    learner updates per second: batch 64, double DQN, Adam (``DQNLearner.update``, on full
                     observations)
    batch_updates_per_s  the same from a sampled batch of compact transitions, the learner service's path
                     (``DQNLearner.update_from_batch``: for ``ego`` its views straight from the compact form)
    update_gflops    the update's arithmetic rate: ~5 forward passes' multiply-adds (forward and backward of
                     Q(s), the two forwards of s') x 2 FLOPs x batch / update time
    forward_gflops   the same for a fleet step's forward (4 observations)
    of_peak          update_gflops over the practical peak of as many threads: a 2048 x 2048 float32
                     matrix product on the same threads (``sgemm_gflops``)
    average_ms       what the moving average of the weights (``learner.average_horizon``, on by default) adds
                     to each update: one step of it, median (the updates above include it)

Rows are ``{"name", "value", "unit"}`` dicts like ``bench.replay``'s, with ``network``, ``device``,
``threads`` and ``metric`` added for tables. Each timing runs for about ``seconds`` (a paper-sized update on
a CPU takes about a second, so only a handful are timed). The replay benchmark's rows follow when
``bench/replay.py`` is there.
"""

from __future__ import annotations

import importlib.util
import inspect
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from common.config import LearnerConfig, NetworkConfig
from common.lake.obs import N_CHANNELS
from common.network import flops_per_forward, parameter_count
from learner.update import DQNLearner

OBS_SHAPE = (N_CHANNELS, 58, 38)  # the paper's 58x38 lake
FLEET = 4
BATCH = 64


def _timings(step: Callable[[], None], seconds: float, min_runs: int, max_runs: int, sync: Callable[[], None],
             warmup: int = 1) -> list[float]:
    """Seconds per call of ``step`` after ``warmup`` calls: at least ``min_runs``, until ``seconds`` pass."""
    for _ in range(warmup):
        step()
    sync()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_runs and (len(times) < min_runs or time.perf_counter() - start < seconds):
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    return times


def _measure(learner: DQNLearner, seconds: float) -> tuple[float, float, float, float]:
    """(median forward ms for a fleet step, updates per second on full observations, on a compact batch,
    median ms of one moving-average step: 0 without one)."""
    from bench.pipeline import random_batch
    from common.lake.env import lake_geometry

    device = learner.device
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    rng = np.random.default_rng(0)
    fleet_obs = torch.as_tensor(rng.random((FLEET, *OBS_SHAPE), dtype=np.float32), device=device)
    batch = {
        "obs": rng.random((BATCH, *OBS_SHAPE), dtype=np.float32),
        "actions": rng.integers(0, 8, BATCH),
        "rewards": rng.normal(size=BATCH).astype(np.float32),
        "next_obs": rng.random((BATCH, *OBS_SHAPE), dtype=np.float32),
        "discounts": np.full(BATCH, 0.99, np.float32),
        "weights": np.ones(BATCH, np.float32),
    }

    def forward() -> None:
        learner.online.reset_noise(learner.generator)
        with torch.no_grad():
            learner.online(fleet_obs).argmax(dim=1)

    def update() -> None:
        learner.update(**batch)

    geometry = lake_geometry()
    compact = random_batch(BATCH, rng, geometry.n_water)
    weights = np.ones(BATCH, np.float32)

    def batch_update() -> None:
        learner.update_from_batch(geometry, compact, weights)

    forward_s = _timings(forward, seconds / 2, min_runs=5, max_runs=500, sync=sync, warmup=5)
    update_s = _timings(update, seconds, min_runs=2, max_runs=500, sync=sync)
    batch_s = _timings(batch_update, seconds, min_runs=2, max_runs=500, sync=sync)
    average_s = ([0.0] if learner.averaged is None
                 else _timings(learner.average_step, seconds / 4, min_runs=5, max_runs=500, sync=sync, warmup=2))
    return (1e3 * statistics.median(forward_s), len(update_s) / sum(update_s), len(batch_s) / sum(batch_s),
            1e3 * statistics.median(average_s))


def _sgemm_gflops(device: str, size: int = 2048) -> float:
    """The practical float32 peak on ``device`` with the current threads: a large matrix product."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = _timings(lambda: a @ b, 0.5, min_runs=3, max_runs=50, sync=sync, warmup=2)
    return 2 * size**3 / statistics.median(times) / 1e9


def _rows(network: str, device: str, threads: int, values: dict[str, tuple[float, str]]) -> list[dict]:
    return [{"name": f"agent {network} {device} x{threads} {metric}", "value": value, "unit": unit,
             "network": network, "device": device, "threads": threads, "metric": metric}
            for metric, (value, unit) in values.items()]


def run(networks: Sequence[str] = ("paper", "compact", "ego"), threads: Sequence[int] = (1, 2), device: str = "cpu",
        quick: bool = False) -> dict[str, list[dict]]:
    """The measurements as two tables: one row per (network, device, threads), and the replay store's.
    ``quick``: shorter timings, one thread only."""
    rows = measure(networks, threads[:1] if quick else threads, device, quick)
    wide: dict[tuple, dict] = {}
    for row in rows:
        if "network" not in row:
            continue
        key = (row["network"], row["device"], row["threads"])
        wide.setdefault(key, {"network": key[0], "device": key[1], "threads": key[2]})[row["metric"]] = row["value"]
    table = list(wide.values())
    for row in table:
        if "forward_ms" in row:
            row["fleet_step_forward_ms (4 obs)"] = row.pop("forward_ms")
    replay_rows = [{"measure": r["name"], "value": r["value"], "unit": r.get("unit", "")}
                   for r in rows if "network" not in r]
    return {"networks (58x38 lake, batch-64 double-DQN updates)": table, "replay store": replay_rows}


def measure(networks: Sequence[str] = ("paper", "compact", "ego"), threads: Sequence[int] = (1, 2), device: str = "cpu",
            quick: bool = False) -> list[dict]:
    """Measure every network on ``device`` for each CPU thread count, then on CUDA when available."""
    seconds = 0.5 if quick else 2.0
    devices = [device] + (["cuda"] if device == "cpu" and torch.cuda.is_available() else [])
    rows: list[dict] = []
    previous_threads = torch.get_num_threads()
    try:
        for dev in devices:
            for network in networks:
                learner = DQNLearner(NetworkConfig(kind=network), LearnerConfig(device=dev, double_dqn=True),
                                     OBS_SHAPE, seed=0)
                macs = flops_per_forward(learner.online, OBS_SHAPE)
                size = {"parameters": (float(parameter_count(learner.online)), "count"),
                        "macs_per_forward": (float(macs), "multiply-adds")}
                for n_threads in threads if dev == "cpu" else [previous_threads]:
                    torch.set_num_threads(n_threads)
                    forward_ms, updates_per_s, batch_updates_per_s, average_ms = _measure(learner, seconds)
                    update_gflops = 5 * 2 * macs * BATCH * updates_per_s / 1e9
                    peak = _sgemm_gflops(dev)
                    rows += _rows(network, dev, n_threads, {
                        **size, "forward_ms": (forward_ms, "ms"), "updates_per_s": (updates_per_s, "1/s"),
                        "batch_updates_per_s": (batch_updates_per_s, "1/s"),
                        "update_gflops": (update_gflops, "GFLOP/s"),
                        "forward_gflops": (2 * macs * FLEET / (forward_ms / 1e3) / 1e9, "GFLOP/s"),
                        "sgemm_gflops": (peak, "GFLOP/s"), "of_peak": (update_gflops / peak, "fraction"),
                        "average_ms": (average_ms, "ms")})
    finally:
        torch.set_num_threads(previous_threads)
    rows += _replay_rows(quick)
    return rows


def _replay_rows(quick: bool) -> list[dict]:
    """The replay benchmark's rows, when its module is there."""
    if importlib.util.find_spec("bench.replay") is None:
        return []
    from bench import replay

    if quick and "seconds" in inspect.signature(replay.run).parameters:
        return list(replay.run(seconds=0.5))
    return list(replay.run())
