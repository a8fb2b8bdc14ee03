"""Numba kernels of the particle update: the eq. 8 blend and the move (no MPI)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from gimp_par.kernels.boundary import PRESCRIBED, BoundaryArrays


@nb.njit(cache=True)
def _ramp(d: float, half_width: float, ramp_width: float, beta: float) -> float:
    """beta_a for a particle at distance d (m) from a wall: 1 touching it, beta far away."""
    if ramp_width <= 0.0 or d == np.inf:
        return beta
    s = (d - half_width) / ramp_width
    if s < 0.0:
        s = 0.0
    if s > 1.0:
        s = 1.0
    return 1.0 - (1.0 - beta) * s


# helpers called per particle with array arguments are inlined (numba IR): a call costs
# more than their work (the arrays' reference counts; 2.2x on P2G, kernels/gimp.py)
@nb.njit(cache=True, inline="always")
def side_faces(x: float, y: float, kind: np.ndarray, lx: float, ly: float, h: float
               ) -> tuple[int, int, int, int]:
    """Kinds (PRESCRIBED or OPEN; kernels/boundary.py) of the left, right, bottom and top
    boundary faces level with the point (x, y) (m); `kind` is BoundaryArrays.kind."""
    nx = int(lx / h + 0.5)
    ny = int(ly / h + 0.5)
    ki = min(max(int(x / h), 0), nx - 1)
    kj = min(max(int(y / h), 0), ny - 1)
    return kind[0, kj], kind[1, kj], kind[2, ki], kind[3, ki]


@nb.njit(cache=True, inline="always")
def component_wall_distances(
    x: float, y: float, bnd: BoundaryArrays, lx: float, ly: float, h: float,
) -> tuple[float, float]:
    """Distances (m) to the nearest wall that prescribes u, and the nearest that prescribes v.

    On the MAC grid a wall prescribes its normal velocity (u on left/right walls, v on
    bottom/top; inflow faces too); a no-slip wall prescribes the tangential one too.
    Open faces prescribe nothing. The boundary face level with the point counts.
    """
    du = np.inf
    dv = np.inf
    walls = side_faces(x, y, bnd.kind, lx, ly, h)
    noslip = bnd.noslip
    if walls[0] == PRESCRIBED:
        du = min(du, x)
        if noslip[0] == 1:
            dv = min(dv, x)
    if walls[1] == PRESCRIBED:
        du = min(du, lx - x)
        if noslip[1] == 1:
            dv = min(dv, lx - x)
    if walls[2] == PRESCRIBED:
        dv = min(dv, y)
        if noslip[2] == 1:
            du = min(du, y)
    if walls[3] == PRESCRIBED:
        dv = min(dv, ly - y)
        if noslip[3] == 1:
            du = min(du, ly - y)
    return du, dv


@nb.njit(cache=True)
def blend_velocities(
    u: np.ndarray,
    v: np.ndarray,
    mass: np.ndarray,
    vol: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    u_mpm: np.ndarray,
    v_mpm: np.ndarray,
    grad_px: np.ndarray,
    grad_py: np.ndarray,
    n: int,
    dt: float,
    gx: float,
    gy: float,
    beta: float,
    half_width: float,
    ramp_width: float,
    bnd: BoundaryArrays,
    lx: float,
    ly: float,
    h: float,
) -> None:
    """v = beta_a v_MPM + (1 - beta_a) v_SPH in place, v_SPH = v + dt (g - grad p / rho).

    Eq. 8 with beta raised near prescribed velocities, per component: beta_a = 1 for a
    particle whose domain touches a wall that prescribes that component, falling
    linearly to `beta` over `ramp_width` (m). grad p in Pa/m, rho = mass/vol (kg/m^3).
    """
    for a in range(n):
        if beta >= 1.0:
            u[a] = u_mpm[a]
            v[a] = v_mpm[a]
            continue
        du, dv = component_wall_distances(x[a], y[a], bnd, lx, ly, h)
        bu = _ramp(du, half_width, ramp_width, beta)
        bv = _ramp(dv, half_width, ramp_width, beta)
        rho = mass[a] / vol[a]
        us = u[a] + dt * (gx - grad_px[a] / rho)
        vs = v[a] + dt * (gy - grad_py[a] / rho)
        u[a] = bu * u_mpm[a] + (1.0 - bu) * us
        v[a] = bv * v_mpm[a] + (1.0 - bv) * vs


@nb.njit(cache=True)
def advance_particles(
    x: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    mu: np.ndarray,
    mv: np.ndarray,
    n: int,
    dt: float,
    half_width: float,
    bnd: BoundaryArrays,
    lx: float,
    ly: float,
    h: float,
    keep: np.ndarray,
) -> int:
    """x += dt (mu, mv): the move's velocity (m/s; the particle velocity (u, v) itself, or
    it with the midpoint correction of step.py). At a wall the particle's domain stays
    inside the tank and its velocity (u, v) into the wall is removed; a particle whose
    centre crosses an open face leaves the run (keep[a] = False). The boundary face level
    with the new position decides (`bnd.kind`, kernels/boundary.py). Returns the number
    removed."""
    removed = 0
    for a in range(n):
        xa = x[a] + dt * mu[a]
        ya = y[a] + dt * mv[a]
        k = True
        if (half_width <= xa <= lx - half_width) and (half_width <= ya <= ly - half_width):
            x[a] = xa  # clear of every side: no face to look up
            y[a] = ya
            keep[a] = True
            continue
        walls = side_faces(xa, ya, bnd.kind, lx, ly, h)
        if xa < half_width:
            if walls[0] == PRESCRIBED:
                xa = half_width
                if u[a] < 0.0:
                    u[a] = 0.0
            elif xa < 0.0:
                k = False
        if xa > lx - half_width:
            if walls[1] == PRESCRIBED:
                xa = lx - half_width
                if u[a] > 0.0:
                    u[a] = 0.0
            elif xa > lx:
                k = False
        if ya < half_width:
            if walls[2] == PRESCRIBED:
                ya = half_width
                if v[a] < 0.0:
                    v[a] = 0.0
            elif ya < 0.0:
                k = False
        if ya > ly - half_width:
            if walls[3] == PRESCRIBED:
                ya = ly - half_width
                if v[a] > 0.0:
                    v[a] = 0.0
            elif ya > ly:
                k = False
        x[a] = xa
        y[a] = ya
        keep[a] = k
        if not k:
            removed += 1
    return removed


@nb.njit(cache=True)
def keep_out_of_obstacles(
    x: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    n: int,
    half_width: float,
    rects: np.ndarray,
) -> int:
    """Move every particle whose domain overlaps a solid rectangle (rows x0, x1, y0, y1 in
    m) to the nearest side of the rectangle grown by half_width, and remove its velocity
    into that side. Returns the number of particles moved."""
    moved = 0
    for a in range(n):
        for k in range(rects.shape[0]):
            x0 = rects[k, 0] - half_width
            x1 = rects[k, 1] + half_width
            y0 = rects[k, 2] - half_width
            y1 = rects[k, 3] + half_width
            if x0 < x[a] < x1 and y0 < y[a] < y1:
                dl, dr = x[a] - x0, x1 - x[a]
                db, dt_ = y[a] - y0, y1 - y[a]
                d = min(dl, dr, db, dt_)
                if d == dl:
                    x[a] = x0
                    u[a] = min(u[a], 0.0)
                elif d == dr:
                    x[a] = x1
                    u[a] = max(u[a], 0.0)
                elif d == db:
                    y[a] = y0
                    v[a] = min(v[a], 0.0)
                else:
                    y[a] = y1
                    v[a] = max(v[a], 0.0)
                moved += 1
    return moved


@nb.njit(cache=True)
def particle_owners(
    x: np.ndarray,
    y: np.ndarray,
    n: int,
    h: float,
    nxc: int,
    nyc: int,
    edges_x: np.ndarray,
    edges_y: np.ndarray,
    rank: int,
    owner: np.ndarray,
) -> int:
    """owner[a] = the rank owning particle a's cell `(floor(x/h), floor(y/h))`, clamped to
    the tank; ranks in PETSc order (i fastest) over the cell ranges `edges_x`, `edges_y`
    (cumulative starts, ending with nxc / nyc; int64). Returns how many are not `rank`'s.
    """
    px = edges_x.shape[0] - 1
    py = edges_y.shape[0] - 1
    leaving = 0
    for a in range(n):
        ci = min(max(int(np.floor(x[a] / h)), 0), nxc - 1)
        cj = min(max(int(np.floor(y[a] / h)), 0), nyc - 1)
        ri = 0
        while ri < px - 1 and ci >= edges_x[ri + 1]:
            ri += 1
        rj = 0
        while rj < py - 1 and cj >= edges_y[rj + 1]:
            rj += 1
        r = ri + px * rj
        owner[a] = r
        if r != rank:
            leaving += 1
    return leaving


@nb.njit(cache=True)
def pack_near_box(x: np.ndarray, y: np.ndarray, p: np.ndarray, vol: np.ndarray, n: int,
                  bx0: float, bx1: float, by0: float, by1: float, radius: float,
                  out: np.ndarray) -> int:
    """Rows (x, y, p, vol) of the particles a < n within `radius` (m) of the box
    [bx0, bx1] x [by0, by1] (m), in order, into out (>= n rows, 4 columns); returns
    how many."""
    r2 = radius * radius
    k = 0
    for a in range(n):
        dx = max(max(bx0 - x[a], x[a] - bx1), 0.0)
        dy = max(max(by0 - y[a], y[a] - by1), 0.0)
        if dx * dx + dy * dy <= r2:
            out[k, 0] = x[a]
            out[k, 1] = y[a]
            out[k, 2] = p[a]
            out[k, 3] = vol[a]
            k += 1
    return k


@nb.njit(cache=True)
def compact(a: np.ndarray, keep: np.ndarray, n: int) -> int:
    """Move the entries a[i], i < n, with keep[i] to the front of `a`, in order, in place;
    returns how many were kept."""
    m = 0
    for i in range(n):
        if keep[i]:
            a[m] = a[i]
            m += 1
    return m


@nb.njit(cache=True)
def fastest_speed(x: np.ndarray, y: np.ndarray, u: np.ndarray, v: np.ndarray,
                  n: int) -> float:
    """The largest particle speed sqrt(u^2 + v^2) (m/s) of the first n particles, 0 for
    none; NaN if a position or a velocity is not finite. One pass: the health check of
    every step."""
    fastest = 0.0
    finite = True
    for k in range(n):
        s = u[k] * u[k] + v[k] * v[k]
        # inf - inf and NaN - NaN are NaN; finite - finite is 0
        finite &= (s - s == 0.0) & (x[k] - x[k] == 0.0) & (y[k] - y[k] == 0.0)
        fastest = max(fastest, s)
    return math.sqrt(fastest) if finite else math.nan
