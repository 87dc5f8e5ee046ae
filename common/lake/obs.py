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
        nav = np.asarray(nav, dtype=np.uint8)
        flat = np.flatnonzero(nav.ravel()).astype(np.int64)
        cells = np.stack(np.unravel_index(flat, nav.shape), axis=1).astype(np.int64)
        for a in (nav, flat, cells):
            a.setflags(write=False)
        return cls(nav=nav, water_flat=flat, water_cells=cells)

    @property
    def shape(self) -> tuple[int, int]:
        return self.nav.shape  # type: ignore[return-value]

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
    """Expand compact observations into full ones.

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
    if out is None:
        out = np.zeros((batch, N_CHANNELS, height, width), dtype=np.float32)
    else:
        out[:, CH_UNCERTAINTY:] = 0.0
    out[:, CH_NAV] = geometry.nav
    flat = out.reshape(batch, N_CHANNELS, height * width)
    flat[:, CH_UNCERTAINTY, geometry.water_flat] = uncertainty
    rows = np.arange(batch)
    cell_flat = cells[..., 0].astype(np.int64) * width + cells[..., 1].astype(np.int64)  # (B, n_agents)
    for j in range(n_agents):
        own = agent == j
        np.add.at(flat[:, CH_OTHERS], (rows[~own], cell_flat[~own, j]), 1.0)
    flat[rows, CH_OWN, cell_flat[rows, agent]] = 1.0
    return out
