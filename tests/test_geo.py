"""Maps from the world (``common.lake.geo``, ``lakefleet map import``): the centre rule against a ray-casting
oracle written here, islands as land, the cell <-> lon/lat round trip, the map folder through ``load_map``,
and every refusal beside a positive control."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pyproj
import pytest

from common.lake.geo import (
    GeoReference,
    import_geojson,
    load_georeference,
    utm_crs,
    write_map_folder,
)
from common.lake.maps import load_map, validate_map

FIXTURE = Path(__file__).parent / "data" / "lake_test.geojson"
CELL = 80.0


def fixture_rings() -> tuple[list[list[float]], list[list[float]]]:
    """The fixture lake's outer ring and its island, lon/lat, as the file has them."""
    geometry = json.loads(FIXTURE.read_text())["features"][0]["geometry"]
    assert geometry["type"] == "Polygon" and len(geometry["coordinates"]) == 2
    return geometry["coordinates"][0], geometry["coordinates"][1]


def ray_cast(x: np.ndarray, y: np.ndarray, ring: np.ndarray) -> np.ndarray:
    """Even-odd rule: is each point strictly left of an odd number of the ring's edges' crossings."""
    inside = np.zeros(x.shape, dtype=bool)
    xs, ys = ring[:, 0], ring[:, 1]
    for k in range(len(ring) - 1):
        x0, y0, x1, y1 = xs[k], ys[k], xs[k + 1], ys[k + 1]
        straddles = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            crossing = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= straddles & (x < crossing)
    return inside


@pytest.fixture(scope="module")
def imported():
    return import_geojson(FIXTURE, CELL)


def test_utm_zone_comes_from_longitude_and_hemisphere_from_latitude() -> None:
    assert utm_crs(-57.6, -25.3) == "EPSG:32721"  # Paraguay: zone 21 south
    assert utm_crs(10.0, 50.0) == "EPSG:32632"  # Germany: zone 32 north
    assert utm_crs(-0.1, 51.5) == "EPSG:32630"
    assert utm_crs(180.0, 0.0) == "EPSG:32660"  # the antimeridian stays in zone 60


def test_centre_rule_matches_an_independent_point_in_polygon_oracle(imported) -> None:
    grid, ref, notes = imported
    outer, island = fixture_rings()
    assert ref.crs == "EPSG:32721" and ref.cell_size == CELL
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32721", always_xy=True)
    outer_m = np.column_stack(to_utm.transform(*np.asarray(outer).T))
    island_m = np.column_stack(to_utm.transform(*np.asarray(island).T))
    height, width = grid.shape
    rows, cols = np.mgrid[0:height, 0:width]
    x = ref.origin[0] + (cols + 0.5) * CELL  # the documented geometry, written out here
    y = ref.origin[1] - (rows + 0.5) * CELL
    oracle = ray_cast(x, y, outer_m) & ~ray_cast(x, y, island_m)
    np.testing.assert_array_equal(grid, oracle.astype(np.uint8))
    assert 25 <= height <= 40 and 35 <= width <= 55, grid.shape  # a small lake for the tests
    assert not grid[0].any() and not grid[-1].any() and not grid[:, 0].any() and not grid[:, -1].any()
    # the centre rule is unbiased: the water cells' area is the polygon's within a few percent
    def area(ring: np.ndarray) -> float:
        return 0.5 * abs(float(np.dot(ring[:-1, 0], ring[1:, 1]) - np.dot(ring[1:, 0], ring[:-1, 1])))

    lake_area = area(outer_m) - area(island_m)
    assert abs(grid.sum() * CELL**2 - lake_area) / lake_area < 0.03
    # positive control: the oracle tells the rules apart (centres shifted by half a cell give another grid)
    shifted = ray_cast(x + CELL / 2, y - CELL / 2, outer_m) & ~ray_cast(x + CELL / 2, y - CELL / 2, island_m)
    assert (shifted != oracle).sum() > 20
    assert any("island" in note for note in notes)


def test_the_island_is_land_and_the_arm_is_water(imported) -> None:
    grid, ref, _ = imported
    outer, island = fixture_rings()
    island_centre = np.asarray(island[:-1]).mean(axis=0)
    r, c = np.rint(ref.lonlat_to_cells(island_centre)[0]).astype(int)
    assert grid[r, c] == 0 and grid[r - 5 : r + 6, c - 8 : c + 9].sum() > 60  # land amid water
    arm_tip = np.asarray(outer[14])  # a vertex near the end of the north-east arm
    r, c = np.rint(ref.lonlat_to_cells(arm_tip)[0]).astype(int)
    assert grid[r - 1 : r + 2, c - 1 : c + 2].any()


def test_cells_lonlat_round_trip(imported) -> None:
    _, ref, _ = imported
    rng = np.random.default_rng(0)
    cells = rng.uniform([0, 0], [30, 45], size=(50, 2))
    back = ref.lonlat_to_cells(ref.cells_to_lonlat(cells))
    np.testing.assert_allclose(back, cells, atol=1e-6)
    # a cell centre, by an independent inverse projection of the documented geometry
    inverse = pyproj.Transformer.from_crs("EPSG:32721", "EPSG:4326", always_xy=True)
    lon, lat = inverse.transform(ref.origin[0] + 7.5 * CELL, ref.origin[1] - 3.5 * CELL)
    np.testing.assert_allclose(ref.cells_to_lonlat([3, 7])[0], [lon, lat], atol=1e-9)


def test_map_folder_loads_through_load_map(imported, tmp_path) -> None:
    grid, ref, notes = imported
    folder = write_map_folder(tmp_path / "lake", grid, ref, notes, source="lake_test.geojson")
    assert sorted(p.name for p in folder.iterdir()) == ["grid.csv", "map.json"]
    record = json.loads((folder / "map.json").read_text())
    assert record["format"] == "lakefleet-map/1" and record["grid"] == "grid.csv"
    assert record["source"] == "lake_test.geojson" and record["notes"] == notes
    for spec in (folder, str(folder), folder / "map.json"):
        np.testing.assert_array_equal(load_map(spec), grid)
    assert load_georeference(folder) == ref
    assert load_georeference(str(folder / "map.json")) == ref
    # the built-in names and plain files load as before, without a georeference
    assert load_map("ypacarai_58x38").shape == (58, 38) and load_georeference("ypacarai_58x38") is None
    plain = tmp_path / "plain.csv"
    np.savetxt(plain, grid, fmt="%d", delimiter=",")
    np.testing.assert_array_equal(load_map(plain), grid)
    assert load_georeference(plain) is None
    # an environment plays on it
    from common.lake.env import LakeEnv

    env = LakeEnv(map=str(folder), n_agents=2)
    env.reset(seed=0)
    assert env.uncertainty.shape == grid.shape


def test_write_map_folder_refuses_a_non_empty_folder_and_writes_nothing_on_failure(imported, tmp_path,
                                                                                     monkeypatch) -> None:
    grid, ref, notes = imported
    out = tmp_path / "lake"
    write_map_folder(out, grid, ref, notes)
    with pytest.raises(ValueError, match="exists and is not empty"):
        write_map_folder(out, grid, ref, notes)
    other = grid.copy()
    other[1:3, :] = 0
    other = validate_map(other)
    write_map_folder(out, other, ref, ["again"], overwrite=True)  # positive control: replaced whole
    np.testing.assert_array_equal(load_map(out), other)
    fresh = tmp_path / "deep" / "er" / "lake"

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savetxt", broken)
    with pytest.raises(OSError, match="disk full"):
        write_map_folder(fresh, grid, ref, notes)
    assert not (tmp_path / "deep").exists()
    with pytest.raises(OSError):
        write_map_folder(out, grid, ref, notes, overwrite=True)
    np.testing.assert_array_equal(load_map(out), other)  # the old folder is still whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lake"]  # no staging folder left behind


def write(tmp_path: Path, name: str, doc) -> Path:
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def square(lon: float, lat: float, side: float) -> list[list[float]]:
    return [[lon, lat], [lon + side, lat], [lon + side, lat + side], [lon, lat + side], [lon, lat]]


def test_refuses_a_file_that_is_not_json(tmp_path) -> None:
    with pytest.raises(ValueError, match="not JSON"):
        import_geojson(write(tmp_path, "bad.geojson", '{"type": "Polygon", '), CELL)
    grid, _, _ = import_geojson(FIXTURE, CELL)  # positive control
    assert grid.sum() > 500


def test_refuses_geometries_that_are_not_polygons(tmp_path) -> None:
    line = {"type": "LineString", "coordinates": [[-57.6, -25.3], [-57.59, -25.29]]}
    with pytest.raises(ValueError, match="LineString, not a Polygon"):
        import_geojson(write(tmp_path, "line.geojson", line), CELL)
    point = {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [-57.6, -25.3]}}
    with pytest.raises(ValueError, match="Point, not a Polygon"):
        import_geojson(write(tmp_path, "point.geojson", point), CELL)
    lines = {"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": line}]}
    with pytest.raises(ValueError, match="holds no Polygon"):
        import_geojson(write(tmp_path, "lines.geojson", lines), CELL)
    # positive control: a polygon feature beside the line imports, with a note about what was skipped
    polygon = {"type": "Feature", "properties": {}, "geometry": {"type": "Polygon",
                                                                "coordinates": [square(-57.6, -25.3, 0.01)]}}
    mixed = {"type": "FeatureCollection", "features": [lines["features"][0], polygon]}
    grid, _, notes = import_geojson(write(tmp_path, "mixed.geojson", mixed), CELL)
    assert grid.sum() > 100 and any("ignored 1" in note for note in notes)


def test_refuses_projected_coordinates(tmp_path) -> None:
    ring = np.asarray(square(-57.6, -25.3, 0.01))
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:32721", always_xy=True)
    metres = np.column_stack(to_utm.transform(*ring.T)).tolist()
    with pytest.raises(ValueError, match="not longitude/latitude"):
        import_geojson(write(tmp_path, "utm.geojson", {"type": "Polygon", "coordinates": [metres]}), CELL)
    grid, ref, _ = import_geojson(write(tmp_path, "ll.geojson", {"type": "Polygon", "coordinates": [ring.tolist()]}),
                                  CELL)  # positive control: the same square in lon/lat
    assert ref.crs == "EPSG:32721" and grid.sum() > 100


def test_refuses_cell_sizes_that_give_no_usable_grid(tmp_path) -> None:
    for bad in (0, -5.0, float("nan"), "80"):
        with pytest.raises(ValueError, match="cell_size"):
            import_geojson(FIXTURE, bad)
    with pytest.raises(ValueError, match="more than"):
        import_geojson(FIXTURE, 1.0)
    grid, _, _ = import_geojson(FIXTURE, 400.0)  # positive control: coarse but some water
    assert 0 < grid.sum() < 100
    # a ring of water round a wide island: one cell as large as the lake has its centre on the island
    ring = {"type": "Polygon", "coordinates": [square(-57.6, -25.3, 0.02), square(-57.597, -25.297, 0.014)[::-1]]}
    path = write(tmp_path, "ring.geojson", ring)
    with pytest.raises(ValueError, match="too large"):
        import_geojson(path, 5000.0)
    assert import_geojson(path, CELL)[0].sum() > 100  # positive control


def test_a_lake_in_several_regions_keeps_the_largest_with_a_note(tmp_path) -> None:
    big, small = square(-57.60, -25.30, 0.012), square(-57.57, -25.30, 0.004)
    doc = {"type": "MultiPolygon", "coordinates": [[big], [small]]}
    grid, ref, notes = import_geojson(write(tmp_path, "two.geojson", doc), CELL)
    validate_map(grid)  # one 8-connected region
    note = next(n for n in notes if "separate" in n)
    dropped = int(note.split("dropped ")[1].split()[0])
    assert "2 separate" in note and 10 < dropped < 40  # the small square's ~5 x 5 cells
    assert ref.polygon["type"] == "Polygon"  # the dropped part is not in the fence either
    # positive control: the big square alone gives the same grid without any note of the kind
    alone, _, alone_notes = import_geojson(write(tmp_path, "one.geojson", {"type": "Polygon", "coordinates": [big]}),
                                           CELL)
    assert abs(int(alone.sum()) - int(grid.sum())) < 0.15 * alone.sum()  # the grid's alignment differs a little
    assert not any("separate" in n for n in alone_notes)


def test_refuses_an_invalid_polygon_and_a_bad_map_json(tmp_path, imported) -> None:
    bowtie = [[-57.6, -25.3], [-57.59, -25.29], [-57.59, -25.3], [-57.6, -25.29], [-57.6, -25.3]]
    with pytest.raises(ValueError, match="not valid"):
        import_geojson(write(tmp_path, "bowtie.geojson", {"type": "Polygon", "coordinates": [bowtie]}), CELL)
    grid, ref, notes = imported
    folder = write_map_folder(tmp_path / "lake", grid, ref, notes)
    record = json.loads((folder / "map.json").read_text())
    (folder / "map.json").write_text(json.dumps({**record, "format": "lakefleet-map/9"}))
    with pytest.raises(ValueError, match="format"):
        load_map(folder)
    (folder / "map.json").write_text(json.dumps({**record, "grid": "../grid.csv"}))
    with pytest.raises(ValueError, match="grid"):
        load_map(folder)
    (folder / "map.json").write_text(json.dumps({**record, "cell_size": -1}))
    np.testing.assert_array_equal(load_map(folder), grid)  # the grid loads; the georeference is refused
    with pytest.raises(ValueError, match="cell_size"):
        load_georeference(folder)
    with pytest.raises(ValueError, match="crs"):
        GeoReference("EPSG:4326", (0.0, 0.0), 10.0, ref.polygon)  # degrees, not metres


def test_map_import_command_writes_the_folder_and_prints_a_summary(tmp_path, capsys) -> None:
    from deploy.map_command import add_import_arguments, run_import

    parser = argparse.ArgumentParser()
    add_import_arguments(parser)
    out = tmp_path / "lake"
    args = parser.parse_args([str(FIXTURE), "--cell-size", "80", "--out", str(out)])
    assert run_import(args) == 0
    text = capsys.readouterr().out
    assert "water cells" in text and "EPSG:32721" in text and "island" in text and text.count("\n") == 1
    assert load_map(out).sum() == import_geojson(FIXTURE, CELL)[0].sum()
    with pytest.raises(ValueError, match="not empty"):
        run_import(args)
    assert run_import(parser.parse_args([str(FIXTURE), "--cell-size", "100", "--out", str(out), "--force"])) == 0
    assert math.isclose(load_georeference(out).cell_size, 100.0)
