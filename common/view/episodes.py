"""What an episode looks like in the viewer: the maps as images, the boats, their paths and start cells, the
legend and colour bars beside each map (``EpisodeLogger``); the lakes that log one episode in every few of an
actor (``RecordedLakes``), an evaluation's missions (``log_mission``) and its summary table."""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Mapping
from typing import Any

import numpy as np

from common.view.recording import DEFAULT_EVERY, Recorder

log = logging.getLogger("lakefleet.viz")

FLUSH_EVERY = 20  # steps buffered before they are sent
PATH_POINTS = 256  # a path with more points is drawn thinned to this many (long episodes stay cheap)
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

# The maps' colour bars: (colour map, tick labels at the top, middle and bottom of the bar). Each is drawn in the
# map's own 2D view, beside the map, with the boats' legend under it (``EpisodeLogger._legend``), not in a panel of
# its own: a panel took a sixth of the tab for a strip of colour without ticks, sat apart from the map it explains and
# was lost when one view is maximised or shown alone (the evaluation tab's maps); in the view it scales with the map
# and every view that shows a map explains it.
COLOUR_BARS = {"uncertainty": ("viridis", ("1 (prior)", "0.5", "0 (sampled)")),
               "ground_truth": ("RdBu_r", (f"+{GROUND_TRUTH_RANGE:g} sd", "mean", f"-{GROUND_TRUTH_RANGE:g} sd"))}

# ----------------------------------------------------------------------------------------------------------
# Images


_LUTS: dict[str, np.ndarray] = {}


def colour_lut(name: str) -> np.ndarray:
    """``(257, 3)`` uint8: 256 colours of a matplotlib colour map, then the land colour (computed once)."""
    if name not in _LUTS:
        from matplotlib import colormaps

        colours = (colormaps[name](np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
        land = LAND_UNDER_MAP_RGB if name == "viridis" else LAND_RGB
        _LUTS[name] = np.concatenate([colours, land[None]])
    return _LUTS[name]


def _colour_index(values: np.ndarray, land_flat: np.ndarray, low: float, high: float) -> np.ndarray:
    """Flat ``(H * W,)`` indices into a ``colour_lut``: ``values`` scaled from ``[low, high]`` to 0..255, land 256."""
    index = ((np.clip(np.ravel(values), low, high) - low) * (255.0 / (high - low))).astype(np.intp)
    index[land_flat] = 256
    return index


def uncertainty_rgb(uncertainty: np.ndarray, water: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8: viridis of the uncertainty in ``[0, 1]`` on water, grey on land."""
    index = _colour_index(uncertainty, np.flatnonzero(~water.ravel()), 0.0, 1.0)
    return colour_lut("viridis").take(index, axis=0).reshape(*water.shape, 3)


def ground_truth_rgb(field: np.ndarray, water: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8: the z-scored field on a diverging map (blue low, red high), land brown."""
    index = _colour_index(field, np.flatnonzero(~water.ravel()), -GROUND_TRUTH_RANGE, GROUND_TRUTH_RANGE)
    return colour_lut("RdBu_r").take(index, axis=0).reshape(*water.shape, 3)


def nav_rgb(nav: np.ndarray) -> np.ndarray:
    water = np.asarray(nav).astype(bool)
    return np.where(water[..., None], WATER_RGB, LAND_RGB).astype(np.uint8)


def image_points(positions: np.ndarray) -> np.ndarray:
    """Boat positions ``(..., 2)`` continuous ``(row, col)`` -> image points ``(..., 2)`` ``(x, y)``: the
    centre of the boat's cell (its floor), i.e. of pixel ``(col, row)``: the cell it samples, never land."""
    cells = np.floor(np.asarray(positions, dtype=np.float64))
    return cells[..., ::-1] + 0.5


def path_rows(path: np.ndarray, lengths: list[int], limit: int = PATH_POINTS) -> np.ndarray:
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
            images = colour_lut("viridis").take(np.stack([f[2] for f in frames]), axis=0).reshape(rows, -1)
            send(f"{p}/uncertainty", times, rr.Image.columns(buffer=images))
            path = np.stack(self._path)  # (steps so far, A, 2)
            lengths = [f[3] for f in frames]
            boats = rr.Points2D.columns(positions=path[np.asarray(lengths) - 1].reshape(-1, 2))
            send(f"{p}/boat_outlines", times, boats.partition([self._n_boats] * rows))
            send(f"{p}/boats", times, boats.partition([self._n_boats] * rows))
            send(f"{p}/paths", times,
                 rr.LineStrips2D.columns(strips=path_rows(path, lengths)).partition([self._n_boats] * rows))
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
            image = np.repeat(colour_lut(lut)[levels][:, None], 2, axis=1)  # (128, 2, 3)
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
    the batch a ``FleetActor`` steps (what the actor reads of it, below, is the batch's own; ``lakes`` is the
    batch).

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

    # -- what a FleetActor reads of its lakes, the batch's own ------------------------------------------------
    @property
    def settings(self) -> Any:
        return self.lakes.settings

    @property
    def state(self) -> Any:
        return self.lakes.state

    @property
    def geometry(self) -> Any:
        return self.lakes.geometry

    @property
    def n_lakes(self) -> int:
        return self.lakes.n_lakes

    @property
    def n_agents(self) -> int:
        return self.lakes.n_agents

    def safe_headings(self) -> np.ndarray:
        return self.lakes.safe_headings()

    def greedy_headings(self) -> np.ndarray:
        return self.lakes.greedy_headings()

    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lakes.compact()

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
