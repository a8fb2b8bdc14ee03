"""uGIMP weights, P2G and G2P kernels (numba, no MPI).

Data layout: see docs/design.md. Kernels work on *local ghosted* arrays
``a[jl, il, field]`` (y index first, C order) whose element ``a[0, 0]`` is global node
``(gi0, gj0)``; global node ``(i, j)`` is ``a[j - gj0, i - gi0]``. Node ``(i, j)`` holds
u face ``(i, j)`` at ``(i h, (j + 1/2) h)``, v face ``(i, j)`` at ``((i + 1/2) h, j h)``
and cell ``(i, j)`` at ``((i + 1/2) h, (j + 1/2) h)``.

Weights
-------
* P2G uses ``S*`` (METHOD.md section 2): the share of the particle's square domain
  (half-width ``l``, ``0 < l <= h/2``) that lies in the ``h x h`` square of the grid
  point. In 1D a domain of length ``2 l <= h`` overlaps at most **2** consecutive
  grid-point squares, so P2G touches 2 x 2 points per location type. The two weights
  are computed as ``w0`` and ``1 - w0`` so that they sum to 1 exactly.
* ``p2g_affine`` spreads ``v_p + C_p (x_I - x_p)`` instead of ``v_p`` (the same
  weights and mass); ``C_p`` is the least-squares gradient of the projected field over
  the points G2P reads (``affine_gradients``, or in G2P's own pass with ``want_grad``).
* G2P uses the uGIMP function ``S`` (Bardenhagen & Kober 2004), support
  ``|xi| < h + l <= 3h/2``: with ``i0`` the nearest grid point only ``i0 - 1, i0, i0 + 1``
  can have a nonzero weight, so G2P reads 3 x 3 points per component.

Contributions (P2G) / reads (G2P) at locations outside the *valid global range* are
dropped silently; those at valid locations outside the *local array* are skipped and
counted (only when their weight is nonzero); the kernels return that count (0 = fine).

Ordering: kernels accept particles in any order, but are memory-friendly when the
particles are sorted by their global cell, key ``j * nxc + i`` with
``(i, j) = (floor(x/h), floor(y/h))`` (see :func:`cell_index`, :func:`sort_key`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

# P2G accumulation fields (nda, dof 5)
F_MU = 0
F_PU = 1
F_MV = 2
F_PV = 3
F_MC = 4
N_P2G_FIELDS = 5

# State fields (nda, dof 8)
S_UOLD = 0
S_UNEW = 1
S_UW = 2
S_VOLD = 3
S_VNEW = 4
S_VW = 5
S_P = 6
S_MC = 7
N_STATE_FIELDS = 8

__all__ = [
    "F_MU", "F_PU", "F_MV", "F_PV", "F_MC", "N_P2G_FIELDS",
    "S_UOLD", "S_UNEW", "S_UW", "S_VOLD", "S_VNEW", "S_VW", "S_P", "S_MC", "N_STATE_FIELDS",
    "sstar_1d", "s_1d", "p2g", "g2p", "g2p_with_increment", "cell_index", "sort_key",
]

# error_model="numpy": no ZeroDivisionError branch in the loops (the divisors are h, l)
_jit = numba.njit(cache=True, fastmath=False, error_model="numpy")
_jit_inline = numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")


# ----------------------------------------------------------------------------------
# 1D weight functions
# ----------------------------------------------------------------------------------
@_jit
def sstar_1d(xi, h, l):
    """Share of the particle segment [x_p - l, x_p + l] inside [x_I - h/2, x_I + h/2].

    ``xi = x_p - x_I``. Equals the hat ``1 - |xi|/h`` (clipped at 0) when ``l = h/2``.
    """
    lo = max(xi - l, -0.5 * h)
    hi = min(xi + l, 0.5 * h)
    if hi <= lo:
        return 0.0
    return (hi - lo) / (2.0 * l)


@_jit
def s_1d(xi, h, l):
    """uGIMP weight (hat of width h convolved with the particle characteristic)."""
    a = abs(xi)
    if a < l:
        return 1.0 - (xi * xi + l * l) / (2.0 * h * l)
    if a < h - l:
        return 1.0 - a / h
    if a < h + l:
        d = h + l - a
        return d * d / (4.0 * h * l)
    return 0.0


@_jit
def _hat_integral(t):
    """Integral of the hat max(0, 1 - |s|) over s < t, without branches (min/max)."""
    c = min(max(t, -1.0), 1.0)
    return 0.5 + c - 0.5 * c * abs(c)


@_jit
def _s_unit(z, r):
    """uGIMP weight in units of h: z = xi/h, r = l/h (0 < r <= 1/2).

    The mean of the hat over the particle's segment [z - r, z + r], as a difference of
    the hat's integral: no branch on where the segment lies, which a disordered flow
    would mispredict (the branchy form s_1d is the reference in the tests).
    """
    return (_hat_integral(z + r) - _hat_integral(z - r)) / (2.0 * r)


@_jit
def _sstar_pair(q, off, rr):
    """S* in one direction for a grid-point family at positions (k + off) h.

    q = x_p/h, rr = 2 l / h. Returns (k0, w0, w1): the first grid point whose square
    [(k0 + off - 1/2) h, (k0 + off + 1/2) h) contains x_p - l, and the weights of k0
    and k0 + 1 (w0 + w1 == 1 exactly).
    """
    s = q - 0.5 * rr - off + 0.5  # (x_p - l)/h - (off - 1/2)
    k0f = math.floor(s)
    f = s - k0f  # in [0, 1)
    w0 = (1.0 - f) / rr
    if w0 > 1.0:
        w0 = 1.0
    return np.int64(k0f), w0, 1.0 - w0


@_jit
def _s_triple(q, off, r):
    """uGIMP S in one direction for grid points at (k + off) h; q = x_p/h, r = l/h.

    Returns (k0, (w_{k0-1}, w_{k0}, w_{k0+1})) with k0 the nearest grid point.
    """
    t = q - off
    k0f = math.floor(t + 0.5)
    z = t - k0f  # in [-1/2, 1/2)
    return np.int64(k0f), (_s_unit(z + 1.0, r), _s_unit(z, r), _s_unit(z - 1.0, r))


# ----------------------------------------------------------------------------------
# P2G
# ----------------------------------------------------------------------------------
@_jit_inline
def _scatter2x2(acc, fa, va, fb, vb, two, i0, j0, wx0, wx1, wy0, wy1,
                imax, jmax, gi0, gj0, gnx, gny):
    """Add va*w to acc[..., fa] (and vb*w to acc[..., fb] if two) on 2 x 2 points.

    Valid global range: 0 <= i <= imax, 0 <= j <= jmax. Returns the number of
    nonzero contributions to valid points outside the local array.
    """
    bad = 0
    il0 = i0 - gi0
    jl0 = j0 - gj0
    # fast path: the whole 2x2 box valid and local
    if (i0 >= 0 and i0 + 1 <= imax and j0 >= 0 and j0 + 1 <= jmax
            and il0 >= 0 and il0 + 1 < gnx and jl0 >= 0 and jl0 + 1 < gny):
        w00 = wx0 * wy0
        w10 = wx1 * wy0
        w01 = wx0 * wy1
        w11 = wx1 * wy1
        acc[jl0, il0, fa] += va * w00
        acc[jl0, il0 + 1, fa] += va * w10
        acc[jl0 + 1, il0, fa] += va * w01
        acc[jl0 + 1, il0 + 1, fa] += va * w11
        if two:
            acc[jl0, il0, fb] += vb * w00
            acc[jl0, il0 + 1, fb] += vb * w10
            acc[jl0 + 1, il0, fb] += vb * w01
            acc[jl0 + 1, il0 + 1, fb] += vb * w11
        return 0
    for b in range(2):
        j = j0 + b
        wy = wy0 if b == 0 else wy1
        if wy == 0.0 or j < 0 or j > jmax:
            continue
        jl = j - gj0
        for a in range(2):
            i = i0 + a
            wx = wx0 if a == 0 else wx1
            if wx == 0.0 or i < 0 or i > imax:
                continue
            il = i - gi0
            if il < 0 or il >= gnx or jl < 0 or jl >= gny:
                bad += 1
                continue
            w = wx * wy
            acc[jl, il, fa] += va * w
            if two:
                acc[jl, il, fb] += vb * w
    return bad


@_jit_inline
def _scatter2x2_affine(acc, fa, fb, m, vel, cx, cy, xp, yp, xoff, yoff, h, i0, j0,
                       wx0, wx1, wy0, wy1, imax, jmax, gi0, gj0, gnx, gny):
    """Add m w to acc[..., fa] and m w (vel + cx (x_I - xp) + cy (y_I - yp)) to
    acc[..., fb] on the 2 x 2 points from (i0, j0); point (i, j) at ((i + xoff) h,
    (j + yoff) h). Valid global range as _scatter2x2; returns the skipped count."""
    bad = 0
    for b in range(2):
        j = j0 + b
        wy = wy0 if b == 0 else wy1
        if wy == 0.0 or j < 0 or j > jmax:
            continue
        jl = j - gj0
        dy = (j + yoff) * h - yp
        for a in range(2):
            i = i0 + a
            wx = wx0 if a == 0 else wx1
            if wx == 0.0 or i < 0 or i > imax:
                continue
            il = i - gi0
            if il < 0 or il >= gnx or jl < 0 or jl >= gny:
                bad += 1
                continue
            w = wx * wy
            acc[jl, il, fa] += m * w
            acc[jl, il, fb] += m * (vel + cx * ((i + xoff) * h - xp) + cy * dy) * w
    return bad


@_jit
def _p2g(x, y, u, v, mass, cux, cuy, cvx, cvy, affine, n, h, l, gi0, gj0, nxc, nyc, acc):
    """p2g, and with `affine` p2g_affine (cux ... cvy read only then)."""
    gny = acc.shape[0]
    gnx = acc.shape[1]
    inv_h = 1.0 / h
    rr = 2.0 * l * inv_h
    bad = 0
    for p in range(n):
        qx = x[p] * inv_h
        qy = y[p] * inv_h
        m = mass[p]
        # x-direction: u faces at i h (off 0), cells / v faces at (i + 1/2) h
        ia, ax0, ax1 = _sstar_pair(qx, 0.0, rr)
        ib, bx0, bx1 = _sstar_pair(qx, 0.5, rr)
        # y-direction: v faces at j h (off 0), cells / u faces at (j + 1/2) h
        ja, ay0, ay1 = _sstar_pair(qy, 0.0, rr)
        jb, by0, by1 = _sstar_pair(qy, 0.5, rr)
        # u faces: x off 0, y off 1/2; valid 0<=i<=nxc, 0<=j<nyc
        # v faces: x off 1/2, y off 0; valid 0<=i<nxc, 0<=j<=nyc
        if affine:
            bad += _scatter2x2_affine(acc, F_MU, F_PU, m, u[p], cux[p], cuy[p], x[p],
                                      y[p], 0.0, 0.5, h, ia, jb, ax0, ax1, by0, by1, nxc,
                                      nyc - 1, gi0, gj0, gnx, gny)
            bad += _scatter2x2_affine(acc, F_MV, F_PV, m, v[p], cvx[p], cvy[p], x[p],
                                      y[p], 0.5, 0.0, h, ib, ja, bx0, bx1, ay0, ay1,
                                      nxc - 1, nyc, gi0, gj0, gnx, gny)
        else:
            bad += _scatter2x2(acc, F_MU, m, F_PU, m * u[p], True, ia, jb, ax0, ax1, by0,
                               by1, nxc, nyc - 1, gi0, gj0, gnx, gny)
            bad += _scatter2x2(acc, F_MV, m, F_PV, m * v[p], True, ib, ja, bx0, bx1, ay0,
                               ay1, nxc - 1, nyc, gi0, gj0, gnx, gny)
        # cells: x off 1/2, y off 1/2; valid 0<=i<nxc, 0<=j<nyc
        bad += _scatter2x2(acc, F_MC, m, F_MC, 0.0, False, ib, jb, bx0, bx1, by0, by1,
                           nxc - 1, nyc - 1, gi0, gj0, gnx, gny)
    return bad


@_jit
def p2g(x, y, u, v, mass, n, h, l, gi0, gj0, nxc, nyc, acc):
    """Particle to grid with S* (METHOD.md eqs. 2-3); accumulates into acc.

    acc: local ghosted array (gny, gnx, 5), fields F_MU, F_PU, F_MV, F_PV, F_MC;
    it is *added to* (the caller zeroes it). Returns the number of nonzero
    contributions to valid locations that fell outside acc (0 = fine).
    """
    return _p2g(x, y, u, v, mass, u, u, u, u, False, n, h, l, gi0, gj0, nxc, nyc, acc)


@_jit
def p2g_affine(x, y, u, v, mass, cux, cuy, cvx, cvy, n, h, l, gi0, gj0, nxc, nyc, acc):
    """p2g with each particle's velocity extended affinely to the grid point,
    u_p + C_u . (x_I - x_p) (cux = du/dx, cuy = du/dy, 1/s; likewise v): a linear field
    reaches the grid exactly however the particles lie (docs/method.md section 1)."""
    return _p2g(x, y, u, v, mass, cux, cuy, cvx, cvy, True, n, h, l, gi0, gj0, nxc, nyc,
                acc)


@_jit_inline
def _fit3x3(state, fnew, fw, i0, j0, sx, sy, xoff, yoff, h, xp, yp, imax, jmax, gi0,
            gj0, gnx, gny):
    """The weighted least-squares gradient (1/s) of state[..., fnew] over the 3 x 3 points
    around (i0, j0) with weights sx sy flag: (gx, gy), 0 in a direction the included
    points do not span."""
    sw = 0.0
    sx1 = 0.0
    sy1 = 0.0
    sv = 0.0
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    sxv = 0.0
    syv = 0.0
    for b in range(3):
        j = j0 - 1 + b
        wy = sy[b]
        if wy == 0.0 or j < 0 or j > jmax:
            continue
        jl = j - gj0
        if jl < 0 or jl >= gny:
            continue
        dy = (j + yoff) * h - yp
        for a in range(3):
            i = i0 - 1 + a
            wx = sx[a]
            if wx == 0.0 or i < 0 or i > imax:
                continue
            il = i - gi0
            if il < 0 or il >= gnx:
                continue
            w = wx * wy * state[jl, il, fw]
            if w == 0.0:
                continue
            dx = (i + xoff) * h - xp
            val = state[jl, il, fnew]
            sw += w
            sx1 += w * dx
            sy1 += w * dy
            sv += w * val
            sxx += w * dx * dx
            sxy += w * dx * dy
            syy += w * dy * dy
            sxv += w * dx * val
            syv += w * dy * val
    if sw <= 0.0:
        return 0.0, 0.0
    mx = sx1 / sw
    my = sy1 / sw
    mv = sv / sw
    cxx = sxx / sw - mx * mx
    cxy = sxy / sw - mx * my
    cyy = syy / sw - my * my
    cxv = sxv / sw - mx * mv
    cyv = syv / sw - my * mv
    eps = 1e-6 * h * h
    det = cxx * cyy - cxy * cxy
    if cxx > eps and cyy > eps and det > eps * (cxx + cyy):
        return (cyy * cxv - cxy * cyv) / det, (cxx * cyv - cxy * cxv) / det
    if cxx > eps:
        return cxv / cxx, 0.0
    if cyy > eps:
        return 0.0, cyv / cyy
    return 0.0, 0.0


@_jit
def affine_gradients(x, y, n, h, l, gi0, gj0, nxc, nyc, state, cux, cuy, cvx, cvy):
    """Each particle's velocity gradient (1/s) from the new grid field (S_UNEW, S_VNEW,
    flags S_UW, S_VW): the weighted least-squares plane through the 3 x 3 points of each
    component that G2P reads, weights S. The affine P2G's C_p."""
    gny = state.shape[0]
    gnx = state.shape[1]
    inv_h = 1.0 / h
    r = l * inv_h
    for p in range(n):
        qx = x[p] * inv_h
        qy = y[p] * inv_h
        ia, sxa = _s_triple(qx, 0.0, r)
        ib, sxb = _s_triple(qx, 0.5, r)
        ja, sya = _s_triple(qy, 0.0, r)
        jb, syb = _s_triple(qy, 0.5, r)
        cux[p], cuy[p] = _fit3x3(state, S_UNEW, S_UW, ia, jb, sxa, syb, 0.0, 0.5, h,
                                 x[p], y[p], nxc, nyc - 1, gi0, gj0, gnx, gny)
        cvx[p], cvy[p] = _fit3x3(state, S_VNEW, S_VW, ib, ja, sxb, sya, 0.5, 0.0, h,
                                 x[p], y[p], nxc - 1, nyc, gi0, gj0, gnx, gny)


# ----------------------------------------------------------------------------------
# G2P
# ----------------------------------------------------------------------------------
@_jit_inline
def _gather3x3(state, fold, fnew, fw, star, fstar, i0, j0, sx, sy, imax, jmax, gi0, gj0,
               gnx, gny):
    """Sums over the 3 x 3 points around (i0, j0) (offsets -1..1) of the included
    weights: returns (sum w, sum w*new, sum w*(new-old), sum w*(star-new), bad),
    w = sx*sy*flag; star[..., fstar] is read only if fstar >= 0 (else the 4th sum is 0)."""
    sw = 0.0
    sn = 0.0
    sd = 0.0
    si = 0.0
    bad = 0
    ilc = i0 - gi0
    jlc = j0 - gj0
    if (i0 - 1 >= 0 and i0 + 1 <= imax and j0 - 1 >= 0 and j0 + 1 <= jmax
            and ilc - 1 >= 0 and ilc + 1 < gnx and jlc - 1 >= 0 and jlc + 1 < gny):
        for b in range(3):
            jl = jlc - 1 + b
            wy = sy[b]
            for a in range(3):
                il = ilc - 1 + a
                w = sx[a] * wy * state[jl, il, fw]
                new = state[jl, il, fnew]
                sw += w
                sn += w * new
                sd += w * (new - state[jl, il, fold])
                if fstar >= 0:
                    si += w * (star[jl, il, fstar] - new)
        return sw, sn, sd, si, 0
    for b in range(3):
        j = j0 - 1 + b
        wy = sy[b]
        if wy == 0.0 or j < 0 or j > jmax:
            continue
        jl = j - gj0
        for a in range(3):
            i = i0 - 1 + a
            wx = sx[a]
            if wx == 0.0 or i < 0 or i > imax:
                continue
            il = i - gi0
            if il < 0 or il >= gnx or jl < 0 or jl >= gny:
                bad += 1
                continue
            w = wx * wy * state[jl, il, fw]
            new = state[jl, il, fnew]
            sw += w
            sn += w * new
            sd += w * (new - state[jl, il, fold])
            if fstar >= 0:
                si += w * (star[jl, il, fstar] - new)
    return sw, sn, sd, si, bad


@_jit
def _g2p(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v,
         star, fustar, fvstar, out_du, out_dv, pic_u, pic_v, want_pic, cux, cuy, cvx, cvy,
         want_grad):
    """g2p, and with fustar >= 0 also the PIC interpolation of star - new (see
    g2p_with_increment) in the same pass; with want_pic, v_PIC itself into pic_u, pic_v
    (the particle's own velocity where the included weight sum is 0); with want_grad,
    the gradients of affine_gradients into cux ... cvy."""
    gny = state.shape[0]
    gnx = state.shape[1]
    inv_h = 1.0 / h
    r = l * inv_h
    beta = 1.0 - alpha
    bad = 0
    for p in range(n):
        qx = x[p] * inv_h
        qy = y[p] * inv_h
        up = u[p]
        vp = v[p]
        ia, sxa = _s_triple(qx, 0.0, r)
        ib, sxb = _s_triple(qx, 0.5, r)
        ja, sya = _s_triple(qy, 0.0, r)
        jb, syb = _s_triple(qy, 0.5, r)
        # u faces: x off 0, y off 1/2
        sw, sn, sd, si, nb = _gather3x3(state, S_UOLD, S_UNEW, S_UW, star, fustar, ia, jb,
                                        sxa, syb, nxc, nyc - 1, gi0, gj0, gnx, gny)
        bad += nb
        if want_grad:
            cux[p], cuy[p] = _fit3x3(state, S_UNEW, S_UW, ia, jb, sxa, syb, 0.0, 0.5, h,
                                     x[p], y[p], nxc, nyc - 1, gi0, gj0, gnx, gny)
        if sw > 0.0:
            out_u[p] = alpha * (up + sd / sw) + beta * (sn / sw)
            if fustar >= 0:
                out_du[p] = si / sw
            if want_pic:
                pic_u[p] = sn / sw
        else:
            out_u[p] = up
            if fustar >= 0:
                out_du[p] = 0.0
            if want_pic:
                pic_u[p] = up
        # v faces: x off 1/2, y off 0
        sw, sn, sd, si, nb = _gather3x3(state, S_VOLD, S_VNEW, S_VW, star, fvstar, ib, ja,
                                        sxb, sya, nxc - 1, nyc, gi0, gj0, gnx, gny)
        bad += nb
        if want_grad:
            cvx[p], cvy[p] = _fit3x3(state, S_VNEW, S_VW, ib, ja, sxb, sya, 0.5, 0.0, h,
                                     x[p], y[p], nxc - 1, nyc, gi0, gj0, gnx, gny)
        if sw > 0.0:
            out_v[p] = alpha * (vp + sd / sw) + beta * (sn / sw)
            if fvstar >= 0:
                out_dv[p] = si / sw
            if want_pic:
                pic_v[p] = sn / sw
        else:
            out_v[p] = vp
            if fvstar >= 0:
                out_dv[p] = 0.0
            if want_pic:
                pic_v[p] = vp
    return bad


@_jit
def g2p(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v):
    """Grid to particle with the renormalised uGIMP weights (METHOD.md eq. 4).

    state: local ghosted array (gny, gnx, 8), ghosts filled. Uses S_UOLD/S_UNEW with
    inclusion flag S_UW for u and S_VOLD/S_VNEW/S_VW for v. Writes
    out = alpha * v_FLIP + (1 - alpha) * v_PIC, or the old particle velocity where the
    included weight sum is 0. out_u/out_v may alias u/v. Returns the number of nonzero
    weight reads at valid locations outside the local array (0 = fine).
    """
    return _g2p(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v,
                state, -1, -1, out_u, out_v, out_u, out_v, False, out_u, out_u, out_u,
                out_u, False)


@_jit
def g2p_with_increment(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u,
                       out_v, star, fustar, fvstar, out_du, out_dv):
    """g2p, and in the same pass the PIC interpolation (same weights and flags) of the
    face increment star[..., fustar] - state[..., S_UNEW] into out_du (and fvstar / S_VNEW
    into out_dv); 0 where the included weight sum is 0. star: local ghosted array of
    the same (gny, gnx) layout (the pressure solve's faces: v* - v^{n+1}, m/s)."""
    return _g2p(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v,
                star, fustar, fvstar, out_du, out_dv, out_du, out_dv, False, out_u, out_u,
                out_u, out_u, False)


@_jit
def g2p_with_pic(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v,
                 star, fustar, fvstar, out_du, out_dv, pic_u, pic_v, cux, cuy, cvx, cvy,
                 want_grad):
    """g2p_with_increment (fustar = fvstar = -1: none), and in the same pass v_PIC
    (m/s) into pic_u, pic_v: the move's midpoint correction starts from it; with
    want_grad, also affine_gradients' C_p (1/s) into cux, cuy, cvx, cvy."""
    return _g2p(x, y, u, v, n, h, l, gi0, gj0, nxc, nyc, state, alpha, out_u, out_v,
                star, fustar, fvstar, out_du, out_dv, pic_u, pic_v, True, cux, cuy, cvx,
                cvy, want_grad)


# ----------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------
@_jit
def cell_index(x, y, n, h, out_i, out_j):
    """out_i[p], out_j[p] = floor(x/h), floor(y/h) (int64): the owning cell."""
    for p in range(n):
        out_i[p] = np.int64(math.floor(x[p] / h))
        out_j[p] = np.int64(math.floor(y[p] / h))


@_jit
def sort_key(x, y, n, h, nxc, out_key):
    """out_key[p] = j * nxc + i of the owning cell; sort particles by it
    (``np.argsort(key, kind="stable")``) before P2G/G2P for memory locality."""
    for p in range(n):
        i = np.int64(math.floor(x[p] / h))
        j = np.int64(math.floor(y[p] / h))
        out_key[p] = j * nxc + i
