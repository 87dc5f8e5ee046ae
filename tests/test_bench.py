"""Every quick benchmark runs through the real entry point and writes JSON that reads back as its tables.

``lakefleet bench NAME --quick`` for the timing benchmarks (env, agent, replay, pipeline, viz, scale, replan), two
at a time (each is mostly start-up and fixed-length timing windows). The numbers are not checked: speed is the
benchmarks' business, not the tests'. What is checked is that each one runs, exits 0, and writes a document
with the machine, its duration and non-empty tables of finite numbers. ``learning`` and ``chaos`` run for a
wall-clock budget (an hour, half an hour) and are left out here; the distributed stack's learning is
``test_learning.py``, its faults ``test_crash.py``, ``test_flood.py`` and ``test_fuzz.py``, and ``chaos`` on a
short run ``test_chaos.py``.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from deploy.cli import BENCHMARKS

REPO = Path(__file__).resolve().parents[1]
QUICK = ("pipeline", "agent", "env", "viz", "replay", "scale", "replan")  # longest first: lanes end together
BUDGETED = ("learning", "chaos")


def _finite_numbers(value) -> bool:
    if isinstance(value, dict):
        return all(_finite_numbers(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite_numbers(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    return True


def test_every_benchmark_is_either_quick_or_budgeted():
    assert set(BENCHMARKS) == set(QUICK) | set(BUDGETED)


def _run(name: str, directory: Path) -> tuple[int, str]:
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "bench", name, "--quick", "--json",
                           str(directory / f"{name}.json")], cwd=REPO, capture_output=True, text=True, timeout=900)
    return proc.returncode, proc.stdout + proc.stderr


def test_each_quick_benchmark_runs_and_writes_valid_json(tmp_path):
    with ThreadPoolExecutor(max_workers=2) as pool:  # two at a time, the longest first
        outputs = dict(zip(QUICK, pool.map(lambda name: _run(name, tmp_path), QUICK), strict=True))
    for name in QUICK:
        code, text = outputs[name]
        assert code == 0, (name, text[-2000:])
        assert "Traceback" not in text, (name, text[-2000:])
        document = json.loads((tmp_path / f"{name}.json").read_text())
        assert document["benchmark"] == name and document["quick"] is True
        assert document["seconds"] > 0 and document["machine"]
        rows = document["rows"]
        tables = rows if isinstance(rows, dict) else {name: rows}
        assert tables and all(isinstance(table, list) and table for table in tables.values()), (name, rows)
        assert all(isinstance(row, dict) and row for table in tables.values() for row in table), name
        assert _finite_numbers(rows), name


# A stand-in for the reference's Environment/MultiAgentEnvironment.py: the API the driver uses, a known
# cost per step (a bound on its rate), and a line in a log per process that imports it (one per round) and per step.
_STAND_IN = '''
import os, time
with open(os.environ["STAND_IN_LOG"], "a") as log:
    log.write("imported\\n")

class _Vehicle:
    def check_action(self, action):
        return action % 2 == 1  # odd headings "collide": the driver must pick an even one

class _Fleet:
    vehicles = [_Vehicle() for _ in range(4)]

class UncertaintyReductionMA:
    def __init__(self, **kwargs):
        assert kwargs["number_of_agents"] == 4 and kwargs["navigation_map"].shape == (58, 38)
        self.fleet, self.t = _Fleet(), 0

    def reset(self):
        self.t = 0

    def step(self, actions):
        assert all(a % 2 == 0 for a in actions), actions
        with open(os.environ["STAND_IN_LOG"], "a") as log:
            log.write("step\\n")
        time.sleep(0.004)
        self.t += 1
        return None, None, self.t % 50 == 0, None
'''


def test_the_reference_bench_runs_the_reference_in_rounds_beside_ours(tmp_path, monkeypatch):
    from bench import reference

    checkout = tmp_path / "checkout"
    (checkout / "Environment").mkdir(parents=True)
    (checkout / "Environment" / "MultiAgentEnvironment.py").write_text(_STAND_IN)
    log = tmp_path / "imports.log"
    monkeypatch.setenv("STAND_IN_LOG", str(log))
    rows = reference.run(checkout, sys.executable, seconds=1.2, rounds=3)
    logged = log.read_text().split()
    assert logged.count("imported") == 3  # one reference process per round
    ref, ours = rows[0], rows[1:]
    assert ref["fleet_steps"] == logged.count("step") - 3 * 20  # every round's timed steps (20 warm-up each)
    # 4 ms a step (sleep) plus the driver's own work: at most 250 fleet-steps/s, and not far below
    assert 50 < ref["fleet_steps_per_s"] <= 250, ref
    assert ref["x_reference"] == 1.0
    assert {(r["model"], r["lakes"]) for r in ours} == {("legacy", 1), ("legacy", 16), ("gp", 1), ("gp", 16)}
    for row in ours:
        assert row["fleet_steps"] > 0
        assert row["x_reference"] == row["fleet_steps_per_s"] / ref["fleet_steps_per_s"]
