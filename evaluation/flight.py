"""Plans a boat can fly: a mission played on a georeferenced map, written as the files ground stations load.

Input: the map's ``GeoReference`` and grid, and per boat the path the environment played, ``(T + 1, 2)``
positions (row, col) per step, the start first. A boat flies through the *centres of its cells* (the floor
of each position, the cell the environment samples the field in): by the import's water rule every water
cell's centre is inside the lake, while a position itself may lie up to a cell off it, towards the shore.

From path to waypoints:

1. Consecutive repeats (a blocked move) are dropped; each remaining move goes to one of the 8 neighbours.
2. Every step is checked against the water polygon (in the grid's metres, shapely ``covers`` with a
   tolerance of ``1e-6`` cell): a step that leaves it (a diagonal that cuts a corner of land, or a straight
   step across a spit of land finer than the grid, between two cells whose centres are both on the water) is
   flown as the shortest detour through water cells whose every step stays in the water (``detour``: a
   dog-leg through a side neighbour for a corner); a step that no detour within ``DETOUR_CELLS`` cells saves
   is refused (``ValueError`` naming the boat, the cells and where they are).
3. With a budget, the path is cut at its last cell within it (metres along the cells' centres, which can
   exceed the environment's distance by a step where it went diagonally), so no boat flies farther.
4. Straight runs are merged: consecutive steps with the same heading are one leg, with one waypoint at its end.
   A run is the union of its steps, so a run of checked steps is in the water; every leg and waypoint (home
   included) is checked again as written.

Files (``write_flight_plans``): per boat ``boat-K.waypoints``, the Mission Planner text format (``QGC WPL 110``;
row 0 is HOME, the start cell's centre, frame 0; then one ``MAV_CMD_NAV_WAYPOINT`` per leg end, frame 3
``MAV_FRAME_GLOBAL_RELATIVE_ALT``, altitude 0, tab separated, lat/lon with 8 decimals), and ``boat-K.plan``, a
QGroundControl plan; ``paths.geojson``, the fleet's paths (one LineString each, lon/lat) and the lake;
``plan.png``, the lake in metres with every boat's legs and waypoints.

One plan per boat: a QGroundControl ``.plan`` file holds one vehicle's mission (its ``mission`` object has one
``plannedHomePosition`` and one item list, which QGroundControl uploads to the active vehicle), so the fleet's
mission items per vehicle are one ``boat-K.plan`` per boat, each with the same geofence: the lake's outer
ring as an inclusion polygon and each island as an exclusion polygon. ``paths.geojson`` is the whole fleet in
one file. ``K`` counts from 1 in the order the boats were given.

Start snapping (``snap_start``): a start inside a water cell's square is that cell; a start on land within
one ``cell_size`` of the nearest water cell's centre moves there, with a warning; anything farther is refused.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from common.lake.geo import GeoReference, write_folder_atomically

MAV_CMD_NAV_WAYPOINT = 16
MAV_FRAME_GLOBAL = 0
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_ARDUPILOTMEGA = 3  # QGroundControl's firmwareType: ArduPilot (Rover drives boats)
MAV_TYPE_SURFACE_BOAT = 11
QGC_ALTITUDE_MODE_RELATIVE = 1  # QGroundControl's AltitudeMode for frame 3
CRUISE_SPEED = 1.5  # m/s, what QGroundControl shows the mission's time with; a small survey boat's speed
TOLERANCE_CELLS = 1e-6  # how far (in cells) a leg may stray over the shore line: rounding only
DETOUR_CELLS = 6  # how far from a step that leaves the water its detour may go


@dataclasses.dataclass(frozen=True)
class BoatPlan:
    """One boat's flyable plan: ``cells (K, 2)`` int64 the waypoints' cells, home (the start) first; ``lonlat
    (K, 2)`` their centres in degrees; ``steps`` cell steps flown; ``length_m`` metres along the legs;
    ``repaired`` steps that left the water, flown as a detour (``detour``); ``cut`` steps dropped by the budget."""

    boat: int
    cells: np.ndarray
    lonlat: np.ndarray
    steps: int
    length_m: float
    repaired: int = 0
    cut: int = 0

    @property
    def legs(self) -> int:
        return len(self.cells) - 1


def _where(ref: GeoReference, cell: Any) -> str:
    lon, lat = ref.cells_to_lonlat(np.asarray(cell, dtype=float))[0]
    return f"cell ({int(cell[0])}, {int(cell[1])}) at ({lat:.6f}, {lon:.6f})"


def snap_start(ref: GeoReference, nav: np.ndarray, lat: float, lon: float) -> tuple[tuple[int, int], str | None]:
    """The start cell of a boat at ``(lat, lon)`` and a warning, or ``None``: the water cell whose square holds
    it; on land, the nearest water cell when its centre is within one ``cell_size`` (with a warning saying
    so); refused (``ValueError`` naming the start and the distance) when the nearest water is farther."""
    frac = ref.lonlat_to_cells([[lon, lat]])[0]
    cell = np.rint(frac).astype(np.int64)
    height, width = nav.shape
    if 0 <= cell[0] < height and 0 <= cell[1] < width and nav[cell[0], cell[1]]:
        return (int(cell[0]), int(cell[1])), None
    water = np.argwhere(nav == 1)
    gaps = np.hypot(*(water - frac).T) * ref.cell_size
    nearest = int(np.argmin(gaps))
    metres = float(gaps[nearest])
    if metres > ref.cell_size:
        raise ValueError(f"start ({lat:.6f}, {lon:.6f}) is on land, {metres:.0f} m from the nearest water cell's "
                         f"centre (more than one {ref.cell_size:g} m cell): put the boat on the lake")
    target = (int(water[nearest, 0]), int(water[nearest, 1]))
    return target, (f"start ({lat:.6f}, {lon:.6f}) is on land, {metres:.0f} m from the water: moved to "
                    f"{_where(ref, target)}")


def cell_path(path: Any, nav: np.ndarray, boat: int) -> np.ndarray:
    """``(T + 1, 2)`` positions -> their cells ``(K, 2)`` int64, consecutive repeats dropped; every cell must be
    water and every move one of the 8 neighbours (``ValueError`` otherwise)."""
    positions = np.asarray(path, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2 or len(positions) == 0:
        raise ValueError(f"boat {boat}: a path is (steps + 1, 2) positions (row, col), got shape {positions.shape}")
    cells = np.floor(positions).astype(np.int64)  # the environment's cell of a position
    keep = np.ones(len(cells), dtype=bool)
    keep[1:] = np.any(cells[1:] != cells[:-1], axis=1)
    cells = cells[keep]
    height, width = nav.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < height) & (cells[:, 1] >= 0) & (cells[:, 1] < width)
    if not inside.all() or not nav[cells[:, 0], cells[:, 1]].all():
        bad = cells[~inside][0] if not inside.all() else cells[nav[cells[:, 0], cells[:, 1]] == 0][0]
        raise ValueError(f"boat {boat}: the path visits cell {bad.tolist()}, which is not water on the map")
    jumps = np.abs(np.diff(cells, axis=0)).max(axis=1) > 1 if len(cells) > 1 else np.zeros(0, dtype=bool)
    if jumps.any():
        k = int(np.argmax(jumps))
        raise ValueError(f"boat {boat}: the path jumps from cell {cells[k].tolist()} to {cells[k + 1].tolist()}")
    return cells


class _Water:
    """The lake in the grid's metres, widened by the tolerance, for the leg and waypoint checks."""

    def __init__(self, ref: GeoReference) -> None:
        self.ref = ref
        self.shape = ref.water_shape().buffer(TOLERANCE_CELLS * ref.cell_size)
        shapely.prepare(self.shape)

    def legs_inside(self, cells: np.ndarray) -> np.ndarray:
        """``(K, 2)`` cells -> ``(K - 1,)`` bool: is each segment between consecutive centres in the water."""
        xy = self.ref.cells_to_metres(cells)
        if len(xy) < 2:
            return np.zeros(0, dtype=bool)
        return shapely.covers(self.shape, shapely.linestrings(np.stack([xy[:-1], xy[1:]], axis=1)))

    def points_inside(self, cells: np.ndarray) -> np.ndarray:
        xy = self.ref.cells_to_metres(cells)
        return shapely.covers(self.shape, shapely.points(xy))


def detour(water: _Water, nav: np.ndarray, a: np.ndarray, b: np.ndarray, reach: int = DETOUR_CELLS
           ) -> np.ndarray | None:
    """The shortest chain of water cells from ``a`` to ``b`` (both ends included) whose every step, between
    8-neighbours, stays in the water: Dijkstra over the water cells within ``reach`` cells of ``a``; None when
    there is none. A dog-leg round a land corner is the shortest such chain for a diagonal step; a spit of
    land between two cells the grid sees as neighbours takes a longer one."""
    import heapq

    height, width = nav.shape
    r0, r1 = max(0, int(a[0]) - reach), min(height, int(a[0]) + reach + 1)
    c0, c1 = max(0, int(a[1]) - reach), min(width, int(a[1]) + reach + 1)
    nodes = [(r, c) for r in range(r0, r1) for c in range(c0, c1) if nav[r, c]]
    index = {cell: k for k, cell in enumerate(nodes)}
    if tuple(b) not in index:
        return None
    centres = water.points_inside(np.asarray(nodes, dtype=np.int64))
    pairs = [(index[(r, c)], index[(r + dr, c + dc)]) for r, c in nodes
             for dr in (-1, 0, 1) for dc in (-1, 0, 1)
             if (dr or dc) and (r + dr, c + dc) in index]
    cells = np.asarray(nodes, dtype=np.int64)
    ends = np.asarray(pairs, dtype=np.int64)
    xy = water.ref.cells_to_metres(cells)
    inside = shapely.covers(water.shape, shapely.linestrings(np.stack([xy[ends[:, 0]], xy[ends[:, 1]]], axis=1)))
    edges: dict[int, list[tuple[int, float]]] = {}
    for (i, j), ok in zip(pairs, inside, strict=True):
        if ok and centres[i] and centres[j]:
            edges.setdefault(i, []).append((j, float(np.hypot(*(cells[i] - cells[j])))))
    source, target = index[tuple(a)], index[tuple(b)]
    best, previous, queue = {source: 0.0}, {}, [(0.0, source)]
    while queue:
        cost, node = heapq.heappop(queue)
        if node == target:
            chain = [node]
            while chain[-1] != source:
                chain.append(previous[chain[-1]])
            return cells[chain[::-1]]
        if cost > best.get(node, np.inf):
            continue
        for other, step in edges.get(node, ()):
            if cost + step < best.get(other, np.inf):
                best[other], previous[other] = cost + step, node
                heapq.heappush(queue, (cost + step, other))
    return None


def flyable_steps(water: _Water, nav: np.ndarray, cells: np.ndarray, boat: int) -> tuple[np.ndarray, int]:
    """``cells (K, 2)`` with every step in the water: a step that leaves it (a diagonal cutting a land corner,
    a straight one across a spit of land finer than the grid) is flown as the shortest detour through water
    cells whose every step is in the water (``detour``); returns the cells and how many steps were repaired.
    ``ValueError`` for a cell centre outside the lake or a step that no detour within ``DETOUR_CELLS`` saves."""
    outside = ~water.points_inside(cells)
    if outside.any():
        raise ValueError(f"boat {boat}: {_where(water.ref, cells[outside][0])} is a water cell of the grid whose "
                         "centre is outside the lake polygon: the map and its polygon disagree")
    ok = water.legs_inside(cells)
    if ok.all():
        return cells, 0
    out, repaired = [cells[0]], 0
    for k in range(len(cells) - 1):
        a, b = cells[k], cells[k + 1]
        if not ok[k]:
            chain = detour(water, nav, a, b)
            if chain is None:
                ref = water.ref
                raise ValueError(f"boat {boat}: the step from {_where(ref, a)} to {_where(ref, b)} leaves the "
                                 f"water and no detour through water cells within {DETOUR_CELLS} cells avoids it; "
                                 "the shore is finer than the grid (import the lake with a smaller --cell-size)")
            out.extend(chain[1:-1])
            repaired += 1
        out.append(b)
    return np.asarray(out, dtype=np.int64), repaired


def step_lengths(cells: np.ndarray, cell_size: float) -> np.ndarray:
    """``(K - 1,)`` metres between consecutive cells' centres."""
    return np.hypot(*np.diff(cells, axis=0).T.astype(float)) * cell_size if len(cells) > 1 else np.zeros(0)


def trim_to_budget(cells: np.ndarray, cell_size: float, budget_m: float | None) -> tuple[np.ndarray, int]:
    """``cells`` cut at the last cell whose distance along the path is within ``budget_m`` (``None``: all);
    returns the cells and how many steps were cut."""
    if budget_m is None or len(cells) < 2:
        return cells, 0
    along = np.cumsum(step_lengths(cells, cell_size))
    keep = int(np.searchsorted(along, budget_m * (1 + 1e-12), side="right"))
    return cells[: keep + 1], len(cells) - 1 - keep


def merge_runs(cells: np.ndarray) -> np.ndarray:
    """The waypoints of a cell path: its first cell, then the end of each run of steps with one heading."""
    if len(cells) < 3:
        return cells
    moves = np.diff(cells, axis=0)
    turns = np.flatnonzero(np.any(moves[1:] != moves[:-1], axis=1)) + 1  # a step whose heading differs
    return cells[np.concatenate([[0], turns, [len(cells) - 1]])]


def plan_boat(ref: GeoReference, nav: np.ndarray, path: Any, boat: int, budget_m: float | None = None,
              water: _Water | None = None) -> BoatPlan:
    """The flyable plan of one boat from its played ``path`` (see the module docstring)."""
    water = water or _Water(ref)
    cells, repaired = flyable_steps(water, nav, cell_path(path, nav, boat), boat)
    cells, cut = trim_to_budget(cells, ref.cell_size, budget_m)
    steps = len(cells) - 1
    waypoints = merge_runs(cells)
    if not (water.points_inside(waypoints).all() and water.legs_inside(waypoints).all()):  # the union rule's check
        raise ValueError(f"boat {boat}: a merged leg leaves the water")
    length = float(step_lengths(waypoints, ref.cell_size).sum())
    return BoatPlan(boat, waypoints, ref.cells_to_lonlat(waypoints.astype(float)), steps, length, repaired, cut)


# ----------------------------------------------------------------------------------------------------------
# The files.


def waypoints_text(plan: BoatPlan) -> str:
    """The Mission Planner ``QGC WPL 110`` file of one boat: HOME, then a waypoint per leg end (at least one)."""
    rows = ["QGC WPL 110"]
    lonlat = plan.lonlat if len(plan.lonlat) > 1 else np.repeat(plan.lonlat, 2, axis=0)
    for index, (lon, lat) in enumerate(lonlat):
        home = index == 0
        frame = MAV_FRAME_GLOBAL if home else MAV_FRAME_GLOBAL_RELATIVE_ALT
        fields = [index, int(home), frame, MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, f"{lat:.8f}", f"{lon:.8f}", 0, 1]
        rows.append("\t".join(str(f) for f in fields))
    return "\n".join(rows) + "\n"


def _ring(coordinates: list[list[float]]) -> list[list[float]]:
    """A GeoJSON ring (lon, lat, closed) as QGroundControl's polygon: [lat, lon] vertices, not closed."""
    ring = [[float(p[1]), float(p[0])] for p in coordinates]
    return ring[:-1] if len(ring) > 1 and ring[0] == ring[-1] else ring


def geofence(ref: GeoReference) -> dict[str, Any]:
    """QGroundControl's ``geoFence``: each lake part's outer ring an inclusion polygon, each island an
    exclusion polygon."""
    polygon = ref.polygon
    parts = [polygon["coordinates"]] if polygon["type"] == "Polygon" else polygon["coordinates"]
    fences = []
    for rings in parts:
        fences.append({"inclusion": True, "polygon": _ring(rings[0]), "version": 1})
        fences.extend({"inclusion": False, "polygon": _ring(hole), "version": 1} for hole in rings[1:])
    return {"circles": [], "polygons": fences, "version": 2}


def qgc_plan(plan: BoatPlan, ref: GeoReference) -> dict[str, Any]:
    """One boat's QGroundControl plan (``fileType`` ``Plan``, version 1): its waypoints as ``SimpleItem``
    ``MAV_CMD_NAV_WAYPOINT`` items (frame 3, altitude 0), home the start, the lake as its geofence."""
    (home_lon, home_lat), targets = plan.lonlat[0], plan.lonlat[1:] if len(plan.lonlat) > 1 else plan.lonlat
    items = [{"AMSLAltAboveTerrain": None, "Altitude": 0, "AltitudeMode": QGC_ALTITUDE_MODE_RELATIVE,
              "autoContinue": True, "command": MAV_CMD_NAV_WAYPOINT, "doJumpId": k + 1,
              "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT, "params": [0, 0, 0, None, float(lat), float(lon), 0],
              "type": "SimpleItem"} for k, (lon, lat) in enumerate(targets)]
    mission = {"cruiseSpeed": CRUISE_SPEED, "firmwareType": MAV_AUTOPILOT_ARDUPILOTMEGA,
               "globalPlanAltitudeMode": QGC_ALTITUDE_MODE_RELATIVE, "hoverSpeed": CRUISE_SPEED, "items": items,
               "plannedHomePosition": [float(home_lat), float(home_lon), 0], "vehicleType": MAV_TYPE_SURFACE_BOAT,
               "version": 2}
    return {"fileType": "Plan", "geoFence": geofence(ref), "groundStation": "lakefleet", "mission": mission,
            "rallyPoints": {"points": [], "version": 2}, "version": 1}


def paths_geojson(plans: list[BoatPlan], ref: GeoReference) -> dict[str, Any]:
    """The fleet's paths as a GeoJSON FeatureCollection: one LineString per boat (lon/lat, home first) with its
    ``boat``, ``legs``, ``length_m`` and ``steps``, and the lake polygon."""
    features = [{"type": "Feature", "properties": {"name": "lake"}, "geometry": ref.polygon}]
    for plan in plans:
        coordinates = [[float(lon), float(lat)] for lon, lat in plan.lonlat]
        if len(coordinates) == 1:
            coordinates = coordinates * 2  # a LineString has two positions at least
        features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coordinates},
                         "properties": {"boat": plan.boat, "legs": plan.legs, "length_m": round(plan.length_m, 2),
                                        "steps": plan.steps}})
    return {"type": "FeatureCollection", "features": features}


def draw_plan(path: Path, plans: list[BoatPlan], ref: GeoReference, title: str = "") -> None:
    """``plan.png``: the lake (metres, islands white), each boat's legs and waypoints, its start a square."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    water = ref.water_shape()
    for part in water.geoms if water.geom_type == "MultiPolygon" else [water]:
        rings = [np.asarray(part.exterior.coords)] + [np.asarray(h.coords) for h in part.interiors]
        codes = [np.r_[MplPath.MOVETO, [MplPath.LINETO] * (len(r) - 2), MplPath.CLOSEPOLY] for r in rings]
        patch = MplPath(np.concatenate(rings), np.concatenate(codes))
        ax.add_patch(PathPatch(patch, facecolor="#cfe3f3", edgecolor="#4a7ea8", linewidth=1.0))
    colours = plt.get_cmap("tab10")
    for k, plan in enumerate(plans):
        xy = ref.cells_to_metres(plan.cells.astype(float))
        colour = colours(k % 10)
        ax.plot(xy[:, 0], xy[:, 1], "-o", color=colour, markersize=3, linewidth=1.4,
                label=f"boat {plan.boat}: {plan.legs} legs, {plan.length_m / 1000:.2f} km")
        ax.plot(xy[0, 0], xy[0, 1], "s", color=colour, markersize=9, markeredgecolor="black")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel(f"easting (m, {ref.crs})")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.set_title(title or "flight plan (squares: starts)")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plan_fleet(ref: GeoReference, nav: np.ndarray, paths: list[Any], boats: list[int] | None = None,
               budget_m: float | None = None) -> list[BoatPlan]:
    """Every boat's ``plan_boat``; ``boats`` their numbers (default 1, 2, ...)."""
    boats = boats or list(range(1, len(paths) + 1))
    if len(boats) != len(paths):
        raise ValueError(f"boats: {len(boats)} numbers for {len(paths)} paths")
    water = _Water(ref)
    return [plan_boat(ref, nav, path, boat, budget_m, water) for boat, path in zip(boats, paths, strict=True)]


def write_flight_plans(out: str | Path, ref: GeoReference, plans: list[BoatPlan],
                       extra: dict[str, Any] | None = None, title: str = "") -> Path:
    """Write every file of the module docstring into folder ``out`` at once (``write_folder_atomically``), plus
    ``extra`` (name -> JSON-able object, e.g. the command's ``plan.json``). An existing ``out`` is replaced
    only when it holds a previous plan (a ``paths.geojson``); another non-empty folder is refused."""

    def write(folder: Path) -> None:
        for plan in plans:
            (folder / f"boat-{plan.boat}.waypoints").write_text(waypoints_text(plan))
            (folder / f"boat-{plan.boat}.plan").write_text(json.dumps(qgc_plan(plan, ref), indent=1) + "\n")
        (folder / "paths.geojson").write_text(json.dumps(paths_geojson(plans, ref)) + "\n")
        for name, value in (extra or {}).items():
            (folder / name).write_text(json.dumps(value, indent=1) + "\n")
        draw_plan(folder / "plan.png", plans, ref, title)

    return write_folder_atomically(out, write, replace=lambda folder: (folder / "paths.geojson").is_file(),
                                   hint="choose another folder; a previous plan there would be replaced")

