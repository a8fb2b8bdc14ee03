"""The boundary as the kernels see it: one named tuple of arrays, which numba takes as a
single argument (gimp_par/domain/boundary.py builds it from the case and owns what the
codes mean for a case's wall types and segments).

Arrays indexed `[side, k]`: side 0 left, 1 right, 2 bottom, 3 top; k the cell index
along the side (j on left/right, i on bottom/top).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

OPEN = 0  # a boundary face with pressure 0 on it; a particle crossing it leaves the run
PRESCRIBED = 1  # a boundary face that prescribes its normal velocity (a wall, an inflow)


class BoundaryArrays(NamedTuple):
    """The tank's boundary faces, side walls and solid obstacles.

    kind: (4, n) int64, OPEN or PRESCRIBED per boundary face.
    velocity: (4, n) float64 (m/s), the prescribed normal velocity, as the grid component
        (u on the left and right sides, v on the bottom and top: positive along the axis).
    noslip: (4,) int64, 1 where the side's walls also hold the tangential velocity at 0.
    obstacles: (m, 4) int64, rows [i0, i1, j0, j1) of solid cells; their faces are
        free-slip walls.
    sides: (4,) int64, the kind of each side's wall type (its segments aside).
    """

    kind: np.ndarray
    velocity: np.ndarray
    noslip: np.ndarray
    obstacles: np.ndarray
    sides: np.ndarray
