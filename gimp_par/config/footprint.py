"""The memory a run needs on each rank, estimated from the case alone, before anything is
allocated (bytes), so that a case too big for the machine is refused in one line.

Per rank: the grid's cells (its share of the tank and the ghost layers around it) at
BYTES_PER_CELL (BYTES_PER_POROUS_CELL more with porous zones), the particles (an equal
share) at BYTES_PER_PARTICLE, and with the direct solver on the whole tank its replicated
factor (`direct_solve_bytes`). The per-cell and per-particle figures are the measured
peak memory of the dam break under CG + GAMG (docs/performance.md, "Memory per
particle": 0.88 KiB per local cell, 228 + 33 bytes per particle); they include the scratch
arrays of a step but not the process's imports. Pure Python, no MPI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gimp_par.config.model import Case
from gimp_par.config.pressure_solvers import AUTO, solver_kind

MIB = 1024 * 1024
BYTES_PER_CELL = 900
# 228 measured before the particles carried their velocity gradient for the affine P2G
# (4 float64 fields); they add 33 bytes, measured by the same difference (a/h = 160,
# 2 x 2 and 4 x 4 per cell, 3 steps, 1 rank: 315 -> 348 bytes per particle)
BYTES_PER_PARTICLE = 261
# a case with porous zones holds 9 more float64 grid fields per node (the porosity and the
# resistance coefficients over the grid; not measured: counted)
BYTES_PER_POROUS_CELL = 9 * 8
# The direct solve holds on every rank (its block is replicated) 12 bytes per nonzero of
# the Cholesky factor (value and 32-bit column index) and about 200 bytes per unknown (the
# replicated pattern and values, the gathered right-hand sides, the orderings). Before the
# first build the factor is estimated as DIRECT_FILL_PER_NLOGN n log2 n nonzeros (nested
# dissection of a 5-point grid: 1.38, 1.48, 1.55, 1.61 and 1.66 at 2,500, 1e4, 4e4, 1.6e5
# and 6.4e5 unknowns, kernels/fill.py), at a build it is counted. The solve may take
# DIRECT_MEMORY_SHARE of what the machine gives a rank.
DIRECT_BYTES_PER_NONZERO = 12
DIRECT_BYTES_PER_UNKNOWN = 200
DIRECT_FILL_PER_NLOGN = 2.0
DIRECT_MEMORY_SHARE = 0.5


def direct_solve_bytes(unknowns: int, factor_nonzeros: int | None = None) -> int:
    """Bytes the direct solve holds on every rank for a block of `unknowns` rows (the
    factor's nonzeros estimated if not given)."""
    if factor_nonzeros is None:
        factor_nonzeros = int(DIRECT_FILL_PER_NLOGN * unknowns * math.log2(max(unknowns, 2)))
    return DIRECT_BYTES_PER_NONZERO * factor_nonzeros + DIRECT_BYTES_PER_UNKNOWN * unknowns


def process_grid(ranks: int, nx: int, ny: int) -> tuple[int, int]:
    """The px x py split of the ranks whose boxes are closest to square for an nx x ny
    tank (what PETSc's DMDA picks, near enough for an estimate)."""
    best = (ranks, 1)
    best_aspect = math.inf
    for px in range(1, ranks + 1):
        if ranks % px:
            continue
        py = ranks // px
        aspect = max(nx / px / (ny / py), ny / py / (nx / px))
        if aspect < best_aspect:
            best, best_aspect = (px, py), aspect
    return best


@dataclass(frozen=True)
class Footprint:
    """The estimate for one rank (bytes), and what it counts."""

    ranks: int
    cells_per_rank: int  # owned and ghost cells of the largest box
    particles_per_rank: int
    grid_bytes: int
    particle_bytes: int
    solver_bytes: int  # the direct solve's replicated factor (whole tank), else 0

    @property
    def total_bytes(self) -> int:
        return self.grid_bytes + self.particle_bytes + self.solver_bytes

    def summary(self) -> str:
        """One line: the estimate per rank and its parts (MiB)."""
        parts = (f"grid {self.grid_bytes / MIB:.3g}, particles {self.particle_bytes / MIB:.3g}"
                 + (f", direct solve {self.solver_bytes / MIB:.3g}" if self.solver_bytes
                    else ""))
        return (f"about {self.total_bytes / MIB:.4g} MiB per rank on {self.ranks} rank(s) "
                f"({parts} MiB)")


def footprint(case: Case, ranks: int) -> Footprint:
    """The memory estimate of `case` on `ranks` ranks (the largest rank's share)."""
    nx, ny = case.nx_cells, case.ny_cells
    px, py = process_grid(ranks, nx, ny)
    ghost = case.ghost_width
    cells = (math.ceil(nx / px) + 2 * ghost) * (math.ceil(ny / py) + 2 * ghost)
    particles = math.ceil(case.n_particles / ranks)
    solver = 0
    if (case.pressure.solver != AUTO and solver_kind(case.pressure.solver).replicated
            and case.method.pressure_band == 0):
        solver = direct_solve_bytes(nx * ny)
    per_cell = BYTES_PER_CELL + (BYTES_PER_POROUS_CELL if case.porous else 0)
    return Footprint(ranks, cells, particles, per_cell * cells,
                     BYTES_PER_PARTICLE * particles, solver)


def too_big(fp: Footprint, rank_bytes: int) -> str | None:
    """Why a run of footprint `fp` cannot fit in `rank_bytes` per rank, or None."""
    if fp.total_bytes <= rank_bytes:
        return None
    return (f"needs {fp.summary()}, more than the {rank_bytes / MIB:.4g} MiB this machine "
            f"gives each rank (gimp_par/memory.py): use more ranks or nodes, or a coarser "
            f"grid.cell_size")
