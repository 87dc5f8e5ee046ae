"""The paper's published comparison (Table 3, section 5.3), to set beside our numbers.

Ten test scenarios, four boats, the public code's uncertainty model (our ``--model legacy``). Columns: AER
(the episode's accumulated reward, mean over boats), U_{t=T} (final uncertainty), the mean inter-boat
distance and the RMSE of the GP regression of the water-quality field.
"""

from __future__ import annotations

import math
from typing import Any

METRICS = ("aer", "uncertainty", "distance", "rmse")
METRIC_TITLES = {"aer": "AER", "uncertainty": "U(t=T)", "distance": "Distance", "rmse": "RMSE"}

# policy label -> (name in the paper, {metric: (mean, std)})
TABLE3: dict[str, tuple[str, dict[str, tuple[float, float]]]] = {
    "rss": ("RSS", {"aer": (41.039, 6.65), "uncertainty": (0.23, 0.019), "distance": (18.64, 2.63),
                    "rmse": (0.152, 0.233)}),
    "rw": ("RW", {"aer": (70.970, 8.90), "uncertainty": (0.13, 0.028), "distance": (18.13, 5.09),
                  "rmse": (0.027, 0.035)}),
    "ga": ("Offline-GA", {"aer": (92.112, 4.34), "uncertainty": (0.062, 0.005), "distance": (19.71, 4.54),
                          "rmse": (0.0057, 0.005)}),
    "rh5": ("RH H=5", {"aer": (77.688, 8.50), "uncertainty": (0.117, 0.026), "distance": (17.46, 4.43),
                       "rmse": (0.0452, 0.062)}),
    "rh10": ("RH H=10", {"aer": (80.114, 9.72), "uncertainty": (0.109, 0.031), "distance": (18.25, 4.45),
                         "rmse": (0.0285, 0.034)}),
    "drl": ("DRL", {"aer": (97.013, 1.45), "uncertainty": (0.053, 0.003), "distance": (18.94, 4.46),
                    "rmse": (0.0053, 0.003)}),
}


def _cell(mean: float, std: float, digits: int) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


DIGITS = {"aer": 2, "uncertainty": 3, "distance": 2, "rmse": 4}


def comparison_rows(summary: list[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and rows: for every policy, ours and the paper's ``mean ± std`` of each metric; where a floor
    exists (a row's ``gap_pct``, ``evaluation.floor``) a last column, our U's gap to the floor."""
    header = ["policy", "paper name"]
    for metric in METRICS:
        header += [f"{METRIC_TITLES[metric]} ours", f"{METRIC_TITLES[metric]} paper"]
    gap = any(math.isfinite(row.get("gap_pct", math.nan)) for row in summary)
    header += ["gap to floor"] if gap else []
    rows = []
    for row in summary:
        name, published = TABLE3.get(row["policy"].split(":")[0], ("-", {}))  # drl:NAME: a DRL row too
        cells = [row["policy"], name]
        for metric in METRICS:
            d = DIGITS[metric]
            cells.append(_cell(row[f"{metric}_mean"], row[f"{metric}_std"], d))
            cells.append(_cell(*published[metric], d) if metric in published else "-")
        if gap:
            value = row.get("gap_pct", math.nan)
            cells.append(f"{value:+.2f} %" if math.isfinite(value) else "-")
        rows.append(cells)
    return header, rows


def table3_markdown() -> str:
    """Table 3 alone, as markdown."""
    lines = ["| algorithm | AER | U(t=T) | Distance | RMSE |", "|---|---|---|---|---|"]
    for name, published in TABLE3.values():
        cells = [_cell(*published[m], DIGITS[m]) for m in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
