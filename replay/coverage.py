"""Goal coverage (the paper's Appendix D, Fig. 8): how many cells of a fixed grid over the
achieved-goal space the exploration episodes have reached.

The grid's cell is a tenth of the environment's success distance (`registry.goal_cell`): at
the success distance itself Reacher's whole reachable disk is 392 cells, covered by every
variant within a few epochs, which tells nothing about how fast they explore. Cells are kept
as 64-bit hashes of their integer coordinates: a set whose size is bounded (`max_cells`);
past it the count stops growing and says so (`saturated`), so a high-dimensional goal space
(HandReach's 15-d) cannot take the replay's memory. Pure algorithm: no bus.
"""

from __future__ import annotations

import numpy as np

MAX_CELLS = 1 << 18
"""Cells remembered at most (about 15 MB of Python ints at the limit)."""

_P = np.uint64(0x9E3779B97F4A7C15)  # odd, large: h * P + c mixes every coordinate in


def cell_hashes(goals: np.ndarray, cell: float) -> np.ndarray:
    """One uint64 per row of `goals` [n, d]: a hash of floor(goal / cell), the same for every
    goal of one grid cell."""
    coords = np.floor(np.asarray(goals, dtype=np.float64) / cell).astype(np.int64)
    h = np.zeros(len(coords), np.uint64)
    with np.errstate(over="ignore"):
        for j in range(coords.shape[1]):  # a polynomial in P over the coordinates, mod 2^64
            h = h * _P + coords[:, j].view(np.uint64)
    return h


class GoalCoverage:
    def __init__(self, cell: float, max_cells: int = MAX_CELLS) -> None:
        if not cell > 0:
            raise ValueError(f"a coverage cell must be > 0, got {cell}")
        self.cell, self.max_cells = float(cell), int(max_cells)
        self._cells: set[int] = set()
        self.saturated = False

    def __len__(self) -> int:
        return len(self._cells)

    def add(self, achieved: np.ndarray) -> int:
        """Count the cells of `achieved` goals ([..., d], e.g. episodes x steps x d); returns
        how many were new."""
        goals = np.asarray(achieved)
        new = set(np.unique(cell_hashes(goals.reshape(-1, goals.shape[-1]), self.cell)).tolist())
        new -= self._cells
        room = self.max_cells - len(self._cells)
        if len(new) > room:  # keep the count bounded; say that it stopped
            self.saturated = True
            new = set(sorted(new)[:max(room, 0)])
        self._cells |= new
        return len(new)

    def state_dict(self) -> dict[str, np.ndarray | bool]:
        return {"cells": np.fromiter(self._cells, np.uint64, len(self._cells)),
                "saturated": self.saturated}

    def load_state_dict(self, state: dict) -> None:
        cells = np.asarray(state["cells"], dtype=np.uint64)
        if cells.ndim != 1:
            raise ValueError("coverage cells must be a flat array")
        self._cells = set(cells.tolist())
        self.saturated = bool(state["saturated"])
