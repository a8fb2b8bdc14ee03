"""The pressure projection: the variational Poisson system on the cell DMDA, KSP + GAMG.

The matrix pattern (5-point, only neighbours that exist) is built once; each step
refreshes its values and the right-hand side from the face densities and intermediate
velocities (kernels/poisson.py), solves with CG + GAMG (or, `pressure.solver =
"direct"`, a redundant sparse Cholesky factorisation) under the options prefix
`pressure_`, and projects the face velocities. The previous pressure is CG's initial
guess. Case-file PETSc options go under the prefix; the command line wins over them.

The solve has its own split of the cells, PETSc's even one, whatever split the
particles use (gimp_par/balance.py): the phases are bulk-synchronous, so the solve must
be balanced by cells while the particle phases are balanced by particles. When the two
splits differ, each step moves the faces the assembly needs (one cell beyond the owned
ones) to the solve's split and the pressures the projection needs back (balance.BoxMove,
planned once).

With a pressure band (`method.pressure_band = d > 0`, gimp_par/band.py) the cells far
from the mass are held at the light phase's hydrostatic pressure: their rows are the
identity and the solved rows next to them carry the held pressure on their right-hand
side, so the matrix stays symmetric and splits into the band's block and the identity.
The KSP then solves only the band's block, a sub-matrix (MatCreateSubMatrix) whose rows
are re-dealt evenly over the ranks; it is rebuilt (with a fresh preconditioner) only
when the band is, and between builds only its values are refreshed, so GAMG reuses its
set-up as it does for the whole matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from petsc4py import PETSc

from gimp_par import balance
from gimp_par.band import PressureBand
from gimp_par.boundary import is_closed
from gimp_par.case import PETSC_PREFIX, PRESSURE_SOLVERS
from gimp_par.errors import SimulationError
from gimp_par.grid import Box, Grid
from gimp_par.kernels import poisson

# the face fields the assembly reads (moved to the solve's split when it differs)
ASSEMBLY_FIELDS = (poisson.FA_RHO_U, poisson.FA_USTAR, poisson.FA_RHO_V, poisson.FA_VSTAR)
BANDED_ASSEMBLY_FIELDS = (*ASSEMBLY_FIELDS, poisson.FA_HELD)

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
    rebuilt: bool = False  # the band (and its sub-matrix and preconditioner) was rebuilt


_pushed: set[str] = set()


def push_options(case_options: tuple[tuple[str, str], ...], solver: str = "gamg") -> None:
    """Put the option set of `solver` (a key of PRESSURE_SOLVERS) and the case's options
    under the `pressure_` prefix.

    Options given on the command line win over the case file, which wins over the
    solver's set. Options this function pushed for an earlier case are replaced.
    """
    opts = PETSc.Options()
    for name in _pushed:
        opts.delValue(name)
    from_cli = {n for n in opts.getAll() if n.startswith(PREFIX)}
    _pushed.clear()
    merged = dict(PRESSURE_SOLVERS[solver])
    merged.update(dict(case_options))
    for key, value in merged.items():
        name = PREFIX + key
        if name not in from_cli:
            opts.setValue(name, value)
            _pushed.add(name)


class PressureSolver:
    """Assembles and solves `sum_f k_f (p_c - p_nb) = rhs` on the owned cells of `grid`.

    band: `method.pressure_band` in cells (0 = every cell is an unknown); light: the light
    phase's hydrostatic pressure `eps_rho (ref + gx x + gy y)` as (eps_rho kg/m^3, ref
    m^2/s^2, gx, gy m/s^2), required with a band.
    """

    def __init__(self, grid: Grid, rho0: float, even_split: bool = True, band: int = 0,
                 light: tuple[float, float, float, float] | None = None) -> None:
        self.grid = grid
        self.rho0 = rho0
        if band and light is None:
            raise ValueError("a pressure band needs the light phase's pressure (an open tank)")
        self.band = PressureBand(grid, band) if band else None
        self.light = light if light is not None else (0.0, 0.0, 0.0, 0.0)
        self._assembly_fields = BANDED_ASSEMBLY_FIELDS if band else ASSEMBLY_FIELDS
        self._own_cda = None
        if even_split and grid.comm.Get_size() > 1:
            even = PETSc.DMDA().create(
                dim=2, dof=1, sizes=(grid.nxc, grid.nyc), proc_sizes=grid.proc_sizes,
                stencil_type=PETSc.DMDA.StencilType.STAR, stencil_width=1,
                comm=grid.cda.getComm())
            ranges = tuple([int(n) for n in r] for r in even.getOwnershipRanges())
            if ranges != grid.ownership:
                self._own_cda = even
            else:
                even.destroy()
        cda = self._own_cda if self._own_cda is not None else grid.cda
        self.cda = cda
        (i0, i1), (j0, j1) = cda.getRanges()
        self.owned_cells = Box(i0, i1, j0, j1)
        (i0, i1), (j0, j1) = cda.getGhostRanges()
        self.cell_ghost = Box(i0, i1, j0, j1)
        self.decoupled = self._own_cda is not None
        if self.decoupled:
            size = grid.comm.Get_size()
            lx, ly = (np.concatenate([[0], np.cumsum(r)]) for r in cda.getOwnershipRanges())
            px = len(lx) - 1
            self.rank_cells = [Box(int(lx[r % px]), int(lx[r % px + 1]), int(ly[r // px]),
                                   int(ly[r // px + 1])) for r in range(size)]
            # faces of the owned cells and their east/north neighbours (nodes i1, j1), and
            # the ring of cells around them (whether a neighbour is held: FA_HELD)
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
            self._solve_faces[..., poisson.FA_HELD] = 0.0
            self._face_move = balance.BoxMove(grid.comm, node_boxes, face_boxes,
                                              (len(self._assembly_fields),))
            self._pres_move = balance.BoxMove(grid.comm, self.rank_cells, pres_boxes)
            self._pres = np.empty(self._pres_move.shape)
        else:
            self.rank_cells = [grid.rank_cell_box(r) for r in range(grid.comm.Get_size())]
        self.A = cda.createMat()
        self.b = cda.createGlobalVec()
        self.x = cda.createGlobalVec()
        self.x_local = cda.createLocalVec()
        self.x.zeroEntries()
        self.x_guess = self.x.duplicate()
        self._fallback_ksp: PETSc.KSP | None = None
        self.fallbacks = 0
        self.fresh_setup_next = False  # rebuild the preconditioner from scratch next solve
        rows, cols = self._coo_pattern()
        self.A.setPreallocationCOO(rows, cols)
        self.values = np.zeros(cols.size)
        closed = is_closed(grid.bkind, grid.nxc, grid.nyc)
        self.nullspace = None
        if closed:
            self.nullspace = PETSc.NullSpace().create(constant=True, comm=self.A.getComm())
            self.A.setNullSpace(self.nullspace)
        self.faces = np.zeros((*grid.ghost_nodes.shape, poisson.N_FACE_FIELDS))
        # the band's block: its rows, sub-matrix, vectors and the scatter from the whole
        # vectors (built by _build_block), and the owned rows that are held
        self._block: dict[str, PETSc.Object] = {}
        self._held_rows = np.zeros(0, np.int64)
        self._assembled_faces: tuple[np.ndarray, int, int] | None = None
        self._band_changed = False
        self.ksp = self._new_ksp(self.A) if self.band is None else None

    def _new_ksp(self, A: PETSc.Mat) -> PETSc.KSP:
        """The main KSP (CG + GAMG by default) under the options prefix `pressure_`."""
        ksp = PETSc.KSP().create(comm=A.getComm())
        ksp.setOptionsPrefix(PREFIX)
        ksp.setOperators(A)
        ksp.setInitialGuessNonzero(True)
        ksp.setFromOptions()
        return ksp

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

    def compute_faces(
        self,
        acc: np.ndarray,
        prev: np.ndarray,
        dt: float,
        gravity: tuple[float, float],
        air_mass: float,
        nu: float,
        noslip: np.ndarray,
    ) -> np.ndarray:
        """Face densities and velocities v^n, v* on the whole local ghosted region."""
        g = self.grid
        gi0, gj0 = g.origin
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
            g.bkind,
            g.bvel,
            noslip,
            g.obstacles,
            self.faces,
        )
        return self.faces

    def update_band(self, acc: np.ndarray) -> None:
        """Rebuild the pressure band if the mass left its core (or a fresh set-up is due)
        and flag its held cells in `self.faces` (collective; no-op without a band).
        acc: the summed P2G fields on the grid's ghosted node array."""
        if self.band is None:
            return
        if not self.band.update(acc, force=self.fresh_setup_next or not self._block):
            return
        ring = self.grid.cell_ghost
        gi0, gj0 = self.grid.origin
        self.faces[ring.j0 - gj0:ring.j1 - gj0, ring.i0 - gi0:ring.i1 - gi0,
                   poisson.FA_HELD] = self.band.held(ring)
        self._band_changed = True

    def assemble(self, dt: float) -> None:
        """Refresh matrix values and right-hand side from `self.faces`."""
        g = self.grid
        gi0, gj0 = g.origin
        c = self.owned_cells
        faces = self.faces
        if self.decoupled:
            # the faces the solve's rows read, from the ranks owning them in the grid
            faces = self._face_move.run(self.faces[g.own_slice], self._solve_faces,
                                        self._assembly_fields)
            gi0, gj0 = self._face_origin
        rhs = self.b.getArray()
        poisson.assemble(
            faces,
            gi0,
            gj0,
            c.i0,
            c.i1,
            c.j0,
            c.j1,
            g.nxc,
            g.nyc,
            g.h,
            dt,
            self.rho0,
            g.bkind,
            g.obstacles,
            self.band is not None,
            *self.light,
            self.values,
            rhs,
        )
        self._assembled_faces = (faces, gi0, gj0)
        self.A.setValuesCOO(self.values, addv=PETSc.InsertMode.INSERT_VALUES)
        if self.nullspace is not None:
            self.nullspace.remove(self.b)

    def solve(self) -> SolveStats:
        """Solve for the cell pressures (Pa) in `self.x`; raises SimulationError on divergence.

        If the KSP fails (CG + GAMG once in 40,000 steps: GAMG's Chebyshev smoother made
        the preconditioner indefinite, reason -8), the step is solved again from the same
        initial guess with CG + block-Jacobi/ICC(0) (prefix `pressure_fallback_`), which is
        always SPD: slower, but it keeps a long run alive. Only if that fails too does the
        run stop. With a band the fallback solves the whole (symmetric) matrix.
        """
        self.x.copy(self.x_guess)
        rebuilt = False
        if self.band is not None:
            rebuilt = self._band_changed
            stats = self._solve_band()
        else:
            if self.fresh_setup_next:
                # GAMG reuses parts of its earlier set-ups (3.4x cheaper than a fresh one,
                # and the iterations depend on that history): a periodic fresh set-up makes
                # the run independent of where it was started, so a restart continues bit
                # for bit
                self.ksp.destroy()
                self.ksp = self._new_ksp(self.A)
            self.ksp.setOperators(self.A)
            self.ksp.solve(self.b, self.x)
            stats = SolveStats(self.ksp.getIterationNumber(), self.ksp.getResidualNorm(),
                               int(self.ksp.getConvergedReason()),
                               unknowns=self.grid.nxc * self.grid.nyc)
        self.fresh_setup_next = False
        stats.rebuilt = rebuilt
        if stats.reason >= 0:
            return stats
        first = stats
        fb = self._fallback()
        self.x_guess.copy(self.x)
        fb.setOperators(self.A)
        fb.solve(self.b, self.x)
        reason = int(fb.getConvergedReason())
        stats = SolveStats(
            first.iterations + fb.getIterationNumber(), fb.getResidualNorm(), reason, True,
            first.unknowns, rebuilt,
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

    def _build_block(self) -> None:
        """The band's rows (re-dealt evenly over the ranks), their sub-matrix, vectors,
        scatter and a fresh KSP (collective). The held rows are those flagged in the
        faces the last assembly read."""
        for obj in self._block.values():
            obj.destroy()
        if self.ksp is not None:
            self.ksp.destroy()
        faces, gi0, gj0 = self._assembled_faces
        c = self.owned_cells
        held = faces[c.j0 - gj0:c.j1 - gj0, c.i0 - gi0:c.i1 - gi0, poisson.FA_HELD] > 0.5
        held = held.ravel()  # row-major (j outer), the order of the owned rows
        self._held_rows = np.flatnonzero(held)
        rstart, _ = self.A.getOwnershipRange()
        mine = (rstart + np.flatnonzero(~held)).astype(PETSc.IntType)
        rows = balance.even_deal(self.grid.comm, mine)
        comm = self.A.getComm()
        is_ = PETSc.IS().createGeneral(rows, comm=comm)
        sub = self.A.createSubMatrix(is_, is_)
        xs, bs = sub.createVecs()
        self._block = {"is": is_, "A": sub, "x": xs, "b": bs,
                       "scatter": PETSc.Scatter().create(self.x, is_, xs, None)}
        self.ksp = self._new_ksp(sub)
        self._band_changed = False

    def _solve_band(self) -> SolveStats:
        """Solve the band's block; the held rows take their right-hand side (p_h)."""
        if self._band_changed or not self._block:
            self._build_block()
        else:
            blk = self._block
            self.A.createSubMatrix(blk["is"], blk["is"], submat=blk["A"])
        blk = self._block
        if self._held_rows.size:
            x, b = self.x.getArray(), self.b.getArray(readonly=True)
            x[self._held_rows] = b[self._held_rows]  # identity rows: p = p_h
        if blk["A"].getSize()[0] == 0:  # no mass anywhere: every cell is held
            return SolveStats(0, 0.0, int(PETSc.KSP.ConvergedReason.CONVERGED_ATOL), unknowns=0)
        sc = blk["scatter"]
        sc.scatter(self.b, blk["b"], addv=PETSc.InsertMode.INSERT_VALUES)
        sc.scatter(self.x, blk["x"], addv=PETSc.InsertMode.INSERT_VALUES)
        self.ksp.setOperators(blk["A"])
        self.ksp.solve(blk["b"], blk["x"])
        sc.scatter(blk["x"], self.x, addv=PETSc.InsertMode.INSERT_VALUES,
                   mode=PETSc.ScatterMode.REVERSE)
        return SolveStats(self.ksp.getIterationNumber(), self.ksp.getResidualNorm(),
                          int(self.ksp.getConvergedReason()), unknowns=blk["A"].getSize()[0])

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
            ksp.setFromOptions()
            ksp.setUp()
            for sub in ksp.getPC().getBJacobiSubKSP():
                sub.getPC().setType(PETSc.PC.Type.ICC)
            self._fallback_ksp = ksp
        return self._fallback_ksp

    def project(self, acc: np.ndarray, dt: float) -> None:
        """Projected face velocities and pressures into the owned part of `grid.state_global`."""
        g = self.grid
        pc = g.cell_ghost
        if self.decoupled:
            own = self.x.getArray(readonly=True).reshape(self.owned_cells.shape)
            pres = self._pres_move.run(own, self._pres)
        else:
            g.cda.globalToLocal(self.x, self.x_local, addv=PETSc.InsertMode.INSERT_VALUES)
            pres = self.x_local.getArray(readonly=True).reshape(pc.shape)
        gi0, gj0 = g.origin
        n = g.owned_nodes
        state = g.owned_view(g.state_global, 8)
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
            g.bkind,
            g.bvel,
            g.obstacles,
            self.band is not None,
            state,
        )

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
        if self._own_cda is not None:
            self._own_cda.destroy()
