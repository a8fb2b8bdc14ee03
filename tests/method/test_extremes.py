"""Numerical stability at the extremes of the parameters (coarse and short).

Each variant of the coarse dam break (a/h = 10, 0.3 s) either stays within the bounds
asserted here or stops with its documented SimulationError. Bounds: every value finite,
mass conserved (closed walls, the run-up stays inside the tank), no particle outside the
tank, total energy KE + PE never above its initial value by more than 1% of the initial
potential energy (there is no energy source), and no particle with more kinetic energy
than the run holds (`m_p v^2 / 2 <= E0`, PE measured from the floor).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ROOT, Rows
from mpi4py import MPI

from gimp_par.config.case import load_case, parse_case
from gimp_par.errors import SimulationError
from gimp_par.run.simulation import Simulation

COARSE = [
    "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.3",
    "output.timeseries_interval=0.01",
]


VARIANTS = {
    "alpha_0": ["method.alpha=0"],
    "alpha_1": ["method.alpha=1"],
    "beta_0": ["method.beta=0"],
    "beta_1": ["method.beta=1"],
    "tiny_dt": ["time.dt=1e-5", "time.end=0.01", "output.timeseries_interval=0.001"],
    "largest_viscosity": ["fluid.viscosity=50", "time.dt_max=1e-3"],
    "thrown_block": ["fluid.blocks[0].velocity=[20,10]", "tank.walls.top=free-slip"],
    "sph_velocity_base_particle": ["method.sph_velocity_base=particle"],
}


def check_bounds(sim: Simulation, rows: list[dict]) -> None:
    comm = sim.comm
    p = sim.parts
    for r in rows:
        for k, v in r.items():
            if k not in ("mass_spread", "interior_density", "min_distance"):
                assert math.isfinite(v), (k, v)
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"], rel=1e-12)
    lx, ly = sim.grid.length
    inside = bool(np.all((p.x >= 0) & (p.x <= lx) & (p.y >= 0) & (p.y <= ly)))
    assert comm.allreduce(inside, op=MPI.LAND)
    e0 = rows[0]["kinetic_energy"] + rows[0]["potential_energy"]
    pe0 = rows[0]["potential_energy"]
    worst = max(r["kinetic_energy"] + r["potential_energy"] for r in rows)
    assert worst <= e0 + 0.01 * pe0
    # no particle can hold more kinetic energy than the whole run has: E0 - PE_min
    vmax = max(r["max_speed"] for r in rows)
    m_p = float(comm.allreduce(float(p.mass.max()) if p.n else 0.0, op=MPI.MAX))
    pe_min = min(r["potential_energy"] for r in rows)
    assert 0.5 * m_p * vmax**2 <= e0 - min(pe_min, 0.0) + 0.01 * pe0


def run_bounded(comm: MPI.Comm, over: list[str]) -> list[dict]:
    """Run the coarse dam break with these overrides, check the bounds; its rows."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", [*COARSE, *over])
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    check_bounds(sim, out.rows)
    sim.destroy()
    return out.rows


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_extreme_parameters_stay_bounded(comm: MPI.Comm, name: str) -> None:
    run_bounded(comm, VARIANTS[name])


@pytest.mark.parametrize("ratio", [1e-3, 1e-8])
def test_direct_solve_at_density_contrasts_up_to_1e8(comm: MPI.Comm, ratio: float) -> None:
    """pressure.solver = "direct" stays bounded, and one application of its factor meets
    ksp_rtol on every step, without the fallback, at the default density floor and at a
    contrast of 1e8 (where the last step's pressure as initial guess failed the
    divergence test on 98 of 300 steps)."""
    rows = run_bounded(comm, ["pressure.solver=direct", f"method.air_density_ratio={ratio!r}"])
    assert len(rows) > 20 and max(r["ksp_its_max"] for r in rows) == 1
    assert rows[-1]["ksp_fallbacks"] == 0


def test_too_large_fixed_step_stops_with_energy_growth(comm: MPI.Comm) -> None:
    """A fixed dt of 20 ms on the coarse dam break (10x the explicit SPH term's limit
    2 / omega at its 2.9 kPa; an adaptive step never takes it) is unstable: the total
    energy grows (18% measured) and the run stops with the documented energy_growth error,
    on every rank."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", [*COARSE, "time.dt=0.02"])
    sim = Simulation(case, comm, Rows())
    with pytest.raises(SimulationError, match="energy_growth"):
        sim.run(progress=False)
    sim.destroy()


def test_cfl_4_stays_bounded(comm: MPI.Comm) -> None:
    """CFL 4, the largest allowed (CFL 3 gained 8.9% energy before the step had its SPH
    limit): the SPH limit binds at every step and the run stays bounded."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml", [*COARSE, "time.cfl=4"])
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    check_bounds(sim, out.rows)
    assert set(sim.dt_limit_steps) == {"sph"}, sim.dt_limit_steps
    sim.destroy()


def test_cfl_2_stays_bounded(comm: MPI.Comm) -> None:
    run_bounded(comm, ["time.cfl=2"])


def test_cfl_1_stays_bounded(comm: MPI.Comm) -> None:
    run_bounded(comm, ["time.cfl=1"])


def test_coarsest_resolution(comm: MPI.Comm) -> None:
    """a/h = 4 (the coarsest the tank allows with 4 cells across the column's width)."""
    run_bounded(comm, ["grid.cell_size=0.0365", "particles.spacing=0.0365"])


STILL = """
name = "still"
[tank]
width = 0.2
height = 0.2
[grid]
cell_size = 0.01
[[fluid.blocks]]
x = [0.05, 0.15]
y = [0.05, 0.15]
[physics]
gravity = [0.0, 0.0]
[time]
end = 0.5
cfl = 0.5
[output]
interval = 0.0
timeseries_interval = 0.05
"""


def test_zero_gravity_still_water_stays_still(comm: MPI.Comm) -> None:
    """A floating square of still water without gravity: nothing moves (to round-off)."""
    case = parse_case(STILL)
    out = Rows()
    sim = Simulation(case, comm, out)
    on, off = sim.modelled_terms()
    assert "gravity" in off
    sim.run(progress=False)
    assert max(r["max_speed"] for r in out.rows) <= 1e-12
    sim.destroy()
