"""Unit tests of the uGIMP kernels (gimp_par/kernels/gimp.py). No MPI, no files."""

import numpy as np
import pytest

from gimp_par.kernels import gimp as gk

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

H = 0.1
NXC, NYC = 12, 9
LX, LY = NXC * H, NYC * H
GW = 2


def _zeros_acc(gw=GW, nxc=NXC, nyc=NYC):
    return np.zeros((nyc + 1 + 2 * gw, nxc + 1 + 2 * gw, gk.N_P2G_FIELDS))


def _zeros_state(gw=GW, nxc=NXC, nyc=NYC):
    return np.zeros((nyc + 1 + 2 * gw, nxc + 1 + 2 * gw, gk.N_STATE_FIELDS))


def _random_particles(rng, n, l, margin=0.0):
    lo = l + margin
    x = rng.uniform(lo, LX - lo, n)
    y = rng.uniform(lo, LY - lo, n)
    return x, y


# location offsets (x, y) in units of h and valid global index range (imax, jmax)
LOC = {
    "u": ((0.0, 0.5), (NXC, NYC - 1)),
    "v": ((0.5, 0.0), (NXC - 1, NYC)),
    "c": ((0.5, 0.5), (NXC - 1, NYC - 1)),
}


def _ref_p2g(x, y, val, mass, l, loc):
    """Brute-force S* scatter on the global (nyc+1, nxc+1) node array."""
    (ox, oy), (imax, jmax) = LOC[loc]
    m = np.zeros((NYC + 1, NXC + 1))
    pm = np.zeros((NYC + 1, NXC + 1))
    for p in range(len(x)):
        for j in range(jmax + 1):
            wy = gk.sstar_1d(y[p] - (j + oy) * H, H, l)
            if wy == 0.0:
                continue
            for i in range(imax + 1):
                w = gk.sstar_1d(x[p] - (i + ox) * H, H, l) * wy
                m[j, i] += mass[p] * w
                pm[j, i] += mass[p] * val[p] * w
    return m, pm


def _quad_bspline(z):
    a = np.abs(z)
    return np.where(a < 0.5, 0.75 - a * a, np.where(a < 1.5, 0.5 * (1.5 - a) ** 2, 0.0))


# ---------------------------------------------------------------- 1D weights
@pytest.mark.parametrize("l", [H / 2, H / 4, 0.37 * H])
def test_weights_partition_of_unity(l):
    rng = np.random.default_rng(1)
    nodes = np.arange(-10, 11) * H + 0.013
    for xp in rng.uniform(-3 * H, 3 * H, 200):
        ss = sum(gk.sstar_1d(xp - xi, H, l) for xi in nodes)
        s = sum(gk.s_1d(xp - xi, H, l) for xi in nodes)
        assert abs(ss - 1.0) < 1e-14
        assert abs(s - 1.0) < 1e-14


def test_sstar_is_hat_and_s_is_quadratic_bspline_for_half_cell():
    l = H / 2
    xi = np.linspace(-2 * H, 2 * H, 801)
    ss = np.array([gk.sstar_1d(z, H, l) for z in xi])
    s = np.array([gk.s_1d(z, H, l) for z in xi])
    np.testing.assert_allclose(ss, np.maximum(0.0, 1.0 - np.abs(xi) / H), atol=1e-14)
    np.testing.assert_allclose(s, _quad_bspline(xi / H), atol=1e-14)


def test_s_1d_pieces_continuous():
    l = H / 4
    for b in (l, H - l, H + l):
        for sgn in (1.0, -1.0):
            lo = gk.s_1d(sgn * (b - 1e-12), H, l)
            hi = gk.s_1d(sgn * (b + 1e-12), H, l)
            assert abs(lo - hi) < 1e-9


# ---------------------------------------------------------------- P2G
@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_p2g_conserves_mass_and_momentum(l):
    rng = np.random.default_rng(2)
    n = 400
    x, y = _random_particles(rng, n, l)
    # particles touching the walls and corners
    x[:6] = [l, LX - l, l, LX - l, l, 0.5 * LX]
    y[:6] = [l, LY - l, LY - l, l, 0.5 * LY, l]
    u, v = rng.standard_normal(n), rng.standard_normal(n)
    mass = rng.uniform(0.5, 2.0, n)
    acc = _zeros_acc()
    bad = gk.p2g(x, y, u, v, mass, n, H, l, -GW, -GW, NXC, NYC, acc)
    assert bad == 0
    mt = mass.sum()
    for f in (gk.F_MU, gk.F_MV, gk.F_MC):
        assert abs(acc[..., f].sum() - mt) <= 1e-13 * mt
    pu, pv = (mass * u).sum(), (mass * v).sum()
    scale = np.abs(mass * u).sum()
    assert abs(acc[..., gk.F_PU].sum() - pu) <= 1e-13 * scale
    scale = np.abs(mass * v).sum()
    assert abs(acc[..., gk.F_PV].sum() - pv) <= 1e-13 * scale
    # nothing outside the valid global range (the ghost frame and padding stay zero)
    g = acc[GW:GW + NYC + 1, GW:GW + NXC + 1]
    assert acc.sum() == pytest.approx(g.sum(), rel=1e-15)
    assert np.all(g[NYC, :, gk.F_MU] == 0) and np.all(g[:, NXC, gk.F_MV] == 0)
    assert np.all(g[NYC, :, gk.F_MC] == 0) and np.all(g[:, NXC, gk.F_MC] == 0)


@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_p2g_matches_bruteforce_sstar(l):
    rng = np.random.default_rng(3)
    n = 30
    x, y = _random_particles(rng, n, l)
    u, v = rng.standard_normal(n), rng.standard_normal(n)
    mass = rng.uniform(0.5, 2.0, n)
    acc = _zeros_acc()
    assert gk.p2g(x, y, u, v, mass, n, H, l, -GW, -GW, NXC, NYC, acc) == 0
    g = acc[GW:GW + NYC + 1, GW:GW + NXC + 1]
    mu, pu = _ref_p2g(x, y, u, mass, l, "u")
    mv, pv = _ref_p2g(x, y, v, mass, l, "v")
    mc, _ = _ref_p2g(x, y, u, mass, l, "c")
    for f, ref in ((gk.F_MU, mu), (gk.F_PU, pu), (gk.F_MV, mv), (gk.F_PV, pv), (gk.F_MC, mc)):
        np.testing.assert_allclose(g[..., f], ref, rtol=0, atol=1e-13)


@pytest.mark.parametrize("per_dir", [1, 2])
def test_p2g_uniform_block_gives_rho_h2(per_dir):
    rho = 1000.0
    l = H / (2 * per_dir)
    i0, nb = 2, 7  # block of cells [2, 9) x [2, 9)
    sub = (np.arange(per_dir) + 0.5) / per_dir
    cx = (i0 + np.repeat(np.arange(nb), per_dir) + np.tile(sub, nb)) * H
    xx, yy = np.meshgrid(cx, cx)
    x, y = xx.ravel().copy(), yy.ravel().copy()
    n = x.size
    mass = np.full(n, rho * H * H / per_dir ** 2)
    z = np.zeros(n)
    acc = _zeros_acc()
    assert gk.p2g(x, y, z, z, mass, n, H, l, -GW, -GW, NXC, NYC, acc) == 0
    g = acc[GW:GW + NYC + 1, GW:GW + NXC + 1]
    m0 = rho * H * H
    inner = slice(i0 + 1, i0 + nb - 1)  # one location away from the block edges
    for f in (gk.F_MU, gk.F_MV, gk.F_MC):
        np.testing.assert_allclose(g[inner, inner, f], m0, rtol=1e-12)
    assert abs(g[..., gk.F_MC].sum() - n * mass[0]) <= 1e-13 * n * mass[0]


def test_p2g_out_of_array_counted_and_not_written():
    l = H / 2
    # local array covering global nodes i in [4, 8), j in [3, 6), inside a padded slab
    gi0, gj0, gnx, gny = 4, 3, 4, 3
    slab = np.zeros((gny + 2, gnx, gk.N_P2G_FIELDS))
    acc = slab[1:-1]
    assert acc.flags.c_contiguous
    x = np.array([6.0 * H, 4.05 * H])  # inside; near the left edge (reaches i = 3)
    y = np.array([4.5 * H, 4.5 * H])
    u = np.array([1.0, 2.0])
    v = np.array([3.0, 4.0])
    mass = np.array([1.0, 1.0])
    assert gk.p2g(x[:1], y[:1], u, v, mass, 1, H, l, gi0, gj0, NXC, NYC, acc) == 0
    acc[...] = 0.0
    bad = gk.p2g(x, y, u, v, mass, 2, H, l, gi0, gj0, NXC, NYC, acc)
    assert bad > 0
    assert np.all(slab[0] == 0) and np.all(slab[-1] == 0)
    # what was written equals the brute-force reference restricted to the array
    g = np.zeros((NYC + 1, NXC + 1, gk.N_P2G_FIELDS))
    g[..., gk.F_MU], g[..., gk.F_PU] = _ref_p2g(x, y, u, mass, l, "u")
    g[..., gk.F_MV], g[..., gk.F_PV] = _ref_p2g(x, y, v, mass, l, "v")
    g[..., gk.F_MC], _ = _ref_p2g(x, y, u, mass, l, "c")
    np.testing.assert_allclose(acc, g[gj0:gj0 + gny, gi0:gi0 + gnx], atol=1e-14)


# ---------------------------------------------------------------- G2P
def _node_xy(loc, gi0, gj0, shape):
    (ox, oy), _ = LOC[loc]
    jj, ii = np.meshgrid(np.arange(shape[0]) + gj0, np.arange(shape[1]) + gi0, indexing="ij")
    return (ii + ox) * H, (jj + oy) * H


def _valid_mask(loc, gi0, gj0, shape):
    _, (imax, jmax) = LOC[loc]
    jj, ii = np.meshgrid(np.arange(shape[0]) + gj0, np.arange(shape[1]) + gi0, indexing="ij")
    return ((ii >= 0) & (ii <= imax) & (jj >= 0) & (jj <= jmax)).astype(float)


def _linear_state(lin_u, lin_v, rng, gi0=-GW, gj0=-GW):
    st = _zeros_state()
    shp = st.shape[:2]
    xu, yu = _node_xy("u", gi0, gj0, shp)
    xv, yv = _node_xy("v", gi0, gj0, shp)
    st[..., gk.S_UOLD] = rng.standard_normal(shp)
    st[..., gk.S_VOLD] = rng.standard_normal(shp)
    st[..., gk.S_UNEW] = st[..., gk.S_UOLD] + lin_u(xu, yu)
    st[..., gk.S_VNEW] = st[..., gk.S_VOLD] + lin_v(xv, yv)
    st[..., gk.S_UW] = _valid_mask("u", gi0, gj0, shp)
    st[..., gk.S_VW] = _valid_mask("v", gi0, gj0, shp)
    return st


@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_g2p_reproduces_linear_field(l):
    rng = np.random.default_rng(4)
    lin_u = lambda x, y: 0.3 + 1.7 * x - 2.1 * y  # noqa: E731
    lin_v = lambda x, y: -0.8 + 0.6 * x + 1.3 * y  # noqa: E731
    n = 300
    x, y = _random_particles(rng, n, 0.0, margin=1.5 * H + l)  # full stencils
    up, vp = rng.standard_normal(n), rng.standard_normal(n)
    st = _linear_state(lin_u, lin_v, rng)
    # FLIP (alpha = 1): new - old is linear
    ou, ov = np.empty(n), np.empty(n)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, 1.0, ou, ov) == 0
    np.testing.assert_allclose(ou, up + lin_u(x, y), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ov, vp + lin_v(x, y), rtol=0, atol=1e-12)
    # PIC (alpha = 0): the new field itself is linear
    st[..., gk.S_UOLD] = 0.0
    st[..., gk.S_VOLD] = 0.0
    st[..., gk.S_UNEW] = lin_u(*_node_xy("u", -GW, -GW, st.shape[:2]))
    st[..., gk.S_VNEW] = lin_v(*_node_xy("v", -GW, -GW, st.shape[:2]))
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, 0.0, ou, ov) == 0
    np.testing.assert_allclose(ou, lin_u(x, y), rtol=0, atol=1e-12)
    np.testing.assert_allclose(ov, lin_v(x, y), rtol=0, atol=1e-12)


def _random_state(rng, included):
    """A state with random old/new face velocities and each valid face included with
    probability `included`."""
    st = _zeros_state()
    shp = st.shape[:2]
    for f in (gk.S_UOLD, gk.S_UNEW, gk.S_VOLD, gk.S_VNEW):
        st[..., f] = rng.standard_normal(shp)
    st[..., gk.S_UW] = (rng.uniform(size=shp) < included) * _valid_mask("u", -GW, -GW, shp)
    st[..., gk.S_VW] = (rng.uniform(size=shp) < included) * _valid_mask("v", -GW, -GW, shp)
    return st


def test_g2p_matches_bruteforce_s():
    rng = np.random.default_rng(5)
    l, alpha, n = H / 4, 0.9, 40
    x, y = _random_particles(rng, n, l)
    up, vp = rng.standard_normal(n), rng.standard_normal(n)
    st = _random_state(rng, 0.7)
    shp = st.shape[:2]
    ou, ov = np.empty(n), np.empty(n)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, alpha, ou, ov) == 0
    for loc, fo, fn, fw, vel, out in (("u", gk.S_UOLD, gk.S_UNEW, gk.S_UW, up, ou),
                                      ("v", gk.S_VOLD, gk.S_VNEW, gk.S_VW, vp, ov)):
        xn, yn = _node_xy(loc, -GW, -GW, shp)
        for p in range(n):
            w = np.array([[gk.s_1d(x[p] - a, H, l) * gk.s_1d(y[p] - b, H, l)
                           for a, b in zip(ra, rb, strict=True)]
                          for ra, rb in zip(xn, yn, strict=True)])
            w *= st[..., fw] * _valid_mask(loc, -GW, -GW, shp)
            if w.sum() == 0:
                ref = vel[p]
            else:
                w /= w.sum()
                pic = (w * st[..., fn]).sum()
                flip = vel[p] + (w * (st[..., fn] - st[..., fo])).sum()
                ref = alpha * flip + (1 - alpha) * pic
            assert out[p] == pytest.approx(ref, abs=1e-12)


@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_g2p_renormalisation_constant_field(l):
    rng = np.random.default_rng(6)
    n = 400
    x, y = _random_particles(rng, n, l)  # anywhere, including next to the walls
    up, vp = rng.standard_normal(n), rng.standard_normal(n)
    st = _zeros_state()
    shp = st.shape[:2]
    cu, cv, du, dv = 1.25, -0.75, 0.5, -2.0
    st[..., gk.S_UNEW] = cu
    st[..., gk.S_VNEW] = cv
    st[..., gk.S_UOLD] = cu - du
    st[..., gk.S_VOLD] = cv - dv
    # random flags; the padding/ghost frame carries garbage that must be ignored
    st[..., gk.S_UW] = (rng.uniform(size=shp) < 0.5).astype(float)
    st[..., gk.S_VW] = (rng.uniform(size=shp) < 0.5).astype(float)
    inval_u = _valid_mask("u", -GW, -GW, shp) == 0
    inval_v = _valid_mask("v", -GW, -GW, shp) == 0
    st[inval_u, gk.S_UNEW] = 1e3
    st[inval_v, gk.S_VNEW] = 1e3
    st[inval_u, gk.S_UW] = 1.0
    st[inval_v, gk.S_VW] = 1.0
    ou, ov = np.empty(n), np.empty(n)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, 0.0, ou, ov) == 0
    # particles with no included weight keep their velocity; all others get the constant
    keep_u = np.isclose(ou, up, rtol=0, atol=0) & ~np.isclose(ou, cu, rtol=0, atol=1e-12)
    keep_v = np.isclose(ov, vp, rtol=0, atol=0) & ~np.isclose(ov, cv, rtol=0, atol=1e-12)
    assert keep_u.sum() < n // 10 and keep_v.sum() < n // 10
    np.testing.assert_allclose(ou[~keep_u], cu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ov[~keep_v], cv, rtol=0, atol=1e-12)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, 1.0, ou, ov) == 0
    np.testing.assert_allclose(ou[~keep_u], up[~keep_u] + du, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ov[~keep_v], vp[~keep_v] + dv, rtol=0, atol=1e-12)


def test_g2p_no_included_weight_keeps_velocity_and_aliasing():
    n = 3
    x = np.array([0.3, 0.55, 1.0])
    y = np.array([0.3, 0.45, 0.7])
    u = np.array([1.0, 2.0, 3.0])
    v = np.array([-1.0, -2.0, -3.0])
    st = _zeros_state()
    st[..., gk.S_UNEW] = 7.0
    st[..., gk.S_VNEW] = 8.0
    u0, v0 = u.copy(), v.copy()
    assert gk.g2p(x, y, u, v, n, H, H / 2, -GW, -GW, NXC, NYC, st, 0.9, u, v) == 0
    np.testing.assert_array_equal(u, u0)
    np.testing.assert_array_equal(v, v0)
    st[..., gk.S_UW] = 1.0
    st[..., gk.S_VW] = 1.0
    assert gk.g2p(x, y, u, v, n, H, H / 2, -GW, -GW, NXC, NYC, st, 0.0, u, v) == 0
    np.testing.assert_allclose(u, 7.0, atol=1e-13)
    np.testing.assert_allclose(v, 8.0, atol=1e-13)


def test_g2p_with_increment_is_g2p_plus_pic_of_the_increment():
    """The fused pass gives g2p's velocities bit for bit, and du/dv equal to a PIC g2p
    (alpha = 0) of star - new with the same flags; 0 where no weight is included."""
    rng = np.random.default_rng(8)
    l, alpha, n = H / 4, 0.9, 300
    x, y = _random_particles(rng, n, l)
    up, vp = rng.standard_normal(n), rng.standard_normal(n)
    st = _random_state(rng, 0.5)
    shp = st.shape[:2]
    star = rng.standard_normal((*shp, 3))
    ou, ov, du, dv = (np.full(n, np.nan) for _ in range(4))
    assert gk.g2p_with_increment(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, alpha,
                                 ou, ov, star, 2, 0, du, dv) == 0
    ru, rv = np.empty(n), np.empty(n)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, alpha, ru, rv) == 0
    np.testing.assert_array_equal(ou, ru)
    np.testing.assert_array_equal(ov, rv)
    inc = st.copy()
    inc[..., gk.S_UNEW] = star[..., 2] - st[..., gk.S_UNEW]
    inc[..., gk.S_VNEW] = star[..., 0] - st[..., gk.S_VNEW]
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, inc, 0.0, ru, rv) == 0
    none_u = ru == up  # no included weight: g2p keeps the velocity, the increment is 0
    none_v = rv == vp
    assert none_u.sum() < n // 5 and none_v.sum() < n // 5
    np.testing.assert_allclose(du[~none_u], ru[~none_u], rtol=0, atol=1e-13)
    np.testing.assert_allclose(dv[~none_v], rv[~none_v], rtol=0, atol=1e-13)
    assert np.all(du[none_u] == 0.0) and np.all(dv[none_v] == 0.0)


@pytest.mark.parametrize("r", [0.5, 0.25, 0.125, 0.37])
def test_branchless_weight_equals_piecewise_form(r):
    """The branch-free uGIMP weight (a difference of the hat's integral) is s_1d."""
    z = np.linspace(-1.7, 1.7, 4001)
    got = np.array([gk._s_unit(v, r) for v in z])
    ref = np.array([gk.s_1d(v, 1.0, r) for v in z])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15)
    assert np.all(got[np.abs(z) >= 1.0 + r] == 0.0)


def test_g2p_out_of_array_counted():
    l = H / 2
    gi0, gj0, gnx, gny = 4, 3, 5, 4
    st = np.ones((gny, gnx, gk.N_STATE_FIELDS))
    x = np.array([6.4 * H, 4.1 * H])
    y = np.array([4.6 * H, 4.6 * H])
    u = np.zeros(2)
    v = np.zeros(2)
    ou, ov = np.empty(2), np.empty(2)
    assert gk.g2p(x[:1], y[:1], u, v, 1, H, l, gi0, gj0, NXC, NYC, st, 0.5, ou, ov) == 0
    assert gk.g2p(x, y, u, v, 2, H, l, gi0, gj0, NXC, NYC, st, 0.5, ou, ov) > 0


# ---------------------------------------------------------------- helpers
def test_cell_index_and_sort_key():
    rng = np.random.default_rng(7)
    n = 100
    x, y = _random_particles(rng, n, 0.0)
    x[0], y[0] = 3 * H, 2 * H
    ci, cj = np.empty(n, np.int64), np.empty(n, np.int64)
    gk.cell_index(x, y, n, H, ci, cj)
    np.testing.assert_array_equal(ci, np.floor(x / H).astype(np.int64))
    np.testing.assert_array_equal(cj, np.floor(y / H).astype(np.int64))
    key = np.empty(n, np.int64)
    gk.sort_key(x, y, n, H, NXC, key)
    np.testing.assert_array_equal(key, cj * NXC + ci)


@pytest.mark.parametrize("with_increment", [True, False])
def test_g2p_with_pic_gives_the_pic_velocity_of_the_same_pass(with_increment: bool):
    """g2p_with_pic writes g2p_with_increment's outputs bit for bit, and v_PIC equal to a
    PIC g2p (alpha = 0) bit for bit, the particle's own velocity where no weight is
    included: the move's midpoint correction (step.move_velocity) starts from it."""
    rng = np.random.default_rng(9)
    l, alpha, n = H / 4, 0.9, 300
    x, y = _random_particles(rng, n, l)
    up, vp = rng.standard_normal(n), rng.standard_normal(n)
    st = _random_state(rng, 0.5)
    star = rng.standard_normal((*st.shape[:2], 3))
    fu, fv = (2, 0) if with_increment else (-1, -1)
    ou, ov, du, dv, pu, pv = (np.full(n, np.nan) for _ in range(6))
    c = [np.full(n, np.nan) for _ in range(4)]
    assert gk.g2p_with_pic(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, alpha, ou, ov,
                           star, fu, fv, du, dv, pu, pv, *c, True) == 0
    # the affine P2G's gradients of the same pass are affine_gradients' bit for bit
    rc = [np.full(n, np.nan) for _ in range(4)]
    gk.affine_gradients(x, y, n, H, l, -GW, -GW, NXC, NYC, st, *rc)
    for a, b in zip(c, rc, strict=True):
        np.testing.assert_array_equal(a, b)
    ru, rv, rdu, rdv = (np.full(n, np.nan) for _ in range(4))
    assert gk.g2p_with_increment(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, alpha,
                                 ru, rv, star, fu, fv, rdu, rdv) == 0
    np.testing.assert_array_equal(ou, ru)
    np.testing.assert_array_equal(ov, rv)
    np.testing.assert_array_equal(du, rdu)  # both nan when no increment is asked for
    np.testing.assert_array_equal(dv, rdv)
    assert gk.g2p(x, y, up, vp, n, H, l, -GW, -GW, NXC, NYC, st, 0.0, ru, rv) == 0
    np.testing.assert_array_equal(pu, ru)
    np.testing.assert_array_equal(pv, rv)
    assert 0 < int((ru == up).sum()) < n // 5  # some particles see no included weight


# ---------------------------------------------------------------- affine P2G
LIN_U = (0.3, 1.7, -2.1)  # u = a + b x + c y (m/s, 1/s)
LIN_V = (-0.8, 0.6, 1.3)


def _lin(coef, x, y):
    return coef[0] + coef[1] * x + coef[2] * y


@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_affine_p2g_gives_a_linear_field_exactly_on_disordered_particles(l):
    """Particles at random positions carrying a linear field and its gradient: every face
    with mass gets the field's value at the face (P/m), where the constant P2G gets the
    value at the particles' weighted centroid, an error of order h |grad u|."""
    rng = np.random.default_rng(7)
    n = 2000
    x, y = _random_particles(rng, n, l)
    u, v = _lin(LIN_U, x, y), _lin(LIN_V, x, y)
    mass = rng.uniform(0.5, 2.0, n)
    cux, cuy = np.full(n, LIN_U[1]), np.full(n, LIN_U[2])
    cvx, cvy = np.full(n, LIN_V[1]), np.full(n, LIN_V[2])
    acc = _zeros_acc()
    assert gk.p2g_affine(x, y, u, v, mass, cux, cuy, cvx, cvy, n, H, l, -GW, -GW, NXC, NYC,
                         acc) == 0
    plain = _zeros_acc()
    assert gk.p2g(x, y, u, v, mass, n, H, l, -GW, -GW, NXC, NYC, plain) == 0
    # mass is the constant P2G's, bit for bit
    for f in (gk.F_MU, gk.F_MV, gk.F_MC):
        assert np.array_equal(acc[..., f], plain[..., f])
    for loc, fm, fp, coef in (("u", gk.F_MU, gk.F_PU, LIN_U), ("v", gk.F_MV, gk.F_PV, LIN_V)):
        xs, ys = _node_xy(loc, -GW, -GW, acc.shape[:2])
        has = acc[..., fm] > 1e-9
        exact = _lin(coef, xs, ys)[has]
        np.testing.assert_allclose(acc[..., fp][has] / acc[..., fm][has], exact,
                                   rtol=0, atol=1e-12)
        err_plain = np.abs(plain[..., fp][has] / plain[..., fm][has] - exact).max()
        assert err_plain > 1e-2 * H  # what the affine extension removes


@pytest.mark.parametrize("l", [H / 2, H / 4])
def test_affine_gradients_recover_a_linear_field(l):
    """The least-squares gradient of a linear grid field is exact at every particle, also
    next to the tank's sides, where G2P includes fewer points."""
    rng = np.random.default_rng(8)
    n = 600
    x, y = _random_particles(rng, n, l)
    st = _linear_state(lambda a, b: _lin(LIN_U, a, b), lambda a, b: _lin(LIN_V, a, b), rng)
    st[..., gk.S_UNEW] = _lin(LIN_U, *_node_xy("u", -GW, -GW, st.shape[:2]))
    st[..., gk.S_VNEW] = _lin(LIN_V, *_node_xy("v", -GW, -GW, st.shape[:2]))
    c = [np.empty(n) for _ in range(4)]
    gk.affine_gradients(x, y, n, H, l, -GW, -GW, NXC, NYC, st, *c)
    for got, want in zip(c, (LIN_U[1], LIN_U[2], LIN_V[1], LIN_V[2]), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
    # a particle whose included points span one direction only gets 0 in the other
    st[..., gk.S_UW] = 0.0
    st[GW + 3, :, gk.S_UW] = 1.0  # u faces of one row (j = 3) only
    xp, yp = np.array([0.55]), np.array([3.5 * H])
    cu = [np.empty(1) for _ in range(4)]
    gk.affine_gradients(xp, yp, 1, H, l, -GW, -GW, NXC, NYC, st, *cu)
    assert cu[0][0] == pytest.approx(LIN_U[1], abs=1e-10) and cu[1][0] == 0.0
