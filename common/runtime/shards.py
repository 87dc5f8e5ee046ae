"""Which replay shards a run has right now: what actors send to and the learner samples from.

A run declares ``replay.shards`` shards, ``0 .. K-1``; they belong to it for its whole life. A declared shard
that is down (killed, restarting under supervisord, behind a cut link) stays in the set: actors wait for it
and the learner's sampler skips it until it answers, as before hosts could join. A host that joins a running
run (``lakefleet up --join``) may add shards; the learner hands them ids ``K, K+1, ...`` and they are in the
set while their liveliness token (``alive/replay/<k>``) is up, and out of it once it is gone (their host left;
what they held leaves with them). So the rule is one line: declared, or joined and alive.

The set changes on a zenoh thread (the liveliness subscriber); readers take ``current()``, a sorted tuple, and
compare ``version`` to see whether it changed since they last looked (to declare or drop a publisher on their
own thread).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from common.runtime import transport


class ShardSet:
    """The shards of ``run`` in rotation: ``0 .. declared-1`` always, and joined ones (ids >= ``declared``)
    while they are alive. ``on_change(shard, added)`` is called (on zenoh's thread) when a joined one comes or
    goes."""

    def __init__(self, session, run: str, declared: int,
                 on_change: Callable[[int, bool], None] | None = None) -> None:
        if declared < 1:
            raise ValueError(f"declared: a run has at least one shard, got {declared}")
        self.declared = declared
        self._joined: set[int] = set()
        self._lock = threading.Lock()
        self._current = tuple(range(declared))
        self.version = 0
        self._on_change = on_change
        self._watch = transport.watch_alive(session, run, self._alive) if session is not None else None

    def _alive(self, role: str, index: int, alive: bool) -> None:
        if role != "replay" or index < self.declared:
            return
        self.update(index, alive)

    def update(self, shard: int, alive: bool) -> None:
        """A joined shard ``shard`` came up (True) or went (False)."""
        with self._lock:
            before = shard in self._joined
            if alive == before:
                return
            if alive:
                self._joined.add(shard)
            else:
                self._joined.discard(shard)
            self._current = tuple(range(self.declared)) + tuple(sorted(self._joined))
            self.version += 1
        if self._on_change is not None:
            self._on_change(shard, alive)

    def current(self) -> tuple[int, ...]:
        return self._current

    def __contains__(self, shard: object) -> bool:
        return shard in self._current

    def __len__(self) -> int:
        return len(self._current)

    def close(self) -> None:
        if self._watch is not None:
            try:
                self._watch.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing already
                pass
