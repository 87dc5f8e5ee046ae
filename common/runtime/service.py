"""What every long-running process of the distributed system shares: the run directory, its config,
command-line endpoints, a Zenoh session with a liveliness token, periodic status reports, clean shutdown.

A process (``actors.service``, ``replay.service``, ``learner.service``) builds a ``Service``, wires its role
into it, and calls ``service.loop(step)``. Reports go three ways each ``status_period_s``: a log line with the
rates, a ``wire.Status`` put on ``lakefleet/<run>/status/<role>/<id>``, and ``RUN/status/<role>-<id>.json``
(written atomically) that ``lakefleet status RUN`` reads; ``close()`` writes the last one.

Endpoints: ``--listen``/``--connect`` (default: 127.0.0.1 only). Others need ``--allow-remote`` and either
``--auth-file PATH`` (zenoh user/password, see ``common.runtime.transport``) or ``--insecure``; a refused endpoint or
a bad auth file stops the process at start with a message naming it.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common.config import TrainConfig, load_config, parse_overrides
from common.protocol import wire
from common.runtime import transport
from common.runtime.bad_input import BadInputCounter

log = logging.getLogger("lakefleet")


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run-dir", required=True, help="the run directory (its config.toml is read)")
    parser.add_argument("--run", help="run name in the key layout (default: the run directory's name)")
    parser.add_argument("--config", help="TOML settings (default RUN_DIR/config.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--listen", action="append", help="zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--connect", action="append", help="zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow endpoints other than 127.0.0.1 (see deploy/README.md); they need --auth-file "
                             "or --insecure")
    parser.add_argument("--auth-file", metavar="PATH",
                        help="zenoh user/password authentication: a file of user:password lines, the same on every "
                             "host; this process presents the first line and accepts any (common.runtime.transport)")
    parser.add_argument("--insecure", action="store_true",
                        help="allow endpoints other than 127.0.0.1 without authentication (trusted networks only)")


def chunk_name(text: str, fallback: str) -> str:
    """``text`` made a key chunk (``common.protocol.keys``): other characters become ``-``, at most 64."""
    cleaned = "".join(ch if ch.isalnum() or ch in "_.-" else "-" for ch in text).lstrip("-_.") or fallback
    return cleaned[:64]


def run_name(run_dir: str | Path) -> str:
    return chunk_name(Path(run_dir).resolve().name, "run")


def read_config(args: argparse.Namespace) -> TrainConfig:
    """The run's config: ``--config`` or ``RUN_DIR/config.toml``, then ``--set``. A bad setting is named first;
    then a run directory without a config.toml (and no ``--config``) is refused: a role started on a
    directory that is not a run must not create one and wait for peers forever."""
    path = args.config or os.path.join(args.run_dir, "config.toml")
    config = load_config(TrainConfig, path if os.path.exists(path) else None, parse_overrides(args.set))
    if not args.config and not os.path.isfile(path):
        raise ValueError(f"--run-dir: {args.run_dir} is not a run directory (it has no config.toml; "
                         "`lakefleet up` writes one, or give --config)")
    return config


def digest(arrays: dict[str, Any]) -> float:
    """A fingerprint of named arrays (their names, dtypes, shapes and bytes, in name order) as a float that
    a status report can carry exactly (48 bits of a SHA-256): how a restored store or model is shown to
    equal what was saved."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return float(int(h.hexdigest()[:12], 16))


def write_json_atomic(path: Path, document: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(document))
    os.replace(tmp, path)


class Rates:
    """Counters with per-period rates: ``add(name, n)``, then ``snapshot()`` once per period."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self._last: dict[str, float] = {}
        self._last_time = time.monotonic()
        self._lock = threading.Lock()

    def add(self, name: str, n: float = 1) -> None:
        with self._lock:
            self.totals[name] = self.totals.get(name, 0) + n

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._last_time, 1e-9)
            out: dict[str, float] = {}
            for name, total in self.totals.items():
                out[name] = total
                out[f"{name}_per_s"] = (total - self._last.get(name, 0)) / dt
            self._last = dict(self.totals)
            self._last_time = now
            return out


def refuse_usage(message: str) -> None:
    """Bad usage (a setting, a run directory, an endpoint): one line on stderr, exit status 2."""
    import sys

    print(message, file=sys.stderr)
    raise SystemExit(2)


class Service:
    """A process of the run: session, liveliness, status reports, SIGTERM handling."""

    def __init__(self, role: str, index: int, args: argparse.Namespace, *, default_listen: list[str] | None = None):
        logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {role}-{index} %(levelname)s %(message)s")
        self.role, self.index = role, index
        self.run_dir = Path(args.run_dir)
        self.run = args.run or run_name(self.run_dir)
        try:
            self.config = read_config(args)
        except ValueError as err:  # a bad setting: name it, no traceback
            refuse_usage(f"lakefleet {role}: error: {err}")
        self.stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: self.stop.set())
        signal.signal(signal.SIGINT, lambda *_: self.stop.set())
        listen = args.listen if args.listen else (default_listen or [transport.endpoint(0)])
        try:
            self.session = transport.open_session(
                listen, args.connect or [], allow_remote=args.allow_remote,
                auth_file=getattr(args, "auth_file", None), insecure=getattr(args, "insecure", False))
        except ValueError as err:  # a refused endpoint or a bad auth file: say why, no traceback
            refuse_usage(f"lakefleet {role}: error: {err}")
        self.token = transport.declare_alive(self.session, self.run, role, index)
        self.rates = Rates()
        self.previous = self._previous_report()
        # counters continue across restarts (supervisord restarts a process that died): start from the last report
        self.rates.totals.update({k: v for k, v in self.previous.items() if k in _PERSISTENT_COUNTERS})
        self.rates._last = dict(self.rates.totals)
        self.bad_input = BadInputCounter(f"{role}-{index}", logger=log)
        self.extra_status: Callable[[], dict[str, float]] = dict
        # called with each report's values once it went out (e.g. the learner's rates log, learner.csv)
        self.after_report: list[Callable[[dict[str, float]], None]] = []
        self._status_path = status_path(self.run_dir, role, index)
        self._started = time.time()

    def _previous_report(self) -> dict[str, float]:
        path = status_path(self.run_dir, self.role, self.index)
        try:
            return dict(json.loads(path.read_text())["values"])
        except (OSError, ValueError, KeyError, TypeError):
            return {}

    def report(self) -> dict[str, float]:
        values = {**self.rates.snapshot(), **self.extra_status()}
        values["rejected"] = float(self.bad_input.total)
        values["uptime_s"] = time.time() - self._started
        values = {k: float(v) for k, v in values.items() if isinstance(v, int | float) and _finite(v)}
        try:
            message = wire.encode(wire.Status(self.role, self.index, values))
            transport.put(self.session, transport.keys.status(self.run, self.role, self.index), message)
        except Exception as err:  # noqa: BLE001 - a report must never take the process down
            log.warning("status put failed: %s", err)
        write_json_atomic(self._status_path, {"role": self.role, "id": self.index, "pid": os.getpid(),
                                              "time": time.time(), "values": values})
        for hook in self.after_report:
            try:
                hook(values)
            except Exception as err:  # noqa: BLE001 - a report must never take the process down
                log.warning("after-report hook failed: %s: %s", type(err).__name__, err)
        shown = ", ".join(f"{k} {v:.4g}" for k, v in values.items() if k.endswith("_per_s") or k in _SHOWN)
        log.info(shown)
        return values

    def loop(self, step: Callable[[], None], idle_sleep: float = 0.0) -> None:
        """Call ``step()`` until SIGTERM/SIGINT, reporting every ``status_period_s``; then clean up."""
        period = self.config.distributed.status_period_s
        next_report = time.monotonic() + period
        try:
            while not self.stop.is_set():
                step()
                if idle_sleep:
                    time.sleep(idle_sleep)
                if time.monotonic() >= next_report:
                    self.report()
                    next_report = time.monotonic() + period
        finally:
            self.report()  # the caller cleans up its role, then calls close()

    def close(self) -> None:
        """Report once more (after the role's own cleanup: an actor's last flush, a shard's last drain, so
        the final counters balance), then leave."""
        try:
            self.report()
        except Exception as err:  # noqa: BLE001 - e.g. a role that closed what its status reads: keep the last one
            log.info("no final report (%s: %s); the loop's last report stands", type(err).__name__, err)
        try:
            self.token.undeclare()
        except Exception:  # noqa: BLE001
            pass
        transport.close_session(self.session)  # the last puts (an actor's final flush) reach the shards


def status_path(run_dir: Path, role: str, index: int) -> Path:
    """Where a process writes its latest report: ``RUN/status/<role>-<index>.json``."""
    return Path(run_dir) / "status" / f"{role}-{index}.json"


def read_status(run_dir: str | Path) -> dict[str, dict[str, Any]]:
    """Every process's latest report in ``RUN/status`` (``Service.report``'s files), by ``<role>-<index>``;
    a file half written or unreadable at that moment is skipped."""
    out = {}
    for path in sorted((Path(run_dir) / "status").glob("*.json")):
        try:
            out[path.stem] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
    return out


_SHOWN = ("size", "weights_version", "updates", "episodes", "rejected")
# totals a restarted process carries on from its last report (rates would restart from zero otherwise)
_PERSISTENT_COUNTERS = ("env_steps", "produced", "sent", "sent_messages", "unsent", "episodes", "inserts", "samples",
                        "priority_updates", "stale_updates", "weights_downloads", "updates")


def _finite(v: float) -> bool:
    return v == v and v not in (float("inf"), float("-inf"))
