"""``lakefleet map import LAKE.geojson --cell-size METRES --out NAME``: a lake's GeoJSON outline as a map folder
that ``--map NAME`` takes (``common.lake.geo``: the water rule, the UTM zone, the folder's format)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_import_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("geojson", metavar="LAKE.geojson",
                        help="the lake: a GeoJSON Polygon or MultiPolygon (or a Feature / FeatureCollection of them) "
                             "in lon/lat, islands as holes")
    parser.add_argument("--cell-size", type=float, required=True, metavar="METRES", help="a grid cell's side")
    parser.add_argument("--out", required=True, metavar="NAME", help="the map folder to write (map.json, grid.csv)")
    parser.add_argument("--force", action="store_true", help="replace NAME when it exists")


def run_import(args: argparse.Namespace) -> int:
    import pyproj

    from common.lake.geo import import_geojson, write_map_folder

    grid, ref, notes = import_geojson(args.geojson, args.cell_size)
    out = write_map_folder(args.out, grid, ref, notes, source=Path(args.geojson).name, overwrite=args.force)
    height, width = grid.shape
    water = int(grid.sum())
    crs_name = pyproj.CRS.from_user_input(ref.crs).name
    area = water * ref.cell_size**2 / 1e6
    told = "; ".join(notes) if notes else "none"
    print(f"lakefleet map import: {args.geojson} -> {out}: a {height} x {width} grid of {ref.cell_size:g} m cells with "
          f"{water} water cells ({area:.2f} km2, {100 * water / grid.size:.0f}% of the grid), in {ref.crs} "
          f"({crs_name}), top-left corner at E {ref.origin[0]:.1f} m, N {ref.origin[1]:.1f} m. Notes: {told}. "
          f"Plan on it with --map {out}.")
    return 0
