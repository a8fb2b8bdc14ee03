"""Load balancing (gimp_par/domain/balance.py): the cut, the cost model, and moving a run onto
another split without changing it. Runs at any rank count; the moves need >= 2 ranks."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT, advance
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.domain import balance
from gimp_par.kernels.gimp import N_STATE_FIELDS
from gimp_par.run.simulation import Simulation

COARSE_DAM = [
    "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.15",
    "output.interval=0",
]


def test_balanced_ranges_cuts_equal_weight_and_keeps_min_width() -> None:
    assert balance.balanced_ranges(np.ones(160), 2, 4) == [80, 80]
    assert balance.balanced_ranges(np.ones(10), 3, 2) == [4, 3, 3]
    w = np.zeros(100)
    w[:10] = 1.0  # all weight in the first 10 columns
    assert balance.balanced_ranges(w, 2, 4) == [5, 95]
    assert balance.balanced_ranges(w, 4, 4) == [4, 4, 4, 88]  # min width wins
    assert sum(balance.balanced_ranges(np.random.default_rng(1).random(77), 5, 3)) == 77
    with pytest.raises(ValueError):
        balance.balanced_ranges(np.ones(7), 4, 2)
    with pytest.raises(ValueError):
        balance.balanced_ranges(-np.ones(8), 2, 2)


def test_split_cost_prefers_balanced_particles_only_when_they_dominate() -> None:
    """The dam break's water in the left quarter: even cells win when the cells cost
    more, a particle-weighted cut when the particles do (bulk-synchronous cost)."""
    nx = ny = 40
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 10.0, 4000)  # columns 0..9, h = 1
    y = rng.uniform(0.0, 20.0, 4000)
    even = ([20, 20], [40])
    cheap, _, cost0 = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny, (2, 1), 4,
                                               0.1, even)
    assert cheap == even  # 1600 cells + 0.1 x 4000 particles: moving the cut costs more
    dear, cost, cost0 = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny, (2, 1),
                                                 4, 10.0, even)
    assert dear[0][0] < 10 and cost < 0.7 * cost0  # particles split between the ranks
    assert balance.split_cost(np.array([800, 800]), np.array([4000, 0]), 10.0) == cost0


def test_a_band_counts_only_the_cells_near_particles() -> None:
    """With a pressure band of d cells only the cells within d of a particle cost the
    cell phases. The same water as above, at particle_cost 0.1: without a band the even
    split wins (1600 cells against 400 for the particles); with a band of 4 the cells
    are the 14 x 24 near the water, so the particles are split between the ranks."""
    nx = ny = 40
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 10.0, 4000)
    y = rng.uniform(0.0, 20.0, 4000)
    even = ([20, 20], [40])
    plain, _, _ = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny, (2, 1), 4,
                                           0.1, even)
    assert plain == even
    occupied = np.zeros((ny, nx), bool)
    occupied[np.floor(y).astype(int), np.floor(x).astype(int)] = True
    aj, ai = np.nonzero(balance.active_cells(occupied, 4))
    banded, cost, cost0 = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny,
                                                   (2, 1), 4, 0.1, even, (ai, aj))
    assert 4 <= banded[0][0] <= 8 and cost < 0.7 * cost0
    # the present split's cost: all 14 x 24 band cells on rank 0, with its 4000 particles
    assert cost0 == pytest.approx(14 * 24 + 0.1 * 4000)
    active = balance.active_cells(np.pad(np.ones((20, 10), bool), ((0, 20), (0, 30))), 4)
    assert active.sum() == 14 * 24


def test_process_grids_keep_the_cuts_no_longer_than_petscs() -> None:
    assert balance.process_grids(2, 160, 160, (1, 2), 4) == [(1, 2), (2, 1)]
    assert balance.process_grids(4, 160, 160, (2, 2), 4) == [(2, 2)]  # 1 x 4 cuts more
    assert balance.process_grids(2, 400, 40, (2, 1), 4) == [(2, 1)]  # a long channel
    assert balance.process_grids(2, 6, 160, (1, 2), 4) == [(1, 2)]  # too narrow to cut


def test_a_layer_on_the_floor_is_split_by_columns() -> None:
    """Water spread along the floor (the dam break after its collapse): no row cut can
    share it between 2 ranks, a column cut can; the balancer switches the process grid
    when another one is offered."""
    nx = ny = 40
    rng = np.random.default_rng(2)
    x = rng.uniform(0.0, 40.0, 4000)
    y = rng.uniform(0.0, 4.0, 4000)  # the bottom 4 rows
    rows = ([40], [20, 20])
    kept, _, _ = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny, (1, 2), 4,
                                          1.0, rows)
    assert len(kept[0]) == 1  # rows only: every row cut leaves the water on one rank
    grids = balance.process_grids(2, nx, ny, (1, 2), 4)
    best, cost, cost0 = balance.choose_ownership(MPI.COMM_SELF, x, y, 1.0, nx, ny, grids,
                                                 4, 1.0, rows)
    assert best == ([20, 20], [40]) and cost < 0.8 * cost0


def test_the_band_counts_its_cells_without_the_whole_grid(comm: MPI.Comm) -> None:
    """The active cells each rank counts for the balance (PressureBand.active_cells_near:
    its owned cells within d of a particle of any rank, one ghost fill) are exactly the
    serial dilation of the whole tank's occupancy, split among the ranks without overlap."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_DAM, "method.pressure_band=3"])
    sim = Simulation(case, comm)
    advance(sim, 20)
    g, p = sim.grid, sim.parts
    ai, aj = sim.solver.band.active_cells_near(p.x, p.y)
    cells = np.concatenate(comm.allgather(aj * g.nxc + ai))
    xs, ys = np.concatenate(comm.allgather(p.x)), np.concatenate(comm.allgather(p.y))
    occupied = np.zeros((g.nyc, g.nxc), bool)
    occupied[np.clip(np.floor(ys / g.h).astype(int), 0, g.nyc - 1),
             np.clip(np.floor(xs / g.h).astype(int), 0, g.nxc - 1)] = True
    expect = np.flatnonzero(balance.active_cells(occupied, 3))
    sim.destroy()
    assert cells.size == np.unique(cells).size  # no cell counted twice
    assert np.array_equal(np.sort(cells), expect)


def _global_state(sim: Simulation) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Particles by id, the owned grid state and pressure gathered on every rank."""
    comm, g = sim.comm, sim.grid
    parts = {k: np.concatenate(comm.allgather(getattr(sim.parts, k).copy()))
             for k in ("gid", "x", "y", "u", "v", "p")}
    order = np.argsort(parts["gid"])
    parts = {k: v[order] for k, v in parts.items()}
    state = np.zeros((g.nyc + 1, g.nxc + 1, N_STATE_FIELDS))
    on = g.owned_nodes
    state[on.j0:on.j1, on.i0:on.i1] = g.state_owned()
    comm.Allreduce(MPI.IN_PLACE, state, op=MPI.SUM)
    pres = np.zeros((g.nyc, g.nxc))
    oc = sim.solver.owned_cells
    pres[oc.j0:oc.j1, oc.i0:oc.i1] = sim.solver.x.getArray(readonly=True).reshape(oc.shape)
    comm.Allreduce(MPI.IN_PLACE, pres, op=MPI.SUM)
    return parts, state, pres


@pytest.mark.skipif(MPI.COMM_WORLD.Get_size() < 2, reason="a re-split needs >= 2 ranks")
def test_relayout_moves_particles_state_and_pressure_exactly(comm: MPI.Comm) -> None:
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     COARSE_DAM + ["parallel.load_balance=cells", "time.end=2.0"])
    sim = Simulation(case, comm)
    for _ in range(20):
        sim.advance()
    before = _global_state(sim)
    lx, ly = sim.grid.ownership
    # move the first cut by 5 cells along the split direction (any valid split will do)
    new = ([lx[0] - 5, *lx[1:-1], lx[-1] + 5], ly) if len(lx) > 1 else \
        (lx, [ly[0] - 5, *ly[1:-1], ly[-1] + 5])
    assert sim.relayout(new)
    assert sim.grid.ownership == new
    assert not sim.relayout(new)  # the same split: nothing to do
    after = _global_state(sim)
    for k in before[0]:
        np.testing.assert_array_equal(before[0][k], after[0][k])
    np.testing.assert_array_equal(before[1], after[1])
    np.testing.assert_array_equal(before[2], after[2])
    # every particle lives on the rank owning its cell
    g = sim.grid
    ci = np.floor(sim.parts.x / g.h).astype(int)
    cj = np.floor(sim.parts.y / g.h).astype(int)
    assert np.all(g.owner_of_cells(ci, cj) == comm.rank)
    sim.destroy()


@pytest.mark.skipif(MPI.COMM_WORLD.Get_size() < 2, reason="a re-split needs >= 2 ranks")
def test_particle_weighted_split_gives_the_same_flow(comm: MPI.Comm) -> None:
    """The coarse dam break with a forced particle-weighted split (re-cut every 50 steps)
    against PETSc's even split: the same flow to solver tolerance (1e-7 m)."""
    runs = []
    for extra in (["parallel.load_balance=cells"],
                  ["parallel.load_balance=particles", "parallel.particle_cost=100"]):
        sim = Simulation(load_case(ROOT / "cases/dam_break_cfl.toml",
                                   [*COARSE_DAM, "time.end=2.0", *extra]), comm)
        for _ in range(120):
            sim.advance()
        runs.append((_global_state(sim)[0], sim.grid.ownership))
        sim.destroy()
    (a, split_a), (b, split_b) = runs
    assert split_a != split_b  # the weighted run really used another split
    np.testing.assert_allclose(a["x"], b["x"], atol=1e-7, rtol=0)
    np.testing.assert_allclose(a["y"], b["y"], atol=1e-7, rtol=0)
