"""Helpers shared by the in-process solver tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.method.step import light_phase_reference
from gimp_par.run.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent

# a channel with an inflow on the left and an outflow on the right, 0.25 s
# (tests/validation/test_scenes.py, tests/run/test_restart.py)
THROUGH = """
name = "through"
[tank]
width = 0.3
height = 0.15
[tank.walls]
top = "open"
[grid]
cell_size = 0.01
[particles]
spacing = 0.005
[[fluid.blocks]]
x = [0.0, 0.3]
y = [0.0, 0.04]
[[inflows]]
side = "left"
range = [0.0, 0.02]
speed = 0.4
[[outflows]]
side = "right"
range = [0.0, 0.02]
[time]
end = 0.25
cfl = 0.5
[output]
timeseries_interval = 0.01
"""

# still water 0.2 m deep in a 0.2 x 0.3 m open tank (h = 5 mm, one particle per cell) with
# one porous zone whose shape lines fill {shape} (tests/validation/test_porous.py,
# tests/kernels/test_porous_kernels.py)
POROUS_STILL = """
name = "porous_still"
[tank]
width = 0.2
height = 0.3
[tank.walls]
top = "open"
[grid]
cell_size = 0.005
[particles]
spacing = 0.005
[fluid]
viscosity = 1.0e-3
[[fluid.blocks]]
x = [0.0, 0.2]
y = [0.0, 0.2]
[[porous]]
{shape}
porosity = 0.4
closure = "darcy-forchheimer"
permeability = 1.0e-8
forchheimer = 1000.0
added_mass = 0.34
[time]
cfl = 0.5
end = 0.6
[output]
timeseries_interval = 0.05
"""

# a dam break into a porous zone (Jensen et al.'s crushed rock) that every even split
# cuts: at x = 0.2 (2 x 1, 2 x 2), x = 0.13 and 0.27 (3 x 1), y = 0.1 (2 x 2)
# (tests/run/test_ranks.py, tests/run/test_restart.py)
POROUS_DAM = """
name = "porous_dam"
[tank]
width = 0.4
height = 0.2
[tank.walls]
top = "open"
[grid]
cell_size = 0.01
[fluid]
viscosity = 1.0e-3
[[fluid.blocks]]
x = [0.0, 0.1]
y = [0.0, 0.15]
[[fluid.blocks]]
x = [0.1, 0.4]
y = [0.0, 0.02]
[[porous]]
x = [0.125, 0.335]
y = [0.0, 0.2]
porosity = 0.49
closure = "jensen"
d50 = 0.0159
alpha = 500.0
beta = 2.0
kc = 128.0
gamma_p = 0.34
[time]
end = 1.0
cfl = 0.5
[probes]
in_zone = [0.2, 0.05]
"""
# the same with a trapezoidal zone (a rubble mound) whose sloped sides the splits cut
POROUS_POLYGON = POROUS_DAM.replace(
    "x = [0.125, 0.335]\ny = [0.0, 0.2]",
    "polygon = [[0.105, 0.0], [0.355, 0.0], [0.26, 0.16], [0.2, 0.16]]")
assert POROUS_POLYGON != POROUS_DAM


class Rows:
    """A stand-in for RunOutput that keeps the time-series rows in memory."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def append_timeseries(self, row: dict) -> None:
        self.rows.append(dict(row))

    def write_snapshot(self, *args: object) -> None:
        pass


def run_case(comm: MPI.Comm, path: str, overrides: list[str]) -> tuple[Simulation, list[dict]]:
    """Run a case file of the repository (relative path) to its end; returns the rows."""
    case = load_case(ROOT / path, overrides)
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    return sim, out.rows


def advance(sim: Simulation, steps: int) -> float:
    """Take `steps` steps of `sim` as its run loop does (health checks included), without
    output; returns the last dt (s)."""
    dt = 0.0
    for _ in range(steps):
        dt = sim.choose_dt()
        res = sim.take_step(dt)
        sim.loop.t += dt
        sim.loop.step += 1
        sim.check_health(res.lost, res.out_of_array, res.removed)
    return dt


def light_phase(sim: Simulation) -> tuple[float, float]:
    """(eps_rho kg/m^3, ref m^2/s^2): the light phase's pressure is eps_rho (ref + g.x)."""
    case = sim.case
    eps_rho = case.method.air_density_ratio * case.fluid.density
    return eps_rho, light_phase_reference(sim.grid, sim.physics.gravity)


def gather_cells(comm: MPI.Comm, box, values: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The whole-tank array (ny, nx) from each rank's `values` on its `box`."""
    out = np.zeros(shape, values.dtype)
    for b, v in comm.allgather((box, np.ascontiguousarray(values))):
        out[b.j0:b.j1, b.i0:b.i1] = v
    return out


def factor_nonzeros(A, ordering: str) -> int:
    """The nonzeros of PETSc's Cholesky factor of the sequential matrix A under
    `ordering` (a MatOrderingType name)."""
    from petsc4py import PETSc

    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(A)
    ksp.setType("preonly")
    ksp.getPC().setType("cholesky")
    ksp.getPC().setFactorOrdering(ordering)
    ksp.setUp()
    nonzeros = int(ksp.getPC().getFactorMatrix().getInfo()["nz_used"])
    ksp.destroy()
    return nonzeros


# GAMG's set-up sums the off-process parts of its coarse operators in the order the
# messages arrive, so wherever a rank hears from more than one other (3 ranks and up) two
# runs of one case can differ at round-off: on 2 x 2 from the first step (2e-13 m),
# growing with the flow's sensitivity to 3e-10 m in particle position after 52 steps of
# the coarse dam break (tests/method/test_band.py); on 3 x 1 now and then (1.1e-16 m in 1 of 4
# runs of the still tank). CG + Jacobi or block Jacobi and the direct solve are bit for
# bit on 4 ranks; GAMG is on 1 and 2 (docs/performance.md).
GAMG_ROUNDOFF_BOUND = {"x": 1e-8, "y": 1e-8, "u": 1e-6, "v": 1e-6}  # m, m/s


def bit_reproducible(solver: str, proc_sizes: tuple[int, int]) -> bool:
    """Whether two runs of one case with this pressure solver on this process grid
    (px, py) are bit for bit the same."""
    return solver != "gamg" or proc_sizes[0] * proc_sizes[1] <= 2


def assert_same_particles(a: dict, b: dict, exact: bool, comm: MPI.Comm) -> None:
    """Particle fields equal bit for bit (`exact`), else within GAMG_ROUNDOFF_BOUND, and
    the pressure within 1e-6 of its largest value."""
    # every rank asserts on the all-reduced figure, so a difference on one rank cannot
    # leave the others waiting in the next collective
    if exact:
        for key in ("x", "y", "u", "v", "p"):
            same = comm.allreduce(int(np.array_equal(a[key], b[key])), op=MPI.MIN)
            if not same:
                d = float(np.max(np.abs(a[key] - b[key]))) if a[key].size else 0.0
                d = comm.allreduce(d, op=MPI.MAX)
            assert same, f"{key}: not bit for bit (max difference {d:.3e})"
        return
    for key, bound in GAMG_ROUNDOFF_BOUND.items():
        d = float(np.max(np.abs(a[key] - b[key]))) if a[key].size else 0.0
        assert comm.allreduce(d, op=MPI.MAX) <= bound, key
    scale = comm.allreduce(float(np.max(np.abs(a["p"]))) if a["p"].size else 0.0, op=MPI.MAX)
    d = float(np.max(np.abs(a["p"] - b["p"]))) if a["p"].size else 0.0
    assert comm.allreduce(d, op=MPI.MAX) <= 1e-6 * scale, "p"
