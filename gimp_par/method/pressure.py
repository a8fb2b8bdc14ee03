"""The pressure projection: the variational Poisson system on the cell DMDA, KSP + GAMG.

The matrix pattern (5-point, only neighbours that exist) is built once; each step
refreshes its values and the right-hand side from the face densities and intermediate
velocities (kernels/poisson.py), solves with CG + GAMG under the options prefix
`pressure_`, and projects the face velocities. The previous pressure is CG's initial
guess. Case-file PETSc options go under the prefix; the command line wins over them.

The solve has its own split of the cells, PETSc's even one, whatever split the
particles use (gimp_par/domain/balance.py): the phases are bulk-synchronous, so the solve must
be balanced by cells while the particle phases are balanced by particles. When the two
splits differ, each step moves the faces the assembly needs (one cell beyond the owned
ones) to the solve's split and the pressures the projection needs back (balance.BoxMove,
planned once).

With a pressure band (`method.pressure_band = d > 0`, gimp_par/method/band.py) the cells far
from the mass are held at the light phase's hydrostatic pressure: their rows are the
identity and the solved rows next to them carry the held pressure on their right-hand
side, so the matrix stays symmetric and splits into the band's block and the identity.
The KSP then solves only the band's block: each rank's solved cells are its rows, in the
grid's own split (no move to the even one), with a COO pattern built when the band is
(with a fresh preconditioner); between builds only its values are refreshed, so GAMG
reuses its set-up as it does for the whole matrix, and compute_faces and project skip
the faces beyond the band's active box.

`pressure.solver = "direct"`: the block (the band's, or every cell as one block without
a band) is gathered on every rank by one all-gather of the ranks' values per step and
factored there by Cholesky on PETSC_COMM_SELF (ordering nd or qmd, whichever fills the
factor less), applied once by Richardson with its residual checked.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from gimp_par.config.footprint import DIRECT_MEMORY_SHARE, direct_solve_bytes
from gimp_par.config.model import PETSC_PREFIX, Case
from gimp_par.config.pressure_solvers import DEFAULT, DIRECT, GAMG, solver_kind
from gimp_par.domain import balance
from gimp_par.domain.boundary import is_closed
from gimp_par.domain.grid import Box, Grid
from gimp_par.domain.porous import PorousMedium
from gimp_par.errors import SimulationError
from gimp_par.kernels import fill as kfill
from gimp_par.kernels import poisson, porous
from gimp_par.kernels.gimp import N_STATE_FIELDS
from gimp_par.memory import MIB, rank_memory_bytes
from gimp_par.method.band import PressureBand

# the face fields the assembly reads (moved to the solve's split when it differs)
ASSEMBLY_FIELDS = (poisson.FA_RHO_U, poisson.FA_USTAR, poisson.FA_RHO_V, poisson.FA_VSTAR)

# the case schema documents both (docs/case_schema.md)
PREFIX = PETSC_PREFIX


@dataclass
class SolveStats:
    """What one pressure solve did."""

    iterations: int
    residual: float
    reason: int
    fallback: bool = False
    unknowns: int = 0  # rows the KSP solved (all cells, or the band's)
    rebuilt: bool = False  # the band (and its block and preconditioner) was rebuilt


def direct_solve_too_big(unknowns: int, rank_bytes: int, factor_nonzeros: int | None = None,
                         advice: str = f'use "{GAMG.name}"') -> str | None:
    """Why the direct solve of `unknowns` rows cannot fit in `rank_bytes` per rank, or None."""
    need = direct_solve_bytes(unknowns, factor_nonzeros)
    if need <= DIRECT_MEMORY_SHARE * rank_bytes:
        return None
    how = "counted" if factor_nonzeros is not None else "estimated"
    return (f"the direct solve of {unknowns} unknowns needs about {need / MIB:.3g} MiB on "
            f"every rank (its factor, {how}, is replicated), more than "
            f"{DIRECT_MEMORY_SHARE:.0%} of the {rank_bytes / MIB:.3g} MiB this machine gives "
            f"each rank (gimp_par/memory.py); {advice}")


# pressure.solver = "auto" picks the direct solve up to this many unknowns at the start:
# the measured crossover on 1-2 ranks (docs/performance.md, "The direct pressure solve":
# equal at 1,600 unknowns, 20% faster at about 4,000, equal near 14,000, 60% slower at
# 25,600), and on at most AUTO_DIRECT_MAX_RANKS ranks: its factorisation is the same
# serial work on every rank, so it gains nothing from more ranks, while GAMG's share
# shrinks (not measured beyond 2 cores here).
AUTO_DIRECT_MAX_UNKNOWNS = 10_000
AUTO_DIRECT_MAX_RANKS = 4


def choose_solver(case: Case, grid: Grid, x: np.ndarray, y: np.ndarray) -> tuple[str, str]:
    """The solver `pressure.solver = "auto"` runs (DIRECT's or GAMG's name) and why, from the
    tank, the unknowns at the start (every cell, or the band's cells near the particles
    at (x, y), m), the rank count and the memory (the same on every rank). Collective."""
    comm, size = grid.comm, grid.comm.Get_size()
    d = case.method.pressure_band
    gamg, direct = GAMG.name, DIRECT.name
    if DIRECT.closed_tank and is_closed(grid.boundary, grid.nxc, grid.nyc):
        return gamg, "a closed tank: the direct solve needs an open side"
    if size > AUTO_DIRECT_MAX_RANKS:
        return gamg, f"{size} ranks > {AUTO_DIRECT_MAX_RANKS}"
    if any(k.startswith(("pc_", "mg_")) for k, _ in case.pressure.petsc_options):
        return gamg, "petsc_options set the preconditioner"
    if d:
        band = PressureBand(grid, d)
        unknowns = comm.allreduce(int(band.active_cells_near(x, y)[0].size))
        band.destroy()
        what = f"{unknowns} unknowns in the band at the start"
    else:
        unknowns = grid.nxc * grid.nyc
        what = f"{unknowns} unknowns"
    if unknowns > AUTO_DIRECT_MAX_UNKNOWNS:
        return gamg, f"{what} > {AUTO_DIRECT_MAX_UNKNOWNS}"
    if direct_solve_too_big(unknowns, rank_memory_bytes(comm)) is not None:
        return gamg, f"{what}: the direct solve's factor would not fit in memory"
    return direct, f"{what} <= {AUTO_DIRECT_MAX_UNKNOWNS}, {size} rank(s)"


# the direct solver's candidate fill-reducing orderings, and the option that names one
ORDERINGS = ("nd", "qmd")
ORDERING_OPTION = "pc_factor_mat_ordering_type"


class PressureOptions:
    """The PETSc options of a run's pressure solves, under the prefix `pressure_`: the
    solver's set (pressure_solvers.SOLVERS), the case's on top, and the command line's,
    which win.

    They are in PETSc's database only while a KSP reads them (`with options.pushed():`
    around its creation and each solve, where GAMG makes its levels): nothing lingers
    between solvers or runs, so any `pressure_` option found there at a push is the
    command line's.
    """

    def __init__(self, case_options: tuple[tuple[str, str], ...] = (),
                 solver: str = DEFAULT) -> None:
        self.values = {**dict(solver_kind(solver).options), **dict(case_options)}
        self.case_names = frozenset(k for k, _ in case_options)

    @staticmethod
    def command_line() -> set[str]:
        """The pressure options (names without the prefix) in PETSc's database outside a
        push: the command line's."""
        return {n[len(PREFIX):] for n in PETSc.Options().getAll() if n.startswith(PREFIX)}

    def user(self) -> set[str]:
        """The pressure options (names without the prefix) the case or the command line set."""
        return set(self.case_names) | self.command_line()

    @contextmanager
    def pushed(self) -> Iterator[None]:
        """The options in PETSc's database for the block's duration (none the command line
        set is touched); removed after it, also on an exception."""
        opts = PETSc.Options()
        from_cli = self.command_line()
        added = []
        for key, value in self.values.items():
            if key not in from_cli:
                opts.setValue(PREFIX + key, value)
                added.append(PREFIX + key)
        try:
            yield
        finally:
            for name in added:
                opts.delValue(name)


class PressureSolver:
    """Assembles and solves `sum_f k_f (p_c - p_nb) = rhs` on the owned cells of `grid`:
    what every solve path shares (the faces, the band, the options, the fallback KSP, the
    projection). A path (WholeTankSolver, EvenSplitSolver, BandSolver, DirectSolver)
    owns its operator: which cells are its rows, where they live, how it is assembled and
    solved. `make_pressure_solver` picks the path.

    band: `method.pressure_band` in cells (0 = every cell is an unknown); light: the light
    phase's hydrostatic pressure `eps_rho (ref + gx x + gy y)` as (eps_rho kg/m^3, ref
    m^2/s^2, gx, gy m/s^2), required with a band; cda: the cell DMDA of the solve (default
    the grid's).
    """

    # the solve's rows are a block of the cells (the band's, or every cell for the direct
    # solver), replicated on every rank (a direct factorisation) or not
    blocked = False
    replicated = False

    def __init__(self, grid: Grid, rho0: float, band: int = 0,
                 light: tuple[float, float, float, float] | None = None,
                 options: PressureOptions | None = None, cda: PETSc.DMDA | None = None,
                 solver: str = DEFAULT) -> None:
        self.grid = grid
        self.rho0 = rho0
        # the KSPs' options (the solver's set without case options unless given)
        self.options = options if options is not None else PressureOptions((), solver)
        self.orderings: dict[str, int] = {}  # the direct solver's choices, per ordering
        self._restore_band: np.ndarray | None = None  # a checkpoint's band, for update_band
        if band and light is None:
            raise ValueError("a pressure band needs the light phase's pressure (an open tank)")
        self.band = PressureBand(grid, band) if band else None
        self.light = light if light is not None else (0.0, 0.0, 0.0, 0.0)
        self.cda = cda if cda is not None else grid.cda
        (i0, i1), (j0, j1) = self.cda.getRanges()
        self.owned_cells = Box(i0, i1, j0, j1)
        (i0, i1), (j0, j1) = self.cda.getGhostRanges()
        self.cell_ghost = Box(i0, i1, j0, j1)
        self.rank_cells = [grid.rank_cell_box(r) for r in range(grid.comm.Get_size())]
        self.b = self.cda.createGlobalVec()
        self.x = self.cda.createGlobalVec()
        self.x_local = self.cda.createLocalVec()
        self.x.zeroEntries()
        self.x_guess = self.x.duplicate()
        self._fallback_ksp: PETSc.KSP | None = None
        self.fallbacks = 0
        self.fresh_setup_next = False  # rebuild the preconditioner from scratch next solve
        self.nullspace = None
        self.faces = np.zeros((*grid.ghost_nodes.shape, poisson.N_FACE_FIELDS))
        # the operator the KSP solves (the whole matrix, or the block of a block path)
        self.A: PETSc.Mat | None = None
        self._block: dict[str, PETSc.Object] = {}
        self._band_changed = False
        self._full_pass = True  # compute_faces and project cover every face this step
        self.ksp: PETSc.KSP | None = None
        # the rigid porous medium (gimp_par/domain/porous.py), None without porous zones
        self.porous: PorousMedium | None = None
        self._porous_nodes = grid.ghost_nodes  # the nodes porous_faces rewrote last

    def _new_ksp(self, A: PETSc.Mat) -> PETSc.KSP:
        """The main KSP (CG + GAMG by default) under the options prefix `pressure_`."""
        ksp = PETSc.KSP().create(comm=A.getComm())
        ksp.setOptionsPrefix(PREFIX)
        ksp.setOperators(A)
        ksp.setInitialGuessNonzero(True)
        with self.options.pushed():
            ksp.setFromOptions()
        return ksp

    def compute_faces(
        self,
        acc: np.ndarray,
        prev: np.ndarray,
        dt: float,
        gravity: tuple[float, float],
        air_mass: float,
        nu: float,
        wall_share: float = 1.0,
    ) -> np.ndarray:
        """Face densities and velocities v^n, v* on the local ghosted region (with a band:
        between builds, only on the faces of its active box). `wall_share`: the share of
        the particles' wall-relative velocity a wall face's v^n carries
        (kernels.poisson.face_velocities)."""
        g = self.grid
        gi0, gj0 = g.origin
        gn = g.ghost_nodes
        nodes = self._active_nodes(gn)
        poisson.face_velocities(
            acc,
            prev,
            gi0,
            gj0,
            g.nxc,
            g.nyc,
            g.h,
            air_mass,
            dt,
            gravity[0],
            gravity[1],
            nu,
            g.boundary,
            self.faces,
            nodes.j0 - gj0,
            nodes.j1 - gj0,
            nodes.i0 - gi0,
            nodes.i1 - gi0,
            wall_share,
        )
        if self.porous is not None:
            porous.porous_faces(acc, prev, self.faces, self.porous.nodes, gi0, gj0, g.nxc,
                                g.nyc, g.h, air_mass, dt, g.boundary, nodes.j0 - gj0,
                                nodes.j1 - gj0, nodes.i0 - gi0, nodes.i1 - gi0,
                                self.porous.inv_d, self.porous.space)
            self._porous_nodes = nodes
        return self.faces

    def band_state(self) -> np.ndarray | None:
        """The owned cells' mass flags (uint8) of the band the next step solves on, which a
        checkpoint stores and a re-split carries over: a restore still pending, else the
        last build's; None without a band or before its first build."""
        if self.band is None:
            return None
        if self._restore_band is not None:
            return self._restore_band
        return self.band.built_mass if self.band.built else None

    def restore_band(self, built_mass: np.ndarray) -> None:
        """Have the next update_band rebuild the band from a checkpoint's mass flags of
        the owned cells (uint8): a restart then solves on the band the stored run had."""
        if self.band is not None:
            self._restore_band = np.asarray(built_mass, np.uint8)

    def _active_nodes(self, nodes: Box) -> Box:
        """The nodes of `nodes` whose faces a step must compute: all of them without a band
        or at a band build; between builds, those of the band's active box (beyond it
        every face is between held cells, and the build's pass left the light phase at
        rest there: v = 0, p = p_h, no mass). Possibly empty."""
        if self.band is None or self._full_pass:
            return nodes
        b = self.band.active_box
        i0, i1 = max(nodes.i0, b.i0), min(nodes.i1, b.i1 + 1)
        j0, j1 = max(nodes.j0, b.j0), min(nodes.j1, b.j1 + 1)
        return Box(i0, max(i0, i1), j0, max(j0, j1))

    def update_band(self, acc: np.ndarray) -> None:
        """Rebuild the pressure band if the mass left its core (or, under GAMG, a fresh
        set-up is due) and flag its held cells in `self.faces` (collective; no-op without a
        band). After `restore_band`, the first call rebuilds the stored band and then tests
        it as the run that stored it did. acc: the summed P2G fields on the grid's ghosted
        node array."""
        if self.band is None:
            return
        restore, self._restore_band = self._restore_band, None
        # the direct solve has no preconditioner history to reset (band.py)
        force = (self.fresh_setup_next and not self.replicated) or (
            not self._block and restore is None)
        if restore is not None and not force:
            self.band.restore(restore)
            self.band.update(acc, force=False)
        elif not self.band.update(acc, force=force):
            return
        ring = self.grid.cell_ghost
        gi0, gj0 = self.grid.origin
        self.faces[ring.j0 - gj0:ring.j1 - gj0, ring.i0 - gi0:ring.i1 - gi0,
                   poisson.FA_HELD] = self.band.held(ring)
        self._band_changed = True
        self._full_pass = True

    def assemble(self, dt: float) -> None:
        """Refresh the operator's values and right-hand side from `self.faces`."""
        raise NotImplementedError

    def solve(self) -> SolveStats:
        """Solve for the cell pressures (Pa) in `self.x`; raises SimulationError on divergence.

        If the KSP fails (CG + GAMG once in 40,000 steps: GAMG's Chebyshev smoother made
        the preconditioner indefinite, reason -8), the step is solved again from the same
        initial guess with CG + block-Jacobi/ICC(0) (prefix `pressure_fallback_`), which is
        always SPD: slower, but it keeps a long run alive. Only if that fails too does the
        run stop. With a band both solve the band's (symmetric) block.
        """
        raise NotImplementedError

    def _run_ksp(self, b: PETSc.Vec, x: PETSc.Vec, guess: PETSc.Vec,
                 rebuilt: bool) -> SolveStats:
        """Solve A x = b with the KSP from x (kept in `guess`), and with the fallback from
        the same guess if it fails."""
        x.copy(guess)
        self.ksp.setOperators(self.A)
        with self.options.pushed():  # GAMG makes its levels, reading their options, here
            self.ksp.solve(b, x)
        stats = SolveStats(self.ksp.getIterationNumber(), self.ksp.getResidualNorm(),
                           int(self.ksp.getConvergedReason()), unknowns=self.A.getSize()[0],
                           rebuilt=rebuilt)
        if stats.reason < 0:
            stats = self._solve_fallback(stats, b, x, guess)
        return stats

    def _solve_fallback(self, first: SolveStats, b: PETSc.Vec, x: PETSc.Vec,
                        guess: PETSc.Vec) -> SolveStats:
        """Solve again with the CG + ICC fallback from the same initial guess."""
        fb = self._fallback()
        guess.copy(x)
        fb.setOperators(self.A)
        with self.options.pushed():
            fb.solve(b, x)
        reason = int(fb.getConvergedReason())
        stats = SolveStats(
            first.iterations + fb.getIterationNumber(), fb.getResidualNorm(), reason, True,
            first.unknowns, first.rebuilt,
        )
        self.fallbacks += 1
        if reason < 0:
            raise SimulationError(
                "ksp_diverged",
                f"pressure KSP did not converge (reason {first.reason}, {first.iterations} "
                f"iterations, residual {first.residual:.3e}; fallback CG+ICC: reason "
                f"{reason}, {fb.getIterationNumber()} iterations, residual {stats.residual:.3e})",
            )
        return stats

    def _fallback(self) -> PETSc.KSP:
        """The robust fallback KSP (created on first use)."""
        if self._fallback_ksp is None:
            ksp = PETSc.KSP().create(comm=self.A.getComm())
            ksp.setOptionsPrefix(PREFIX + "fallback_")
            ksp.setType(PETSc.KSP.Type.CG)
            ksp.getPC().setType(PETSc.PC.Type.BJACOBI)
            rtol, atol, _, _ = self.ksp.getTolerances()
            ksp.setTolerances(rtol=rtol, atol=atol, max_it=20000)
            ksp.setInitialGuessNonzero(True)
            ksp.setOperators(self.A)
            with self.options.pushed():
                ksp.setFromOptions()
                ksp.setUp()
            for sub in ksp.getPC().getBJacobiSubKSP():
                sub.getPC().setType(PETSc.PC.Type.ICC)
            self._fallback_ksp = ksp
        return self._fallback_ksp

    def cell_pressures(self) -> np.ndarray:
        """The cell pressures (Pa) of the grid's owned cells and one cell around them
        (grid.cell_ghost), from the solution."""
        g = self.grid
        g.cda.globalToLocal(self.x, self.x_local, addv=PETSc.InsertMode.INSERT_VALUES)
        return self.x_local.getArray(readonly=True).reshape(g.cell_ghost.shape)

    def project(self, acc: np.ndarray, dt: float) -> None:
        """Projected face velocities and pressures into the owned nodes of `grid.state_local`
        (its ghosts are filled afterwards by grid.fill_state_ghosts)."""
        g = self.grid
        pc = g.cell_ghost
        pres = self.cell_pressures()
        gi0, gj0 = g.origin
        n = self._active_nodes(g.owned_nodes)
        self._full_pass = False
        state = g.local_view(g.state_local, N_STATE_FIELDS)[n.j0 - g.ghost_nodes.j0:,
                                              n.i0 - g.ghost_nodes.i0:]
        poisson.project(
            self.faces,
            acc,
            gi0,
            gj0,
            pres,
            pc.i0,
            pc.j0,
            n.i0,
            n.i1,
            n.j0,
            n.j1,
            g.nxc,
            g.nyc,
            g.h,
            dt,
            g.boundary,
            self.band is not None,
            state,
            *self.light,
        )
        if self.porous is not None:
            porous.pore_velocities(state, self.porous.nodes, gi0, gj0, n.i0, n.i1, n.j0,
                                   n.j1, g.nxc, g.nyc, g.boundary)
            f = self._porous_nodes
            porous.pore_predictor(self.faces, self.porous.nodes, g.nxc, g.nyc, gi0, gj0,
                                  f.j0 - gj0, f.j1 - gj0, f.i0 - gi0, f.i1 - gi0)

    def destroy(self) -> None:
        """Free PETSc objects (collective)."""
        for obj in (self.ksp, self.A, self.b, self.x, self.x_local, self.x_guess,
                    *self._block.values()):
            if obj is not None:
                obj.destroy()
        if self.band is not None:
            self.band.destroy()
        if self._fallback_ksp is not None:
            self._fallback_ksp.destroy()
        if self.nullspace is not None:
            self.nullspace.destroy()


class WholeTankSolver(PressureSolver):
    """Every cell is an unknown, the rows where the solve's DMDA puts them (the grid's
    split): one matrix, pattern set once, values refreshed each step; CG + GAMG by
    default, its preconditioner set up afresh every 50 steps (fresh_setup_next)."""

    def __init__(self, grid: Grid, rho0: float, light: tuple[float, float, float, float]
                 | None = None, options: PressureOptions | None = None,
                 cda: PETSc.DMDA | None = None, solver: str = DEFAULT) -> None:
        super().__init__(grid, rho0, 0, light, options, cda, solver)
        # the owned cells in row-major order (j outer): the rows
        jj, ii = np.meshgrid(np.arange(self.owned_cells.j0, self.owned_cells.j1),
                             np.arange(self.owned_cells.i0, self.owned_cells.i1),
                             indexing="ij")
        self._cells = (ii.ravel().astype(np.int64), jj.ravel().astype(np.int64))
        self.A = self.cda.createMat()
        rows, cols = self._coo_pattern()
        self.A.setPreallocationCOO(rows, cols)
        self.values = np.zeros(cols.size)
        if is_closed(grid.boundary, grid.nxc, grid.nyc):
            self.nullspace = PETSc.NullSpace().create(constant=True,
                                                      comm=self.A.getComm())
            self.A.setNullSpace(self.nullspace)
        self.ksp = self._new_ksp(self.A)

    def _coo_pattern(self) -> tuple[np.ndarray, np.ndarray]:
        """Global row and column indices (S, W, C, E, N order) of the owned rows' entries.

        Set once with MatSetPreallocationCOO; each step only the values are refreshed.
        """
        g = self.grid
        c = self.owned_cells
        gc = self.cell_ghost
        gnx = gc.i1 - gc.i0
        lgmap = self.cda.getLGMap()
        jj, ii = np.meshgrid(np.arange(c.j0, c.j1), np.arange(c.i0, c.i1), indexing="ij")
        ii, jj = ii.ravel(), jj.ravel()
        # per owned cell (row-major), its existing neighbours in S, W, C, E, N order
        offsets = ((0, -1), (-1, 0), (0, 0), (1, 0), (0, 1))
        ci = np.stack([ii + di for di, _ in offsets], axis=1)
        cj = np.stack([jj + dj for _, dj in offsets], axis=1)
        exists = (ci >= 0) & (ci < g.nxc) & (cj >= 0) & (cj < g.nyc)
        rows = np.broadcast_to(((jj - gc.j0) * gnx + (ii - gc.i0))[:, None], ci.shape)[exists]
        cols = ((cj - gc.j0) * gnx + (ci - gc.i0))[exists]
        grow = lgmap.apply(np.asarray(rows, dtype=PETSc.IntType))
        gcol = lgmap.apply(np.asarray(cols, dtype=PETSc.IntType))
        return np.asarray(grow, dtype=PETSc.IntType), np.asarray(gcol, dtype=PETSc.IntType)

    def assembly_faces(self) -> tuple[np.ndarray, int, int]:
        """The face fields the rows read and the global index of their [0, 0] node."""
        return (self.faces, *self.grid.origin)

    def assemble(self, dt: float) -> None:
        """Refresh the matrix values and right-hand side from `self.faces`."""
        g = self.grid
        faces, gi0, gj0 = self.assembly_faces()
        poisson.assemble(faces, gi0, gj0, *self._cells, g.nxc, g.nyc, g.h, dt, self.rho0,
                         g.boundary, False, *self.light, self.values,
                         self.b.getArray())
        self.A.setValuesCOO(self.values, addv=PETSc.InsertMode.INSERT_VALUES)
        if self.nullspace is not None:
            self.nullspace.remove(self.b)

    def solve(self) -> SolveStats:
        b, x, guess = self.b, self.x, self.x_guess
        if self.fresh_setup_next:
            # GAMG reuses parts of its earlier set-ups (3.4x cheaper than a fresh one,
            # and the iterations depend on that history): a periodic fresh set-up makes
            # the run independent of where it was started, so a restart continues bit
            # for bit (with a band, the band is rebuilt instead, with a fresh KSP)
            self.ksp.destroy()
            self.ksp = self._new_ksp(self.A)
        self.fresh_setup_next = False
        return self._run_ksp(b, x, guess, False)

    solve.__doc__ = PressureSolver.solve.__doc__


class EvenSplitSolver(WholeTankSolver):
    """The whole tank on the solve's own even split of the cells, when the grid's split
    is particle-weighted (parallel.load_balance = "particles") and differs from it: each
    step the assembly's faces move from the grid's ranks to the solve's, and the
    pressures back (balance.BoxMove)."""

    def __init__(self, grid: Grid, rho0: float, cda: PETSc.DMDA,
                 light: tuple[float, float, float, float] | None = None,
                 options: PressureOptions | None = None, solver: str = DEFAULT) -> None:
        super().__init__(grid, rho0, light, options, cda, solver)
        self._own_cda = cda
        size = grid.comm.Get_size()
        lx, ly = (np.concatenate([[0], np.cumsum(r)]) for r in cda.getOwnershipRanges())
        px = len(lx) - 1
        self.rank_cells = [Box(int(lx[r % px]), int(lx[r % px + 1]), int(ly[r // px]),
                               int(ly[r // px + 1])) for r in range(size)]
        # faces of the owned cells and their east/north neighbours (nodes i1, j1), in
        # the box of the cells and one ring around them
        node_boxes = [grid.rank_node_box(r) for r in range(size)]
        face_boxes = [Box(max(b.i0 - 1, 0), b.i1 + 1, max(b.j0 - 1, 0), b.j1 + 1)
                      for b in self.rank_cells]
        # the projection reads the pressure one cell around the grid's owned nodes
        pres_boxes = [
            Box(max(b.i0 - 1, 0), min(b.i1 + 1, grid.nxc), max(b.j0 - 1, 0),
                min(b.j1 + 1, grid.nyc))
            for b in (grid.rank_cell_box(r) for r in range(size))
        ]
        if pres_boxes[grid.comm.Get_rank()] != grid.cell_ghost:
            raise AssertionError("the grid's cell ghost box is not its cells + 1")
        fb = face_boxes[grid.comm.Get_rank()]
        self._face_origin = (fb.i0, fb.j0)
        self._solve_faces = np.ones((*fb.shape, poisson.N_FACE_FIELDS))
        self._face_move = balance.BoxMove(grid.comm, node_boxes, face_boxes,
                                          (len(ASSEMBLY_FIELDS),))
        self._pres_move = balance.BoxMove(grid.comm, self.rank_cells, pres_boxes)
        self._pres = np.empty(self._pres_move.shape)

    def assembly_faces(self) -> tuple[np.ndarray, int, int]:
        """The faces the solve's rows read, from the ranks owning them in the grid."""
        g = self.grid
        faces = self._face_move.run(self.faces[g.own_slice], self._solve_faces, ASSEMBLY_FIELDS)
        return (faces, *self._face_origin)

    def cell_pressures(self) -> np.ndarray:
        own = self.x.getArray(readonly=True).reshape(self.owned_cells.shape)
        return self._pres_move.run(own, self._pres)

    def destroy(self) -> None:
        super().destroy()
        self._own_cda.destroy()


def even_split_cda(grid: Grid) -> PETSc.DMDA | None:
    """PETSc's even split of the grid's cells on the grid's process grid, if it differs
    from the grid's split (collective), else None."""
    even = PETSc.DMDA().create(
        dim=2, dof=1, sizes=(grid.nxc, grid.nyc), proc_sizes=grid.proc_sizes,
        stencil_type=PETSc.DMDA.StencilType.STAR, stencil_width=1,
        comm=grid.cda.getComm())
    ranges = tuple([int(n) for n in r] for r in even.getOwnershipRanges())
    if ranges != grid.ownership:
        return even
    even.destroy()
    return None


class BandSolver(PressureSolver):
    """The band's block (method.pressure_band): the cells near mass are the unknowns, the
    others held at the light phase's hydrostatic pressure; the block is assembled where
    the grid's cells are (its rows stay on the rank that assembles them) and rebuilt,
    with a fresh KSP, when the band is."""

    blocked = True

    def __init__(self, grid: Grid, rho0: float, band: int,
                 light: tuple[float, float, float, float] | None = None,
                 options: PressureOptions | None = None, solver: str = DEFAULT) -> None:
        super().__init__(grid, rho0, band, light, options, None, solver)
        self._band_rows = np.zeros(0, np.int64)  # owned row-major cell index per block row
        self._band_cells = (np.zeros(0, np.int64), np.zeros(0, np.int64))  # their (i, j)
        self._rebuilt = False  # the block was built since the last solve
        self._row_start = 0

    def assemble(self, dt: float) -> None:
        """Refresh the block's values and right-hand side from `self.faces`, rebuilding
        the block first if the band was."""
        g = self.grid
        gi0, gj0 = g.origin
        if self._band_changed or not self._block:
            self._build_block()
        values, rhs = self.values, self.block_rhs()
        wrong = poisson.assemble(
            self.faces, gi0, gj0, *self._band_cells, g.nxc, g.nyc, g.h, dt, self.rho0,
            g.boundary, True, *self.light, values, rhs)
        if wrong:
            raise AssertionError(f"{wrong} cells of the band's block are flagged held")
        self.A.setValuesCOO(self.block_values(values, rhs),
                            addv=PETSc.InsertMode.INSERT_VALUES)

    def block_rhs(self) -> np.ndarray:
        """Where assemble writes this rank's rows' right-hand side."""
        return self._block["b"].getArray()

    def block_values(self, values: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """The values the block's matrix takes (this rank's own)."""
        return values

    def solve(self) -> SolveStats:
        blk = self._block
        b, x, guess = blk["b"], blk["x"], blk["guess"]
        rebuilt, self._rebuilt = self._rebuilt, False
        if self.A.getSize()[0] == 0:  # no mass anywhere: every cell is held
            return SolveStats(0, 0.0, int(PETSc.KSP.ConvergedReason.CONVERGED_ATOL),
                              rebuilt=rebuilt)
        if rebuilt:
            self.prepare_ksp()
        self.fresh_setup_next = False
        stats = self._run_ksp(b, x, guess, rebuilt)
        self.x.getArray()[self._band_rows] = self.own_rows(x)
        return stats

    solve.__doc__ = PressureSolver.solve.__doc__

    def prepare_ksp(self) -> None:
        """After a build, before the first solve on the new block (the block's KSP is
        made with it)."""

    def own_rows(self, x: PETSc.Vec) -> np.ndarray:
        """This rank's rows of the block's solution."""
        return x.getArray(readonly=True)

    def block_matrix(self, coo_rows: np.ndarray, coo_cols: np.ndarray, n: int,
                     total: int) -> PETSc.Mat:
        """The block's matrix with its COO pattern: this rank's n rows of `total`."""
        A = PETSc.Mat().createAIJ(size=((n, total), (n, total)), comm=self.cda.getComm())
        A.setPreallocationCOO(coo_rows.astype(PETSc.IntType), coo_cols.astype(PETSc.IntType))
        return A

    def set_initial_guess(self, xs: PETSc.Vec, last: np.ndarray) -> None:
        """The iterative solve starts from the last pressure of the block's rows."""
        xs.getArray()[:] = last

    def block_ksp(self, A: PETSc.Mat) -> PETSc.KSP | None:
        """The block's KSP, made with it."""
        return self._new_ksp(A)

    def _build_block(self) -> None:
        """The band's block (collective): the solved cells of this rank (those not flagged
        FA_HELD in `self.faces`) are its rows, numbered rank by rank in row-major order;
        its COO pattern (S, W, C, E, N over the solved neighbours, as
        kernels/poisson.assemble writes them), vectors and a fresh KSP. The held
        cells' pressures are set here: p_h does not change with time."""
        for obj in self._block.values():
            obj.destroy()
        if self.ksp is not None:
            self.ksp.destroy()
        if self._fallback_ksp is not None:
            # it was set up for the old block, whose size the new one need not have
            self._fallback_ksp.destroy()
            self._fallback_ksp = None
        g, c, ring = self.grid, self.owned_cells, self.cell_ghost
        comm = g.comm
        gi0, gj0 = g.origin
        held_ring = self.faces[ring.j0 - gj0:ring.j1 - gj0, ring.i0 - gi0:ring.i1 - gi0,
                               poisson.FA_HELD] > 0.5
        held = held_ring[c.j0 - ring.j0:c.j1 - ring.j0, c.i0 - ring.i0:c.i1 - ring.i0].ravel()
        rows = np.flatnonzero(~held)
        n = int(rows.size)
        start = comm.exscan(n) if comm.Get_size() > 1 else 0
        start = int(start or 0)
        total = int(comm.allreduce(n))
        # the block's number of every cell one cell around the owned ones (-1: held)
        number = self.cda.createGlobalVec()
        numbers = np.full(held.size, -1.0)
        numbers[rows] = start + np.arange(n)
        number.setArray(numbers)
        number_local = self.cda.createLocalVec()
        self.cda.globalToLocal(number, number_local, addv=PETSc.InsertMode.INSERT_VALUES)
        num = number_local.getArray(readonly=True).reshape(ring.shape).round().astype(np.int64)
        number.destroy()
        number_local.destroy()
        jj, ii = np.divmod(rows, c.i1 - c.i0)
        ii, jj = ii + c.i0, jj + c.j0
        offsets = ((0, -1), (-1, 0), (0, 0), (1, 0), (0, 1))  # S, W, C, E, N
        ci = np.stack([ii + di for di, _ in offsets], axis=1)
        cj = np.stack([jj + dj for _, dj in offsets], axis=1)
        inside = (ci >= 0) & (ci < g.nxc) & (cj >= 0) & (cj < g.nyc)
        li = np.clip(ci - ring.i0, 0, ring.i1 - ring.i0 - 1)
        lj = np.clip(cj - ring.j0, 0, ring.j1 - ring.j0 - 1)
        col = np.where(inside, num[lj, li], -1)
        if np.any(inside & ((col >= 0) == held_ring[lj, li])):
            raise AssertionError("the band's numbering and its held flags disagree")
        keep = col >= 0
        coo_rows = np.broadcast_to((start + np.arange(n))[:, None], col.shape)[keep]
        coo_cols = col[keep]
        nv = int(coo_cols.size)
        self.values = np.zeros(nv)
        A = self.block_matrix(coo_rows, coo_cols, n, total)
        self._row_start = start
        xs, bs = A.createVecs()
        x_own = self.x.getArray()
        if n < held.size:
            eps_rho, ref, gx, gy = self.light
            hj, hi = np.divmod(np.flatnonzero(held), c.i1 - c.i0)
            x_own[held] = eps_rho * (ref + gx * (hi + c.i0 + 0.5) * g.h
                                     + gy * (hj + c.j0 + 0.5) * g.h)
        self.set_initial_guess(xs, x_own[rows])
        self._block = {"A": A, "x": xs, "b": bs, "guess": xs.duplicate()}
        self.A = A
        self._band_rows = rows
        self._band_cells = (np.ascontiguousarray(ii, np.int64), np.ascontiguousarray(jj, np.int64))
        self.ksp = self.block_ksp(A)
        self._band_changed = False
        self._rebuilt = True


class DirectSolver(BandSolver):
    """`pressure.solver = "direct"`: the block (the band's, or with no band every cell)
    replicated on every rank, which factors all of it itself (as PCREDUNDANT would) by
    Cholesky, from one all-gather of the ranks' values and one of their right-hand sides
    per step; its rows renumbered into the fill-reducing order (nd or qmd) whose factor
    has the fewest nonzeros, counted from the pattern; refused where the factor would
    not fit (SimulationError "direct_solve_too_big")."""

    replicated = True

    def __init__(self, grid: Grid, rho0: float, band: int = 0,
                 light: tuple[float, float, float, float] | None = None,
                 options: PressureOptions | None = None, solver: str = DEFAULT) -> None:
        super().__init__(grid, rho0, band, light, options, solver)
        # what each rank may hold, for the check at each build (collective)
        self._rank_bytes = rank_memory_bytes(grid.comm)

    def block_rhs(self) -> np.ndarray:
        return self._rhs

    def block_values(self, values: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """The ranks' values in rank order are the replicated pattern's; the right-hand
        sides go to the rows of the elimination order."""
        comm = self.grid.comm
        comm.Allgatherv(values, [self._all_values, self._value_counts, MPI.DOUBLE])
        comm.Allgatherv(rhs, [self._all_rhs, self._rhs_counts, MPI.DOUBLE])
        np.take(self._all_rhs, self._eliminated, out=self._block["b"].getArray())
        return self._all_values

    def prepare_ksp(self) -> None:
        self.ksp = self._direct_ksp()

    def own_rows(self, x: PETSc.Vec) -> np.ndarray:
        """This rank's rows, from where the elimination order put them."""
        mine = x.getArray(readonly=True)
        return mine[self._position[self._row_start:self._row_start + self._band_rows.size]]

    def block_matrix(self, coo_rows: np.ndarray, coo_cols: np.ndarray, n: int,
                     total: int) -> PETSc.Mat:
        return self._replicated_block(self.grid.comm, coo_rows, coo_cols, n)

    def set_initial_guess(self, xs: PETSc.Vec, last: np.ndarray) -> None:
        """The direct solve starts from zero."""

    def block_ksp(self, A: PETSc.Mat) -> PETSc.KSP | None:
        """None: the direct KSP comes at the first solve (prepare_ksp)."""
        return None

    def _direct_ksp(self) -> PETSc.KSP:
        """A fresh direct KSP for the replicated block. Its rows are already in the
        elimination order that _replicated_block chose, so it factors them as they come
        (ordering "natural"), unless the options name another preconditioner or an
        ordering: then the block is in its own order and the options rule."""
        ksp = self._new_ksp(self.A)
        if not self._options_name_the_factor():
            ksp.getPC().setFactorOrdering("natural")
        return ksp

    def _options_name_the_factor(self) -> bool:
        """Whether the options name a preconditioner other than a factorisation, or a
        factorisation's ordering: then the direct solve leaves the block in its order."""
        with self.options.pushed():
            pc_type = PETSc.Options().getString(PREFIX + "pc_type", PETSc.PC.Type.CHOLESKY)
        return (pc_type not in (PETSc.PC.Type.CHOLESKY, PETSc.PC.Type.LU)
                or ORDERING_OPTION in self.options.user())

    def _elimination_order(self, pattern: PETSc.Mat) -> np.ndarray:
        """The rows of the block (`pattern`: its nonzeros, on this rank) in the order a direct
        solver eliminates them: of the fill-reducing orderings ORDERINGS, the one whose
        Cholesky factor has the fewest nonzeros (the first on a tie; it depends on the
        pattern only, so the choice is deterministic). Nested dissection wins on a
        compact block, quotient minimum degree on a thin spread one, whose factorisation
        it makes about 15% cheaper (docs/performance.md). The fill is
        counted from the pattern (kernels/fill.py): no trial factorisation. With an
        ordering or another preconditioner named in the options: the block's own order."""
        n = pattern.getSize()[0]
        named = self._options_name_the_factor()
        if named or n == 0:
            if named:
                self.orderings["from the options"] = self.orderings.get("from the options",
                                                                        0) + 1
            return np.arange(n, dtype=np.int64)
        indptr, indices, _ = pattern.getValuesCSR()
        indptr = np.asarray(indptr, np.int64)
        indices = np.asarray(indices, np.int64)
        best: tuple[int, np.ndarray, str] | None = None
        for ordering in ORDERINGS:
            rperm, cperm = pattern.getOrdering(ordering)
            perm = rperm.getIndices().astype(np.int64)
            rperm.destroy()
            cperm.destroy()
            nonzeros = kfill.cholesky_fill(indptr, indices, perm)
            if best is None or nonzeros < best[0]:
                best = (nonzeros, perm, ordering)
        assert best is not None
        # the same pattern on every rank: the same verdict, so all stop together
        why = direct_solve_too_big(n, self._rank_bytes, best[0])
        if why is not None:
            raise SimulationError("direct_solve_too_big", why)
        self.orderings[best[2]] = self.orderings.get(best[2], 0) + 1
        return best[1]

    def _replicated_block(self, comm: MPI.Comm, coo_rows: np.ndarray, coo_cols: np.ndarray,
                          n: int) -> PETSc.Mat:
        """The whole block on this rank alone (PETSC_COMM_SELF), its rows and columns
        renumbered into the elimination order, and the plan of the per-step all-gathers:
        of the ranks' values (in rank order they are the COO entries of the block) and of
        their right-hand sides (collective)."""
        nv = int(coo_cols.size)
        parts = comm.allgather((np.asarray(coo_rows, np.int64), np.asarray(coo_cols, np.int64), n))
        all_rows = np.concatenate([r for r, _, _ in parts])
        all_cols = np.concatenate([c for _, c, _ in parts])
        sizes = np.array([[c.size, k] for _, c, k in parts], np.int64)  # (nv_r, n_r)
        self._value_counts = (sizes[:, 0].tolist(),
                              np.concatenate([[0], np.cumsum(sizes[:-1, 0])]).tolist())
        self._rhs_counts = (sizes[:, 1].tolist(),
                            np.concatenate([[0], np.cumsum(sizes[:-1, 1])]).tolist())
        self._rhs = np.zeros(n)
        self._all_values = np.zeros(all_cols.size)
        total = int(sizes[:, 1].sum())
        self._all_rhs = np.zeros(total)
        assert nv == int(sizes[comm.Get_rank(), 0])
        # the block in the ranks' numbering: only its pattern, for the orderings
        pattern = PETSc.Mat().createAIJ(size=(total, total), comm=PETSc.COMM_SELF)
        pattern.setPreallocationCOO(all_rows.astype(PETSc.IntType),
                                    all_cols.astype(PETSc.IntType))
        pattern.setValuesCOO(np.ones(all_cols.size))  # assembled: the orderings read it
        eliminated = self._elimination_order(pattern)
        pattern.destroy()
        position = np.empty(total, np.int64)  # the ranks' row k is row position[k]
        position[eliminated] = np.arange(total, dtype=np.int64)
        self._eliminated, self._position = eliminated, position
        A = PETSc.Mat().createAIJ(size=(total, total), comm=PETSc.COMM_SELF)
        A.setPreallocationCOO(position[all_rows].astype(PETSc.IntType),
                              position[all_cols].astype(PETSc.IntType))
        return A


def make_pressure_solver(grid: Grid, rho0: float, even_split: bool = True, band: int = 0,
                         light: tuple[float, float, float, float] | None = None,
                         solver: str = DEFAULT, options: PressureOptions | None = None
                         ) -> PressureSolver:
    """The solve path of `solver` (a key of pressure_solvers.SOLVERS) and `band`: the
    direct solver's replicated block; else with a band the band's block; else the whole
    tank, on the solve's own even split if `even_split` and the grid's split differs from
    it (collective)."""
    if solver_kind(solver).replicated:
        return DirectSolver(grid, rho0, band, light, options, solver)
    if band:
        return BandSolver(grid, rho0, band, light, options, solver)
    if even_split and grid.comm.Get_size() > 1:
        even = even_split_cda(grid)
        if even is not None:
            return EvenSplitSolver(grid, rho0, even, light, options, solver)
    return WholeTankSolver(grid, rho0, light, options, None, solver)
