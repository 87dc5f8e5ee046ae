"""Collect run.sh's evaluate folders: OUT/tables.csv (every case and policy), and on stdout the markdown
tables of the page: per case the baselines and the last kept policy, and the curve (mean U over the held-out
cases of each kept policy against the minutes it trained)."""

import csv
import sys
from pathlib import Path

import numpy as np

out = Path(sys.argv[1])
rows = []
for folder in sorted(p for p in out.iterdir() if (p / "summary.csv").is_file()):
    lake, _, agents = folder.name.rpartition("-")
    for row in csv.DictReader((folder / "summary.csv").open()):
        rows.append({"case": folder.name, "lake": lake, "agents": int(agents), "policy": row["policy"],
                     "U": float(row["uncertainty_mean"]), "seconds": float(row["seconds_mean"]),
                     "missions": int(row["missions"])})
with (out / "tables.csv").open("w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
kept = sorted({r["policy"] for r in rows if r["policy"].startswith("drl:minute-")})
last, first = kept[-1], kept[0]
heldout = [c for c in dict.fromkeys(r["case"] for r in rows) if c.startswith("heldout")]
U = {(r["case"], r["policy"]): r["U"] for r in rows}
S = {(r["case"], r["policy"]): r["seconds"] for r in rows}
print(f"| case | greedy | rh10 | sa | {first} (start) | {last} | {last} vs greedy | vs rh10 | vs sa |")
print("|---|---|---|---|---|---|---|---|---|")
for case in heldout:
    g, h, s, a, b = (U[(case, p)] for p in ("greedy", "rh10", "sa", first, last))
    print(f"| {case} | {g:.4f} | {h:.4f} | {s:.4f} | {a:.4f} | **{b:.4f}** | {100 * (b / g - 1):+.1f}% "
          f"| {100 * (b / h - 1):+.1f}% | {100 * (b / s - 1):+.1f}% |")
print()
print("| boats | greedy | rh10 | sa | start | last | last vs rh10 | cases below rh10 |")
print("|---|---|---|---|---|---|---|---|")
for n in sorted({int(c.rsplit("-", 1)[1]) for c in heldout}):
    cases = [c for c in heldout if c.endswith(f"-{n}")]
    mean = {p: np.mean([U[(c, p)] for c in cases]) for p in ("greedy", "rh10", "sa", first, last)}
    below = sum(U[(c, last)] < U[(c, "rh10")] for c in cases)
    print(f"| {n} | {mean['greedy']:.4f} | {mean['rh10']:.4f} | {mean['sa']:.4f} | {mean[first]:.4f} | "
          f"**{mean[last]:.4f}** | {100 * (mean[last] / mean['rh10'] - 1):+.1f}% | {below} of {len(cases)} |")
print()
seconds = {p: np.mean([S[(c, p)] for c in heldout]) for p in ("greedy", "rh10", "sa", last)}
print("CPU s a mission (held-out cases): " + ", ".join(f"{p} {v:.2f}" for p, v in seconds.items()))
print()
print("| minutes | mean U, 16 held-out cases | Ypacarai validation (4 boats) |")
print("|---|---|---|")
for p in kept:
    ypa = U.get(("ypacarai-4", p), float("nan"))
    print(f"| {p.split('-')[1]} | {np.mean([U[(c, p)] for c in heldout]):.4f} | {ypa:.4f} |")
for p in ("greedy", "rh10", "sa", "drl:pretrained"):
    vals = [U[(c, p)] for c in heldout if (c, p) in U]
    ypa = U.get(("ypacarai-4", p), float("nan"))
    print(f"| {p} | {np.mean(vals) if vals else float('nan'):.4f} | {ypa:.4f} |")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, axes = plt.subplots(1, 2, figsize=(10, 4))
minutes = [float(p.split("-")[1]) for p in kept]
for ax, cases, title in ((axes[0], heldout, "16 held-out cases (4 lakes x 2, 3, 4, 6 boats)"),
                         (axes[1], ["ypacarai-4"], "Ypacarai, 4 boats, 20 validation missions")):
    ax.plot(minutes, [np.mean([U[(c, p)] for c in cases]) for p in kept], "o-", label="general (kept policies)")
    for p, style in (("greedy", ":"), ("rh10", "--"), ("sa", "-."), ("drl:pretrained", "-")):
        if all((c, p) in U for c in cases):
            ax.axhline(np.mean([U[(c, p)] for c in cases]), linestyle=style, color="grey", label=p)
    ax.set_xlabel("minutes of training (wall clock)")
    ax.set_ylabel("mean U(t=T)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(out / "curve.png", dpi=110)
