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
        planes = out[b].reshape(N_CHANNELS, cells_per_plane)  # one plane at a time, contiguous: ~3x faster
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
