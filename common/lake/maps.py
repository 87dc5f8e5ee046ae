"""Navigation maps: binary occupancy grids, ``map[row, col] == 1`` for water.

The three Ypacaraí grids ship inside the package (``common/lake/maps/``, copied byte for byte; see
``common/lake/maps/SOURCE.md`` for where they come from). A map is named by one of the keys of ``BUILTIN_MAPS``
or given as a path to a ``.csv`` (comma separated), whitespace-separated ``.txt`` or ``.npy`` file of 0/1.

A map is refused (``ValueError`` naming the problem) when it is not 2-D, not binary, has no water, or when
its water cells are not one 8-connected region (a boat could never reach the other part).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy import ndimage

MAP_DIR = Path(__file__).parent / "maps"

BUILTIN_MAPS: dict[str, str] = {
    "ypacarai_58x38": "ypacarai_map_58x38.csv",
    "ypacarai_75x60": "ypacarai_map_75x60.txt",
    "ypacarai_150x121": "ypacarai_map_150x121.txt",
}
DEFAULT_MAP = "ypacarai_58x38"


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
def _load_cached(resolved: str) -> np.ndarray:
    path = Path(resolved)
    grid = validate_map(_read_grid(path), name=str(path))
    grid.setflags(write=False)
    return grid


def load_map(map_spec: str | Path | np.ndarray = DEFAULT_MAP) -> np.ndarray:
    """Return the navigation map ``(H, W) uint8`` (read-only) for a built-in name, a file path or an array."""
    if isinstance(map_spec, np.ndarray):
        grid = validate_map(map_spec, name="map")
        grid.setflags(write=False)
        return grid
    spec = str(map_spec)
    if spec in BUILTIN_MAPS:
        return _load_cached(str(MAP_DIR / BUILTIN_MAPS[spec]))
    path = Path(spec).expanduser()
    if not path.is_file():
        raise ValueError(
            f"map: {spec!r} is neither a built-in map ({', '.join(BUILTIN_MAPS)}) nor an existing file"
        )
    return _load_cached(str(path.resolve()))
