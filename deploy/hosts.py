"""Hosts of a run: which processes a host runs and where they listen (``HostPlan``), the checks of ports,
endpoints and passwords before anything starts, the supervisord file of a host, and the link between the
learner's host and the hosts that join it (``HostLink``: the join handshake, the learner's liveliness, the
stop announcement).

The learner listens on ``tcp/127.0.0.1:<port>``; shards and actors connect to it and find each other by
gossip (see ``common.runtime.transport``). With ``--listen tcp/ADDRESS:PORT`` (several hosts) each process of
a host listens on a port of its own counted up from that one and dials the others itself, so zenoh re-dials
every link after it drops (it does not re-dial peers it learnt of by gossip).
"""

from __future__ import annotations

import dataclasses
import re
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import view as viz
from common.config import CommandError, TrainConfig
from common.protocol import wire
from common.runtime import transport
from common.runtime.service import chunk_name, run_name, write_json_atomic
from deploy import viewer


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
        return [tcp_endpoint(host, port + j) for j in range(len(self.members()))] if port else []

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


def tcp_endpoint(host: str, port: int) -> str:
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

    def _decode(self, payload: bytes, expect: type[wire.M]) -> wire.M | None:
        try:
            return wire.decode(payload, expect)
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
        message = self._decode(payload, wire.Status)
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
        if self._decode(payload, wire.Stop) is not None:
            self.why = "the learner's host stops the run"
            self.stop_heard.set()

    def on_episode(self, _key: str, payload: bytes) -> None:
        message = self._decode(payload, wire.EpisodeReport)
        if message is not None and self.metrics is not None:
            self.episodes += 1
            self.metrics.write({**message.as_floats(), "episode": self.episodes})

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
                          wire.encode(wire.Stop(by="launcher")))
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


def open_link(plan: HostPlan, run_dir: Path, config: TrainConfig, session=None) -> HostLink | None:
    """The launcher's ``HostLink`` over ``session`` (default: a new one, as the host's processes open theirs);
    None, with a line, if zenoh refuses (the run goes on without the mirror)."""
    if session is None:
        try:
            session = plan.open_session()
        except (ValueError, RuntimeError) as err:  # zenoh raises its own errors as RuntimeError-like
            print(f"lakefleet up: no launcher session ({err}); other hosts' processes are not shown", flush=True)
            return None
    return HostLink(session, plan, run_dir, config)


def host_name() -> str:
    return chunk_name(socket.gethostname(), "host")


def local_address(host: str, port: int) -> str:
    """This machine's address on the route to ``host`` (a UDP socket's connect picks it; nothing is sent)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as probe:
        probe.connect((host, port))
        return probe.getsockname()[0]


def ask_to_join(session, endpoint: str, auth_file: str | None, run: str | None, actors: int,
                 shards: int) -> wire.JoinReply:
    if not transport.wait_for_peers(session, 1, JOIN_TIMEOUT_S):
        who = f"the first line of {auth_file}" if auth_file else "no password (--insecure)"
        raise CommandError(f"lakefleet up --join: {endpoint} takes TCP connections but refused this host within "
                           f"{JOIN_TIMEOUT_S:.0f} s: a wrong password (this host presents {who}; the learner's "
                           "auth file must list it) or not a lakefleet learner")
    key = transport.keys.join(run) if run else transport.keys.join_any()
    request = wire.encode(wire.JoinRequest(host_name(), actors, shards))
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
