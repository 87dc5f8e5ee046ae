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
        (the prefix itself)         static annotation context: class id k = "boat k" in its colour
        boats                       points per step, one colour per boat (class id = boat), at the centre of
                                    its cell; boat_outlines: a black disc under each, so a boat stands out
        paths                       line strips per step: each boat's path so far (lighter, thinner, translucent)
        starts                      squares per episode (at its step 0): each boat's start cell
        legend/                     static, drawn beside the map in the same view: ``boats`` (each colour
                                    with its name, and the start square), ``uncertainty`` and ``ground_truth``
                                    (a vertical colour bar with tick labels)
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

Cost: Rerun encodes and writes on its own threads, but building the arrays of each ``rr.log`` call is the
caller's work, and an image, points and line strips per step would be several calls a step. Episodes are
therefore buffered in numpy and sent as columns (``send_columns``: ~8 calls per ``flush_every`` steps, a live
viewer lags at most that many steps), so that an actor logging one episode in ``every`` keeps nearly all of
its env-steps/s (``lakefleet bench viz`` measures it; docs/benchmarks.md). No decimation within an episode:
not needed at that cost (a path longer than ``PATH_POINTS`` is drawn thinned).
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
MODES_FORMS = "off, save, spawn[=PORT], serve[=PORT] or connect=URL"  # what a bad --rerun is told
MODES_HELP = ("where the Rerun recording goes: off (none), save (files RUN/rerun/*.rrd), spawn[=PORT] (a viewer "
              "started here, live), serve[=PORT] (a live server that viewers join) or connect=URL (a running "
              "viewer)")

# Boats: light, saturated colours only. A boat sits on the cell it has just sampled, the darkest of the uncertainty
# map (viridis near 0), so a dark boat (the old tab10 blue, purple, brown, grey) vanished there and on its own trail.
# Each boat is a disc (BOAT_RADIUS) on a black one (OUTLINE_RADIUS) that keeps it apart from the yellow prior, the
# field's white and reds, and its trail: a line several times thinner in a paler, translucent version of its colour.
BOAT_COLOURS = np.array([(255, 140, 0), (0, 215, 255), (255, 90, 200), (150, 235, 60), (255, 95, 95),
                         (190, 150, 255), (255, 225, 90), (240, 240, 240), (255, 175, 130), (90, 255, 190)],
                        dtype=np.uint8)
BOAT_RADIUS = 0.7  # map cells are 1 x 1
OUTLINE_RADIUS = 0.9
TRAIL_RADIUS = 0.15
TRAIL_TINT, TRAIL_ALPHA = 0.35, 170  # the trail's colour: this much white mixed in, and its opacity (of 255)
START_HALF_SIZE = 0.65  # a start square's half side: just around the start cell
LEGEND_GREY = (115, 115, 115)  # the legend's text and marks that belong to no boat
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
        _check_display()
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
            self._n_boats = 0  # the styles and the legend beside the map are sent again at the first step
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
        first = not self._path
        self._path.append(points)
        self._last_step = int(step_index)
        now = time.time()
        step = self.origin + int(step_index)
        if first:  # the episode's start cells, once: they stay shown until the next episode's
            import rerun as rr

            squares = rr.Boxes2D.columns(centers=points, half_sizes=np.full_like(points, START_HALF_SIZE))
            self.recorder.send_columns(f"{self.prefix}/starts", self._times([step], [now]),
                                       squares.partition([len(points)]))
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
            boats = rr.Points2D.columns(positions=path[np.asarray(lengths) - 1].reshape(-1, 2))
            send(f"{p}/boat_outlines", times, boats.partition([self._n_boats] * rows))
            send(f"{p}/boats", times, boats.partition([self._n_boats] * rows))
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
        """The static look of ``n_boats`` boats: names and colours (an annotation context: class id k is
        "boat k"), the boats, their outlines, trails and start squares, the legend beside the map, and the
        reward series' names."""
        import rerun as rr

        self.flush()  # rows already buffered keep the boat count they were built with
        self._n_boats = n_boats
        p, log, ids = self.prefix, self.recorder.log, np.arange(n_boats)
        colours = boat_colours(n_boats)
        names = [f"boat {b}" for b in range(n_boats)]
        log(p, rr.AnnotationContext([rr.AnnotationInfo(id=int(b), label=names[b], color=colours[b]) for b in ids]),
            static=True)
        log(f"{p}/boats", rr.Points2D.from_fields(colors=colours, radii=BOAT_RADIUS, class_ids=ids, labels=names,
                                                  show_labels=False, draw_order=31.0), static=True)
        log(f"{p}/boat_outlines", rr.Points2D.from_fields(colors=(0, 0, 0), radii=OUTLINE_RADIUS, draw_order=30.0),
            static=True)
        log(f"{p}/paths", rr.LineStrips2D.from_fields(colors=trail_colours(colours), radii=TRAIL_RADIUS, class_ids=ids,
                                                      labels=names, show_labels=False), static=True)
        log(f"{p}/starts", rr.Boxes2D.from_fields(colors=colours, radii=0.12, class_ids=ids,
                                                  labels=[f"start of {name}" for name in names], show_labels=False,
                                                  draw_order=25.0), static=True)
        self._legend(colours, names)
        for boat in range(n_boats):
            self.recorder.log(f"{self.prefix}/reward/{boat}",
                              rr.SeriesLines(colors=[colours[boat]], names=[f"boat {boat}"]), static=True)

    def _legend(self, colours: np.ndarray, names: list[str]) -> None:
        """``legend/`` beside the map (static; see ``COLOUR_BARS`` for why there and not in a panel of its own):
        a column, one cell right of the map, of the colour bars (high at the top, tick labels at the top, middle
        and bottom), then each boat's colour with its name, then the start square."""
        import rerun as rr

        height, width = self._water.shape
        x = width + 1.0  # the column's left edge
        bar = max(8.0, height / 2)  # the bars' height, in cells
        for name, (lut, ticks) in COLOUR_BARS.items():
            levels = np.linspace(255, 0, 128).round().astype(np.intp)  # top row = the top of the range
            image = np.repeat(_lut(lut)[levels][:, None], 2, axis=1)  # (128, 2, 3)
            entity = f"{self.prefix}/legend/{name}"
            self.recorder.log(entity, rr.Transform3D(translation=[x, 0.0, 0.0]), static=True)
            self.recorder.log(f"{entity}/bar", rr.Image(image, draw_order=-5.0), static=True)
            self.recorder.log(f"{entity}/bar", rr.Transform3D(scale=[0.75, bar / 128, 1.0]), static=True)
            # Rerun centres a label under its point, in the point's colour: the tick dots sit right of the bar, so
            # that their labels fall beside it, in a grey that reads on the viewer's light and dark themes
            self.recorder.log(f"{entity}/ticks", rr.Points2D([[3.0, 0.0], [3.0, bar / 2], [3.0, bar]], radii=0.15,
                                                             colors=LEGEND_GREY, labels=list(ticks), show_labels=True),
                              static=True)
        y = bar + 2.5 + 2.5 * np.arange(len(names) + 1)  # a name is drawn under its dot: 2.5 cells a boat
        self.recorder.log(f"{self.prefix}/legend/boats",
                          rr.Points2D(np.stack([np.full(len(names), x + 0.75), y[:-1]], axis=1), colors=colours,
                                      radii=BOAT_RADIUS, class_ids=np.arange(len(names)), labels=names,
                                      show_labels=True), static=True)
        self.recorder.log(f"{self.prefix}/legend/boats/start",
                          rr.Boxes2D(centers=[[x + 0.75, y[-1]]], half_sizes=[[START_HALF_SIZE, START_HALF_SIZE]],
                                     colors=LEGEND_GREY, radii=0.12, labels=["start cell"], show_labels=True),
                          static=True)


def boat_colours(n_boats: int) -> np.ndarray:
    """``(n_boats, 3)`` uint8: boat k's colour (``BOAT_COLOURS``, repeated beyond ten boats)."""
    return BOAT_COLOURS[np.arange(n_boats) % len(BOAT_COLOURS)]


def trail_colours(colours: np.ndarray) -> np.ndarray:
    """``(n, 4)`` uint8 RGBA: the trails' paler, translucent version of the boats' ``colours``."""
    pale = np.asarray(colours, dtype=np.float64) * (1 - TRAIL_TINT) + 255.0 * TRAIL_TINT
    return np.concatenate([pale.round(), np.full((len(pale), 1), TRAIL_ALPHA)], axis=1).astype(np.uint8)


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
# The maps' colour bars: (colour map, tick labels at the top, middle and bottom of the bar). Each is drawn in the
# map's own 2D view, beside the map, with the boats' legend under it (``EpisodeLogger._legend``), not in a panel of
# its own: a panel took a sixth of the tab for a strip of colour without ticks, sat apart from the map it explains and
# was lost when one view is maximised or shown alone (the evaluation tab's maps); in the view it scales with the map
# and every view that shows a map explains it.
COLOUR_BARS = {"uncertainty": ("viridis", ("1 (prior)", "0.5", "0 (sampled)")),
               "ground_truth": ("RdBu_r", (f"+{GROUND_TRUTH_RANGE:g} sd", "mean", f"-{GROUND_TRUTH_RANGE:g} sd"))}


def _curve(origin: str, name: str) -> Any:
    """A curve over the whole run: every x the data has, on whichever timeline is active."""
    import rerun as rr
    import rerun.blueprint as rrb

    whole = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeSeriesView(origin=origin, name=name, axis_x=rrb.TimeAxis(view_range=whole))


def log_colour_bars(recorder: Recorder) -> None:
    """Nothing: the colour bars are drawn beside each map by its ``EpisodeLogger`` (see ``COLOUR_BARS``). Kept so
    that callers written against the panel of colour bars still run."""
    del recorder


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
      on both (each map with its colour bar and the boats' legend beside it) and the recorded episodes'
      summaries.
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
                                  contents=map_contents("uncertainty"))
                for policy in policies]
        grid = rrb.Grid(*maps, grid_columns=min(len(maps), 3), name=f"scenario {scenario}")
        if k == 0:  # the summary table beside the first scenario; the colour bars are in the maps' views
            tabs.append(rrb.Horizontal(grid, rrb.TextDocumentView(origin="evaluation/summary",
                                                                  name="evaluation summary"),
                                       name=f"scenario {scenario}", column_shares=[3, 2]))
        else:
            tabs.append(grid)
    timeline = "update" if training else "step"
    # the side panels start collapsed (the views get the width); the time panel shows its controls only
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline=timeline, state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), rrb.BlueprintPanel(state="collapsed"),
                         collapse_panels=False)


def map_contents(background: str) -> list[str]:
    """The entities of a map view (relative to its origin, an episode's prefix): ``background`` (``uncertainty``,
    or ``ground_truth`` over ``nav``), the trails, start squares and boats, and the legend beside the map."""
    layers = ("nav", "ground_truth") if background == "ground_truth" else (background,)
    return [*(f"$origin/{e}" for e in (*layers, "paths", "starts", "boat_outlines", "boats")),
            "$origin/legend/boats/**", f"$origin/legend/{background}/**"]


def _episode_views(prefix: str, name: str) -> Any:
    import rerun.blueprint as rrb

    return rrb.Horizontal(
        rrb.Spatial2DView(origin=prefix, name=f"{name}: uncertainty and paths", contents=map_contents("uncertainty")),
        rrb.Spatial2DView(origin=prefix, name=f"{name}: water-quality field and paths",
                          contents=map_contents("ground_truth")),
        rrb.TextLogView(origin=f"{prefix}/summary", name="recorded episodes"),
        name=name, column_shares=[2, 2, 1])
