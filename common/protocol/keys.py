"""The key-expression layout of a run: every key one of ``keys.*`` builds, who puts it and what travels on it.
``<run>`` and ``<role>`` are single chunks of letters, digits and ``_.-`` (at most
64), ``<shard>`` and ``<id>`` integers >= 0.

    lakefleet/<run>/replay/<shard>/insert      put        actor -> shard       wire.Transitions
    lakefleet/<run>/replay/<shard>/sample      queryable  learner <-> shard    SampleRequest -> SampleReply
    lakefleet/<run>/replay/<shard>/priorities  put        learner -> shard     wire.PriorityUpdate
    lakefleet/<run>/replay/<shard>/flow        put        shard -> actors      wire.FlowSignal
    lakefleet/<run>/weights                    put        learner -> actors    wire.Weights
    lakefleet/<run>/weights/latest             queryable  learner's last       wire.Weights (for late joiners)
    lakefleet/<run>/weights/version            put        learner -> actors    wire.WeightsVersion
    lakefleet/<run>/status/<role>/<id>         put        any, each period     wire.Status
    lakefleet/<run>/episodes/<actor>           put        actor -> learner     wire.EpisodeReport (one finished episode)
    lakefleet/<run>/alive/<role>/<id>          liveliness token while the process is up
    lakefleet/<run>/join                       queryable  host <-> learner     JoinRequest -> JoinReply
    lakefleet/<run>/control                    put        launcher -> hosts    wire.Stop

``lakefleet/*/join`` (``keys.join_any()``) is how a joining host that knows only an endpoint finds the run.
"""

from __future__ import annotations

import re

CHUNK_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")  # a run, role or host name: one key chunk


def _chunk(what: str, value: str) -> str:
    if not isinstance(value, str) or not CHUNK_RE.fullmatch(value):
        raise ValueError(f"{what}: must match {CHUNK_RE.pattern}, got {value!r}")
    return value


def _index(what: str, value: int) -> str:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"{what}: must be an integer >= 0, got {value!r}")
    return str(value)


class keys:  # noqa: N801 (a namespace, read as keys.insert(run, shard))
    """The key expressions of a run (see the module docstring)."""

    ROOT = "lakefleet"

    @staticmethod
    def run(run: str) -> str:
        return f"{keys.ROOT}/{_chunk('run', run)}"

    @staticmethod
    def insert(run: str, shard: int) -> str:
        return f"{keys.run(run)}/replay/{_index('shard', shard)}/insert"

    @staticmethod
    def sample(run: str, shard: int) -> str:
        return f"{keys.run(run)}/replay/{_index('shard', shard)}/sample"

    @staticmethod
    def priorities(run: str, shard: int) -> str:
        return f"{keys.run(run)}/replay/{_index('shard', shard)}/priorities"

    @staticmethod
    def flow(run: str, shard: int) -> str:
        return f"{keys.run(run)}/replay/{_index('shard', shard)}/flow"

    @staticmethod
    def weights_latest(run: str) -> str:
        return f"{keys.run(run)}/weights/latest"

    @staticmethod
    def weights_version(run: str) -> str:
        return f"{keys.run(run)}/weights/version"

    @staticmethod
    def status(run: str, role: str, id: int) -> str:
        return f"{keys.run(run)}/status/{_chunk('role', role)}/{_index('id', id)}"

    @staticmethod
    def episodes(run: str, actor: int) -> str:
        return f"{keys.run(run)}/episodes/{_index('actor', actor)}"

    @staticmethod
    def episodes_all(run: str) -> str:
        return f"{keys.run(run)}/episodes/*"

    @staticmethod
    def status_all(run: str) -> str:
        return f"{keys.run(run)}/status/*/*"

    @staticmethod
    def alive(run: str, role: str, id: int) -> str:
        return f"{keys.run(run)}/alive/{_chunk('role', role)}/{_index('id', id)}"

    @staticmethod
    def alive_all(run: str) -> str:
        return f"{keys.run(run)}/alive/*/*"

    @staticmethod
    def join(run: str) -> str:
        return f"{keys.run(run)}/join"

    @staticmethod
    def join_any() -> str:
        return f"{keys.ROOT}/*/join"

    @staticmethod
    def control(run: str) -> str:
        return f"{keys.run(run)}/control"

    @staticmethod
    def role_and_id(key: str) -> tuple[str, int]:
        """``(role, id)`` from a ``status`` or ``alive`` key; ``ValueError`` for any other key."""
        parts = str(key).split("/")
        if len(parts) != 5 or parts[0] != keys.ROOT or parts[2] not in ("status", "alive"):
            raise ValueError(f"not a status or alive key: {key!r}")
        if not CHUNK_RE.fullmatch(parts[3]) or not parts[4].isdigit():
            raise ValueError(f"bad role or id in {key!r}")
        return parts[3], int(parts[4])
