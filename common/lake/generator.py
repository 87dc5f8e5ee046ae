"""Procedural lakes: random shapes with lobes, narrow arms and islands, for a policy that must act on any lake.

``generate_lake(seed)`` draws one lake, deterministic in its seed: a grid of 28-64 rows and columns whose
water is

1. a body: a smooth random field (white noise blurred to a few cells' correlation) added to a few elliptic
   lobes around the centre, cut at a level that floods 35-60% of the grid;
2. narrow arms: 0-3 random walks of width 1-2 cells leaving the body, 6-20 cells long (a bay or a river
   mouth, where a boat must go in and come back out);
3. islands: 0-4 land disks of radius 1-3 cells well inside the water;
4. a land border on every side, and only the largest 8-connected water region kept (what ``validate_map``
   asks of every map).

A draw that ends with fewer than ``MIN_WATER`` water cells is drawn again from the next sub-seed, so every
seed gives a lake. The map spec ``generated:SEED`` names one (``common.lake.maps.load_map``), so every command
that takes ``--map`` takes a generated lake too.

The held-out lakes (``HELDOUT``, ``common/lake/maps/heldout/``) are grids this generator wrote once from the
seeds ``HELDOUT_SEEDS``, kept as files so that a later change to the generator cannot move the test set;
training draws its seeds below ``HELDOUT_SEEDS[0]``, so no training lake is a held-out one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage

MIN_WATER = 200
SIZE_RANGE = (28, 64)
HELDOUT_DIR = Path(__file__).parent / "maps" / "heldout"
HELDOUT_SEEDS = tuple(range(1_000_000, 1_000_008))
PREFIX = "generated:"


def _one_draw(rng: np.random.Generator) -> np.ndarray:
    height, width = (int(x) for x in rng.integers(SIZE_RANGE[0], SIZE_RANGE[1] + 1, size=2))
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    noise = ndimage.gaussian_filter(rng.standard_normal((height, width)), sigma=rng.uniform(2.0, 4.0))
    field = noise / (noise.std() + 1e-12) * 0.6
    for _ in range(int(rng.integers(1, 5))):  # elliptic lobes around the centre
        cr = height * rng.uniform(0.3, 0.7)
        cc = width * rng.uniform(0.3, 0.7)
        ar = height * rng.uniform(0.15, 0.4)
        ac = width * rng.uniform(0.15, 0.4)
        field += np.exp(-(((rows - cr) / ar) ** 2 + ((cols - cc) / ac) ** 2))
    level = np.quantile(field, 1.0 - rng.uniform(0.35, 0.6))
    water = field > level
    water = _arms(water, rng)
    water = _islands(water, rng)
    water[0, :] = water[-1, :] = water[:, 0] = water[:, -1] = False
    labels, n = ndimage.label(water, structure=np.ones((3, 3), dtype=int))
    if n > 1:
        sizes = ndimage.sum(water, labels, index=np.arange(1, n + 1))
        water = labels == (1 + int(np.argmax(sizes)))
    return water.astype(np.uint8)


def _arms(water: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Narrow arms: random walks with momentum from a shore cell outward, 1-2 cells wide."""
    height, width = water.shape
    out = water.copy()
    shore = np.argwhere(water & ~ndimage.binary_erosion(water))
    if len(shore) == 0:
        return out
    centre = np.argwhere(water).mean(axis=0)
    for _ in range(int(rng.integers(0, 4))):
        r, c = (float(x) for x in shore[rng.integers(len(shore))])
        heading = np.arctan2(r - centre[0], c - centre[1]) + rng.normal(0.0, 0.3)
        wide = rng.random() < 0.4
        for _ in range(int(rng.integers(6, 21))):
            heading += rng.normal(0.0, 0.35)
            r, c = r + np.sin(heading), c + np.cos(heading)
            ri, ci = int(round(r)), int(round(c))
            if not (1 <= ri < height - 1 and 1 <= ci < width - 1):
                break
            out[ri, ci] = True
            if wide:
                out[min(ri + 1, height - 2), ci] = True
    return out


def _islands(water: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Land disks of radius 1-3 whose centres lie at least radius + 2 cells inside the water."""
    out = water.copy()
    depth = ndimage.distance_transform_edt(water)
    rows, cols = np.mgrid[0:water.shape[0], 0:water.shape[1]]
    for _ in range(int(rng.integers(0, 5))):
        radius = float(rng.uniform(1.0, 3.0))
        deep = np.argwhere(depth >= radius + 2.0)
        if len(deep) == 0:
            break
        r, c = deep[rng.integers(len(deep))]
        out[(rows - r) ** 2 + (cols - c) ** 2 <= radius**2] = False
    return out


def generate_lake(seed: int) -> np.ndarray:
    """The lake of ``seed`` (an integer >= 0): ``(H, W) uint8``, 1 = water, one 8-connected region, land border,
    at least ``MIN_WATER`` water cells."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: a generated lake's seed must be an integer >= 0 (got {seed!r})")
    for attempt in range(100):
        water = _one_draw(np.random.default_rng([int(seed), attempt]))
        if int(water.sum()) >= MIN_WATER:
            return water
    raise RuntimeError(f"generated lake {seed}: no draw reached {MIN_WATER} water cells")  # pragma: no cover


def parse_generated(spec: str) -> int | None:
    """The seed of a ``generated:SEED`` map spec, None for any other spec; a bad seed raises ``ValueError``."""
    if not spec.startswith(PREFIX):
        return None
    text = spec[len(PREFIX):]
    if not text.isdigit():
        raise ValueError(f"map: {spec!r}: a generated lake is named generated:SEED with SEED an integer >= 0")
    return int(text)


def heldout_maps() -> list[Path]:
    """The held-out lakes' files, in order."""
    return sorted(HELDOUT_DIR.glob("lake-*.csv"))


def write_heldout(directory: Path = HELDOUT_DIR) -> list[Path]:
    """(Re)write the held-out lakes from ``HELDOUT_SEEDS`` (how the shipped files were made)."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, seed in enumerate(HELDOUT_SEEDS):
        path = directory / f"lake-{k:02d}.csv"
        np.savetxt(path, generate_lake(seed), fmt="%d", delimiter=",")
        paths.append(path)
    return paths
