"""The observation, full and compact, and the conversion between them.

Full observation of boat ``i``: float32 ``(4, H, W)`` with channels

    0  navigation map          1 = water, 0 = land
    1  uncertainty map         GP posterior variance on water cells, 0 on land
    2  own position            one-hot at boat i's cell
    3  other boats             sum of one-hots of the other boats' cells

Compact observation (what replay stores and the wire carries), for a step of a lake:

    uncertainty  (n_water,) float16   the uncertainty map on the water cells, row-major order of ``water_flat``
    cells        (n_agents, 2) int16  every boat's cell (row, col)
    agent        int                  which boat observes

The navigation map is the same for every step of a run, so it is kept once (``LakeGeometry``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

N_CHANNELS = 4
CH_NAV, CH_UNCERTAINTY, CH_OWN, CH_OTHERS = range(N_CHANNELS)


@dataclass(frozen=True)
class LakeGeometry:
    """The navigation map and the index of its water cells."""

    nav: np.ndarray  # (H, W) uint8, 1 = water
    water_flat: np.ndarray  # (n_water,) int64, flat indices of water cells, increasing
    water_cells: np.ndarray  # (n_water, 2) int64, (row, col) of each water cell

    @classmethod
    def from_map(cls, nav: np.ndarray) -> LakeGeometry:
        nav = np.ascontiguousarray(nav, dtype=np.uint8)
        flat = np.flatnonzero(nav.ravel()).astype(np.int64)
        cells = np.stack(np.unravel_index(flat, nav.shape), axis=1).astype(np.int64)
        for a in (nav, flat, cells):
            a.setflags(write=False)
        return cls(nav=nav, water_flat=flat, water_cells=cells)

    @property
    def shape(self) -> tuple[int, int]:
        return self.nav.shape  # type: ignore[return-value]

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """One boat's observation: ``(N_CHANNELS, H, W)``, what the network takes."""
        return (N_CHANNELS, *self.shape)  # type: ignore[return-value]

    @property
    def n_water(self) -> int:
        return int(self.water_flat.shape[0])


def check_compact(geometry: LakeGeometry, uncertainty: np.ndarray, cells: np.ndarray,
                  agent: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compact observations as arrays, or a ``ValueError`` naming the field that does not fit ``geometry``."""
    uncertainty = np.asarray(uncertainty)
    cells = np.asarray(cells)
    agent = np.asarray(agent)
    if uncertainty.ndim != 2 or uncertainty.shape[1] != geometry.n_water:
        raise ValueError(f"uncertainty: expected shape (B, {geometry.n_water}), got {uncertainty.shape}")
    batch = uncertainty.shape[0]
    if cells.ndim != 3 or cells.shape[0] != batch or cells.shape[2] != 2:
        raise ValueError(f"cells: expected shape ({batch}, n_agents, 2), got {cells.shape}")
    if agent.shape != (batch,):
        raise ValueError(f"agent: expected shape ({batch},), got {agent.shape}")
    height, width = geometry.shape
    n_agents = cells.shape[1]
    if batch and (cells.min() < 0 or cells[..., 0].max() >= height or cells[..., 1].max() >= width):
        raise ValueError(f"cells: every cell must lie on the {height}x{width} grid")
    if batch and (agent.min() < 0 or agent.max() >= n_agents):
        raise ValueError(f"agent: must be a boat index in [0, {n_agents})")
    return uncertainty, cells, agent


def build_observations(
    geometry: LakeGeometry,
    uncertainty: np.ndarray,
    cells: np.ndarray,
    agent: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Expand compact observations into full ones: the one builder, for acting (``LakeState.observations``)
    and for learning (a sampled batch).

    uncertainty: ``(B, n_water)`` any float dtype; cells: ``(B, n_agents, 2)`` int; agent: ``(B,)`` int.
    Returns ``(B, 4, H, W)`` float32 (written into ``out`` when given).
    """
    uncertainty, cells, agent = check_compact(geometry, uncertainty, cells, agent)
    batch = uncertainty.shape[0]
    height, width = geometry.shape
    if out is None:
        out = np.empty((batch, N_CHANNELS, height, width), dtype=np.float32)
    elif (out.shape != (batch, N_CHANNELS, height, width) or out.dtype != np.float32
          or not out.flags.c_contiguous):
        raise ValueError(f"out: expected a C-contiguous float32 {(batch, N_CHANNELS, height, width)}, got "
                         f"{out.dtype} {out.shape}")
    if uncertainty.dtype not in (np.float32, np.float64):  # float16 from replay: the compiled code reads 32 bits
        uncertainty = uncertainty.astype(np.float32)
    fill_observations(geometry.nav, geometry.water_flat, uncertainty, cells.astype(np.int64, copy=False),
                       agent.astype(np.int64, copy=False), out)
    return out


@njit(cache=True)
def fill_observations(nav: np.ndarray, water_flat: np.ndarray, uncertainty: np.ndarray, cells: np.ndarray,
                      agent: np.ndarray, out: np.ndarray) -> None:
    """The compiled core of ``build_observations``: no checks (a cell off the grid would write out of
    bounds), so callers other than ``build_observations`` pass arrays they made themselves (float32/64
    uncertainty, int64 cells and boats, C-contiguous ``nav`` and ``out``)."""
    height, width = nav.shape
    cells_per_plane = height * width
    nav_flat = nav.ravel()
    for b in range(uncertainty.shape[0]):
        planes = out[b].reshape(N_CHANNELS, cells_per_plane)  # one plane at a time: contiguous writes
        navigation, unc, own, others = planes[CH_NAV], planes[CH_UNCERTAINTY], planes[CH_OWN], planes[CH_OTHERS]
        for f in range(cells_per_plane):
            navigation[f] = nav_flat[f]
        unc[:] = 0.0
        own[:] = 0.0
        others[:] = 0.0
        row = uncertainty[b]
        for w in range(water_flat.shape[0]):
            unc[water_flat[w]] = row[w]
        for j in range(cells.shape[1]):
            f = cells[b, j, 0] * width + cells[b, j, 1]
            if j == agent[b]:
                own[f] = 1.0
            else:
                others[f] += 1.0  # boats that share a cell add up


def ego_reach_of(shape: tuple[int, int], block: int, reach: int = 0) -> tuple[int, int]:
    """Blocks of the coarse egocentric view on each side of the boat, ``(R, Q)`` (rows, columns): with
    ``reach`` 0 the map's own, ``R = ceil((H - 1) / block)``, ``Q = ceil((W - 1) / block)`` (every block centre
    ``own + block * (i, j)`` whose block can reach the map from some cell); else ``(reach, reach)``, any map."""
    if reach > 0:
        return reach, reach
    height, width = shape
    return -(-(height - 1) // block), -(-(width - 1) // block)


def ego_view_shape(shape: tuple[int, int], block: int, reach: int = 0) -> tuple[int, int]:
    """Blocks of the coarse egocentric view of an ``(H, W)`` lake: ``(2 R + 1, 2 Q + 1)``, ``(R, Q)`` from
    ``ego_reach_of``."""
    rows_half, cols_half = ego_reach_of(shape, block, reach)
    return 2 * rows_half + 1, 2 * cols_half + 1


def build_ego_views(geometry: LakeGeometry, uncertainty: np.ndarray, cells: np.ndarray, agent: np.ndarray,
                    window: int, block: int, reach: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The two egocentric views of the ``ego`` network straight from compact observations, without the full
    ``(B, 4, H, W)`` maps (what the learner does with a sampled batch: cheaper than building the full maps and
    taking the views from them in torch, which an update would do three times:
    docs/experiments/2026-12-21-faster-learner.md).

    Equals ``common.network.boat_window`` and ``ego_coarse_view`` of ``build_observations(...)``, flattened:
    ``near (B, 4 * window**2)``, the ``window x window`` (odd) cells of every channel centred on the observing
    boat's cell, off-map cells 0; ``far (B, 4 * Rb * Qb)`` (``ego_view_shape``), the means of the
    ``block x block`` (odd) squares centred on ``own + block * (i, j)`` (``|i|, |j|`` up to ``ego_reach_of``
    with ``reach``), off-map cells counting 0. Channel
    major, then rows, then columns; float32 (sums in float64).
    """
    uncertainty, cells, agent = check_compact(geometry, uncertainty, cells, agent)
    if window < 1 or window % 2 == 0 or block < 1 or block % 2 == 0:
        raise ValueError(f"window, block: must be odd and >= 1 (got {window}, {block})")
    batch = uncertainty.shape[0]
    if reach < 0:
        raise ValueError(f"reach: must be >= 0 (got {reach})")
    rows_half, cols_half = ego_reach_of(geometry.shape, block, reach)
    rows, cols = 2 * rows_half + 1, 2 * cols_half + 1
    near = np.empty((batch, N_CHANNELS * window * window), dtype=np.float32)
    far = np.empty((batch, N_CHANNELS * rows * cols), dtype=np.float32)
    if uncertainty.dtype not in (np.float32, np.float64):
        uncertainty = uncertainty.astype(np.float32)
    fill_ego_views(geometry.nav, geometry.water_flat, uncertainty, cells.astype(np.int64, copy=False),
                   agent.astype(np.int64, copy=False), window, block, rows_half, cols_half, near, far)
    return near, far


@njit(cache=True)
def _integral(plane: np.ndarray, out: np.ndarray) -> None:
    """``out[r, c]`` = sum of ``plane[:r, :c]``; ``plane (H, W)``, ``out (H + 1, W + 1)`` float64."""
    height, width = plane.shape
    out[0, :] = 0.0
    for r in range(height):
        out[r + 1, 0] = 0.0
        running = 0.0
        for c in range(width):
            running += plane[r, c]
            out[r + 1, c + 1] = out[r, c + 1] + running


@njit(cache=True)
def fill_ego_views(nav: np.ndarray, water_flat: np.ndarray, uncertainty: np.ndarray, cells: np.ndarray,
                   agent: np.ndarray, window: int, block: int, rows_half: int, cols_half: int,
                   near: np.ndarray, far: np.ndarray) -> None:
    """The compiled core of ``build_ego_views`` (no checks: callers pass what it made)."""
    height, width = nav.shape
    n_agents = cells.shape[1]
    half, block_half = window // 2, block // 2
    n_rows, n_cols = 2 * rows_half + 1, 2 * cols_half + 1
    plane_near, plane_far = window * window, n_rows * n_cols
    nav_plane = nav.astype(np.float64)
    nav_sums = np.empty((height + 1, width + 1))
    _integral(nav_plane, nav_sums)
    unc = np.zeros((height, width))
    unc_flat = unc.reshape(-1)
    unc_sums = np.empty((height + 1, width + 1))
    for b in range(uncertainty.shape[0]):
        for w in range(water_flat.shape[0]):
            unc_flat[water_flat[w]] = uncertainty[b, w]
        _integral(unc, unc_sums)
        own = agent[b]
        r0, c0 = cells[b, own, 0], cells[b, own, 1]
        for dr in range(window):
            for dc in range(window):
                r, c = r0 - half + dr, c0 - half + dc
                k = dr * window + dc
                inside = 0 <= r < height and 0 <= c < width
                near[b, k] = nav_plane[r, c] if inside else 0.0
                near[b, plane_near + k] = unc[r, c] if inside else 0.0
                near[b, 2 * plane_near + k] = 1.0 if (r == r0 and c == c0) else 0.0
                count = 0.0
                for j in range(n_agents):
                    if j != own and cells[b, j, 0] == r and cells[b, j, 1] == c:
                        count += 1.0
                near[b, 3 * plane_near + k] = count
        scale = 1.0 / (block * block)
        for i in range(n_rows):
            centre_r = r0 + (i - rows_half) * block
            top, bottom = min(max(centre_r - block_half, 0), height), min(max(centre_r + block_half + 1, 0), height)
            for j in range(n_cols):
                centre_c = c0 + (j - cols_half) * block
                left = min(max(centre_c - block_half, 0), width)
                right = min(max(centre_c + block_half + 1, 0), width)
                k = i * n_cols + j
                far[b, k] = (nav_sums[bottom, right] - nav_sums[top, right] - nav_sums[bottom, left]
                             + nav_sums[top, left]) * scale
                far[b, plane_far + k] = (unc_sums[bottom, right] - unc_sums[top, right] - unc_sums[bottom, left]
                                         + unc_sums[top, left]) * scale
                mine = 1.0 if (top <= r0 < bottom and left <= c0 < right) else 0.0
                count = 0.0
                for a in range(n_agents):
                    if a != own and top <= cells[b, a, 0] < bottom and left <= cells[b, a, 1] < right:
                        count += 1.0
                far[b, 2 * plane_far + k] = mine * scale
                far[b, 3 * plane_far + k] = count * scale
