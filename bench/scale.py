"""``lakefleet bench scale``: the planners and the network as the lake grows, U and seconds a mission.

    lakefleet bench scale [--quick]

The same lake at the three shipped resolutions (``ypacarai_58x38``, ``ypacarai_75x60``, ``ypacarai_150x121``), 4
boats, the same distance budget in metres: a cell's side is taken as proportional to ``1 / sqrt(water cells)`` (the
three grids cover the same water), so the budget in cells is ``common.lake.maps.default_budget``, ``100 *
sqrt(n_water / 827)`` (144 and 283 cells on the finer grids). The kernel keeps its lengthscale in cells (the env's
unit), so on a finer grid a sample covers less of the lake and U is not comparable across maps; the ranking of the
policies on one map and their costs are.

Per map and model, ``MISSIONS`` missions drawn by ``evaluation.scenarios.default_scenarios`` (seed ``SEED``) play
every policy of ``POLICIES`` (``sa60``, the long run of the optimiser, stands in for the best known plans on maps
without a floor file; ``rh10`` plays only up to ``RH10_UP_TO`` water cells); the specialist network
(``drl:pretrained`` / ``drl:pretrained-legacy``) plays on the 58x38 map only, the one lake its input layer takes; on
the gp model the general one (``drl:pretrained-general``, any map) plays on all three (on the 150x121 grid it sees
the lake to 62 cells from the boat, the reach of its view). Rows: map, water cells, budget, policy, mean U, its gap
to the best policy of the row's map and model (percent, ratio of means), CPU seconds a mission (the policy's own,
one thread). The figure (``runs/bench/scale-<model>.png``) draws seconds against water cells, log-log. ``--quick``:
one mission, the legacy model, ``sa1`` in place of ``sa`` and ``sa60``, no ``rh10``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

MAPS = ("ypacarai_58x38", "ypacarai_75x60", "ypacarai_150x121")
POLICIES = ("greedy", "lawnmower", "rh10", "sa", "sa60")
NETWORK = {"gp": "drl:pretrained", "legacy": "drl:pretrained-legacy"}
GENERAL = {"gp": "drl:pretrained-general"}  # the network that acts on any map, per model where one is shipped
MISSIONS = 2
SEED = 4242
# rh10 (its GA per step as evaluate runs it) plays only on grids up to this many water cells: its cost grows with
# the grid and the budget, and on the finest grid a few missions would take the better part of an hour
RH10_UP_TO = {"legacy": 1723, "gp": 1723}


def budget(map_name: str) -> float:
    """The distance budget (cells of ``map_name``) that is the 58x38 grid's 100 cells in metres."""
    from common.lake.maps import default_budget, load_map

    return default_budget(load_map(map_name))


def run(quick: bool = False, out: str | Path = "runs/bench", workers: int = 2) -> dict[str, list[dict[str, Any]]]:
    from common.config import env_settings
    from common.lake.maps import load_map
    from evaluation.harness import mission_tasks, run_missions
    from evaluation.scenarios import default_scenarios, parse_scenarios
    from planners.genetic import DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA

    models = ("legacy",) if quick else ("legacy", "gp")
    missions = 1 if quick else MISSIONS
    tables: dict[str, list[dict[str, Any]]] = {}
    for model in models:
        rows: list[dict[str, Any]] = []
        for map_name in MAPS:
            settings = env_settings(map=map_name, model=model, distance_budget=round(budget(map_name), 1))
            policies = ["greedy", "lawnmower", "sa1"] if quick else list(POLICIES)
            n_water = int(load_map(map_name).sum())
            if n_water > RH10_UP_TO[model]:  # beyond, a mission of rh10 costs many minutes
                policies = [p for p in policies if p != "rh10"]
            if map_name == MAPS[0] and not quick:
                policies.append(NETWORK[model])
            if model in GENERAL and not quick:
                policies.append(GENERAL[model])
            scenarios = parse_scenarios(default_scenarios(missions, SEED, map_name, settings.n_agents)).scenarios
            tasks = mission_tasks(policies, policies, scenarios, settings, DEFAULT_OFFLINE_GA, DEFAULT_RECEDING_GA)
            results = run_missions(tasks, workers, progress=False)
            means = {spec: float(np.mean([r["uncertainty"] for r in results if r["spec"] == spec]))
                     for spec in policies}
            best = min(means.values())
            for spec in policies:
                mine = [r for r in results if r["spec"] == spec]
                rows.append({"map": map_name, "water cells": n_water, "budget cells": settings.distance_budget,
                             "policy": spec, "U": means[spec], "gap to best %": 100.0 * (means[spec] / best - 1.0),
                             "s / mission": float(np.mean([r["seconds"] for r in mine])),
                             "collisions": float(np.mean([r["collisions"] for r in mine])), "missions": len(mine)})
        tables[f"{model} model, 4 boats, {missions} missions a map, the same budget in metres"] = rows
        _figure(rows, Path(out) / f"scale-{model}.png", model)
    return tables


def _figure(rows: list[dict[str, Any]], path: Path, model: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for policy in dict.fromkeys(r["policy"] for r in rows):
        mine = [r for r in rows if r["policy"] == policy]
        ax.loglog([r["water cells"] for r in mine], [max(r["s / mission"], 1e-4) for r in mine], "o-", label=policy)
    ax.set_xlabel("water cells")
    ax.set_ylabel("CPU seconds a mission (one thread)")
    ax.set_title(f"cost as the lake grows ({model} model, 4 boats, same budget in metres)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
