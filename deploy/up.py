"""``lakefleet up``: a local training stack under supervisord, and ``lakefleet status RUN``.

``up`` resolves the config, writes ``RUN/config.toml`` and ``RUN/supervisord.conf`` (1 learner, K replay
shards, N actors), and runs ``supervisord`` in the foreground (the ``supervisor`` package). supervisord
restarts a process that dies. Ctrl-C or SIGTERM (or ``--duration``) stops everything: supervisord sends
SIGTERM to every process group and waits for them; ``up`` returns when supervisord has exited, so nothing is
left behind. While running, one progress line every few seconds shows the rates from the processes' own
reports (``RUN/status/*.json``) and the recent episodes from ``RUN/metrics.csv``, beside greedy's and random
safe search's levels on the run's lake (``RUN/baselines.json``, computed at start); every minute, and once
more at the end, ``RUN/curve.png`` is redrawn: the episodes' final uncertainty against the run's minutes, with
greedy and the floor (where one exists for the run's missions) as lines (``RunCurve``).

Rerun (``--rerun``, ``deploy.viewer.plan_stack``): by default every learner and actor writes
``RUN/rerun/<role>-<index>.rrd`` (``lakefleet view RUN``); with ``serve`` a supervisord program ``rerun`` runs
one gRPC server (127.0.0.1, port 9876 or a free one, printed) that every process streams to and viewers join
at any time; with ``spawn`` the launcher starts a viewer and every process streams to it.

The learner listens on ``tcp/127.0.0.1:<port>``; shards and actors connect to it and find each other by
gossip (see ``common.runtime.transport``). With ``--listen tcp/ADDRESS:PORT`` (several hosts, ``HostPlan``)
each process of a host listens on a port of its own counted up from that one and dials the others itself,
so zenoh re-dials every link after it drops (it does not re-dial peers it learnt of by gossip).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common.config import CommandError, EnvSettings, TrainConfig, dump_toml, load_config, parse_overrides
from common.protocol import wire
from common.runtime import recording as viz
from common.runtime import transport
from common.runtime.service import chunk_name, read_status, run_name, write_json_atomic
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


def _socket_path(run_dir: Path) -> Path:
    path = run_dir / "supervisor.sock"
    if len(str(path)) < 100:  # unix socket paths are limited to ~108 bytes
        return path
    return Path(tempfile.mkdtemp(prefix="lakefleet-")) / "supervisor.sock"


@dataclasses.dataclass(frozen=True)
class HostPlan:
    """What one host's supervisord runs, and how its processes reach the run.

    The learner's host (``lakefleet up``) runs the learner, shards ``0 .. K-1`` and actors ``0 .. N-1``; a
    joining host (``lakefleet up --join``) runs only the actors and shards whose ids the learner handed it.
    ``seed`` is the endpoint the learner listens on and every other process connects to; ``auth_file``
    (absolute) or ``insecure``: how endpoints other than loopback are allowed.

    ``listen`` None: every process listens on a loopback port of its own and finds the others by gossip
    (one host). ``listen`` ``tcp/ADDRESS:PORT``: this host's ``members()`` listen on consecutive ports from
    PORT (the learner's host: the learner on the seed itself, then the launcher, the shards, the actors), and
    each dials the seed, ``peers`` (the other hosts' endpoints) and this host's members before it, so every
    pair of processes has a link one of them dialled; zenoh re-dials those after a cut, which it does not do
    for peers it learnt of by gossip. PORT 0: each on any free port, the links within the host by gossip."""

    run: str
    seed: str
    learner: bool = True
    shards: tuple[int, ...] = ()
    joined_shards: bool = False
    actors: tuple[int, ...] = ()
    actors_total: int = 1
    listen: str | None = None
    peers: tuple[str, ...] = ()
    auth_file: str | None = None
    insecure: bool = False

    @property
    def remote(self) -> tuple[str, ...]:
        """The processes' flags for those endpoints (none on loopback without a password file)."""
        if self.auth_file:
            return ("--allow-remote", "--auth-file", self.auth_file)
        return ("--allow-remote", "--insecure") if self.insecure else ()

    def members(self) -> list[str]:
        """This host's zenoh sessions in port order: its processes and its launcher."""
        return ((["learner-0"] if self.learner else []) + ["launcher"] + [f"replay-{k}" for k in self.shards]
                + [f"actor-{i}" for i in self.actors])

    def endpoints(self) -> list[str]:
        """What ``members()`` listen on, in order; empty where they take any free port."""
        if self.listen is None:
            return []
        host, port = host_and_port("--listen", self.listen)
        return [_tcp(host, port + j) for j in range(len(self.members()))] if port else []

    def listen_of(self, name: str) -> str:
        """The endpoint member ``name`` listens on."""
        if name == "learner-0":
            return self.seed
        if self.listen is None:
            return transport.endpoint(0)
        fixed = self.endpoints()
        return fixed[self.members().index(name)] if fixed else self.listen

    def dials_of(self, name: str) -> list[str]:
        """The endpoints member ``name`` connects to (see the class docstring)."""
        fixed = self.endpoints()
        before = fixed[: self.members().index(name)] if fixed else []
        own = self.listen_of(name)
        dials = [self.seed, *self.peers, *before]
        return [e for j, e in enumerate(dials) if e != own and e not in dials[:j]]

    def reach(self, name: str) -> str:
        """Member ``name``'s command-line flags for all of the above."""
        flags = ["--listen", self.listen_of(name), *(f for e in self.dials_of(name) for f in ("--connect", e)),
                 *self.remote]
        return " ".join(flags)

    def open_session(self):
        """The launcher's zenoh session, as this host's processes open theirs."""
        return transport.open_session([self.listen_of("launcher")], self.dials_of("launcher"),
                                      allow_remote=bool(self.remote), auth_file=self.auth_file,
                                      insecure=self.insecure)

    def process_names(self) -> list[str]:
        """The names of this host's processes as their status files and reports name them."""
        return [name for name in self.members() if name != "launcher"]


def check_ports(plan: HostPlan) -> None:
    """``ValueError`` naming ``--listen`` if a port ``plan``'s members are to listen on is taken here."""
    fixed = plan.endpoints()
    if not fixed:  # loopback or any free port: nothing fixed to check
        return
    for name, endpoint in zip(plan.members(), fixed, strict=True):
        host, port = host_and_port("--listen", endpoint)
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as zenoh binds: TIME_WAIT is no obstacle
            try:
                probe.bind((host, port))
            except OSError as err:
                first, last = host_and_port("--listen", fixed[0])[1], host_and_port("--listen", fixed[-1])[1]
                raise ValueError(f"--listen: port {port} on {host} ({name}) cannot be bound ({err.strerror or err}); "
                                 f"this host's processes listen on ports {first}-{last}: give --listen another "
                                 "port") from None


def learner_host_endpoints(seed: str, config: TrainConfig) -> tuple[str, ...]:
    """What the learner's host's members listen on, from its seed and the run's config (``local_plan``'s
    layout): a joining host dials each of them."""
    return tuple(HostPlan(run="", seed=seed, listen=seed, shards=tuple(range(config.replay.shards)),
                          actors=tuple(range(config.distributed.actors))).endpoints())


def check_remote(endpoints: list[str], auth_file: str | None, insecure: bool) -> str | None:
    """The absolute path of ``auth_file`` (read once here: a missing or malformed file is refused before
    anything starts), or None; ``ValueError`` for both at once, or for an endpoint other than loopback with
    neither."""
    if auth_file and insecure:
        raise ValueError("--auth-file and --insecure: give one of them, not both")
    if auth_file:
        transport.read_auth_file(auth_file)
        return str(Path(auth_file).resolve())
    remote = [e for e in endpoints if not transport.is_loopback(e)]
    if remote and not insecure:
        raise ValueError(f"--auth-file: the endpoint {remote[0]} is reachable from other hosts, so the run needs "
                         "zenoh authentication (--auth-file F, see deploy/README.md) or --insecure on a trusted "
                         "network")
    return None


def host_and_port(what: str, endpoint: str) -> tuple[str, int]:
    """``("10.0.0.1", 7447)`` from ``tcp/10.0.0.1:7447``; ``ValueError`` naming ``what`` otherwise."""
    match = re.fullmatch(r"tcp/([^:/\s]+|\[[0-9a-fA-F:.]+\]):(\d{1,5})", str(endpoint))
    if not match or not 0 <= int(match.group(2)) <= 65535:
        raise ValueError(f"{what}: expected a zenoh TCP endpoint tcp/HOST:PORT, got {endpoint!r}")
    return match.group(1).strip("[]"), int(match.group(2))


def _tcp(host: str, port: int) -> str:
    return f"tcp/{'[' + host + ']' if ':' in host else host}:{port}"


def local_plan(config: TrainConfig, run_dir: Path, listen: str | None = None, auth_file: str | None = None,
               insecure: bool = False) -> HostPlan:
    """The learner's host: every role of the run. ``listen`` (``up --listen``): the endpoint other hosts
    join at; the learner listens there and this host's other processes on the next ports."""
    if listen is not None and host_and_port("--listen", listen)[1] == 0:
        raise ValueError(f"--listen: the learner's host needs a port other hosts can join at, got {listen!r}")
    seed = listen or transport.endpoint(config.distributed.port)
    return HostPlan(run=run_name(run_dir), seed=seed, shards=tuple(range(config.replay.shards)),
                    actors=tuple(range(config.distributed.actors)), actors_total=config.distributed.actors,
                    listen=listen, auth_file=check_remote([seed], auth_file, insecure), insecure=insecure)


def supervisord_conf(config: TrainConfig, run_dir: Path, python: str = sys.executable,
                     rerun: viewer.StackPlan | None = None, rerun_every: int = viz.DEFAULT_EVERY,
                     plan: HostPlan | None = None) -> str:
    """The supervisord configuration of one host of a run (every path absolute); ``rerun``: how the
    processes log to Rerun (default: each saves its own file); ``plan``: which processes (default: every
    role, on this machine's loopback)."""
    rerun = rerun or viewer.plan_stack("save", python)
    run_dir = run_dir.resolve()
    plan = plan or local_plan(config, run_dir)
    logs = run_dir / "logs"
    base = f"{python} -m deploy.cli"
    common = f"--run-dir {run_dir} --run {plan.run}"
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
        return (f"[program:{name}]\ncommand={' '.join(command.split())}\ndirectory={Path.cwd()}\n"
                f"priority={priority}\n"
                "autostart=true\nautorestart=true\nstartsecs=2\nstartretries=1000\n"
                "stopsignal=TERM\nstopwaitsecs=30\nstopasgroup=true\nkillasgroup=true\n"
                f"redirect_stderr=true\nstdout_logfile={logs / (name + '.log')}\nstdout_logfile_maxbytes=20MB\n"
                f"stdout_logfile_backups=2\nenvironment={env}\n")

    if rerun.server_command:
        sections.append(program("rerun", rerun.server_command, 5))
    rerun_flag = f"--rerun {rerun.child_mode}"
    threads = config.distributed.learner_threads
    if plan.learner:
        sections.append(program("learner", f"{base} learner {common} {plan.reach('learner-0')} "
                                           f"--threads {threads} {rerun_flag}", 10))
    joined = "--joined" if plan.joined_shards else ""
    for k in plan.shards:
        sections.append(program(f"replay-{k}", f"{base} replay {common} --shard {k} {joined} "
                                               f"{plan.reach(f'replay-{k}')}", 20))
    for i in plan.actors:
        sections.append(program(f"actor-{i}", f"{base} actor {common} --id {i} --actors {plan.actors_total} "
                                              f"{plan.reach(f'actor-{i}')} {rerun_flag} "
                                              f"--rerun-every {rerun_every}", 30))
    return "\n".join(sections)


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


def write_baselines(run_dir: Path, env: EnvSettings) -> None:
    """Compute what greedy and random safe search reach on the run's lake and write ``baselines.json``, with
    the floor over the same missions where one exists (``evaluation.harness.floor_level``) (``lakefleet up``
    runs it in a thread at start; a failure is one log line, the run goes on)."""
    try:
        from evaluation.harness import baseline_levels, floor_level

        levels = baseline_levels(env)
        try:
            floor = floor_level(env, missions=levels["missions"])
        except (OSError, ValueError) as err:  # a damaged floor file: the run goes on without the line
            print(f"lakefleet up: no floor line ({type(err).__name__}: {err})", flush=True)
            floor = None
        if floor is not None:
            levels["floor"] = floor
        (run_dir / BASELINES_FILE).write_text(json.dumps(levels))
    except (OSError, ValueError, RuntimeError) as err:
        print(f"lakefleet up: baselines not computed ({type(err).__name__}: {err})", flush=True)


CURVE_FILE = "curve.png"  # in the run directory: the run's learning curve, redrawn as it goes
CURVE_EVERY_S = 60.0
CURVE_MAX_DOTS = 20_000  # the faint per-episode dots drawn at most (the window means use every episode)


class RunCurve:
    """``RUN/curve.png``: the final uncertainty of every finished episode (``RUN/metrics.csv``) against the
    run's minutes, its mean per window, and greedy's level and the floor (``RUN/baselines.json``) as
    horizontal lines. ``update`` reads only the rows appended since the last call, then redraws the picture
    (matplotlib's Agg canvas, no pyplot: safe off the main thread) and replaces the file whole."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self._reset()

    def _reset(self) -> None:
        self.offset = 0
        self.columns: tuple[int, int] | None = None  # wall_seconds' and final_uncertainty's positions
        self.t: list[float] = []
        self.y: list[float] = []

    def _read(self) -> None:
        path = self.run_dir / "metrics.csv"
        if not path.is_file():
            return
        with path.open("rb") as f:
            if f.seek(0, os.SEEK_END) < self.offset:  # a file shorter than what was read: another one, from the top
                self._reset()
            f.seek(self.offset)
            data = f.read()
        end = data.rfind(b"\n") + 1  # a row being written is read next time
        lines = data[:end].decode(errors="replace").splitlines()
        if self.columns is None and lines:
            header = next(csv.reader([lines.pop(0)]))
            if "wall_seconds" not in header or "final_uncertainty" not in header:
                raise ValueError(f"{path}: no wall_seconds or final_uncertainty column")
            self.columns = (header.index("wall_seconds"), header.index("final_uncertainty"))
        self.offset += end
        if self.columns is None:
            return
        for row in csv.reader(lines):
            try:
                t, y = float(row[self.columns[0]]), float(row[self.columns[1]])
            except (IndexError, ValueError):  # a row cut short by a crash: left out
                continue
            self.t.append(t)
            self.y.append(y)

    def update(self) -> Path | None:
        """Read the new episodes and redraw; the file written, or None before the first episode."""
        self._read()
        if not self.t:
            return None
        import numpy as np
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from learner.metrics import windowed

        t, y = np.asarray(self.t), np.asarray(self.y)
        minutes = t / 60.0
        window_s = 60.0 * max(1, int(np.ceil(t.max() / 3600.0)))  # at most ~60 windows an hour
        fig = Figure(figsize=(8, 4.5))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        stride = max(1, len(t) // CURVE_MAX_DOTS)
        ax.plot(minutes[::stride], y[::stride], ".", ms=2, alpha=0.25, color="C0",
                label=f"an episode ({len(t):,}{', every ' + str(stride) + 'th drawn' if stride > 1 else ''})")
        means = windowed(t, y, window_s)
        ax.plot([(w["start_s"] + w["end_s"]) / 120.0 for w in means], [w["mean"] for w in means], "-", lw=2,
                color="C0", label=f"mean per {window_s / 60:g} min")
        levels = read_baselines(self.run_dir)
        on = f"on {levels.get('missions', '?')} default mission{'s' if levels.get('missions') != 1 else ''}"
        for name, colour, style in (("greedy", "C3", "--"), ("floor", "k", ":")):
            if isinstance(levels.get(name), (int, float)):
                what = "the floor (best-known plans)" if name == "floor" else name
                ax.axhline(levels[name], color=colour, ls=style, lw=1.5, label=f"{what} {on}: {levels[name]:.4f}")
        ax.set_xlabel("minutes of training")
        ax.set_ylabel("final mean uncertainty of an episode")
        ax.set_title(f"{self.run_dir.name}: learning curve (lower is better)", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        fig.tight_layout()
        path = self.run_dir / CURVE_FILE
        partial = path.with_name(f".{CURVE_FILE}.partial")
        fig.savefig(partial, dpi=100, format="png")
        os.replace(partial, path)  # a reader never sees half a picture
        return path


class CurveUpdates:
    """``RunCurve`` redrawn every ``CURVE_EVERY_S`` in a thread of its own (the progress lines never wait on
    matplotlib); a failure is one log line (again only when it changes), never the launcher's end."""

    def __init__(self, run_dir: Path, every_s: float = CURVE_EVERY_S) -> None:
        self.curve = RunCurve(run_dir)
        self.every_s = every_s
        self.next = time.monotonic() + every_s
        self.thread: threading.Thread | None = None
        self.lock = threading.Lock()
        self.said = ""

    def _update(self) -> None:
        with self.lock:
            try:
                self.curve.update()
            except Exception as err:  # noqa: BLE001 - a picture must never stop the run
                line = f"lakefleet up: {CURVE_FILE} not updated ({type(err).__name__}: {err})"
                if line != self.said:
                    print(line, flush=True)
                    self.said = line

    def tick(self, now: float) -> None:
        if now < self.next or (self.thread is not None and self.thread.is_alive()):
            return
        self.next = now + self.every_s
        self.thread = threading.Thread(target=self._update, name="curve", daemon=True)
        self.thread.start()

    def final(self, timeout_s: float = 60.0) -> None:
        """The last picture, with every episode of the run (after its processes stopped)."""
        if self.thread is not None:
            self.thread.join(timeout_s)
        self._update()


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
    shown = [f"{name} {levels[name]:.4f}" for name in ("greedy", "rss", "floor") if name in levels]
    missions = levels.get("missions", "?")
    return f" ({', '.join(shown)} on {missions} mission{'' if missions == 1 else 's'})" if shown else ""


LEARNER_GONE_S = 60.0  # a joining host stops when the learner's liveliness token has been gone this long
JOIN_TIMEOUT_S = 10.0  # how long `up --join` waits for the TCP connection, the zenoh session and the reply


class HostLink:
    """The launcher's own zenoh session: it mirrors the reports of other hosts' processes into
    ``RUN/status`` (so ``lakefleet status`` and the progress line show every host), and on the learner's host
    announces the run's stop on ``control``; on a joining host it hears that announcement, writes the
    episodes the run's actors report into its own ``RUN/metrics.csv`` and watches the learner's liveliness."""

    def __init__(self, session, plan: HostPlan, run_dir: Path, config: TrainConfig) -> None:
        self.session, self.plan, self.run_dir, self.config = session, plan, run_dir, config
        self.local = set(plan.process_names())
        self.stop_heard = threading.Event()
        self.why = ""
        self.labels: dict[str, str] = {}  # process name -> its host, looked up once per process
        self.learner_gone_since: float | None = None
        self._entities = [transport.subscribe(session, transport.keys.status_all(plan.run), self.on_status)]
        self.metrics = None
        if not plan.learner:
            from learner.metrics import MetricsWriter

            self.metrics = MetricsWriter(run_dir / "metrics.csv")
            self.episodes = 0
            self._entities += [transport.subscribe(session, transport.keys.control(plan.run), self.on_control),
                               transport.subscribe(session, transport.keys.episodes_all(plan.run), self.on_episode),
                               transport.watch_alive(session, plan.run, self.on_alive)]

    def _decode(self, payload: bytes) -> wire.Status | None:
        try:
            return wire.decode(payload, wire.Status)
        except wire.WireError as err:
            print(f"lakefleet up: a message refused ({err})", flush=True)
            return None

    def host_label(self, role: str, index: int) -> str:
        from learner.joins import host_of, read_hosts

        joined = host_of(read_hosts(self.run_dir), role, index)
        if joined:
            return joined
        declared = {"learner": 1, "actor": self.config.distributed.actors, "replay": self.config.replay.shards}
        if index < declared.get(role, 0):
            return "the learner's host" if not self.plan.learner else "this host"
        return "another host"

    def on_status(self, _key: str, payload: bytes) -> None:
        message = self._decode(payload)
        if message is None:
            return
        name = f"{message.role}-{message.id}"
        if name in self.local:  # this host's processes write their own files
            return
        if name not in self.labels:  # hosts.json changes only when a host joins: read it for a new process only
            self.labels[name] = self.host_label(message.role, message.id)
        write_json_atomic(self.run_dir / "status" / f"{name}.json",
                          {"role": message.role, "id": message.id, "pid": None, "time": time.time(),
                           "host": self.labels[name], "values": dict(message.values)})

    def on_control(self, _key: str, payload: bytes) -> None:
        message = self._decode(payload)
        if message is not None and message.values.get("stopping", 0) > 0:
            self.why = "the learner's host stops the run"
            self.stop_heard.set()

    def on_episode(self, _key: str, payload: bytes) -> None:
        message = self._decode(payload)
        if message is not None and self.metrics is not None:
            self.episodes += 1
            self.metrics.write({**message.values, "episode": self.episodes})

    def on_alive(self, role: str, index: int, alive: bool) -> None:
        if role == "learner":
            self.learner_gone_since = None if alive else time.monotonic()

    def check_learner(self, now: float) -> None:
        """A joining host stops once the learner has been gone ``LEARNER_GONE_S`` (its host died or was cut
        off without saying so; a learner restarted by supervisord comes back within seconds)."""
        if self.learner_gone_since is not None and now - self.learner_gone_since >= LEARNER_GONE_S:
            self.why = f"the learner has been gone for {LEARNER_GONE_S:.0f} s"
            self.stop_heard.set()

    def announce_stop(self) -> None:
        try:
            transport.put(self.session, transport.keys.control(self.plan.run),
                          wire.encode(wire.Status("launcher", 0, {"stopping": 1.0})))
            time.sleep(0.3)  # let it leave before the session closes
        except Exception as err:  # noqa: BLE001 - stopping goes on regardless
            print(f"lakefleet up: the stop was not announced to joined hosts ({err})", flush=True)

    def close(self) -> None:
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.metrics is not None:
            self.metrics.close()
        self.session.close()


def _open_link(plan: HostPlan, run_dir: Path, config: TrainConfig, session=None) -> HostLink | None:
    """The launcher's ``HostLink`` over ``session`` (default: a new one, as the host's processes open theirs);
    None, with a line, if zenoh refuses (the run goes on without the mirror)."""
    if session is None:
        try:
            session = plan.open_session()
        except (ValueError, RuntimeError) as err:  # zenoh raises its own errors as RuntimeError-like
            print(f"lakefleet up: no launcher session ({err}); other hosts' processes are not shown", flush=True)
            return None
    return HostLink(session, plan, run_dir, config)


def up(args: Any) -> int:
    if getattr(args, "join", None):
        return join(args)
    rerun = viewer.plan_stack(getattr(args, "rerun", "save"))  # refuses a bad --rerun before anything is written
    if getattr(args, "resume", None):
        run_dir = Path(args.resume)
        if not (run_dir / "config.toml").exists():
            raise ValueError(f"--resume: {run_dir} has no config.toml")
        config = load_config(TrainConfig, run_dir / "config.toml", parse_overrides(getattr(args, "set", None)))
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
    """The updates the learner last reported (0 before its first report)."""
    return float(read_status(run_dir).get("learner-0", {}).get("values", {}).get("updates", 0.0))


def _supervise(run_dir: Path, conf: Path, config: TrainConfig, plan: HostPlan, duration: float | None,
               session=None, updates: int | None = None) -> int:
    """Run this host's supervisord in the foreground with the progress lines until a signal, ``duration``,
    the learner's reported ``updates`` (a budget in work, not in time: the learner's host only), or (a joining
    host) the learner's host stopping the run; then stop every process and return."""
    supervisord = shutil.which("supervisord", path=str(Path(sys.executable).parent)) or shutil.which("supervisord")
    command = [supervisord, "-n", "-c", str(conf)] if supervisord else [sys.executable, "-m",
                                                                       "supervisor.supervisord", "-n", "-c", str(conf)]
    proc = subprocess.Popen(command, start_new_session=True)
    link = _open_link(plan, run_dir, config, session)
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


def _host_name() -> str:
    return chunk_name(socket.gethostname(), "host")


def _local_address(host: str, port: int) -> str:
    """This machine's address on the route to ``host`` (a UDP socket's connect picks it; nothing is sent)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        probe.connect((host, port))
        return probe.getsockname()[0]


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
        listen = args.listen or _tcp(_local_address(host, port), port)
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
        reply = _ask_to_join(session, endpoint, args.auth_file, getattr(args, "run", None), actors, shards)
        run_dir = Path(args.out or f"runs/{reply.run}-{_host_name()}")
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
    print(f"lakefleet up: joined run {reply.run} at {endpoint} as {_host_name()}; run directory {run_dir}")
    ports = plan.endpoints()
    where = f"{ports[0]} .. {host_and_port('--listen', ports[-1])[1]}" if ports else plan.listen
    print(f"  this host runs {', '.join(plan.process_names())} (listening on {where})")
    print(f"  {rerun.describe()}")
    # the same progress line as the learner's host, baselines included
    threading.Thread(target=write_baselines, args=(run_dir, config.env), daemon=True).start()
    return _supervise(run_dir, conf, config, plan, getattr(args, "duration", None), session=session)


def _ask_to_join(session, endpoint: str, auth_file: str | None, run: str | None, actors: int,
                 shards: int) -> wire.JoinReply:
    if not transport.wait_for_peers(session, 1, JOIN_TIMEOUT_S):
        who = f"the first line of {auth_file}" if auth_file else "no password (--insecure)"
        raise CommandError(f"lakefleet up --join: {endpoint} takes TCP connections but refused this host within "
                           f"{JOIN_TIMEOUT_S:.0f} s: a wrong password (this host presents {who}; the learner's "
                           "auth file must list it) or not a lakefleet learner")
    key = transport.keys.join(run) if run else transport.keys.join_any()
    request = wire.encode(wire.JoinRequest(_host_name(), actors, shards))
    answers = transport.query_all(session, key, request, timeout=JOIN_TIMEOUT_S)
    replies = []
    for _key, answer in answers:
        if isinstance(answer, transport.QueryError):
            raise CommandError(f"lakefleet up --join: the learner refused to hand out ids ({answer})")
        try:
            replies.append(wire.decode(answer, wire.JoinReply))
        except wire.WireError as err:
            raise CommandError(f"lakefleet up --join: the learner's answer is refused ({err})") from None
    if not replies:
        raise CommandError(f"lakefleet up --join: no lakefleet learner answered at {endpoint} within "
                           f"{JOIN_TIMEOUT_S:.0f} s{f' for run {run}' if run else ''}")
    runs = sorted({r.run for r in replies})
    if len(runs) > 1:
        raise CommandError(f"lakefleet up --join: {len(runs)} runs answer at {endpoint} ({', '.join(runs)}); "
                           "choose one with --run NAME")
    return replies[0]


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
