"""Every quick benchmark runs through the real entry point and writes JSON that reads back as its tables.

``lakefleet bench NAME --quick`` for the timing benchmarks (env, agent, replay, pipeline, viz), two at a time
(each is mostly start-up and fixed-length timing windows). The numbers are not checked: speed is the
benchmarks' business, not the tests'. What is checked is that each one runs, exits 0, and writes a document
with the machine, its duration and non-empty tables of finite numbers. ``learning`` and ``chaos`` run for a
wall-clock budget (an hour, half an hour) and are left out; the distributed stack's learning is
``test_learning.py``, its faults ``test_crash.py``, ``test_flood.py`` and ``test_fuzz.py``.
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
QUICK = ("pipeline", "agent", "env", "viz", "replay")  # the longest first: two lanes finish close together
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
