"""Live inspection with Rerun: sampled episodes, training curves and evaluations of a run in one recording.

Where it goes (``--rerun MODE`` on ``lakefleet up``, ``train --local`` and ``evaluate``):

    off             nothing is logged and no file is created
    save            (default) every process writes its own ``RUN/rerun/<role>-<index>.rrd`` (headless, servers)
    serve[=PORT]    save, and stream live through one Rerun gRPC server that viewers can join at any time
                    (it replays what it holds, up to 1 GiB): ``rerun --connect rerun+http://127.0.0.1:PORT/proxy``
    connect=URL     save, and stream live to a viewer or server already listening at ``URL``
                    (``rerun+http://HOST:PORT/proxy``)
    spawn           save, and stream live to a viewer started on this machine (needs a display)

Every process of a run logs with application id ``lakefleet`` and recording id = the run directory's name, so
the viewer merges the files (or live streams) of all the processes of one run into one recording. A process
restarted by supervisord writes ``<role>-<index>.1.rrd`` (then ``.2``...) instead of overwriting its file.
Under ``lakefleet up``, ``serve`` and ``spawn`` are one server for the whole stack (``plan_stack``): a
supervisord program ``rerun`` (``serve``) or a viewer the launcher spawns (``spawn``); every process connects to
it. ``train --local`` and ``evaluate`` serve from their own process. Default port 9876 (a free one if taken).

What is logged (timelines: ``step``, ``episode``, ``update``, ``elapsed``, and ``log_time`` = wall clock, the one
timeline every entity has)::

    actors/<id>/episode/            one episode in every E of each actor's lake 0 (``record_episodes``)
        nav                         static image: water blue, land brown
        ground_truth                image per episode (blue = low, red = high; z-scored field)
        uncertainty                 image per step (viridis: yellow = 1, the prior; dark = sampled; land grey)
        boats                       points per step, one colour per boat, at the centre of its cell
        paths                       line strips per step: each boat's path so far
        reward/<boat>               per-boat reward per step
        mean_uncertainty            the map's mean over the whole grid per step (the paper's U)
        summary                     text line per episode: return, length, collisions, final_uncertainty
    learner/                        loss, mean_q, mean_abs_td, updates_per_s, weights_version, replay_fill/<shard>
    training/episodes/              reward, final_uncertainty, collisions, length of every episode actors report
    evaluation/<policy>/<scenario>/ the layout of an episode, one per mission (``log_mission``)
    evaluation/summary              the summary table (markdown)

``step`` is the logger's own step count: an actor's sampled episodes follow each other on it without gaps
(episode k starts where the previous sampled one ended), so following the newest data shows the running
episode; an evaluation mission starts at 0. ``episode`` is the actor's episode index (or the scenario index).

Cost: Rerun encodes and writes on its own threads, but building the arrays of one ``rr.log`` call costs the
caller's thread 0.1-0.5 ms (an image, points and line strips per step would be ~1.5 ms). Episodes are
therefore buffered in numpy and sent as columns (``send_columns``: ~8 calls per ``flush_every`` steps, a live
viewer lags at most that many steps): 0.15-0.3 ms per logged step, ~1.9 kB on disk; with one episode in
``every`` = 10 logged, an actor keeps ~97-99% of its env-steps/s (``lakefleet bench viz``). No decimation
within an episode: not needed at these costs (a path longer than ``PATH_POINTS`` is drawn thinned).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import sys
import time
import weakref
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("lakefleet.viz")

APP_ID = "lakefleet"
DEFAULT_PORT = 9876
DEFAULT_EVERY = 10  # log one episode in every 10 of each actor's lake 0
FLUSH_EVERY = 20  # steps buffered before they are sent
BATCH_TICK_S = 1.0  # seconds between two chunks of one entity's rr.log rows
PATH_POINTS = 256  # a path with more points is drawn thinned to this many (long episodes stay cheap)
MODES = ("off", "save", "serve", "connect", "spawn")
MODES_HELP = ("off | save | serve[=PORT] | connect=URL | spawn (default save: RUN/rerun/*.rrd; "
              "serve: a live gRPC server viewers can join; see common/runtime/recording.py)")

BOAT_COLOURS = np.array([(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                         (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)],
                        dtype=np.uint8)
WATER_RGB = np.array((70, 130, 200), dtype=np.uint8)
LAND_RGB = np.array((120, 100, 70), dtype=np.uint8)
LAND_UNDER_MAP_RGB = np.array((60, 60, 60), dtype=np.uint8)
GROUND_TRUTH_RANGE = 2.5  # z-scores beyond +-2.5 saturate the colour map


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
        raise ValueError(f"--rerun: unknown mode {raw!r} (expected {MODES_HELP})")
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
    parser.add_argument("--rerun", type=mode_argument, default=default, metavar="MODE", help=MODES_HELP)
    if every:
        parser.add_argument("--rerun-every", type=int, default=DEFAULT_EVERY, metavar="E",
                            help=f"log one episode in every E of each actor (default {DEFAULT_EVERY})")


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
        _check_display()
    import rerun as rr

    recording_id = recording_id or recording_id_for(run_dir)
    path = recording_path(run_dir, role, index)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Rows of rr.log calls are batched into one chunk per entity per tick: at 1 s (Rerun's default is 0.2 s) the
    # learner's ~1 kB of overhead per chunk costs 5x less disk, and a live viewer lags at most a second.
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


def _check_display() -> None:
    if not has_display():
        raise ValueError("--rerun: spawn needs a display (neither DISPLAY nor WAYLAND_DISPLAY is set); use --rerun "
                         "serve and connect a viewer from a machine with one (rerun --connect URL)")


# ----------------------------------------------------------------------------------------------------------
# Images


_LUTS: dict[str, np.ndarray] = {}


def _lut(name: str) -> np.ndarray:
    """``(257, 3)`` uint8: 256 colours of a matplotlib colour map, then the land colour (computed once)."""
    if name not in _LUTS:
        from matplotlib import colormaps

        colours = (colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
        land = LAND_UNDER_MAP_RGB if name == "viridis" else LAND_RGB
        _LUTS[name] = np.concatenate([colours, land[None]])
    return _LUTS[name]


def _colour_index(values: np.ndarray, land_flat: np.ndarray, low: float, high: float) -> np.ndarray:
    """Flat ``(H * W,)`` indices into a ``_lut``: ``values`` scaled from ``[low, high]`` to 0..255, land 256."""
    index = ((np.clip(np.ravel(values), low, high) - low) * (255.0 / (high - low))).astype(np.intp)
    index[land_flat] = 256
    return index


def uncertainty_rgb(uncertainty: np.ndarray, water: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8: viridis of the uncertainty in ``[0, 1]`` on water, grey on land."""
    index = _colour_index(uncertainty, np.flatnonzero(~water.ravel()), 0.0, 1.0)
    return _lut("viridis").take(index, axis=0).reshape(*water.shape, 3)


def ground_truth_rgb(field: np.ndarray, water: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8: the z-scored field on a diverging map (blue low, red high), land brown."""
    index = _colour_index(field, np.flatnonzero(~water.ravel()), -GROUND_TRUTH_RANGE, GROUND_TRUTH_RANGE)
    return _lut("RdBu_r").take(index, axis=0).reshape(*water.shape, 3)


def nav_rgb(nav: np.ndarray) -> np.ndarray:
    water = np.asarray(nav).astype(bool)
    return np.where(water[..., None], WATER_RGB, LAND_RGB).astype(np.uint8)


def image_points(positions: np.ndarray) -> np.ndarray:
    """Boat positions ``(..., 2)`` continuous ``(row, col)`` -> image points ``(..., 2)`` ``(x, y)``: the
    centre of the boat's cell (its floor), i.e. of pixel ``(col, row)``: the cell it samples, never land."""
    cells = np.floor(np.asarray(positions, dtype=np.float64))
    return cells[..., ::-1] + 0.5


def _path_rows(path: np.ndarray, lengths: list[int], limit: int = PATH_POINTS) -> np.ndarray:
    """``(rows * A, L, 2)`` float32: for each row, each boat's path so far (``path[:n]``, thinned to ``limit``
    points), padded with its last point to a common length ``L`` (equal lengths take Rerun's fast path)."""
    n = np.asarray(lengths, dtype=np.intp)
    if n.max() <= limit:
        index = np.minimum(np.arange(n.max())[None, :], n[:, None] - 1)  # (rows, L): 0..n-1, then n-1 repeated
    else:
        picks = [np.unique(np.linspace(0, k - 1, min(k, limit)).round().astype(np.intp)) for k in n]
        width = max(len(k) for k in picks)
        index = np.stack([np.pad(k, (0, width - len(k)), mode="edge") for k in picks])
    strips = path[index]  # (rows, L, A, 2)
    return np.ascontiguousarray(strips.transpose(0, 2, 1, 3).reshape(-1, index.shape[1], 2), dtype=np.float32)


# ----------------------------------------------------------------------------------------------------------
# Episodes


class EpisodeLogger:
    """Logs episodes under ``prefix`` (the entities of the module docstring). ``begin`` -> ``step`` ... ->
    ``end``; steps are buffered and sent as columns every ``flush_every`` steps, at ``end`` and when the
    recorder closes."""

    def __init__(self, recorder: Recorder, prefix: str = "actors/0/episode", *,
                 flush_every: int = FLUSH_EVERY) -> None:
        self.recorder = recorder
        self.prefix = prefix.rstrip("/")
        self.flush_every = max(1, int(flush_every))
        self.episode = 0
        self.update: int | None = None  # the learner update of the weights acting now (training runs)
        self.origin = 0  # the `step` of this episode's step 0
        self._next_origin = 0
        self._water: np.ndarray | None = None
        self._land_flat = np.zeros(0, dtype=np.intp)
        self._n_boats = 0
        self._path: list[np.ndarray] = []  # (A, 2) image points, one per step of the episode
        self._last_step = -1
        # buffered steps: `step`, wall time, colour indices (H * W,), path length, mean uncertainty
        self._frames: list[tuple[int, float, np.ndarray, int, float]] = []
        self._rewards: list[tuple[int, float, np.ndarray]] = []
        if recorder:
            recorder._buffers.append(weakref.ref(self))

    def __bool__(self) -> bool:
        return bool(self.recorder)

    def begin(self, nav: np.ndarray, ground_truth: np.ndarray | None = None, episode_index: int = 0) -> None:
        """A new episode on the map ``nav (H, W)`` (1 = water), with its field ``ground_truth (H, W)`` if known."""
        if not self.recorder:
            return
        import rerun as rr

        self.flush()
        self.episode = int(episode_index)
        self.origin = self._next_origin
        self._path, self._last_step = [], -1
        water = np.asarray(nav).astype(bool)
        if self._water is None or not np.array_equal(self._water, water):
            self._water = water
            self._land_flat = np.flatnonzero(~water.ravel())
            height, width = water.shape
            fmt = rr.components.ImageFormat(width=width, height=height, color_model="RGB", channel_datatype="U8")
            self.recorder.log(f"{self.prefix}/nav", rr.Image(nav_rgb(water), draw_order=-20.0), static=True)
            for name in ("uncertainty", "ground_truth"):
                self.recorder.log(f"{self.prefix}/{name}", rr.Image.from_fields(format=fmt, draw_order=-10.0),
                                  static=True)
        if ground_truth is not None:
            rgb = ground_truth_rgb(np.asarray(ground_truth, dtype=np.float64), self._water)
            self.recorder.send_columns(f"{self.prefix}/ground_truth", self._times([self.origin], [time.time()]),
                                       rr.Image.columns(buffer=rgb.reshape(1, -1)))

    def step(self, step_index: int, uncertainty: np.ndarray, positions: np.ndarray,
             rewards: np.ndarray | None = None) -> None:
        """Step ``step_index`` (0 = after reset): the map ``uncertainty (H, W)``, the boats' ``positions (A, 2)``
        ``(row, col)`` after the step, their ``rewards (A,)`` for it (None at step 0)."""
        if not self.recorder:
            return
        if self._water is None:
            raise RuntimeError("EpisodeLogger.step() before begin()")
        points = image_points(positions)
        if len(points) != self._n_boats:
            self._boat_styles(len(points))
        self._path.append(points)
        self._last_step = int(step_index)
        now = time.time()
        step = self.origin + int(step_index)
        self._frames.append((step, now, _colour_index(uncertainty, self._land_flat, 0.0, 1.0), len(self._path),
                             float(np.mean(uncertainty))))
        if rewards is not None:
            self._rewards.append((step, now, np.array(rewards, dtype=np.float64)))
        if len(self._frames) >= self.flush_every:
            self.flush()

    def end(self, summary: Mapping[str, float] | None = None) -> None:
        """The episode is over: send what is buffered, and ``summary`` (name -> number) as a text line at its
        last step."""
        if not self.recorder:
            return
        import rerun as rr

        self.flush()
        if self._last_step < 0:
            return
        step = self.origin + self._last_step
        if summary:
            text = ", ".join(f"{key} {value:.4g}" for key, value in summary.items())
            self.recorder.send_columns(f"{self.prefix}/summary", self._times([step], [time.time()]),
                                       rr.TextLog.columns(text=[f"episode {self.episode}: {text}"]))
        self._next_origin = step + 1
        self._last_step = -1

    def flush(self) -> None:
        """Send the buffered steps (about 8 ``send_columns``, whatever their number)."""
        if not self.recorder or not (self._frames or self._rewards):
            return
        import rerun as rr

        frames, self._frames = self._frames, []
        rewards, self._rewards = self._rewards, []
        p, send = self.prefix, self.recorder.send_columns
        if frames:
            times = self._times([f[0] for f in frames], [f[1] for f in frames])
            rows = len(frames)
            images = _lut("viridis").take(np.stack([f[2] for f in frames]), axis=0).reshape(rows, -1)
            send(f"{p}/uncertainty", times, rr.Image.columns(buffer=images))
            path = np.stack(self._path)  # (steps so far, A, 2)
            lengths = [f[3] for f in frames]
            boats = path[np.asarray(lengths) - 1].reshape(-1, 2)
            send(f"{p}/boats", times, rr.Points2D.columns(positions=boats).partition([self._n_boats] * rows))
            send(f"{p}/paths", times,
                 rr.LineStrips2D.columns(strips=_path_rows(path, lengths)).partition([self._n_boats] * rows))
            send(f"{p}/mean_uncertainty", times, rr.Scalars.columns(scalars=[f[4] for f in frames]))
        if rewards:
            times = self._times([r[0] for r in rewards], [r[1] for r in rewards])
            values = np.stack([r[2] for r in rewards])  # (rows, A)
            for boat in range(values.shape[1]):
                send(f"{p}/reward/{boat}", times, rr.Scalars.columns(scalars=values[:, boat]))

    def _times(self, steps: list[int], wall: list[float]) -> list[Any]:
        import rerun as rr

        columns = [rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
                   rr.TimeColumn("episode", sequence=np.full(len(steps), self.episode, dtype=np.int64)),
                   rr.TimeColumn("log_time", timestamp=np.asarray(wall, dtype=np.float64))]
        if self.update is not None:  # so that the maps follow the training curves' cursor
            columns.append(rr.TimeColumn("update", sequence=np.full(len(steps), self.update, dtype=np.int64)))
        return columns

    def _boat_styles(self, n_boats: int) -> None:
        import rerun as rr

        self.flush()  # rows already buffered keep the boat count they were built with
        self._n_boats = n_boats
        colours = BOAT_COLOURS[np.arange(n_boats) % len(BOAT_COLOURS)]
        labels = [str(b) for b in range(n_boats)]
        self.recorder.log(f"{self.prefix}/boats", rr.Points2D.from_fields(colors=colours, radii=0.6, labels=labels,
                                                                          show_labels=False), static=True)
        self.recorder.log(f"{self.prefix}/paths", rr.LineStrips2D.from_fields(colors=colours, radii=0.12,
                                                                              labels=labels, show_labels=False),
                          static=True)
        for boat in range(n_boats):
            self.recorder.log(f"{self.prefix}/reward/{boat}",
                              rr.SeriesLines(colors=[colours[boat]], names=[f"boat {boat}"]), static=True)


class RecordedLakes:
    """A ``LakeBatch`` that logs one in every ``every`` episodes of its lake 0 while it steps: a drop-in for
    the batch a ``FleetActor`` steps (every attribute but ``reset``/``step`` is the batch's own).

    A finished episode's last frame is its real end, from the step's ``info["final_info"]`` (the batch resets
    in the same step). It reads the state of lake 0 from ``batch.state`` (the map after the step, the new
    episode's ground truth after a reset)."""

    def __init__(self, lakes: Any, recorder: Recorder, actor: int = 0, every: int = DEFAULT_EVERY) -> None:
        if every < 1:
            raise ValueError(f"--rerun-every: must be >= 1, got {every}")
        self.lakes = lakes
        self.every = int(every)
        self.logger = EpisodeLogger(recorder, f"actors/{actor}/episode")
        self.episode = 0  # lake 0's episode index
        self._on = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.lakes, name)

    def set_update(self, update: int) -> None:
        """The learner update of the weights the fleet acts with now: the recorded frames' ``update`` time."""
        self.logger.update = int(update)

    def reset(self, *args: Any, **kwargs: Any):
        out = self.lakes.reset(*args, **kwargs)
        self.episode = 0
        self._begin()
        return out

    def step(self, actions: Any):
        out = self.lakes.step(actions)
        self._observe(out[2][0] or out[3][0], out[4])
        return out

    def _begin(self) -> None:
        self._on = bool(self.logger) and self.episode % self.every == 0
        if not self._on:
            return
        state = self.lakes.state
        self.logger.begin(state.nav, state.truth[0], self.episode)
        self.logger.step(0, state.uncertainty_map(0), state.pos[0])

    def _observe(self, finished: bool, info: dict[str, Any]) -> None:
        """Lake 0's step: ``finished`` when its episode ended (then its last step is in ``final_info``)."""
        if self._on:
            state = self.lakes.state
            if finished:
                last = info["final_info"]
                uncertainty = np.zeros(state.height * state.width)
                uncertainty[state.geometry.water_flat] = last["uncertainty_water"][0]
                uncertainty = uncertainty.reshape(state.height, state.width)
            else:
                last = info
                uncertainty = state.uncertainty_map(0)
            self.logger.step(int(last["step"][0]), uncertainty, last["positions"][0], last["rewards"][0])
            if finished:
                self.logger.end({"return": float(last["episode_return"][0]),
                                 "length": float(last["episode_length"][0]),
                                 "collisions": float(last["collisions"][0].sum()),
                                 "final_uncertainty": float(last["mean_uncertainty"][0])})
        if finished:
            self.episode += 1
            self._begin()

    def flush(self) -> None:
        self.logger.flush()


def record_episodes(lakes: Any, recorder: Recorder, actor: int = 0, every: int = DEFAULT_EVERY) -> Any:
    """``lakes`` itself when ``recorder`` is off, else a ``RecordedLakes`` around it (see there)."""
    return RecordedLakes(lakes, recorder, actor, every) if recorder else lakes


def log_mission(recorder: Recorder, policy: str, scenario: int, nav: np.ndarray, uncertainty: np.ndarray,
                positions: np.ndarray, rewards: np.ndarray | None = None, ground_truth: np.ndarray | None = None,
                summary: Mapping[str, float] | None = None) -> None:
    """One evaluation mission under ``evaluation/<policy>/<scenario>``: ``uncertainty (T+1, H, W)`` and
    ``positions (T+1, A, 2)`` from step 0 (after reset) to the end, per-boat ``rewards (T, A)`` of steps 1..T."""
    if not recorder:
        return
    import rerun as rr

    logger = EpisodeLogger(recorder, f"evaluation/{rr.escape_entity_path_part(policy)}/{int(scenario)}",
                           flush_every=len(uncertainty))
    logger.begin(nav, ground_truth, int(scenario))
    for t in range(len(uncertainty)):
        logger.step(t, uncertainty[t], positions[t], None if rewards is None or t == 0 else rewards[t - 1])
    logger.end(summary)


def log_summary_text(recorder: Recorder, markdown: str, entity: str = "evaluation/summary") -> None:
    """A markdown document (the evaluation's summary table)."""
    if not recorder:
        return
    import rerun as rr

    recorder.log(entity, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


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


# ----------------------------------------------------------------------------------------------------------
# Layout


# The training tab leads with what a user asks; the learner's internals have a tab of their own.
TRAINING_PLOTS = (("training/episodes/final_uncertainty", "final uncertainty per episode"),
                  ("training/episodes/reward", "episode reward"),
                  ("training/episodes/collisions", "collisions per episode"), ("learner/loss", "loss"))
DIAGNOSTIC_PLOTS = (("learner/mean_q", "mean Q"), ("learner/mean_abs_td", "mean |TD|"))
DISTRIBUTED_PLOTS = (("learner/updates_per_s", "updates/s"), ("learner/weights_version", "weights version"),
                     ("learner/replay_fill", "replay fill per shard"))
COLOUR_BARS = {"uncertainty": ("viridis", "uncertainty colours: 0 (left) to 1 (right)"),
               "ground_truth": ("RdBu_r", f"field colours: -{GROUND_TRUTH_RANGE:g} sd (left) to "
                                          f"+{GROUND_TRUTH_RANGE:g} sd (right)")}


def _curve(origin: str, name: str) -> Any:
    """A curve over the whole run: every x the data has, on whichever timeline is active."""
    import rerun as rr
    import rerun.blueprint as rrb

    whole = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeSeriesView(origin=origin, name=name, axis_x=rrb.TimeAxis(view_range=whole))


def log_colour_bars(recorder: Recorder) -> None:
    """The maps' colour legends, as static images under ``legend/`` (a gradient, low on the left)."""
    if not recorder:
        return
    import rerun as rr

    for name, (lut, _) in COLOUR_BARS.items():
        bar = np.repeat(_lut(lut)[None, :256], 12, axis=0)  # (12, 256, 3)
        recorder.log(f"legend/{name}", rr.Image(bar), static=True)


def name_series(recorder: Recorder, entity: str, names: Mapping[int, str]) -> None:
    """Legend names of the series ``entity/<k>`` (e.g. ``learner/replay_fill/0`` -> "shard 0")."""
    if not recorder:
        return
    import rerun as rr

    for k, name in names.items():
        recorder.log(f"{entity}/{k}", rr.SeriesLines(names=[name]), static=True)


def layout(actors: Iterable[int] = (), missions: Iterable[tuple[str, int]] = (), training: bool = True,
           distributed: bool = True) -> Any:
    """The default viewer layout.

    - ``training``: final uncertainty, reward, collisions per reported episode and the loss, each over the
      whole run; ``diagnostics``: mean Q, mean |TD| and, for a distributed run, updates/s, the weights
      version and each shard's fill (a local run logs no such curves, so it gets no empty panels).
    - a tab per actor: its latest recorded episode on the uncertainty map and on the field, the boats' paths
      on both, the colour legends and the recorded episodes' summaries.
    - a tab per evaluated scenario: every policy's final map side by side (the paper's Fig. 15), the summary
      table beside the first.

    The time panel starts on ``update`` when there is training (episodes carry the update of the weights they
    were played with), on ``step`` for an evaluation alone; the side panels start collapsed."""
    import rerun as rr
    import rerun.blueprint as rrb

    actors = list(actors)
    tabs: list[Any] = []
    if training:
        tabs.append(rrb.Grid(*[_curve(o, n) for o, n in TRAINING_PLOTS], name="training", grid_columns=2))
        diagnostics = DIAGNOSTIC_PLOTS + (DISTRIBUTED_PLOTS if distributed else ())
        tabs.append(rrb.Grid(*[_curve(o, n) for o, n in diagnostics], name="diagnostics",
                             grid_columns=3 if distributed else 2))
    for actor in actors:
        tabs.append(_episode_views(f"actors/{actor}/episode", f"actor {actor}"))
    by_scenario: dict[int, list[str]] = {}
    for policy, scenario in missions:
        by_scenario.setdefault(int(scenario), []).append(policy)
    for k, (scenario, policies) in enumerate(sorted(by_scenario.items())):
        maps = [rrb.Spatial2DView(origin=f"evaluation/{rr.escape_entity_path_part(policy)}/{scenario}", name=policy,
                                  contents=[f"$origin/{e}" for e in ("uncertainty", "paths", "boats")])
                for policy in policies]
        grid = rrb.Grid(*maps, grid_columns=min(len(maps), 3))
        side = [rrb.Spatial2DView(origin="legend/uncertainty", name=COLOUR_BARS["uncertainty"][1])]
        if k == 0:
            side.insert(0, rrb.TextDocumentView(origin="evaluation/summary", name="evaluation summary"))
        tabs.append(rrb.Horizontal(grid, rrb.Vertical(*side, row_shares=[6, 1] if k == 0 else [1]),
                                   name=f"scenario {scenario}", column_shares=[3, 2] if k == 0 else [5, 1]))
    timeline = "update" if training else "step"
    # the side panels start collapsed (the views get the width); the time panel shows its controls only
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=timeline, state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), rrb.BlueprintPanel(state="collapsed"),
                         collapse_panels=False)


def _episode_views(prefix: str, name: str) -> Any:
    import rerun.blueprint as rrb

    return rrb.Horizontal(
        rrb.Spatial2DView(origin=prefix, name=f"{name}: uncertainty and paths",
                          contents=[f"$origin/{e}" for e in ("uncertainty", "paths", "boats")]),
        rrb.Spatial2DView(origin=prefix, name=f"{name}: water-quality field and paths",
                          contents=[f"$origin/{e}" for e in ("nav", "ground_truth", "paths", "boats")]),
        rrb.Vertical(rrb.Spatial2DView(origin="legend/uncertainty", name=COLOUR_BARS["uncertainty"][1]),
                     rrb.Spatial2DView(origin="legend/ground_truth", name=COLOUR_BARS["ground_truth"][1]),
                     rrb.TextLogView(origin=f"{prefix}/summary", name="recorded episodes"),
                     row_shares=[1, 1, 4]),
        name=name, column_shares=[2, 2, 1.2])
