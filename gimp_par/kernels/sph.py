"""SPH kernels: quintic spline, least-squares particle pressure, cell list, and the
SPH pressure gradient with hydrostatic wall mirrors (METHOD.md section 5, eq. 7).

Numba only, no MPI. Units SI: m, Pa, kg per unit depth, m^2 for 2D volumes.
Local ghosted arrays follow docs/design.md: ``state[jl, il, field]``, global index
``(gi0, gj0)`` of ``state[0, 0]``.

Kernel support: the case gives an influence RADIUS ``R = sph_radius * spacing``; the
quintic spline has support ``3 hs``, so every kernel here uses ``hs = R / 3``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# State field indices of docs/design.md: S_P = 6 cell pressure (Pa), S_MC = 7 cell mass
from gimp_par.kernels.boundary import OPEN
from gimp_par.kernels.gimp import S_MC, S_P
from gimp_par.kernels.motion import side_faces

# The quintic spline's constant: W = QUINTIC_SIGMA / hs^2 * (its polynomial in r/hs)
QUINTIC_SIGMA = 7.0 / (478.0 * math.pi)

# Relative determinant below which the 3x3 least-squares normal matrix counts as
# singular (det / product of its diagonal, a number in [0, 1] for an SPD matrix).
LS_DET_TOL = 1.0e-6

# numba options of the loops that vectorise their sums (reassociated; such a loop must
# not store, see sph_pressure_gradient), and of those that keep them in order
_VECTOR = dict(cache=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz", "arcp"})
# the same without reassociation: sums stay in order, so LLVM vectorises no loop whose
# result could then depend on the arrays' addresses (a loop that stores gets a run-time
# overlap test of its arrays, and its vector and scalar versions sum in different orders)
_SCALAR = dict(cache=True, error_model="numpy", fastmath={"contract", "nsz", "arcp"})


# --------------------------------------------------------------------------- kernel
@numba.njit(cache=True)
def quintic_w(r, hs):
    """Quintic spline W(r) (1/m^2), Morris, Fox & Zhu 1997 (2D); r, hs in m, support 3hs."""
    q = r / hs
    if q >= 3.0:
        return 0.0
    sigma = 7.0 / (478.0 * math.pi * hs * hs)
    t3 = 3.0 - q
    w = t3 * t3 * t3 * t3 * t3
    if q < 2.0:
        t2 = 2.0 - q
        w -= 6.0 * t2 * t2 * t2 * t2 * t2
        if q < 1.0:
            t1 = 1.0 - q
            w += 15.0 * t1 * t1 * t1 * t1 * t1
    return sigma * w


@numba.njit(cache=True)
def quintic_dwdr(r, hs):
    """dW/dr (1/m^3) of the quintic spline; r, hs in m. Zero at r = 0 and r >= 3 hs."""
    q = r / hs
    if q >= 3.0:
        return 0.0
    sigma = 7.0 / (478.0 * math.pi * hs * hs)
    t3 = 3.0 - q
    d = -5.0 * t3 * t3 * t3 * t3
    if q < 2.0:
        t2 = 2.0 - q
        d += 30.0 * t2 * t2 * t2 * t2
        if q < 1.0:
            t1 = 1.0 - q
            d -= 75.0 * t1 * t1 * t1 * t1
    return sigma * d / hs


@numba.njit(cache=True)
def quintic_d2wdr2(r, hs):
    """d2W/dr2 (1/m^4) of the quintic spline; r, hs in m. Zero for r >= 3 hs."""
    q = r / hs
    if q >= 3.0:
        return 0.0
    sigma = 7.0 / (478.0 * math.pi * hs * hs)
    t3 = 3.0 - q
    d = 20.0 * t3 * t3 * t3
    if q < 2.0:
        t2 = 2.0 - q
        d -= 120.0 * t2 * t2 * t2
        if q < 1.0:
            t1 = 1.0 - q
            d += 300.0 * t1 * t1 * t1
    return sigma * d / (hs * hs)


# ------------------------------------------------------- least-squares pressure
@numba.njit(**_VECTOR, inline="always")
def _w_clipped(q):
    """quintic_w without its constant sigma, for q = r/hs >= 0, branch-free: its pieces
    clipped with max(., 0), so it is exactly 0 from q = 3 on."""
    t3 = max(3.0 - q, 0.0)
    t2 = max(2.0 - q, 0.0)
    t1 = max(1.0 - q, 0.0)
    t3s = t3 * t3
    t2s = t2 * t2
    t1s = t1 * t1
    return t3s * t3s * t3 - 6.0 * t2s * t2s * t2 + 15.0 * t1s * t1s * t1


@numba.njit(**_VECTOR)
def ls_pressure(x, y, n, h, radius, gi0, gj0, nxc, nyc, state, out_p):
    """Particle pressure (Pa) by a weighted linear least-squares fit of cell pressures.

    For each particle a < n at (x[a], y[a]) (m), fit p = c0 + c.(x - x_a) over the valid
    cell centres ((i+1/2)h, (j+1/2)h) strictly within ``radius`` (m) that carry mass
    (state[.., S_MC] > 0), weights W(r, radius/3); out_p[a] = c0. Falls back to the
    weighted mean when the normal matrix is (near-)singular (< 3 non-collinear cells),
    to 0.0 when no cell qualifies. Returns the number of (particle, cell) pairs skipped
    because the cell lies outside the local array (the ghost width is too small).
    """
    gny = state.shape[0]
    gnx = state.shape[1]
    hs = radius / 3.0
    inv_hs = 1.0 / hs
    sigma = 7.0 / (478.0 * math.pi * hs * hs)
    inv_r = 1.0 / radius
    r2max = radius * radius
    skipped = 0
    for a in range(n):
        xa = x[a]
        ya = y[a]
        i_lo = max(int(math.ceil((xa - radius) / h - 0.5)), 0)
        i_hi = min(int(math.floor((xa + radius) / h - 0.5)), nxc - 1)
        j_lo = max(int(math.ceil((ya - radius) / h - 0.5)), 0)
        j_hi = min(int(math.floor((ya + radius) / h - 0.5)), nyc - 1)
        if not (i_lo >= gi0 and i_hi < gi0 + gnx and j_lo >= gj0 and j_hi < gj0 + gny):
            # count the cells within the radius beyond the local array, then leave them out
            for j in range(j_lo, j_hi + 1):
                dy = (j + 0.5) * h - ya
                for i in range(i_lo, i_hi + 1):
                    dx = (i + 0.5) * h - xa
                    if (dx * dx + dy * dy < r2max and not (gi0 <= i < gi0 + gnx
                                                           and gj0 <= j < gj0 + gny)):
                        skipped += 1
            i_lo = max(i_lo, gi0)
            i_hi = min(i_hi, gi0 + gnx - 1)
            j_lo = max(j_lo, gj0)
            j_hi = min(j_hi, gj0 + gny - 1)
        # normal matrix in coordinates scaled by radius (dimensionless)
        s00 = 0.0
        s01 = 0.0
        s02 = 0.0
        s11 = 0.0
        s12 = 0.0
        s22 = 0.0
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        for j in range(j_lo, j_hi + 1):
            dy = (j + 0.5) * h - ya
            ey = dy * inv_r
            jl = j - gj0
            # branch-free: the quintic's pieces clipped with max(., 0) are 0 beyond the
            # radius, a cell without mass gets weight 0, and the loop only loads, so its
            # reassociated sums vectorise (1.37x faster than the branchy loop here,
            # docs/performance.md)
            for i in range(i_lo, i_hi + 1):
                dx = (i + 0.5) * h - xa
                w = sigma * _w_clipped(math.sqrt(dx * dx + dy * dy) * inv_hs)
                il = i - gi0
                has_mass = state[jl, il, S_MC] > 0.0
                w = w if has_mass else 0.0
                pc = state[jl, il, S_P] if has_mass else 0.0  # (as if skipped: no NaN * 0)
                ex = dx * inv_r
                wx = w * ex
                wy = w * ey
                s00 += w
                s01 += wx
                s02 += wy
                s11 += wx * ex
                s12 += wx * ey
                s22 += wy * ey
                b0 += w * pc
                b1 += wx * pc
                b2 += wy * pc
        if not (s00 > 0.0):
            out_p[a] = 0.0
            continue
        # cofactors of the symmetric matrix [[s00,s01,s02],[s01,s11,s12],[s02,s12,s22]]
        c00 = s11 * s22 - s12 * s12
        c01 = s02 * s12 - s01 * s22
        c02 = s01 * s12 - s02 * s11
        det = s00 * c00 + s01 * c01 + s02 * c02
        diag = s00 * s11 * s22
        if diag > 0.0 and det > LS_DET_TOL * diag:
            out_p[a] = (c00 * b0 + c01 * b1 + c02 * b2) / det
        else:
            out_p[a] = b0 / s00
    return skipped


# ------------------------------------------------------------------- cell list
@numba.njit(cache=True)
def _bin_index(v, v0, cell, nc):
    """Bin index of coordinate v (m) in [v0, v0 + nc*cell), clamped to [0, nc-1]."""
    f = (v - v0) / cell
    if not (f >= 0.0):  # also NaN
        return 0
    if f >= nc:
        return nc - 1
    return int(f)


@numba.njit(cache=True)
def build_cell_list(x, y, n, cell, x0, y0, ncx, ncy, cell_start, cell_order):
    """Stable counting sort of particles 0..n-1 into square bins of side ``cell`` (m).

    Bins cover [x0, x0+ncx*cell) x [y0, y0+ncy*cell); bin k = iy*ncx + ix; particles
    outside are clamped into the edge bins. On return the particles of bin k are
    cell_order[cell_start[k]:cell_start[k+1]] in increasing index order
    (cell_start: int64, length ncx*ncy+1; cell_order: int64, length >= n).
    Returns the number of particles that were clamped.
    """
    nb = ncx * ncy
    fill = np.zeros(nb, dtype=np.int64)
    for k in range(nb + 1):
        cell_start[k] = 0
    clamped = 0
    for a in range(n):
        fx = (x[a] - x0) / cell
        fy = (y[a] - y0) / cell
        if not (fx >= 0.0 and fx < ncx and fy >= 0.0 and fy < ncy):
            clamped += 1
        k = _bin_index(y[a], y0, cell, ncy) * ncx + _bin_index(x[a], x0, cell, ncx)
        cell_start[k + 1] += 1
    for k in range(nb):
        cell_start[k + 1] += cell_start[k]
        fill[k] = cell_start[k]
    for a in range(n):
        k = _bin_index(y[a], y0, cell, ncy) * ncx + _bin_index(x[a], x0, cell, ncx)
        cell_order[fill[k]] = a
        fill[k] += 1
    return clamped


# ------------------------------------------------------- SPH pressure gradient
# The gradient's inner loops run over one row of bins at a time, contiguous in the
# bin-sorted copies (gather_by_bin), without branches: the quintic's pieces are clipped
# with max(., 0), so pairs beyond the radius add exactly 0, and a pair at distance 0
# (the particle itself) adds f * 0 = 0 (error_model="numpy": no ZeroDivisionError
# branch). Measured on 409,600 particles: 1.5-2.1x faster than a branchy loop on a
# lattice, 2.0-2.9x on a lattice jittered by 0.3 spacing (docs/performance.md).
# Each pair of real particles is evaluated once, for both (a bin meets itself, its
# east neighbour and the row of 3 bins above it): half the kernel evaluations, 1.5x
# faster than visiting the 3 x 3 bins of every particle (docs/performance.md). The pair loop
# is one scalar loop (_SCALAR, no reassociation): its ranges are short, and on an
# Ice Lake (AVX-512) machine three loops with vectorised sums were 1.65x slower
# (developed dam break, 3,200 particles: 1.89 against 1.13-1.17 ms; a/h 160 at 4 x 4
# per cell, the SPH phase 296 against 212 ms; docs/performance.md).
# The wall images' row sums are inlined into it and follow its flags.


@numba.njit(cache=True)
def gather_by_bin(order, n, x, y, p, vol, xs, ys, ps, vs):
    """xs[k] = x[order[k]] (and y, p, vol) for k < n: copies in cell-list order."""
    for k in range(n):
        o = order[k]
        xs[k] = x[o]
        ys[k] = y[o]
        ps[k] = p[o]
        vs[k] = vol[o]


@numba.njit(**_VECTOR)
def _dwdr_over_r(rr, inv_hs, r2floor):
    """D(q) / r (1/m) for the squared distance rr (m^2), floored at r2floor: the quintic's
    dW/dr without its constant sigma/hs, pieces clipped with max(., 0), q = r/hs."""
    rr = max(rr, r2floor)
    inv_r = 1.0 / math.sqrt(rr)
    q = rr * inv_r * inv_hs
    t3 = max(3.0 - q, 0.0)
    t2 = max(2.0 - q, 0.0)
    t1 = max(1.0 - q, 0.0)
    t3 *= t3
    t2 *= t2
    t1 *= t1
    return (-5.0 * t3 * t3 + 30.0 * t2 * t2 - 75.0 * t1 * t1) * inv_r


@numba.njit(**_VECTOR, inline="always")
def _pair_term(pre, rr, inv_hs, r2floor, variable, ra, rb):
    """pre x _dwdr_over_r of one pair at squared distance rr (m^2): with one radius for
    all (not variable) the kernel's constant is left to the caller; with per-particle
    radii ra, rb (m) the pair takes the mean radius and carries its own constant
    sigma / hs^3."""
    if variable:
        ihs = 6.0 / (ra + rb)
        return pre * (QUINTIC_SIGMA * ihs * ihs * ihs) * _dwdr_over_r(rr, ihs, r2floor)
    return pre * _dwdr_over_r(rr, inv_hs, r2floor)


@numba.njit(**_VECTOR, inline="always")
def _row_image(xa, ya, pa, ra, lo, hi, xs, ys, ps, vs, rs, inv_hs, r2floor, mx, cx, my, cy,
               rho0, gx, gy):
    """sum_b (p_a + p_b') D(q_b') V_b (x_a - x_b') / r_b' over the images
    b' = (mx x_b + cx, my y_b + cy) of b in [lo, hi) of the sorted copies, whose pressure
    is p_b' = p_b + rho0 g.(x_b' - x_b) (hydrostatic mirror); D is the quintic's dW/dr
    without its constant sigma/hs (q = r/hs). With per-particle radii (rs not empty, ra
    a's radius) each pair takes the mean radius and carries its kernel's constant."""
    sx = 0.0
    sy = 0.0
    variable = rs.size > 0
    for m in range(lo, hi):
        xb = mx * xs[m] + cx
        yb = my * ys[m] + cy
        dx = xa - xb
        dy = ya - yb
        pb = ps[m] + rho0 * (gx * (xb - xs[m]) + gy * (yb - ys[m]))
        rb = rs[m] if variable else ra
        f = _pair_term((pa + pb) * vs[m], dx * dx + dy * dy, inv_hs, r2floor, variable,
                       ra, rb)
        sx += f * dx
        sy += f * dy
    return sx, sy


@numba.njit(cache=True, error_model="numpy", inline="always")
def _row_min(xa, ya, lo, hi, xs, ys, skip):
    """Smallest squared distance (m^2) from (xa, ya) to the sorted copies [lo, hi) but
    index `skip` (the particle itself); min() without a branch on the distances."""
    best = np.inf
    for m in range(lo, min(hi, skip)):
        dx = xa - xs[m]
        dy = ya - ys[m]
        best = min(best, dx * dx + dy * dy)
    for m in range(max(lo, skip + 1), hi):
        dx = xa - xs[m]
        dy = ya - ys[m]
        best = min(best, dx * dx + dy * dy)
    return best


@numba.njit(**_VECTOR, inline="always")
def _image_bins_sum(qx, qy, xa, ya, pa, ra, mx, cx, my, cy, xs, ys, ps, vs, rs, inv_hs,
                    r2floor, cell, x0, y0, ncx, ncy, cell_start, rho0, gx, gy):
    """The image row sums over the 3 x 3 bins around the point (qx, qy) (m)."""
    ix = _bin_index(qx, x0, cell, ncx)
    iy = _bin_index(qy, y0, cell, ncy)
    jx0 = max(ix - 1, 0)
    jx1 = min(ix + 1, ncx - 1)
    sx = 0.0
    sy = 0.0
    for jy in range(max(iy - 1, 0), min(iy + 2, ncy)):
        lo = cell_start[jy * ncx + jx0]
        hi = cell_start[jy * ncx + jx1 + 1]
        tx, ty = _row_image(xa, ya, pa, ra, lo, hi, xs, ys, ps, vs, rs, inv_hs, r2floor,
                            mx, cx, my, cy, rho0, gx, gy)
        sx += tx
        sy += ty
    return sx, sy


@numba.njit(**_SCALAR)
def sph_pressure_gradient(xs, ys, ps, vs, rs, order, n_own, n_all, radius, cell, x0, y0,
                          ncx, ncy, cell_start, bnd, lx, ly, h, rho0, gx, gy,
                          want_min, acc_x, acc_y, out_gx, out_gy):
    """SPH pressure gradient (Pa/m), METHOD.md eq. 7, for the owned particles.

    <grad p>_a = sum_b (p_a + p_b) dW/dr(r_ab, radius/3) (x_a - x_b)/r_ab V_b over
    b != a within ``radius`` (m): owned and ghost particles, given as the copies
    xs, ys, ps (absolute pressure, Pa), vs (V_b, m^2) sorted by bin with ``order``
    (build_cell_list over n_all particles, bin side ``cell`` >= radius, then
    gather_by_bin); order[k] < n_own marks an owned particle. Each pair of real
    particles is evaluated once (the term is antisymmetric but for its volume factor):
    a bin meets itself, its east neighbour and the three bins above it, and the sums
    gather in acc_x, acc_y (scratch, length >= n_all, in the sorted order). bnd: the
    boundary (kernels/boundary.py), whose faces of side h lie at x = 0, lx, y = 0, ly (m): each
    wall (the face level with a) within the radius of a adds the mirror images b' of
    all particles (a's own image included) with p_b' = p_b + rho0 g.(x_b' - x_b) (rho0
    in kg/m^3, g = (gx, gy) m/s^2) and V_b; a corner adds the doubly reflected images.
    rs: empty, or each particle's own radius (m, sorted like xs, none above ``radius``):
    a pair then takes the mean of its two radii (docs/method.md, "Porous media").
    Writes out_gx[i], out_gy[i] for the owned particles i = order[k] < n_own. Returns,
    if want_min, the smallest distance (m) within the radius between an owned particle
    and another real one (inf if none; 0 for coincident particles), else inf.
    """
    if cell < radius:
        raise ValueError("sph_pressure_gradient: cell list bin smaller than the radius")
    hs = radius / 3.0
    coef = 7.0 / (478.0 * math.pi * hs * hs) / hs  # quintic dW/dr = coef * D(q)
    inv_hs = 1.0 / hs
    r2max = radius * radius
    r2floor = 1e-24 * r2max
    dmin2 = np.inf
    variable = rs.size > 0
    ra = radius
    for k in range(n_all):
        acc_x[k] = 0.0
        acc_y[k] = 0.0
    for k in range(n_all):
        xa = xs[k]
        ya = ys[k]
        pa = ps[k]
        va = vs[k]
        if variable:
            ra = rs[k]
        ix = _bin_index(xa, x0, cell, ncx)
        iy = _bin_index(ya, y0, cell, ncy)
        # two contiguous ranges: the rest of a's bin and the bin east of it, then the
        # row of 3 bins above
        sx = 0.0
        sy = 0.0
        for part in range(2):
            if part == 0:
                lo = k + 1
                hi = cell_start[iy * ncx + min(ix + 1, ncx - 1) + 1]
            elif iy + 1 < ncy:
                up = (iy + 1) * ncx
                lo = cell_start[up + max(ix - 1, 0)]
                hi = cell_start[up + min(ix + 1, ncx - 1) + 1]
            else:
                break
            # one scalar loop: the pair ranges are short (a bin and its neighbours,
            # 5-30 particles), too short for vector loops to pay (measured on an AVX-512
            # CPU: three loops, the sums vectorised, 1.9-2.5 ms for 3,200 particles; this
            # loop 1.2 ms); its sums are not reassociated, so no vector version with a
            # run-time test of the arrays' addresses can sum in another order
            for m in range(lo, hi):
                dx = xa - xs[m]
                dy = ya - ys[m]
                rb = rs[m] if variable else ra
                d = _pair_term(pa + ps[m], dx * dx + dy * dy, inv_hs, r2floor, variable,
                               ra, rb)
                fb = d * vs[m]
                sx += fb * dx
                sy += fb * dy
                fa = d * va
                acc_x[m] -= fa * dx
                acc_y[m] -= fa * dy
        acc_x[k] += sx
        acc_y[k] += sy
    for k in range(n_all):
        a = order[k]
        if a >= n_own:
            continue
        xa = xs[k]
        ya = ys[k]
        pa = ps[k]
        if variable:
            ra = rs[k]
        sx = acc_x[k]
        sy = acc_y[k]
        if want_min:
            ix = _bin_index(xa, x0, cell, ncx)
            iy = _bin_index(ya, y0, cell, ncy)
            jx0 = max(ix - 1, 0)
            jx1 = min(ix + 1, ncx - 1)
            for jy in range(max(iy - 1, 0), min(iy + 2, ncy)):
                rr = _row_min(xa, ya, cell_start[jy * ncx + jx0],
                              cell_start[jy * ncx + jx1 + 1], xs, ys, k)
                if rr < dmin2 and rr < r2max:
                    dmin2 = rr
        if not (xa >= radius and lx - xa >= radius and ya >= radius
                and ly - ya >= radius):
            walls = side_faces(xa, ya, bnd.kind, lx, ly, h)
            # images: per axis 0 = none, 1 = low wall (x=0 / y=0), 2 = high wall (lx /
            # ly); every combination of reachable walls, one reflection per axis at most
            # (corners give the doubly reflected images)
            for kx in range(3):
                if kx == 1 and not (walls[0] != OPEN and xa < radius):
                    continue
                if kx == 2 and not (walls[1] != OPEN and lx - xa < radius):
                    continue
                mx = 1.0 if kx == 0 else -1.0
                cx = 2.0 * lx if kx == 2 else 0.0
                for ky in range(3):
                    if kx == 0 and ky == 0:
                        continue
                    if ky == 1 and not (walls[2] != OPEN and ya < radius):
                        continue
                    if ky == 2 and not (walls[3] != OPEN and ly - ya < radius):
                        continue
                    my = 1.0 if ky == 0 else -1.0
                    cy = 2.0 * ly if ky == 2 else 0.0
                    # the map is an involution: search the bins around a's image
                    tx, ty = _image_bins_sum(mx * xa + cx, my * ya + cy, xa, ya, pa, ra,
                                             mx, cx, my, cy, xs, ys, ps, vs, rs, inv_hs,
                                             r2floor, cell, x0, y0, ncx, ncy, cell_start,
                                             rho0, gx, gy)
                    sx += tx
                    sy += ty
        if variable:  # each pair carried its own kernel constant
            out_gx[a] = sx
            out_gy[a] = sy
        else:
            out_gx[a] = coef * sx
            out_gy[a] = coef * sy
    return math.sqrt(dmin2)


# ------------------------------------------------------ lattice normalisation
@numba.njit(cache=True)
def lattice_gradient_factor(spacing, radius):
    """1 / B_xx of the kernel gradient on the uniform square lattice of the particles.

    B_xx = -sum_b dW/dr(r_b) x_b^2 / r_b * s^2 over the lattice points b != 0 within the
    radius; it is 1 for exact quadrature (about 0.988 at R = 2.4 s). Multiplying eq. 7
    by this factor makes it exact for linear pressure fields on the reference lattice,
    so still water on the initial lattice feels exactly its hydrostatic gradient.
    """
    hs = radius / 3.0
    m = int(math.ceil(radius / spacing)) + 1
    bxx = 0.0
    for j in range(-m, m + 1):
        for i in range(-m, m + 1):
            if i == 0 and j == 0:
                continue
            xb = i * spacing
            yb = j * spacing
            r = math.sqrt(xb * xb + yb * yb)
            if r >= radius:
                continue
            bxx -= quintic_dwdr(r, hs) * xb * xb / r * spacing * spacing
    return 1.0 / bxx


# ---------------------------------------------------- lattice stability analysis
def lattice_dynamical_matrix(kx: float, ky: float, radius: float) -> np.ndarray:
    """Dynamical matrix D(k) (2x2, per unit spacing^-4) of eq. 7 on the unit square lattice.

    Under a locally uniform pressure P, eq. 7 is the force of the pair potential
    phi(r) = (2 P V / rho) W(r) (the lattice factor of lattice_gradient_factor aside),
    so a small displacement u_a of the lattice particles obeys
    u_a'' = -sum_b H(r_b) (u_a - u_b), H = grad grad W. A plane wave u = e exp(i k.x)
    has omega^2 e = (2 P V / rho) D(k) e with D(k) = sum_b H(r_b) (1 - cos k.r_b).
    A negative eigenvalue of D for some k means the lattice is linearly unstable:
    still water drifts away from it at a rate that grows with the pressure.
    k in rad per spacing, radius in spacings (the case's ``method.sph_radius``).
    """
    hs = radius / 3.0
    m = int(math.ceil(radius)) + 1
    d = np.zeros((2, 2))
    for j in range(-m, m + 1):
        for i in range(-m, m + 1):
            if i == 0 and j == 0:
                continue
            r = math.hypot(i, j)
            if r >= radius:
                continue
            ex, ey = i / r, j / r
            w1 = quintic_dwdr(r, hs) / r
            w2 = quintic_d2wdr2(r, hs)
            c = 1.0 - math.cos(kx * i + ky * j)
            d[0, 0] += c * (w2 * ex * ex + w1 * (1.0 - ex * ex))
            d[0, 1] += c * (w2 - w1) * ex * ey
            d[1, 1] += c * (w2 * ey * ey + w1 * (1.0 - ey * ey))
    d[1, 0] = d[0, 1]
    return d


def lattice_stability(radius: float, nk: int = 33) -> float:
    """Smallest eigenvalue of D(k) over the Brillouin zone, relative to the largest.

    Negative: the square particle lattice is unstable under eq. 7 at this influence
    radius (spacings); zero (k = 0 only) or positive: stable. The zone [0, pi]^2 is
    sampled on nk x nk points (D is even in each component of k). Dimensionless.
    """
    ks = np.linspace(0.0, math.pi, nk)
    lo, hi = np.inf, 0.0
    for kx in ks:
        for ky in ks:
            ev = np.linalg.eigvalsh(lattice_dynamical_matrix(kx, ky, radius))
            lo = min(lo, ev[0])
            hi = max(hi, ev[1])
    return lo / hi
