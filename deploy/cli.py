"""The ``lakefleet`` command: one entry point, one subcommand per job.

Subcommands import their modules lazily so that ``lakefleet --help`` and light commands start fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import NETWORKS, CommandError


def _demo(args: argparse.Namespace) -> int:
    """The shipped policy and greedy (or the ``--policy`` specs) on the same missions, printing each
    mission's metrics and recording them side by side in Rerun (a viewer where there is a display, else
    ``--out/rerun/demo-0.rrd``): no training first."""
    import dataclasses
    import time

    from common.config import EnvSettings, env_settings
    from common.runtime import recording as viz
    from evaluation import harness
    from evaluation.policies import make_policy, policy_label
    from evaluation.scenarios import default_scenarios, load_scenarios

    settings = env_settings(map=args.map, model=args.model, n_agents=args.agents, track_rmse=True)
    shipped = "drl:pretrained-legacy" if args.model == "legacy" else "drl:pretrained"
    specs = args.policy or [shipped, "greedy"]
    for spec in specs:  # refused before anything is written or opened
        make_policy(spec, settings)
    if args.episodes < 1:
        raise ValueError(f"--episodes: must be >= 1, got {args.episodes}")
    if args.map == EnvSettings.map and args.agents == EnvSettings.n_agents:
        missions = [m.to_dict() for m in load_scenarios(None).scenarios]
    else:
        missions = default_scenarios(args.episodes + args.seed, 0, args.map, args.agents)["scenarios"]
    missions = (missions * (1 + (args.seed + args.episodes) // len(missions)))[args.seed : args.seed + args.episodes]
    mode = args.rerun or ("spawn" if viz.has_display() else "save")
    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    recorder = viz.open_recording(mode, out, "demo", 0)
    labels: list[str] = []  # the shipped policies by name, other drl files as drl, drl-2, ...
    for spec in specs:
        label = spec if spec in ("drl:pretrained", "drl:pretrained-legacy") else policy_label(spec)
        labels.append(label if label not in labels else f"{label}-{len(labels) + 1}")
    recorder.send_layout(viz.layout(missions=[(label, k) for k in range(len(missions)) for label in labels],
                                    training=False))
    viz.log_colour_bars(recorder)
    rows = ["| policy | mission | U(t=T) | AER | RMSE | collisions |", "|---|---|---|---|---|---|"]
    nav = None
    for spec, label in zip(specs, labels, strict=True):
        print(f"{spec}: {args.agents} boats on {args.map}, model {args.model}")
        for k, mission in enumerate(missions):
            result = harness.run_mission({"policy": spec, "index": k, "scenario": mission,
                                          "settings": dataclasses.asdict(settings), **harness.planner_budgets(),
                                          "rerun": bool(recorder)})
            result["policy"] = label
            if recorder:
                if nav is None:
                    from common.lake.maps import load_map

                    nav = load_map(args.map)
                harness.log_mission(recorder, result, nav)
            log = result["log"]
            print(f"episode {k}: steps {len(log['uncertainty']) - 1}  return {result['aer']:7.3f}  mean uncertainty "
                  f"{result['uncertainty']:.4f}  rmse {result['rmse']:.4f}  collisions {int(result['collisions'])}")
            rows.append(f"| {label} | {k} | {result['uncertainty']:.4f} | {result['aer']:.2f} | "
                        f"{result['rmse']:.4f} | {int(result['collisions'])} |")
    viz.log_summary_text(recorder, "\n".join(rows))
    recorder.close()
    if recorder and mode == "save":
        print(f"recorded in {out / 'rerun'}; open it with: lakefleet view {out} (--web on a headless machine)")
    return 0


BENCHMARKS = {
    "env": "bench.env",
    "agent": "bench.agent",
    "replay": "bench.replay",
    "pipeline": "bench.pipeline",
    "viz": "bench.viz",
    "learning": "bench.learning",
    "chaos": "bench.chaos",
    "scale": "bench.scale",
}


def _bench(args: argparse.Namespace) -> int:
    import importlib
    import os
    import time

    from bench.report import print_table, write_json

    module = importlib.import_module(BENCHMARKS[args.name])
    start = time.perf_counter()
    kwargs = {"quick": True} if args.quick else {}
    if args.device and args.name == "agent":
        kwargs["device"] = args.device
    if args.reference and args.name != "env":
        raise ValueError("--reference: only `lakefleet bench env` compares against the reference")
    if args.reference:
        from bench.reference import check_checkout

        check_checkout(Path(args.reference))  # before minutes of timing
    if args.name in ("learning", "chaos"):
        rows = module.run(args)
    else:
        rows = module.run(**kwargs)
    if args.reference:  # the public code's lake beside ours, same run (bench/reference.py)
        from bench import reference

        rows = dict(rows) | {"against the reference (58x38, 4 boats, random safe headings, one core)":
                             reference.run(Path(args.reference), args.reference_python,
                                           seconds=5.0 if args.quick else 20.0)}
    tables = rows if isinstance(rows, dict) else {f"lakefleet bench {args.name}": rows}
    for title, table in tables.items():
        print_table(title, table)
    path = args.json or os.path.join("runs", "bench", f"{args.name}.json")
    write_json(path, args.name, rows, seconds=time.perf_counter() - start, quick=bool(args.quick))
    print(f"wrote {path}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from common.config import TrainConfig, load_config, parse_overrides

    if not args.local:
        print("lakefleet train runs in one process with --local; the distributed stack is `lakefleet up`")
        return 2
    overrides = parse_overrides(args.set)
    if args.network:
        overrides["network.kind"] = args.network
    if args.episodes is not None:
        overrides["episodes"] = args.episodes
    if args.device:
        overrides["learner.device"] = args.device
    config = load_config(TrainConfig, args.config, overrides)
    from deploy.local import LocalTrainer, configure_threads

    configure_threads(args.threads)
    out = args.out or _default_run_dir("local")
    print(f"training in one process: network {config.network.kind}, {config.episodes} episodes, run directory {out}")
    trainer = LocalTrainer(config, out, rerun=args.rerun, rerun_every=args.rerun_every)
    print(trainer.recorder.describe())
    result = trainer.run(max_seconds=args.max_seconds)
    print(f"done: {result['episodes']} episodes, {result['updates']} updates, {result['env_steps']} fleet steps "
          f"in {result['seconds']:.0f} s; checkpoint {result['checkpoint']}")
    return 0


def _default_run_dir(kind: str) -> str:
    import time

    return f"runs/{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def _view(args: argparse.Namespace) -> int:
    from deploy.viewer import view

    return view(args.run, web=args.web, dry_run=args.print)


def _up(args: argparse.Namespace) -> int:
    from deploy.up import up

    return up(args)


def _compare(args: argparse.Namespace) -> int:
    from learner.metrics import METRIC_COLUMNS, plot_comparison, read_series, windowed

    if args.key not in METRIC_COLUMNS:
        print(f"--key: must be one of {', '.join(METRIC_COLUMNS)}, got {args.key!r}", file=sys.stderr)
        return 2
    if not args.window > 0:
        print(f"--window: must be > 0 seconds, got {args.window}", file=sys.stderr)
        return 2
    series = {}
    for item in args.runs:
        label, _, path = item.partition("=") if "=" in item else (Path(item).name, "", item)
        csv_path = Path(path) / "metrics.csv"
        if not csv_path.is_file():
            print(f"{item}: no metrics.csv in {path}", file=sys.stderr)
            return 2
        series[label or Path(path).name] = read_series(csv_path, args.key)
    plot_comparison(series, Path(args.out), args.key, args.window)
    width = max(len(label) for label in series)
    print(f"mean {args.key} per {args.window:g} s of wall-clock time (episodes in brackets)")
    for label, (t, y) in series.items():
        cells = "  ".join(f"{r['mean']:.4f} ({r['episodes']})" for r in windowed(t, y, args.window))
        print(f"{label:<{width}}  {cells}")
    print(f"wrote {args.out}")
    return 0


def _status(args: argparse.Namespace) -> int:
    from deploy.up import status

    return status(args)


ROLE_MAINS = {"actor": "actors.service", "replay": "replay.service", "learner": "learner.service"}


def _evaluate(args: argparse.Namespace) -> int:
    from evaluation import harness

    return harness.run(args)


def _floor(args: argparse.Namespace) -> int:
    from evaluation import floor

    return {"show": floor.show, "merge": floor.merge_files, "improve": floor.improve}[args.floor_command](args)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lakefleet")
    except PackageNotFoundError:  # run from a checkout that is not installed
        return "unknown (not installed)"


_FORMAT = argparse.RawDescriptionHelpFormatter

# An example for each command, shown at the end of ``lakefleet COMMAND --help``.
EXAMPLES = {
    "demo": ["lakefleet demo", "lakefleet demo --model legacy --episodes 3",
             "lakefleet demo --policy drl:runs/r1/policies/minute-0060.0.pt --policy greedy --policy rh5"],
    "bench": ["lakefleet bench env --quick", "lakefleet bench learning --minutes 60 --every 5",
              "lakefleet bench chaos --duration 1800"],
    "train": ["lakefleet train --local --network compact --max-seconds 600 --set learner.lr=3e-4"],
    "up": ["lakefleet up", "lakefleet up --duration 3600 --set env.model=legacy --out runs/legacy",
           "lakefleet up --resume runs/legacy --duration 1800",
           "lakefleet up --listen tcp/10.0.0.1:7447 --auth-file ~/.lakefleet-auth   # the learner's host",
           "lakefleet up --join tcp/10.0.0.1:7447 --actors 8 --shards 1 --auth-file ~/.lakefleet-auth"],
    "status": ["lakefleet status runs/legacy"],
    "compare": ["lakefleet compare gp=runs/gp legacy=runs/legacy --out compare.png"],
    "view": ["lakefleet view runs/legacy --web"],
    "evaluate": ["lakefleet evaluate --policies greedy,drl:pretrained --out runs/eval",
                 "lakefleet evaluate --paper --out runs/table3"],
    "floor": ["lakefleet floor show --scenarios validation --model legacy",
              "lakefleet floor improve --policy sa600 --model legacy --workers 2",
              "lakefleet floor merge runs/eval/better-plans.json"],
}
EXIT_CODES = "exit status: 0 done, 2 bad usage or input (one line naming it), 1 the command failed."


def _epilog(command: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[command]) + f"\n\n{EXIT_CODES}"


def _command(sub, name: str, text: str) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=text, epilog=_epilog(name), formatter_class=_FORMAT)


def build_parser() -> argparse.ArgumentParser:
    from common.runtime.recording import add_rerun_arguments, mode_argument

    parser = argparse.ArgumentParser(prog="lakefleet", description=__doc__.splitlines()[0], epilog=EXIT_CODES)
    parser.add_argument("--version", action="version", version=f"lakefleet {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = _command(sub, "demo", "a fleet on the lake (random safe search, or --policy), printing the metrics")
    demo.add_argument("--policy", action="append", metavar="SPEC",
                      help="rss, rw, greedy, ga, rhH, drl:PATH, drl:pretrained, drl:pretrained-legacy; repeat it "
                           "for several side by side (default: the shipped policy and greedy)")
    demo.add_argument("--map", default="ypacarai_58x38")
    demo.add_argument("--model", default="gp", choices=("gp", "legacy"))
    demo.add_argument("--agents", type=int, default=4)
    demo.add_argument("--episodes", type=int, default=1, help="missions, from the default ones (1)")
    demo.add_argument("--seed", type=int, default=0, help="the first mission's index (0)")
    demo.add_argument("--rerun", type=mode_argument, default=None, metavar="MODE",
                      help="off, save, spawn, serve, connect=URL (default: spawn with a display, else save)")
    demo.add_argument("--out", help="where a saved recording goes (default runs/demo-TIME)")
    demo.set_defaults(func=_demo)

    bench = _command(sub, "bench", "run a benchmark: print a table and write JSON")
    bench.add_argument("name", choices=sorted(BENCHMARKS))
    bench.add_argument("--json", help="where to write the JSON (default runs/bench/NAME.json)")
    bench.add_argument("--quick", action="store_true", help="shorter timings")
    bench.add_argument("--device", help="torch device for the agent benchmark (default: cpu, and cuda if present)")
    bench.add_argument("--reference", metavar="DIR",
                       help="env only: also time the paper's public environment, a checkout of "
                            "derpberk/MultiAgentEntropyDRL, beside ours (bench/reference.py)")
    bench.add_argument("--reference-python", metavar="PYTHON",
                       help="a Python with gym 0.26, scikit-learn, deap and matplotlib for --reference "
                            "(default: this one)")
    from bench.learning import add_arguments as add_learning_arguments

    add_learning_arguments(bench)
    from bench.chaos import add_arguments as add_chaos_arguments

    add_chaos_arguments(bench)
    bench.set_defaults(func=_bench)

    train = _command(sub, "train", "train in one process (--local): env + agent + replay")
    train.add_argument("--local", action="store_true", help="run every part in this process")
    train.add_argument("--config", help="TOML file of settings (a run's config.toml works)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a setting, e.g. --set env.lengthscale=1.0 --set learner.lr=3e-4")
    train.add_argument("--network", choices=NETWORKS)
    train.add_argument("--episodes", type=int)
    train.add_argument("--device", help="torch device: cpu (default) or cuda")
    train.add_argument("--threads", type=int, help="torch threads (default 1)")
    train.add_argument("--max-seconds", type=float, help="stop (cleanly, with a checkpoint) after this long")
    train.add_argument("--out", help="run directory (default runs/local-TIMESTAMP)")
    add_rerun_arguments(train)
    train.set_defaults(func=_train)

    up = _command(sub, "up", "run a local training stack (learner, replay shards, actors) under supervisord")
    up.add_argument("--actors", type=int, help="actor processes (default: one per spare core)")
    up.add_argument("--shards", type=int, help="replay shard processes (default 2)")
    up.add_argument("--config", help="TOML file of settings")
    up.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    up.add_argument("--network", choices=NETWORKS, help="default: ego (the learner on CUDA when present)")
    up.add_argument("--device", help="the learner's torch device (cuda or cpu)")
    up.add_argument("--out", help="run directory (default runs/up-TIMESTAMP)")
    up.add_argument("--duration", type=float, help="stop cleanly after this many seconds")
    up.add_argument("--resume", metavar="RUN", help="continue a stopped run from its directory")
    up.add_argument("--listen", metavar="ENDPOINT",
                    help="learner's host: where other hosts join (tcp/ADDRESS:PORT; not 127.0.0.1 needs "
                         "--auth-file or --insecure); its processes take the next ports. Joining host: where "
                         "its processes listen, from PORT up (default: the address that routes to the learner, "
                         "the learner's port)")
    up.add_argument("--join", metavar="ENDPOINT",
                    help="join the run whose learner listens at ENDPOINT (its `up --listen`): start only this "
                         "host's --actors and --shards, with the run's name and config fetched from the learner")
    up.add_argument("--run", metavar="NAME", help="with --join: which run, where one endpoint serves several")
    up.add_argument("--auth-file", metavar="PATH",
                    help="zenoh user:password lines (see deploy/README.md): this host presents the first")
    up.add_argument("--insecure", action="store_true",
                    help="other hosts without authentication (a trusted network only)")
    add_rerun_arguments(up)
    up.set_defaults(func=_up)

    status = _command(sub, "status", "each process's state and latest rates of a run")
    status.add_argument("run", metavar="RUN", help="the run directory")
    status.set_defaults(func=_status)

    compare = _command(sub, "compare", "runs' final uncertainty against wall-clock time: a PNG and a table")
    compare.add_argument("runs", nargs="+", metavar="LABEL=RUN",
                         help="run directories (their metrics.csv), each optionally labelled")
    compare.add_argument("--out", required=True, help="the PNG to write")
    compare.add_argument("--window", type=float, default=300.0, help="seconds per averaging window (300)")
    compare.add_argument("--key", default="final_uncertainty", help="the metrics.csv column (final_uncertainty)")
    compare.set_defaults(func=_compare)

    view = _command(sub, "view", "open a run's Rerun recording (every process's file) in the viewer")
    view.add_argument("run", metavar="RUN", help="the run directory (or an evaluation's --out)")
    view.add_argument("--web", action="store_true", help="serve the web viewer on http://127.0.0.1:9090 instead")
    view.add_argument("--print", action="store_true", help="only print the command that opens it")
    view.set_defaults(func=_view)

    for role in ROLE_MAINS:
        sub.add_parser(role, help=f"run one {role} process (see `lakefleet {role} --help`)", add_help=False)

    from evaluation import harness  # part of the package: a broken import must fail loudly, not hide a command

    evaluate = _command(sub, "evaluate", "run policies on scenarios; write the comparison table")
    harness.add_arguments(evaluate)
    evaluate.set_defaults(func=_evaluate)

    from evaluation import floor as floors

    floor = _command(sub, "floor", "the best-known plan of every mission (evaluation/floors): show, merge, improve")
    floor_sub = floor.add_subparsers(dest="floor_command", required=True, metavar="{show,merge,improve}")
    for name, text in (("show", "every mission's floor U, who found it, and the mean"),
                       ("merge", "merge better-plans.json files (lakefleet evaluate) into the floor files"),
                       ("improve", "run a planner on the missions; keep every plan that beats the floor")):
        command = floor_sub.add_parser(name, help=text, description=text, formatter_class=_FORMAT,
                                       epilog="examples:\n" + "\n".join(f"  {line}" for line in
                                                                        floors.FLOOR_EXAMPLES[name])
                                       + f"\n\n{EXIT_CODES}")
        floors.add_arguments(command, name)
    floor.set_defaults(func=_floor)

    return parser



def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ROLE_MAINS:  # a role process parses its own arguments
        import importlib

        return int(importlib.import_module(ROLE_MAINS[argv[0]]).main(argv[1:]) or 0)
    parser = build_parser()
    args = parser.parse_args(argv)
    import shlex

    args.command_line = shlex.join(["lakefleet", *argv])  # what a planner's floor plans record as their command
    try:
        return int(args.func(args) or 0)
    except ValueError as err:  # bad settings and inputs: a clear message, no traceback
        print(f"lakefleet: error: {err}", file=sys.stderr)
        return 2
    except CommandError as err:  # used correctly, but it could not do its job
        print(f"lakefleet: failed: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
