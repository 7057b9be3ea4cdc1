"""The spatial cells that partition the live cycle's work: a square grid in the shared ENU frame.

Cell ``(ix, iy)`` covers ``ix * size <= x < (ix + 1) * size`` and the same in y (metres, east and
north of the frame's reference); height does not split cells. A vehicle's work (its forecast, its
conflicts) belongs to the owner of its cell. Conflicts are checked against the vehicles of the eight
cells around it too, so a cell must be at least as wide as two vehicles can close in on each other
within the horizon plus the horizontal minimum (:func:`min_cell_size_m`): a pair farther apart than
one cell cannot lose separation within the horizon. A grid rather than H3: the frame is already a
plane in metres, and a square's neighbours are the eight around it, which the tests can see.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

_TAG = re.compile(r"cell:(-?\d{1,9}):(-?\d{1,9})")


@dataclass(frozen=True, order=True)
class Cell:
    ix: int
    iy: int

    @property
    def tag(self) -> str:
        """Its name in keys (and the Redis Cluster hash tag of its keys)."""
        return f"cell:{self.ix}:{self.iy}"

    @classmethod
    def parse(cls, tag: str) -> Cell:
        """The cell a tag names; ValueError for anything else."""
        m = _TAG.fullmatch(tag)
        if m is None:
            raise ValueError(f"not a cell: {tag!r}")
        return cls(int(m.group(1)), int(m.group(2)))

    def neighbourhood(self) -> list[Cell]:
        """This cell and the eight around it."""
        return [Cell(self.ix + dx, self.iy + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]


def cells_of(pos_enu_m: NDArray[np.float64], size_m: float) -> NDArray[np.int64]:
    """(N, 2) cell indices of (N, >=2) ENU positions; non-finite positions get cell (0, 0)."""
    xy = np.asarray(pos_enu_m, dtype=float)[:, :2]
    idx = np.floor(np.where(np.isfinite(xy), xy, 0.0) / size_m)
    return np.clip(idx, -1e9 + 1, 1e9 - 1).astype(np.int64)


def cell_of(pos_enu_m: NDArray[np.float64], size_m: float) -> Cell:
    ix, iy = cells_of(np.asarray(pos_enu_m, dtype=float).reshape(1, -1), size_m)[0].tolist()
    return Cell(ix, iy)


def outside_by_m(pos_enu_m: NDArray[np.float64], cell: Cell, size_m: float) -> float:
    """How far a position lies outside a cell (0 inside): the owner hands a vehicle on past a margin."""
    x, y = float(pos_enu_m[0]), float(pos_enu_m[1])
    lo_x, lo_y = cell.ix * size_m, cell.iy * size_m
    dx = max(lo_x - x, 0.0, x - (lo_x + size_m))
    dy = max(lo_y - y, 0.0, y - (lo_y + size_m))
    return float(np.hypot(dx, dy))


def min_cell_size_m(max_speed_m_s: float, horizon_s: float, h_sep_m: float) -> float:
    """The narrowest cell with which the eight neighbours hold every pair that can lose separation
    within the horizon: two vehicles at ``max_speed_m_s`` closing head on, plus the minimum."""
    return 2.0 * max_speed_m_s * horizon_s + h_sep_m
