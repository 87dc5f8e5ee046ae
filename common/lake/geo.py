"""Maps from the world: a lake's GeoJSON outline rasterised onto the grid the environment plays on, and the
georeference that takes the grid's cells back to longitude and latitude.

Geometry. A georeferenced grid lives in a local UTM zone (metres). Cell ``(r, c)`` is the square whose centre
is at ``x = origin_x + (c + 0.5) * cell_size`` (easting) and ``y = origin_y - (r + 0.5) * cell_size``
(northing): ``origin`` is the grid's top-left *corner*, rows go south, columns east. Fractional cells
``(row, col)`` are the same affine map, so an integer ``(r, c)`` is a cell's centre and rounding a fractional
cell gives the cell whose square holds the point. That matches the environment, where a start cell
``[r, c]`` is the point ``(r, c)``.

The UTM zone is chosen from the lake polygon's centroid: zone ``floor((lon + 180) / 6) + 1`` from its
longitude (the standard 6-degree zones; the Norway and Svalbard exceptions are ignored, a neighbouring zone
is as good for a lake), WGS 84 / UTM north (``EPSG:326zz``) when its latitude is >= 0, south
(``EPSG:327zz``) otherwise. Over a lake a few kilometres across, that projection's scale error (under 0.1%)
is far below a cell.

The map folder that ``lakefleet map import`` writes and ``--map`` takes: ``NAME/map.json`` (``format``
``lakefleet-map/1``, ``grid`` the grid's file name, ``shape``, ``water_cells``, ``crs``, ``origin``,
``cell_size``, ``polygon`` the lake's GeoJSON geometry in lon/lat with islands as holes, ``source`` the
input's file name, ``notes``) and ``NAME/grid.csv`` (0/1, comma separated). ``common.lake.maps.load_map``
reads its grid, ``load_georeference`` its georeference.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import pyproj
import shapely
from scipy import ndimage
from shapely.geometry import mapping, shape

from common.lake.maps import BUILTIN_MAPS, MAP_DIR, MAP_FILE, MAP_FORMAT, map_folder_file, read_map_record, validate_map

GRID_FILE = "grid.csv"
MAX_CELLS = 2_000_000  # a grid larger than this is a cell size typed in the wrong unit, not a lake to plan on
POLYGON_TYPES = ("Polygon", "MultiPolygon")


def utm_crs(lon: float, lat: float) -> str:
    """The WGS 84 / UTM zone of a point, as ``"EPSG:326zz"`` (north) or ``"EPSG:327zz"`` (south)."""
    zone = min(max(int(math.floor((lon + 180.0) / 6.0)) + 1, 1), 60)
    return f"EPSG:{(32600 if lat >= 0 else 32700) + zone}"


def _points(values: Any, field: str) -> np.ndarray:
    """``values`` as ``(N, 2)`` float64 (a single pair is one point), refusing anything else."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{field}: expected pairs of numbers, got {values!r:.80}") from None
    if array.ndim == 1 and array.shape[0] == 2:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{field}: expected pairs of numbers (N, 2), got shape {array.shape}")
    return array


def _check_lonlat(points: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(points).all(axis=1) | (np.abs(points[:, 0]) > 180.0) | (np.abs(points[:, 1]) > 90.0)
    if bad.any():
        x, y = points[bad][0]
        raise ValueError(f"{what}: coordinates are not longitude/latitude degrees (found ({x:.6g}, {y:.6g})); "
                         "GeoJSON is WGS 84 lon/lat (RFC 7946): reproject the file to EPSG:4326 first")


@dataclasses.dataclass(frozen=True)
class GeoReference:
    """Where a grid lies on the Earth: ``crs`` the projected CRS of its metres (``"EPSG:32721"``, see the module
    docstring for the zone), ``origin`` the (easting, northing) of the grid's top-left corner in metres,
    ``cell_size`` a cell's side in metres, ``polygon`` the lake's GeoJSON geometry (``Polygon`` or
    ``MultiPolygon``, lon/lat, holes are islands): what the flight plans check their legs against."""

    crs: str
    origin: tuple[float, float]
    cell_size: float
    polygon: dict[str, Any]

    def __post_init__(self) -> None:
        try:
            crs = pyproj.CRS.from_user_input(self.crs)
        except (pyproj.exceptions.CRSError, TypeError) as err:
            raise ValueError(f"crs: {self.crs!r} is not a coordinate reference system ({err})") from None
        if not crs.is_projected or crs.axis_info[0].unit_name not in ("metre", "meter"):
            raise ValueError(f"crs: {self.crs!r} is not a projected CRS in metres (a UTM zone, e.g. EPSG:32721)")
        origin = _points(self.origin, "origin")
        if origin.shape[0] != 1 or not np.isfinite(origin).all():
            raise ValueError(f"origin: expected [easting, northing] in metres, got {self.origin!r}")
        size = self.cell_size
        if not isinstance(size, int | float) or isinstance(size, bool) or not math.isfinite(size) or size <= 0:
            raise ValueError(f"cell_size: must be a number of metres > 0, got {size!r}")
        if not isinstance(self.polygon, dict) or self.polygon.get("type") not in POLYGON_TYPES:
            found = self.polygon.get("type") if isinstance(self.polygon, dict) else type(self.polygon).__name__
            raise ValueError(f"polygon: expected a GeoJSON Polygon or MultiPolygon, got {found!r}")
        try:
            lake = shape(self.polygon)
        except Exception as err:  # noqa: BLE001 - shapely raises several kinds for malformed coordinates
            raise ValueError(f"polygon: malformed coordinates ({err})") from None
        _check_lonlat(shapely.get_coordinates(lake), "polygon")
        object.__setattr__(self, "origin", (float(origin[0, 0]), float(origin[0, 1])))
        object.__setattr__(self, "cell_size", float(size))

    # -- conversions -------------------------------------------------------------------------------------
    @cached_property
    def _forward(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs("EPSG:4326", self.crs, always_xy=True)

    @cached_property
    def _inverse(self) -> pyproj.Transformer:
        return pyproj.Transformer.from_crs(self.crs, "EPSG:4326", always_xy=True)

    def lonlat_to_metres(self, lonlat: Any) -> np.ndarray:
        """``(N, 2)`` lon, lat degrees -> ``(N, 2)`` easting, northing metres."""
        points = _points(lonlat, "lonlat")
        _check_lonlat(points, "lonlat")
        x, y = self._forward.transform(points[:, 0], points[:, 1])
        return np.column_stack([x, y])

    def metres_to_lonlat(self, xy: Any) -> np.ndarray:
        """``(N, 2)`` easting, northing metres -> ``(N, 2)`` lon, lat degrees."""
        points = _points(xy, "xy")
        lon, lat = self._inverse.transform(points[:, 0], points[:, 1])
        return np.column_stack([lon, lat])

    def cells_to_metres(self, cells: Any) -> np.ndarray:
        """``(N, 2)`` (row, col), fractional allowed -> ``(N, 2)`` metres; an integer cell is its centre."""
        rc = _points(cells, "cells")
        x = self.origin[0] + (rc[:, 1] + 0.5) * self.cell_size
        y = self.origin[1] - (rc[:, 0] + 0.5) * self.cell_size
        return np.column_stack([x, y])

    def metres_to_cells(self, xy: Any) -> np.ndarray:
        """``(N, 2)`` metres -> ``(N, 2)`` fractional (row, col); ``np.rint`` of it is the cell holding the point."""
        points = _points(xy, "xy")
        col = (points[:, 0] - self.origin[0]) / self.cell_size - 0.5
        row = (self.origin[1] - points[:, 1]) / self.cell_size - 0.5
        return np.column_stack([row, col])

    def cells_to_lonlat(self, cells: Any) -> np.ndarray:
        """``(N, 2)`` (row, col) -> ``(N, 2)`` lon, lat degrees (WGS 84)."""
        return self.metres_to_lonlat(self.cells_to_metres(cells))

    def lonlat_to_cells(self, lonlat: Any) -> np.ndarray:
        """``(N, 2)`` lon, lat degrees -> ``(N, 2)`` fractional (row, col)."""
        return self.metres_to_cells(self.lonlat_to_metres(lonlat))

    @cached_property
    def _water(self) -> shapely.Geometry:
        def project(points: np.ndarray) -> np.ndarray:
            x, y = self._forward.transform(points[:, 0], points[:, 1])
            return np.column_stack([x, y])

        water = shapely.transform(shape(self.polygon), project)
        shapely.prepare(water)
        return water

    def water_shape(self) -> shapely.Geometry:
        """The lake polygon in the grid's metres (prepared for fast predicates; computed once)."""
        return self._water

    # -- serialisation -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"crs": self.crs, "origin": list(self.origin), "cell_size": self.cell_size, "polygon": self.polygon}

    @classmethod
    def from_dict(cls, record: dict[str, Any], name: str = "georeference") -> GeoReference:
        """The georeference in ``record`` (``map.json`` or a ``.geo.json``); ``ValueError`` naming ``name`` and
        the field."""
        if not isinstance(record, dict):
            raise ValueError(f"{name}: expected a JSON object, got {type(record).__name__}")
        missing = [key for key in ("crs", "origin", "cell_size", "polygon") if key not in record]
        if missing:
            raise ValueError(f"{name}: {missing[0]}: missing (a georeference needs crs, origin, cell_size, polygon)")
        try:
            return cls(record["crs"], record["origin"], record["cell_size"], record["polygon"])
        except ValueError as err:
            raise ValueError(f"{name}: {err}") from None


# ----------------------------------------------------------------------------------------------------------
# GeoJSON import.


def _polygon_geometries(doc: Any, where: str) -> tuple[list[dict[str, Any]], list[str]]:
    """The Polygon / MultiPolygon geometries of a GeoJSON object, and notes about what was skipped."""
    if not isinstance(doc, dict) or "type" not in doc:
        raise ValueError(f"{where}: not a GeoJSON object (no \"type\")")
    kind = doc["type"]
    if kind in POLYGON_TYPES:
        return [doc], []
    if kind == "Feature":
        geometry = doc.get("geometry")
        found = geometry.get("type") if isinstance(geometry, dict) else None
        if found not in POLYGON_TYPES:
            raise ValueError(f"{where}: the feature's geometry is a {found}, not a Polygon or MultiPolygon")
        return [geometry], []
    if kind in ("FeatureCollection", "GeometryCollection"):
        members = doc.get("features" if kind == "FeatureCollection" else "geometries")
        if not isinstance(members, list):
            raise ValueError(f"{where}: a {kind} without its list of members")
        geometries = [m.get("geometry") if kind == "FeatureCollection" and isinstance(m, dict) else m for m in members]
        kinds = [g.get("type") if isinstance(g, dict) else None for g in geometries]
        polygons = [g for g, k in zip(geometries, kinds, strict=True) if k in POLYGON_TYPES]
        others = sorted({str(k) for k in kinds if k not in POLYGON_TYPES})
        if not polygons:
            found = ", ".join(others) or "nothing"
            raise ValueError(f"{where}: the {kind} holds no Polygon or MultiPolygon (found {found})")
        notes = []
        if others:
            notes.append(f"ignored {len(geometries) - len(polygons)} member(s) that are not polygons "
                         f"({', '.join(others)})")
        if len(polygons) > 1:
            notes.append(f"the lake is the union of {len(polygons)} polygon features")
        return polygons, notes
    raise ValueError(f"{where}: a GeoJSON {kind}, not a Polygon or MultiPolygon (or a Feature or FeatureCollection "
                     "of them)")


def read_lake_polygon(path: str | Path) -> tuple[shapely.Geometry, list[str]]:
    """The lake of a GeoJSON file as one shapely (Multi)Polygon in lon/lat, and notes. Refused (``ValueError``,
    one line naming the file and the problem): not JSON, no polygon geometry, coordinates outside lon/lat
    ranges (a file already in projected metres), an invalid polygon (self-intersecting, ...), no area."""
    where = str(path)
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{where}: cannot read the file ({err})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{where}: not JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None
    geometries, notes = _polygon_geometries(doc, where)
    shapes = []
    for geometry in geometries:
        try:
            shapes.append(shape(geometry))
        except Exception as err:  # noqa: BLE001 - shapely raises several kinds for malformed coordinates
            raise ValueError(f"{where}: a {geometry.get('type')} with malformed coordinates ({err})") from None
    for lake in shapes:
        _check_lonlat(shapely.get_coordinates(lake), where)
        if not shapely.is_valid(lake):
            raise ValueError(f"{where}: the polygon is not valid ({shapely.is_valid_reason(lake)}); repair it first "
                             "(e.g. QGIS's Fix geometries)")
    lake = shapely.union_all(shapes) if len(shapes) > 1 else shapes[0]
    if lake.is_empty or lake.area == 0.0:
        raise ValueError(f"{where}: the polygon has no area")
    return lake, notes


def _parts(geometry: shapely.Geometry) -> list[shapely.Geometry]:
    return list(geometry.geoms) if geometry.geom_type == "MultiPolygon" else [geometry]


def import_geojson(path: str | Path, cell_size: float) -> tuple[np.ndarray, GeoReference, list[str]]:
    """Rasterise the lake of a GeoJSON file (``read_lake_polygon``) onto cells of ``cell_size`` metres in its
    local UTM zone -> ``(grid (H, W) uint8, GeoReference, notes)``.

    Water rule: a cell is water when its *centre* lies inside the polygon (islands, the holes, are land). A
    centre rule is unbiased about the shore: along a straight shore it keeps the cells more than half in the
    water and drops the others, so on average the lake neither grows nor shrinks, where "any overlap" would
    grow it by half a cell all round and "fully inside" shrink it as much; it is also what rasterisers do by
    default (GDAL's ``gdal_rasterize`` without ``ALL_TOUCHED``). A boat sent to a water cell's centre is
    therefore always inside the lake.

    The grid is the polygon's bounding box (centred on it) plus one land cell on every side (the environment
    expects a land border). When the water falls apart into several 8-connected regions (a narrow strait
    thinner than a cell, separate ponds), the largest is kept and a note says how many cells and regions were
    dropped; ``polygon`` keeps the parts that hold the kept water. Refused (``ValueError``): a ``cell_size``
    that is not a number > 0, one so small that the grid would exceed ``MAX_CELLS``, one so large that no
    cell centre is water, and every refusal of ``read_lake_polygon``.
    """
    if not isinstance(cell_size, int | float) or isinstance(cell_size, bool) or not math.isfinite(cell_size) \
            or cell_size <= 0:
        raise ValueError(f"cell_size: must be a number of metres > 0, got {cell_size!r}")
    cell = float(cell_size)
    lake, notes = read_lake_polygon(path)
    centroid = lake.centroid
    crs = utm_crs(centroid.x, centroid.y)
    forward = pyproj.Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    water_m = shapely.transform(lake, lambda p: np.column_stack(forward.transform(p[:, 0], p[:, 1])))
    min_x, min_y, max_x, max_y = water_m.bounds
    width_m, height_m = max_x - min_x, max_y - min_y
    n_cols, n_rows = max(1, math.ceil(width_m / cell)), max(1, math.ceil(height_m / cell))
    height, width = n_rows + 2, n_cols + 2
    if height * width > MAX_CELLS:
        least = math.sqrt(width_m * height_m / MAX_CELLS)
        raise ValueError(f"cell_size: {cell:g} m makes a {height}x{width} grid of this {width_m / 1000:.2f} x "
                         f"{height_m / 1000:.2f} km lake, more than {MAX_CELLS} cells; use at least {least:.0f} m")
    origin = (min_x - (n_cols * cell - width_m) / 2 - cell, max_y + (n_rows * cell - height_m) / 2 + cell)
    xs = origin[0] + (np.arange(width) + 0.5) * cell
    ys = origin[1] - (np.arange(height) + 0.5) * cell
    cx, cy = np.meshgrid(xs, ys)  # (H, W): row r has northing ys[r], column c easting xs[c]
    shapely.prepare(water_m)
    water = shapely.contains_xy(water_m, cx, cy)
    if not water.any():
        raise ValueError(f"cell_size: {cell:g} m is too large for this {width_m / 1000:.2f} x {height_m / 1000:.2f} km "
                         "lake: no cell centre falls inside it")
    labels, n_regions = ndimage.label(water, structure=np.ones((3, 3), dtype=int))
    if n_regions > 1:
        sizes = np.bincount(labels.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        dropped = int(water.sum() - sizes[keep - 1])
        water = labels == keep
        notes.append(f"the water fell into {n_regions} separate 8-connected regions: kept the largest "
                     f"({int(sizes[keep - 1])} cells), dropped {dropped} cells in {n_regions - 1} other region(s)")
    parts_m, parts = _parts(water_m), _parts(lake)
    kept = [p for p, pm in zip(parts, parts_m, strict=True)
            if shapely.contains_xy(pm, cx[water], cy[water]).any()]
    if len(kept) < len(parts):
        notes.append(f"the lake polygon keeps {len(kept)} of its {len(parts)} parts (those holding the kept water)")
    outline = kept[0] if len(kept) == 1 else shapely.MultiPolygon(kept)
    holes = sum(len(p.interiors) for p in kept)
    if holes:
        notes.append(f"{holes} island(s) (holes in the polygon) are land")
    grid = validate_map(water.astype(np.uint8), name=str(path))
    ref = GeoReference(crs, origin, cell, json.loads(json.dumps(mapping(outline))))
    return grid, ref, notes


# ----------------------------------------------------------------------------------------------------------
# Map folders.


def write_folder_atomically(out: str | Path, write: Callable[[Path], None],
                            replace: bool | Callable[[Path], bool] = False,
                            hint: str = "choose another folder") -> Path:
    """Make folder ``out`` hold what ``write(folder)`` writes, all or nothing: ``write`` fills a temporary
    folder beside ``out``, which is then renamed onto it, so a reader never sees half a folder and a failure
    leaves nothing behind (missing parent folders are made, and removed again on failure). An existing
    non-empty ``out`` is refused (``ValueError``, ending with ``hint``) unless ``replace`` is true (or, a
    function, says so of it)."""
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise ValueError(f"out: {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not (replace(out) if callable(replace) else replace):
        raise ValueError(f"out: {out} exists and is not empty ({hint})")
    made = []
    for parent in reversed(out.absolute().parents):
        if not parent.exists():
            parent.mkdir()
            made.append(parent)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.absolute().parent))
    try:
        staging.chmod(0o755)
        write(staging)
        if out.exists():
            old = out.absolute().parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            try:
                os.rename(staging, out)
            except BaseException:
                os.rename(old, out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        for parent in reversed(made):
            try:
                parent.rmdir()
            except OSError:
                pass
        raise
    return out


def write_map_folder(out: str | Path, grid: np.ndarray, ref: GeoReference, notes: list[str], source: str = "",
                     overwrite: bool = False) -> Path:
    """Write the map folder ``out`` (``map.json`` and ``grid.csv``, see the module docstring) atomically
    (``write_folder_atomically``); an existing non-empty ``out`` is refused unless ``overwrite``."""
    grid = validate_map(grid, name="grid")
    record = {"format": MAP_FORMAT, "grid": GRID_FILE, "shape": list(grid.shape),
              "water_cells": int(grid.sum()), **ref.to_dict(), "source": str(source), "notes": list(notes)}

    def write(folder: Path) -> None:
        np.savetxt(folder / GRID_FILE, grid, fmt="%d", delimiter=",")
        (folder / MAP_FILE).write_text(json.dumps(record, indent=1) + "\n")

    return write_folder_atomically(out, write, overwrite, hint="choose another folder, or replace it with --force")


def builtin_georeference_file(name: str) -> Path:
    """Where the georeference of built-in map ``name`` would be (``common/lake/maps/NAME.geo.json``)."""
    return MAP_DIR / f"{name}.geo.json"


def load_georeference(spec: str | Path | np.ndarray) -> GeoReference | None:
    """The georeference of a map: a map folder's (or its ``map.json``'s), a built-in map's when one ships
    (``builtin_georeference_file``); ``None`` for the other built-in grids, plain grid files and arrays."""
    if isinstance(spec, np.ndarray):
        return None
    text = str(spec)
    if text in BUILTIN_MAPS:
        geo_file = builtin_georeference_file(text)
        if not geo_file.is_file():
            return None
        try:
            record = json.loads(geo_file.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{geo_file}: not JSON ({err.msg} at line {err.lineno})") from None
        return GeoReference.from_dict(record, name=str(geo_file))
    map_json = map_folder_file(text)
    if map_json is None:
        return None
    return GeoReference.from_dict(read_map_record(map_json), name=str(map_json))
