"""Plans a boat can fly (``evaluation.flight``, ``lakefleet plan``): the test lake imported, three boats planned
with greedy, every file read back with its ground station's own loader or documented field names, every leg
checked against the lake by an independent projection; start snapping, corner cutting and refusals with
positive controls; the re-plan from a mission log, and the environment's prior samples against an exact GP
posterior written here from the Matérn formula."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pyproj
import pytest
import shapely
from pymavlink import mavutil, mavwp

from common.lake.geo import GeoReference, import_geojson, write_map_folder
from common.lake.maps import load_map
from evaluation.flight import merge_runs, plan_boat, snap_start
from evaluation.plan_command import add_arguments, run

FIXTURE = Path(__file__).parent / "data" / "lake_test.geojson"
CELL = 80.0
STARTS = [(-25.300, -57.610), (-25.302, -57.590), (-25.297, -57.585)]  # lat, lon: three places on the lake
QGC_TOP = {"fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints"}
QGC_MISSION = {"version", "firmwareType", "vehicleType", "cruiseSpeed", "hoverSpeed", "plannedHomePosition", "items"}
QGC_ITEM = {"type", "autoContinue", "command", "doJumpId", "frame", "params", "AMSLAltAboveTerrain", "Altitude",
            "AltitudeMode"}


def plan_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def start_flags(starts) -> list[str]:
    return [f"--start={lat},{lon}" for lat, lon in starts]


@pytest.fixture(scope="module")
def lake(tmp_path_factory) -> Path:
    grid, ref, notes = import_geojson(FIXTURE, CELL)
    return write_map_folder(tmp_path_factory.mktemp("maps") / "lake", grid, ref, notes, source=FIXTURE.name)


@pytest.fixture(scope="module")
def planned(lake, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("plans") / "greedy"
    assert run(plan_args("--map", str(lake), *start_flags(STARTS), "--policy", "greedy", "--out", str(out))) == 0
    return out


def load_waypoints(path: Path) -> list:
    loader = mavwp.MAVWPLoader()
    count = loader.load(str(path))
    return [loader.wp(k) for k in range(count)]


def lake_in_metres() -> shapely.Geometry:
    """The fixture's polygon in UTM zone 21S by this test's own projection (not the module's helper)."""
    geometry = json.loads(FIXTURE.read_text())["features"][0]["geometry"]
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32721", always_xy=True)
    rings = [np.column_stack(to_utm.transform(*np.asarray(ring).T)) for ring in geometry["coordinates"]]
    return shapely.Polygon(rings[0], rings[1:])


def to_metres(lat_lon: np.ndarray) -> np.ndarray:
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32721", always_xy=True)
    return np.column_stack(to_utm.transform(lat_lon[:, 1], lat_lon[:, 0]))


def test_waypoint_files_load_with_pymavlink(planned) -> None:
    record = json.loads((planned / "plan.json").read_text())
    assert [b["boat"] for b in record["boats"]] == [1, 2, 3]
    for boat in record["boats"]:
        points = load_waypoints(planned / f"boat-{boat['boat']}.waypoints")
        assert len(points) == boat["legs"] + 1 and boat["legs"] >= 5
        home, rest = points[0], points[1:]
        assert (home.seq, home.current, home.frame, home.command) == (0, 1, mavutil.mavlink.MAV_FRAME_GLOBAL,
                                                                      mavutil.mavlink.MAV_CMD_NAV_WAYPOINT)
        assert [p.seq for p in points] == list(range(len(points)))
        for p in rest:
            assert p.current == 0 and p.autocontinue == 1 and p.z == 0
            assert p.frame == mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
            assert p.command == mavutil.mavlink.MAV_CMD_NAV_WAYPOINT
        np.testing.assert_allclose([home.x, home.y], boat["home"], atol=1e-7)
        lat_lon = np.array([[p.x, p.y] for p in points])
        assert np.all((lat_lon[:, 0] > -25.32) & (lat_lon[:, 0] < -25.28))
        assert np.all((lat_lon[:, 1] > -57.62) & (lat_lon[:, 1] < -57.57))
    text = (planned / "boat-1.waypoints").read_text().splitlines()
    assert text[0] == "QGC WPL 110" and len(text[1].split("\t")) == 12
    assert len(text[1].split("\t")[8].split(".")[1]) >= 7  # lat with 7+ decimals


def test_plan_files_have_qgroundcontrols_documented_fields(planned) -> None:
    outer, island = json.loads(FIXTURE.read_text())["features"][0]["geometry"]["coordinates"]
    for k in (1, 2, 3):
        plan = json.loads((planned / f"boat-{k}.plan").read_text())
        assert QGC_TOP <= set(plan) and plan["fileType"] == "Plan" and plan["version"] == 1
        mission = plan["mission"]
        assert QGC_MISSION <= set(mission) and mission["version"] == 2
        assert mission["firmwareType"] == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert mission["vehicleType"] == mavutil.mavlink.MAV_TYPE_SURFACE_BOAT
        points = load_waypoints(planned / f"boat-{k}.waypoints")
        np.testing.assert_allclose(mission["plannedHomePosition"][:2], [points[0].x, points[0].y], atol=1e-7)
        items = mission["items"]
        assert len(items) == len(points) - 1
        for j, (item, point) in enumerate(zip(items, points[1:], strict=True)):
            assert set(item) == QGC_ITEM and item["type"] == "SimpleItem" and item["autoContinue"] is True
            assert item["doJumpId"] == j + 1 and item["command"] == 16 and item["frame"] == 3
            assert len(item["params"]) == 7 and item["params"][6] == 0 and item["Altitude"] == 0
            np.testing.assert_allclose(item["params"][4:6], [point.x, point.y], atol=1e-7)
        fence = plan["geoFence"]
        assert fence["version"] == 2 and fence["circles"] == [] and plan["rallyPoints"]["points"] == []
        inclusion = [p for p in fence["polygons"] if p["inclusion"]]
        exclusion = [p for p in fence["polygons"] if not p["inclusion"]]
        assert len(inclusion) == 1 and len(exclusion) == 1
        assert len(inclusion[0]["polygon"]) == len(outer) - 1 and len(exclusion[0]["polygon"]) == len(island) - 1
        np.testing.assert_allclose(inclusion[0]["polygon"][0], [outer[0][1], outer[0][0]])  # [lat, lon]


def test_every_leg_is_in_the_lake_by_an_independent_check(planned) -> None:
    lake = lake_in_metres().buffer(0.01)
    record = json.loads((planned / "plan.json").read_text())
    assert record["crs"] == "EPSG:32721"
    n_water = int(load_map(record["map"]).sum())
    budget = 100 * math.sqrt(n_water / 827) * CELL  # the default budget, written out here
    assert math.isclose(record["budget_m"], budget)
    for boat in record["boats"]:
        points = load_waypoints(planned / f"boat-{boat['boat']}.waypoints")
        xy = to_metres(np.array([[p.x, p.y] for p in points]))
        legs = [shapely.LineString(xy[k : k + 2]) for k in range(len(xy) - 1)]
        assert all(lake.covers(leg) for leg in legs), boat
        assert all(lake.covers(shapely.Point(p)) for p in xy)
        length = sum(leg.length for leg in legs)
        assert length <= budget + 1e-6 and length > 0.8 * budget
        assert math.isclose(length, boat["length_m"], rel_tol=1e-3)
        steps = np.diff(xy, axis=0)
        headings = steps / np.linalg.norm(steps, axis=1)[:, None]
        assert np.all(np.abs(headings[1:] - headings[:-1]).max(axis=1) > 1e-3)  # straight runs are one leg
    # positive control: a leg straight across the island is seen to leave the water
    island = np.asarray(lake_in_metres().interiors[0].coords)
    centre = island.mean(axis=0)
    assert not lake.covers(shapely.LineString([centre - [600, 0], centre + [600, 0]]))


def test_paths_geojson_holds_each_boat_and_the_lake(planned) -> None:
    doc = json.loads((planned / "paths.geojson").read_text())
    assert doc["type"] == "FeatureCollection"
    lines = [f for f in doc["features"] if f["geometry"]["type"] == "LineString"]
    lakes = [f for f in doc["features"] if f["geometry"]["type"] == "Polygon"]
    assert len(lines) == 3 and len(lakes) == 1
    for line in lines:
        k = line["properties"]["boat"]
        points = load_waypoints(planned / f"boat-{k}.waypoints")
        np.testing.assert_allclose(line["geometry"]["coordinates"], [[p.y, p.x] for p in points], atol=1e-7)
        assert line["properties"]["legs"] == len(points) - 1 and line["properties"]["length_m"] > 0
    assert (planned / "plan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_straight_runs_merge_into_single_legs() -> None:
    cells = np.array([[5, 5], [5, 6], [5, 7], [5, 8], [4, 9], [3, 10], [3, 11], [4, 11], [5, 11]])
    np.testing.assert_array_equal(merge_runs(cells), [[5, 5], [5, 8], [3, 10], [3, 11], [5, 11]])
    np.testing.assert_array_equal(merge_runs(cells[:2]), cells[:2])


def disc_lake(water: list[tuple[int, int]], cell: float = 100.0) -> tuple[GeoReference, np.ndarray]:
    """A lake made of discs of 0.6 cells round the given cells' centres: an orthogonal step between two of
    them stays in the water, a diagonal one crosses the corner between them only where a third disc is."""
    origin = (440_000.0, 7_200_000.0)
    nav = np.zeros((6, 6), dtype=np.uint8)
    discs = []
    for r, c in water:
        nav[r, c] = 1
        discs.append(shapely.Point(origin[0] + (c + 0.5) * cell, origin[1] - (r + 0.5) * cell).buffer(0.6 * cell))
    to_lonlat = pyproj.Transformer.from_crs("EPSG:32721", "EPSG:4326", always_xy=True)
    lake = shapely.transform(shapely.union_all(discs), lambda p: np.column_stack(to_lonlat.transform(*p.T)))
    return GeoReference("EPSG:32721", origin, cell, shapely.geometry.mapping(lake)), nav


def test_a_leg_cutting_a_land_corner_becomes_a_dog_leg() -> None:
    ref, nav = disc_lake([(1, 1), (2, 1), (2, 2), (2, 3)])
    plan = plan_boat(ref, nav, [[1, 1], [2, 2], [2, 3]], boat=1)
    assert plan.repaired == 1
    np.testing.assert_array_equal(plan.cells, [[1, 1], [2, 1], [2, 3]])  # via (2, 1), then one run east
    # positive control: with both side cells land no dog-leg exists, and the step is refused
    ref, nav = disc_lake([(1, 1), (2, 2), (2, 3)])
    with pytest.raises(ValueError, match="leaves the water"):
        plan_boat(ref, nav, [[1, 1], [2, 2], [2, 3]], boat=1)
    ref, nav = disc_lake([(1, 1), (2, 1), (2, 2)])
    assert plan_boat(ref, nav, [[1, 1], [2, 1], [2, 2]], boat=1).repaired == 0  # orthogonal steps: nothing to do


def test_a_straight_step_across_a_spit_of_land_takes_the_shortest_detour_through_the_water() -> None:
    """Two cells the grid sees as neighbours, both centres on the water, with a thin spit of land between them
    that reaches a little past their row: the step is flown round it through the row below (three steps, the
    diagonal shortcuts crossing the spit too); without the spit (the positive control) it is flown as it is."""
    water = [(2, 1), (2, 2), (3, 1), (3, 2)]
    ref, nav = disc_lake(water)
    assert plan_boat(ref, nav, [[2, 1], [2, 2]], boat=1).repaired == 0
    cell, (x0, y0) = ref.cell_size, ref.origin
    spit = shapely.box(x0 + 1.95 * cell, y0 - 3.1 * cell, x0 + 2.05 * cell, y0 - 1.0 * cell)  # col 1.5, rows to 2.6
    to_lonlat = pyproj.Transformer.from_crs(ref.crs, "EPSG:4326", always_xy=True)
    spit_lonlat = shapely.transform(spit, lambda p: np.column_stack(to_lonlat.transform(*p.T)))
    lake = shapely.geometry.shape(ref.polygon).difference(spit_lonlat)
    cut = GeoReference(ref.crs, ref.origin, ref.cell_size, shapely.geometry.mapping(lake))
    plan = plan_boat(cut, nav, [[2, 1], [2, 2]], boat=1)
    assert plan.repaired == 1
    np.testing.assert_array_equal(plan.cells, [[2, 1], [3, 1], [3, 2], [2, 2]])
    xy = np.column_stack(pyproj.Transformer.from_crs("EPSG:4326", ref.crs, always_xy=True).transform(
        *plan.lonlat.T))
    assert shapely.geometry.shape(cut.polygon).is_valid
    assert shapely.transform(lake, lambda p: np.column_stack(
        pyproj.Transformer.from_crs("EPSG:4326", ref.crs, always_xy=True).transform(*p.T))).buffer(1e-3).covers(
        shapely.LineString(xy))


def test_start_snapping(lake) -> None:
    from common.lake.geo import load_georeference

    ref, nav = load_georeference(lake), load_map(lake)
    assert snap_start(ref, nav, *STARTS[0])[1] is None  # on the water: its cell, no warning
    row = 13
    west = int(np.flatnonzero(nav[row])[0])  # the westmost water cell of a row, land to its west
    lon, lat = ref.cells_to_lonlat([row, west - 0.7])[0]  # 56 m onto the land
    cell, warning = snap_start(ref, nav, lat, lon)
    assert cell == (row, west) and "on land" in warning and "56 m" in warning
    lon, lat = ref.cells_to_lonlat([row, west - 5.0])[0]  # 5 cells onto the land
    gap = np.hypot(*(np.argwhere(nav == 1) - [row, west - 5.0]).T).min() * CELL  # the nearest water, any row
    assert gap > 3 * CELL
    with pytest.raises(ValueError, match=rf"on land, {gap:.0f} m from the nearest water"):
        snap_start(ref, nav, lat, lon)


def test_plan_refuses_bad_starts_and_maps_without_a_georeference(lake, tmp_path) -> None:
    from common.lake.geo import load_georeference

    ref, nav = load_georeference(lake), load_map(lake)
    west = int(np.flatnonzero(nav[13])[0])
    lon, lat = ref.cells_to_lonlat([13, west - 5.0])[0]
    with pytest.raises(ValueError, match="on land"):
        run(plan_args("--map", str(lake), f"--start={lat},{lon}", "--policy", "greedy", "--out", str(tmp_path / "a")))
    with pytest.raises(ValueError, match="same cell"):
        run(plan_args("--map", str(lake), *start_flags([STARTS[0], STARTS[0]]), "--policy", "greedy",
                      "--out", str(tmp_path / "b")))
    with pytest.raises(ValueError, match="map ypacarai_58x38 has no georeference: import one with lakefleet map"):
        run(plan_args("--map", "ypacarai_58x38", *start_flags(STARTS), "--policy", "greedy",
                      "--out", str(tmp_path / "c")))
    with pytest.raises(ValueError, match="LAT,LON"):
        run(plan_args("--map", str(lake), "--start=-25.3", "--policy", "greedy", "--out", str(tmp_path / "d")))
    assert not any(tmp_path.iterdir())  # nothing written by a refused plan
    # positive control: a good start with a short budget plans
    assert run(plan_args("--map", str(lake), *start_flags(STARTS[:1]), "--policy", "greedy", "--budget", "800",
                         "--out", str(tmp_path / "e"))) == 0
    assert json.loads((tmp_path / "e" / "plan.json").read_text())["boats"][0]["length_m"] <= 800


def cells_along(points: list, ref: GeoReference) -> np.ndarray:
    """The cells a boat flies through, every step, from its waypoints (straight 8-direction runs)."""
    corners = np.rint(ref.lonlat_to_cells([[p.y, p.x] for p in points])).astype(int)
    out = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        step = np.sign(b - a)
        for _ in range(int(np.abs(b - a).max())):
            out.append(out[-1] + step)
    return np.asarray(out)


def test_replan_from_mid_mission(lake, planned, tmp_path, capsys) -> None:
    from common.lake.geo import load_georeference

    ref = load_georeference(lake)
    record = json.loads((planned / "plan.json").read_text())
    budget = record["budget_m"]
    boats, samples, distance = [], [], []
    for boat in record["boats"]:
        cells = cells_along(load_waypoints(planned / f"boat-{boat['boat']}.waypoints"), ref)
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(cells, axis=0).T) * CELL)])
        half = int(np.searchsorted(along, budget / 2))  # where the boat is at half the budget
        lon, lat = ref.cells_to_lonlat(cells[half].astype(float))[0]
        boats.append({"position": [lat, lon], "active": boat["boat"] != 2})  # boat 2 drops out
        samples.extend([[la, lo] for lo, la in ref.cells_to_lonlat(cells[: half + 1].astype(float))])
        distance.append(float(along[half]))
    log = tmp_path / "log.json"
    log.write_text(json.dumps({"boats": boats, "samples": samples, "distance_m": distance}))
    out = tmp_path / "replan"
    capsys.readouterr()
    assert run(plan_args("--map", str(lake), "--policy", "greedy", "--out", str(out), "--from", str(log))) == 0
    printed = capsys.readouterr().out
    assert "re-plan" in printed and "2 of 3 boats active" in printed and " s" in printed
    again = json.loads((out / "plan.json").read_text())
    left = budget - max(distance[0], distance[2])
    assert math.isclose(again["remaining_m"], left) and [b["boat"] for b in again["boats"]] == [1, 3]
    assert not (out / "boat-2.waypoints").exists()
    distinct = {tuple(np.rint(c).astype(int)) for c in ref.lonlat_to_cells([[lo, la] for la, lo in samples])}
    assert again["prior_samples"] == len(distinct)
    assert again["uncertainty_start"] < record["uncertainty_start"] - 0.05  # the samples so far count
    for k in (1, 3):
        points = load_waypoints(out / f"boat-{k}.waypoints")
        np.testing.assert_allclose([points[0].x, points[0].y], boats[k - 1]["position"], atol=1e-7)  # where it is
        xy = to_metres(np.array([[p.x, p.y] for p in points]))
        assert 0.5 * left < np.hypot(*np.diff(xy, axis=0).T).sum() <= left + 1e-6  # only the budget left
    # refused: nothing left (the positive control is the re-plan above)
    log.write_text(json.dumps({"boats": boats, "samples": samples, "distance_m": [budget] * 3}))
    with pytest.raises(ValueError, match="nothing left"):
        run(plan_args("--map", str(lake), "--policy", "greedy", "--out", str(tmp_path / "x"), "--from", str(log)))
    with pytest.raises(ValueError, match="one or the other"):
        run(plan_args("--map", str(lake), "--policy", "greedy", "--out", str(tmp_path / "y"), "--from", str(log),
                      *start_flags(STARTS[:1])))


# ----------------------------------------------------------------------------------------------------------
# The environment's prior samples (reset option "samples") against an exact posterior written here.


def matern_15(a: np.ndarray, b: np.ndarray, lengthscale: float) -> np.ndarray:
    """Matérn nu = 3/2, unit amplitude: (1 + sqrt(3) d / l) exp(-sqrt(3) d / l)."""
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    s = math.sqrt(3.0) * d / lengthscale
    return (1.0 + s) * np.exp(-s)


def exact_variance(cells: np.ndarray, samples: np.ndarray, lengthscale: float, noise: float) -> np.ndarray:
    k_xd = matern_15(cells, samples, lengthscale)
    k_dd = matern_15(samples, samples, lengthscale) + noise * np.eye(len(samples))
    return 1.0 - np.einsum("ij,ji->i", k_xd, np.linalg.solve(k_dd, k_xd.T))


def test_prior_samples_give_the_exact_gp_posterior_and_the_first_rewards_start_from_them() -> None:
    from common.lake.env import LakeEnv

    env = LakeEnv(n_agents=2, model="gp", reward="coupled", distance_weight=0.0)
    water = env.geometry.water_cells
    prior = np.vstack([water[::41][:20], water[[100]]])  # 21 samples, one cell twice
    start = water[[300, 600]]
    env.reset(seed=1, options={"start": start, "samples": prior})
    visited = [prior.astype(float), env.positions]
    before = env.state.var[0].copy()
    np.testing.assert_allclose(before, exact_variance(water.astype(float), np.vstack(visited), 0.75, 1e-4),
                               atol=1e-7)
    for t in range(4):
        safe = env.safe_headings()
        headings = np.array([int(np.flatnonzero(s)[t % s.sum()]) for s in safe])
        _, reward, *_ = env.step(headings)
        visited.append(env.positions)
        if t == 0:  # coupled, no crowding: the mean reward is the fleet's reduction from the prior map
            drop = before.sum() - env.state.var[0].sum()
            assert math.isclose(reward * 2 * env.normaliser, drop, rel_tol=1e-9)  # reward = drop / (2 norm)
    exact = exact_variance(water.astype(float), np.vstack(visited), 0.75, 1e-4)
    np.testing.assert_allclose(env.state.var[0], exact, atol=1e-7)
    # positive control: without the prior the oracle is far from the env
    env.reset(seed=1, options={"start": start})
    assert np.abs(env.state.var[0] - exact_variance(water.astype(float), np.vstack(visited[1:2] + [prior]), 0.75,
                                                    1e-4)).max() > 0.5
    with pytest.raises(ValueError, match=r"options\['samples'\]: cell .* is on land"):
        env.reset(options={"start": start, "samples": [[0, 0]]})


def test_prior_samples_in_the_legacy_model_and_in_planner_rollouts() -> None:
    from common.lake.env import LakeEnv
    from planners.rollouts import PlanEvaluator

    env = LakeEnv(n_agents=2, model="legacy")
    water = env.geometry.water_cells
    prior = water[::53]
    env.reset(seed=2, options={"start": water[[10, 500]], "samples": prior})
    points = np.vstack([prior.astype(float), env.positions])
    expected = np.ones(len(water))
    for x in points:  # each sample subtracts 0.75 k, clipped at 0
        expected = np.clip(expected - 0.75 * matern_15(water.astype(float), x[None], 0.75)[:, 0], 0.0, 1.0)
    np.testing.assert_allclose(env.state.var[0], expected, atol=1e-9)
    # a planner's rollout copies of a lake that started from prior samples (more GP rows than an episode's)
    env = LakeEnv(n_agents=2, model="gp", distance_budget=6)
    env.reset(seed=3, options={"start": water[[10, 500]], "samples": water[::7]})
    evaluator = PlanEvaluator(env.settings, capacity=3, kernel_cutoff=None)
    plans = np.stack([np.stack([np.flatnonzero(s)[:1].repeat(3) for s in env.safe_headings()])] * 3)
    u = evaluator.uncertainty(env, plans)
    twin = env.clone()
    for t in range(3):
        twin.step(plans[0, :, t])
    assert np.allclose(u, float(np.mean(twin.state.var[0]) * len(water) / twin.state.nav.size))
