"""``lakefleet bench chaos`` on a short run: a real stack under kills, link cuts and bad messages, and the
report it promises (the transitions balanced within what killed processes could hold, the bad messages counted
by the roles they were sprayed at, the kept policies evaluated beside greedy, the memory series).

The oracle of the balance is the stack's own counters read back from the status files here (not the bench's
arithmetic): what the actors sent against what the shards inserted, refused and counted missing.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_a_short_chaos_run_balances_its_transitions_and_counts_its_faults(tmp_path: Path) -> None:
    out = tmp_path / "chaos"
    command = [sys.executable, "-m", "deploy.cli", "bench", "chaos", "--duration", "80", "--kill-every", "12",
               "--freeze-every", "20", "--freeze-s", "4", "--spray-every", "6", "--every", "0.5", "--seed", "3",
               "--out", str(out), "--json", str(tmp_path / "chaos-tables.json")]
    proc = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text[-3000:]
    report = json.loads((out / "chaos.json").read_text())
    assert (out / "memory.png").stat().st_size > 0

    kills = [e for e in report["events"] if e["event"] == "kill -9"]
    assert kills, "a fault schedule of one kill every ~12 s killed nothing"
    assert report["balance"]["kills"] == len(kills)

    # the balance, recomputed from the roles' own final status files
    from common.runtime.service import read_status

    values = {name: r.get("values", {}) for name, r in read_status(out / "run").items()}

    def total(prefix: str, key: str) -> float:
        return sum(float(v.get(key, 0.0)) for name, v in values.items() if name.startswith(prefix))

    sent = total("actor", "sent")
    held = total("replay", "inserts") + total("replay", "refused_inserts") + total("replay", "missing_messages")
    balance = report["balance"]
    assert sent > 0 and balance["sent"] == sent
    assert balance["unaccounted"] == sent - held
    assert abs(sent - held) <= balance["bound"] and balance["within_bound"] is True, balance

    bad = report["bad_messages"]
    assert bad["sprayed_at_shards"] > 0 and bad["sprayed_at_learner"] > 0
    # every bad message is refused and counted by the role it reached (a killed process takes its count with it)
    assert 0 < bad["rejected_by_shards"] <= bad["sprayed_at_shards"]
    assert 0 < bad["rejected_by_learner"] <= bad["sprayed_at_learner"]

    assert report["curve"], "no kept policy was evaluated"
    for row in report["curve"]:
        assert 0.0 < row["uncertainty_mean"] <= 1.0 and math.isfinite(row["uncertainty_std"])
    assert 0.0 < report["greedy"]["uncertainty_mean"] <= 1.0
    for role, series in report["memory"].items():
        assert series and all(mb > 0 for _, mb in series), role

    tables = json.loads((tmp_path / "chaos-tables.json").read_text())
    assert tables["benchmark"] == "chaos" and tables["rows"], tables.keys()
