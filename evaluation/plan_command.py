"""``lakefleet plan``: plan a fleet's mission on a georeferenced lake and write the files its boats fly.

``lakefleet plan --map NAME --start LAT,LON [--start ...] --policy SPEC --out DIR [--budget METRES]
[--model gp|legacy] [--seed N] [--from LOG.json]``

One boat per ``--start`` (snapped onto the water, ``evaluation.flight.snap_start``). The mission is the
environment's on the map (``EnvSettings`` with ``n_agents`` = the boats), played by the policy as
``lakefleet evaluate`` plays it (``LakeEnv.reset`` with the start cells and ``ground_truth_seed = --seed``,
then ``policy.reset`` and ``policy.act`` every step), for ``floor(budget / cell_size)`` steps: the budget is a
boat's distance in metres, by default ``common.lake.maps.default_budget`` cells of the map. The played paths
become the flight plans of ``evaluation.flight`` (per boat ``boat-K.waypoints`` and ``boat-K.plan``, and
``paths.geojson``, ``plan.png``) plus ``plan.json``, what was planned and how.

Re-plan from mid-mission (``--from LOG.json``): the log says where the boats are and what was sampled,
``{"boats": [{"position": [lat, lon], "active": true}, ...], "samples": [[lat, lon], ...], "distance_m": [...]}``
(``distance_m``: metres each boat has travelled, or one number for all). The active boats plan the rest of the
budget from their positions (``--start`` is not given then), on an uncertainty map that starts from the samples
taken so far (``LakeEnv`` reset option ``samples``). Each sample counts in the water cell holding it (or the
nearest within a cell, as a start snaps); a cell sampled several times counts once, since with the model's
noise of 1e-4 a repeat changes the map by less than that. The boats move in step, so they share one budget:
the total minus the most any active boat has travelled, so none overruns its own; nothing left is refused.
Boats keep their numbers from the log (``boat-K`` is ``boats[K - 1]``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

FILES = "boat-K.waypoints, boat-K.plan, paths.geojson, plan.png, plan.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", required=True, metavar="NAME",
                        help="a georeferenced map: a folder written by `lakefleet map import` (or its map.json)")
    parser.add_argument("--start", action="append", default=None, metavar="LAT,LON",
                        help="a boat's start in degrees (WGS 84); once per boat, written --start=LAT,LON for a "
                             "negative latitude (default: none; with --from the log's positions)")
    parser.add_argument("--policy", required=True, metavar="SPEC",
                        help="greedy, rhH (e.g. rh10), sa or saN, lawnmower, drl:NAME, ... (as `lakefleet evaluate`)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (a previous plan there is replaced)")
    parser.add_argument("--budget", type=float, default=None, metavar="METRES",
                        help="each boat's distance budget (default: the map's default budget in cells x cell size)")
    parser.add_argument("--model", choices=("gp", "legacy"), default="gp", help="the uncertainty model")
    parser.add_argument("--seed", type=int, default=0, help="the mission's seed (policy and ground truth)")
    parser.add_argument("--from", dest="from_log", default=None, metavar="LOG.json",
                        help="re-plan the rest of a mission from its log (boats' positions, samples, distances) "
                             "(default: a new mission from --start)")


def parse_lat_lon(text: str, field: str) -> tuple[float, float]:
    """``"LAT,LON"`` -> ``(lat, lon)`` degrees, refusing anything else (``ValueError`` naming ``field``)."""
    parts = str(text).split(",")
    try:
        lat, lon = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"{field}: expected LAT,LON in degrees, got {text!r}") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
        raise ValueError(f"{field}: {text!r} is not a latitude,longitude in degrees (|lat| <= 90, |lon| <= 180)")
    return lat, lon


@dataclasses.dataclass(frozen=True)
class MissionLog:
    """A mission so far: per boat ``positions`` (lat, lon), ``active`` and ``distance_m``; every place sampled,
    ``samples (N, 2)`` (lat, lon)."""

    positions: list[tuple[float, float]]
    active: list[bool]
    distance_m: list[float]
    samples: np.ndarray


def _lat_lon_pair(value: Any, field: str) -> tuple[float, float]:
    ok = isinstance(value, list | tuple) and len(value) == 2 and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    if not ok:
        raise ValueError(f"{field}: expected [lat, lon] in degrees, got {value!r}")
    return parse_lat_lon(f"{value[0]},{value[1]}", field)


def read_mission_log(path: str | Path) -> MissionLog:
    """The log of ``--from`` (module docstring), every field checked (``ValueError`` naming the file and field)."""
    where = str(path)
    try:
        log = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{where}: cannot read the log ({err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{where}: not JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(log, dict):
        raise ValueError(f"{where}: expected a JSON object with boats, samples and distance_m")
    boats = log.get("boats")
    if not isinstance(boats, list) or not boats:
        raise ValueError(f"{where}: boats: expected a list of {{\"position\": [lat, lon], \"active\": true}}")
    positions, active = [], []
    for k, boat in enumerate(boats):
        if not isinstance(boat, dict):
            raise ValueError(f"{where}: boats[{k}]: expected an object with position and active")
        positions.append(_lat_lon_pair(boat.get("position"), f"{where}: boats[{k}].position"))
        flag = boat.get("active", True)
        if not isinstance(flag, bool):
            raise ValueError(f"{where}: boats[{k}].active: expected true or false, got {flag!r}")
        active.append(flag)
    distance = log.get("distance_m", 0.0)
    distances = [distance] * len(boats) if isinstance(distance, int | float) and not isinstance(distance, bool) \
        else distance
    if not isinstance(distances, list) or len(distances) != len(boats) or not all(
            isinstance(d, int | float) and not isinstance(d, bool) and math.isfinite(d) and d >= 0 for d in distances):
        raise ValueError(f"{where}: distance_m: expected metres >= 0 travelled, one per boat ({len(boats)}), "
                         f"got {distance!r:.80}")
    samples = log.get("samples", [])
    if not isinstance(samples, list):
        raise ValueError(f"{where}: samples: expected a list of [lat, lon]")
    pairs = [_lat_lon_pair(s, f"{where}: samples[{k}]") for k, s in enumerate(samples)]
    return MissionLog(positions, active, [float(d) for d in distances], np.asarray(pairs, dtype=float).reshape(-1, 2))


def sample_cells(ref: Any, nav: np.ndarray, samples: np.ndarray) -> tuple[np.ndarray, int]:
    """The distinct water cells ``(P, 2)`` of samples ``(N, 2)`` (lat, lon), in order of first sampling: the
    water cell holding each, else the nearest water cell within one cell; returns them and how many samples
    lay farther from the water (dropped)."""
    if len(samples) == 0:
        return np.zeros((0, 2), dtype=np.int64), 0
    from scipy.spatial import cKDTree

    frac = ref.lonlat_to_cells(samples[:, ::-1])
    cells = np.rint(frac).astype(np.int64)
    height, width = nav.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < height) & (cells[:, 1] >= 0) & (cells[:, 1] < width)
    on_water = np.zeros(len(cells), dtype=bool)
    on_water[inside] = nav[cells[inside, 0], cells[inside, 1]] == 1
    water = np.argwhere(nav == 1)
    gap, nearest = cKDTree(water).query(frac[~on_water]) if (~on_water).any() else (np.zeros(0), np.zeros(0, int))
    cells[~on_water] = water[nearest]
    kept = on_water.copy()
    kept[~on_water] = gap <= 1.0
    _, first = np.unique(cells[kept], axis=0, return_index=True)
    return cells[kept][np.sort(first)], int((~kept).sum())


@dataclasses.dataclass(frozen=True)
class PlayedMission:
    """``paths`` per boat ``(T + 1, 2)`` positions; ``uncertainty`` U at the start and the end (the paper's
    metric: the map's sum over the grid's cell count), the water cells' mean at the end; the policy's seconds
    (its construction, reset and every act; wall and CPU of this thread)."""

    paths: list[np.ndarray]
    steps: int
    uncertainty_start: float
    uncertainty_end: float
    water_uncertainty_end: float
    seconds: float
    cpu_seconds: float


def play(settings: Any, spec: str, start: np.ndarray, seed: int, samples: np.ndarray | None = None) -> PlayedMission:
    """Play ``spec`` on one mission of ``settings`` from the start cells ``(n_agents, 2)`` (and prior
    ``samples`` cells), as the evaluation harness plays one, recording every boat's position each step."""
    from common.lake.env import LakeEnv
    from evaluation.policies import make_policy, one_thread

    env = LakeEnv(settings=settings)
    options: dict[str, Any] = {"start": start, "ground_truth_seed": int(seed)}
    if samples is not None and len(samples):
        options["samples"] = samples
    obs, info = env.reset(seed=int(seed), options=options)
    u_start = float(info["mean_uncertainty"])
    rng = np.random.default_rng(int(seed))
    positions = [env.positions]
    with one_thread():
        policy = make_policy(spec, settings)  # (loading a policy file is not the plan's time)
        wall, cpu = time.perf_counter(), time.thread_time()
        with one_thread():  # a network policy imported torch just now: one thread for it too
            policy.reset(env, rng)
            seconds, cpu_seconds = time.perf_counter() - wall, time.thread_time() - cpu
            while True:
                wall, cpu = time.perf_counter(), time.thread_time()
                headings = policy.act(env, obs)
                seconds += time.perf_counter() - wall
                cpu_seconds += time.thread_time() - cpu
                obs, _, terminated, truncated, info = env.step(headings)
                positions.append(env.positions)
                if terminated or truncated:
                    break
    paths = [np.asarray([p[k] for p in positions]) for k in range(settings.n_agents)]
    return PlayedMission(paths, env.steps, u_start, float(info["mean_uncertainty"]), float(info["water_uncertainty"]),
                         seconds, cpu_seconds)


def _starts(args: argparse.Namespace) -> tuple[list[tuple[float, float]], list[int], MissionLog | None]:
    """The starts (lat, lon) of the boats that plan, their numbers, and the log they come from (``--from``)."""
    if args.from_log is not None:
        if args.start:
            raise ValueError("--start: the boats start where --from's log says they are; give one or the other")
        log = read_mission_log(args.from_log)
        boats = [k + 1 for k, on in enumerate(log.active) if on]
        if not boats:
            raise ValueError(f"{args.from_log}: boats: no boat is active, nothing to re-plan")
        return [log.positions[k - 1] for k in boats], boats, log
    if not args.start:
        raise ValueError("--start: give each boat's start as LAT,LON (once per boat), or --from a mission log")
    starts = [parse_lat_lon(text, f"--start {text}") for text in args.start]
    return starts, list(range(1, len(starts) + 1)), None


def run(args: argparse.Namespace) -> int:
    from common.config import env_settings
    from common.lake.geo import load_georeference
    from common.lake.maps import default_budget, load_map
    from evaluation.flight import plan_fleet, snap_start, write_flight_plans
    from evaluation.policies import check_spec

    started = time.perf_counter()
    check_spec(args.policy)
    nav = load_map(args.map)
    ref = load_georeference(args.map)
    if ref is None:
        raise ValueError(f"map {args.map} has no georeference: import one with lakefleet map import")
    starts, boats, log = _starts(args)
    cells, warnings = [], []
    for boat, (lat, lon) in zip(boats, starts, strict=True):
        cell, warning = snap_start(ref, nav, lat, lon)
        if warning:
            warnings.append(f"boat {boat}: {warning}")
        if cell in cells:
            other = boats[cells.index(cell)]
            raise ValueError(f"--start: boats {other} and {boat} start in the same cell {list(cell)}; boats need "
                             "cells of their own")
        cells.append(cell)
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        raise ValueError(f"--budget: must be metres > 0, got {args.budget}")
    budget = args.budget if args.budget is not None else default_budget(nav) * ref.cell_size
    used = max(log.distance_m[k - 1] for k in boats) if log else 0.0
    left = budget - used
    if left <= 0:
        raise ValueError(f"--budget: the boats have travelled {used:.0f} m of the {budget:.0f} m budget: nothing "
                         "left to plan")
    n_steps = int(math.floor(left / ref.cell_size + 1e-9))
    if n_steps < 1:
        raise ValueError(f"--budget: {left:.0f} m left is less than one {ref.cell_size:g} m cell: nothing to plan")
    prior, dropped = sample_cells(ref, nav, log.samples) if log else (np.zeros((0, 2), dtype=np.int64), 0)
    if dropped:
        warnings.append(f"{dropped} sample(s) of the log lie more than a cell from the water: ignored")
    if len(prior) and args.policy.startswith("sa"):  # planners.annealing's objective starts from an empty map
        warnings.append(f"{args.policy}: the offline optimiser plans as if nothing had been sampled yet (the log's "
                        "samples are not in its objective); a network policy or rhH re-plans from them")
    # distance_budget = n - 0.5 makes the episode exactly n steps (it ends at the first step past the budget)
    settings = env_settings(map=str(args.map), n_agents=len(cells), model=args.model, distance_budget=n_steps - 0.5)
    played = play(settings, args.policy, np.asarray(cells, dtype=np.int64), args.seed, prior)
    plans = plan_fleet(ref, nav, played.paths, boats, budget_m=left)
    record = {
        "map": str(args.map), "policy": args.policy, "model": args.model, "seed": args.seed,
        "crs": ref.crs, "cell_size": ref.cell_size, "budget_m": budget, "used_m": used, "remaining_m": left,
        "env_steps": played.steps, "from": args.from_log, "prior_samples": int(len(prior)),
        "uncertainty_start": played.uncertainty_start, "uncertainty_end": played.uncertainty_end,
        "water_uncertainty_end": played.water_uncertainty_end, "policy_seconds": played.seconds,
        "policy_cpu_seconds": played.cpu_seconds, "warnings": warnings,
        "boats": [{"boat": p.boat, "start": list(s), "cell": list(c), "home": [float(p.lonlat[0, 1]),
                   float(p.lonlat[0, 0])], "legs": p.legs, "steps": p.steps, "length_m": p.length_m,
                   "repaired": p.repaired, "cut": p.cut} for p, s, c in zip(plans, starts, cells, strict=True)],
    }
    title = f"{args.policy} on {Path(str(args.map)).name}: {len(plans)} boats, {left:.0f} m each"
    out = write_flight_plans(args.out, ref, plans, extra={"plan.json": record}, title=title)
    for line in warnings:
        print(f"warning: {line}", file=sys.stderr)
    head = "re-plan" if log else "plan"
    print(f"lakefleet {head}: {args.policy} on {args.map} ({ref.crs}, {ref.cell_size:g} m cells), {len(plans)} boats, "
          f"{args.model} model, {left:.0f} m each ({played.steps} steps)")
    if log:
        print(f"  from {args.from_log}: {len(plans)} of {len(log.active)} boats active, {len(log.samples)} samples "
              f"in {len(prior)} cells, {used:.0f} m of {budget:.0f} m used")
    for p in plans:
        lon, lat = p.lonlat[0]
        extra = f", {p.repaired} step(s) round the shore" if p.repaired else ""
        print(f"  boat {p.boat}: {p.legs} legs, {p.length_m:.0f} m from ({lat:.6f}, {lon:.6f}){extra}")
    print(f"  uncertainty U {played.uncertainty_start:.4f} -> {played.uncertainty_end:.4f} (water cells' mean "
          f"{played.water_uncertainty_end:.4f}); the policy took {played.seconds:.2f} s ({played.cpu_seconds:.2f} s "
          f"CPU), the {head} {time.perf_counter() - started:.2f} s")
    print(f"  wrote {out}: {FILES}")
    return 0
