"""``lakefleet bench env --reference DIR``: the public code's lake beside ours, in one run, on one core.

DIR is a checkout of the paper's public code (github.com/derpberk/MultiAgentEntropyDRL; nothing of it is
copied here). Its ``Environment/MultiAgentEnvironment.py`` needs ``gym`` (0.26), scikit-learn, deap and
matplotlib, which lakefleet does not install: give a Python that has them with ``--reference-python``
(e.g. ``python3 -m venv ref && ref/bin/pip install numpy scipy scikit-learn deap gym==0.26.2 matplotlib``).

Both sides run the same workload: the paper's 58x38 Ypacaraí grid (ours, handed to the reference's
``UncertaintyReductionMA`` as its navigation map), 4 boats from random water cells, every boat a uniformly
random safe heading each step (the reference's own ``check_action`` test, our ``safe_headings``), a new
episode when one ends, for the same wall-clock time, one BLAS thread each. Fleet-steps/s: one fleet step =
every boat of one lake moved once.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from common.lake.maps import load_map

MAP = "ypacarai_58x38"
BOATS = 4

# Runs in the reference's own Python (a separate process, its cwd the checkout's Environment/ folder).
_DRIVER = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, ".")
from MultiAgentEnvironment import UncertaintyReductionMA

nav = np.load(sys.argv[1]).astype(float)
seconds = float(sys.argv[2])
rng = np.random.default_rng(0)
water = np.column_stack(np.where(nav == 1))
starts = water[rng.choice(len(water), size=4, replace=False)]
env = UncertaintyReductionMA(navigation_map=nav, number_of_agents=4, initial_positions=starts, movement_length=1,
                             distance_budget=50, initial_meas_locs=None, random_initial_positions=True)
env.reset()

def safe_random():
    actions = []
    for vehicle in env.fleet.vehicles:
        safe = [a for a in range(8) if not vehicle.check_action(a)]
        actions.append(int(rng.choice(safe)) if safe else 0)
    return actions

for _ in range(20):  # warm up
    if env.step(safe_random())[2]:
        env.reset()
steps, episodes = 0, 0
start = time.perf_counter()
while time.perf_counter() - start < seconds:
    _, _, done, _ = env.step(safe_random())
    steps += 1
    if done:
        env.reset()
        episodes += 1
elapsed = time.perf_counter() - start
print(json.dumps({"fleet_steps": steps, "episodes": episodes, "seconds": elapsed}))
"""


def check_checkout(directory: Path) -> Path:
    """The checkout's ``Environment/`` folder; ``ValueError`` if ``directory`` is not such a checkout."""
    environment = Path(directory) / "Environment"
    if not (environment / "MultiAgentEnvironment.py").is_file():
        raise ValueError(f"--reference: {directory} is not a checkout of derpberk/MultiAgentEntropyDRL "
                         "(no Environment/MultiAgentEnvironment.py)")
    return environment


def measure_reference(directory: Path, python: str, seconds: float) -> dict[str, Any]:
    """Fleet-steps/s of the reference environment; ``ValueError`` naming what is missing."""
    environment = check_checkout(directory)
    with tempfile.TemporaryDirectory(prefix="lakefleet-reference-") as tmp:
        nav_path = Path(tmp) / "nav.npy"
        np.save(nav_path, load_map(MAP))
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        proc = subprocess.run([python, "-c", _DRIVER, str(nav_path), str(seconds)], cwd=environment, env=env,
                              capture_output=True, text=True, timeout=seconds + 300)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ValueError(f"--reference-python: {python} could not run the reference environment ({last}); it "
                         "needs gym 0.26, scikit-learn, deap and matplotlib (see bench/reference.py)")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"environment": "reference (derpberk/MultiAgentEntropyDRL, Environment/)", "model": "its own",
            "lakes": 1, "fleet_steps": result["fleet_steps"], "seconds": result["seconds"],
            "fleet_steps_per_s": result["fleet_steps"] / result["seconds"]}


def run(directory: Path, python: str | None = None, seconds: float = 20.0, rounds: int = 4) -> list[dict[str, Any]]:
    """The reference's fleet-steps/s and ours (legacy and exact gp models, 1 and 16 lakes) in one run, each
    for ``seconds`` in all, with each of ours as a multiple of the reference's. The rows take turns in
    ``rounds`` rounds (reference, ours, ..., reference, ours, ...), each row's lakes continuing their
    episodes, so that the machine's drift over the minutes of the run falls on every row alike (rows timed one
    after the other carry that drift into the ratios: docs/benchmarks.md)."""
    from threadpoolctl import threadpool_limits

    from bench.env import Stepper

    python = python or sys.executable
    steps, elapsed = 0, 0.0
    with threadpool_limits(limits=1):
        # each of ours for as long as the reference: a row of a second or two is at the mercy of one burst of
        # another tenant's memory traffic (the exact GP on 16 lakes is bound by memory)
        ours = [Stepper(model, lakes, MAP) for model in ("legacy", "gp") for lakes in (1, 16)]
        for _ in range(rounds):
            part = measure_reference(directory, python, seconds / rounds)
            steps += part["fleet_steps"]
            elapsed += part["seconds"]
            for stepper in ours:
                stepper.run(seconds=seconds / rounds)
    reference = {**part, "fleet_steps": steps, "seconds": elapsed, "fleet_steps_per_s": steps / elapsed}
    rows = [reference]
    for stepper in ours:
        row = stepper.row()
        rows.append({"environment": "lakefleet", **{k: row[k] for k in ("model", "lakes", "fleet_steps",
                                                                        "fleet_steps_per_s")}})
    for row in rows:
        row["x_reference"] = row["fleet_steps_per_s"] / reference["fleet_steps_per_s"]
    return rows
