"""Numba kernels of the pressure band (no MPI): which cells are near mass.

With `method.pressure_band = d > 0` the pressure solve treats as unknowns only the cells
within d cells (Chebyshev distance, in cells) of a cell with particle mass; the others
hold the light phase's hydrostatic pressure (docs/method.md, section "Pressure band").
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, error_model="numpy")
def dilate(mask: np.ndarray, d: int, tmp: np.ndarray, out: np.ndarray) -> None:
    """Chebyshev dilation: `out[j, i] = 1` where some `mask[j', i'] != 0` with
    `|i' - i| <= d` and `|j' - j| <= d` (inside the array), else 0.

    mask, tmp, out: uint8 arrays of one shape (ny, nx); d >= 0 in cells. Two running
    counts (x, then y), so the cost does not grow with d.
    """
    ny, nx = mask.shape
    for j in range(ny):
        count = 0
        for i in range(min(d, nx)):
            count += mask[j, i] != 0
        for i in range(nx):
            if i + d < nx:
                count += mask[j, i + d] != 0
            if i - d - 1 >= 0:
                count -= mask[j, i - d - 1] != 0
            tmp[j, i] = 1 if count > 0 else 0
    for i in range(nx):
        count = 0
        for j in range(min(d, ny)):
            count += tmp[j, i]
        for j in range(ny):
            if j + d < ny:
                count += tmp[j + d, i]
            if j - d - 1 >= 0:
                count -= tmp[j - d - 1, i]
            out[j, i] = 1 if count > 0 else 0


@nb.njit(cache=True, error_model="numpy")
def any_outside(mass: np.ndarray, core: np.ndarray) -> bool:
    """Whether some cell has mass (`mass != 0`) where `core` is 0 (arrays of one shape)."""
    ny, nx = mass.shape
    for j in range(ny):
        for i in range(nx):
            if mass[j, i] != 0 and core[j, i] == 0:
                return True
    return False
