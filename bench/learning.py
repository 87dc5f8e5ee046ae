"""``lakefleet bench learning``: does the trained fleet beat the planners, and after how many minutes?

    lakefleet bench learning [--minutes 60] [--every 5] [--local] [--set KEY=VALUE ...] [--config FILE]
                             [--out DIR] [--scenarios FILE] [--baselines SUMMARY.csv] [--label NAME]
                             [--search H]

1. Trains for ``--minutes`` of wall-clock time: the distributed stack exactly as ``lakefleet up`` starts it
   (its defaults, plus ``--config``/``--set``), or the in-process trainer with ``--local``. The run keeps its
   policy every ``--every`` minutes (``keep_every_minutes``: ``RUN/policies/minute-MMM.pt``).
2. Afterwards — not during, the evaluation would take CPU from the training — every kept policy and the
   final checkpoint play the scenario file (default: the 10 shipped missions) greedily, noise off, and
   greedy and random safe search play the same missions. With ``--search H`` each of them plays again as
   ``drlH:`` (the same network searched ``H`` steps ahead at every step, ``evaluation.policies.NetworkRollout``),
   a second curve: the same checkpoints with and without the search.
3. Writes ``DIR/curve.png`` (final uncertainty against minutes of training, every policy's spread as a band,
   the baselines as horizontal lines), ``DIR/curve.csv`` and the JSON (``--json``), prints the table and the
   minute at which the network first beats greedy. Where a floor exists for the missions and model
   (``evaluation.floor``: the best-known plans, ``evaluation/floors/``), the figure draws it as a line too and
   every CSV row gets its ``gap_pct`` (100 * (U mean / floor mean - 1)), with a ``floor`` row last.

The offline GA and receding horizon lines cost about half an hour of CPU per scenario file; they come from
a ``lakefleet evaluate`` run's ``summary.csv`` given with ``--baselines`` (evaluated on the same scenarios,
in the same session), rather than being recomputed by every learning run.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import CommandError

BASELINE_STYLE = {"greedy": ("tab:red", "--"), "rss": ("tab:gray", ":"), "rw": ("tab:brown", ":"),
                  "ga": ("tab:green", "-."), "rh5": ("tab:purple", "--"), "rh10": ("tab:blue", "-."),
                  "lawnmower": ("tab:olive", ":"), "sa": ("tab:cyan", "--")}


def add_arguments(parser) -> None:
    """The options ``lakefleet bench learning`` takes (the others benchmarks ignore them)."""
    group = parser.add_argument_group("learning (lakefleet bench learning)")
    group.add_argument("--minutes", type=float, default=60.0, metavar="M", help="training budget, wall-clock minutes")
    group.add_argument("--every", type=float, default=5.0, metavar="M", help="minutes between evaluated policies")
    group.add_argument("--local", action="store_true", help="train in one process instead of `lakefleet up`")
    group.add_argument("--threads", type=int, default=2, metavar="N", help="torch threads of the in-process trainer")
    group.add_argument("--config", metavar="FILE", help="TOML file of settings for the run (default: none)")
    group.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a setting of the run, repeatable (default: none)")
    group.add_argument("--out", metavar="DIR", help="output directory (default: runs/bench/learning-TIME)")
    group.add_argument("--scenarios", metavar="default|validation|FILE",
                       help="the missions of the evaluation (default: default, the 10 shipped ones)")
    group.add_argument("--baselines", metavar="CSV",
                       help="a `lakefleet evaluate` summary.csv on the same missions: ga/rh lines (default: none)")
    group.add_argument("--label", default="drl", help="the network's name in the table and figure")
    group.add_argument("--skip-training", action="store_true", help="evaluate the policies already in OUT/run")
    group.add_argument("--search", type=int, default=0, metavar="H",
                       help="also play every kept policy searched H steps ahead (drlH:), a second curve (0: no)")


def run(args) -> dict[str, list[dict[str, Any]]]:
    search = int(getattr(args, "search", 0) or 0)
    if search < 0:
        raise ValueError(f"--search: the look-ahead horizon must be >= 0 (0: none), got {search}")
    out = Path(args.out or f"runs/bench/learning-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir = out / "run"
    out.mkdir(parents=True, exist_ok=True)
    scenarios = run_scenarios(args)
    floor = floor_level(scenarios)  # before training: a damaged floor file is refused at once
    if not args.skip_training:
        train(args, run_dir)
    policies = kept_policies(run_dir)
    if not policies:
        raise ValueError(f"{run_dir}: the run kept no policy (trained less than --every minutes?)")
    model = scenarios.model
    print(f"evaluating {len(policies)} policies and the baselines on {len(scenarios.scenarios)} missions ...",
          flush=True)
    with one_thread():  # as the evaluation's workers: no oversubscribed cores
        rows = [dict(minute=minute, **evaluate_spec(f"drl:{path}", scenarios, model), policy=str(path))
                for minute, path in policies]
        searched = [dict(minute=minute, **evaluate_spec(f"drl{search}:{path}", scenarios, model),
                         policy=str(path)) for minute, path in policies] if search else []
        baselines = {name: evaluate_spec(name, scenarios, model) for name in ("greedy", "rss")}
    baselines.update(read_baselines(args.baselines) if args.baselines else {})
    beats = first_minute_below(rows, baselines["greedy"]["uncertainty_mean"])
    write_curve(out / "curve.png", rows, baselines, args.label, title=_title(run_dir, scenarios, args),
                searched=searched, search=search, floor=floor)
    write_csv(out / "curve.csv", rows, baselines, searched=searched, search=search, floor=floor)
    summary = {"minutes_to_beat_greedy": beats, "final_uncertainty": rows[-1]["uncertainty_mean"],
               "greedy_uncertainty": baselines["greedy"]["uncertainty_mean"], "run": str(run_dir),
               "figure": str(out / "curve.png"), "floor_uncertainty": floor if floor == floor else None}
    if search:
        summary.update(search=search, searched_final_uncertainty=searched[-1]["uncertainty_mean"],
                       searched_minutes_to_beat_greedy=first_minute_below(searched,
                                                                          baselines["greedy"]["uncertainty_mean"]))
    (out / "summary.json").write_text(json.dumps({"summary": summary, "rows": rows, "searched": searched,
                                                  "baselines": baselines}, indent=1) + "\n")
    if beats is None:
        print(f"the network did not beat greedy ({baselines['greedy']['uncertainty_mean']:.4f}) within the run")
    else:
        print(f"the network first beats greedy ({baselines['greedy']['uncertainty_mean']:.4f}) at minute {beats:g}")
    table = [{"minute": r["minute"], "updates": r.get("updates", ""), "U(t=T) mean": r["uncertainty_mean"],
              "U(t=T) std": r["uncertainty_std"], "RMSE": r["rmse_mean"], "collisions": r["collisions_mean"],
              "AER": r["aer_mean"]} for r in rows]
    table += [{"minute": f"{r['minute']} drl{search}", "updates": r.get("updates", ""),
               "U(t=T) mean": r["uncertainty_mean"], "U(t=T) std": r["uncertainty_std"], "RMSE": r["rmse_mean"],
               "collisions": r["collisions_mean"], "AER": r["aer_mean"]} for r in searched]
    table += [{"minute": name, "U(t=T) mean": b["uncertainty_mean"], "U(t=T) std": b.get("uncertainty_std", ""),
               "RMSE": b.get("rmse_mean", ""), "collisions": b.get("collisions_mean", ""),
               "AER": b.get("aer_mean", "")} for name, b in baselines.items()]
    table += [{"minute": "floor", "U(t=T) mean": floor}] if floor == floor else []
    return {f"lakefleet bench learning: {out}": table}


@contextlib.contextmanager
def one_thread():
    """Torch and the OpenMP/BLAS pools on one thread for the block (the evaluation runs one mission at a
    time; torch's own pool would spin a second thread per process)."""
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        torch.set_num_threads(before)


def run_scenarios(args):
    """The missions a run is evaluated on: ``--scenarios`` (default, validation or a file), in the model the
    run trains (``--set env.model=...``) where that differs from the file's."""
    from evaluation.scenarios import load_scenarios

    scenarios = load_scenarios(args.scenarios)
    model = _setting(args, "env.model")
    if model is not None and model != scenarios.model:
        scenarios = dataclasses.replace(scenarios, model=str(model))
    return scenarios


def floor_level(scenarios) -> float:
    """The floor's mean U over every mission of ``scenarios`` (its model), nan where there is none."""
    from evaluation.floor import load_floor

    floor = load_floor(scenarios, scenarios.model)
    return floor.mean() if floor is not None else float("nan")


def _setting(args, key: str) -> Any:
    from common.config import parse_overrides

    return parse_overrides(args.set).get(key)


def _title(run_dir: Path, scenarios, args) -> str:
    mode = "in-process trainer" if args.local else "lakefleet up"
    return f"{mode}, {scenarios.model} model, {len(scenarios.scenarios)} scenarios ({run_dir})"


def train(args, run_dir: Path) -> None:
    """Run the training command for ``args.minutes``, its output into ``run_dir/bench.log``."""
    seconds = args.minutes * 60.0
    settings = [f"keep_every_minutes={args.every}", *args.set]
    common = [arg for s in settings for arg in ("--set", s)] + (["--config", args.config] if args.config else [])
    if args.local:
        command = [sys.executable, "-m", "deploy.cli", "train", "--local", "--max-seconds", str(seconds),
                   "--episodes", str(10**9), "--threads", str(args.threads), "--out", str(run_dir),
                   "--rerun", "off", *common]
    else:
        command = [sys.executable, "-m", "deploy.cli", "up", "--duration", str(seconds), "--out", str(run_dir),
                   "--rerun", "off", *common]
    run_dir.mkdir(parents=True, exist_ok=True)
    print(f"training for {args.minutes:g} minutes: {' '.join(command[2:])}", flush=True)
    started = time.monotonic()
    with (run_dir / "bench.log").open("w") as log:
        code = subprocess.call(command, stdout=log, stderr=subprocess.STDOUT, env={**os.environ,
                                                                                    "PYTHONUNBUFFERED": "1"})
    if code != 0:
        raise CommandError(f"the training command failed with exit code {code}; see {run_dir / 'bench.log'}")
    print(f"trained for {(time.monotonic() - started) / 60:.1f} minutes", flush=True)


def kept_policies(run_dir: Path) -> list[tuple[float, Path]]:
    """The run's kept policies and, last, its final checkpoint (at the minute its training ended)."""
    from learner.checkpoint import latest_checkpoint, list_policies

    policies = list_policies(run_dir / "policies")
    final = latest_checkpoint(run_dir / "checkpoints")
    if final is not None:
        minute = _final_minute(run_dir)
        if not policies or not minute <= policies[-1][0] + 0.1:  # (a nan minute is kept too)
            policies.append((minute, final))
    return policies


def _final_minute(run_dir: Path) -> float:
    """Minutes of training at the final checkpoint: the last wall_seconds of metrics.csv."""
    try:
        with (run_dir / "metrics.csv").open() as f:
            rows = list(csv.DictReader(f))
        return round(float(rows[-1]["wall_seconds"]) / 60.0, 1)
    except (OSError, KeyError, IndexError, ValueError):
        return float("nan")


def evaluate_spec(spec: str, scenarios, model: str, rmse: bool = True) -> dict[str, Any]:
    """Mean and std of the final uncertainty, RMSE, AER and collisions of ``spec`` over the missions
    (``rmse=False``: without the GP regression of the field, several times faster; its RMSE is then nan)."""
    from evaluation.harness import run_mission
    from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA

    settings = dataclasses.asdict(scenarios.settings(model=model, track_rmse=rmse))
    results = [run_mission({"policy": spec, "index": k, "scenario": s.to_dict(), "settings": settings,
                            "offline_ga": dataclasses.asdict(DEFAULT_OFFLINE_GA),
                            "receding_ga": dataclasses.asdict(DEFAULT_RECEDING_GA)})
               for k, s in enumerate(scenarios.scenarios)]
    out: dict[str, Any] = {}
    for metric in ("uncertainty", "rmse", "aer", "collisions", "seconds"):
        values = np.array([float(r[metric]) for r in results])
        out[f"{metric}_mean"] = float(values.mean())
        out[f"{metric}_std"] = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    if spec.startswith("drl:"):
        from common.policy_file import load_policy

        out["updates"] = int(load_policy(spec[4:])["extra"].get("updates", -1))
    return out


def read_baselines(path: str | Path) -> dict[str, dict[str, float]]:
    """The ga / rh rows (and any others) of a ``lakefleet evaluate`` summary.csv."""
    rows = {}
    with Path(path).open() as f:
        for row in csv.DictReader(f):
            if row["policy"] in ("greedy", "rss") or re.fullmatch(r"drl\d*", row["policy"].split(":")[0]):
                continue  # measured here on the same missions
            rows[row["policy"]] = {k: float(v) for k, v in row.items() if k != "policy" and v not in ("", "nan")}
    return rows


def first_minute_below(rows: list[dict[str, Any]], level: float) -> float | None:
    for row in rows:
        if row["uncertainty_mean"] < level:
            return row["minute"]
    return None


def write_csv(path: Path, rows: list[dict[str, Any]], baselines: dict[str, dict[str, float]],
              searched: list[dict[str, Any]] | None = None, search: int = 0, floor: float = float("nan")) -> None:
    """One row per kept policy (``drl``, then ``drlH`` for ``searched``), then one per baseline; each with its
    ``gap_pct`` to ``floor`` (empty without one), and a ``floor`` row last where there is one."""
    from evaluation.floor import gap_pct

    def gap(u: float) -> Any:
        value = gap_pct(float(u), floor)
        return value if value == value else ""

    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["policy", "minute", "updates", "uncertainty_mean", "uncertainty_std", "rmse_mean",
                         "aer_mean", "collisions_mean", "gap_pct"])
        for name, group in (("drl", rows), (f"drl{search}", searched or [])):
            for r in group:
                writer.writerow([name, r["minute"], r.get("updates", ""), r["uncertainty_mean"],
                                 r["uncertainty_std"], r["rmse_mean"], r["aer_mean"], r["collisions_mean"],
                                 gap(r["uncertainty_mean"])])
        for name, b in baselines.items():
            writer.writerow([name, "", "", b["uncertainty_mean"], b.get("uncertainty_std", ""),
                             b.get("rmse_mean", ""), b.get("aer_mean", ""), b.get("collisions_mean", ""),
                             gap(b["uncertainty_mean"])])
        if floor == floor:
            writer.writerow(["floor", "", "", floor, "", "", "", "", 0.0])


def write_curve(path: Path, rows: list[dict[str, Any]], baselines: dict[str, dict[str, float]], label: str,
                title: str, searched: list[dict[str, Any]] | None = None, search: int = 0,
                floor: float = float("nan")) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minutes = np.array([r["minute"] for r in rows])
    mean = np.array([r["uncertainty_mean"] for r in rows])
    std = np.array([r["uncertainty_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(8, 4.8))
    ax.plot(minutes, mean, "o-", color="black", label=f"{label}: the run's policy, noise off")
    ax.fill_between(minutes, mean - std, mean + std, color="black", alpha=0.12)
    if searched:
        found = np.array([r["uncertainty_mean"] for r in searched])
        spread = np.array([r["uncertainty_std"] for r in searched])
        ax.plot(minutes, found, "s-", color="tab:orange", label=f"drl{search}: the same, searched {search} steps ahead")
        ax.fill_between(minutes, found - spread, found + spread, color="tab:orange", alpha=0.12)
    for name, b in baselines.items():
        colour, style = BASELINE_STYLE.get(name, ("tab:olive", "--"))
        ax.axhline(b["uncertainty_mean"], color=colour, linestyle=style, label=f"{name} {b['uncertainty_mean']:.4f}")
    if floor == floor:  # the best-known plans (evaluation.floor)
        ax.axhline(floor, color="black", linestyle="-", linewidth=2.0, alpha=0.6, label=f"floor {floor:.4f}")
    ax.set_xlabel("minutes of training (wall-clock)")
    ax.set_ylabel("final mean uncertainty U(t=T)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
