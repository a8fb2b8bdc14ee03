"""Unit tests of gimp_par.kernels.sph (no MPI; safe to run as 2 copies at once)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gimp_par.kernels import sph
from gimp_par.kernels.boundary import BoundaryArrays

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

RHO, G = 1000.0, 9.8


# ----------------------------------------------------------------- helpers
def lattice(nx, ny, s, x0=0.0, y0=0.0):
    """Particles at the centres of an nx x ny lattice of spacing s (m)."""
    gx, gy = np.meshgrid(x0 + (np.arange(nx) + 0.5) * s, y0 + (np.arange(ny) + 0.5) * s)
    return gx.ravel().copy(), gy.ravel().copy()


def boundary_kinds(walls, lx, ly, h):
    """The boundary of sides that are walls or open as a whole (free-slip walls)."""
    n = max(round(lx / h), round(ly / h), 1)
    sides = np.asarray(walls, np.int64)
    return BoundaryArrays(np.repeat(sides[:, None], n, axis=1), np.zeros((4, n)),
                          np.zeros(4, np.int64), np.zeros((0, 4), np.int64), sides)


def gradient(x, y, p, vol, radius, walls, lx, ly, n_own=None, rho0=RHO, g=(0.0, -G),
             want_min=True, radii=None):
    """Cell list over [-radius, lx+radius] x [-radius, ly+radius], then the gradient
    (with per-particle radii, none above `radius`, if `radii` is given)."""
    n = len(x)
    n_own = n if n_own is None else n_own
    cell = radius
    x0 = y0 = -cell
    ncx = int(math.ceil(lx / cell)) + 2
    ncy = int(math.ceil(ly / cell)) + 2
    cs = np.zeros(ncx * ncy + 1, np.int64)
    co = np.zeros(n, np.int64)
    sph.build_cell_list(x, y, n, cell, x0, y0, ncx, ncy, cs, co)
    xs, ys, ps, vs = (np.full(n, np.nan) for _ in range(4))
    sph.gather_by_bin(co, n, x, y, p, vol, xs, ys, ps, vs)
    rs = np.empty(0) if radii is None else np.asarray(radii, float)[co]
    ox = np.full(n, np.nan)
    oy = np.full(n, np.nan)
    dmin = sph.sph_pressure_gradient(
        xs, ys, ps, vs, rs, co, n_own, n, radius, cell, x0, y0, ncx, ncy, cs,
        boundary_kinds(walls, lx, ly, radius), lx, ly, radius, rho0, g[0], g[1], want_min,
        np.full(n, np.nan), np.full(n, np.nan), ox, oy)
    return ox, oy, dmin


def brute_gradient(x, y, p, vol, radius, walls, lx, ly, rho0=RHO, g=(0.0, -G),
                   radii=None):
    """O(N^2) reference with explicit mirror particles (same rules as the kernel; a pair
    takes the mean of its radii if `radii` is given)."""
    n = len(x)
    ox, oy = np.zeros(n), np.zeros(n)
    for a in range(n):
        xs = [(1.0, 0.0)]
        if walls[0] and x[a] < radius:
            xs.append((-1.0, 0.0))
        if walls[1] and lx - x[a] < radius:
            xs.append((-1.0, 2 * lx))
        ys = [(1.0, 0.0)]
        if walls[2] and y[a] < radius:
            ys.append((-1.0, 0.0))
        if walls[3] and ly - y[a] < radius:
            ys.append((-1.0, 2 * ly))
        for mx, cx in xs:
            for my, cy in ys:
                real = mx == 1.0 and my == 1.0
                for b in range(n):
                    if real and b == a:
                        continue
                    xb, yb = mx * x[b] + cx, my * y[b] + cy
                    dx, dy = x[a] - xb, y[a] - yb
                    r = math.hypot(dx, dy)
                    rab = radius if radii is None else 0.5 * (radii[a] + radii[b])
                    hs = rab / 3.0
                    if r >= rab or r == 0.0:
                        continue
                    pb = p[b] + rho0 * (g[0] * (xb - x[b]) + g[1] * (yb - y[b]))
                    f = (p[a] + pb) * sph.quintic_dwdr(r, hs) * vol[b] / r
                    ox[a] += f * dx
                    oy[a] += f * dy
    return ox, oy


# ------------------------------------------------------------------ kernel
def test_state_field_indices_follow_design():
    assert (sph.S_P, sph.S_MC) == (6, 7)


@pytest.mark.parametrize("hs", [1.0, 0.0029])
def test_quintic_integrates_to_one(hs):
    r = np.linspace(0.0, 3.0 * hs, 300001)
    w = np.array([sph.quintic_w(ri, hs) for ri in r])
    assert abs(np.trapezoid(2.0 * np.pi * r * w, r) - 1.0) < 1e-6
    assert sph.quintic_w(3.0 * hs, hs) == 0.0
    assert sph.quintic_w(3.5 * hs, hs) == 0.0
    assert np.all(np.diff(w) <= 1e-12 * w[0])  # monotone decreasing


def test_quintic_dwdr_matches_finite_differences():
    hs = 0.8
    eps = 1e-6
    for r in np.linspace(0.01, 2.99, 97) * hs:
        fd = (sph.quintic_w(r + eps, hs) - sph.quintic_w(r - eps, hs)) / (2 * eps)
        d = sph.quintic_dwdr(r, hs)
        assert abs(d - fd) < 1e-6 * (abs(fd) + 1e-3 * abs(sph.quintic_dwdr(hs, hs)))
        assert d <= 0.0
    assert sph.quintic_dwdr(0.0, hs) == pytest.approx(0.0, abs=1e-14)
    assert sph.quintic_dwdr(3.0 * hs, hs) == 0.0


def test_quintic_d2wdr2_matches_finite_differences():
    hs = 0.9
    eps = 1e-6
    scale = abs(sph.quintic_d2wdr2(0.0, hs))
    for r in np.linspace(0.01, 2.99, 97) * hs:
        fd = (sph.quintic_dwdr(r + eps, hs) - sph.quintic_dwdr(r - eps, hs)) / (2 * eps)
        assert abs(sph.quintic_d2wdr2(r, hs) - fd) < 1e-6 * (abs(fd) + 1e-3 * scale)
    assert sph.quintic_d2wdr2(3.0 * hs, hs) == 0.0


@pytest.mark.parametrize("kx, ky, ex, ey", [
    (2 * math.pi / 5, 0.0, 0.0, 1.0),        # transverse (shear) wave along x
    (0.0, 0.8 * math.pi, 1.0, 0.0),          # the unstable mode of R = 2.4
    (2 * math.pi / 3, 2 * math.pi / 7, 0.6, 0.8),
])
@pytest.mark.parametrize("radius", [2.4, 2.7])
def test_lattice_dynamical_matrix_is_the_linear_response_of_eq7(radius, kx, ky, ex, ey):
    """Displace a unit lattice under uniform pressure P by eps e cos(k.x): the change of
    the eq. 7 gradient at a central particle is 2 P V eps D(k) e (the analysis's claim)."""
    m = 8
    x, y = lattice(2 * m + 1, 2 * m + 1, 1.0, -m - 0.5, -m - 0.5)
    centre = int(np.argmin(x * x + y * y))
    n = len(x)
    P, eps = 1000.0, 1e-6
    p, vol = np.full(n, P), np.ones(n)
    g0x, g0y, _ = gradient(x, y, p, vol, radius, [0, 0, 0, 0], 2 * m + 1, 2 * m + 1,
                           g=(0.0, 0.0))
    phase = np.cos(kx * x + ky * y)
    g1x, g1y, _ = gradient(x + eps * ex * phase, y + eps * ey * phase, p, vol, radius,
                           [0, 0, 0, 0], 2 * m + 1, 2 * m + 1, g=(0.0, 0.0))
    measured = np.array([g1x[centre] - g0x[centre], g1y[centre] - g0y[centre]])
    predicted = 2 * P * eps * sph.lattice_dynamical_matrix(kx, ky, radius) @ [ex, ey]
    assert np.allclose(measured, predicted, rtol=1e-4, atol=1e-6 * 2 * P * eps)


def test_paper_radius_makes_the_lattice_unstable_and_2_7_does_not():
    """The still-water drift of docs/method.md: at the paper's 2.4 spacings a shear mode
    of the square lattice has a negative eigenvalue; 2.55-2.8 has none."""
    assert sph.lattice_stability(2.4) < -1e-3
    assert sph.lattice_stability(2.1) < sph.lattice_stability(2.4)
    for radius in (2.55, 2.7, 2.8):
        assert sph.lattice_stability(radius) >= -1e-12
    assert sph.lattice_stability(3.0) < -1e-3
    assert np.allclose(sph.lattice_dynamical_matrix(0.0, 0.0, 2.7), 0.0)


# --------------------------------------------------- least-squares pressure
def make_state(nxc, nyc, h, gi0, gj0, gnx, gny, pfun, wet):
    """Local ghosted state[jl, il, 8] with p = pfun(xc, yc) and mass 1 on wet cells.

    Padding (outside the valid global range) gets garbage with mass, to check that the
    kernel never reads it; dry cells get garbage pressure.
    """
    st = np.zeros((gny, gnx, 8))
    for jl in range(gny):
        for il in range(gnx):
            i, j = il + gi0, jl + gj0
            xc, yc = (i + 0.5) * h, (j + 0.5) * h
            if not (0 <= i < nxc and 0 <= j < nyc):
                st[jl, il, sph.S_P] = 1e9
                st[jl, il, sph.S_MC] = 1.0
            elif wet(xc, yc):
                st[jl, il, sph.S_P] = pfun(xc, yc)
                st[jl, il, sph.S_MC] = 1.0
            else:
                st[jl, il, sph.S_P] = -7e8
    return st


def lin(xc, yc):
    return 1234.5 + 8.0e3 * xc - 9.8e3 * yc


def test_ls_pressure_linear_interior_and_free_surface():
    h, nxc, nyc = 0.01, 30, 20
    radius = 2.4 * h
    rng = np.random.default_rng(1)
    ys = 0.123  # free surface: cells above are dry
    st = make_state(nxc, nyc, h, -3, -3, nxc + 6, nyc + 6, lin, lambda xc, yc: yc < ys)
    # interior, near the free surface, and near the tank walls (no cells beyond them)
    xs = np.concatenate([rng.uniform(0.05, 0.25, 40), rng.uniform(0.0, 0.3, 40)])
    yy = np.concatenate([rng.uniform(0.03, 0.10, 40), rng.uniform(0.0, ys, 40)])
    out = np.full(80, np.nan)
    skipped = sph.ls_pressure(xs, yy, 80, h, radius, -3, -3, nxc, nyc, st, out)
    assert skipped == 0
    assert np.max(np.abs(out - lin(xs, yy))) < 1e-10 * np.max(np.abs(lin(xs, yy)))


def test_ls_pressure_fallbacks():
    h, nxc, nyc = 0.01, 10, 10
    radius = 2.4 * h
    hs = radius / 3.0
    xa, ya = np.array([0.05]), np.array([0.05])
    out = np.zeros(1)

    def one(wet_cells):
        def wet(xc, yc):
            return (round(xc / h - 0.5), round(yc / h - 0.5)) in wet_cells

        st = make_state(nxc, nyc, h, 0, 0, nxc, nyc, lin, wet)
        assert sph.ls_pressure(xa, ya, 1, h, radius, 0, 0, nxc, nyc, st, out) == 0
        return out[0]

    def wmean(cells):
        w = [sph.quintic_w(math.hypot((i + 0.5) * h - 0.05, (j + 0.5) * h - 0.05), hs)
             for i, j in cells]
        pc = [lin((i + 0.5) * h, (j + 0.5) * h) for i, j in cells]
        return np.dot(w, pc) / np.sum(w)

    assert one(set()) == 0.0
    assert one({(4, 4)}) == pytest.approx(lin(0.045, 0.045), rel=1e-14)
    for cells in ({(4, 4), (6, 5)}, {(3, 3), (4, 4), (5, 5)}):  # 2 cells, 3 collinear
        val = one(cells)
        assert np.isfinite(val)
        assert val == pytest.approx(wmean(cells), rel=1e-12)
    # 3 non-collinear cells: the plane through them is exact
    assert one({(4, 4), (5, 4), (4, 5)}) == pytest.approx(lin(0.05, 0.05), rel=1e-10)
    # a cell at distance >= radius does not count
    assert one({(6, 4)}) == pytest.approx(lin(0.065, 0.045), rel=1e-14)  # r 0.0158 < R
    assert one({(7, 4)}) == 0.0  # r = 0.0255 > R = 0.024


def test_ls_pressure_counts_cells_outside_local_array():
    h, nxc, nyc = 0.01, 30, 30
    radius = 2.4 * h
    gi0, gj0, gnx, gny = 10, 10, 10, 10  # local array: global cells 10..19
    st = make_state(nxc, nyc, h, gi0, gj0, gnx, gny, lin, lambda xc, yc: True)
    xa, ya = np.array([0.101, 0.15]), np.array([0.15, 0.15])
    out = np.zeros(2)
    skipped = sph.ls_pressure(xa, ya, 2, h, radius, gi0, gj0, nxc, nyc, st, out)
    expect = 0
    for i in range(nxc):
        for j in range(nyc):
            if math.hypot((i + 0.5) * h - xa[0], (j + 0.5) * h - ya[0]) < radius:
                expect += not (gi0 <= i < gi0 + gnx and gj0 <= j < gj0 + gny)
    assert expect > 0 and skipped == expect
    assert np.allclose(out, lin(xa, ya), rtol=1e-10)  # the rest still fits the plane


# --------------------------------------------------------------- cell list
def test_build_cell_list_stable_and_clamped():
    rng = np.random.default_rng(2)
    n, cell, x0, y0, ncx, ncy = 500, 0.1, -0.2, 0.3, 7, 5
    x = rng.uniform(x0 - 0.3, x0 + ncx * cell + 0.3, n)
    y = rng.uniform(y0 - 0.3, y0 + ncy * cell + 0.3, n)
    x[:3] = [x0, x0 + ncx * cell, np.nan]  # edges (and a NaN, clamped to bin 0)
    cs = np.full(ncx * ncy + 1, -5, np.int64)
    co = np.full(n, -5, np.int64)
    clamped = sph.build_cell_list(x, y, n, cell, x0, y0, ncx, ncy, cs, co)
    ix = np.clip(np.floor((x - x0) / cell), 0, ncx - 1)
    ix[2] = 0
    iy = np.clip(np.floor((y - y0) / cell), 0, ncy - 1)
    k = (iy * ncx + ix).astype(np.int64)
    assert cs[0] == 0 and cs[-1] == n and np.all(np.diff(cs) >= 0)
    assert np.array_equal(co, np.argsort(k, kind="stable"))
    inside = (x >= x0) & (x < x0 + ncx * cell) & (y >= y0) & (y < y0 + ncy * cell)
    assert clamped == n - np.count_nonzero(inside)


# ------------------------------------------------------ SPH pressure gradient
S = 0.00365  # the paper's spacing (m)
R = 2.4 * S  # influence radius, hs = 0.8 S


def test_constant_pressure_gives_zero_gradient():
    x, y = lattice(16, 16, S)
    p = np.full(x.size, 5.0e3)
    vol = np.full(x.size, S * S)
    gx, gy, dmin = gradient(x, y, p, vol, R, [0, 0, 0, 0], 16 * S, 16 * S)
    inner = (x > 3 * S) & (x < 13 * S) & (y > 3 * S) & (y < 13 * S)
    assert np.max(np.hypot(gx[inner], gy[inner])) < 1e-10 * 5.0e3 / S
    assert dmin == pytest.approx(S, rel=1e-12)


def test_linear_pressure_gradient_interior():
    # measured: relative error 1.22% in both components (uniform lattice, R = 2.4 S);
    # the (p_a + p_b) form on a lattice is scale invariant, so S does not matter
    x, y = lattice(20, 20, S)
    ax, ay = 3.0e5, -9.8e3
    p = 2.0e3 + ax * x + ay * y
    vol = np.full(x.size, S * S)
    gx, gy, _ = gradient(x, y, p, vol, R, [0, 0, 0, 0], 20 * S, 20 * S)
    inner = (x > 3 * S) & (x < 17 * S) & (y > 3 * S) & (y < 17 * S)
    assert np.max(np.abs(gx[inner] / ax - 1.0)) < 0.02
    assert np.max(np.abs(gy[inner] / ay - 1.0)) < 0.02


def test_hydrostatic_column_with_and_without_mirrors():
    nx, ny = 20, 24
    lx, h_col = nx * S, ny * S
    x, y = lattice(nx, ny, S)
    p = RHO * G * (h_col - y)
    vol = np.full(x.size, S * S)
    gx, gy, _ = gradient(x, y, p, vol, R, [1, 1, 1, 0], lx, 2 * h_col)
    ratio = gy / (-RHO * G)
    bottom = y < R  # every particle within reach of the bottom wall, corners included
    interior = (x > 3 * S) & (x < lx - 3 * S) & (y > 3 * S) & (y < h_col - 3 * S)
    # measured: 0.98775 at the bottom, equal to the interior value (the mirrors continue
    # the lattice and the hydrostatic pressure exactly), |gx| < 1e-12 rho g everywhere
    assert np.all(np.abs(ratio[bottom] - 1.0) < 0.015)
    assert np.max(np.abs(ratio[bottom] - ratio[interior].mean())) < 1e-9
    assert np.max(np.abs(gx[y < h_col - R])) < 1e-9 * RHO * G
    # without mirrors the truncated support dominates: bottom ratio -22.6 (-19.2 at the
    # corners; wrong sign, growing with the column height in spacings, here 24)
    gx0, gy0, _ = gradient(x, y, p, vol, R, [0, 0, 0, 0], lx, 2 * h_col)
    ratio0 = gy0 / (-RHO * G)
    assert np.all(ratio0[y < S] < -10.0)
    assert np.max(np.abs(gx0[x < S])) > 10.0 * RHO * G


def test_clustered_pair_is_repulsive():
    d = 0.3 * S
    x = np.array([0.5, 0.5 + d * 0.6])
    y = np.array([0.5, 0.5 + d * 0.8])
    p = np.array([2.0e3, 3.0e3])
    gx, gy, dmin = gradient(x, y, p, np.full(2, S * S), R, [1, 1, 1, 1], 1.0, 1.0)
    for a, b in ((0, 1), (1, 0)):
        force = -np.array([gx[a], gy[a]]) / RHO
        sep = np.array([x[a] - x[b], y[a] - y[b]])
        assert np.dot(force, sep) > 0.0
        cross = force[0] * sep[1] - force[1] * sep[0]  # force along the separation
        assert abs(cross) < 1e-12 * np.linalg.norm(force) * d
    assert dmin == pytest.approx(d, rel=1e-12)


def jittered_particles(rng: np.random.Generator, nx: int, ny: int):
    """An nx x ny lattice jittered by up to 0.3 spacing, with random pressures (Pa) and
    volumes (m^2)."""
    x, y = lattice(nx, ny, S)
    x += rng.uniform(-0.3, 0.3, x.size) * S
    y += rng.uniform(-0.3, 0.3, y.size) * S
    p = rng.uniform(1.0e3, 3.0e3, x.size)
    vol = rng.uniform(0.8, 1.2, x.size) * S * S
    return x, y, p, vol


def test_mirrors_match_brute_force_and_dmin_ignores_mirrors():
    rng = np.random.default_rng(3)
    nx, ny = 9, 8
    lx, ly = nx * S, ny * S
    x, y, p, vol = jittered_particles(rng, nx, ny)
    x[0], y[0] = 0.02 * S, 0.01 * S  # hugging the corner: its own images are close
    for walls in ([1, 1, 1, 1], [1, 0, 1, 0], [0, 1, 0, 1]):
        gx, gy, dmin = gradient(x, y, p, vol, R, walls, lx, ly, g=(1.5, -G))
        bx, by = brute_gradient(x, y, p, vol, R, walls, lx, ly, g=(1.5, -G))
        scale = np.max(np.hypot(bx, by))
        assert np.max(np.abs(gx - bx)) < 1e-12 * scale
        assert np.max(np.abs(gy - by)) < 1e-12 * scale
        dd = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
        np.fill_diagonal(dd, np.inf)
        assert dmin == dd.min()


def test_per_particle_radii_match_brute_force():
    # each pair takes the mean of its radii, wall images included
    rng = np.random.default_rng(5)
    nx, ny = 9, 8
    lx, ly = nx * S, ny * S
    x, y, p, vol = jittered_particles(rng, nx, ny)
    radii = rng.uniform(0.7, 1.0, x.size) * R
    for walls in ([1, 1, 1, 1], [0, 1, 0, 1]):
        gx, gy, _ = gradient(x, y, p, vol, R, walls, lx, ly, g=(1.5, -G), radii=radii)
        bx, by = brute_gradient(x, y, p, vol, R, walls, lx, ly, g=(1.5, -G), radii=radii)
        scale = np.max(np.hypot(bx, by))
        assert np.max(np.abs(gx - bx)) < 1e-12 * scale
        assert np.max(np.abs(gy - by)) < 1e-12 * scale
    # all radii equal to R: the uniform kernel's result, to rounding
    gx, gy, _ = gradient(x, y, p, vol, R, [1, 1, 1, 1], lx, ly, radii=np.full(x.size, R))
    ux, uy, _ = gradient(x, y, p, vol, R, [1, 1, 1, 1], lx, ly)
    assert np.max(np.abs(gx - ux) + np.abs(gy - uy)) < 1e-12 * np.max(np.hypot(ux, uy))


def test_radius_in_own_spacings_keeps_a_spread_lattice_exact():
    # pore water that entered a zone of porosity n spreads to the spacing s / sqrt(n),
    # each particle standing for the space V / n (docs/method.md, "Porous media"). A
    # radius fixed at 2.7 s then spans 1.89 of its spacings and eq. 7 feels only part of
    # a linear pressure; 2.7 of its own spacings give the lattice's exact gradient again
    n = 0.49
    s = S / math.sqrt(n)
    r0 = 2.7 * S
    x, y = lattice(24, 24, s)
    ax, ay = 3.0e5, -9.8e3
    p = 2.0e3 + ax * x + ay * y
    vol = np.full(x.size, s * s)  # V / n
    kappa = sph.lattice_gradient_factor(S, r0)
    inner = (x > 5 * s) & (x < 19 * s) & (y > 5 * s) & (y < 19 * s)
    radii = np.full(x.size, r0 / math.sqrt(n))
    gx, gy, _ = gradient(x, y, p, vol, r0 / math.sqrt(n), [0, 0, 0, 0], 24 * s, 24 * s,
                         radii=radii)
    assert np.max(np.abs(kappa * gx[inner] / ax - 1.0)) < 1e-9
    assert np.max(np.abs(kappa * gy[inner] / ay - 1.0)) < 1e-9
    fx, fy, _ = gradient(x, y, p, vol, r0, [0, 0, 0, 0], 24 * s, 24 * s)
    fixed = kappa * fx[inner] / ax
    print("fixed radius: gradient ratio", fixed.min(), fixed.max())
    assert np.all(np.abs(fixed - 1.0) > 0.05)


def test_order_independence_and_ghosts():
    rng = np.random.default_rng(4)
    nx, ny = 16, 12
    lx, ly = nx * S, ny * S
    x, y = lattice(nx, ny, S)
    x += rng.uniform(-0.25, 0.25, x.size) * S
    y += rng.uniform(-0.25, 0.25, y.size) * S
    p = RHO * G * (ly - y) + rng.uniform(0.0, 100.0, x.size)
    vol = np.full(x.size, S * S)
    walls = [1, 1, 1, 0]
    gx, gy, dmin = gradient(x, y, p, vol, R, walls, lx, ly)
    tol = 1e-12 * p.max() / S
    perm = rng.permutation(x.size)
    px, py, pd = gradient(x[perm], y[perm], p[perm], vol[perm], R, walls, lx, ly)
    assert np.max(np.abs(px - gx[perm])) < tol and np.max(np.abs(py - gy[perm])) < tol
    assert pd == dmin
    # a rank owning x < lx/2, the rest as ghosts (a strip wider than R would do)
    own = np.flatnonzero(x < 0.5 * lx)
    ghost = np.flatnonzero(x >= 0.5 * lx)
    order = np.concatenate([own, ghost])
    ox, oy, _ = gradient(x[order], y[order], p[order], vol[order], R, walls, lx, ly,
                         n_own=own.size)
    assert np.max(np.abs(ox[:own.size] - gx[own])) < tol
    assert np.max(np.abs(oy[:own.size] - gy[own])) < tol
    assert np.all(np.isnan(ox[own.size:]))  # ghosts are not written


def test_smallest_distance_only_when_wanted():
    """Without the distance pass the gradient is bit for bit the same and the distance
    is inf; with it, the brute-force smallest distance to another particle."""
    rng = np.random.default_rng(9)
    x, y = lattice(10, 8, S)
    x += rng.uniform(-0.3, 0.3, x.size) * S
    y += rng.uniform(-0.3, 0.3, y.size) * S
    p = RHO * G * (8 * S - y)
    vol = np.full(x.size, S * S)
    gx, gy, dmin = gradient(x, y, p, vol, R, [1, 1, 1, 0], 10 * S, 8 * S)
    hx, hy, none = gradient(x, y, p, vol, R, [1, 1, 1, 0], 10 * S, 8 * S, want_min=False)
    np.testing.assert_array_equal(gx, hx)
    np.testing.assert_array_equal(gy, hy)
    assert none == np.inf
    d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    np.fill_diagonal(d, np.inf)
    assert dmin == pytest.approx(d.min(), rel=1e-12)


def _ls_reference(xa, ya, h, radius, gi0, gj0, nxc, nyc, st):
    """Plain-Python fit of one particle (the definition in sph.ls_pressure's docstring)
    and the number of cells within the radius outside the local array."""
    hs = radius / 3.0
    s = np.zeros((3, 3))
    b = np.zeros(3)
    skipped = 0
    for j in range(nyc):
        for i in range(nxc):
            dx, dy = (i + 0.5) * h - xa, (j + 0.5) * h - ya
            if dx * dx + dy * dy >= radius * radius:
                continue
            il, jl = i - gi0, j - gj0
            if not (0 <= il < st.shape[1] and 0 <= jl < st.shape[0]):
                skipped += 1
                continue
            if not st[jl, il, sph.S_MC] > 0.0:
                continue
            w = sph.quintic_w(math.hypot(dx, dy), hs)
            e = np.array([1.0, dx / radius, dy / radius])
            s += w * np.outer(e, e)
            b += w * st[jl, il, sph.S_P] * e
    if not s[0, 0] > 0.0:
        return 0.0, skipped
    det = np.linalg.det(s)
    if det > sph.LS_DET_TOL * s[0, 0] * s[1, 1] * s[2, 2]:
        return float(np.linalg.solve(s, b)[0]), skipped
    return b[0] / s[0, 0], skipped


def test_ls_pressure_matches_the_definition_on_a_random_state():
    """The vectorised row sums over the circle's cells (weights without sigma) give the
    plain definition's fit on random wet/dry cells and pressures, particles anywhere in
    the tank and a local array that does not cover it (the skipped pairs counted)."""
    rng = np.random.default_rng(7)
    h, nxc, nyc = 0.01, 24, 18
    for radius_cells, (gi0, gj0, gnx, gny) in ((2.7, (-3, -3, 30, 24)), (2.4, (4, 2, 12, 10)),
                                               (0.675, (0, 0, 24, 18))):
        radius = radius_cells * h
        wet = rng.random((nyc, nxc)) < 0.7
        press = rng.normal(1000.0, 300.0, (nyc, nxc))

        def pfun(xc, yc, press=press):
            return press[int(yc / h), int(xc / h)]

        def wfun(xc, yc, wet=wet):
            return bool(wet[int(yc / h), int(xc / h)])

        st = make_state(nxc, nyc, h, gi0, gj0, gnx, gny, pfun, wfun)
        n = 60
        xs, ys = rng.uniform(0.0, nxc * h, n), rng.uniform(0.0, nyc * h, n)
        out = np.full(n, np.nan)
        skipped = sph.ls_pressure(xs, ys, n, h, radius, gi0, gj0, nxc, nyc, st, out)
        ref = [_ls_reference(xs[a], ys[a], h, radius, gi0, gj0, nxc, nyc, st)
               for a in range(n)]
        assert skipped == sum(k for _, k in ref)
        assert (skipped > 0) == (gnx < nxc)
        assert np.allclose(out, [p for p, _ in ref], rtol=1e-9, atol=1e-9 * 1000.0)
