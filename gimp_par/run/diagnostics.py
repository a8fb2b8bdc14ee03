"""Diagnostics of a run: surge front, residual height, energies, clustering, probes.

Definitions (docs/method.md):
- surge front: among particles whose centre is within two cells of the floor, sort by x
  and walk from the leftmost one while consecutive particles are less than three cells
  apart; the front is the last one reached plus the particle half-width. Spray that has
  broken away from the bulk does not count.
- residual height: the same walk upwards from the lowest particle within one cell of the
  left wall.
- clustering: the spread (std/mean) of the cell-centre P2G mass over interior cells,
  i.e. cells more than two cells from any cell with less than 5% of a full cell's mass
  and from an open side; and the smallest distance between two particles.
- interior density: the mean P2G mass of the same interior cells over a full cell's
  mass rho h^2 (1 = uncompressed particles).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from mpi4py import MPI

from gimp_par.kernels.boundary import OPEN
from gimp_par.kernels.gimp import S_MC, S_P


def connected_extent(values: np.ndarray, gap: float) -> float:
    """Largest value reached from the smallest through sorted values with steps < gap (m)."""
    s = np.sort(values)
    breaks = np.flatnonzero(np.diff(s) >= gap)
    return float(s[breaks[0]] if breaks.size else s[-1])


def reach_from(sorted_values: np.ndarray, start: float, gap: float) -> float:
    """The largest value reached from `start` through `sorted_values` (ascending) with
    steps < gap (m); `start` itself if none lies within gap above it."""
    above = sorted_values[np.searchsorted(sorted_values, start, side="right"):]
    if not above.size:
        return start
    steps = np.diff(above, prepend=start)
    breaks = np.flatnonzero(steps >= gap)
    last = breaks[0] - 1 if breaks.size else above.size - 1
    return float(above[last]) if last >= 0 else start


def distributed_extent(comm: MPI.Comm, values: np.ndarray, gap: float) -> float | None:
    """connected_extent of the union of every rank's `values` (m), on every rank, without
    gathering them: from the global minimum, each rank extends the reach through its own
    values and an all-reduce keeps the farthest, until no rank extends it. A local chain
    of steps < gap is a global one, and at the fixed point no rank has a value within
    gap above the reach, so this is exactly the serial walk over the union. One
    all-reduce per crossing of the chain from one rank to the next. None if no rank has
    a value. Collective."""
    s = np.sort(values)
    reach = comm.allreduce(float(s[0]) if s.size else np.inf, op=MPI.MIN)
    if not np.isfinite(reach):
        return None
    while True:
        new = comm.allreduce(reach_from(s, reach, gap), op=MPI.MAX)
        if new == reach:
            return reach
        reach = new


def front_and_height(
    comm: MPI.Comm, x: np.ndarray, y: np.ndarray, h: float, half_width: float
) -> tuple[float, float]:
    """Surge-front position and residual height at the left wall (m), on every rank;
    nothing is gathered (distributed_extent)."""
    front = distributed_extent(comm, x[y < 2.0 * h], 3.0 * h)
    height = distributed_extent(comm, y[x < h], 3.0 * h)
    return (0.0 if front is None else front + half_width,
            0.0 if height is None else height + half_width)


@nb.njit(cache=True)
def _interior_mass_moments(
    state: np.ndarray,
    gi0: int,
    gj0: int,
    ci0: int,
    ci1: int,
    cj0: int,
    cj1: int,
    nxc: int,
    nyc: int,
    empty_mass: float,
    open_sides: np.ndarray,
    band: int,
) -> tuple[float, float, float]:
    """Count, sum and sum of squares of the cell mass over the owned interior cells."""
    gny, gnx = state.shape[0], state.shape[1]
    cnt = 0.0
    s1 = 0.0
    s2 = 0.0
    for j in range(cj0, cj1):
        for i in range(ci0, ci1):
            if open_sides[0] == 1 and i < band:
                continue
            if open_sides[1] == 1 and i >= nxc - band:
                continue
            if open_sides[2] == 1 and j < band:
                continue
            if open_sides[3] == 1 and j >= nyc - band:
                continue
            ok = True
            for jj in range(j - band, j + band + 1):
                if not ok:
                    break
                if jj < 0 or jj >= nyc:
                    continue
                for ii in range(i - band, i + band + 1):
                    if ii < 0 or ii >= nxc:
                        continue
                    jl, il = jj - gj0, ii - gi0
                    if jl < 0 or jl >= gny or il < 0 or il >= gnx:
                        continue
                    if state[jl, il, S_MC] < empty_mass:
                        ok = False
                        break
            if ok:
                m = state[j - gj0, i - gi0, S_MC]
                cnt += 1.0
                s1 += m
                s2 += m * m
    return cnt, s1, s2


def mass_spread(
    comm: MPI.Comm,
    state: np.ndarray,
    origin: tuple[int, int],
    owned: tuple[int, int, int, int],
    nxc: int,
    nyc: int,
    full_mass: float,
    side_kinds: np.ndarray,
) -> tuple[float, int, float]:
    """Over the interior cells (global): the spread std/mean of the cell mass, their
    number, and their mean density relative to the fluid's, mean mass / full_mass
    (1 = the fluid's own density; a drift is compression or expansion of the
    particles). side_kinds: the kind of each side's wall type (BoundaryArrays.sides)."""
    open_sides = (np.asarray(side_kinds) == OPEN).astype(np.int64)
    cnt, s1, s2 = _interior_mass_moments(
        state, origin[0], origin[1], *owned, nxc, nyc, 0.05 * full_mass, open_sides, 2
    )
    tot = np.array([cnt, s1, s2])
    comm.Allreduce(MPI.IN_PLACE, tot, op=MPI.SUM)
    cnt, s1, s2 = tot
    if cnt < 1:
        return float("nan"), 0, float("nan")
    mean = s1 / cnt
    var = max(s2 / cnt - mean * mean, 0.0)
    return float(np.sqrt(var) / mean), int(cnt), float(mean / full_mass)


def _axis_weights(f: float, n: int, h: float, kind_lo: int, kind_hi: int
                  ) -> tuple[list[tuple[int, float]], float, tuple[float, float]]:
    """Weights of the cell centres along one axis for the fractional centre index
    `f = x / h - 1/2` of a probe, the factor of `G = rho g_axis` (Pa/m) to add, and the
    weight of an open side's boundary pressure with that side's coordinate (m).

    Between two centres: linear interpolation. Within half a cell of a side (f < 0 or
    f > n - 1): a side that prescribes its normal velocity (wall, inflow) takes the
    quadratic through the two nearest centres whose slope at the side is the wall-normal
    momentum balance `dp/dx = rho g_x` (one centre: that slope from the nearest one); an
    open side takes the line from the nearest centre to the boundary pressure `p_b` the
    solve holds on the side (docs/method.md section 4).
    """
    if 0.0 <= f <= n - 1:
        i0 = min(max(int(np.floor(f)), 0), max(n - 2, 0))
        t = f - i0
        return ([(i0, 1.0 - t), (i0 + 1, t)] if n > 1 else [(0, 1.0)]), 0.0, (0.0, 0.0)
    lo = f < 0.0
    i1, i2 = (0, 1) if lo else (n - 1, n - 2)
    d1 = 0.5 * h if lo else -0.5 * h  # first centre's offset from the side (m)
    r = min(max(2.0 * ((f + 0.5) if lo else (n - 0.5 - f)), 0.0), 1.0)  # probe offset / d1
    if (kind_lo if lo else kind_hi) == OPEN:  # open: the line to p_b on the side
        return [(i1, r)], 0.0, (1.0 - r, 0.0 if lo else n * h)
    if n == 1:
        return [(i1, 1.0)], (r - 1.0) * d1, (0.0, 0.0)
    return ([(i1, (9.0 - r * r) / 8.0), (i2, (r * r - 1.0) / 8.0)],
            -d1 * (1.0 - r) * (3.0 - r) / 4.0, (0.0, 0.0))


def probe_pressures(
    comm: MPI.Comm,
    probes: list[tuple[str, float, float]],
    state: np.ndarray,
    origin: tuple[int, int],
    owned: tuple[int, int, int, int],
    h: float,
    nxc: int,
    nyc: int,
    *,
    bkind: np.ndarray,
    gravity: tuple[float, float],
    rho_floor: float,
    light: tuple[float, float] | None = None,
) -> dict[str, float]:
    """The pressure (Pa) at each named probe point, on every rank (docs/method.md section 8).

    Bilinear interpolation of the cell-centre pressure between centres; a coordinate
    within half a cell of a side is extrapolated to the point along that side's normal
    (`_axis_weights`), so a probe on a wall reads the wall pressure. The side's kind is
    that of its boundary face next to the probe (`bkind[side, k]`: BoundaryArrays.kind,
    PRESCRIBED or OPEN). The density of the momentum balance is the probe cell's
    `max(m_c / h^2, rho_floor)` (kg/m^3). An open side holds the light phase's
    hydrostatic pressure `eps_rho (ref + g.x)`, `light = (eps_rho kg/m^3, ref m^2/s^2)`
    (0 without). The rank owning the probe's cell computes it.
    """
    def boundary_pressure(x: float, y: float) -> float:
        if light is None:
            return 0.0
        return light[0] * (light[1] + gravity[0] * x + gravity[1] * y)

    vals = np.zeros(len(probes))
    ci0, ci1, cj0, cj1 = owned
    gi0, gj0 = origin
    for k, (_, px, py) in enumerate(probes):
        i, j = int(px // h), int(py // h)
        i, j = min(max(i, 0), nxc - 1), min(max(j, 0), nyc - 1)
        if not (ci0 <= i < ci1 and cj0 <= j < cj1):
            continue
        wx, cx, (ox, x_side) = _axis_weights(px / h - 0.5, nxc, h, int(bkind[0, j]),
                                             int(bkind[1, j]))
        wy, cy, (oy, y_side) = _axis_weights(py / h - 0.5, nyc, h, int(bkind[2, i]),
                                             int(bkind[3, i]))
        rho = max(float(state[j - gj0, i - gi0, S_MC]) / (h * h), rho_floor)
        acc = ox * boundary_pressure(x_side, py) if ox else 0.0
        for ii, a in wx:
            for jj, b in wy:
                acc += a * b * float(state[jj - gj0, ii - gi0, S_P])
            if oy:
                acc += a * oy * boundary_pressure((ii + 0.5) * h, y_side)
        # the y operator's constant passes through the x weights (Lx(Ly p))
        vals[k] = acc + rho * (cy * gravity[1] * sum(a for _, a in wx) + cx * gravity[0])
    comm.Allreduce(MPI.IN_PLACE, vals, op=MPI.SUM)
    return {name: float(vals[k]) for k, (name, _, _) in enumerate(probes)}


def energies(
    comm: MPI.Comm,
    mass: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    gravity: tuple[float, float],
) -> tuple[float, float, float]:
    """Kinetic and potential energy (J per unit depth) and total mass (kg per unit depth)."""
    ke = 0.5 * float(np.dot(mass, u * u + v * v))
    pe = -float(np.dot(mass, gravity[0] * x + gravity[1] * y))
    out = np.array([ke, pe, float(mass.sum())])
    comm.Allreduce(MPI.IN_PLACE, out, op=MPI.SUM)
    return float(out[0]), float(out[1]), float(out[2])
