"""``lakefleet up``: a local training stack under supervisord, and ``lakefleet status RUN``.

``up`` resolves the config, writes ``RUN/config.toml`` and ``RUN/supervisord.conf`` (1 learner, K replay
shards, N actors), and runs ``supervisord`` in the foreground (the ``supervisor`` package). supervisord
restarts a process that dies. Ctrl-C or SIGTERM (or ``--duration``) stops everything: supervisord sends
SIGTERM to every process group and waits for them; ``up`` returns when supervisord has exited, so nothing is
left behind. While running it shows the progress lines and redraws ``RUN/curve.png`` (``deploy.progress``).

Rerun (``--rerun``, ``deploy.viewer.plan_stack``): by default every learner and actor writes
``RUN/rerun/<role>-<index>.rrd`` (``lakefleet view RUN``); with ``serve`` a supervisord program ``rerun`` runs
one gRPC server (127.0.0.1, port 9876 or a free one, printed) that every process streams to and viewers join
at any time; with ``spawn`` the launcher starts a viewer and every process streams to it.

Where each host's processes listen, the supervisord file and the joining of other hosts: ``deploy.hosts``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from common import view as viz
from common.config import CommandError, TrainConfig, dump_toml, flag_overrides, load_config
from common.protocol import wire
from common.runtime import transport
from common.runtime.service import read_status, status_path
from deploy import viewer
from deploy.hosts import (
    JOIN_TIMEOUT_S,
    HostPlan,
    ask_to_join,
    check_ports,
    check_remote,
    host_and_port,
    host_name,
    learner_host_endpoints,
    local_address,
    local_plan,
    open_link,
    supervisord_conf,
    tcp_endpoint,
)
from deploy.progress import (
    BOTTLENECK_EVERY_S,
    CURVE_FILE,
    CurveUpdates,
    WaitHistory,
    bottleneck_line,
    fresh_reports,
    progress_line,
    wait_shares,
    write_baselines,
)


def default_actors(shards: int) -> int:
    """One actor per spare core: cores - shards - 1 (the learner), at least 1."""
    return max(1, (os.cpu_count() or 1) - shards - 1)


def resolve_config(args: Any) -> TrainConfig:
    """The run's config from --config/--set and the launcher flags (flags win)."""
    overrides = flag_overrides(args)  # (--actors 0: one per spare core, as distributed.actors)
    config = load_config(TrainConfig, getattr(args, "config", None), overrides)  # a bad setting stops here
    if "learner.device" not in overrides and not getattr(args, "config", None):
        import torch  # (after the settings are checked: importing torch takes seconds)

        # the same network and settings either way (docs/agent.md, "The update"); only the learner's device moves
        device = "cuda" if torch.cuda.is_available() else "cpu"
        config = dataclasses.replace(config, learner=dataclasses.replace(config.learner, device=device))
    if config.distributed.actors == 0:
        config = dataclasses.replace(config, distributed=dataclasses.replace(
            config.distributed, actors=default_actors(config.replay.shards)))
    if config.distributed.port == 0:
        config = dataclasses.replace(config, distributed=dataclasses.replace(
            config.distributed, port=transport.free_port()))
    return config


def up(args: Any) -> int:
    if getattr(args, "join", None):
        return join(args)
    rerun = viewer.plan_stack(getattr(args, "rerun", "save"))  # refuses a bad --rerun before anything is written
    if getattr(args, "resume", None):
        run_dir = Path(args.resume)
        if not (run_dir / "config.toml").exists():
            raise ValueError(f"--resume: {run_dir} has no config.toml")
        # a resumed run keeps its processes and network: only --set and --seed change it
        config = load_config(TrainConfig, run_dir / "config.toml", flag_overrides(args, only=("seed",)))
        config = dataclasses.replace(config, distributed=dataclasses.replace(config.distributed,
                                                                             port=transport.free_port()))
    else:
        if getattr(args, "listen", None):  # a bad endpoint or a missing password file: said before any import
            check_remote([args.listen], getattr(args, "auth_file", None), getattr(args, "insecure", False))
        config = resolve_config(args)
        run_dir = Path(args.out or f"runs/up-{time.strftime('%Y%m%d-%H%M%S')}")
    plan = local_plan(config, run_dir, getattr(args, "listen", None), getattr(args, "auth_file", None),
                      getattr(args, "insecure", False))
    check_ports(plan)  # with --listen: the ports this host's processes take, free before anything starts
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "logs").mkdir(exist_ok=True)
    (run_dir / "config.toml").write_text(dump_toml(config))
    if rerun.spawn_port:
        viewer.spawn_viewer(rerun.spawn_port)
    conf = run_dir / "supervisord.conf"
    conf.write_text(supervisord_conf(config, run_dir, rerun=rerun,
                                     rerun_every=getattr(args, "rerun_every", viz.DEFAULT_EVERY), plan=plan))
    print(f"lakefleet up: run directory {run_dir}")
    print(f"  network {config.network.kind} on {config.learner.device} "
          f"({'CUDA present' if config.learner.device.startswith('cuda') else 'no CUDA'}), "
          f"{config.distributed.actors} actors x {config.lakes} lakes, {config.replay.shards} replay shards, "
          f"map {config.env.map}, {config.env.n_agents} boats, model {config.env.model}")
    if getattr(args, "listen", None):
        print(f"  other hosts join with: lakefleet up --join {plan.seed} --auth-file F [--actors N] [--shards K]")
    print(f"  {rerun.describe()}")
    threading.Thread(target=write_baselines, args=(run_dir, config.env), daemon=True).start()
    return _supervise(run_dir, conf, config, plan, getattr(args, "duration", None),
                      updates=getattr(args, "updates", None))


def _learner_updates(run_dir: Path) -> float:
    """The updates the learner last reported (0 before its first report): its status file alone."""
    try:
        return float(json.loads(status_path(run_dir, "learner", 0).read_text())["values"]["updates"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0


def _supervise(run_dir: Path, conf: Path, config: TrainConfig, plan: HostPlan, duration: float | None,
               session=None, updates: int | None = None) -> int:
    """Run this host's supervisord in the foreground with the progress lines until a signal, ``duration``,
    the learner's reported ``updates`` (a budget in work, not in time: the learner's host only), or (a joining
    host) the learner's host stopping the run; then stop every process and return."""
    supervisord = shutil.which("supervisord", path=str(Path(sys.executable).parent)) or shutil.which("supervisord")
    command = [supervisord, "-n", "-c", str(conf)] if supervisord else [sys.executable, "-m",
                                                                       "supervisor.supervisord", "-n", "-c", str(conf)]
    proc = subprocess.Popen(command, start_new_session=True)
    link = open_link(plan, run_dir, config, session)
    stopping = {"flag": False}

    def stop(*_: Any) -> None:
        if not stopping["flag"]:
            stopping["flag"] = True
            print("\nstopping every process ...", flush=True)
            if link is not None and plan.learner:
                link.announce_stop()  # joined hosts stop theirs
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    started = time.monotonic()
    period = max(2.0, config.distributed.status_period_s)
    next_line, next_bottleneck, next_count = started + period, started + BOTTLENECK_EVERY_S, started
    waits = WaitHistory(BOTTLENECK_EVERY_S)
    curve = CurveUpdates(run_dir)
    try:
        while proc.poll() is None:
            time.sleep(0.2)
            now = time.monotonic()
            if duration is not None and now - started >= duration:
                stop()
            if updates is not None and not stopping["flag"] and now >= next_count:
                next_count = now + 0.5
                if _learner_updates(run_dir) >= updates:
                    stop()
            if link is not None and not stopping["flag"]:
                link.check_learner(now)
                if link.stop_heard.is_set():
                    print(f"\nlakefleet up: {link.why}", flush=True)
                    stop()
            if now >= next_line and not stopping["flag"]:
                fresh = fresh_reports(run_dir)
                waits.observe(fresh, now)
                print(f"[{now - started:6.0f} s] {progress_line(run_dir, fresh)}", flush=True)
                next_line = now + period
                if now >= next_bottleneck:
                    print(f"[{now - started:6.0f} s] {waits.line()}", flush=True)
                    next_bottleneck = now + BOTTLENECK_EVERY_S
            if not stopping["flag"]:
                curve.tick(now)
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
        if link is not None:
            link.close()
    curve.final()
    print(f"stopped; {progress_line(run_dir)}")
    if (run_dir / CURVE_FILE).is_file():
        print(f"learning curve: {run_dir / CURVE_FILE}")
    return 0 if code in (0, -signal.SIGTERM) else code


def join(args: Any) -> int:
    """``lakefleet up --join ENDPOINT``: start this host's share of a running run (see ``HostPlan``)."""
    for flag in ("resume", "config", "network", "device"):
        if getattr(args, flag, None):
            raise ValueError(f"--{flag}: a joining host takes the run's settings from its learner; leave it out")
    if getattr(args, "set", None):
        raise ValueError("--set: a joining host takes the run's settings from its learner; leave it out")
    endpoint = args.join
    host, port = host_and_port("--join", endpoint)
    shards = 0 if args.shards is None else args.shards
    # default: one actor per core not given to a shard (at least one if no shard); --actors 0: shards only
    cores = os.cpu_count() or 1
    actors = args.actors if args.actors is not None else max(0 if shards else 1, cores - shards)
    if shards < 0 or actors < 0:
        raise ValueError(f"--actors/--shards: must be >= 0, got {actors} and {shards}")
    if actors > wire.MAX_JOIN_ROLES or shards > wire.MAX_JOIN_ROLES:
        raise ValueError(f"--actors/--shards: at most {wire.MAX_JOIN_ROLES} each")
    try:  # default: the address that routes to the learner, the learner's port number
        listen = args.listen or tcp_endpoint(local_address(host, port), port)
    except OSError as err:
        why = err.strerror or err
        raise CommandError(f"lakefleet up --join: {endpoint} is unreachable (no route: {why})") from None
    host_and_port("--listen", listen)
    # how this host reaches the run; the ids it runs come with the learner's reply (as many as asked for)
    reach = HostPlan(run="", seed=endpoint, learner=False, listen=listen, shards=tuple(range(shards)),
                     actors=tuple(range(actors)),
                     auth_file=check_remote([endpoint, listen], args.auth_file, args.insecure), insecure=args.insecure)
    check_ports(reach)
    rerun = viewer.plan_stack(getattr(args, "rerun", "save"))
    try:  # a plain TCP connection first: "unreachable" is then told apart from "refused our password"
        socket.create_connection((host, port), timeout=JOIN_TIMEOUT_S).close()
    except OSError as err:
        raise CommandError(f"lakefleet up --join: {endpoint} is unreachable ({err.strerror or err})") from None
    session = reach.open_session()
    try:
        reply = ask_to_join(session, endpoint, args.auth_file, getattr(args, "run", None), actors, shards)
        run_dir = Path(args.out or f"runs/{reply.run}-{host_name()}")
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        (run_dir / "config.toml").write_text(reply.config_text())
        try:
            config = load_config(TrainConfig, run_dir / "config.toml")
        except ValueError as err:
            raise CommandError(f"lakefleet up --join: the run's config is refused here ({err}); are both hosts "
                               "on the same lakefleet version?") from None
    except BaseException:
        session.close()
        raise
    plan = dataclasses.replace(reach, run=reply.run, joined_shards=True,
                               shards=tuple(range(reply.first_shard, reply.first_shard + reply.shards)),
                               actors=tuple(range(reply.first_actor, reply.first_actor + reply.actors)),
                               actors_total=reply.actors_total, peers=learner_host_endpoints(endpoint, config))
    session.close()  # the launcher's own session dials the learner host's processes too (see HostPlan)
    session = plan.open_session()
    conf = run_dir / "supervisord.conf"
    conf.write_text(supervisord_conf(config, run_dir, rerun=rerun,
                                     rerun_every=getattr(args, "rerun_every", viz.DEFAULT_EVERY), plan=plan))
    print(f"lakefleet up: joined run {reply.run} at {endpoint} as {host_name()}; run directory {run_dir}")
    ports = plan.endpoints()
    where = f"{ports[0]} .. {host_and_port('--listen', ports[-1])[1]}" if ports else plan.listen
    print(f"  this host runs {', '.join(plan.process_names())} (listening on {where})")
    print(f"  {rerun.describe()}")
    # the same progress line as the learner's host, baselines included
    threading.Thread(target=write_baselines, args=(run_dir, config.env), daemon=True).start()
    return _supervise(run_dir, conf, config, plan, getattr(args, "duration", None), session=session)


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
    for column in ("process", "host", "state", "age s", "env steps/s", "inserts/s", "samples/s", "updates/s", "version",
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
        host = "this host" if name in states else reports.get(name, {}).get("host", "this host")
        table.add_row(name, host, states.get(name, "-"), f"{age:.0f}", _f(v.get("env_steps_per_s")),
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
