"""``lakefleet up``: a local training stack under supervisord, and ``lakefleet status RUN``.

``up`` resolves the config, writes ``RUN/config.toml`` and ``RUN/supervisord.conf`` (1 learner, K replay
shards, N actors), and runs ``supervisord`` in the foreground (the ``supervisor`` package). supervisord
restarts a process that dies. Ctrl-C or SIGTERM (or ``--duration``) stops everything: supervisord sends
SIGTERM to every process group and waits for them; ``up`` returns when supervisord has exited, so nothing is
left behind. While running, one progress line every few seconds shows the rates from the processes' own
reports (``RUN/status/*.json``) and the recent episodes from ``RUN/metrics.csv``.

Rerun (``--rerun``, ``deploy.viewer.plan_stack``): by default every learner and actor writes
``RUN/rerun/<role>-<index>.rrd`` (``lakefleet view RUN``); with ``serve`` a supervisord program ``rerun`` runs
one gRPC server (127.0.0.1, port 9876 or a free one, printed) that every process streams to and viewers join
at any time; with ``spawn`` the launcher starts a viewer and every process streams to it.

The learner listens on ``tcp/127.0.0.1:<port>``; shards and actors connect to it and find each other by
gossip (see ``common.runtime.transport``). Actors on other hosts join with ``lakefleet actor --connect`` (see
``deploy/README.md``).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common.config import TrainConfig, dump_toml, load_config, parse_overrides
from common.runtime import recording as viz
from common.runtime import transport
from deploy import viewer


def default_actors(shards: int) -> int:
    """One actor per spare core: cores - shards - 1 (the learner), at least 1."""
    return max(1, (os.cpu_count() or 1) - shards - 1)


def resolve_config(args: Any) -> TrainConfig:
    """The run's config from --config/--set and the launcher flags (flags win)."""
    overrides = parse_overrides(getattr(args, "set", None))
    if getattr(args, "shards", None) is not None:  # --shards 0 is refused by the config, not ignored
        overrides["replay.shards"] = args.shards
    if getattr(args, "actors", None) is not None:  # 0: one per spare core, as distributed.actors
        overrides["distributed.actors"] = args.actors
    if getattr(args, "device", None):
        overrides["learner.device"] = args.device
    network = getattr(args, "network", None)
    if network:
        overrides["network.kind"] = network
    if "learner.device" not in overrides and not getattr(args, "config", None):
        import torch

        # the same network and settings either way (see README, "Defaults"); only the learner's device moves
        overrides["learner.device"] = "cuda" if torch.cuda.is_available() else "cpu"
    config = load_config(TrainConfig, getattr(args, "config", None), overrides)
    if config.distributed.actors == 0:
        config = dataclasses.replace(config, distributed=dataclasses.replace(
            config.distributed, actors=default_actors(config.replay.shards)))
    if config.distributed.port == 0:
        config = dataclasses.replace(config, distributed=dataclasses.replace(
            config.distributed, port=transport.free_port()))
    return config


def _socket_path(run_dir: Path) -> Path:
    path = run_dir / "supervisor.sock"
    if len(str(path)) < 100:  # unix socket paths are limited to ~108 bytes
        return path
    return Path(tempfile.mkdtemp(prefix="lakefleet-")) / "supervisor.sock"


def supervisord_conf(config: TrainConfig, run_dir: Path, python: str = sys.executable,
                     rerun: viewer.StackPlan | None = None, rerun_every: int = viz.DEFAULT_EVERY) -> str:
    """The supervisord configuration of a run (every path absolute); ``rerun``: how the processes log to
    Rerun (default: each saves its own file)."""
    rerun = rerun or viewer.plan_stack("save", python)
    run_dir = run_dir.resolve()
    logs = run_dir / "logs"
    seed = transport.endpoint(config.distributed.port)
    base = f"{python} -m deploy.cli"
    common = f"--run-dir {run_dir}"
    env = 'OMP_NUM_THREADS="1",OPENBLAS_NUM_THREADS="1",MKL_NUM_THREADS="1",NUMBA_NUM_THREADS="1",PYTHONUNBUFFERED="1"'
    sections = [
        "[supervisord]\nnodaemon=true\n"
        f"logfile={logs / 'supervisord.log'}\npidfile={run_dir / 'supervisord.pid'}\nchildlogdir={logs}\n"
        "loglevel=info\n",
        f"[unix_http_server]\nfile={_socket_path(run_dir)}\n",
        "[rpcinterface:supervisor]\nsupervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface\n",
        f"[supervisorctl]\nserverurl=unix://{_socket_path(run_dir)}\n",
    ]

    def program(name: str, command: str, priority: int) -> str:
        return (f"[program:{name}]\ncommand={command}\ndirectory={Path.cwd()}\npriority={priority}\n"
                "autostart=true\nautorestart=true\nstartsecs=2\nstartretries=1000\n"
                "stopsignal=TERM\nstopwaitsecs=30\nstopasgroup=true\nkillasgroup=true\n"
                f"redirect_stderr=true\nstdout_logfile={logs / (name + '.log')}\nstdout_logfile_maxbytes=20MB\n"
                f"stdout_logfile_backups=2\nenvironment={env}\n")

    if rerun.server_command:
        sections.append(program("rerun", rerun.server_command, 5))
    rerun_flag = f"--rerun {rerun.child_mode}"
    threads = config.distributed.learner_threads
    sections.append(program("learner", f"{base} learner {common} --listen {seed} --threads {threads} {rerun_flag}",
                            10))
    for k in range(config.replay.shards):
        sections.append(program(f"replay-{k}", f"{base} replay {common} --shard {k} --connect {seed}", 20))
    n = config.distributed.actors
    for i in range(n):
        sections.append(program(f"actor-{i}", f"{base} actor {common} --id {i} --actors {n} --connect {seed} "
                                              f"{rerun_flag} --rerun-every {rerun_every}", 30))
    return "\n".join(sections)


def read_status(run_dir: Path) -> dict[str, dict[str, Any]]:
    out = {}
    for path in sorted((run_dir / "status").glob("*.json")):
        try:
            out[path.stem] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
    return out


def recent_episodes(run_dir: Path, n: int = 50) -> list[dict[str, str]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return rows[-n:]


BOTTLENECK_EVERY_S = 60.0  # the progress output names the bottleneck this often, over this window
BASELINES_FILE = "baselines.json"  # in the run directory: what greedy and rss reach on the run's lake
WAIT_SHARE = 0.25  # a side that waits this share of its time is the one kept waiting by the other


def fresh_reports(run_dir: Path, max_age_s: float = 30.0) -> dict[str, dict[str, Any]]:
    """The processes' latest reports, leaving out those older than ``max_age_s`` (a dead or frozen process)."""
    return {k: v for k, v in read_status(run_dir).items() if time.time() - v.get("time", 0) < max_age_s}


def wait_shares(fresh: dict[str, dict[str, Any]]) -> tuple[float | None, float | None]:
    """(the actors' mean share of time waiting on the shards' flow signal, the learner's share of time
    waiting for a batch), from the rates of their latest reports; None where no such process reported."""
    actors = [v["values"].get("flow_wait_s_per_s", 0.0) for k, v in fresh.items() if k.startswith("actor")]
    learner = fresh.get("learner-0", {}).get("values", {})
    actor_wait = min(1.0, sum(actors) / len(actors)) if actors else None
    learner_wait = min(1.0, learner["batch_wait_s_per_s"]) if "batch_wait_s_per_s" in learner else None
    return actor_wait, learner_wait


def bottleneck_line(actor_wait: float | None, learner_wait: float | None, window: str) -> str:
    """One line naming what holds the run back: the learner (the actors wait on the rate limiter's flow
    signal), the actors (the learner waits for batches), or neither."""
    if actor_wait is None or learner_wait is None:
        return f"bottleneck: not known yet (no {'actor' if actor_wait is None else 'learner'} report)"
    both = f"actors waited {actor_wait:.0%} of {window} on the flow signal, the learner {learner_wait:.0%} for batches"
    if actor_wait >= WAIT_SHARE and actor_wait >= learner_wait:
        return f"learner-bound: {both} (more actors would idle; a faster learner would use them)"
    if learner_wait >= WAIT_SHARE:
        return f"actor-bound: {both} (more actors, or more lakes per actor, would feed it)"
    return f"balanced: {both}"


class WaitHistory:
    """The wait shares of the progress lines of the last ``window_s`` seconds, for the bottleneck line."""

    def __init__(self, window_s: float = 60.0) -> None:
        self.window_s = window_s
        self.samples: list[tuple[float, float, float]] = []

    def observe(self, fresh: dict[str, dict[str, Any]], now: float) -> None:
        actor_wait, learner_wait = wait_shares(fresh)
        if actor_wait is not None and learner_wait is not None:
            self.samples.append((now, actor_wait, learner_wait))
        self.samples = [s for s in self.samples if now - s[0] <= self.window_s]

    def line(self) -> str:
        if not self.samples:
            return bottleneck_line(None, None, "")
        span = self.samples[-1][0] - self.samples[0][0]
        window = f"the last {span:.0f} s" if span >= 1 else "the last report"
        return bottleneck_line(sum(s[1] for s in self.samples) / len(self.samples),
                               sum(s[2] for s in self.samples) / len(self.samples), window)


def write_baselines(run_dir: Path, env: dict[str, Any]) -> None:
    """Compute what greedy and random safe search reach on the run's lake and write ``baselines.json``
    (``lakefleet up`` runs it in a thread at start; a failure is one log line, the run goes on)."""
    try:
        from evaluation.harness import baseline_levels

        levels = baseline_levels(env)
        (run_dir / BASELINES_FILE).write_text(json.dumps(levels))
    except (OSError, ValueError, RuntimeError) as err:
        print(f"lakefleet up: baselines not computed ({type(err).__name__}: {err})", flush=True)


def read_baselines(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((run_dir / BASELINES_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def progress_line(run_dir: Path, fresh: dict[str, dict[str, Any]] | None = None) -> str:
    fresh = fresh_reports(run_dir) if fresh is None else fresh

    def total(role: str, key: str) -> float:
        return sum(v["values"].get(key, 0.0) for k, v in fresh.items() if k.startswith(role))

    learner = fresh.get("learner-0", {}).get("values", {})
    episodes = recent_episodes(run_dir)
    reward = sum(float(r["reward"]) for r in episodes) / len(episodes) if episodes else float("nan")
    unc = sum(float(r["final_uncertainty"]) for r in episodes) / len(episodes) if episodes else float("nan")
    actors = sum(1 for k in fresh if k.startswith("actor"))
    return (f"actors {actors}  env steps/s {total('actor', 'env_steps_per_s'):7.0f}  "
            f"inserts/s {total('replay', 'inserts_per_s'):7.0f}  samples/s {total('replay', 'samples_per_s'):6.0f}  "
            f"updates/s {learner.get('updates_per_s', 0):5.1f}  updates {learner.get('updates', 0):.0f}  "
            f"version {learner.get('weights_version', 0):.0f}  replay {total('replay', 'size'):.0f}  "
            f"episodes {learner.get('episodes', 0):.0f}  reward {reward:7.3f}  final uncertainty {unc:.4f}"
            f"{_baselines_note(run_dir)}")


def _baselines_note(run_dir: Path) -> str:
    levels = read_baselines(run_dir)
    shown = [f"{name} {levels[name]:.4f}" for name in ("greedy", "rss") if name in levels]
    return f" ({', '.join(shown)} on {levels.get('missions', '?')} missions)" if shown else ""


def up(args: Any) -> int:
    rerun = viewer.plan_stack(getattr(args, "rerun", "save"))  # refuses a bad --rerun before anything is written
    if getattr(args, "resume", None):
        run_dir = Path(args.resume)
        if not (run_dir / "config.toml").exists():
            raise ValueError(f"--resume: {run_dir} has no config.toml")
        config = load_config(TrainConfig, run_dir / "config.toml", parse_overrides(getattr(args, "set", None)))
        config = dataclasses.replace(config, distributed=dataclasses.replace(config.distributed,
                                                                             port=transport.free_port()))
    else:
        config = resolve_config(args)
        run_dir = Path(args.out or f"runs/up-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    (run_dir / "config.toml").write_text(dump_toml(config))
    if rerun.spawn_port:
        viewer.spawn_viewer(rerun.spawn_port)
    conf = run_dir / "supervisord.conf"
    conf.write_text(supervisord_conf(config, run_dir, rerun=rerun,
                                     rerun_every=getattr(args, "rerun_every", viz.DEFAULT_EVERY)))
    print(f"lakefleet up: run directory {run_dir}")
    print(f"  network {config.network.kind} on {config.learner.device} "
          f"({'CUDA present' if config.learner.device.startswith('cuda') else 'no CUDA'}), "
          f"{config.distributed.actors} actors x {config.lakes} lakes, {config.replay.shards} replay shards, "
          f"map {config.env.map}, {config.env.n_agents} boats, model {config.env.model}")
    print(f"  {rerun.describe()}")
    supervisord = shutil.which("supervisord", path=str(Path(sys.executable).parent)) or shutil.which("supervisord")
    command = [supervisord, "-n", "-c", str(conf)] if supervisord else [sys.executable, "-m",
                                                                       "supervisor.supervisord", "-n", "-c", str(conf)]
    proc = subprocess.Popen(command, start_new_session=True)
    stopping = {"flag": False}

    def stop(*_: Any) -> None:
        if not stopping["flag"]:
            stopping["flag"] = True
            print("\nstopping every process ...", flush=True)
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    threading.Thread(target=write_baselines, args=(run_dir, dataclasses.asdict(config.env)), daemon=True).start()
    started = time.monotonic()
    period = max(2.0, config.distributed.status_period_s)
    next_line, next_bottleneck = started + period, started + BOTTLENECK_EVERY_S
    waits = WaitHistory(BOTTLENECK_EVERY_S)
    try:
        while proc.poll() is None:
            time.sleep(0.2)
            now = time.monotonic()
            if args.duration is not None and now - started >= args.duration:
                stop()
            if now >= next_line and not stopping["flag"]:
                fresh = fresh_reports(run_dir)
                waits.observe(fresh, now)
                print(f"[{now - started:6.0f} s] {progress_line(run_dir, fresh)}", flush=True)
                next_line = now + period
                if now >= next_bottleneck:
                    print(f"[{now - started:6.0f} s] {waits.line()}", flush=True)
                    next_bottleneck = now + BOTTLENECK_EVERY_S
        code = proc.wait()
    finally:
        if proc.poll() is None:
            stop()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"stopped; {progress_line(run_dir)}")
    return 0 if code in (0, -signal.SIGTERM) else code


def status(args: Any) -> int:
    run_dir = Path(args.run)
    if not run_dir.exists():
        raise ValueError(f"RUN: {run_dir} does not exist")
    if not (run_dir / "config.toml").is_file() and not (run_dir / "status").is_dir():
        raise ValueError(f"RUN: {run_dir} is not a run directory (no config.toml, no status/)")
    from rich.console import Console
    from rich.table import Table

    states = _supervisor_states(run_dir)
    table = Table(title=f"lakefleet status {run_dir}")
    for column in ("process", "state", "age s", "env steps/s", "inserts/s", "samples/s", "updates/s", "version",
                   "lag", "waited %", "size", "rejected", "refused msgs", "missing msgs"):
        table.add_column(column)
    reports = read_status(run_dir)
    learner_version = reports.get("learner-0", {}).get("values", {}).get("weights_version", 0)
    for name in sorted(set(reports) | set(states)):
        v = reports.get(name, {}).get("values", {})
        age = time.time() - reports[name]["time"] if name in reports else float("nan")
        version = v.get("weights_version")
        lag = learner_version - version if (version is not None and name.startswith("actor")) else None
        # an actor's share of time waiting on the flow signal, the learner's waiting for a batch
        waited = v.get("flow_wait_s_per_s", v.get("batch_wait_s_per_s"))
        table.add_row(name, states.get(name, "-"), f"{age:.0f}", _f(v.get("env_steps_per_s")),
                      _f(v.get("inserts_per_s")), _f(v.get("samples_per_s")), _f(v.get("updates_per_s")),
                      _f(version), _f(lag), "" if waited is None else f"{100 * min(1.0, waited):.0f}",
                      _f(v.get("size")), _f(v.get("rejected")),
                      *(_f(v.get(key, 0.0 if name.startswith("replay") else None))
                        for key in ("refused_messages", "missing_messages")))
    Console().print(table)
    fresh = fresh_reports(run_dir)
    print(progress_line(run_dir, fresh))
    print(bottleneck_line(*wait_shares(fresh), "the last report"))
    return 0


def _f(value: float | None) -> str:
    return "" if value is None else f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def _supervisor_states(run_dir: Path) -> dict[str, str]:
    conf = run_dir / "supervisord.conf"
    ctl = shutil.which("supervisorctl", path=str(Path(sys.executable).parent)) or shutil.which("supervisorctl")
    if not conf.exists() or ctl is None:
        return {}
    try:
        out = subprocess.run([ctl, "-c", str(conf), "status"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.TimeoutExpired):
        return {}
    states = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1].isupper():
            states["learner-0" if parts[0] == "learner" else parts[0]] = parts[1]  # its status file's name
    return states
