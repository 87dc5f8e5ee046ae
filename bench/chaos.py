"""``lakefleet bench chaos --duration S``: a real training stack under faults for ``S`` seconds.

It starts ``lakefleet up`` (the defaults, or ``--config`` / ``--set``) and, while it trains:

- every ~``--kill-every`` s (60; each gap drawn uniformly from 0.5x..1.5x) kills a random role (the learner,
  a shard or an actor) with SIGKILL; supervisord restarts it, the learner from its checkpoint, a shard from
  its snapshot;
- every ~``--freeze-every`` s (300) cuts a role off the network by freezing it (SIGSTOP) for ``--freeze-s``
  (15 s, past zenoh's 10 s lease, so every peer drops its links to it), then lets it go on (SIGCONT) and
  reconnect. This is what a host that falls silent looks like to the others; a cut cable between two network
  namespaces is ``tests/test_hosts.py`` (it needs root);
- every ~``--spray-every`` s (20) sprays bad messages (random bytes, truncations, a wrong version, wrong
  fields) at the shards' insert, priority and sample keys and at the learner's episode key.

It samples the resident memory of every process (by role: a restarted process continues its role's line)
every 2 s, and at the end reads every role's counters, balances the transitions (sent by the actors =
inserted + refused at an inbox bound + counted missing + what the killed processes held), counts the bad
messages sprayed against the rejects counted, and evaluates the policies the run kept (``keep_every_minutes``,
``--every`` minutes) greedily on the scenarios: the policy must go on improving through the faults.

Outputs in ``--out`` (default ``runs/bench/chaos-TIME``): ``chaos.json`` (events, memory series, counters),
``memory.png``, and the run itself in ``run/``. A benchmark, not a test: it takes as long as it is told.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import CommandError

MEMORY_PERIOD_S = 2.0


def add_arguments(parser) -> None:
    """The options ``lakefleet bench chaos`` takes (the other benchmarks ignore them)."""
    group = parser.add_argument_group("chaos (lakefleet bench chaos)")
    group.add_argument("--duration", type=float, default=1800.0, metavar="S",
                       help="seconds the stack runs under faults")
    group.add_argument("--kill-every", type=float, default=60.0, metavar="S", help="mean seconds between SIGKILLs")
    group.add_argument("--freeze-every", type=float, default=300.0, metavar="S", help="mean seconds between link cuts")
    group.add_argument("--freeze-s", type=float, default=15.0, metavar="S",
                       help="seconds a cut lasts (the default outlasts the lease)")
    group.add_argument("--spray-every", type=float, default=20.0, metavar="S",
                       help="mean seconds between bad-message sprays")
    group.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the fault schedule")


def _note_rejects(rejects: dict[tuple[str, int], float], status: dict[str, dict[str, Any]]) -> None:
    """Keep the most rejects each process (role, pid) reported: a restarted one counts from zero again."""
    for name, report in status.items():
        key = (name, int(report.get("pid", 0)))
        rejects[key] = max(rejects.get(key, 0.0), float(report.get("values", {}).get("rejected", 0.0)))


def _value(status: dict[str, dict[str, Any]], role: str, key: str) -> float:
    return float(status.get(role, {}).get("values", {}).get(key, 0.0))


class Spray:
    """Bad messages at the stack's keys, from a zenoh session of our own; counts what it sent per target."""

    def __init__(self, run: str, port: int, shards: int, rng: np.random.Generator) -> None:
        from common.protocol import wire
        from common.protocol.transition import TransitionBatch
        from common.runtime import transport

        self.transport, self.rng, self.shards = transport, rng, shards
        self.session = transport.open_session(listen=[transport.endpoint(0)], connect=[transport.endpoint(port)])
        self.run = run
        n, water = 4, 8
        batch = TransitionBatch(
            uncertainty=np.zeros((n, water), np.float16), cells=np.zeros((n, 1, 2), np.int16),
            agent=np.zeros(n, np.int16), action=np.zeros(n, np.uint8), reward=np.zeros(n, np.float32),
            next_uncertainty=np.zeros((n, water), np.float16), next_cells=np.zeros((n, 1, 2), np.int16),
            discount=np.ones(n, np.float32), safe=np.zeros(n, np.uint8), next_safe=np.zeros(n, np.uint8),
            demo=np.zeros(n, np.uint8))
        # a batch of the wrong lake (8 water cells, 1 boat): well formed, refused by every shard of the run
        self.base = wire.encode(wire.Transitions(7777, 0, 0, np.ones(n, np.float32), batch))
        self.sent = {"shards": 0, "learner": 0, "sample_errors": 0}
        self.publishers: dict[str, Any] = {}

    def _payloads(self, count: int) -> list[bytes]:
        rng, base = self.rng, self.base
        out = []
        for _ in range(count):
            pick = int(rng.integers(0, 4))
            if pick == 0:
                out.append(rng.bytes(int(rng.integers(1, 512))))
            elif pick == 1:
                out.append(base[: int(rng.integers(1, len(base)))])
            elif pick == 2:
                out.append(b"\x82\xa1v\x63\xa4kind\xa5bogus")  # {"v": 99, "kind": "bogus"}
            else:
                out.append(base)  # the wrong lake's shape
        return out

    def _publisher(self, key: str):
        """A blocking, reliable publisher per key (as the roles' own), so that nothing is dropped here."""
        if key not in self.publishers:
            self.publishers[key] = self.transport.declare_data_publisher(self.session, key)
        return self.publishers[key]

    def spray(self, count: int = 20) -> None:
        keys = self.transport.keys
        for k in range(self.shards):
            for key in (keys.insert(self.run, k), keys.priorities(self.run, k)):
                for payload in self._payloads(count):
                    self._publisher(key).put(payload)
                    self.sent["shards"] += 1
            for payload in self._payloads(2):
                try:
                    self.transport.query_one(self.session, keys.sample(self.run, k), payload, timeout=5)
                except self.transport.QueryError:
                    self.sent["sample_errors"] += 1
                except TimeoutError:
                    pass
                self.sent["shards"] += 1
        for payload in self._payloads(count):
            self._publisher(keys.episodes(self.run, 7777)).put(payload)
            self.sent["learner"] += 1

    def close(self) -> None:
        for publisher in self.publishers.values():
            publisher.undeclare()
        self.session.close()


def _memory(run_dir: Path, status: dict[str, dict[str, Any]], up_pid: int) -> dict[str, float]:
    """Role -> resident MB now (the roles from their status files' pids, plus supervisord and ``up``)."""
    import psutil

    pids = {name: int(report["pid"]) for name, report in status.items() if "pid" in report}
    out = {}
    try:
        up = psutil.Process(up_pid)
        out["lakefleet-up"] = up.memory_info().rss / 2**20
        for child in up.children(recursive=True):
            if "supervisord" in " ".join(child.cmdline()):
                out["supervisord"] = child.memory_info().rss / 2**20
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        pass
    for name, pid in pids.items():
        try:
            out[name] = psutil.Process(pid).memory_info().rss / 2**20
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return out


def run(args) -> dict[str, list[dict[str, Any]]]:
    from bench.learning import evaluate_spec, kept_policies, run_scenarios
    from common.runtime import transport
    from common.runtime.service import read_status

    out = Path(args.out or f"runs/bench/chaos-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir = out / "run"
    run_dir.mkdir(parents=True, exist_ok=True)
    scenarios = run_scenarios(args)
    port = transport.free_port()
    settings = [f"keep_every_minutes={args.every}", f"distributed.port={port}", "distributed.status_period_s=1.0",
                *args.set]
    command = [sys.executable, "-m", "deploy.cli", "up", "--duration", str(args.duration), "--out", str(run_dir),
               "--rerun", "off", *[a for s in settings for a in ("--set", s)],
               *(["--config", args.config] if args.config else [])]
    print(f"chaos for {args.duration:g} s: {' '.join(command[2:])}", flush=True)
    rng = random.Random(args.seed)
    log = (run_dir / "bench.log").open("w")
    up = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    events: list[dict[str, Any]] = []
    memory: dict[str, list[tuple[float, float]]] = {}
    rejects: dict[tuple[str, int], float] = {}  # (role, pid) -> the most rejects that process reported
    spray: Spray | None = None
    started = time.monotonic()
    try:
        deadline = started + 300
        while len([n for n in read_status(run_dir) if n.startswith(("learner", "replay", "actor"))]) < 3 or \
                _value(read_status(run_dir), "learner-0", "updates") <= 0:
            if up.poll() is not None or time.monotonic() > deadline:
                raise CommandError(f"the stack did not start training; see {run_dir / 'bench.log'}")
            time.sleep(1.0)
        roles = sorted(n for n in read_status(run_dir) if n.startswith(("learner", "replay", "actor")))
        shards = sum(1 for n in roles if n.startswith("replay"))
        spray = Spray(run_dir.name, port, shards, np.random.default_rng(args.seed))
        began = time.monotonic()
        end = started + args.duration - 20  # the last faults leave the stack time to recover before it stops
        gap = lambda mean: rng.uniform(0.5 * mean, 1.5 * mean)  # noqa: E731
        next_kill, next_freeze, next_spray = began + gap(args.kill_every), began + gap(args.freeze_every), \
            began + gap(args.spray_every)
        next_memory, frozen = began, None
        print(f"training; faults begin (roles {roles})", flush=True)
        while time.monotonic() < end and up.poll() is None:
            now = time.monotonic()
            status = read_status(run_dir)
            _note_rejects(rejects, status)
            if now >= next_memory:
                for name, mb in _memory(run_dir, status, up.pid).items():
                    memory.setdefault(name, []).append((round(now - began, 1), round(mb, 1)))
                next_memory = now + MEMORY_PERIOD_S
            if frozen is not None and now >= frozen[2]:
                os.kill(frozen[1], signal.SIGCONT)
                events.append({"t": round(now - began, 1), "event": "resume", "role": frozen[0], "pid": frozen[1]})
                frozen = None
            if now >= next_kill:
                role = rng.choice(roles)
                pid = int(status.get(role, {}).get("pid", 0))
                if pid and (frozen is None or frozen[1] != pid):
                    os.kill(pid, signal.SIGKILL)
                    # how old its last report was: what it did since then is lost with it, uncounted
                    age = max(0.0, time.time() - float(status.get(role, {}).get("time", time.time())))
                    events.append({"t": round(now - began, 1), "event": "kill -9", "role": role, "pid": pid,
                                   "report_age_s": round(age, 2)})
                    print(f"{now - began:7.0f} s: kill -9 {role} ({pid})", flush=True)
                next_kill = now + gap(args.kill_every)
            if now >= next_freeze and frozen is None:
                role = rng.choice(roles)
                pid = int(status.get(role, {}).get("pid", 0))
                if pid:
                    os.kill(pid, signal.SIGSTOP)
                    frozen = (role, pid, now + args.freeze_s)
                    events.append({"t": round(now - began, 1), "event": f"cut {args.freeze_s:g} s", "role": role,
                                   "pid": pid})
                    print(f"{now - began:7.0f} s: cut {role} ({pid}) off for {args.freeze_s:g} s", flush=True)
                next_freeze = now + gap(args.freeze_every)
            if now >= next_spray:
                spray.spray()
                next_spray = now + gap(args.spray_every)
            time.sleep(0.5)
        if frozen is not None:
            os.kill(frozen[1], signal.SIGCONT)
        code = up.wait(timeout=args.duration + 600)
    finally:
        if spray is not None:
            spray.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
        log.close()
    # what only this process saw, kept before the report is made (``report(OUT)`` remakes it from here)
    _note_rejects(rejects, read_status(run_dir))
    counted = {}
    for (name, _), n in rejects.items():
        counted[name] = counted.get(name, 0.0) + n
    spray.sent["counted"] = counted
    (out / "chaos-raw.json").write_text(json.dumps({"events": events, "memory": memory, "spray": spray.sent}))
    if code != 0:
        raise CommandError(f"lakefleet up ended with exit code {code}; see {run_dir / 'bench.log'}")
    return _report(out, run_dir, events, memory, spray, scenarios, evaluate_spec, kept_policies, args)


def _report(out, run_dir, events, memory, spray, scenarios, evaluate_spec, kept_policies, args):
    from common.runtime.service import read_status

    final = read_status(run_dir)
    values = {name: report.get("values", {}) for name, report in final.items()}
    total = lambda prefix, key: sum(float(v.get(key, 0)) for n, v in values.items() if n.startswith(prefix))  # noqa: E731
    sent, inserted = total("actor", "sent"), total("replay", "inserts")
    refused, missing = total("replay", "refused_inserts"), total("replay", "missing_messages")
    kills = [e for e in events if e["event"] == "kill -9"]
    # What a kill -9 can take uncounted: a shard, the messages in its inbox (an actor sends while the inbox is
    # below the flow threshold) and the inserts since its last report; an actor, its sends since its last
    # report (then inserted > sent). At the run's mean rate over the age its last report had when it was
    # killed (recorded at the kill: a loaded machine reports late) plus two report periods, to be safe.
    seconds = max(1.0, max((t for series in memory.values() for t, _ in series), default=1.0))
    rate, period = sent / seconds, 2 * 1.0  # transitions/s over the run; distributed.status_period_s=1.0, twice
    shard_kills = sum(1 for e in kills if e["role"].startswith("replay"))
    bound = shard_kills * 16 * 64 + sum(rate * (e.get("report_age_s", 0.0) + period) for e in kills
                                        if e["role"].startswith(("replay", "actor")))
    unaccounted = sent - inserted - refused - missing
    balance = {"sent": sent, "inserted": inserted, "refused_at_bound": refused, "missing_counted": missing,
               "unaccounted": unaccounted, "bound": round(bound), "within_bound": abs(unaccounted) <= bound,
               "kills": len(kills), "cuts": sum(1 for e in events if e["event"].startswith("cut"))}
    counted = spray.sent.get("counted", {})  # summed over each role's processes (a restart starts at zero)
    bad = {"sprayed_at_shards": spray.sent["shards"], "sprayed_at_learner": spray.sent["learner"],
           "rejected_by_shards": sum(n for k, n in counted.items() if k.startswith("replay")),
           "rejected_by_learner": sum(n for k, n in counted.items() if k.startswith("learner")),
           "sample_error_replies": spray.sent["sample_errors"]}
    policies = kept_policies(run_dir)
    print(f"evaluating {len(policies)} kept policies on {len(scenarios.scenarios)} missions ...", flush=True)
    keep = ("uncertainty_mean", "uncertainty_std", "collisions_mean", "updates")
    curve = [{"minute": minute, **{k: v for k, v in evaluate_spec(f"drl:{path}", scenarios, scenarios.model,
                                                                  rmse=False).items() if k in keep}}
             for minute, path in policies]
    greedy = evaluate_spec("greedy", scenarios, scenarios.model, rmse=False)
    memory_rows = []
    for name, series in sorted(memory.items()):
        mb = np.array([m for _, m in series])
        third = max(1, len(mb) // 3)
        memory_rows.append({"process": name, "samples": len(mb), "first_MB": float(mb[0]),
                            "median_first_third_MB": float(np.median(mb[:third])),
                            "median_last_third_MB": float(np.median(mb[-third:])), "peak_MB": float(mb.max())})
    counters = [{"process": name, **{k: v.get(k, 0) for k in ("uptime_s", "inserts", "samples", "updates", "sent",
                                                             "episodes", "rejected", "refused_inserts",
                                                             "missing_messages", "restore_failures",
                                                             "checkpoint_failures", "snapshot_failures")}}
                for name, v in sorted(values.items())]
    restarts = {}
    for e in kills:
        restarts[e["role"]] = restarts.get(e["role"], 0) + 1
    (out / "chaos.json").write_text(json.dumps({"events": events, "memory": memory, "balance": balance,
                                                "bad_messages": bad, "counters": counters, "curve": curve,
                                                "greedy": greedy}, indent=1))
    _plot(out / "memory.png", memory, events, curve, greedy)
    print(f"wrote {out / 'chaos.json'} and {out / 'memory.png'}", flush=True)
    return {
        "faults (kills per role; cuts)": [{"role": r, "kills": n} for r, n in sorted(restarts.items())]
        + [{"role": "(link cuts)", "kills": balance["cuts"]}],
        "transitions: sent = inserted + refused + missing + what killed processes held": [balance],
        "bad messages: sprayed and counted": [bad],
        "memory per process (MB; a restarted process continues its role)": memory_rows,
        "counters at the end": counters,
        "kept policies, greedy, on the scenarios (U(t=T))": curve
        + [{"minute": "greedy", "uncertainty_mean": greedy["uncertainty_mean"],
            "uncertainty_std": greedy["uncertainty_std"], "collisions_mean": greedy["collisions_mean"]}],
    }


def _plot(path: Path, memory, events, curve, greedy) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 7))
    for name, series in sorted(memory.items()):
        t = [s / 60 for s, _ in series]
        top.plot(t, [m for _, m in series], label=name, lw=1)
    for e in events:
        top.axvline(e["t"] / 60, color="red" if e["event"] == "kill -9" else "grey", lw=0.5, alpha=0.5)
    top.set_xlabel("minutes (red: a kill -9, grey: a link cut and its end)")
    top.set_ylabel("resident memory, MB")
    top.legend(fontsize=7, ncol=3)
    minutes = [row["minute"] for row in curve]
    bottom.errorbar(minutes, [row["uncertainty_mean"] for row in curve], [row["uncertainty_std"] for row in curve],
                    marker="o", label="kept policy, greedy")
    bottom.axhline(greedy["uncertainty_mean"], color="black", ls="--", label="greedy planner")
    bottom.set_xlabel("minutes of training")
    bottom.set_ylabel("U(t=T), mean over the missions")
    bottom.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
