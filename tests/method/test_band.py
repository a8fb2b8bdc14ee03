"""The pressure band (method.pressure_band, gimp_par/method/band.py): kernels, the solve against
the whole-tank solve, its invariant, the faces it skips, and the case checks.

In process, at any rank count.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import (
    ROOT,
    advance,
    assert_same_particles,
    bit_reproducible,
    gather_cells,
    light_phase,
)
from mpi4py import MPI

from gimp_par.config.case import load_case, parse_case
from gimp_par.errors import CaseError
from gimp_par.kernels import band as kband
from gimp_par.kernels.gimp import F_MC, N_STATE_FIELDS
from gimp_par.method.pressure import make_pressure_solver
from gimp_par.run.simulation import Simulation

# the coarse dam break (a/h = 10: 40 x 40 cells, one particle per cell)
COARSE_BAND = ["grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.3",
               "method.pressure_band=3"]


def _dilate_brute(mask: np.ndarray, d: int) -> np.ndarray:
    ny, nx = mask.shape
    out = np.zeros_like(mask)
    for j in range(ny):
        for i in range(nx):
            out[j, i] = mask[max(j - d, 0):j + d + 1, max(i - d, 0):i + d + 1].any()
    return out


@pytest.mark.parametrize("d", [0, 1, 2, 5, 40])
def test_dilate_matches_the_definition(d: int) -> None:
    rng = np.random.default_rng(7 + d)
    for shape, density in (((13, 17), 0.05), ((1, 9), 0.2), ((30, 4), 0.01)):
        mask = (rng.random(shape) < density).astype(np.uint8)
        out, tmp = np.zeros_like(mask), np.zeros_like(mask)
        kband.dilate(mask, d, tmp, out)
        assert np.array_equal(out, _dilate_brute(mask, d)), (shape, d)
    core = np.zeros((4, 4), np.uint8)
    core[1:3, 1:3] = 1
    inside, outside = core.copy(), core.copy()
    outside[0, 0] = 1
    assert not kband.any_outside(inside, core)
    assert kband.any_outside(outside, core)


def _light_pressure(sim: Simulation, j0: int, j1: int) -> np.ndarray:
    """The light phase's hydrostatic pressure (Pa) of cell rows [j0, j1), as a column."""
    eps_rho, ref = light_phase(sim)
    yc = (np.arange(j0, j1) + 0.5) * sim.grid.h
    return (eps_rho * (ref - 9.8 * yc))[:, None]


def test_band_solve_matches_the_whole_tank_in_the_water(comm: MPI.Comm) -> None:
    """On the state of the coarse dam break at 0.1 s (run without a band), the band's
    pressure in the cells with mass is the whole-tank solve's within 0.1% of the largest
    pressure (measured: 0.05% on the paper's 160 x 160 grid); the held cells carry the
    light phase's hydrostatic pressure; the matrix is symmetric."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_BAND[:-1], "method.pressure_band=0", "pressure.solver=gamg"])
    sim = Simulation(case, comm)
    dt = 0.0
    while sim.loop.t < 0.1:
        dt = advance(sim, 1)
    st, g = sim.stepper, sim.grid
    acc, _ = st.transfer_to_grid()
    prev = g.local_view(g.state_local, N_STATE_FIELDS)
    even = case.parallel.load_balance == "particles"
    eps_rho, ref = light_phase(sim)
    banded = make_pressure_solver(g, sim.physics.rho0, even_split=even, band=3,
                                  light=(eps_rho, ref, *sim.physics.gravity))
    full = st.solver
    for solver in (banded, full):
        solver.update_band(acc)
        solver.compute_faces(acc, prev, dt, sim.physics.gravity, st.air_mass, 0.0)
        solver.assemble(dt)
        solver.solve()
    assert banded.A.isSymmetric(1e-12)
    shape = (g.nyc, g.nxc)
    sb = banded.owned_cells
    p_band = gather_cells(comm, sb, banded.x.getArray(readonly=True).reshape(sb.shape), shape)
    p_full = gather_cells(comm, sb, full.x.getArray(readonly=True).reshape(sb.shape), shape)
    oc, (gi0, gj0) = g.owned_cells, g.origin
    mass = gather_cells(comm, oc, acc[oc.j0 - gj0:oc.j1 - gj0, oc.i0 - gi0:oc.i1 - gi0, F_MC] > 0.0,
                   shape)
    held = gather_cells(comm, oc, banded.band.held(oc), shape).astype(bool)
    scale = float(np.abs(p_full).max())
    worst = float(np.abs(p_band - p_full)[mass].max())
    print(f"band vs whole tank: {worst / scale:.2e} of the largest pressure; "
          f"{held.sum()} of {held.size} cells held")
    assert worst <= 1e-3 * scale
    # held cells: p = eps rho0 (ref + g.x); they are most of the tank, and none has mass
    p_h = np.broadcast_to(_light_pressure(sim, 0, g.nyc), shape)
    assert np.allclose(p_band[held], p_h[held], rtol=1e-12, atol=0.0)
    assert held.sum() > 0.5 * held.size and not (held & mass).any()
    banded.destroy()
    sim.destroy()


def test_mass_never_comes_near_a_held_cell(comm: MPI.Comm) -> None:
    """Over the coarse dam break to 0.3 s (impact on the far wall and run-up included),
    every cell with mass stays at least 3 cells from every held cell, and the band is
    rebuilt on far fewer steps than it is used."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE_BAND)
    sim = Simulation(case, comm)
    band = sim.solver.band
    steps = 0
    while sim.loop.t < 0.3:
        advance(sim, 1)
        steps += 1
        gb, oc = band.ghost, sim.grid.owned_cells
        held = (1 - band._active).astype(np.uint8)
        near_held, tmp = np.zeros_like(held), np.zeros_like(held)
        kband.dilate(held, 2, tmp, near_held)
        owned_near = near_held[oc.j0 - gb.j0:oc.j1 - gb.j0, oc.i0 - gb.i0:oc.i1 - gb.i0]
        acc = sim.grid.local_view(sim.grid.p2g_local, 5)
        gi0, gj0 = sim.grid.origin
        mass = acc[oc.j0 - gj0:oc.j1 - gj0, oc.i0 - gi0:oc.i1 - gi0, F_MC] > 0.0
        assert not (mass & (owned_near > 0)).any(), sim.loop.step
    builds = band.builds
    print(f"{steps} steps, {builds} band builds")
    assert builds <= steps // 2
    sim.destroy()


def test_band_needs_an_open_tank_and_a_valid_width() -> None:
    closed = (ROOT / "cases/hydrostatic.toml").read_text().replace('top = "open"',
                                                                   'top = "free-slip"')
    with pytest.raises(CaseError, match="method.pressure_band"):
        parse_case(closed, overrides=["method.pressure_band=4"])
    parse_case(closed, overrides=["method.pressure_band=0"])
    for bad in (1, -2, 65):
        with pytest.raises(CaseError, match=r"method.pressure_band = .*0 or an integer"):
            load_case(ROOT / "cases/dam_break.toml", [f"method.pressure_band={bad}"])
    assert math.isclose(load_case(ROOT / "cases/dam_break.toml",
                                  ["method.pressure_band=4"]).method.pressure_band, 4)


def test_a_tank_without_mass_holds_every_cell(comm: MPI.Comm) -> None:
    """With no particle mass anywhere the band is empty: every cell takes the light
    phase's pressure and the solve has no unknowns (no KSP call on an empty matrix)."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE_BAND)
    sim = Simulation(case, comm)
    st, g = sim.stepper, sim.grid
    acc, _ = st.transfer_to_grid()
    acc[...] = 0.0
    prev = g.local_view(g.state_local, N_STATE_FIELDS)
    solver = st.solver
    solver.update_band(acc)
    solver.compute_faces(acc, prev, 1e-3, sim.physics.gravity, st.air_mass, 0.0)
    solver.assemble(1e-3)
    stats = solver.solve()
    assert stats.unknowns == 0 and stats.iterations == 0 and stats.reason > 0
    sb = solver.owned_cells
    p = solver.x.getArray(readonly=True).reshape(sb.shape)
    assert np.allclose(p, _light_pressure(sim, sb.j0, sb.j1), rtol=1e-12, atol=0.0)
    sim.destroy()


@pytest.mark.parametrize("solver", ["gamg", "direct"])
def test_faces_beyond_the_active_box_need_no_pass(comm: MPI.Comm, solver: str) -> None:
    """Between band builds, compute_faces and project skip the faces beyond the band's
    active box (all between held cells, left at rest by the build's pass). Over the
    coarse dam break to 0.2 s (CFL step, so v* there would change with dt), that run is
    bit for bit the run that passes over every face at every step, and the box is
    smaller than the rank's nodes on most steps. (GAMG on 3 ranks or more is
    not bit for bit with itself: there, within helpers.GAMG_ROUNDOFF_BOUND.)"""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_BAND, f"pressure.solver={solver}"])
    sims = [Simulation(case, comm), Simulation(case, comm)]
    skipped = steps = 0
    while sims[0].loop.t < 0.2:
        sims[1].solver._full_pass = True  # the reference: every face, every step
        for sim in sims:
            advance(sim, 1)
        steps += 1
        g = sims[0].grid
        box = sims[0].solver._active_nodes(g.owned_nodes)
        skipped += box.shape[0] * box.shape[1] < g.owned_nodes.shape[0] * g.owned_nodes.shape[1]
    fast, full = (s.parts.as_dict() for s in sims)
    exact = bit_reproducible(solver, sims[0].grid.proc_sizes)
    assert_same_particles(fast, full, exact, comm)
    if exact:
        states = [s.grid.state_owned() for s in sims]
        assert comm.allreduce(int(np.array_equal(states[0], states[1])), op=MPI.MIN)
    skipped = comm.allreduce(skipped)
    print(f"{solver}: {steps} steps; active box smaller than the nodes on {skipped} "
          f"(rank-steps)")
    assert skipped > steps // 2
    for sim in sims:
        sim.destroy()


@pytest.mark.parametrize("solver", ["gamg", "direct"])
def test_fallback_follows_the_block_through_band_builds(comm: MPI.Comm, solver: str) -> None:
    """With the main KSP failing on every step (one CG + Jacobi iteration), every step is
    solved by the CG + ICC fallback, also after a band build has changed the block's size
    (the fallback set up for the old block once raised 'Cannot change local size')."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_BAND, f"pressure.solver={solver}",
                      "pressure.petsc_options.ksp_max_it=1",
                      "pressure.petsc_options.ksp_type=cg",
                      "pressure.petsc_options.pc_type=jacobi"])
    sim = Simulation(case, comm)
    sizes = set()
    steps = 0
    while len(sizes) < 3 and steps < 400:
        advance(sim, 1)
        steps += 1
        sizes.add(sim.solver.A.getSize()[0])
    print(f"{solver}: {steps} steps, block sizes {sorted(sizes)}, "
          f"{sim.solver.fallbacks} fallbacks")
    assert len(sizes) >= 3
    assert sim.solver.fallbacks == steps
    sim.destroy()


def test_a_restart_solves_on_the_direct_solves_stored_band(comm: MPI.Comm,
                                                           shared_tmp) -> None:
    """The direct solve rebuilds its band only when the mass leaves the core (not at every
    fresh set-up, every 50 steps, as CG + GAMG does), so a checkpoint stores the band's
    build flags. A restart from it rebuilds that band: its next steps are bit for bit the
    continuous run's. A band built from the restart's own mass (the restore dropped) gives
    other steps, at least at one of the checkpoints tried."""
    from gimp_par.run.checkpoint import read_checkpoint_meta, restore_checkpoint, write_checkpoint

    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_BAND, "pressure.solver=direct", "time.end=3.0"])
    run = Simulation(case, comm)
    fields = ("x", "y", "u", "v", "p")
    differed = 0
    for k in range(6):
        for _ in range(50):
            run.advance()
        path = write_checkpoint(run, shared_tmp / f"ck{k}", {"timeseries_rows": 0,
                                                             "snapshot_index": 0}, "{}", 1)
        meta = read_checkpoint_meta(comm, path)
        restarts = []
        for keep_band in (True, False):
            sim = Simulation(case, comm)
            restore_checkpoint(sim, path, meta)
            if not keep_band:
                sim.solver._restore_band = None
            restarts.append(sim)
        for _ in range(10):
            for sim in (run, *restarts):
                sim.advance()
        ref, kept, dropped = (s.parts.as_dict() for s in (run, *restarts))
        for key in fields:
            assert np.array_equal(ref[key], kept[key]), (k, key)
        same = all(ref[key].shape == dropped[key].shape and np.array_equal(ref[key], dropped[key])
                   for key in fields)
        differed += comm.allreduce(0 if same else 1) > 0
        for sim in restarts:
            sim.destroy()
    print(f"a band from the restart's own mass changed the steps at {differed} of 6 "
          "checkpoints")
    assert differed >= 1
    run.destroy()
