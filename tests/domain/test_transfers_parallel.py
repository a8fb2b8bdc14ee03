"""Parallel particle-grid machinery: P2G over ranks, reverse scatter-add, migration, ghosts.

Runs at any rank count: the same global particle set is used on COMM_WORLD (split over
the ranks) and on COMM_SELF (the serial reference every rank computes for itself).
"""

from __future__ import annotations

import numpy as np
import pytest
from mpi4py import MPI

from gimp_par.config.model import Block
from gimp_par.domain.boundary import boundary_arrays
from gimp_par.domain.grid import Grid
from gimp_par.domain.particles import FLOAT_FIELDS, Exchanger, Particles, seed_blocks
from gimp_par.kernels import gimp
from gimp_par.kernels.gimp import N_P2G_FIELDS

NXC, NYC, H = 24, 16, 0.01
WALLS = boundary_arrays(NXC, NYC, ("free-slip", "free-slip", "free-slip", "open"))


def random_particles(grid: Grid, n: int, seed: int, half_width: float) -> Particles:
    """The same n random particles on every rank; each rank keeps those in its cells."""
    rng = np.random.default_rng(seed)
    lx, ly = grid.length
    x = rng.uniform(half_width, lx - half_width, n)
    y = rng.uniform(half_width, ly - half_width, n)
    u = rng.normal(size=n)
    v = rng.normal(size=n)
    mine = grid.owner_of_cells(np.floor(x / grid.h).astype(int), np.floor(y / grid.h).astype(int))
    sel = np.flatnonzero(mine == grid.comm.Get_rank())
    floats = np.zeros((sel.size, len(FLOAT_FIELDS)))
    floats[:, 0], floats[:, 1], floats[:, 2], floats[:, 3] = x[sel], y[sel], u[sel], v[sel]
    floats[:, 5] = 1000.0 * (2 * half_width) ** 2
    floats[:, 6] = (2 * half_width) ** 2
    ints = np.zeros((sel.size, 2), np.int64)
    ints[:, 0] = sel
    parts = Particles()
    parts.append(floats, ints)
    return parts


def p2g_owned(grid: Grid, parts: Particles, half_width: float) -> np.ndarray:
    """Summed P2G fields on the owned nodes, (ny, nx, 5)."""
    acc = grid.local_view(grid.p2g_local, N_P2G_FIELDS)
    acc[...] = 0.0
    gi0, gj0 = grid.origin
    bad = gimp.p2g(
        parts.x,
        parts.y,
        parts.u,
        parts.v,
        parts.mass,
        parts.n,
        grid.h,
        half_width,
        gi0,
        gj0,
        grid.nxc,
        grid.nyc,
        acc,
    )
    assert bad == 0
    grid.reverse_scatter_add()
    return grid.local_view(grid.p2g_local, N_P2G_FIELDS)[grid.own_slice].copy()


@pytest.mark.parametrize("half_width", [H / 2, H / 4])
def test_p2g_parallel_equals_serial(comm: MPI.Comm, half_width: float) -> None:
    par = Grid(comm, NXC, NYC, H, WALLS, 3)
    ser = Grid(MPI.COMM_SELF, NXC, NYC, H, WALLS, 3)
    pp = random_particles(par, 3000, 7, half_width)
    sp = random_particles(ser, 3000, 7, half_width)
    a = p2g_owned(par, pp, half_width)
    b = p2g_owned(ser, sp, half_width)
    on = par.owned_nodes
    ref = b[on.j0 : on.j1, on.i0 : on.i1]
    scale = np.abs(ref).max()
    assert np.abs(a - ref).max() <= 1e-12 * scale
    # the ghost copies after the refill agree with the owners' values too
    loc = par.local_view(par.p2g_local, N_P2G_FIELDS)
    g = par.ghost_nodes
    assert np.abs(loc - b[g.j0 : g.j1, g.i0 : g.i1]).max() <= 1e-12 * scale
    # conservation over all ranks: mass and momentum
    tot_m = comm.allreduce(float(pp.mass.sum()))
    tot_px = comm.allreduce(float((pp.mass * pp.u).sum()))
    for fm, fp, valid in (
        (gimp.F_MU, gimp.F_PU, (NYC, NXC + 1)),
        (gimp.F_MV, None, (NYC + 1, NXC)),
    ):
        blk = a[..., fm][
            : max(0, min(on.j1, valid[0]) - on.j0), : max(0, min(on.i1, valid[1]) - on.i0)
        ]
        m = comm.allreduce(float(blk.sum()))
        assert abs(m - tot_m) <= 1e-12 * tot_m
        if fp is not None:
            px = comm.allreduce(float(a[..., fp].sum()))
            assert abs(px - tot_px) <= 1e-12 * max(1.0, abs(tot_px)) * 10
    par.destroy()
    ser.destroy()


def test_uniform_block_interior_mass(comm: MPI.Comm) -> None:
    grid = Grid(comm, NXC, NYC, H, WALLS, 3)
    rho = 1000.0
    parts = seed_blocks(grid, [Block(0.0, 0.16, 0.0, 0.12)], H / 2, rho)
    a = p2g_owned(grid, parts, H / 4)
    on = grid.owned_nodes
    full = rho * H * H
    for j in range(on.j0, on.j1):
        for i in range(on.i0, on.i1):
            if 1 <= i <= 14 and 1 <= j <= 10:
                cell = a[j - on.j0, i - on.i0]
                assert abs(cell[gimp.F_MC] - full) <= 1e-12 * full
                assert abs(cell[gimp.F_MU] - full) <= 1e-12 * full
                assert abs(cell[gimp.F_MV] - full) <= 1e-12 * full
    n = comm.allreduce(parts.n)
    assert n == 32 * 24
    grid.destroy()


def test_seeding_independent_of_rank_count(comm: MPI.Comm) -> None:
    blocks = [Block(0.0, 0.1, 0.0, 0.05), Block(0.15, 0.2, 0.02, 0.1, u=1.0)]
    par = Grid(comm, NXC, NYC, H, WALLS, 3)
    ser = Grid(MPI.COMM_SELF, NXC, NYC, H, WALLS, 3)
    pp = seed_blocks(par, blocks, H, 1000.0)
    sp = seed_blocks(ser, blocks, H, 1000.0)
    gids = np.concatenate(comm.allgather(pp.gid))
    xs = np.concatenate(comm.allgather(pp.x))
    order = np.argsort(gids)
    assert np.array_equal(gids[order], np.sort(sp.gid))
    assert np.array_equal(xs[order], sp.x[np.argsort(sp.gid)])
    par.destroy()
    ser.destroy()


def test_migration_keeps_every_id_once(comm: MPI.Comm) -> None:
    grid = Grid(comm, NXC, NYC, H, WALLS, 3)
    parts = random_particles(grid, 2000, 11, H / 2)
    ex = Exchanger(grid)
    rng = np.random.default_rng(100 + comm.Get_rank())
    lx, ly = grid.length
    for _ in range(25):
        x, y = parts.x, parts.y
        x += rng.uniform(-0.9 * H, 0.9 * H, parts.n)
        y += rng.uniform(-0.9 * H, 0.9 * H, parts.n)
        np.clip(x, H / 2, lx - H / 2, out=x)
        np.clip(y, H / 2, ly - H / 2, out=y)
        lost = ex.migrate(parts)
        assert comm.allreduce(lost) == 0
        owner = grid.owner_of_cells(
            np.floor(parts.x / H).astype(int), np.floor(parts.y / H).astype(int)
        )
        assert np.all(owner == comm.Get_rank())
    gids = np.concatenate(comm.allgather(parts.gid))
    assert np.array_equal(np.sort(gids), np.arange(2000))
    grid.destroy()


def test_ghost_particles_cover_radius(comm: MPI.Comm) -> None:
    grid = Grid(comm, NXC, NYC, H, WALLS, 3)
    parts = random_particles(grid, 2000, 5, H / 2)
    ex = Exchanger(grid)
    radius = 2.4 * H
    allp = ex.exchange_ghosts(parts, radius)
    n_own = parts.n
    gx, gy = allp["x"][n_own:], allp["y"][n_own:]
    # every particle of the whole set within radius of my cells is either mine or a ghost
    xs = np.concatenate(comm.allgather(parts.x))
    ys = np.concatenate(comm.allgather(parts.y))
    box = grid.owned_cells
    dx = np.maximum(np.maximum(box.i0 * H - xs, xs - box.i1 * H), 0.0)
    dy = np.maximum(np.maximum(box.j0 * H - ys, ys - box.j1 * H), 0.0)
    near = (dx * dx + dy * dy <= radius * radius) & (dx + dy > 0)
    assert near.sum() == gx.size
    assert np.allclose(np.sort(xs[near]), np.sort(gx))
    assert np.allclose(np.sort(ys[near]), np.sort(gy))
    grid.destroy()


def test_state_ghost_fill_copies_the_owners_values(comm: MPI.Comm) -> None:
    """set_state_owned then every local node, owned or ghost, holds its owner's value
    (a function of the global node and field), and state_owned gives the owned part."""
    from gimp_par.kernels.gimp import N_STATE_FIELDS

    grid = Grid(comm, NXC, NYC, H, WALLS, 3)

    def value(box) -> np.ndarray:
        j, i, f = np.meshgrid(np.arange(box.j0, box.j1), np.arange(box.i0, box.i1),
                              np.arange(N_STATE_FIELDS), indexing="ij")
        return 1e4 * j + 10.0 * i + f + 0.5

    loc = grid.local_view(grid.state_local, N_STATE_FIELDS)
    loc[...] = -1.0
    grid.set_state_owned(value(grid.owned_nodes))
    assert np.array_equal(grid.local_view(grid.state_local, N_STATE_FIELDS),
                          value(grid.ghost_nodes))
    assert np.array_equal(grid.state_owned(), value(grid.owned_nodes))
    grid.destroy()
