"""The free surface of a snapshot's particles: the top of the water column over each cell
column, as a profile eta(x) to compare with measured surface elevations.

    centres, eta = surface_profile(x, y, cell_size, width, half_width)
    eta_at = profile_at(centres, eta, x_measured)

Definition (the residual height walk of gimp_par/run/diagnostics.py, per column): the
particles whose centre lies in the column `[i h, (i + 1) h)` are sorted by height and
walked upwards from the floor (y = 0) while each step, from the floor to the lowest
particle and from one particle to the next, is shorter than `gap` (3 cells by default).
The surface is the last particle reached plus the particle half-width. Spray and
droplets that broke away (a gap of `gap` or more below them) do not count; a column whose
lowest particle lies `gap` or more above the floor holds no water connected to the floor
and has eta = 0. Plain functions on arrays, no MPI: they run after the job on a whole
snapshot (gimp_par.run.output.read_snapshot). Lengths in m.
"""

from __future__ import annotations

import numpy as np

from gimp_par.run.diagnostics import reach_from

GAP_CELLS = 3.0  # the walk's largest step, in cells (diagnostics.py's front and height)


def column_centres(width: float, cell_size: float) -> np.ndarray:
    """The x (m) of the centres of the cell columns of a tank `width` (m) wide."""
    n = round(width / cell_size)
    return (np.arange(n) + 0.5) * cell_size


def column_top(y: np.ndarray, gap: float, floor: float = 0.0) -> float | None:
    """The highest y (m) reached from `floor` (m) up through the values `y` (m, any
    order) with steps < `gap` (m); None if no value lies within `gap` above the floor
    (values below the floor count as on it)."""
    s = np.sort(np.maximum(np.asarray(y, dtype=float), floor))
    if s.size == 0 or s[0] - floor >= gap:
        return None
    return max(reach_from(s, floor, gap), float(s[0]))


def surface_profile(x: np.ndarray, y: np.ndarray, cell_size: float, width: float,
                    half_width: float, gap: float | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The surface elevation eta (m above the floor) of the water connected to the floor
    over each cell column of a tank `width` (m) wide with cells `cell_size` (m): the
    column centres (m) and eta (m), both of length width / cell_size.

    `x`, `y`: particle centres (m); `half_width`: the particles' half-width (m, half the
    spacing) added to the highest particle reached; `gap` (m): the walk's largest step,
    default 3 cells. eta is 0 over a column without water connected to the floor."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"x and y differ in shape: {x.shape} and {y.shape}")
    step = GAP_CELLS * cell_size if gap is None else float(gap)
    centres = column_centres(width, cell_size)
    n = centres.size
    col = np.clip(np.floor(x / cell_size).astype(np.int64), 0, n - 1)
    order = np.argsort(col, kind="stable")
    bounds = np.searchsorted(col[order], np.arange(n + 1))
    eta = np.zeros(n)
    for i in range(n):
        top = column_top(y[order[bounds[i]:bounds[i + 1]]], step)
        if top is not None:
            eta[i] = top + half_width
    return centres, eta


def profile_at(centres: np.ndarray, eta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """eta (m) at the positions x (m), linear between column centres; beyond the first
    and last centre (within half a cell of the walls) the end column's value."""
    return np.interp(np.asarray(x, dtype=float), centres, eta)


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """The root-mean-square difference of two arrays of heights (m); nan if empty."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")
