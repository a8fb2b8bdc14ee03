"""The pressure band: the cells the pressure solve treats as unknowns, near the mass.

The paper solves the pressure Poisson problem in every cell of the tank: the light
phase (the faces without particle mass, at the density floor) needs no free-surface
detection. In an open tank most cells are light phase far from any mass (87% of the
paper's dam break), and their pressure is, to the solver tolerance, the light phase's
hydrostatic pressure. With `method.pressure_band = d > 0` (docs/method.md, "Pressure
band") the cells farther than d cells (Chebyshev distance) from every cell with mass
hold that pressure, `eps rho0 (ref + g.x)` (zero at the highest open boundary point),
and the face velocities between two of them are 0: a light phase at rest. The solve
(pressure.py) then has only the band's cells as unknowns.

The band is rebuilt only when the mass comes within 2 cells of its edge: at a build,
the cells with mass are dilated by d (the band) and by d - 2 (its core), and the next
build happens when a cell outside the core has mass. So a cell with mass is always at
least 3 cells from a held cell, beyond every uGIMP support (1.5 cells at one particle
per cell). Between builds the solve's block keeps its pattern, so GAMG reuses its
set-up. The rebuild test depends only on the masses: a run is deterministic. Under
CG + GAMG a build is also forced at each fresh preconditioner set-up (every ALIGN_STEPS
steps, where checkpoints fall), so that a restart continues like the run it comes from.
The direct solve has no preconditioner history: its band is rebuilt only when the mass
leaves the core, and a checkpoint stores the mass flags of the band's last build
(`built_mass`), from which a restart rebuilds the same band (`restore`).

This module owns the band's communication: a global OR per step (whether to rebuild)
and, at a build, one ghost fill of the mass flags on a cell DMDA of stencil width d + 1.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from gimp_par.domain.boundary import moving_faces
from gimp_par.domain.grid import Box, Grid
from gimp_par.errors import CaseError
from gimp_par.kernels import band as kband
from gimp_par.kernels.gimp import F_MC

# a cell with mass stays at least this many cells from a held cell, minus 1
MARGIN = 2


class PressureBand:
    """Which cells of `grid` are held at the light phase's pressure (1) or solved (0)."""

    def __init__(self, grid: Grid, width: int) -> None:
        if width < MARGIN:
            raise ValueError(f"method.pressure_band = {width}: must be 0 or >= {MARGIN}")
        lx, ly = (np.diff(r) for r in (grid.cell_ranges_x, grid.cell_ranges_y))
        if min(lx.min(), ly.min()) < width + 1:
            raise CaseError(
                "method.pressure_band", width, f"needs at least {width + 1} cells per rank "
                f"in each direction; the ranks own x={lx.tolist()} y={ly.tolist()} cells: "
                "use fewer ranks or a narrower band (0 = none)")
        self.grid = grid
        self.width = width
        self.da = PETSc.DMDA().create(
            dim=2, dof=1, sizes=(grid.nxc, grid.nyc), proc_sizes=grid.proc_sizes,
            ownership_ranges=grid.ownership, stencil_type=PETSc.DMDA.StencilType.BOX,
            stencil_width=width + 1, comm=grid.cda.getComm())
        (i0, i1), (j0, j1) = self.da.getGhostRanges()
        self.ghost = Box(i0, i1, j0, j1)
        self._global = self.da.createGlobalVec()
        self._local = self.da.createLocalVec()
        oc = grid.owned_cells
        self._mass = np.zeros(oc.shape, np.uint8)
        self.core = np.zeros(oc.shape, np.uint8)
        shape = self.ghost.shape
        self._flags = np.zeros(shape, np.uint8)
        self._tmp = np.zeros(shape, np.uint8)
        self._active = np.zeros(shape, np.uint8)
        self._core_ghost = np.zeros(shape, np.uint8)
        self.builds = 0
        self.built = False
        self.built_mass = np.zeros(oc.shape, np.uint8)  # the owned mass flags of the last build
        self.active_box = Box(0, 0, 0, 0)  # cells, set at a build
        self._flag = np.zeros(1, np.int32)

    def _mark_mass(self, acc: np.ndarray) -> None:
        """This rank's owned cells with particle mass (or next to an inflow) into `_mass`."""
        g = self.grid
        oc = g.owned_cells
        gi0, gj0 = g.origin
        mc = acc[oc.j0 - gj0:oc.j1 - gj0, oc.i0 - gi0:oc.i1 - gi0, F_MC]
        np.greater(mc, 0.0, out=self._mass, casting="unsafe")
        moving = moving_faces(g.boundary, g.nxc, g.nyc)
        for side, k in zip(*moving, strict=True):
            i, j = {0: (0, k), 1: (g.nxc - 1, k), 2: (k, 0), 3: (k, g.nyc - 1)}[int(side)]
            if oc.i0 <= i < oc.i1 and oc.j0 <= j < oc.j1:
                self._mass[j - oc.j0, i - oc.i0] = 1

    def update(self, acc: np.ndarray, force: bool) -> bool:
        """Rebuild the band if the mass left its core, or if `force` (collective; every
        rank passes the same `force`). acc: the summed P2G fields on the grid's ghosted
        node array. Returns True when the band was rebuilt."""
        self._mark_mass(acc)
        if self.built and not force:
            leaving = kband.any_outside(self._mass, self.core)
            comm = self.grid.comm
            if comm.Get_size() > 1:  # a buffer all-reduce: no pickling every step
                self._flag[0] = 1 if leaving else 0
                comm.Allreduce(MPI.IN_PLACE, self._flag, op=MPI.MAX)
                leaving = bool(self._flag[0])
            if not leaving:
                return False
        self._build()
        return True

    def restore(self, built_mass: np.ndarray) -> None:
        """Build the band from the owned cells' mass flags of an earlier build (a
        checkpoint's `built_mass`), as that build did (collective)."""
        if built_mass.shape != self._mass.shape:
            raise ValueError(f"band mass flags of shape {built_mass.shape}, this rank owns "
                             f"{self._mass.shape} cells")
        self._mass[...] = built_mass != 0
        self._build()

    def _build(self) -> None:
        self.built_mass[...] = self._mass
        self._global.getArray()[:] = self._mass.ravel()
        self.da.globalToLocal(self._global, self._local, addv=PETSc.InsertMode.INSERT_VALUES)
        self._flags[...] = self._local.getArray(readonly=True).reshape(self.ghost.shape) > 0.5
        kband.dilate(self._flags, self.width, self._tmp, self._active)
        kband.dilate(self._flags, self.width - MARGIN, self._tmp, self._core_ghost)
        oc, gb = self.grid.owned_cells, self.ghost
        self.core[...] = self._core_ghost[oc.j0 - gb.j0:oc.j1 - gb.j0,
                                          oc.i0 - gb.i0:oc.i1 - gb.i0]
        self.builds += 1
        self.built = True
        # the box of the solved cells around this rank, 1 cell wider: beyond it every
        # face is between held cells, at rest (the light phase), until the next build
        # (unbounded on a side where the solved cells reach the edge of the flags)
        jj, ii = np.nonzero(self._active)
        if ii.size:
            gb, (ny, nx) = self.ghost, self._active.shape
            far = 1 << 40
            self.active_box = Box(
                int(ii.min()) + gb.i0 - 1 if ii.min() > 0 else -far,
                int(ii.max()) + gb.i0 + 2 if ii.max() < nx - 1 else far,
                int(jj.min()) + gb.j0 - 1 if jj.min() > 0 else -far,
                int(jj.max()) + gb.j0 + 2 if jj.max() < ny - 1 else far)
        else:
            self.active_box = Box(0, 0, 0, 0)

    def active_cells_near(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (column, row) indices of this rank's owned cells within the band's width of
        a cell that holds one of the particles at (x, y) (m) of any rank: the cells a band
        built from those particles would solve. Each rank's particles must lie in its owned
        cells (after migration). One ghost fill; the band itself is left as it is
        (collective)."""
        g, oc, gb = self.grid, self.grid.owned_cells, self.ghost
        ci, cj = g.cells_of(x, y)
        mine = (ci >= oc.i0) & (ci < oc.i1) & (cj >= oc.j0) & (cj < oc.j1)
        occupied = np.zeros(oc.shape, np.uint8)
        occupied[cj[mine] - oc.j0, ci[mine] - oc.i0] = 1
        self._global.getArray()[:] = occupied.ravel()
        self.da.globalToLocal(self._global, self._local, addv=PETSc.InsertMode.INSERT_VALUES)
        flags = (self._local.getArray(readonly=True).reshape(gb.shape) > 0.5).astype(np.uint8)
        near = np.empty_like(flags)
        kband.dilate(flags, self.width, np.empty_like(flags), near)
        jj, ii = np.nonzero(near[oc.j0 - gb.j0:oc.j1 - gb.j0, oc.i0 - gb.i0:oc.i1 - gb.i0])
        return ii + oc.i0, jj + oc.j0

    def held(self, box: Box) -> np.ndarray:
        """1 where a cell of `box` (inside the tank, within d + 1 cells of the owned ones)
        is held at the light phase's pressure, 0 where it is solved (a new uint8 array)."""
        gb = self.ghost
        if box.i0 < gb.i0 or box.i1 > gb.i1 or box.j0 < gb.j0 or box.j1 > gb.j1:
            raise AssertionError(f"{box} is outside the band's ghosted cells {gb}")
        act = self._active[box.j0 - gb.j0:box.j1 - gb.j0, box.i0 - gb.i0:box.i1 - gb.i0]
        return 1 - act

    def destroy(self) -> None:
        """Free the PETSc objects (collective)."""
        for obj in (self._global, self._local, self.da):
            obj.destroy()
