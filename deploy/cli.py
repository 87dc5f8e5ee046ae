"""The ``lakefleet`` command: one entry point, one subcommand per job.

Subcommands import their modules lazily so that ``lakefleet --help`` and light commands start fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import NETWORKS, CommandError, EnvSettings, LearnerConfig, NetworkConfig, ReplayConfig, TrainConfig


def _demo(args: argparse.Namespace) -> int:
    """The shipped policy and greedy (or the ``--policy`` specs) on the same missions, on one thread, printing
    each mission's metrics and a table of the policies side by side, and recording them in Rerun (a viewer
    where there is a display, else ``--out/rerun/demo-0.rrd``; the file is written either way and named at
    the end): no training first. Every input is checked before the first policy is built (a network takes
    seconds to load)."""
    import dataclasses
    import time

    from common import view as viz
    from common.config import env_settings
    from common.lake.maps import load_map
    from evaluation import harness
    from evaluation.policies import check_spec, make_policy, one_thread, policy_label
    from evaluation.scenarios import missions_for
    from evaluation.tables import summarise

    count_flag = "--missions" if hasattr(args, "missions") else "--episodes"
    count = args.missions if hasattr(args, "missions") else args.episodes
    first_flag = "--mission" if hasattr(args, "mission") else "--seed"
    first = args.mission if hasattr(args, "mission") else args.seed
    # the cheap checks first: numbers, the lake, the fleet, the specs' spelling, the recording mode
    if count < 1:
        raise ValueError(f"{count_flag}: must be >= 1 mission, got {count}")
    if first < 0:
        raise ValueError(f"{first_flag}: the first mission's index must be >= 0, got {first}")
    settings = env_settings(map=args.map, model=args.model, n_agents=args.agents, track_rmse=True)
    nav = load_map(args.map)
    if args.agents > int(nav.sum()):
        raise ValueError(f"--agents: {harness.plural(args.agents, 'boat')} do not fit on the "
                         f"{int(nav.sum())} water cells of {args.map}")
    shipped = "drl:pretrained-legacy" if args.model == "legacy" else "drl:pretrained"
    if args.model != "legacy" and (args.map, args.agents) != (EnvSettings.map, EnvSettings.n_agents):
        shipped = "drl:pretrained-general"  # the specialist knows one lake and fleet; this one any
    specs = args.policy or [shipped, "greedy"]
    for spec in specs:
        check_spec(spec)
    mode = args.rerun or ("spawn" if viz.has_display() else "save")
    if viz.parse_mode(mode).kind == "spawn" and not viz.has_display():
        raise ValueError("--rerun: spawn needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); use "
                         "--rerun save and `lakefleet view OUT --web`")
    try:
        chosen = missions_for(args.map, args.agents, count, first)
    except ValueError as err:
        raise ValueError(f"{count_flag}: {err}") from None
    indices, missions = [k for k, _ in chosen], dict(chosen)
    # then what takes seconds: the policies (a network file is loaded and checked against the lake)
    for spec in specs:
        make_policy(spec, settings)
    out = Path(args.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}")
    recorder = viz.open_recording(mode, out, "demo", 0)
    recording = recorder.path if recorder else None  # close() lets go of it
    labels: list[str] = []  # the shipped policies by name, other drl files as drl, drl-2, ...
    for spec in specs:
        label = spec if spec in ("drl:pretrained", "drl:pretrained-legacy") else policy_label(spec)
        labels.append(label if label not in labels else f"{label}-{len(labels) + 1}")
    recorder.send_layout(viz.layout(missions=[(label, k) for k in indices for label in labels], training=False))
    rows = ["| policy | mission | U(t=T) | AER | RMSE | collisions |", "|---|---|---|---|---|---|"]
    results = []
    with one_thread():  # as `lakefleet evaluate` plays a mission: one thread, seconds that say so
        for spec, label in zip(specs, labels, strict=True):
            print(f"{spec}: {harness.plural(args.agents, 'boat')} on {args.map}, model {args.model}")
            for k in indices:
                result = harness.run_mission({"policy": spec, "index": k, "scenario": missions[k],
                                              "settings": dataclasses.asdict(settings),
                                              **harness.planner_budgets(), "rerun": bool(recorder)})
                result["policy"] = label
                results.append(result)
                harness.log_mission(recorder, result, nav)
                print(f"mission {k}: steps {result['steps']}  return {result['aer']:7.3f}  final uncertainty "
                      f"{result['uncertainty']:.4f}  rmse {result['rmse']:.4f}  collisions "
                      f"{int(result['collisions'])}  {result['seconds']:.2f} s")
                rows.append(f"| {label} | {k} | {result['uncertainty']:.4f} | {result['aer']:.2f} | "
                            f"{result['rmse']:.4f} | {int(result['collisions'])} |")
    table = demo_table(summarise(results, labels))
    print(f"\nmean over {harness.plural(count, 'mission')} ({args.model} model, "
          f"{harness.plural(args.agents, 'boat')} on {args.map}):")
    print(table)
    viz.log_summary_text(recorder, f"{table}\n\n" + "\n".join(rows))
    recorder.close()
    if recording is not None:
        live = " (and streamed to the viewer)" if viz.parse_mode(mode).kind == "spawn" else ""
        print(f"recording: {recording}{live}; open it with: lakefleet view {out} (--web on a headless machine)")
    return 0


DEMO_COLUMNS = ("policy", "U(t=T)", "AER", "RMSE", "collisions", "seconds / mission")


def demo_table(summary: list[dict]) -> str:
    """``demo``'s closing table: one row per policy (``evaluation.tables.summarise``'s rows), the means over the
    missions played of the final uncertainty, the return, the final RMSE, the collisions and the policy's
    seconds (one thread), as markdown."""
    lines = ["| " + " | ".join(DEMO_COLUMNS) + " |", "|" + "---|" * len(DEMO_COLUMNS)]
    for row in summary:
        lines.append(f"| {row['policy']} | {row['uncertainty_mean']:.4f} | {row['aer_mean']:.2f} | "
                     f"{row['rmse_mean']:.4f} | {row['collisions_mean']:.1f} | {row['seconds_mean']:.2f} |")
    return "\n".join(lines)


BENCHMARKS = {
    "env": "bench.env",
    "agent": "bench.agent",
    "replay": "bench.replay",
    "pipeline": "bench.pipeline",
    "viz": "bench.viz",
    "learning": "bench.learning",
    "chaos": "bench.chaos",
    "scale": "bench.scale",
    "replan": "bench.replan",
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
    from common.config import TrainConfig, flag_overrides, load_config

    if not args.local:
        print("lakefleet train runs in one process with --local; the distributed stack is `lakefleet up`")
        return 2
    config = load_config(TrainConfig, args.config, flag_overrides(args))
    from deploy.local import LocalTrainer, configure_threads
    from evaluation.harness import plural

    configure_threads(args.threads)
    out = args.out or _default_run_dir("local")
    if args.general:
        from deploy.general import GeneralTrainer

        print(f"training a general policy in one process (lakes, fleets and budgets drawn), run directory {out}")
        result = GeneralTrainer(config, out, init=args.init).run(max_seconds=args.max_seconds)
        print(f"done: {plural(result['episodes'], 'episode')}, {result['updates']} updates, "
              f"{result['lakes_seen']} missions in {result['seconds']:.0f} s; checkpoint {result['checkpoint']}")
        return 0
    if args.init:
        raise ValueError("--init: only with --general (a general policy starts from a specialist's weights)")
    print(f"training in one process: network {config.network.kind}, {plural(config.episodes, 'episode')}, "
          f"run directory {out}")
    trainer = LocalTrainer(config, out, rerun=args.rerun, rerun_every=args.rerun_every)
    print(trainer.recorder.describe())
    result = trainer.run(max_seconds=args.max_seconds)
    print(f"done: {plural(result['episodes'], 'episode')}, {result['updates']} updates, "
          f"{result['env_steps']} fleet steps in {result['seconds']:.0f} s; checkpoint {result['checkpoint']}")
    return 0


def _default_run_dir(kind: str) -> str:
    import time

    return f"runs/{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def _view(args: argparse.Namespace) -> int:
    from deploy.viewer import view

    if not Path(args.run).is_dir():  # (the viewer's own message would blame --rerun off)
        missing = "is not a directory" if Path(args.run).exists() else "does not exist"
        raise ValueError(f"RUN: {args.run} {missing} (a run directory, or an evaluation's --out)")
    return view(args.run, web=args.web, dry_run=args.print)


def _up(args: argparse.Namespace) -> int:
    from deploy.up import up

    if args.seed is not None and args.join:  # --seed N is --set seed=N (a new run's, or a resumed one's)
        raise ValueError("--seed: a joining host takes the run's settings from its learner; leave it out")
    return up(args)


def _compare(args: argparse.Namespace) -> int:
    from learner.metrics import METRIC_COLUMNS, plot_comparison, read_series, windowed

    if args.key not in METRIC_COLUMNS:
        raise ValueError(f"--key: must be one of {', '.join(METRIC_COLUMNS)}, got {args.key!r}")
    if not args.window > 0:
        raise ValueError(f"--window: must be > 0 seconds, got {args.window}")
    series = {}
    for item in args.runs:
        label, _, path = item.partition("=") if "=" in item else (Path(item).name, "", item)
        csv_path = Path(path) / "metrics.csv"
        if not Path(path).is_dir():
            raise ValueError(f"{item}: no metrics.csv: {path} is not a directory")
        if not csv_path.is_file():
            raise ValueError(f"{item}: no metrics.csv in {path} (not a training run, or its learner never "
                             "started)")
        t, y = read_series(csv_path, args.key)
        if not t.size:
            raise ValueError(f"{item}: {csv_path} has no episode yet")
        series[label or Path(path).name] = (t, y)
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
    from evaluation import floor_commands as floor

    return {"show": floor.show, "merge": floor.merge_files, "improve": floor.improve}[args.floor_command](args)


def _map(args: argparse.Namespace) -> int:
    from deploy import map_command

    return {"import": map_command.run_import}[args.map_command](args)


def _plan(args: argparse.Namespace) -> int:
    from evaluation import plan_command

    return plan_command.run(args)


def _config(args: argparse.Namespace) -> int:
    from deploy import config_docs

    return config_docs.run(args)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lakefleet")
    except PackageNotFoundError:  # run from a checkout that is not installed
        return "unknown (not installed)"


DESCRIPTION = ("lakefleet trains a fleet of autonomous boats to map a lake's water quality with deep\n"
               "reinforcement learning, and compares the trained policy with planners on the same missions.\n"
               "Start with: lakefleet demo (no training needed), then lakefleet up (training).")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs as written; every option's help ends with its default, as RL Zoo's and Sample
    Factory's do: ``(default: X)`` appended from the option's default value, ``(default: off)`` for a flag. An
    option whose default is not a plain value (``None``: computed, or nothing) says it in its own help, as
    ``(default: ...)``; such a help is left as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("(default" in text or not action.option_strings or action.required or default is argparse.SUPPRESS
                or default is None or default == []):
            return text
        shown = "off" if isinstance(action, argparse._StoreTrueAction) and default is False else "%(default)s"
        return f"{text} (default: {shown})".lstrip()

    def _split_lines(self, text: str, width: int) -> list[str]:
        import textwrap

        # not at hyphens: drl:pretrained-legacy and --auth-file stay whole
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


_FORMAT = HelpFormatter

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
    "config": ["lakefleet config show --set env.model=legacy", "lakefleet config docs"],
    "map": ["lakefleet map import lake.geojson --cell-size 50 --out maps/my-lake"],
    "plan": ["lakefleet plan --map maps/my-lake --start=-25.30,-57.61 --start=-25.31,-57.60 --policy "
             "drl:pretrained-general --out plans/today",
             "lakefleet plan --map maps/my-lake --from plans/today/log.json --policy drl:pretrained-general "
             "--out plans/replan"],
}
EXIT_CODES = "exit status: 0 done, 2 bad usage or input (one line naming it), 1 the command failed."


def _epilog(command: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in EXAMPLES[command]) + f"\n\n{EXIT_CODES}"


def _command(sub, name: str, text: str) -> argparse.ArgumentParser:
    """A user's command: listed in ``lakefleet --help`` with its one line, which also heads its own help."""
    return sub.add_parser(name, help=text, description=text, epilog=_epilog(name), formatter_class=_FORMAT)


def _integer(minimum: int):
    """An ``argparse`` type: an integer >= ``minimum`` (a bad one is argparse's one error line)."""

    def integer(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return integer


SET_HELP = ("override a setting, repeatable, e.g. --set env.model=legacy --set learner.lr=3e-4 (every setting: "
            "lakefleet config show, docs/configuration.md) (default: none)")
SEED_HELP = ("the run's random seed (the networks, the lakes, the sampling): the same as --set seed=N "
             f"(default: {TrainConfig.seed}, or the --config file's)")
MAPS = "ypacarai_58x38, ypacarai_75x60, ypacarai_150x121"  # common.lake.maps.BUILTIN_MAPS (not imported: slow)


def build_parser() -> argparse.ArgumentParser:
    from common.view import MODES_HELP, add_rerun_arguments, mode_argument
    from evaluation.harness import POLICY_SPECS

    parser = argparse.ArgumentParser(prog="lakefleet", description=DESCRIPTION, epilog=EXIT_CODES,
                                     formatter_class=_FORMAT)
    parser.add_argument("--version", action="version", version=f"lakefleet {_version()}")
    # the metavar lists the user's commands; it is set below, once every command is added
    sub = parser.add_subparsers(dest="command", required=True, title="commands")

    demo = _command(sub, "demo", "the shipped policy beside greedy on a mission, no training first: metrics and "
                                 "a Rerun recording")
    demo.add_argument("--policy", action="append", metavar="SPEC",
                      help=f"a policy, repeat it for several side by side: {POLICY_SPECS} (default: the shipped "
                           "policy of --model, drl:pretrained or drl:pretrained-legacy, drl:pretrained-general "
                           "on another gp lake or fleet, and greedy)")
    demo.add_argument("--map", default=EnvSettings.map,
                      help=f"the lake: a built-in map ({MAPS}), generated:SEED, heldout-K, a map file or an "
                           "imported map folder")
    demo.add_argument("--model", default="gp", choices=("gp", "legacy"), help="the uncertainty model")
    demo.add_argument("--agents", type=int, default=EnvSettings.n_agents, metavar="N", help="boats in the fleet")
    demo.add_argument("--episodes", type=int, default=1, metavar="N", help="missions to play, from --mission on")
    demo.add_argument("--mission", type=_integer(0), default=0, metavar="K",
                      help="the first mission's index: among the 10 shipped missions, or among missions made for "
                           "another --map or --agents (past the last, it starts again at 0)")
    demo.add_argument("--rerun", type=mode_argument, default=None, metavar="MODE",
                      help=f"{MODES_HELP} (default: spawn with a display, else save)")
    demo.add_argument("--out", metavar="DIR", help="where a saved recording goes (default: runs/demo-TIME)")
    demo.set_defaults(func=_demo)

    bench = _command(sub, "bench", "run a benchmark: print its table and write it as JSON")
    bench.add_argument("name", choices=sorted(BENCHMARKS), help="the benchmark")
    bench.add_argument("--json", metavar="PATH", help="where to write the JSON (default: runs/bench/NAME.json)")
    bench.add_argument("--quick", action="store_true", help="shorter timings")
    bench.add_argument("--device", help="agent only: the torch device (default: cpu, and cuda too where present)")
    bench.add_argument("--reference", metavar="DIR",
                       help="env only: also time the paper's public environment, a checkout of "
                            "derpberk/MultiAgentEntropyDRL, beside ours (bench/reference.py) (default: none)")
    bench.add_argument("--reference-python", metavar="PYTHON",
                       help="a Python with gym 0.26, scikit-learn, deap and matplotlib for --reference "
                            "(default: this one)")
    from bench.learning import add_arguments as add_learning_arguments

    add_learning_arguments(bench)
    from bench.chaos import add_arguments as add_chaos_arguments

    add_chaos_arguments(bench)
    bench.set_defaults(func=_bench)

    train = _command(sub, "train", "train in one process (--local): the lake, the agent and replay together")
    train.add_argument("--local", action="store_true",
                       help="run every part in this process, which train needs (default: off: it then points to "
                            "`lakefleet up`)")
    train.add_argument("--config", metavar="FILE",
                       help="TOML file of settings, a run's config.toml works (default: none, the defaults)")
    train.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    train.add_argument("--seed", type=_integer(0), metavar="N", help=SEED_HELP)
    train.add_argument("--network", choices=NETWORKS,
                       help=f"the Q-network (default: the config's network.kind, {NetworkConfig.kind})")
    train.add_argument("--episodes", type=int, metavar="N",
                       help=f"episodes to train (default: the config's episodes, {TrainConfig.episodes})")
    train.add_argument("--device", help=f"torch device, cpu or cuda (default: the config's learner.device, "
                                        f"{LearnerConfig.device})")
    train.add_argument("--threads", type=int, metavar="N", help="torch threads (default: 1)")
    train.add_argument("--max-seconds", type=float, metavar="S",
                       help="stop cleanly, with a checkpoint, after this long (default: when --episodes are done)")
    train.add_argument("--out", metavar="DIR", help="run directory (default: runs/local-TIME)")
    train.add_argument("--general", action="store_true",
                       help="one policy for any lake: train on a pool of drawn lakes, fleets and budgets "
                            "(deploy/general.py; default: one lake, the config's)")
    train.add_argument("--init", metavar="SPEC", help="with --general: start from this policy's weights, "
                       "widened to a fixed view, e.g. drl:pretrained (default: fresh weights)")
    add_rerun_arguments(train)
    train.set_defaults(func=_train)

    up = _command(sub, "up", "train with a learner, replay shards and actors under supervisord (the main job)")
    up.add_argument("--actors", type=int, metavar="N",
                    help="actor processes (default: the config's distributed.actors, 0: one per spare core)")
    up.add_argument("--shards", type=int, metavar="N",
                    help=f"replay shard processes (default: the config's replay.shards, {ReplayConfig.shards})")
    up.add_argument("--config", metavar="FILE",
                    help="TOML file of settings, a run's config.toml works (default: none, the defaults)")
    up.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
    up.add_argument("--seed", type=_integer(0), metavar="N", help=SEED_HELP)
    up.add_argument("--network", choices=NETWORKS,
                    help=f"the Q-network (default: the config's network.kind, {NetworkConfig.kind})")
    up.add_argument("--device", help="the learner's torch device, cpu or cuda (default: cuda where present, "
                                     "else cpu; with --config, the file's)")
    up.add_argument("--out", metavar="DIR", help="run directory (default: runs/up-TIME)")
    up.add_argument("--duration", type=float, metavar="S",
                    help="stop cleanly after this many seconds (default: run until Ctrl-C)")
    up.add_argument("--updates", type=_integer(1), metavar="N",
                    help="stop cleanly once the learner has made N updates, a budget in work that a slower "
                         "machine reaches later; with --duration, whichever comes first (default: none)")
    up.add_argument("--resume", metavar="RUN", help="continue a stopped run from its directory (default: a new run)")
    up.add_argument("--listen", metavar="ENDPOINT",
                    help="learner's host: where other hosts join (tcp/ADDRESS:PORT; not 127.0.0.1 needs "
                         "--auth-file or --insecure); its processes take the next ports. Joining host: where "
                         "its processes listen, from PORT up (default: the address that routes to the learner, "
                         "the learner's port)")
    up.add_argument("--join", metavar="ENDPOINT",
                    help="join the run whose learner listens at ENDPOINT (its `up --listen`): start only this "
                         "host's --actors and --shards, with the run's name and config fetched from the learner "
                         "(default: none, this host runs the learner)")
    up.add_argument("--run", metavar="NAME",
                    help="with --join: which run, where one endpoint serves several (default: its only one)")
    up.add_argument("--auth-file", metavar="PATH",
                    help="zenoh user:password lines (see deploy/README.md): this host presents the first "
                         "(default: none)")
    up.add_argument("--insecure", action="store_true",
                    help="other hosts without authentication (a trusted network only)")
    add_rerun_arguments(up)
    up.set_defaults(func=_up)

    status = _command(sub, "status", "a run's processes: each one's state and latest rates, and the bottleneck")
    status.add_argument("run", metavar="RUN", help="the run directory")
    status.set_defaults(func=_status)

    compare = _command(sub, "compare", "runs' final uncertainty against wall-clock time: a PNG and a table")
    compare.add_argument("runs", nargs="+", metavar="LABEL=RUN",
                         help="run directories (their metrics.csv), each optionally labelled")
    compare.add_argument("--out", required=True, metavar="PNG", help="the PNG to write")
    compare.add_argument("--window", type=float, default=300.0, metavar="S", help="seconds per averaging window")
    compare.add_argument("--key", default="final_uncertainty", help="the metrics.csv column to plot")
    compare.set_defaults(func=_compare)

    view = _command(sub, "view", "open a run's Rerun recording (every process's file) in the viewer")
    view.add_argument("run", metavar="RUN", help="the run directory (or an evaluation's --out)")
    view.add_argument("--web", action="store_true",
                      help="serve the web viewer on http://127.0.0.1:9090 instead (a machine without a display)")
    view.add_argument("--print", action="store_true", help="only print the command that opens it")
    view.set_defaults(func=_view)

    # The roles `up` starts under supervisord (`python -m deploy.cli actor ...`): main() hands them their own
    # arguments. Registered without a help line, they stay out of the command list (and the metavar below).
    for role in ROLE_MAINS:
        sub.add_parser(role, add_help=False)

    from evaluation import harness  # part of the package: a broken import must fail loudly, not hide a command

    evaluate = _command(sub, "evaluate", "play policies on the same missions: the comparison table, curves and "
                                         "paths")
    harness.add_arguments(evaluate)
    evaluate.set_defaults(func=_evaluate)

    from evaluation import floor_commands as floors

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

    from deploy import map_command

    lake_map = _command(sub, "map", "lakes from the world: import a GeoJSON lake polygon as a georeferenced map")
    map_sub = lake_map.add_subparsers(dest="map_command", required=True, metavar="{import}")
    text = "a lon/lat GeoJSON polygon (holes are islands) -> a map folder every --map takes"
    map_command.add_import_arguments(map_sub.add_parser("import", help=text, description=text,
                                                        formatter_class=_FORMAT, epilog=_epilog("map")))
    lake_map.set_defaults(func=_map)

    from evaluation import plan_command

    plan = _command(sub, "plan", "plans a boat can fly: waypoint files, QGroundControl plans, GeoJSON and a PNG "
                                 "from a policy on a georeferenced map")
    plan_command.add_arguments(plan)
    plan.set_defaults(func=_plan)

    from deploy import config_docs

    config = _command(sub, "config", "the settings: print them resolved (show) or write docs/configuration.md (docs)")
    config_docs.add_arguments(config, _FORMAT, EXIT_CODES)
    config.set_defaults(func=_config)

    parser.commands = tuple(name for name in sub.choices if name not in ROLE_MAINS)  # the user's, for main()
    sub.metavar = "{" + ",".join(parser.commands) + "}"
    return parser



def main(argv: list[str] | None = None) -> int:
    from common.kernel_cache import drop_stale_kernel_caches

    drop_stale_kernel_caches()  # before any kernel runs (see common/kernel_cache.py)
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ROLE_MAINS:  # a role process parses its own arguments
        import importlib

        return int(importlib.import_module(ROLE_MAINS[argv[0]]).main(argv[1:]) or 0)
    parser = build_parser()
    if argv and not argv[0].startswith("-") and argv[0] not in parser.commands:  # (argparse would list the roles)
        parser.error(f"invalid choice: {argv[0]!r} (choose from {', '.join(parser.commands)})")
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
