"""Environment throughput: fleet-steps per second on one core, both models, single and vectorised.

A fleet step is one step of 4 boats on the 58x38 lake including building all 4 observations. Boats follow
random *safe* headings (random safe search), so episodes run their whole budget as in real training.
BLAS is pinned to one thread. Also reports the GP model's cost per step against the step index: the cost
of a step grows with the samples already taken and must not grow faster than linearly.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from common.lake.env import LakeBatch


def _safe_random_actions(batch: LakeBatch, rng: np.random.Generator) -> np.ndarray:
    safe = batch.safe_headings()
    score = rng.random(safe.shape) + safe  # safe headings score >= 1, so argmax picks a random safe one
    return score.argmax(axis=-1)


class Stepper:
    """One row's lakes, built and warmed once, stepped with random safe headings for as long as asked, any
    number of times (the rounds of an interleaved comparison continue the same episodes)."""

    def __init__(self, model: str, n_lakes: int, map_name: str = "ypacarai_58x38") -> None:
        self.model, self.n_lakes, self.map_name = model, n_lakes, map_name
        self.batch = LakeBatch(n_lakes, model=model, map=map_name)
        self.batch.reset(seed=0)
        self.rng = np.random.default_rng(0)
        self.batch.step(_safe_random_actions(self.batch, self.rng))  # compile / warm up
        self.batch.reset(seed=1)
        self.fleet_steps, self.seconds = 0, 0.0

    def run(self, steps: int = 0, seconds: float = 0.0) -> None:
        """Step at least ``steps`` fleet steps and at least ``seconds``; adds to the totals."""
        done = 0
        start = time.perf_counter()
        while done < steps or time.perf_counter() - start < seconds:
            self.batch.step(_safe_random_actions(self.batch, self.rng))
            done += self.n_lakes
        self.seconds += time.perf_counter() - start
        self.fleet_steps += done

    def row(self) -> dict[str, Any]:
        return {"model": self.model, "map": self.map_name, "lakes": self.n_lakes, "fleet_steps": self.fleet_steps,
                "fleet_steps_per_s": self.fleet_steps / self.seconds}


def measure(model: str, n_lakes: int, steps: int, map_name: str = "ypacarai_58x38",
            seconds: float = 0.0) -> dict[str, Any]:
    """Fleet-steps/s over at least ``steps`` fleet steps and at least ``seconds`` of stepping."""
    stepper = Stepper(model, n_lakes, map_name)
    stepper.run(steps, seconds)
    return stepper.row()


def cost_per_step(model: str = "gp", episodes: int = 6) -> list[dict[str, Any]]:
    """Mean seconds of one fleet step by step index (bins of 10), over several full episodes."""
    batch = LakeBatch(1, model=model)
    rng = np.random.default_rng(2)
    batch.reset(seed=2)
    batch.step(_safe_random_actions(batch, rng))
    per_step: dict[int, list[float]] = {}
    for e in range(episodes):
        batch.reset(seed=10 + e)
        for t in range(batch.settings.max_steps - 1):  # the last step also resets the lake: not timed here
            actions = _safe_random_actions(batch, rng)
            start = time.perf_counter()
            batch.step(actions)
            per_step.setdefault(t // 10, []).append(time.perf_counter() - start)
    rows = []
    for k in sorted(per_step):
        samples = batch.n_agents * (10 * k + 5)
        rows.append({"model": model, "steps": f"{10 * k}-{10 * k + 9}", "samples_taken": samples,
                     "us_per_step": 1e6 * float(np.median(per_step[k]))})
    return rows


def run(quick: bool = False) -> dict[str, list[dict[str, Any]]]:
    steps = 2_000 if quick else 12_000
    rows = []
    with threadpool_limits(limits=1):
        for model in ("legacy", "gp"):
            for n_lakes in (1, 4, 16):
                rows.append(measure(model, n_lakes, steps))
        rows.append(measure("gp", 4, steps // 4, map_name="ypacarai_150x121"))
        curve = cost_per_step("gp", episodes=2 if quick else 6)
    first, last = curve[0], curve[-1]
    growth = (last["us_per_step"] - first["us_per_step"]) / max(last["samples_taken"] - first["samples_taken"], 1)
    for row in curve:
        row["linear_fit_us"] = first["us_per_step"] + growth * (row["samples_taken"] - first["samples_taken"])
    return {"fleet-steps per second, one core": rows, "gp cost per step against samples taken": curve}
