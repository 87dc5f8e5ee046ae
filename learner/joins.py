"""The learner's join desk: how a host that joins a running run (``lakefleet up --join``) learns what it runs.

A joining host knows one endpoint. It queries ``lakefleet/*/join`` there with a ``wire.JoinRequest`` (its
name, how many actors and shards it will run); the learner answers with a ``wire.JoinReply``: the run's name in
the key layout, the run's resolved config (so nothing is copied by hand) and the ids handed to that host.

Ids are never handed out twice in a run: actors from ``distributed.actors`` up (the learner's own host runs
``0 .. distributed.actors-1``), shards from ``replay.shards`` up (the declared ones are ``0 .. K-1``). What
was handed to whom is kept in ``RUN/hosts.json`` (written atomically), so a restarted learner goes on from
there, and ``lakefleet status`` names each process's host from it.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.config import TrainConfig, dump_toml
from common.protocol import wire
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter
from common.runtime.service import write_json_atomic

HOSTS_FILE = "hosts.json"


def read_hosts(run_dir: Path) -> dict[str, Any]:
    """``RUN/hosts.json`` as written by the join desk (``{}`` when no host joined)."""
    try:
        document = json.loads((Path(run_dir) / HOSTS_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return document if isinstance(document, dict) else {}


def host_of(hosts: dict[str, Any], role: str, index: int) -> str | None:
    """The joined host that runs ``role``-``index`` (``"actor"`` or ``"replay"``), or None."""
    field = {"actor": "actors", "replay": "shards"}.get(role)
    for entry in hosts.get("hosts", []):
        if field and index in entry.get(field, []):
            return str(entry.get("host"))
    return None


class JoinDesk:
    """Answers join queries for one run (``answer`` is the queryable's responder)."""

    def __init__(self, run_dir: Path, run: str, config: TrainConfig, bad_input: BadInputCounter) -> None:
        self.path = Path(run_dir) / HOSTS_FILE
        self.run = run
        self.bad_input = bad_input
        self.config_bytes = np.frombuffer(dump_toml(config).encode("utf-8"), dtype=np.uint8)
        state = read_hosts(Path(run_dir))
        self.next_actor = max(int(state.get("next_actor", 0)), config.distributed.actors)
        self.next_shard = max(int(state.get("next_shard", 0)), config.replay.shards)
        self.hosts: list[dict[str, Any]] = list(state.get("hosts", []))
        self._lock = threading.Lock()

    @property
    def joined(self) -> int:
        return len(self.hosts)

    def answer(self, payload: bytes) -> bytes:
        try:
            request = wire.decode(payload, wire.JoinRequest)
        except wire.WireError as err:
            self.bad_input.reject(err)
            raise transport.Refusal(wire.REFUSAL_BAD_REQUEST, str(err)) from None
        with self._lock:
            first_actor, first_shard = self.next_actor, self.next_shard
            self.next_actor += request.actors
            self.next_shard += request.shards
            self.hosts.append({"host": request.host, "time": time.time(),
                               "actors": list(range(first_actor, self.next_actor)),
                               "shards": list(range(first_shard, self.next_shard))})
            write_json_atomic(self.path, {"next_actor": self.next_actor, "next_shard": self.next_shard,
                                          "hosts": self.hosts})
            actors_total = self.next_actor
        return wire.encode(wire.JoinReply(self.run, self.config_bytes, first_actor, request.actors, actors_total,
                                          first_shard, request.shards))
