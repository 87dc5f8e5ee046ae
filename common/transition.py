"""The transition: one boat's ``(obs, action, reward, next obs, discount)``, in compact form.

One network is shared by every boat, so each boat's step is one transition. Observations are compact
(see ``common.obs``): the uncertainty on water cells as float16 plus every boat's cell. The n-step return is
folded in by the actor: ``reward`` is the discounted sum of the next n rewards and ``discount`` is
``gamma**n`` when the episode goes on (or was truncated: the budget ran out, we bootstrap) and 0 when it
terminated (too many collisions). The learner's target is ``reward + discount * Q_target(next_obs)``.

``TransitionBatch.validate`` is the single check every consumer (replay store, wire decoder) runs.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

UNCERTAINTY_DTYPE = np.float16
CELL_DTYPE = np.int16
N_HEADINGS = 8


@dataclass
class TransitionBatch:
    """``N`` transitions. Shapes: ``n_water`` water cells, ``n_agents`` boats."""

    uncertainty: np.ndarray  # (N, n_water) float16
    cells: np.ndarray  # (N, n_agents, 2) int16
    agent: np.ndarray  # (N,) int16, the observing boat
    action: np.ndarray  # (N,) uint8, heading index
    reward: np.ndarray  # (N,) float32
    next_uncertainty: np.ndarray  # (N, n_water) float16
    next_cells: np.ndarray  # (N, n_agents, 2) int16
    discount: np.ndarray  # (N,) float32, gamma**n or 0 at termination

    DTYPES = {
        "uncertainty": UNCERTAINTY_DTYPE,
        "cells": CELL_DTYPE,
        "agent": np.int16,
        "action": np.uint8,
        "reward": np.float32,
        "next_uncertainty": UNCERTAINTY_DTYPE,
        "next_cells": CELL_DTYPE,
        "discount": np.float32,
    }

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self, n_water: int, n_agents: int, shape: tuple[int, int] | None = None) -> None:
        """Raise ``ValueError`` naming the first bad field. ``shape`` (H, W) bounds the cells when given."""
        n = self.action.shape[0] if isinstance(self.action, np.ndarray) and self.action.ndim == 1 else None
        if n is None:
            raise ValueError(f"action: expected a 1-D array, got {getattr(self.action, 'shape', type(self.action))}")
        expected = {
            "uncertainty": (n, n_water),
            "cells": (n, n_agents, 2),
            "agent": (n,),
            "action": (n,),
            "reward": (n,),
            "next_uncertainty": (n, n_water),
            "next_cells": (n, n_agents, 2),
            "discount": (n,),
        }
        for name, want in expected.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray):
                raise ValueError(f"{name}: expected a numpy array, got {type(value).__name__}")
            if value.dtype != self.DTYPES[name]:
                raise ValueError(f"{name}: expected dtype {np.dtype(self.DTYPES[name])}, got {value.dtype}")
            if value.shape != want:
                raise ValueError(f"{name}: expected shape {want}, got {value.shape}")
        for name in ("reward", "discount"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: contains NaN or infinite values")
        for name in ("uncertainty", "next_uncertainty"):
            # float16 arithmetic is slow in numpy; on the bit patterns, "finite and in [0, 1]" is
            # "sign bit clear (or -0.0) and magnitude bits <= those of 1.0" (NaN and inf are above).
            bits = getattr(self, name).view(np.uint16)
            if bits.size and (bits.max() > 0x8000 or (bits & 0x7FFF).max() > 0x3C00):
                raise ValueError(f"{name}: values must be finite and lie in [0, 1]")
        if n and self.action.max() >= N_HEADINGS:
            raise ValueError(f"action: heading index must be < {N_HEADINGS}, got {int(self.action.max())}")
        if n and (self.agent.min() < 0 or self.agent.max() >= n_agents):
            raise ValueError(
                f"agent: boat index must be in [0, {n_agents}), got {self.agent.min()}..{self.agent.max()}"
            )
        if n and (self.discount.min() < 0 or self.discount.max() > 1):
            raise ValueError("discount: values must lie in [0, 1]")
        if shape is not None and n:
            for name in ("cells", "next_cells"):
                cells = getattr(self, name)
                if cells.min() < 0 or np.any(cells[..., 0] >= shape[0]) or np.any(cells[..., 1] >= shape[1]):
                    raise ValueError(f"{name}: cells must lie on the {shape[0]}x{shape[1]} grid")

    def take(self, index: np.ndarray) -> TransitionBatch:
        return TransitionBatch(**{name: getattr(self, name)[index] for name in self.field_names()})

    @classmethod
    def concatenate(cls, batches: list[TransitionBatch]) -> TransitionBatch:
        return cls(**{name: np.concatenate([getattr(b, name) for b in batches]) for name in cls.field_names()})

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, name).nbytes for name in self.field_names())
