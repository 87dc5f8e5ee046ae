"""Collect the evaluate folders of run.sh into one CSV (OUT/tables.csv) and print markdown tables."""

import csv
import sys
from pathlib import Path

out = Path(sys.argv[1])
rows = []
for folder in sorted(p for p in out.iterdir() if (p / "summary.csv").is_file()):
    lake, _, agents = folder.name.rpartition("-")
    for row in csv.DictReader((folder / "summary.csv").open()):
        rows.append({"case": folder.name, "lake": lake, "agents": agents, "policy": row["policy"],
                     "U": float(row["uncertainty_mean"]), "seconds": float(row["seconds_mean"]),
                     "missions": int(row["missions"])})
with (out / "tables.csv").open("w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
policies = list(dict.fromkeys(r["policy"] for r in rows))
cases = list(dict.fromkeys(r["case"] for r in rows))
print("| case | " + " | ".join(policies) + " |")
print("|---|" + "---|" * len(policies))
for case in cases:
    got = {r["policy"]: r["U"] for r in rows if r["case"] == case}
    print(f"| {case} | " + " | ".join(f"{got[p]:.4f}" if p in got else "-" for p in policies) + " |")
