"""``lakefleet up --join``: the learner's join desk (ids handed out once, kept across a restart, bad requests
counted), the shard rotation rule, the joining host's plan, and a real ``up --listen`` joined by a real
``up --join`` on this machine's loopback (the config the joining host writes, byte for byte). The join across
two network namespaces, with a cut link, is ``tests/test_hosts.py``."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import TrainConfig, load_config, parse_overrides
from common.protocol import wire
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.shards import ShardSet
from deploy.hosts import (
    HostPlan,
    check_ports,
    check_remote,
    host_and_port,
    learner_host_endpoints,
    local_plan,
    supervisord_conf,
)
from learner.joins import JoinDesk, host_of, read_hosts


def _config(actors: int = 3, shards: int = 2) -> TrainConfig:
    return load_config(TrainConfig, None, parse_overrides([f"distributed.actors={actors}", f"replay.shards={shards}"]))


def _ask(desk: JoinDesk, host: str, actors: int, shards: int) -> wire.JoinReply:
    return wire.decode(desk.answer(wire.encode(wire.JoinRequest(host, actors, shards))), wire.JoinReply)


def test_the_join_desk_hands_out_each_id_once_and_remembers_across_a_restart(tmp_path):
    config = _config(actors=3, shards=2)
    desk = JoinDesk(tmp_path, "r1", config, BadInputCounter("learner-0"))
    first = _ask(desk, "host-a", 4, 1)
    second = _ask(desk, "host-b", 2, 0)
    # the learner's own host runs actors 0..2 and shards 0..1: the joiners get what follows, in order
    assert (first.first_actor, first.actors, first.first_shard, first.shards) == (3, 4, 2, 1)
    assert (second.first_actor, second.actors, second.first_shard, second.shards) == (7, 2, 3, 0)
    assert (first.actors_total, second.actors_total) == (7, 9)
    assert first.run == "r1"
    assert load_config(TrainConfig, None, None) != config  # the reply's config is the run's, not the defaults
    path = tmp_path / "from-reply.toml"
    path.write_text(first.config_text())
    assert load_config(TrainConfig, path) == config
    hosts = read_hosts(tmp_path)
    assert [h["host"] for h in hosts["hosts"]] == ["host-a", "host-b"]
    assert host_of(hosts, "actor", 5) == "host-a" and host_of(hosts, "replay", 2) == "host-a"
    assert host_of(hosts, "actor", 8) == "host-b" and host_of(hosts, "actor", 1) is None  # 1: the learner's host

    restarted = JoinDesk(tmp_path, "r1", config, BadInputCounter("learner-0"))  # a learner restart
    third = _ask(restarted, "host-c", 1, 1)
    assert (third.first_actor, third.first_shard) == (9, 3)  # not 3 and 2 again
    assert json.loads((tmp_path / "hosts.json").read_text())["next_actor"] == 10


def test_a_bad_join_request_is_refused_and_counted_and_the_desk_serves_on(tmp_path):
    counter = BadInputCounter("learner-0")
    desk = JoinDesk(tmp_path, "r1", _config(), counter)
    for bad in (b"", b"\x93\x01", wire.encode(wire.Status("actor", 1, {}))):
        with pytest.raises(transport.Refusal) as refused:
            desk.answer(bad)
        assert refused.value.code == wire.REFUSAL_BAD_REQUEST
    too_many = wire.encode(wire.JoinRequest("h", 1, 1)).replace(b"\xa6actors\x01", b"\xa6actors\xcd\x03\xe8")
    with pytest.raises(transport.Refusal, match="actors"):
        desk.answer(too_many)  # 1000 actors: past MAX_JOIN_ROLES
    assert counter.total == 4 and not (tmp_path / "hosts.json").exists()  # nothing handed out
    assert _ask(desk, "h", 1, 0).first_actor == 3  # positive control: a good one right after


def test_the_rotation_holds_the_declared_shards_always_and_joined_ones_while_alive():
    changes = []
    shards = ShardSet(None, "r1", 2, on_change=lambda k, added: changes.append((k, added)))
    assert shards.current() == (0, 1)
    shards.update(5, True)
    shards.update(3, True)
    assert shards.current() == (0, 1, 3, 5) and 5 in shards and len(shards) == 4
    version = shards.version
    shards.update(3, True)  # already in: no change
    assert shards.version == version
    shards.update(5, False)
    assert shards.current() == (0, 1, 3) and 5 not in shards
    assert changes == [(5, True), (3, True), (5, False)]
    shards._alive("replay", 1, False)  # a declared shard going down stays in (it is waited for)
    shards._alive("actor", 7, True)  # other roles are not shards
    assert shards.current() == (0, 1, 3)
    with pytest.raises(ValueError, match="declared"):
        ShardSet(None, "r1", 0)


def _flags(command: str, flag: str) -> list[str]:
    words = command.split()
    return [words[j + 1] for j, w in enumerate(words[:-1]) if w == flag]


def test_a_joining_host_runs_only_its_share(tmp_path):
    config = _config(actors=3, shards=2)
    auth = tmp_path / "auth"
    auth.write_text("me:secret\n")
    auth.chmod(0o600)
    auth_file = check_remote(["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"], str(auth), False)
    seed = "tcp/10.0.0.5:7447"
    plan = HostPlan(run="r1", seed=seed, learner=False, shards=(2,), joined_shards=True, actors=(3, 4),
                    actors_total=5, listen="tcp/10.0.0.6:7447", peers=learner_host_endpoints(seed, config),
                    auth_file=auth_file)
    conf = supervisord_conf(config, tmp_path / "joined", plan=plan)
    programs = [line.split(":", 1)[1].rstrip("]") for line in conf.splitlines() if line.startswith("[program:")]
    assert programs == ["replay-2", "actor-3", "actor-4"]  # no learner, no declared shard
    commands = dict(zip(programs, [line for line in conf.splitlines() if line.startswith("command=")], strict=True))
    assert all("--run r1" in c and f"--auth-file {auth}" in c and "secret" not in c for c in commands.values())
    assert "--shard 2 --joined" in commands["replay-2"] and "--actors 5" in commands["actor-3"]
    assert plan.process_names() == ["replay-2", "actor-3", "actor-4"]

    learner_host = local_plan(config, tmp_path / "run", seed, str(auth))
    assert learner_host.process_names() == ["learner-0", "replay-0", "replay-1", "actor-0", "actor-1", "actor-2"]
    conf_here = supervisord_conf(config, tmp_path / "run", plan=learner_host)
    names_here = [line.split(":", 1)[1].rstrip("]") for line in conf_here.splitlines() if line.startswith("[program:")]
    lines_here = [line for line in conf_here.splitlines() if line.startswith("command=")]
    commands_here = dict(zip(names_here, lines_here, strict=True))
    # the layout written out by hand: the learner's host counts up from the seed (learner, launcher, shards,
    # actors), the joining host from its own --listen (launcher, shards, actors)
    here = {"learner": 7447, "launcher": 7448, "replay-0": 7449, "replay-1": 7450, "actor-0": 7451,
            "actor-1": 7452, "actor-2": 7453}
    there = {"launcher": 7447, "replay-2": 7448, "actor-3": 7449, "actor-4": 7450}
    listens = {f"tcp/10.0.0.5:{port}": name for name, port in here.items()}
    listens.update({f"tcp/10.0.0.6:{port}": f"there:{name}" for name, port in there.items()})
    dials = {name: _flags(c, "--connect") for name, c in commands_here.items()}
    dials.update({f"there:{name}": _flags(c, "--connect") for name, c in commands.items()})
    dials["launcher"], dials["there:launcher"] = learner_host.dials_of("launcher"), plan.dials_of("launcher")
    for name, c in [*commands_here.items(), *((f"there:{n}", c) for n, c in commands.items())]:
        assert _flags(c, "--listen") == [next(e for e, who in listens.items() if who == name)], (name, c)
    assert learner_host.listen_of("launcher") == "tcp/10.0.0.5:7448"
    assert plan.listen_of("launcher") == "tcp/10.0.0.6:7447"
    # every pair of sessions of the two hosts has one link, dialled by one side only (zenoh re-dials it)
    links = [frozenset((name, listens[e])) for name, out in dials.items() for e in out]
    assert len(links) == len(set(links)), dials
    everyone = sorted(listens.values())
    assert set(links) == {frozenset((a, b)) for a in everyone for b in everyone if a < b}, dials

    anywhere = dataclasses.replace(plan, listen="tcp/10.0.0.6:0")  # port 0: any free port, links by gossip
    assert anywhere.endpoints() == [] and anywhere.listen_of("actor-3") == "tcp/10.0.0.6:0"
    assert anywhere.dials_of("actor-3") == list(learner_host_endpoints(seed, config))
    local = local_plan(dataclasses.replace(config, distributed=dataclasses.replace(config.distributed, port=7000)),
                       tmp_path / "run")
    assert local.seed == "tcp/127.0.0.1:7000" and local.remote == () and local.listen is None
    assert local.listen_of("actor-0") == "tcp/127.0.0.1:0" and local.dials_of("actor-0") == [local.seed]
    check_ports(local)  # nothing fixed to check on one host
    with pytest.raises(ValueError, match="--listen"):
        local_plan(config, tmp_path / "run", "tcp/10.0.0.5:0", str(auth))  # nowhere to join at


def test_a_port_taken_is_refused_naming_listen(tmp_path):
    config = _config(actors=1, shards=1)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        plan = local_plan(config, tmp_path / "run", f"tcp/127.0.0.1:{port - 2}", insecure=True)  # replay-0: port
        with pytest.raises(ValueError, match=f"--listen: port {port} on 127.0.0.1 \\(replay-0\\)"):
            check_ports(plan)
    check_ports(plan)  # positive control: free again once the other socket is closed


def test_endpoints_and_passwords_are_checked_before_anything_starts(tmp_path):
    assert host_and_port("--join", "tcp/10.0.0.5:7447") == ("10.0.0.5", 7447)
    for bad in ("10.0.0.5:7447", "udp/10.0.0.5:7447", "tcp/10.0.0.5", "tcp/10.0.0.5:99999"):
        with pytest.raises(ValueError, match="--join"):
            host_and_port("--join", bad)
    with pytest.raises(ValueError, match="--auth-file"):
        check_remote(["tcp/10.0.0.5:7447"], None, False)  # another host's address, no password
    with pytest.raises(ValueError, match="not both"):
        check_remote(["tcp/10.0.0.5:7447"], str(tmp_path / "a"), True)
    with pytest.raises(ValueError):
        check_remote(["tcp/10.0.0.5:7447"], str(tmp_path / "missing"), False)
    seed = "tcp/127.0.0.1:7447"  # loopback needs nothing: positive control
    assert HostPlan("r", seed, auth_file=check_remote([seed], None, False)).remote == ()
    insecure = HostPlan("r", "tcp/10.0.0.5:7447", auth_file=check_remote(["tcp/10.0.0.5:7447"], None, True),
                        insecure=True)
    assert insecure.remote == ("--allow-remote", "--insecure")


# ----------------------------------------------------------------------------------------------------------
# A real join on one machine: `up --listen` and `up --join`, both on 127.0.0.1

HANG_S = 600.0  # bounds a hang only: on a 2-core machine loaded many times over a stack takes minutes to start


def _free_ports(count: int) -> int:
    """The first of ``count`` consecutive ports free on 127.0.0.1 a moment ago, below the ephemeral range (where
    the processes' own port-0 sockets land), so no other socket is likely to take one before it is bound."""
    rng = random.Random()
    for _ in range(200):
        first = rng.randrange(20000, 32000 - count)
        probes = []
        try:
            for port in range(first, first + count):
                probe = socket.socket()
                probes.append(probe)
                probe.bind(("127.0.0.1", port))
            return first
        except OSError:
            continue
        finally:
            for probe in probes:
                probe.close()
    raise AssertionError("no block of free ports on 127.0.0.1")


def _json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _stop(procs: list[subprocess.Popen]) -> list[int]:
    for proc in procs:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    codes = []
    for proc in procs:
        try:
            codes.append(proc.wait(timeout=HANG_S))
        except subprocess.TimeoutExpired:
            proc.kill()
            codes.append(proc.wait(timeout=30))
    return codes


@pytest.mark.slow
def test_a_joining_host_writes_the_config_the_learner_handed_out_byte_for_byte(tmp_path):
    """``lakefleet up --listen`` (learner, one shard, one actor) and ``lakefleet up --join`` from a second run
    directory, both real launchers on 127.0.0.1: the joining host's ``config.toml`` is the listening host's
    ``config.toml`` byte for byte (both read from disk, nothing recomputed), and the joined launcher is live in
    the run (it mirrors the learner's reports into its own directory)."""
    from tests.test_fuzz import REPO, tiny_lake, tiny_settings, wait_until

    lake = tiny_lake(tmp_path)
    settings = [arg for s in tiny_settings(lake, seed=4242) for arg in ("--set", s)]
    run_dir, joined_dir = tmp_path / f"listen-{os.getpid()}", tmp_path / "joined"
    first = _free_ports(5)  # the listening host's learner, launcher, shard and actor; the joining launcher
    seed, joiner_listen = f"tcp/127.0.0.1:{first}", f"tcp/127.0.0.1:{first + 4}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    out = {name: (tmp_path / f"{name}.out").open("w") for name in ("listener", "joiner")}

    def said(name: str) -> str:
        if not out[name].closed:
            out[name].flush()
        return (tmp_path / f"{name}.out").read_text(errors="replace")

    def launch(name: str, *args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", "--rerun", "off", *args], cwd=REPO,
                                stdout=out[name], stderr=subprocess.STDOUT, env=env)

    procs = [launch("listener", "--listen", seed, "--out", str(run_dir), "--actors", "1", "--shards", "1",
                    *settings)]
    try:
        # the learner has reported: its join desk answers (it is declared before the first report)
        wait_until(lambda: procs[0].poll() is not None or (run_dir / "status" / "learner-0.json").exists(), HANG_S,
                   "the listening host's learner to report")
        assert procs[0].poll() is None, said("listener")[-3000:]
        # a host that runs no process of its own: what it writes is the handoff alone
        procs.append(launch("joiner", "--join", seed, "--listen", joiner_listen, "--out", str(joined_dir),
                            "--actors", "0", "--shards", "0"))
        wait_until(lambda: procs[1].poll() is not None or (
            (joined_dir / "supervisord.conf").exists()
            and _json(joined_dir / "status" / "learner-0.json").get("host") == "the learner's host"
            and _json(run_dir / "status" / "learner-0.json").get("values", {}).get("hosts_joined") == 1), HANG_S,
            "the joining host to join and mirror the learner's reports")
        assert procs[1].poll() is None, said("joiner")[-3000:]
        handed_out = (run_dir / "config.toml").read_bytes()  # what `up --listen` wrote, the learner read and sent
        written = (joined_dir / "config.toml").read_bytes()
    finally:
        codes = _stop(procs[::-1])
        for stream in out.values():
            stream.close()
    assert written == handed_out, (written.decode(errors="replace"), handed_out.decode(errors="replace"))
    # the comparison has teeth: the run's config is this test's, not what any host would write by default
    text = handed_out.decode()
    assert str(lake) in text and "seed = 4242" in text and "n_agents = 2" in text, text
    assert f"joined run {run_dir.name}" in said("joiner"), said("joiner")[-3000:]
    assert codes == [0, 0], (codes, said("joiner")[-2000:], said("listener")[-2000:])
