"""Numba kernels of the rigid porous medium (no MPI; docs/method.md, "Porous media").

The pore fluid obeys, per unit fluid mass, with u the pore velocity the particles carry,
U = n u the Darcy (superficial) velocity and p the intrinsic pressure,

    (1 + C) Du/Dt = g - grad p / rho + nu lap u - (a U + b |U| U),   div(n u) = 0.

On the MAC grid each face carries its porosity n_f and the resistance of its control
volume as `A_f u + B_f |u| u` per unit fluid mass (A_f = a n, B_f = b n^2 in a uniform
zone) and its added mass C_f, averaged over the face's square in series
(`face_resistance`, `lattice_cover`; gimp_par/domain/porous.py). The drag and the
added mass are implicit with the speed of v^n:

    D_f v^{n+1} = (1 + C_f) v^n + dt (g + nu lap v^n) - dt grad p / rho_f,
    D_f = 1 + C_f + dt (A_f + B_f |v^n|)

(weighted by the face's fluid share m_f / (m_f + m_a): no drag on the light phase).
In the Darcy velocity w = n v the constraint is div w = 0 and the step is the
unchanged projection `w = w** - dt / rho_eff grad p` with w** = n v**, v** the
predictor above and rho_eff = rho_f D_f / n_f: `porous_faces` rewrites the faces of
`kernels/poisson.face_velocities` into that form, the solve and `poisson.project` run as
without porosity, `pore_velocities` divides the projected w by n_f and
`pore_predictor` brings v** back for G2P. The matrix coefficients
`rho0 n_f / (rho_f D_f)` stay positive: the system stays symmetric positive definite.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from gimp_par.kernels.boundary import PRESCRIBED, BoundaryArrays
from gimp_par.kernels.gimp import F_MU, F_MV, F_PU, F_PV, S_UNEW, S_VNEW
from gimp_par.kernels.poisson import (
    FA_RHO_U,
    FA_RHO_V,
    FA_UOLD,
    FA_USTAR,
    FA_VOLD,
    FA_VSTAR,
    prev_mix,
    u_face_solid,
    v_face_solid,
)

# fields of the porous node array (gny, gnx, N_POROUS_FIELDS): per u face, per v face
# (porosity, linear A 1/s, quadratic B 1/m, added mass C), then the cell's porosity
P_NU, P_AU, P_BU, P_CU, P_NV, P_AV, P_BV, P_CV, P_NC = range(9)
N_POROUS_FIELDS = 9
# columns of a zone row: its bounding rectangle (m), porosity, a (1/s), b (1/m), added
# mass, the number of its polygon's vertices (0: the zone is the rectangle), then from
# Z_VERTICES the vertices x_0, y_0, x_1, y_1, ... (m, counter-clockwise; the rows are as
# wide as the zones' largest polygon needs)
Z_X0, Z_X1, Z_Y0, Z_Y1, Z_N, Z_A, Z_B, Z_C, Z_NV = range(9)
Z_VERTICES = 9


@nb.njit(cache=True, error_model="numpy", inline="always")
def _porous(por: np.ndarray, jl: int, il: int, fn: int) -> bool:
    """Whether the face's porosity or resistance differs from clear fluid."""
    return (por[jl, il, fn] != 1.0 or por[jl, il, fn + 1] != 0.0
            or por[jl, il, fn + 2] != 0.0 or por[jl, il, fn + 3] != 0.0)


@nb.njit(cache=True, error_model="numpy")
def porous_faces(
    acc: np.ndarray,
    prev: np.ndarray,
    faces: np.ndarray,
    por: np.ndarray,
    gi0: int,
    gj0: int,
    nxc: int,
    nyc: int,
    h: float,
    air_mass: float,
    dt: float,
    bnd: BoundaryArrays,
    jl0: int,
    jl1: int,
    il0: int,
    il1: int,
    inv_d: np.ndarray,
    space: np.ndarray,
) -> None:
    """Rewrite the faces of `poisson.face_velocities` (same local node range; -1: to the
    end) for the porous medium: the pore density, v^n with the light phase, the implicit
    drag and added mass, and the Darcy form w** = n_f v**, rho_eff = rho_f D_f / n_f of
    the projection (module docstring). Clear faces are left as they are.

    The pore density is `rho_f = max(m_f / n_w, n_w air_mass) / h^2` with `n_w = m_f /
    space_f` the porosity of the part of the square the water fills (`space` (gny, gnx,
    N_P2G_FIELDS), fields F_MU, F_MV: sum S* m_p / n_p, kg per unit depth; n_f where
    there is no water): so `rho_f = space_f / h^2` where there is water, whatever the
    porosity of the square's dry part. (`m_f / n_f` instead made a half-wet face's
    density depend on the dry part's porosity where a zone's side crosses the free
    surface obliquely, and still water beside it moved; docs/method.md.)

    A prescribed face keeps its velocity (w = n v_wall). `inv_d` (gny, gnx, 2): 1 / D_f
    of each rewritten u and v face (the others keep theirs: 1 for clear and prescribed
    faces), which G2P carries to the particles' SPH impulse.

    The speed |v^n| of a u face takes the mean of the P2G mixture v of its four v faces
    (and conversely), from acc and prev only: the result does not depend on the order or
    the range of the loop (the rank split).
    """
    bkind, obstacles = bnd.kind, bnd.obstacles
    has_obstacles = obstacles.shape[0] > 0
    gny, gnx = acc.shape[0], acc.shape[1]
    h2 = h * h
    for jl in range(jl0, gny if jl1 < 0 else jl1):
        j = gj0 + jl
        for il in range(il0, gnx if il1 < 0 else il1):
            i = gi0 + il
            # ---- u face (i, j)
            if i <= nxc and j < nyc and _porous(por, jl, il, P_NU):
                n = por[jl, il, P_NU]
                wall = ((i == 0 and bkind[0, j] == PRESCRIBED)
                        or (i == nxc and bkind[1, j] == PRESCRIBED)
                        or (has_obstacles and u_face_solid(i, j, obstacles)))
                if wall:
                    faces[jl, il, FA_USTAR] *= n
                else:
                    m = acc[jl, il, F_MU]
                    incr = faces[jl, il, FA_USTAR] - faces[jl, il, FA_UOLD]
                    sp = space[jl, il, F_MU]
                    n_w = m / sp if sp > 0.0 else n  # the porosity the water fills
                    floor = n_w * air_mass
                    m_air = floor - m if m < floor else 0.0
                    u_old = (acc[jl, il, F_PU] + m_air * prev[jl, il, S_UNEW]) / (m + m_air)
                    vs = 0.0
                    k = 0
                    for dj in range(2):
                        jj = jl + dj
                        if jj >= gny or j + dj > nyc:
                            continue
                        for di in range(-1, 1):
                            ii = il + di
                            if ii < 0 or i + di < 0 or i + di >= nxc:
                                continue
                            vs += prev_mix(acc, prev, jj, ii, F_MV, F_PV, S_VNEW, air_mass)
                            k += 1
                    vbar = vs / k if k > 0 else 0.0
                    speed = math.sqrt(u_old * u_old + vbar * vbar)
                    share = m / (m + m_air)
                    cm = share * por[jl, il, P_CU]
                    d = 1.0 + cm + dt * share * (por[jl, il, P_AU] + por[jl, il, P_BU] * speed)
                    faces[jl, il, FA_UOLD] = u_old
                    faces[jl, il, FA_USTAR] = n * ((1.0 + cm) * u_old + incr) / d
                    faces[jl, il, FA_RHO_U] = (m + m_air) * d / (n_w * n * h2)
                    inv_d[jl, il, 0] = 1.0 / d
            # ---- v face (i, j)
            if i < nxc and j <= nyc and _porous(por, jl, il, P_NV):
                n = por[jl, il, P_NV]
                wall = ((j == 0 and bkind[2, i] == PRESCRIBED)
                        or (j == nyc and bkind[3, i] == PRESCRIBED)
                        or (has_obstacles and v_face_solid(i, j, obstacles)))
                if wall:
                    faces[jl, il, FA_VSTAR] *= n
                else:
                    m = acc[jl, il, F_MV]
                    incr = faces[jl, il, FA_VSTAR] - faces[jl, il, FA_VOLD]
                    sp = space[jl, il, F_MV]
                    n_w = m / sp if sp > 0.0 else n
                    floor = n_w * air_mass
                    m_air = floor - m if m < floor else 0.0
                    v_old = (acc[jl, il, F_PV] + m_air * prev[jl, il, S_VNEW]) / (m + m_air)
                    us = 0.0
                    k = 0
                    for dj in range(-1, 1):
                        jj = jl + dj
                        if jj < 0 or j + dj < 0 or j + dj >= nyc:
                            continue
                        for di in range(2):
                            ii = il + di
                            if ii >= gnx or i + di > nxc:
                                continue
                            us += prev_mix(acc, prev, jj, ii, F_MU, F_PU, S_UNEW, air_mass)
                            k += 1
                    ubar = us / k if k > 0 else 0.0
                    speed = math.sqrt(v_old * v_old + ubar * ubar)
                    share = m / (m + m_air)
                    cm = share * por[jl, il, P_CV]
                    d = 1.0 + cm + dt * share * (por[jl, il, P_AV] + por[jl, il, P_BV] * speed)
                    faces[jl, il, FA_VOLD] = v_old
                    faces[jl, il, FA_VSTAR] = n * ((1.0 + cm) * v_old + incr) / d
                    faces[jl, il, FA_RHO_V] = (m + m_air) * d / (n_w * n * h2)
                    inv_d[jl, il, 1] = 1.0 / d


@nb.njit(cache=True, error_model="numpy")
def pore_velocities(
    state: np.ndarray,
    por: np.ndarray,
    gi0: int,
    gj0: int,
    ni0: int,
    ni1: int,
    nj0: int,
    nj1: int,
    nxc: int,
    nyc: int,
    bnd: BoundaryArrays,
) -> None:
    """The projected Darcy velocities w of `poisson.project` (state: the same owned block
    for nodes `[ni0, ni1) x [nj0, nj1)`) to pore velocities w / n_f, in place. Prescribed
    faces hold their velocity already (poisson.project writes it, not w)."""
    bkind, obstacles = bnd.kind, bnd.obstacles
    has_obstacles = obstacles.shape[0] > 0
    for j in range(nj0, nj1):
        jl = j - gj0
        for i in range(ni0, ni1):
            il = i - gi0
            so = state[j - nj0, i - ni0]
            if i <= nxc and j < nyc and por[jl, il, P_NU] != 1.0:
                wall = ((i == 0 and bkind[0, j] == PRESCRIBED)
                        or (i == nxc and bkind[1, j] == PRESCRIBED)
                        or (has_obstacles and u_face_solid(i, j, obstacles)))
                if not wall:
                    so[S_UNEW] /= por[jl, il, P_NU]
            if i < nxc and j <= nyc and por[jl, il, P_NV] != 1.0:
                wall = ((j == 0 and bkind[2, i] == PRESCRIBED)
                        or (j == nyc and bkind[3, i] == PRESCRIBED)
                        or (has_obstacles and v_face_solid(i, j, obstacles)))
                if not wall:
                    so[S_VNEW] /= por[jl, il, P_NV]


@nb.njit(cache=True, error_model="numpy")
def pore_predictor(faces: np.ndarray, por: np.ndarray, nxc: int, nyc: int, gi0: int,
                   gj0: int, jl0: int, jl1: int, il0: int, il1: int) -> None:
    """The faces' predictor back from the Darcy form w** = n v** to the pore velocity v**
    (in place, after the solve; the same local node range as porous_faces): G2P's
    pressure impulse `v** - v^{n+1}` (kernels/gimp.g2p_with_increment) is a pore
    velocity's. Prescribed faces too (their n v_wall back to v_wall)."""
    gny, gnx = faces.shape[0], faces.shape[1]
    for jl in range(jl0, gny if jl1 < 0 else jl1):
        j = gj0 + jl
        for il in range(il0, gnx if il1 < 0 else il1):
            i = gi0 + il
            if i <= nxc and j < nyc and _porous(por, jl, il, P_NU):
                faces[jl, il, FA_USTAR] /= por[jl, il, P_NU]
            if i < nxc and j <= nyc and _porous(por, jl, il, P_NV):
                faces[jl, il, FA_VSTAR] /= por[jl, il, P_NV]


@nb.njit(cache=True, error_model="numpy")
def max_flux_divergence(
    state: np.ndarray, por: np.ndarray, gi0: int, gj0: int, ci0: int, ci1: int, cj0: int,
    cj1: int, h: float
) -> float:
    """Largest |div(n v)| (1/s) of the projected velocities over the owned cells (ghosted
    state and porous arrays): what the projection makes 0 in a porous medium."""
    worst = 0.0
    for j in range(cj0, cj1):
        jl = j - gj0
        for i in range(ci0, ci1):
            il = i - gi0
            d = (
                state[jl, il + 1, S_UNEW] * por[jl, il + 1, P_NU]
                - state[jl, il, S_UNEW] * por[jl, il, P_NU]
                + state[jl + 1, il, S_VNEW] * por[jl + 1, il, P_NV]
                - state[jl, il, S_VNEW] * por[jl, il, P_NV]
            ) / h
            if abs(d) > worst:
                worst = abs(d)
    return worst


@nb.njit(cache=True, error_model="numpy", inline="always")
def _clamped_piece(xa: float, ya: float, xb: float, yb: float, ta: float, tb: float,
                   x0: float, x1: float) -> float:
    """The integral of `clamp(x, x0, x1) - x0` dy over the parameters [ta, tb] of the
    segment (xa, ya) -> (xb, yb), on which the clamp is linear (m^2)."""
    fa = min(max(xa + ta * (xb - xa), x0), x1) - x0
    fb = min(max(xa + tb * (xb - xa), x0), x1) - x0
    return 0.5 * (fa + fb) * (tb - ta) * (yb - ya)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _clamped_x_integral(xa: float, ya: float, xb: float, yb: float, x0: float, x1: float
                        ) -> float:
    """The integral of `clamp(x, x0, x1) - x0` dy along the segment (xa, ya) -> (xb, yb)
    (m^2): x is linear in y along it, and the clamp splits it where x crosses x0, x1."""
    if yb == ya:
        return 0.0
    c0, c1 = 2.0, 2.0  # the crossings inside (0, 1), in order (2: none)
    if xb != xa:
        for xc in (x0, x1):
            t = (xc - xa) / (xb - xa)
            if 0.0 < t < 1.0:
                if t < c0:
                    c0, c1 = t, c0
                elif t < c1:
                    c1 = t
    total = 0.0
    t_prev = 0.0
    for t in (c0, c1, 1.0):
        if t > 1.0:
            continue
        total += _clamped_piece(xa, ya, xb, yb, t_prev, t, x0, x1)
        t_prev = t
    return total


@nb.njit(cache=True, error_model="numpy", inline="always")
def polygon_box_area(zones: np.ndarray, z: int, x0: float, x1: float, y0: float, y1: float
                     ) -> float:
    """The area (m^2) of zone z's polygon (counter-clockwise, any simple polygon) inside
    the box [x0, x1] x [y0, y1]: by Green's theorem, the sum over its edges, each cut to
    the strip y0 <= y <= y1, of the integral of clamp(x, x0, x1) - x0 dy (exact, no
    clipping arrays)."""
    nv = int(zones[z, Z_NV])
    area = 0.0
    for e in range(nv):
        f = (e + 1) % nv
        xa, ya = zones[z, Z_VERTICES + 2 * e], zones[z, Z_VERTICES + 2 * e + 1]
        xb, yb = zones[z, Z_VERTICES + 2 * f], zones[z, Z_VERTICES + 2 * f + 1]
        if ya == yb:
            continue
        # the part of the edge within y0 <= y <= y1
        ta = (y0 - ya) / (yb - ya)
        tb = (y1 - ya) / (yb - ya)
        t0, t1 = (ta, tb) if ta < tb else (tb, ta)
        t0 = max(t0, 0.0)
        t1 = min(t1, 1.0)
        if t1 <= t0:
            continue
        area += _clamped_x_integral(xa + t0 * (xb - xa), ya + t0 * (yb - ya),
                                    xa + t1 * (xb - xa), ya + t1 * (yb - ya), x0, x1)
    return area


@nb.njit(cache=True, error_model="numpy", inline="always")
def box_moments(zones: np.ndarray, x0: float, x1: float, y0: float, y1: float
                ) -> tuple[float, float, float, float]:
    """Area means over the box [x0, x1] x [y0, y1] (m) of n, a (1/s), b (1/m) and
    (1 + C) / n over the zones (rows from Z_X0, rectangles or polygons; outside
    them clear fluid: n = 1, a = b = C = 0). Means, so that a box made of smaller boxes
    averages theirs. A box of no area is clear."""
    area = (x1 - x0) * (y1 - y0)
    if area <= 0.0:
        return 1.0, 0.0, 0.0, 1.0
    n = 1.0
    a = 0.0
    b = 0.0
    inertia = 1.0
    for z in range(zones.shape[0]):
        wx = min(x1, zones[z, Z_X1]) - max(x0, zones[z, Z_X0])
        wy = min(y1, zones[z, Z_Y1]) - max(y0, zones[z, Z_Y0])
        if wx <= 0.0 or wy <= 0.0:
            continue
        if zones[z, Z_NV] > 0.0:
            phi = polygon_box_area(zones, z, x0, x1, y0, y1) / area
        else:
            phi = wx * wy / area
        nz = zones[z, Z_N]
        n += phi * (nz - 1.0)
        a += phi * zones[z, Z_A]
        b += phi * zones[z, Z_B]
        inertia += phi * ((1.0 + zones[z, Z_C]) / nz - 1.0)
    return n, a, b, inertia


@nb.njit(cache=True, error_model="numpy", inline="always")
def face_resistance(n: float, a: float, b: float, inertia: float
                    ) -> tuple[float, float, float, float]:
    """A face's porosity n_f, resistance `A u + B |u| u` per unit fluid mass (A 1/s,
    B 1/m) and added mass C_f from the means of box_moments over its square: A = n a,
    B = n^2 b, C = n <(1 + C)/n> - 1. A Darcy flux U = n_f u uniform through the square
    (the flow across a zone's edge) then meets the mean of the pressure gradients of its
    parts, `rho <a> U + rho <b> |U| U + rho <(1 + C)/n> dU/dt`: a face half in a zone has
    half its resistance in series, whatever the porosities (docs/method.md, "Porous
    media"). In a uniform zone A = n a, B = n^2 b, C = C."""
    return n, n * a, n * n * b, n * inertia - 1.0


@nb.njit(cache=True, error_model="numpy")
def particle_porosity(x: np.ndarray, y: np.ndarray, n: int, half_width: float,
                      zones: np.ndarray, out: np.ndarray) -> None:
    """The mean porosity of each particle's domain (the square of half-width
    `half_width` m about (x, y)) into out."""
    for p in range(n):
        out[p] = box_moments(zones, x[p] - half_width, x[p] + half_width,
                             y[p] - half_width, y[p] + half_width)[0]


@nb.njit(cache=True, error_model="numpy")
def lattice_cover(zones: np.ndarray, x0: float, x1: float, y0: float, y1: float,
                  spacing: float) -> tuple[float, float, float, float]:
    """face_resistance of the box [x0, x1] x [y0, y1] (m) as the seeded particles see
    it: each square `[k s, (k + 1) s] x [m s, (m + 1) s]` of the particle lattice
    carries its own box_moments (the seeding gives its particle that mean porosity's
    mass, domain/particles.seed_blocks), and the box averages them by area. The P2G mass
    of water at rest on the lattice is then exactly `n rho h^2` on every face, also where
    a zone's edge cuts the lattice squares (no spurious buoyancy at the edge)."""
    area = (x1 - x0) * (y1 - y0)
    if area <= 0.0:
        return face_resistance(1.0, 0.0, 0.0, 1.0)
    n = 0.0
    a = 0.0
    b = 0.0
    inertia = 0.0
    for k in range(int(math.floor(x0 / spacing)), int(math.ceil(x1 / spacing))):
        wx = min(x1, (k + 1) * spacing) - max(x0, k * spacing)
        if wx <= 0.0:
            continue
        for m in range(int(math.floor(y0 / spacing)), int(math.ceil(y1 / spacing))):
            wy = min(y1, (m + 1) * spacing) - max(y0, m * spacing)
            if wy <= 0.0:
                continue
            w = wx * wy / area
            nn, aa, bb, ii = box_moments(zones, k * spacing, (k + 1) * spacing,
                                         m * spacing, (m + 1) * spacing)
            n += w * nn
            a += w * aa
            b += w * bb
            inertia += w * ii
    return face_resistance(n, a, b, inertia)


@nb.njit(cache=True, error_model="numpy")
def lattice_cover_boxes(zones: np.ndarray, x0: np.ndarray, x1: np.ndarray, y0: np.ndarray,
                        y1: np.ndarray, spacing: float, out: np.ndarray) -> None:
    """lattice_cover of each box k, [x0[k], x1[k]] x [y0[k], y1[k]] (m, flat arrays),
    into out[k] = (n, A, B, C)."""
    for k in range(x0.size):
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = lattice_cover(
            zones, x0[k], x1[k], y0[k], y1[k], spacing)
