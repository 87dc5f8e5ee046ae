"""The viewer's default layout of a run's recording (``layout``): the training and diagnostics tabs, a tab per
actor, a tab per evaluated scenario; and the names and colour bars its views show."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from common.view.recording import Recorder

# The training tab leads with what a user asks; the learner's internals have a tab of their own.
TRAINING_PLOTS = (("training/episodes/final_uncertainty", "final uncertainty per episode"),
                  ("training/episodes/reward", "episode reward"),
                  ("training/episodes/collisions", "collisions per episode"), ("learner/loss", "loss"))
DIAGNOSTIC_PLOTS = (("learner/mean_q", "mean Q"), ("learner/mean_abs_td", "mean |TD|"))
DISTRIBUTED_PLOTS = (("learner/updates_per_s", "updates/s"), ("learner/weights_version", "weights version"),
                     ("learner/replay_fill", "replay fill per shard"))
def _curve(origin: str, name: str) -> Any:
    """A curve over the whole run: every x the data has, on whichever timeline is active."""
    import rerun as rr
    import rerun.blueprint as rrb

    whole = rr.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeSeriesView(origin=origin, name=name, axis_x=rrb.TimeAxis(view_range=whole))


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
