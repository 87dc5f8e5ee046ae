"""``lakefleet evaluate``: every policy on every scenario, the per-step log, the summary table and figures.

    lakefleet evaluate --policies rss,rw,ga,rh5,rh10,greedy,drl:PATH --scenarios FILE --out DIR [--workers N]
    python -m evaluation.harness ...        (the same)

A mission is one policy on one scenario, run to the end of the episode in a ``LakeEnv`` with
``track_rmse=True``. Missions run in parallel over ``--workers`` processes (spawn context; one BLAS, numba
and torch thread each). Each mission's generator is seeded from the policy's name and the scenario's index
(``mission_seed``), so the same file gives the same numbers whatever the number of workers.

Written to ``--out``:

``steps.csv``     one row per (policy, scenario, step), the columns of the paper's public results:
                  ``Algorithm,Run,Step,Mean Reward,Uncertainty,Distance,Collisions,RMSE`` = policy, scenario
                  index, step (0 = after reset), accumulated reward (sum of the env's scalar reward, the mean
                  over boats), mean uncertainty over the whole grid (the paper's U), mean inter-boat
                  distance, the fleet's collisions so far, RMSE of the GP regression of the field.
``paths.csv``     ``Algorithm,Run,Step,Boat,Row,Col``: every boat's position at every step.
``summary.csv``   per policy, over the scenarios: mean and std (sample, ddof 1) of AER (the episode's return),
                  final uncertainty, distance (the episode's mean over its steps), final RMSE, collisions (per
                  mission) and seconds of compute per mission (the policy's own CPU time, planning and
                  acting, one thread; ``wall_seconds_mean``: the same in wall-clock time;
                  ``mission_seconds_mean``: the whole mission's wall time, env steps and RMSE included).
``summary.md``    the same table in markdown (``paper.md`` beside Table 3 with ``--paper``).
``missions.json`` every mission's metrics and its policy's report (GA evaluations, fitness history).
``config.json``   the resolved settings of the run.
``paths.png``, ``curves.png``  the paper's Figs. 15 and 16.
``rerun/evaluate-0.rrd``  (``--rerun``, default save; see ``common.runtime.recording``) every mission as it
                  finishes under ``evaluation/<policy>/<scenario>`` (maps, boats, paths, rewards) and the summary table:
                  ``lakefleet view OUT``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.config import EnvSettings
from common.runtime import recording as viz

STEP_COLUMNS = ("Algorithm", "Run", "Step", "Mean Reward", "Uncertainty", "Distance", "Collisions", "RMSE")
PATH_COLUMNS = ("Algorithm", "Run", "Step", "Boat", "Row", "Col")
SUMMARY_COLUMNS = ("policy", "aer_mean", "aer_std", "uncertainty_mean", "uncertainty_std", "distance_mean",
                   "distance_std", "rmse_mean", "rmse_std", "collisions_mean", "seconds_mean", "seconds_std",
                   "collisions_std", "wall_seconds_mean", "mission_seconds_mean", "water_uncertainty_mean",
                   "missions")
MISSION_METRICS = ("aer", "uncertainty", "distance", "rmse", "collisions", "seconds")
DEFAULT_POLICIES = "rss,rw,ga,rh5,rh10,greedy"
COST = {"ga": 10.0, "rh10": 8.0, "rh5": 4.0}  # rough relative cost, to start the long missions first


def mission_seed(policy: str, index: int) -> int:
    """A stable seed for (policy, scenario index): CRC32 of ``"policy/index"``."""
    return zlib.crc32(f"{policy}/{index}".encode())


# ----------------------------------------------------------------------------------------------------------
# One mission (runs in a worker process; plain arguments in, plain values out).


def run_mission(task: dict[str, Any]) -> dict[str, Any]:
    """Run ``task["policy"]`` on one scenario. ``task``: policy spec, scenario index and dict, env settings
    dict, offline and receding GA settings dicts."""
    from common.config import env_settings
    from common.lake.env import LakeEnv
    from evaluation.genetic import GASettings
    from evaluation.policies import make_policy, policy_label

    started = time.perf_counter()
    settings = env_settings(**task["settings"])
    spec, index, scenario = task["policy"], int(task["index"]), task["scenario"]
    seed = mission_seed(policy_label(spec), index)  # two drl files play the same missions with the same seeds
    label = task.get("label") or policy_label(spec)
    rng = np.random.default_rng(seed)
    env = LakeEnv(settings=settings)
    obs, info = env.reset(seed=seed, options={"start": scenario["start"],
                                              "ground_truth_seed": scenario["ground_truth_seed"]})
    # the policy's compute: CPU seconds of this process (robust to other processes sharing the cores)
    cpu, wall = time.process_time(), time.perf_counter()
    policy = make_policy(spec, settings, GASettings(**task["offline_ga"]), GASettings(**task["receding_ga"]))
    policy.reset(env, rng)
    seconds, wall_seconds = time.process_time() - cpu, time.perf_counter() - wall
    log: dict[str, list] = {"reward": [0.0], "uncertainty": [info["mean_uncertainty"]],
                            "water_uncertainty": [info["water_uncertainty"]], "distance": [info["distance"]],
                            "collisions": [int(info["collisions"].sum())], "rmse": [info.get("rmse", np.nan)]}
    positions = [info["positions"].tolist()]
    # the viewer's frames: the map after every step (float16 is plenty for a colour), the boats' rewards
    frames = {"uncertainty": [env.uncertainty.astype(np.float16)], "rewards": [],
              "ground_truth": env.ground_truth} if task.get("rerun") else None
    total = 0.0
    while True:
        cpu, wall = time.process_time(), time.perf_counter()
        headings = policy.act(env, obs)
        seconds += time.process_time() - cpu
        wall_seconds += time.perf_counter() - wall
        obs, reward, terminated, truncated, info = env.step(headings)
        total += reward
        log["reward"].append(total)
        for key, value in (("uncertainty", info["mean_uncertainty"]), ("water_uncertainty",
                           info["water_uncertainty"]), ("distance", info["distance"]),
                           ("collisions", int(info["collisions"].sum())), ("rmse", info.get("rmse", np.nan))):
            log[key].append(value)
        positions.append(info["positions"].tolist())
        if frames is not None:
            frames["uncertainty"].append(env.uncertainty.astype(np.float16))
            frames["rewards"].append(info["rewards"].copy())
        if terminated or truncated:
            break
    return {
        "policy": label, "spec": spec, "index": index, "name": scenario.get("name", ""),
        "aer": total, "uncertainty": log["uncertainty"][-1],
        "water_uncertainty": log["water_uncertainty"][-1],
        "distance": float(np.mean(log["distance"][1:])), "rmse": log["rmse"][-1],
        "collisions": log["collisions"][-1], "steps": len(log["reward"]) - 1, "terminated": bool(terminated),
        "seconds": seconds, "wall_seconds": wall_seconds, "mission_seconds": time.perf_counter() - started,
        "log": log, "positions": positions, "report": policy.report(), "frames": frames,
    }


def _init_worker() -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


_SINGLE_THREAD = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                  "MKL_NUM_THREADS": "1"}


def run_missions(tasks: list[dict[str, Any]], workers: int, progress: bool = True,
                 on_result: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run the missions, longest first, over ``workers`` processes (1: in this process), with a progress
    bar; ``on_result`` sees each result as it arrives."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    order = sorted(range(len(tasks)), key=lambda k: -COST.get(tasks[k]["policy"], 1.0))
    ordered = [tasks[k] for k in order]
    results: list[dict[str, Any]] = []
    columns = (TextColumn("[bold]evaluate"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.description}"))
    with Progress(*columns, disable=not progress, transient=False) as bar:
        job = bar.add_task("", total=len(tasks))

        def done(result: dict[str, Any]) -> None:
            results.append(result)
            if on_result is not None:
                on_result(result)
            line = (f"{result['policy']} #{result['index']}: AER {result['aer']:.2f}, "
                    f"{result['seconds']:.1f} s of compute")
            bar.update(job, advance=1, description=line)
            if not progress:  # no bar (a log file): one line per mission instead
                print(f"[{len(results)}/{len(tasks)}] {line}", flush=True)

        if workers <= 1:
            for task in ordered:
                done(run_mission(task))
        else:
            import multiprocessing

            saved = {key: os.environ.get(key) for key in _SINGLE_THREAD}
            os.environ.update(_SINGLE_THREAD)  # the spawned workers inherit these before numba starts
            try:
                pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)
            finally:
                for key, value in saved.items():
                    if value is None:
                        os.environ.pop(key, None)
                    else:
                        os.environ[key] = value
            with pool:
                for result in pool.imap_unordered(run_mission, ordered, chunksize=1):
                    done(result)
    return results


# ----------------------------------------------------------------------------------------------------------
# Tables.


def _std(values: list[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def summarise(results: list[dict[str, Any]], policies: list[str]) -> list[dict[str, Any]]:
    """One row per policy (in ``policies`` order) with the ``SUMMARY_COLUMNS``."""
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
        rows.append(row)
    return rows


def summary_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| policy | AER | U(t=T) | distance | RMSE | collisions | seconds / mission |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['policy']} | {r['aer_mean']:.2f} ± {r['aer_std']:.2f} | "
                     f"{r['uncertainty_mean']:.4f} ± {r['uncertainty_std']:.4f} | "
                     f"{r['distance_mean']:.2f} ± {r['distance_std']:.2f} | "
                     f"{r['rmse_mean']:.4f} ± {r['rmse_std']:.4f} | {r['collisions_mean']:.1f} | "
                     f"{r['seconds_mean']:.2f} |")
    return "\n".join(lines)


def _write_csv(path: Path, header: tuple[str, ...], rows: list[list[Any]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def _number(x: float) -> str:
    return repr(float(x)) if math.isfinite(float(x)) else "nan"


def write_outputs(out: Path, results: list[dict[str, Any]], policies: list[str], nav: np.ndarray,
                  figure_scenario: int, title: str) -> list[dict[str, Any]]:
    """Write every file of the module docstring; return the summary rows."""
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
    summary = summarise(results, policies)
    summary_rows = [[row["policy"]] + [_number(row[c]) if c != "missions" else row[c]
                                       for c in SUMMARY_COLUMNS[1:]] for row in summary]
    _write_csv(out / "summary.csv", SUMMARY_COLUMNS, summary_rows)
    (out / "summary.md").write_text(summary_markdown(summary) + "\n")
    missions = [{k: v for k, v in r.items() if k not in ("log", "positions", "frames")} for r in results]
    (out / "missions.json").write_text(json.dumps(missions, indent=1) + "\n")
    on_scenario = {r["policy"]: np.asarray(r["positions"]) for r in results if r["index"] == figure_scenario}
    if on_scenario:
        plot_paths(nav, on_scenario, out / "paths.png", title=f"{title}: scenario {figure_scenario}")
    curves = {p: {key: np.array([r["log"][key] for r in results if r["policy"] == p]) for key in
                  ("uncertainty", "rmse")} for p in policies if any(r["policy"] == p for r in results)}
    curves = {p: c for p, c in curves.items() if len({len(x) for x in c["uncertainty"]}) == 1}
    if curves:
        plot_curves(curves, out / "curves.png", title=title)
    return summary


def print_summary(rows: list[dict[str, Any]], title: str, paper: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 150)  # a log file gets the whole table
    table = Table(title=title)
    for name in ("policy", "AER", "U(t=T)", "distance", "RMSE", "collisions", "s / mission"):
        table.add_column(name, justify="left" if name == "policy" else "right")
    for r in rows:
        table.add_row(r["policy"], f"{r['aer_mean']:.2f} ± {r['aer_std']:.2f}",
                      f"{r['uncertainty_mean']:.4f} ± {r['uncertainty_std']:.4f}",
                      f"{r['distance_mean']:.2f} ± {r['distance_std']:.2f}",
                      f"{r['rmse_mean']:.4f} ± {r['rmse_std']:.4f}", f"{r['collisions_mean']:.1f}",
                      f"{r['seconds_mean']:.2f}")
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from evaluation.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA

    parser.add_argument("--policies", default=DEFAULT_POLICIES,
                        help=f"comma-separated: rss, rw, ga, rhH (e.g. rh5), greedy, drl:PATH "
                             f"(default {DEFAULT_POLICIES})")
    parser.add_argument("--scenarios", default=None, help="scenario file (default: the 10 shipped missions)")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--workers", type=int, default=1, help="missions in parallel (processes; default 1)")
    parser.add_argument("--model", choices=("gp", "legacy"), default=None,
                        help="override the file's uncertainty model")
    parser.add_argument("--paper", action="store_true",
                        help="print (and write paper.md) the paper's Table 3 beside ours")
    parser.add_argument("--limit", type=int, default=None, help="only the first N scenarios")
    parser.add_argument("--figure-scenario", type=int, default=0, help="scenario of the paths figure")
    parser.add_argument("--ga-population", type=int, default=DEFAULT_OFFLINE_GA.population)
    parser.add_argument("--ga-generations", type=int, default=DEFAULT_OFFLINE_GA.generations)
    parser.add_argument("--rh-population", type=int, default=DEFAULT_RECEDING_GA.population)
    parser.add_argument("--rh-generations", type=int, default=DEFAULT_RECEDING_GA.generations)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    viz.add_rerun_arguments(parser, every=False)


def run(args: argparse.Namespace) -> int:
    from common.lake.maps import load_map
    from evaluation.policies import (
        DEFAULT_OFFLINE_GA,
        DEFAULT_RECEDING_GA,
        check_spec,
        make_policy,
        network_spec,
        policy_labels,
    )
    from evaluation.scenarios import load_scenarios

    specs = [p.strip() for p in args.policies.split(",") if p.strip()]
    if not specs:
        raise ValueError("policies: none given")
    for spec in specs:
        check_spec(spec)
    labels = policy_labels(specs)
    if args.workers < 1:
        raise ValueError(f"workers: must be >= 1 (got {args.workers})")
    scenario_file = load_scenarios(args.scenarios)
    settings = scenario_file.settings(model=args.model, track_rmse=True)
    scenarios = list(scenario_file.scenarios)
    if args.limit is not None:
        if args.limit < 1:
            raise ValueError(f"limit: must be >= 1 (got {args.limit})")
        scenarios = scenarios[: args.limit]
    offline = dataclasses.replace(DEFAULT_OFFLINE_GA, population=args.ga_population,
                                  generations=args.ga_generations)
    receding = dataclasses.replace(DEFAULT_RECEDING_GA, population=args.rh_population,
                                   generations=args.rh_generations)
    for spec in specs:  # a policy file that cannot play these missions is refused before anything is written
        if network_spec(spec):
            make_policy(spec, settings, offline, receding)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recorder = viz.open_recording(getattr(args, "rerun", "off"), out, "evaluate", 0)
    recorder.send_layout(viz.layout(missions=[(label, k) for label in labels for k in range(len(scenarios))],
                                    training=False))
    viz.log_colour_bars(recorder)
    tasks = [{"policy": spec, "label": label, "index": k, "scenario": scenario.to_dict(),
              "settings": dataclasses.asdict(settings), "offline_ga": dataclasses.asdict(offline),
              "receding_ga": dataclasses.asdict(receding), "rerun": bool(recorder)}
             for spec, label in zip(specs, labels, strict=True) for k, scenario in enumerate(scenarios)]
    nav = load_map(settings.map)
    config = {"policies": specs, "scenarios": str(args.scenarios or "default"), "n_scenarios": len(scenarios),
              "settings": dataclasses.asdict(settings), "offline_ga": dataclasses.asdict(offline),
              "receding_ga": dataclasses.asdict(receding), "workers": args.workers}
    (out / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    start = time.perf_counter()
    results = run_missions(tasks, args.workers, progress=not args.quiet,
                           on_result=lambda result: log_mission(recorder, result, nav))
    title = f"{settings.model} model, {len(scenarios)} scenarios, {settings.n_agents} boats on {settings.map}"
    summary = write_outputs(out, results, labels, nav, args.figure_scenario, title)
    viz.log_summary_text(recorder, f"## {title}\n\n{summary_markdown(summary)}")
    recorder.close()
    if args.paper:
        (out / "paper.md").write_text(paper_markdown(summary) + "\n")
    print_summary(summary, title, args.paper)
    print(f"{len(results)} missions in {time.perf_counter() - start:.1f} s; wrote {out}")
    return 0


def log_mission(recorder: viz.Recorder, result: dict[str, Any], nav: np.ndarray) -> None:
    """One finished mission into the Rerun recording (when its frames were kept)."""
    frames = result.get("frames")
    if not recorder or frames is None:
        return
    viz.log_mission(recorder, result["policy"], result["index"], nav, np.asarray(frames["uncertainty"]),
                    np.asarray(result["positions"]), np.asarray(frames["rewards"]), frames["ground_truth"],
                    {key: result[key] for key in ("aer", "uncertainty", "rmse", "collisions")})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lakefleet evaluate", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as err:
        print(f"lakefleet evaluate: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())


def baseline_levels(settings: EnvSettings, missions: int = 3, policies: tuple[str, ...] = ("greedy", "rss"),
                    seed: int = 0) -> dict[str, Any]:
    """What the cheap planners reach on the run's own lake: ``policy -> mean final uncertainty`` over
    ``missions`` random open-water starts of ``settings``, without the RMSE
    regression. The default lake and fleet use the first missions of the shipped default scenarios, so the
    numbers match ``lakefleet evaluate``'s. ``lakefleet up`` computes them once at start, for its progress line."""
    from evaluation.scenarios import default_scenarios, load_scenarios

    values = {**dataclasses.asdict(settings), "track_rmse": False}  # a mission task: a plain dict
    if values.get("map") == EnvSettings.map and values.get("n_agents") == EnvSettings.n_agents:
        starts = [s.to_dict() for s in load_scenarios(None).scenarios[:missions]]
    else:
        starts = default_scenarios(missions, seed, values["map"], values["n_agents"])["scenarios"]
    ga = {"offline_ga": {}, "receding_ga": {}}
    out: dict[str, Any] = {"missions": len(starts)}
    for policy in policies:
        results = [run_mission({"policy": policy, "index": k, "scenario": start, "settings": values, **ga})
                   for k, start in enumerate(starts)]
        out[policy] = float(np.mean([r["uncertainty"] for r in results]))
    return out
