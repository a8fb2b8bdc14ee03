"""`pressure.solver = "direct"` (CG + a redundant sparse Cholesky factorisation): the same
pressure as CG + GAMG, in one iteration, with and without the pressure band; its case key.

In process, at any rank count.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT, advance, factor_nonzeros, gather_cells, light_phase
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.config.footprint import direct_solve_bytes
from gimp_par.config.pressure_solvers import SOLVERS
from gimp_par.domain.boundary import boundary_arrays
from gimp_par.domain.grid import Grid
from gimp_par.errors import CaseError, SimulationError
from gimp_par.kernels.gimp import N_STATE_FIELDS
from gimp_par.memory import MEMORY_ENV
from gimp_par.method.pressure import make_pressure_solver
from gimp_par.run.simulation import Simulation

# the coarse dam break (a/h = 10: 40 x 40 cells, one particle per cell), to t = 0.1 s
COARSE = ["grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.3"]


@pytest.mark.parametrize("band", [0, 3])
def test_direct_solve_matches_gamg_in_one_iteration(comm: MPI.Comm, band: int) -> None:
    """On the coarse dam break's state at t = 0.1 s, the direct solve's pressure is the
    CG + GAMG solve's within 1e-6 of the largest pressure (both at ksp_rtol 1e-8), and it
    takes one CG iteration."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE)
    sim = Simulation(case, comm)
    dt = 0.0
    while sim.loop.t < 0.1:
        dt = advance(sim, 1)
    st, g, ph = sim.stepper, sim.grid, sim.physics
    acc, _ = st.transfer_to_grid()
    prev = g.local_view(g.state_local, N_STATE_FIELDS)
    even = case.parallel.load_balance == "particles"
    light = (*light_phase(sim), *ph.gravity)
    pressures, stats = {}, {}
    for name in ("gamg", "direct"):
        solver = make_pressure_solver(g, ph.rho0, even_split=even, band=band,
                                      light=light, solver=name)
        solver.update_band(acc)
        solver.compute_faces(acc, prev, dt, ph.gravity, st.air_mass, 0.0)
        solver.assemble(dt)
        stats[name] = solver.solve()
        c = solver.owned_cells
        pressures[name] = gather_cells(comm, c, solver.x.getArray(readonly=True)
                                       .reshape(c.shape), (g.nyc, g.nxc))
        solver.destroy()
    scale = float(np.abs(pressures["gamg"]).max())
    worst = float(np.abs(pressures["direct"] - pressures["gamg"]).max())
    print(f"band {band}: direct vs GAMG {worst / scale:.2e} of the largest pressure "
          f"({scale:.1f} Pa); iterations {stats['direct'].iterations} against "
          f"{stats['gamg'].iterations}")
    assert stats["direct"].reason > 0 and stats["gamg"].reason > 0
    assert stats["direct"].iterations == 1
    assert worst <= 1e-6 * scale
    sim.destroy()


def test_solver_key() -> None:
    """The default is "auto"; "direct" is accepted in an open tank; anything else, or
    "direct" in a closed tank (singular matrix), names the key."""
    path = ROOT / "cases/dam_break_fast.toml"
    assert load_case(path).pressure.solver == "auto"
    assert load_case(path, ["pressure.solver=direct"]).pressure.solver == "direct"
    assert set(SOLVERS) == {"gamg", "direct"}
    with pytest.raises(CaseError) as e:
        load_case(path, ["pressure.solver=lu"])
    assert e.value.key == "pressure.solver" and "gamg" in str(e.value)
    with pytest.raises(CaseError) as e:
        load_case(ROOT / "cases/free_fall.toml", ["pressure.solver=direct"])
    assert e.value.key == "pressure.solver" and "closed" in str(e.value)


def test_direct_solver_picks_the_ordering_with_the_least_fill(comm: MPI.Comm) -> None:
    """At each block build the direct solver orders the block's rows by nd or by qmd,
    whichever fills the factor less (the replicated block is renumbered into that order);
    an ordering named in the options is used as it is."""
    from petsc4py import PETSc

    from gimp_par.method.pressure import ORDERINGS

    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE, "pressure.solver=direct", "method.pressure_band=3"])
    sim = Simulation(case, comm)
    while sim.loop.t < 0.1:
        advance(sim, 1)
    solver = sim.solver
    assert sum(solver.orderings.values()) >= 1 and set(solver.orderings) <= set(ORDERINGS)
    kept = solver.ksp.getPC().getFactorMatrix().getInfo()["nz_used"]
    # the block in the ranks' numbering: row k of it is row position[k] of solver.A
    position = PETSc.IS().createGeneral(solver._position.astype(PETSc.IntType),
                                        comm=PETSc.COMM_SELF)
    own = solver.A.permute(position, position)
    fills = {ordering: factor_nonzeros(own, ordering) for ordering in ORDERINGS}
    print(f"factor nonzeros {fills}, kept {kept}; choices {solver.orderings}")
    assert kept == min(fills.values())
    # the estimate that refuses a whole-tank direct solve before allocating bounds the count
    n = solver.A.getSize()[0]
    assert direct_solve_bytes(n) >= direct_solve_bytes(n, kept)
    own.destroy()
    position.destroy()
    sim.destroy()
    named = load_case(ROOT / "cases/dam_break_cfl.toml",
                      [*COARSE, "pressure.solver=direct", "method.pressure_band=3",
                       "pressure.petsc_options.pc_factor_mat_ordering_type=rcm"])
    sim = Simulation(named, comm)
    advance(sim, 3)
    assert set(sim.solver.orderings) == {"from the options"}
    sim.destroy()


def test_a_direct_solve_too_big_for_the_machine_stops_at_the_build(
    comm: MPI.Comm, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A band block whose counted factor needs more than half of what each rank may hold
    (here a machine of 0.1 MiB per rank) stops the run on every rank at the build, with
    the reason and the figures; with 0.5 MiB it runs (the block: 299 unknowns, about
    0.09 MiB)."""
    over = [*COARSE, "pressure.solver=direct", "method.pressure_band=3"]
    monkeypatch.setenv(MEMORY_ENV, "0.1")
    sim = Simulation(load_case(ROOT / "cases/dam_break_cfl.toml", over), comm)
    with pytest.raises(SimulationError, match="direct_solve_too_big: the direct solve of "
                       r"\d+ unknowns needs about .* MiB on every rank .*counted"):
        advance(sim, 1)
    sim.destroy()
    monkeypatch.setenv(MEMORY_ENV, "0.5")
    sim = Simulation(load_case(ROOT / "cases/dam_break_cfl.toml", over), comm)
    advance(sim, 1)
    sim.destroy()


@pytest.mark.parametrize(("case_file", "over", "picked", "why"), [
    ("dam_break_cfl.toml", [*COARSE, "method.pressure_band=0"], "direct",
     "1600 unknowns <= 10000"),
    ("dam_break_cfl.toml", COARSE, "direct", "unknowns in the band"),
    ("dam_break.toml", [], "gamg", "25600 unknowns > 10000"),
    ("dam_break.toml", ["method.pressure_band=4"], "direct", "unknowns in the band"),
    ("free_fall.toml", [], "gamg", "a closed tank"),
    ("dam_break_cfl.toml", [*COARSE, "pressure.petsc_options.pc_gamg_threshold=0.02"],
     "gamg", "set the preconditioner"),
    ("dam_break_cfl.toml", [*COARSE, "method.pressure_band=0", "memory"], "gamg",
     "would not fit"),
])
def test_auto_picks_the_solver_and_says_why(comm: MPI.Comm, monkeypatch: pytest.MonkeyPatch,
                                            case_file: str, over: list[str], picked: str,
                                            why: str) -> None:
    """pressure.solver = "auto" (the default) runs the direct solve on a small open tank
    (every cell or the band's at the start, at most 10^4), GAMG on a larger one, in a
    closed tank, when the options set the preconditioner, or when the factor would not
    fit (here a machine of 0.1 MiB per rank); the run's case names the pick."""
    if "memory" in over:
        over = [o for o in over if o != "memory"]
        monkeypatch.setenv(MEMORY_ENV, "0.1")
    sim = Simulation(load_case(ROOT / "cases" / case_file, over), comm)
    choice = sim.solver_choice
    solver = sim.case.pressure.solver
    sim.destroy()
    if comm.Get_size() > 4:  # the direct solve is not picked beyond 4 ranks
        assert solver == "gamg", choice
        return
    assert solver == picked, choice
    assert choice.startswith(f'pressure.solver = "auto" picked "{picked}"') and why in choice


@pytest.mark.parametrize(("solver", "band", "ownership", "path"), [
    ("direct", 0, None, "DirectSolver"),
    ("direct", 3, None, "DirectSolver"),
    ("gamg", 3, None, "BandSolver"),
    ("gamg", 0, None, "WholeTankSolver"),
    ("gamg", 0, "uneven", "EvenSplitSolver"),
])
def test_each_solver_and_band_gets_its_solve_path(comm: MPI.Comm, solver: str, band: int,
                                                  ownership: str | None, path: str) -> None:
    """make_pressure_solver picks one class per solve path: the direct solver's replicated
    block, the band's block, the whole tank, and the whole tank on its own even split
    when the grid's split is uneven (2 ranks or more)."""
    size = comm.Get_size()
    if ownership and size < 2:
        pytest.skip("an uneven split needs 2 ranks or more")
    nx, ny = 8 * size, 8
    split = None
    if ownership:  # the first rank gets 4 cells more than the others
        xs = [8 + 4 if r == 0 else 8 - 4 // (size - 1) for r in range(size)]
        xs[-1] += nx - sum(xs)
        split = (xs, [ny])
    walls = boundary_arrays(nx, ny, ("free-slip", "free-slip", "free-slip", "open"))
    g = Grid(comm, nx, ny, 0.01, walls, 3, split)
    light = (1e-3, 0.0, 0.0, -9.81) if band else None
    s = make_pressure_solver(g, 1000.0, even_split=True, band=band, light=light, solver=solver)
    try:
        assert type(s).__name__ == path
        assert s.replicated is (solver == "direct")
        assert s.blocked is (solver == "direct" or band > 0)
        assert (s.cda is g.cda) is (path != "EvenSplitSolver")
    finally:
        s.destroy()
        g.destroy()
