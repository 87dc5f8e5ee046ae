"""Where a process's Rerun recording goes (``--rerun MODE``) and the stream it logs through (``Recorder``).

Modes (``lakefleet up``, ``train --local``, ``evaluate``): ``off``, ``save`` (the default: every process writes
``RUN/rerun/<role>-<index>.rrd``), ``serve[=PORT]``, ``connect=URL``, ``spawn``; what each does, what is logged
and how the viewer lays it out: the package's docstring (``common.view``) and docs/viewer.md.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import sys
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("lakefleet.viz")

APP_ID = "lakefleet"
DEFAULT_PORT = 9876
DEFAULT_EVERY = 10  # log one episode in every 10 of each actor's lake 0
BATCH_TICK_S = 1.0  # seconds between two chunks of one entity's rr.log rows
MODES = ("off", "save", "serve", "connect", "spawn")
MODES_FORMS = "off, save, spawn[=PORT], serve[=PORT] or connect=URL"  # what a bad --rerun is told
MODES_HELP = ("where the Rerun recording goes: off (none), save (files RUN/rerun/*.rrd), spawn[=PORT] (a viewer "
              "started here, live), serve[=PORT] (a live server that viewers join) or connect=URL (a running "
              "viewer)")



# ----------------------------------------------------------------------------------------------------------
# Modes and recordings


@dataclasses.dataclass(frozen=True)
class RerunMode:
    """A parsed ``--rerun`` value: ``kind`` in ``MODES``; ``url`` for connect; ``port`` for serve/spawn."""

    kind: str
    url: str | None = None
    port: int | None = None

    def __str__(self) -> str:
        if self.kind == "connect":
            return f"connect={self.url}"
        if self.kind in ("serve", "spawn") and self.port is not None:
            return f"{self.kind}={self.port}"
        return self.kind


def parse_mode(text: str | RerunMode) -> RerunMode:
    """Parse ``--rerun``; a bad value is a ``ValueError`` naming ``--rerun`` and the accepted forms."""
    if isinstance(text, RerunMode):
        return text
    raw = str(text).strip()
    kind, sep, value = raw.partition("=")
    kind = kind.lower()
    if kind not in MODES:
        raise ValueError(f"--rerun: unknown mode {raw!r} (expected {MODES_FORMS})")
    if kind == "connect":
        if not value.startswith(("rerun://", "rerun+http://", "rerun+https://")) or not value.endswith("/proxy"):
            raise ValueError(f"--rerun: connect needs a URL like rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy, "
                             f"got {raw!r}")
        return RerunMode("connect", url=value)
    if kind in ("serve", "spawn"):
        if not sep:
            return RerunMode(kind)
        if not value.isdigit() or not 0 < int(value) < 65536:
            raise ValueError(f"--rerun: {kind}=PORT needs a TCP port (1-65535), got {raw!r}")
        return RerunMode(kind, port=int(value))
    if sep:
        raise ValueError(f"--rerun: {kind} takes no value, got {raw!r}")
    return RerunMode(kind)


def mode_argument(text: str) -> str:
    """``argparse`` type for ``--rerun``: checks the value, keeps it as text (children get it verbatim)."""
    import argparse

    try:
        return str(parse_mode(text))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("--rerun: ")) from None


def add_rerun_arguments(parser: Any, default: str = "save", every: bool = True) -> None:
    """``--rerun MODE`` and (``every``) ``--rerun-every E``: for ``up``, ``train --local``, ``evaluate`` and the
    role processes."""
    parser.add_argument("--rerun", type=mode_argument, default=default, metavar="MODE",
                        help=f"{MODES_HELP} (default: {default})")
    if every:
        parser.add_argument("--rerun-every", type=int, default=DEFAULT_EVERY, metavar="E",
                            help=f"log one episode in every E of each actor (default: {DEFAULT_EVERY})")


def live_url(port: int, host: str = "127.0.0.1") -> str:
    return f"rerun+http://{host}:{port}/proxy"


def recording_id_for(run_dir: str | Path) -> str:
    """The recording id of a run: its directory's name (every process of the run derives the same one)."""
    return Path(run_dir).resolve().name or "run"


def pick_port(preferred: int = DEFAULT_PORT) -> int:
    """``preferred`` when nothing listens on it on 127.0.0.1, else a free port."""
    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return int(probe.getsockname()[1])
    raise OSError("no free TCP port on 127.0.0.1")


def recording_path(run_dir: str | Path, role: str, index: int) -> Path:
    """``RUN/rerun/<role>-<index>.rrd``, or ``<role>-<index>.<k>.rrd`` for the first free ``k`` (a restarted
    process keeps its earlier file)."""
    folder = Path(run_dir) / "rerun"
    stem = f"{role}-{index}"
    path, k = folder / f"{stem}.rrd", 0
    while path.exists():
        k += 1
        path = folder / f"{stem}.{k}.rrd"
    return path


class Recorder:
    """One process's handle on the run's recording. Falsy when off: every method then returns at once."""

    def __init__(self, stream: Any = None, path: Path | None = None, url: str | None = None,
                 mode: RerunMode | None = None) -> None:
        self.stream = stream  # rr.RecordingStream, or None when off
        self.path = path  # the file this process writes
        self.url = url  # where live data goes (connect / serve / spawn)
        self.mode = mode or RerunMode("off")
        self._buffers: list[weakref.ref] = []  # episode loggers to flush before closing

    def __bool__(self) -> bool:
        return self.stream is not None

    def describe(self) -> str:
        """One line for the process's log."""
        if not self:
            return "rerun: off"
        live = {"serve": f", serving {self.url} (join: rerun --connect {self.url})",
                "connect": f", streaming to {self.url}", "spawn": f", streaming to the viewer at {self.url}"}
        return f"rerun: saving {self.path}{live.get(self.mode.kind, '')}"

    def log(self, entity: str, archetype: Any, *, static: bool = False, **times: int | float) -> None:
        """``rr.log`` at ``times`` (ints: sequence timelines; floats: ``elapsed``-style durations in s)."""
        if self.stream is None:
            return
        stream = self.stream
        stream.reset_time()  # this thread's timelines: nothing from an earlier call leaks into this one
        for name, value in times.items():
            if isinstance(value, float):
                stream.set_time(name, duration=value)
            else:
                stream.set_time(name, sequence=int(value))
        stream.log(entity, archetype, static=static)

    def send_columns(self, entity: str, indexes: list[Any], columns: Any) -> None:
        """``rr.send_columns`` (``indexes``: ``rr.TimeColumn``s, built once and shared by a batch's entities)."""
        if self.stream is not None:
            self.stream.send_columns(entity, indexes=indexes, columns=columns)

    def send_layout(self, blueprint: Any) -> None:
        """Make ``blueprint`` (see ``layout``) the recording's default layout."""
        if self.stream is not None:
            self.stream.send_blueprint(blueprint, make_active=True, make_default=True)

    def flush(self, timeout_s: float = 2.0) -> None:
        if self.stream is None:
            return
        try:
            self.stream.flush(timeout_sec=timeout_s)
        except Exception as err:  # noqa: BLE001 - a live sink that never connected must not stop the process
            log.warning("rerun flush: %s", err)

    def close(self) -> None:
        """Send what the episode loggers hold, flush (at most a few seconds) and close the sinks; idempotent."""
        if self.stream is None:
            return
        for ref in self._buffers:
            buffer = ref()
            if buffer is not None:
                buffer.flush()
        self.flush()
        try:
            self.stream.disconnect()
        except Exception as err:  # noqa: BLE001
            log.warning("rerun close: %s", err)
        self.stream = None


OFF = Recorder()


def open_recording(mode: str | RerunMode, run_dir: str | Path, role: str, index: int = 0, *, app_id: str = APP_ID,
                   recording_id: str | None = None) -> Recorder:
    """This process's recording of the run in ``run_dir`` (see the module docstring for ``mode``).

    ``role``/``index`` name the file, ``RUN/rerun/<role>-<index>.rrd``; ``recording_id`` defaults to the run
    directory's name, so that every process of a run logs into one recording."""
    parsed = parse_mode(mode)
    if parsed.kind == "off":
        return OFF
    if parsed.kind == "spawn":
        check_display()
    import rerun as rr

    recording_id = recording_id or recording_id_for(run_dir)
    path = recording_path(run_dir, role, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Rows of rr.log calls are batched into one chunk per entity per tick: at 1 s (Rerun's default is 0.2 s) a
    # chunk's fixed overhead on disk is paid 5x less often, and a live viewer lags at most a second.
    stream = rr.RecordingStream(app_id, recording_id=recording_id,
                                batcher_config=rr.ChunkBatcherConfig(flush_tick=BATCH_TICK_S))
    sinks: list[Any] = [rr.FileSink(str(path))]
    url = None
    if parsed.kind == "connect":
        url = parsed.url
        sinks.append(rr.GrpcSink(url))
    elif parsed.kind == "serve":
        port = parsed.port or pick_port()
        url = live_url(port)
        sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
    elif parsed.kind == "spawn":
        port = parsed.port or pick_port()
        rr.spawn(port=port, connect=False, hide_welcome_screen=True)
        url = live_url(port)
        sinks.append(rr.GrpcSink(url))
    stream.set_sinks(*sinks)
    stream.send_recording_name(recording_id)
    recorder = Recorder(stream, path, url, parsed)
    log.info(recorder.describe())
    return recorder


def has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def check_display() -> None:
    if not has_display():
        raise ValueError("--rerun: spawn needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); use --rerun "
                         "serve and connect a viewer from a machine with one (rerun --connect URL)")


# ----------------------------------------------------------------------------------------------------------
# Training


EPISODE_KEYS = ("reward", "final_uncertainty", "collisions", "length")


class TrainingLogger:
    """Learner scalars under ``learner/`` and the actors' reported episodes under ``training/episodes/``,
    on the ``update`` and ``elapsed`` timelines (and ``log_time``). Safe to call from several threads."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        if recorder:  # episodes from many lakes and actors interleave: one dot each, not a joined line
            import rerun as rr

            for key in EPISODE_KEYS:
                recorder.log(f"training/episodes/{key}", rr.SeriesPoints(names=[key.replace("_", " ")],
                                                                         marker_sizes=[2.5]), static=True)

    def __bool__(self) -> bool:
        return bool(self.recorder)

    def log(self, update: int, wall_s: float, values: Mapping[str, float]) -> None:
        """``values``: name -> number (a name may hold ``/``: ``replay_fill/0``); non-finite ones are skipped."""
        if not self.recorder:
            return
        import rerun as rr

        for key, value in values.items():
            if _finite(value):
                self.recorder.log(f"learner/{key}", rr.Scalars(float(value)), update=int(update),
                                  elapsed=float(wall_s))

    def episode(self, update: int, record: Any, wall_s: float | None = None) -> None:
        """A finished episode as an actor reported it (an ``EpisodeRecord`` or a mapping of its fields)."""
        if not self.recorder:
            return
        import rerun as rr

        values = dataclasses.asdict(record) if dataclasses.is_dataclass(record) else dict(record)
        times: dict[str, int | float] = {"update": int(update)}
        if wall_s is not None:
            times["elapsed"] = float(wall_s)
        for key in EPISODE_KEYS:
            if key in values and _finite(values[key]):
                self.recorder.log(f"training/episodes/{key}", rr.Scalars(float(values[key])), **times)


def _finite(value: Any) -> bool:
    try:
        return bool(np.isfinite(float(value)))
    except (TypeError, ValueError):
        return False
