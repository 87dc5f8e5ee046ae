"""``lakefleet floor show | merge | improve`` (registered in ``deploy/cli.py``): the floor's commands, over
``evaluation.floor`` (the files, the judge, merging) and ``evaluation.harness`` (``improve`` plays missions)."""

from __future__ import annotations

from typing import Any

from evaluation.floor import (
    FLOORS_ENV,
    candidates_from_results,
    command_line,
    floors_dir,
    load_floor,
    merge,
    mission_set,
    read_candidates,
    set_name,
)

FLOOR_EXAMPLES = {
    "show": ["lakefleet floor show", "lakefleet floor show --scenarios validation --model legacy"],
    "merge": ["lakefleet floor merge runs/eval/better-plans.json",
              "lakefleet floor merge runs/a/better-plans.json runs/b/better-plans.json"],
    "improve": ["lakefleet floor improve --policy sa600 --model legacy --workers 2",
                "lakefleet floor improve --policy sa60 --scenarios validation --model gp --limit 5",
                "lakefleet floor improve --policy greedy --floors /tmp/floors   # a floor directory of one's own"],
}


def add_arguments(parser: Any, command: str) -> None:
    """The options of ``lakefleet floor COMMAND``."""
    if command == "merge":
        parser.add_argument("files", nargs="+", metavar="FILE", help="better-plans.json files (lakefleet evaluate)")
    else:
        if command == "improve":
            parser.add_argument("--policy", required=True, metavar="SPEC",
                                help="the planner: sa, saN (N seconds a mission), ga, greedy, ... "
                                     "(evaluation.policies.make_policy)")
        parser.add_argument("--scenarios", default=None, metavar="default|validation|FILE",
                            help="the mission set: default (the 10 shipped missions), validation (20 shipped ones "
                                 "nothing was tuned on) or a scenario file (default: default)")
        parser.add_argument("--model", choices=("gp", "legacy"), default=None,
                            help="the uncertainty model (default: the scenario file's)")
        if command == "improve":
            parser.add_argument("--workers", type=int, default=1, metavar="N", help="missions in parallel (processes)")
            parser.add_argument("--limit", type=int, default=None, metavar="N",
                                help="only the first N missions (default: all of them)")
            parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--floors", metavar="DIR", default=None,
                        help=f"floor directory (default: ${FLOORS_ENV}, else evaluation/floors)")


def _scenario_file(args: Any) -> Any:
    from evaluation.scenarios import load_scenarios

    return load_scenarios(args.scenarios)


def show(args: Any) -> int:
    """Print every mission's floor U, who found it and when, and the mean."""
    scenario_file = _scenario_file(args)
    missions = mission_set(scenario_file, args.model, name=set_name(args.scenarios))
    floor = load_floor(missions, floors=args.floors)
    where = floors_dir(args.floors)
    if floor is None:
        count = f"{len(missions.starts)} mission{'' if len(missions.starts) == 1 else 's'}"
        print(f"no floor for {missions.name} ({missions.model} model, {count}, "
              f"{missions.digest[:19]}) in {where}; make one: lakefleet floor improve --policy SPEC "
              f"--scenarios {args.scenarios or 'default'} --model {missions.model}")
        return 0
    print(f"floor of {missions.name}, {missions.model} model: {floor.path}")
    print(f"{'mission':>7}  {'name':<14} {'U(t=T)':>10}  {'found by':<16} date")
    for k, scenario in enumerate(scenario_file.scenarios):
        plan = floor.plans.get(k)
        if plan is None:
            print(f"{k:>7}  {scenario.name:<14} {'-':>10}  (no plan)")
        else:
            print(f"{k:>7}  {scenario.name:<14} {plan.uncertainty:>10.6f}  {plan.found_by:<16} {plan.date}")
    covered = sorted(floor.plans)
    if len(covered) == len(missions.starts):
        print(f"mean U(t=T) {floor.mean():.6f} over {len(covered)} mission{'' if len(covered) == 1 else 's'}")
    else:
        print(f"mean U(t=T) {floor.mean(covered):.6f} over the {len(covered)} of {len(missions.starts)} "
              f"missions with a plan" if covered else "no mission has a plan")
    return 0


def merge_files(args: Any) -> int:
    """Merge ``better-plans.json`` files into the floor files; every file is read before anything is written."""
    candidates = [c for path in args.files for c in read_candidates(path)]
    report = merge(candidates, floors=args.floors)
    for line in report.lines():
        print(line)
    return 0


def improve(args: Any) -> int:
    """Run ``--policy`` on the missions and merge every plan that beats the floor (made when there is none)."""
    from evaluation import harness
    from evaluation.policies import (
        DEFAULT_OFFLINE_GA,
        DEFAULT_RECEDING_GA,
        check_spec,
        make_policy,
        network_spec,
        policy_label,
    )

    spec = args.policy.strip()
    check_spec(spec)
    if args.workers < 1:
        raise ValueError(f"workers: must be >= 1 (got {args.workers})")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"limit: must be >= 1 (got {args.limit})")
    scenario_file = _scenario_file(args)
    missions = mission_set(scenario_file, args.model, name=set_name(args.scenarios))
    floor = load_floor(missions, floors=args.floors)
    settings = scenario_file.settings(model=args.model, track_rmse=False)
    if network_spec(spec):  # a policy file that cannot play these missions is refused before anything runs
        make_policy(spec, settings)
    scenarios = list(scenario_file.scenarios)[: args.limit]
    tasks = harness.mission_tasks([spec], [policy_label(spec)], scenarios, settings, DEFAULT_OFFLINE_GA,
                                  DEFAULT_RECEDING_GA)
    results = sorted(harness.run_missions(tasks, args.workers, progress=not args.quiet), key=lambda r: r["index"])
    command = getattr(args, "command_line", None) or command_line()
    for r in results:
        stored = floor.uncertainty(r["index"]) if floor is not None else float("nan")
        note = f"{r['collisions']} collisions, not a candidate" if r["collisions"] else (
            f"floor {stored:.6f}" if stored == stored else "no floor yet")
        print(f"mission {r['index']}: {spec} U {r['uncertainty']:.6f} ({note})")
    report = merge(candidates_from_results(results, missions, floor, command), floors=args.floors, create=missions)
    for line in report.lines():
        print(line)
    return 0
