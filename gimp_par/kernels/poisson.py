"""Numba kernels of the variational pressure projection (no MPI).

The discrete problem (docs/method.md): minimise sum_f rho_f h^2 |v_f - v*_f|^2 / (2 dt)
subject to (D v)_c = 0 in every cell of the tank. Its optimality conditions give, per
cell c, with k_f = rho0 / rho_f on each face f of c that is an unknown,

    sum_f k_f (p_c - p_nb(f)) = -(rho0 h / dt) * (u*_E - u*_W + v*_N - v*_S)

(k_f doubled on an open-boundary face, whose pressure on the boundary itself is the
light phase's hydrostatic `eps_rho (ref + g.x)`, 0 at the open boundary's highest point;
boundary faces that prescribe their velocity (walls: 0, inflow segments: the inflow
speed; kernels/boundary.py) and obstacle faces are not unknowns), and
afterwards
v_f = v*_f - dt / rho_f * (G p)_f. Face arrays are local ghosted `[jl, il]` arrays
(design.md); a face's density is the P2G mass density with the light-phase floor.

With a pressure band (gimp_par/method/band.py) the field FA_HELD of `faces` flags, per cell
(i, j) at node (i, j), the cells held at the light phase's hydrostatic pressure
`p_h = eps_rho (ref + gx x_c + gy y_c)`: their rows read `p_c = p_h`, and a solved row
next to one moves `k_f p_h` to its right-hand side, so the matrix stays symmetric.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from gimp_par.kernels.boundary import OPEN, PRESCRIBED, BoundaryArrays

# P2G fields
F_MU, F_PU, F_MV, F_PV, F_MC = 0, 1, 2, 3, 4
# state fields
S_UOLD, S_UNEW, S_UW, S_VOLD, S_VNEW, S_VW, S_P, S_MC = 0, 1, 2, 3, 4, 5, 6, 7

# face arrays produced by face_velocities (last axis of `faces`)
# (FA_HELD: 1 where the cell at that node is held at the light phase's pressure; set by
# the pressure band, never by face_velocities)
FA_RHO_U, FA_USTAR, FA_UOLD, FA_UW, FA_RHO_V, FA_VSTAR, FA_VOLD, FA_VW, FA_HELD = range(9)
N_FACE_FIELDS = 9


@nb.njit(cache=True, error_model="numpy", inline="always")
def cell_is_solid(i: int, j: int, obstacles: np.ndarray) -> bool:
    """Whether cell (i, j) lies in one of the obstacles (rows [i0, i1, j0, j1) in cells)."""
    for k in range(obstacles.shape[0]):
        if obstacles[k, 0] <= i < obstacles[k, 1] and obstacles[k, 2] <= j < obstacles[k, 3]:
            return True
    return False


@nb.njit(cache=True, error_model="numpy", inline="always")
def u_face_solid(i: int, j: int, obstacles: np.ndarray) -> bool:
    """The u face (i, j), between cells (i-1, j) and (i, j), touches an obstacle."""
    return cell_is_solid(i - 1, j, obstacles) or cell_is_solid(i, j, obstacles)


@nb.njit(cache=True, error_model="numpy", inline="always")
def v_face_solid(i: int, j: int, obstacles: np.ndarray) -> bool:
    """The v face (i, j), between cells (i, j-1) and (i, j), touches an obstacle."""
    return cell_is_solid(i, j - 1, obstacles) or cell_is_solid(i, j, obstacles)


# A face prescribes its velocity (it is a wall or an inflow) when it lies on a side whose
# boundary face there is PRESCRIBED (the velocity is that face's), or when it touches an
# obstacle (velocity 0). face_velocities and project test this inline, per face: as a
# numba helper (tried: a (bool, float) result, a float with NaN for "no", inline="always")
# it cost 7-10x the rest of their loops; inline, with the obstacle test hoisted, it is free.


@nb.njit(cache=True, error_model="numpy")
def _ghost_tangential(value: float, noslip: int) -> float:
    """Mirror value of a tangential velocity across a wall (no-slip: -u, free-slip/open: u)."""
    return -value if noslip == 1 else value


@nb.njit(cache=True, error_model="numpy")
def face_velocities(
    acc: np.ndarray,
    prev: np.ndarray,
    gi0: int,
    gj0: int,
    nxc: int,
    nyc: int,
    h: float,
    air_mass: float,
    dt: float,
    gx: float,
    gy: float,
    nu: float,
    bnd: BoundaryArrays,
    faces: np.ndarray,
    jl0: int = 0,
    jl1: int = -1,
    il0: int = 0,
    il1: int = -1,
    wall_share: float = 1.0,
) -> None:
    """Face densities, velocities after P2G and intermediate velocities v* (local array),
    on the local nodes `[jl0, jl1) x [il0, il1)` (-1: to the end of the array).

    A wall face's v^n is `v_wall + wall_share (P/m - v_wall)`: the share (in [0, 1]) of the
    particles' wall-relative velocity there that this step's FLIP increment takes away
    (1: all of it, the paper's per-step rule; docs/method.md section 2).

    acc: summed P2G fields (gny, gnx, 5); prev: last step's state (gny, gnx, 8), whose
    S_UNEW/S_VNEW keep the light phase's velocity (air memory); air_mass = rho_min h^2
    (kg per unit depth); nu kinematic viscosity (m^2/s, 0 = not modelled); bnd: the
    boundary (kernels/boundary.py; its obstacles' faces are walls). Writes `faces` (gny,
    gnx, N_FACE_FIELDS).
    """
    bkind, bvel, noslip, obstacles = bnd.kind, bnd.velocity, bnd.noslip, bnd.obstacles
    gny, gnx = acc.shape[0], acc.shape[1]
    h2 = h * h
    has_obstacles = obstacles.shape[0] > 0
    for jl in range(jl0, gny if jl1 < 0 else jl1):
        j = gj0 + jl
        for il in range(il0, gnx if il1 < 0 else il1):
            i = gi0 + il
            # ---- u face (i, j)
            if i <= nxc and j < nyc:
                m = acc[jl, il, F_MU]
                mom = acc[jl, il, F_PU]
                m_air = air_mass - m if m < air_mass else 0.0
                u_old = (mom + m_air * prev[jl, il, S_UNEW]) / (m + m_air)
                # prescribed u face (rule above the kernels; inline on purpose)
                wall = False
                u_wall = 0.0
                if i == 0 and bkind[0, j] == PRESCRIBED:
                    wall = True
                    u_wall = bvel[0, j]
                elif i == nxc and bkind[1, j] == PRESCRIBED:
                    wall = True
                    u_wall = bvel[1, j]
                elif has_obstacles:
                    wall = u_face_solid(i, j, obstacles)
                faces[jl, il, FA_RHO_U] = (m + m_air) / h2
                if wall:
                    faces[jl, il, FA_UOLD] = (u_wall + wall_share * (mom / m - u_wall)
                                               if m > 0.0 else u_wall)
                    faces[jl, il, FA_USTAR] = u_wall
                    faces[jl, il, FA_UW] = 1.0
                else:
                    us = u_old + dt * gx
                    # the Laplacian's neighbours: beyond the tank's side, the mirror
                    # rule; a prescribed face (wall, inflow, obstacle), its velocity; else
                    # the P2G mixture, if the local array holds it (a rank's outer ghost
                    # row does not: no viscous term there, the owner computes that face)
                    if nu > 0.0 and m > 0.0 and (i + 1 > nxc or il + 1 < gnx) and (
                            i == 0 or il > 0) and (j + 1 >= nyc or jl + 1 < gny) and (
                            j == 0 or jl > 0):
                        uc = u_old
                        if i + 1 > nxc:
                            ue = uc
                        elif i + 1 == nxc and bkind[1, j] == PRESCRIBED:
                            ue = bvel[1, j]
                        elif has_obstacles and u_face_solid(i + 1, j, obstacles):
                            ue = 0.0
                        else:
                            ue = prev_mix(acc, prev, jl, il + 1, F_MU, F_PU, S_UNEW, air_mass)
                        if i == 0:
                            uw = uc
                        elif i - 1 == 0 and bkind[0, j] == PRESCRIBED:
                            uw = bvel[0, j]
                        elif has_obstacles and u_face_solid(i - 1, j, obstacles):
                            uw = 0.0
                        else:
                            uw = prev_mix(acc, prev, jl, il - 1, F_MU, F_PU, S_UNEW, air_mass)
                        if j + 1 < nyc:
                            un = prev_mix(acc, prev, jl + 1, il, F_MU, F_PU, S_UNEW, air_mass)
                        else:
                            un = _ghost_tangential(uc, noslip[3])
                        if j - 1 >= 0:
                            u_s = prev_mix(acc, prev, jl - 1, il, F_MU, F_PU, S_UNEW, air_mass)
                        else:
                            u_s = _ghost_tangential(uc, noslip[2])
                        us += dt * nu * (ue + uw + un + u_s - 4.0 * uc) / h2
                    faces[jl, il, FA_UOLD] = u_old
                    faces[jl, il, FA_USTAR] = us
                    faces[jl, il, FA_UW] = 1.0 if m > 0.0 else 0.0
            else:
                faces[jl, il, FA_RHO_U] = 1.0
                faces[jl, il, FA_USTAR] = 0.0
                faces[jl, il, FA_UOLD] = 0.0
                faces[jl, il, FA_UW] = 0.0
            # ---- v face (i, j)
            if i < nxc and j <= nyc:
                m = acc[jl, il, F_MV]
                mom = acc[jl, il, F_PV]
                m_air = air_mass - m if m < air_mass else 0.0
                v_old = (mom + m_air * prev[jl, il, S_VNEW]) / (m + m_air)
                # prescribed v face (rule above the kernels; inline on purpose)
                wall = False
                v_wall = 0.0
                if j == 0 and bkind[2, i] == PRESCRIBED:
                    wall = True
                    v_wall = bvel[2, i]
                elif j == nyc and bkind[3, i] == PRESCRIBED:
                    wall = True
                    v_wall = bvel[3, i]
                elif has_obstacles:
                    wall = v_face_solid(i, j, obstacles)
                faces[jl, il, FA_RHO_V] = (m + m_air) / h2
                if wall:
                    faces[jl, il, FA_VOLD] = (v_wall + wall_share * (mom / m - v_wall)
                                               if m > 0.0 else v_wall)
                    faces[jl, il, FA_VSTAR] = v_wall
                    faces[jl, il, FA_VW] = 1.0
                else:
                    vs = v_old + dt * gy
                    if nu > 0.0 and m > 0.0 and (j + 1 > nyc or jl + 1 < gny) and (
                            j == 0 or jl > 0) and (i + 1 >= nxc or il + 1 < gnx) and (
                            i == 0 or il > 0):
                        vc = v_old
                        if j + 1 > nyc:
                            vn = vc
                        elif j + 1 == nyc and bkind[3, i] == PRESCRIBED:
                            vn = bvel[3, i]
                        elif has_obstacles and v_face_solid(i, j + 1, obstacles):
                            vn = 0.0
                        else:
                            vn = prev_mix(acc, prev, jl + 1, il, F_MV, F_PV, S_VNEW, air_mass)
                        if j == 0:
                            v_s = vc
                        elif j - 1 == 0 and bkind[2, i] == PRESCRIBED:
                            v_s = bvel[2, i]
                        elif has_obstacles and v_face_solid(i, j - 1, obstacles):
                            v_s = 0.0
                        else:
                            v_s = prev_mix(acc, prev, jl - 1, il, F_MV, F_PV, S_VNEW, air_mass)
                        if i + 1 < nxc:
                            ve = prev_mix(acc, prev, jl, il + 1, F_MV, F_PV, S_VNEW, air_mass)
                        else:
                            ve = _ghost_tangential(vc, noslip[1])
                        if i - 1 >= 0:
                            vw = prev_mix(acc, prev, jl, il - 1, F_MV, F_PV, S_VNEW, air_mass)
                        else:
                            vw = _ghost_tangential(vc, noslip[0])
                        vs += dt * nu * (ve + vw + vn + v_s - 4.0 * vc) / h2
                    faces[jl, il, FA_VOLD] = v_old
                    faces[jl, il, FA_VSTAR] = vs
                    faces[jl, il, FA_VW] = 1.0 if m > 0.0 else 0.0
            else:
                faces[jl, il, FA_RHO_V] = 1.0
                faces[jl, il, FA_VSTAR] = 0.0
                faces[jl, il, FA_VOLD] = 0.0
                faces[jl, il, FA_VW] = 0.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def prev_mix(
    acc: np.ndarray,
    prev: np.ndarray,
    jl: int,
    il: int,
    fm: int,
    fp: int,
    snew: int,
    air_mass: float,
) -> float:
    """The mixture velocity (particles + light phase) of one face after P2G (m/s)."""
    m = acc[jl, il, fm]
    m_air = air_mass - m if m < air_mass else 0.0
    return (acc[jl, il, fp] + m_air * prev[jl, il, snew]) / (m + m_air)


@nb.njit(cache=True, error_model="numpy")
def assemble(
    faces: np.ndarray,
    gi0: int,
    gj0: int,
    cells_i: np.ndarray,
    cells_j: np.ndarray,
    nxc: int,
    nyc: int,
    h: float,
    dt: float,
    rho0: float,
    bnd: BoundaryArrays,
    banded: bool,
    eps_rho: float,
    ref: float,
    gx: float,
    gy: float,
    values: np.ndarray,
    rhs: np.ndarray,
) -> int:
    """Matrix values and right-hand side (Pa) of the rows of the cells
    (cells_i[k], cells_j[k]), in that order; values dimensionless.

    Without a band the entries are S, W, C, E, N over the neighbours that exist (the
    pattern of `pressure._coo_pattern`, rows the owned cells in row-major order). banded:
    read FA_HELD (also on the ring of cells around the rows); the listed cells are the
    band's solved cells, their held neighbours (at `eps_rho (ref + gx x + gy y)`,
    eps_rho kg/m^3, ref m^2/s^2, g m/s^2) move to the right-hand side and have no entry
    (the pattern of `pressure._build_block`). Returns the number of listed cells that are
    flagged held (0 unless the list and the flags disagree).
    """
    bkind, obstacles = bnd.kind, bnd.obstacles
    pos = 0
    wrong = 0
    scale = rho0 * h / dt
    lx = nxc * h
    ly = nyc * h
    for row in range(cells_i.size):
        i = cells_i[row]
        j = cells_j[row]
        jl = j - gj0
        il = i - gi0
        kw = rho0 / faces[jl, il, FA_RHO_U]
        ke = rho0 / faces[jl, il + 1, FA_RHO_U]
        ks = rho0 / faces[jl, il, FA_RHO_V]
        kn = rho0 / faces[jl + 1, il, FA_RHO_V]
        solid = False
        if obstacles.shape[0] > 0:
            # faces at an obstacle carry no flux; a solid cell's row is p = 0
            solid = cell_is_solid(i, j, obstacles)
            if u_face_solid(i, j, obstacles):
                kw = 0.0
            if u_face_solid(i + 1, j, obstacles):
                ke = 0.0
            if v_face_solid(i, j, obstacles):
                ks = 0.0
            if v_face_solid(i, j + 1, obstacles):
                kn = 0.0
        # the neighbours' entries, -k; a held neighbour has none: its k_f p_h moves to
        # the right-hand side
        has_s = j > 0
        has_w = i > 0
        has_e = i < nxc - 1
        has_n = j < nyc - 1
        shift = 0.0  # Pa
        xc = (i + 0.5) * h
        yc = (j + 0.5) * h
        if banded:
            if faces[jl, il, FA_HELD] > 0.5:
                wrong += 1
            if has_w and faces[jl, il - 1, FA_HELD] > 0.5:
                shift += kw * eps_rho * (ref + gx * (xc - h) + gy * yc)
                has_w = False
            if has_e and faces[jl, il + 1, FA_HELD] > 0.5:
                shift += ke * eps_rho * (ref + gx * (xc + h) + gy * yc)
                has_e = False
            if has_s and faces[jl - 1, il, FA_HELD] > 0.5:
                shift += ks * eps_rho * (ref + gx * xc + gy * (yc - h))
                has_s = False
            if has_n and faces[jl + 1, il, FA_HELD] > 0.5:
                shift += kn * eps_rho * (ref + gx * xc + gy * (yc + h))
                has_n = False
        diag = 0.0
        # an open boundary face holds the light phase's hydrostatic pressure on the
        # boundary (0 at the open boundary's highest point), k doubled: its 2 k p_b moves
        # to the right-hand side
        # south
        if j > 0:
            diag += ks
        elif bkind[2, i] == OPEN:
            diag += 2.0 * ks
            shift += 2.0 * ks * eps_rho * (ref + gx * xc)
        if has_s:
            values[pos] = -ks
            pos += 1
        # west
        if i > 0:
            diag += kw
        elif bkind[0, j] == OPEN:
            diag += 2.0 * kw
            shift += 2.0 * kw * eps_rho * (ref + gy * yc)
        if has_w:
            values[pos] = -kw
            pos += 1
        cpos = pos
        pos += 1
        # east
        if i < nxc - 1:
            diag += ke
        elif bkind[1, j] == OPEN:
            diag += 2.0 * ke
            shift += 2.0 * ke * eps_rho * (ref + gx * lx + gy * yc)
        if has_e:
            values[pos] = -ke
            pos += 1
        # north
        if j < nyc - 1:
            diag += kn
        elif bkind[3, i] == OPEN:
            diag += 2.0 * kn
            shift += 2.0 * kn * eps_rho * (ref + gx * xc + gy * ly)
        if has_n:
            values[pos] = -kn
            pos += 1
        if solid:
            values[cpos] = 1.0
            rhs[row] = 0.0
        else:
            values[cpos] = diag
            div = (
                faces[jl, il + 1, FA_USTAR]
                - faces[jl, il, FA_USTAR]
                + faces[jl + 1, il, FA_VSTAR]
                - faces[jl, il, FA_VSTAR]
            )
            rhs[row] = -scale * div + shift
    return wrong


@nb.njit(cache=True, error_model="numpy")
def free_face_velocities(
    faces: np.ndarray,
    gi0: int,
    gj0: int,
    nxc: int,
    nyc: int,
    dt: float,
    gx: float,
    gy: float,
    bnd: BoundaryArrays,
    out: np.ndarray,
) -> None:
    """The faces' velocity before the pressure push (m/s), out[..., 0] on u faces and
    out[..., 1] on v faces: v* where v* is free, and on a face that prescribes its
    velocity (wall, inflow, obstacle) its own `v^n + dt g` instead of the prescribed
    value, whose difference is the wall's push. The SPH velocity of eq. 8 starts from it
    under scheme "rate" (docs/method.md section 6), so that eq. 8 blends the wall's push
    with the SPH term's like any other pressure impulse."""
    bkind, obstacles = bnd.kind, bnd.obstacles
    has_obstacles = obstacles.shape[0] > 0
    gny, gnx = faces.shape[0], faces.shape[1]
    for jl in range(gny):
        j = gj0 + jl
        for il in range(gnx):
            i = gi0 + il
            # prescribed faces (rule above the kernels; inline on purpose)
            wall = False
            if i <= nxc and j < nyc:
                wall = ((i == 0 and bkind[0, j] == PRESCRIBED)
                        or (i == nxc and bkind[1, j] == PRESCRIBED)
                        or (has_obstacles and u_face_solid(i, j, obstacles)))
            out[jl, il, 0] = (faces[jl, il, FA_UOLD] + dt * gx if wall
                              else faces[jl, il, FA_USTAR])
            wall = False
            if i < nxc and j <= nyc:
                wall = ((j == 0 and bkind[2, i] == PRESCRIBED)
                        or (j == nyc and bkind[3, i] == PRESCRIBED)
                        or (has_obstacles and v_face_solid(i, j, obstacles)))
            out[jl, il, 1] = (faces[jl, il, FA_VOLD] + dt * gy if wall
                              else faces[jl, il, FA_VSTAR])


@nb.njit(cache=True, error_model="numpy")
def project(
    faces: np.ndarray,
    acc: np.ndarray,
    gi0: int,
    gj0: int,
    pres: np.ndarray,
    pi0: int,
    pj0: int,
    ni0: int,
    ni1: int,
    nj0: int,
    nj1: int,
    nxc: int,
    nyc: int,
    h: float,
    dt: float,
    bnd: BoundaryArrays,
    banded: bool,
    state: np.ndarray,
    eps_rho: float = 0.0,
    ref: float = 0.0,
    gx: float = 0.0,
    gy: float = 0.0,
) -> None:
    """v_f = v*_f - dt/rho_f (G p)_f on the owned nodes; fill the owned state array.

    pres: cell pressures (Pa) on the pressure DMDA's ghosted local array, origin
    (pi0, pj0); state: owned (ny, nx, 8) block for nodes `[ni0, ni1) x [nj0, nj1)`.
    banded: a face whose cells in the tank are all held (FA_HELD) gets v = 0 and v_old = 0,
    the light phase at rest (so a face the steps between band builds skip keeps what the
    build's pass gave it: test_band.py). An open boundary face's pressure is the light
    phase's hydrostatic `eps_rho (ref + gx x + gy y)` there (as `assemble`'s; 0 with the
    defaults).
    """
    lx = nxc * h
    ly = nyc * h
    bkind, bvel, obstacles = bnd.kind, bnd.velocity, bnd.obstacles
    has_obstacles = obstacles.shape[0] > 0
    for j in range(nj0, nj1):
        jl = j - gj0
        for i in range(ni0, ni1):
            il = i - gi0
            so = state[j - nj0, i - ni0]
            # u face
            if i <= nxc and j < nyc:
                # prescribed u face (rule above the kernels; inline on purpose)
                wall = False
                u_wall = 0.0
                uold = faces[jl, il, FA_UOLD]
                if i == 0 and bkind[0, j] == PRESCRIBED:
                    wall = True
                    u_wall = bvel[0, j]
                elif i == nxc and bkind[1, j] == PRESCRIBED:
                    wall = True
                    u_wall = bvel[1, j]
                elif has_obstacles:
                    wall = u_face_solid(i, j, obstacles)
                if wall:
                    unew = u_wall
                elif (banded and (i == 0 or faces[jl, il - 1, FA_HELD] > 0.5)
                      and (i == nxc or faces[jl, il, FA_HELD] > 0.5)):
                    unew = 0.0
                    uold = 0.0  # the light phase at rest, its memory too (no mass here)
                else:
                    if i == 0:
                        pb = eps_rho * (ref + gy * (j + 0.5) * h)
                        grad = (pres[j - pj0, i - pi0] - pb) / (0.5 * h)
                    elif i == nxc:
                        pb = eps_rho * (ref + gx * lx + gy * (j + 0.5) * h)
                        grad = (pb - pres[j - pj0, i - 1 - pi0]) / (0.5 * h)
                    else:
                        grad = (pres[j - pj0, i - pi0] - pres[j - pj0, i - 1 - pi0]) / h
                    unew = faces[jl, il, FA_USTAR] - dt / faces[jl, il, FA_RHO_U] * grad
                so[S_UOLD] = uold
                so[S_UNEW] = unew
                so[S_UW] = faces[jl, il, FA_UW]
            else:
                so[S_UOLD] = 0.0
                so[S_UNEW] = 0.0
                so[S_UW] = 0.0
            # v face
            if i < nxc and j <= nyc:
                # prescribed v face (rule above the kernels; inline on purpose)
                wall = False
                v_wall = 0.0
                vold = faces[jl, il, FA_VOLD]
                if j == 0 and bkind[2, i] == PRESCRIBED:
                    wall = True
                    v_wall = bvel[2, i]
                elif j == nyc and bkind[3, i] == PRESCRIBED:
                    wall = True
                    v_wall = bvel[3, i]
                elif has_obstacles:
                    wall = v_face_solid(i, j, obstacles)
                if wall:
                    vnew = v_wall
                elif (banded and (j == 0 or faces[jl - 1, il, FA_HELD] > 0.5)
                      and (j == nyc or faces[jl, il, FA_HELD] > 0.5)):
                    vnew = 0.0
                    vold = 0.0  # the light phase at rest, its memory too (no mass here)
                else:
                    if j == 0:
                        pb = eps_rho * (ref + gx * (i + 0.5) * h)
                        grad = (pres[j - pj0, i - pi0] - pb) / (0.5 * h)
                    elif j == nyc:
                        pb = eps_rho * (ref + gx * (i + 0.5) * h + gy * ly)
                        grad = (pb - pres[j - 1 - pj0, i - pi0]) / (0.5 * h)
                    else:
                        grad = (pres[j - pj0, i - pi0] - pres[j - 1 - pj0, i - pi0]) / h
                    vnew = faces[jl, il, FA_VSTAR] - dt / faces[jl, il, FA_RHO_V] * grad
                so[S_VOLD] = vold
                so[S_VNEW] = vnew
                so[S_VW] = faces[jl, il, FA_VW]
            else:
                so[S_VOLD] = 0.0
                so[S_VNEW] = 0.0
                so[S_VW] = 0.0
            if i < nxc and j < nyc:
                so[S_P] = pres[j - pj0, i - pi0]
                so[S_MC] = acc[jl, il, F_MC]
            else:
                so[S_P] = 0.0
                so[S_MC] = 0.0


@nb.njit(cache=True, error_model="numpy")
def max_divergence(
    state: np.ndarray, gi0: int, gj0: int, ci0: int, ci1: int, cj0: int, cj1: int, h: float
) -> float:
    """Largest |div v| (1/s) of the projected velocities over the owned cells (ghosted state)."""
    worst = 0.0
    for j in range(cj0, cj1):
        jl = j - gj0
        for i in range(ci0, ci1):
            il = i - gi0
            d = (
                state[jl, il + 1, S_UNEW]
                - state[jl, il, S_UNEW]
                + state[jl + 1, il, S_VNEW]
                - state[jl, il, S_VNEW]
            ) / h
            if abs(d) > worst:
                worst = abs(d)
    return worst
