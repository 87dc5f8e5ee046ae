"""Navigation maps: binary occupancy grids, ``map[row, col] == 1`` for water.

The three Ypacaraí grids ship inside the package (``common/lake/maps/``, copied byte for byte; see
``common/lake/maps/SOURCE.md`` for where they come from). A map is named by one of the keys of ``BUILTIN_MAPS``
or given as a path to a ``.csv`` (comma separated), whitespace-separated ``.txt`` or ``.npy`` file of 0/1, or
as a map folder (or the path of its ``map.json``): what ``lakefleet map import`` writes from a GeoJSON lake,
``map.json`` (format ``lakefleet-map/1``: the grid's file name, its georeference, its notes) beside
``grid.csv``. The georeference itself is read by ``common.lake.geo.load_georeference``.

A map is refused (``ValueError`` naming the problem) when it is not 2-D, not binary, has no water, or when
its water cells are not one 8-connected region (a boat could never reach the other part).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

MAP_DIR = Path(__file__).parent / "maps"

BUILTIN_MAPS: dict[str, str] = {
    "ypacarai_58x38": "ypacarai_map_58x38.csv",
    "ypacarai_75x60": "ypacarai_map_75x60.txt",
    "ypacarai_150x121": "ypacarai_map_150x121.txt",
    # lakes the procedural generator drew once and no training saw (common.lake.generator.HELDOUT_SEEDS)
    **{f"heldout-{k}": f"heldout/lake-{k:02d}.csv" for k in range(8)},
}
DEFAULT_MAP = "ypacarai_58x38"
MAP_FORMAT = "lakefleet-map/1"  # the "format" of a map folder's map.json
MAP_FILE = "map.json"


def map_folder_file(path: str | Path) -> Path | None:
    """The ``map.json`` of a map folder named by ``path`` (the folder, or the file itself), else ``None``."""
    path = Path(path).expanduser()
    if path.is_dir() and (path / MAP_FILE).is_file():
        return path / MAP_FILE
    if path.name == MAP_FILE and path.is_file():
        return path
    return None


def read_map_record(map_json: Path) -> dict[str, Any]:
    """The parsed ``map.json`` of a map folder, its format and grid entry checked (``ValueError`` naming the
    file and the field); the georeference fields are ``common.lake.geo``'s to check."""
    try:
        record = json.loads(map_json.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{map_json}: not a readable JSON file ({err})") from None
    if not isinstance(record, dict) or record.get("format") != MAP_FORMAT:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"{map_json}: format: expected {MAP_FORMAT!r}, got {found!r}")
    grid = record.get("grid")
    # the grid is a file inside the folder: a bare name, never a path that leaves it
    if not isinstance(grid, str) or not grid or Path(grid).name != grid or grid in (".", ".."):
        raise ValueError(f"{map_json}: grid: expected the name of a file in the map folder, got {grid!r}")
    if not (map_json.parent / grid).is_file():
        raise ValueError(f"{map_json}: grid: {grid!r} is not a file in {map_json.parent}")
    return record


def _read_grid(path: Path) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    text = path.read_text()
    delimiter = "," if ("," in text.split("\n", 1)[0]) else None
    return np.loadtxt(path, delimiter=delimiter, ndmin=2)


def validate_map(grid: np.ndarray, name: str = "map") -> np.ndarray:
    """Check that ``grid`` is a usable navigation map and return it as ``(H, W) uint8``."""
    grid = np.asarray(grid)
    if grid.ndim != 2 or min(grid.shape) < 1:
        raise ValueError(f"{name}: a map must be a 2-D grid, got shape {grid.shape}")
    if not np.issubdtype(grid.dtype, np.number) and grid.dtype != bool:
        raise ValueError(f"{name}: a map must hold numbers 0/1, got dtype {grid.dtype}")
    values = grid.astype(np.float64)
    if not np.all(np.isfinite(values)) or not np.all((values == 0) | (values == 1)):
        bad = np.unique(values[~((values == 0) | (values == 1))])[:5]
        raise ValueError(f"{name}: a map must be binary (0 = land, 1 = water); found values {bad.tolist()}")
    water = values == 1
    if not water.any():
        raise ValueError(f"{name}: the map has no water cells")
    _, n_regions = ndimage.label(water, structure=np.ones((3, 3), dtype=int))
    if n_regions != 1:
        raise ValueError(
            f"{name}: the water is not one 8-connected region ({n_regions} separate regions); "
            "boats could not reach every part of it"
        )
    return water.astype(np.uint8)


@lru_cache(maxsize=32)
def _load_cached(resolved: str, stamp: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The checked grid of file ``resolved``; ``stamp`` (modification time, size) keys the cache so that a
    file rewritten in place (a map folder imported again) is read again."""
    path = Path(resolved)
    grid = validate_map(_read_grid(path), name=str(path))
    grid.setflags(write=False)
    return grid


def _load_file(path: Path) -> np.ndarray:
    stat = path.stat()
    return _load_cached(str(path.resolve()), (stat.st_mtime_ns, stat.st_size))


def load_map(map_spec: str | Path | np.ndarray = DEFAULT_MAP) -> np.ndarray:
    """Return the navigation map ``(H, W) uint8`` (read-only) for a built-in name, a file path, a map folder
    (or its ``map.json``) or an array."""
    if isinstance(map_spec, np.ndarray):
        grid = validate_map(map_spec, name="map")
        grid.setflags(write=False)
        return grid
    spec = str(map_spec)
    if spec in BUILTIN_MAPS:
        return _load_cached(str(MAP_DIR / BUILTIN_MAPS[spec]))
    if spec.startswith("generated:"):  # a procedural lake, common.lake.generator
        return _generated(spec)
    path = Path(spec).expanduser()
    map_json = map_folder_file(path)
    if map_json is not None:
        record = read_map_record(map_json)
        grid = _load_file(map_json.parent / record["grid"])
        shape = record.get("shape")
        if shape is not None and list(shape) != list(grid.shape):
            raise ValueError(f"{map_json}: shape: says {shape}, but {record['grid']} is {list(grid.shape)}")
        return grid
    if not path.is_file():
        raise ValueError(
            f"map: {spec!r} is neither a built-in map ({', '.join(BUILTIN_MAPS)}), a map folder nor an existing file"
        )
    return _load_file(path)


@lru_cache(maxsize=64)
def _generated(spec: str) -> np.ndarray:
    from common.lake.generator import generate_lake, parse_generated

    grid = validate_map(generate_lake(parse_generated(spec)), name=spec)
    grid.setflags(write=False)
    return grid


# The paper's mission: 4 boats, a budget of 100 cells each on the 827 water cells of the 58x38 grid.
PAPER_BUDGET_CELLS = 100.0
PAPER_WATER_CELLS = 827


def default_budget(nav: np.ndarray) -> float:
    """The distance budget (cells, per boat) of a mission on ``nav`` when none is given: the paper's 100 cells
    scaled with the lake's linear size, ``100 * sqrt(n_water / 827)``, so a boat sweeps the same share of any
    lake as of Ypacaraí's 58x38 grid (100 there, 144 on the 75x60 grid, 283 on the 150x121 one)."""
    n_water = int(np.count_nonzero(nav))
    return PAPER_BUDGET_CELLS * float(np.sqrt(n_water / PAPER_WATER_CELLS))
