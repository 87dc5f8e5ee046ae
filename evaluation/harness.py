"""``lakefleet evaluate``: every policy on every scenario, the per-step log, the summary table and figures.

    lakefleet evaluate --policies rss,rw,ga,rh5,rh10,greedy,drl:PATH --scenarios FILE --out DIR [--workers N]
    python -m evaluation.harness ...        (the same)

A mission is one policy on one scenario, run to the end of the episode in a ``LakeEnv`` with
``track_rmse=True``, on one thread (one BLAS, OpenMP and torch thread: in this process with ``--workers 1``,
the default, and in each of ``--workers`` processes, spawn context, otherwise). Each mission's generator is
seeded from the policy's name and the scenario's index (``mission_seed``), so the same file gives the same
numbers whatever the number of workers.

Written to ``--out``:

``steps.csv``     one row per (policy, scenario, step), the quantities of the paper's public results:
                  ``policy,mission,step,cumulative_reward,uncertainty,distance,collisions,rmse`` = policy,
                  scenario index, step (0 = after reset), the return so far (sum of the env's scalar reward,
                  the mean over boats, up to this step: at the last step the mission's AER), mean uncertainty
                  over the whole grid (the paper's U), mean inter-boat distance (cells), the fleet's
                  collisions so far, RMSE of the GP regression of the field.
``paths.csv``     ``policy,mission,step,boat,row,col``: every boat's position at every step, continuous, in
                  cells of the map (``row`` from the top, ``col`` from the left; the boat samples cell
                  ``(floor(row), floor(col))``). The maps carry no scale in metres, so neither does this.
``summary.csv``   per policy, over the scenarios: mean and std (sample, ddof 1) of AER (the episode's return),
                  final uncertainty, distance (the episode's mean over its steps), final RMSE, collisions (per
                  mission) and seconds of compute per mission (the policy's own CPU time, planning and
                  acting, on the one thread that plays the mission: ``time.thread_time``, whatever
                  ``--workers``; ``wall_seconds_mean``: the same in wall-clock time;
                  ``mission_seconds_mean``: the whole mission's wall time, env steps and RMSE included).
                  Where a floor exists for the run's missions and model: ``floor_uncertainty_mean`` (the
                  floor's mean U over the missions the policy played) and ``gap_pct`` = 100 * (U mean / floor
                  mean - 1); empty otherwise.
``summary.md``    the same table in markdown (``paper.md`` beside Table 3 with ``--paper``); with a floor, a
                  ``floor`` row on top and a "gap to floor" column (also in the printed table).
``missions.json`` every mission's metrics and its policy's report (GA evaluations, fitness history).
``better-plans.json``  where a floor exists (``evaluation.floor``: the best-known plan of every mission, kept in
                  ``evaluation/floors/``) and a mission's played plan beats it (replayed, 0 collisions): the
                  best such plan of each mission, for ``lakefleet floor merge OUT/better-plans.json``.
``config.json``   the resolved settings of the run.
``paths.png``, ``curves.png``  the paper's Figs. 15 and 16.
``rerun/evaluate-0.rrd``  (``--rerun``, default save; see ``common.view``) every mission as it
                  finishes under ``evaluation/<policy>/<scenario>`` (maps, boats, paths, rewards) and the summary table:
                  ``lakefleet view OUT``.
"""

from __future__ import annotations

import argparse
import contextlib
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

from common import view as viz
from common.config import EnvSettings
from evaluation.tables import (
    floor_row,
    paper_markdown,
    print_summary,
    summary_markdown,
    write_outputs,
)

DEFAULT_POLICIES = "rss,rw,ga,rh5,rh10,greedy,lawnmower,sa"
# the policy specs (evaluation.policies.make_policy), as the commands' help lists them
POLICY_SPECS = ("rss, rw, ga, rhH (e.g. rh5, rh10), greedy, lawnmower, sa, saN (e.g. sa60), drl:PATH (a checkpoint "
                "or policy file), drl:pretrained (the shipped policy of the gp model), drl:pretrained-legacy (of "
                "the legacy model), drlH:SPEC (a drl: policy searched H steps ahead, e.g. drl5:pretrained)")
SCENARIOS_HELP = ("the missions: default (the 10 shipped ones), validation (20 shipped ones nothing was tuned on) "
                  "or a scenario file (JSON)")
COST = {"ga": 10.0, "rh10": 8.0, "rh5": 4.0, "lawnmower": 0.5}  # rough relative cost: long missions first


def plural(n: int, noun: str, plural_form: str | None = None) -> str:
    """``"1 mission"``, ``"3 missions"``: a count and its noun, for printed lines."""
    return f"{n} {noun if n == 1 else plural_form or noun + 's'}"


def mission_cost(spec: str) -> float:
    """A rough relative cost of one mission of ``spec`` (``saN``: about N, its budget in seconds)."""
    from planners.baselines import annealer_seconds

    seconds = annealer_seconds(spec)
    return float(seconds) if seconds is not None else COST.get(spec, 1.0)


def planner_budgets() -> dict[str, dict[str, Any]]:
    """The ``offline_ga`` / ``receding_ga`` entries of a mission task at the evaluation's default GA budgets
    (``planners.genetic.DEFAULT_OFFLINE_GA``, ``DEFAULT_RECEDING_GA``)."""
    from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA

    return {"offline_ga": dataclasses.asdict(DEFAULT_OFFLINE_GA),
            "receding_ga": dataclasses.asdict(DEFAULT_RECEDING_GA)}


def mission_seed(policy: str, index: int) -> int:
    """A stable seed for (policy, scenario index): CRC32 of ``"policy/index"``."""
    return zlib.crc32(f"{policy}/{index}".encode())


# ----------------------------------------------------------------------------------------------------------
# One mission (runs in a worker process; plain arguments in, plain values out).


def run_mission(task: dict[str, Any]) -> dict[str, Any]:
    """Run ``task["policy"]`` on one scenario, on one thread (``evaluation.policies.one_thread``). ``task``:
    policy spec, scenario index and dict, env settings dict, offline and receding GA settings dicts. The
    result's ``headings`` are the headings played, ``n_agents x n_steps`` ints (the layout of a floor file's
    plans and of the offline GA's plan); ``uncertainty_map`` the lake's uncertainty at the end ``(H, W)``."""
    from evaluation.policies import one_thread

    with contextlib.ExitStack() as scope:
        scope.enter_context(one_thread())
        return _play_mission(task, lambda: scope.enter_context(one_thread()))


def _play_mission(task: dict[str, Any], pin_torch: Callable[[], None]) -> dict[str, Any]:
    from common.config import env_settings
    from common.lake.env import LakeEnv
    from evaluation.policies import make_policy, policy_label
    from planners.genetic import GASettings

    started = time.perf_counter()
    settings = env_settings(**task["settings"])
    spec, index, scenario = task["policy"], int(task["index"]), task["scenario"]
    seed = mission_seed(policy_label(spec), index)  # two drl files play the same missions with the same seeds
    label = task.get("label") or policy_label(spec)
    rng = np.random.default_rng(seed)
    env = LakeEnv(settings=settings)
    obs, info = env.reset(seed=seed, options={"start": scenario["start"],
                                              "ground_truth_seed": scenario["ground_truth_seed"]})
    # the policy's compute: CPU seconds of this thread, which plays it on one thread (robust to other
    # processes sharing the cores, and to this process's other threads: a recording's, a progress bar's)
    cpu, wall = time.thread_time(), time.perf_counter()
    policy = make_policy(spec, settings, GASettings(**task["offline_ga"]), GASettings(**task["receding_ga"]))
    pin_torch()  # a network policy may have imported torch just now: one thread for it too
    policy.reset(env, rng)
    seconds, wall_seconds = time.thread_time() - cpu, time.perf_counter() - wall
    log: dict[str, list] = {"reward": [0.0], "uncertainty": [info["mean_uncertainty"]],
                            "water_uncertainty": [info["water_uncertainty"]], "distance": [info["distance"]],
                            "collisions": [int(info["collisions"].sum())], "rmse": [info.get("rmse", np.nan)]}
    positions = [info["positions"].tolist()]
    # the viewer's frames: the map after every step (float16 is plenty for a colour), the boats' rewards
    frames = {"uncertainty": [env.uncertainty.astype(np.float16)], "rewards": [],
              "ground_truth": env.ground_truth} if task.get("rerun") else None
    total = 0.0
    played: list[list[int]] = []
    while True:
        cpu, wall = time.thread_time(), time.perf_counter()
        headings = policy.act(env, obs)
        seconds += time.thread_time() - cpu
        wall_seconds += time.perf_counter() - wall
        played.append([int(h) for h in np.asarray(headings).reshape(-1)])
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
        "uncertainty_map": env.uncertainty.astype(np.float32),
        "headings": [list(boat) for boat in zip(*played, strict=True)],
    }


def _init_worker() -> None:
    from evaluation.policies import pin_one_thread

    pin_one_thread()


_SINGLE_THREAD = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                  "MKL_NUM_THREADS": "1"}


def run_missions(tasks: list[dict[str, Any]], workers: int, progress: bool = True,
                 on_result: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Run the missions, longest first, over ``workers`` processes (1: in this process), each on one thread,
    with a progress bar; ``on_result`` sees each result as it arrives."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    order = sorted(range(len(tasks)), key=lambda k: -mission_cost(tasks[k]["policy"]))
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
            from evaluation.policies import one_thread

            with one_thread():  # as a worker process is: one thread (and one scan of the BLAS pools)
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA

    parser.add_argument("--policies", default=DEFAULT_POLICIES, metavar="SPEC,...",
                        help=f"comma-separated policies: {POLICY_SPECS}")
    parser.add_argument("--scenarios", default=None, metavar="default|validation|FILE",
                        help=f"{SCENARIOS_HELP} (default: default)")
    parser.add_argument("--map", default=None, metavar="MAP",
                        help="draw the missions on this lake instead of reading a scenario file: a built-in map, "
                             "generated:SEED, a heldout-K lake, a map file or an imported map folder "
                             "(default: the scenario file's)")
    parser.add_argument("--agents", type=int, default=None, metavar="N",
                        help="with drawn missions: boats in the fleet (default: 4)")
    parser.add_argument("--missions", type=int, default=None, metavar="K",
                        help="with drawn missions: how many (default: 10)")
    parser.add_argument("--seed", type=int, default=None, metavar="S",
                        help=f"with drawn missions: the generator's seed (default: {DRAW_SEED})")
    parser.add_argument("--budget", default=None, metavar="CELLS|METRESm",
                        help="with drawn missions: each boat's distance budget, in cells, or in metres with an m "
                             "suffix on a georeferenced map (default: the paper's 100 cells scaled with the "
                             "lake, common.lake.maps.default_budget)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory")
    parser.add_argument("--workers", type=int, default=1, help="missions in parallel (processes)")
    parser.add_argument("--model", choices=("gp", "legacy"), default=None,
                        help="the uncertainty model (default: the scenario file's)")
    parser.add_argument("--paper", action="store_true",
                        help="print (and write paper.md) the paper's Table 3 beside ours")
    parser.add_argument("--limit", type=int, default=None, metavar="N",
                        help="only the first N missions (default: all of them)")
    parser.add_argument("--figure-scenario", type=int, default=0, metavar="K",
                        help="the mission paths.png draws: an index among the missions played")
    parser.add_argument("--ga-population", type=int, default=DEFAULT_OFFLINE_GA.population,
                        help="population of the offline GA (ga)")
    parser.add_argument("--ga-generations", type=int, default=DEFAULT_OFFLINE_GA.generations,
                        help="generations of the offline GA (ga)")
    parser.add_argument("--rh-population", type=int, default=DEFAULT_RECEDING_GA.population,
                        help="population of the receding-horizon GA (rhH), every step")
    parser.add_argument("--rh-generations", type=int, default=DEFAULT_RECEDING_GA.generations,
                        help="generations of the receding-horizon GA (rhH), every step")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--floors", metavar="DIR", default=None,
                        help="floor directory (default: $LAKEFLEET_FLOORS, else evaluation/floors): the gap to "
                             "the best-known plans")
    viz.add_rerun_arguments(parser, every=False)


def run(args: argparse.Namespace) -> int:
    from common.lake.maps import load_map
    from evaluation.floor import load_floor, mission_set, set_name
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
    scenario_file, drawn_name = drawn_missions(args)
    if scenario_file is None:
        scenario_file = load_scenarios(args.scenarios)
    settings = scenario_file.settings(model=args.model, track_rmse=True)
    scenarios = list(scenario_file.scenarios)
    if args.limit is not None:
        if args.limit < 1:
            raise ValueError(f"limit: must be >= 1 (got {args.limit})")
        scenarios = scenarios[: args.limit]
    if not 0 <= args.figure_scenario < len(scenarios):  # else no paths.png, and no word of why
        raise ValueError(f"--figure-scenario: must be a scenario index in [0, {len(scenarios)}) of the "
                         f"{plural(len(scenarios), 'scenario')} played, got {args.figure_scenario}")
    missions = mission_set(scenario_file, args.model, name=drawn_name or set_name(args.scenarios))
    floor = load_floor(missions, floors=getattr(args, "floors", None))  # a damaged floor file: refused here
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
    tasks = mission_tasks(specs, labels, scenarios, settings, offline, receding, rerun=bool(recorder))
    nav = load_map(settings.map)
    config = {"policies": specs, "scenarios": str(args.scenarios or "default"), "n_scenarios": len(scenarios),
              "settings": dataclasses.asdict(settings), "offline_ga": dataclasses.asdict(offline),
              "receding_ga": dataclasses.asdict(receding), "workers": args.workers}
    (out / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    start = time.perf_counter()
    results = run_missions(tasks, args.workers, progress=not args.quiet,
                           on_result=lambda result: log_mission(recorder, result, nav))
    title = (f"{settings.model} model, {plural(len(scenarios), 'scenario')}, {plural(settings.n_agents, 'boat')} "
             f"on {settings.map}")
    summary = write_outputs(out, results, labels, nav, args.figure_scenario, title, floor)
    on_top = floor_row(floor, list(range(len(scenarios))))
    viz.log_summary_text(recorder, f"## {title}\n\n{summary_markdown(summary, on_top)}")
    recorder.close()
    if args.paper:
        (out / "paper.md").write_text(paper_markdown(summary) + "\n")
    print_summary(summary, title, args.paper, on_top)
    write_better_plans(out, results, missions, floor, getattr(args, "command_line", None))
    print(f"{plural(len(results), 'mission')} in {time.perf_counter() - start:.1f} s; wrote {out}")
    return 0


DRAW_SEED = 2022


def drawn_missions(args: argparse.Namespace) -> tuple[Any, str | None]:
    """The missions ``--map/--agents/--missions/--seed/--budget`` ask for (``evaluation.scenarios.draw_missions``)
    and the mission set's name, or ``(None, None)`` when none of them is given (the scenario file is played)."""
    from evaluation.scenarios import draw_missions

    asked = [name for name in ("map", "agents", "missions", "seed", "budget") if getattr(args, name, None) is not None]
    if not asked:
        return None, None
    if args.scenarios is not None:
        raise ValueError(f"--{asked[0]}: draws missions; leave out --scenarios (a file of fixed missions)")
    map_name = args.map or EnvSettings.map
    agents = EnvSettings.n_agents if args.agents is None else args.agents
    count = 10 if args.missions is None else args.missions
    seed = DRAW_SEED if args.seed is None else args.seed
    drawn = draw_missions(map_name, agents, count, seed, budget=args.budget, model=args.model or "gp")
    return drawn, f"drawn-{Path(map_name).stem}-{agents}-{count}-{seed}"


def mission_tasks(specs: list[str], labels: list[str], scenarios: list[Any], settings: EnvSettings,
                  offline: Any, receding: Any, rerun: bool = False) -> list[dict[str, Any]]:
    """The ``run_mission`` tasks of every (policy, scenario)."""
    return [{"policy": spec, "label": label, "index": k, "scenario": scenario.to_dict(),
             "settings": dataclasses.asdict(settings), "offline_ga": dataclasses.asdict(offline),
             "receding_ga": dataclasses.asdict(receding), "rerun": rerun}
            for spec, label in zip(specs, labels, strict=True) for k, scenario in enumerate(scenarios)]


def write_better_plans(out: Path, results: list[dict[str, Any]], missions: Any, floor: Any,
                       command: str | None = None) -> Path | None:
    """Where a floor exists: ``OUT/better-plans.json`` with each mission's best played plan that beats it
    (replayed, 0 collisions), and one line naming the merge command; None (and no file) otherwise."""
    from evaluation.floor import candidates_from_results, command_line, write_candidates

    path = out / "better-plans.json"
    path.unlink(missing_ok=True)  # an earlier run's file in the same directory is not this run's
    if floor is None:
        return None
    candidates = candidates_from_results(results, missions, floor, command or command_line())
    if not candidates:
        return None
    write_candidates(path, missions, candidates)
    beat = "1 mission's plan beats" if len(candidates) == 1 else f"{len(candidates)} missions' plans beat"
    print(f"{beat} the floor ({floor.path.name}): "
          f"lakefleet floor merge {path}")
    return path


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
    import shlex

    args.command_line = shlex.join(["python", "-m", "evaluation.harness", *(sys.argv[1:] if argv is None else argv)])
    try:
        return run(args)
    except ValueError as err:
        print(f"lakefleet evaluate: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())


def baseline_levels(settings: EnvSettings, missions: int = 3,
                    policies: tuple[str, ...] = ("greedy", "rss")) -> dict[str, Any]:
    """What the cheap planners reach on the run's own lake: ``policy -> mean final uncertainty`` over
    ``missions`` random open-water starts of ``settings``, without the RMSE
    regression (``scenarios.missions_for``: on the default lake and fleet the first shipped default missions,
    so the numbers match ``lakefleet evaluate``'s). ``lakefleet up`` computes them once at start, for its
    progress line."""
    from evaluation.scenarios import missions_for

    values = {**dataclasses.asdict(settings), "track_rmse": False}  # a mission task: a plain dict
    starts = [mission for _, mission in missions_for(values["map"], values["n_agents"], missions)]
    ga = planner_budgets()
    out: dict[str, Any] = {"missions": len(starts)}
    from evaluation.policies import one_thread

    with one_thread():
        for policy in policies:
            results = [run_mission({"policy": policy, "index": k, "scenario": start, "settings": values, **ga})
                       for k, start in enumerate(starts)]
            out[policy] = float(np.mean([r["uncertainty"] for r in results]))
    return out


def floor_level(settings: EnvSettings, missions: int = 3, floors: str | Path | None = None) -> float | None:
    """The floor's mean final uncertainty (``evaluation.floor``: the best-known plans) over the first
    ``missions`` of the shipped default missions, the ones ``baseline_levels`` plays on the default lake and
    fleet; None where no floor file is for those missions under ``settings`` (another lake, fleet, model or
    setting)."""
    from evaluation.floor import load_floor, mission_digest, mission_set

    default = mission_set(None, settings.model)
    if mission_digest(settings, default.starts) != default.digest:
        return None
    floor = load_floor(default, floors=floors)
    if floor is None:
        return None
    value = floor.mean(range(min(missions, len(floor.starts))))
    return value if math.isfinite(value) else None
