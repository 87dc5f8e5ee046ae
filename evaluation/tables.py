"""The evaluation's outputs: the summary of played missions (a row per policy: means and stds of AER, U, distance,
RMSE, collisions and seconds, with the gap to the floor), its markdown and terminal tables, the paper's Table 3
form, and the files ``lakefleet evaluate`` writes (``summary.csv``, ``summary.md``, ``steps.csv``, ``paths.csv``,
``missions.json`` and the figures). ``evaluation.harness`` plays the missions and calls these."""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

STEP_COLUMNS = ("policy", "mission", "step", "cumulative_reward", "uncertainty", "distance", "collisions", "rmse")
PATH_COLUMNS = ("policy", "mission", "step", "boat", "row", "col")
SUMMARY_COLUMNS = ("policy", "aer_mean", "aer_std", "uncertainty_mean", "uncertainty_std", "distance_mean",
                   "distance_std", "rmse_mean", "rmse_std", "collisions_mean", "seconds_mean", "seconds_std",
                   "collisions_std", "wall_seconds_mean", "mission_seconds_mean", "water_uncertainty_mean",
                   "missions", "floor_uncertainty_mean", "gap_pct")
MISSION_METRICS = ("aer", "uncertainty", "distance", "rmse", "collisions", "seconds")


def _std(values: list[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def summarise(results: list[dict[str, Any]], policies: list[str], floor: Any = None) -> list[dict[str, Any]]:
    """One row per policy (in ``policies`` order) with the ``SUMMARY_COLUMNS``; the floor columns from
    ``floor`` (an ``evaluation.floor.Floor``; nan without one)."""
    rows = []
    for policy in policies:
        mine = [r for r in results if r["policy"] == policy]
        if not mine:
            continue
        row: dict[str, Any] = {"policy": policy}
        for metric in MISSION_METRICS:
            values = [float(r[metric]) for r in mine]
            row[f"{metric}_mean"] = float(np.mean(values))
            row[f"{metric}_std"] = _std(values)
        row["wall_seconds_mean"] = float(np.mean([r["wall_seconds"] for r in mine]))
        row["mission_seconds_mean"] = float(np.mean([r["mission_seconds"] for r in mine]))
        row["water_uncertainty_mean"] = float(np.mean([r["water_uncertainty"] for r in mine]))
        row["missions"] = len(mine)
        row["floor_uncertainty_mean"] = row["gap_pct"] = float("nan")
        if floor is not None:
            from evaluation.floor import gap_pct

            row["floor_uncertainty_mean"] = floor.mean(r["index"] for r in mine)
            row["gap_pct"] = gap_pct(row["uncertainty_mean"], row["floor_uncertainty_mean"])
        rows.append(row)
    return rows


def floor_row(floor: Any, indices: list[int]) -> dict[str, Any] | None:
    """The ``floor`` line of the tables: the floor's mean and std of U over ``indices`` (None without a
    floor, or when it lacks one of them)."""
    if floor is None:
        return None
    values = [floor.uncertainty(k) for k in indices]
    if not values or not all(math.isfinite(v) for v in values):
        return None
    return {"policy": "floor", "uncertainty_mean": float(np.mean(values)), "uncertainty_std": _std(values),
            "missions": len(values)}


def _has_gap(rows: list[dict[str, Any]]) -> bool:
    return any(math.isfinite(r.get("gap_pct", float("nan"))) for r in rows)


def _gap(row: dict[str, Any]) -> str:
    gap = row.get("gap_pct", float("nan"))
    return f"{gap:+.2f} %" if math.isfinite(gap) else "-"


def _cells(r: dict[str, Any], gap: bool) -> list[str]:
    """One table row: the metrics of a policy, or the floor's U alone."""
    if r["policy"] == "floor" and "aer_mean" not in r:
        cells = [r["policy"], "-", f"{r['uncertainty_mean']:.4f} ± {r['uncertainty_std']:.4f}", "-", "-", "-", "-"]
        return cells + (["0 (best known)"] if gap else [])
    cells = [r["policy"], f"{r['aer_mean']:.2f} ± {r['aer_std']:.2f}",
             f"{r['uncertainty_mean']:.4f} ± {r['uncertainty_std']:.4f}",
             f"{r['distance_mean']:.2f} ± {r['distance_std']:.2f}", f"{r['rmse_mean']:.4f} ± {r['rmse_std']:.4f}",
             f"{r['collisions_mean']:.1f}", f"{r['seconds_mean']:.2f}"]
    return cells + ([_gap(r)] if gap else [])


def summary_markdown(rows: list[dict[str, Any]], floor: dict[str, Any] | None = None) -> str:
    """The summary table; with ``floor`` (``floor_row``) a floor line on top and a "gap to floor" column."""
    gap = floor is not None or _has_gap(rows)
    header = ["policy", "AER", "U(t=T)", "distance", "RMSE", "collisions", "seconds / mission"]
    header += ["gap to floor"] if gap else []
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in ([floor] if floor is not None else []) + rows:
        lines.append("| " + " | ".join(_cells(r, gap)) + " |")
    return "\n".join(lines)


def _write_csv(path: Path, header: tuple[str, ...], rows: list[list[Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def _number(x: float) -> str:
    return repr(float(x)) if math.isfinite(float(x)) else "nan"


def write_outputs(out: Path, results: list[dict[str, Any]], policies: list[str], nav: np.ndarray,
                  figure_scenario: int, title: str, floor: Any = None) -> list[dict[str, Any]]:
    """Write every file of the module docstring but better-plans.json; return the summary rows."""
    from evaluation.figures import plot_curves, plot_paths

    out.mkdir(parents=True, exist_ok=True)
    rank = {p: k for k, p in enumerate(policies)}
    results = sorted(results, key=lambda r: (rank[r["policy"]], r["index"]))
    step_rows, path_rows = [], []
    for r in results:
        log = r["log"]
        for t in range(len(log["reward"])):
            step_rows.append([r["policy"], r["index"], t, _number(log["reward"][t]),
                              _number(log["uncertainty"][t]), _number(log["distance"][t]),
                              log["collisions"][t], _number(log["rmse"][t])])
            for boat, (row, col) in enumerate(r["positions"][t]):
                path_rows.append([r["policy"], r["index"], t, boat, _number(row), _number(col)])
    _write_csv(out / "steps.csv", STEP_COLUMNS, step_rows)
    _write_csv(out / "paths.csv", PATH_COLUMNS, path_rows)
    summary = summarise(results, policies, floor)
    summary_rows = [[row["policy"]] + [_number(row[c]) if c != "missions" else row[c]
                                       for c in SUMMARY_COLUMNS[1:]] for row in summary]
    _write_csv(out / "summary.csv", SUMMARY_COLUMNS, summary_rows)
    on_top = floor_row(floor, sorted({r["index"] for r in results}))
    (out / "summary.md").write_text(summary_markdown(summary, on_top) + "\n")
    missions = [{k: v for k, v in r.items() if k not in ("log", "positions", "frames", "headings", "uncertainty_map")}
                for r in results]
    (out / "missions.json").write_text(json.dumps(missions, indent=1) + "\n")
    shown = [r for r in results if r["index"] == figure_scenario]
    if shown:
        plot_paths(nav, {r["policy"]: np.asarray(r["positions"]) for r in shown}, out / "paths.png",
                   title=f"{title}: scenario {figure_scenario}",
                   uncertainty={r["policy"]: r["uncertainty_map"] for r in shown if "uncertainty_map" in r})
    curves = {p: {key: np.array([r["log"][key] for r in results if r["policy"] == p]) for key in
                  ("uncertainty", "rmse")} for p in policies if any(r["policy"] == p for r in results)}
    curves = {p: c for p, c in curves.items() if len({len(x) for x in c["uncertainty"]}) == 1}
    if curves:
        plot_curves(curves, out / "curves.png", title=title)
    return summary


def print_summary(rows: list[dict[str, Any]], title: str, paper: bool, floor: dict[str, Any] | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 150)  # a log file gets the whole table
    table = Table(title=title)
    gap = floor is not None or _has_gap(rows)
    for name in ("policy", "AER", "U(t=T)", "distance", "RMSE", "collisions", "s / mission") + (
            ("gap to floor",) if gap else ()):
        table.add_column(name, justify="left" if name == "policy" else "right")
    for r in ([floor] if floor is not None else []) + rows:
        table.add_row(*_cells(r, gap))
    console.print(table)
    if paper:
        from evaluation.paper import comparison_rows

        header, cells = comparison_rows(rows)
        beside = Table(title="beside the paper's Table 3 (mean ± std over its 10 scenarios, legacy model)")
        for name in header:
            beside.add_column(name, justify="left" if name in ("policy", "paper name") else "right")
        for line in cells:
            beside.add_row(*line)
        console.print(beside)


def paper_markdown(rows: list[dict[str, Any]]) -> str:
    from evaluation.paper import comparison_rows

    header, cells = comparison_rows(rows)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(line) + " |" for line in cells]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# Command line.
