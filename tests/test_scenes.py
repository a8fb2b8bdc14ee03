"""The scene library (issue 7): each case against its analytic value, on coarse copies.

cases/standing_wave.toml (period vs linear theory), cases/free_fall.toml (centre of
mass vs free fall), the wavy-top block that the standing wave starts from.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT, run_case
from mpi4py import MPI

from gimp_par import checks
from gimp_par.case import load_case


def series(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


@pytest.fixture
def comm() -> MPI.Comm:
    return MPI.COMM_WORLD


def test_wavy_block_seeds_the_particles_the_case_counts(comm: MPI.Comm) -> None:
    case = load_case(ROOT / "cases/standing_wave.toml", ["grid.cell_size=0.005"])
    b = case.fluid.blocks[0]
    assert case.n_particles < 40 * 21  # the box up to the crest, minus the air above the top
    sim, rows = run_case(comm, "cases/standing_wave.toml",
                         ["grid.cell_size=0.005", "time.end=0.002"])
    assert comm.allreduce(sim.parts.n) == case.n_particles
    x, y = sim.parts.x, sim.parts.y
    top = b.y1 + b.amplitude * np.cos(2 * np.pi * x / b.wavelength)
    assert np.all(y < top)
    gids = np.concatenate(comm.allgather(sim.parts.gid))
    assert np.unique(gids).size == gids.size
    sim.destroy()


def test_standing_wave_period_against_linear_theory(comm: MPI.Comm) -> None:
    """20 and 40 cells of depth: within 5% and 3% of T = 2 pi / sqrt(g k tanh(k d)), and
    the error falls with h (measured: 3.5%, 2.0%; first order in h)."""
    errors = {}
    for h in (0.005, 0.0025):
        sim, rows = run_case(comm, "cases/standing_wave.toml", [f"grid.cell_size={h}"])
        res = checks.standing_wave(sim.case, series(rows))
        errors[h] = res["figures"]["period_error"][0]
        assert res["period_theory_s"] == pytest.approx(0.5288, rel=1e-3)
        sim.destroy()
    assert errors[0.005] <= 0.05
    assert errors[0.0025] <= checks.STANDING_WAVE_TOLERANCE
    assert errors[0.0025] < errors[0.005]


def test_free_fall_centre_of_mass(comm: MPI.Comm) -> None:
    sim, rows = run_case(comm, "cases/free_fall.toml", ["time.end=0.2"])
    res = checks.free_fall(sim.case, series(rows))
    err, tol = res["figures"]["centre_of_mass_error"]
    assert err <= tol  # measured 8e-4 of the 0.19 m fallen
    assert res["fallen_m"] > 0.15
    sim.destroy()


def test_checks_command_line(tmp_path) -> None:
    assert checks.main(["standing_wave", str(tmp_path)]) == 2  # not a run directory
    assert checks.main(["bogus", str(tmp_path)]) == 2


SPIN = """
name = "spin"
[tank]
width = 0.3
height = 0.3
[tank.walls]
top = "free-slip"
[grid]
cell_size = 0.005
[[fluid.blocks]]
x = [0.1, 0.2]
y = [0.1, 0.2]
angular_velocity = 10.0
[physics]
gravity = [0.0, 0.0]
[time]
end = 0.1
cfl = 0.5
[output]
timeseries_interval = 0.01
"""


@pytest.mark.parametrize(("overrides", "l_tol", "k_min"), [
    (["method.beta=1", "method.alpha=1"], 0.03, 0.95),  # measured 98.9%, 97.4%
    ([], 0.10, 0.70),  # the default blend: measured 94.9%, 80.7%
])
def test_spinning_block_keeps_its_angular_momentum(comm: MPI.Comm, overrides, l_tol,
                                                   k_min) -> None:
    """A block seeded in rigid rotation (10 rad/s) in a closed tank without gravity: the
    angular momentum is kept and the kinetic energy never grows over 0.1 s. (With the
    former closed-tank gauge, the smallest particle pressure set to 0, the default blend
    gained 7.4% energy in 0.04 s: the rotating block's lowest pressure is at its centre.)"""
    from helpers import Rows

    from gimp_par.case import parse_case
    from gimp_par.simulation import Simulation

    case = parse_case(SPIN, "spin.toml", overrides)
    sim = Simulation(case, comm, Rows())
    p = sim.parts
    assert np.allclose(p.u, -10.0 * (p.y - 0.15)) and np.allclose(p.v, 10.0 * (p.x - 0.15))

    def moments() -> tuple[float, float]:
        m, x, y, u, v = p.mass, p.x, p.y, p.u, p.v
        tot = comm.allreduce(np.array([m.sum(), (m * x).sum(), (m * y).sum()]))
        xc, yc = tot[1] / tot[0], tot[2] / tot[0]
        ang = comm.allreduce(float(np.sum(m * ((x - xc) * v - (y - yc) * u))))
        ke = comm.allreduce(float(0.5 * np.sum(m * (u * u + v * v))))
        return ang, ke

    l0, k0 = moments()
    sim.run(progress=False)
    l1, k1 = moments()
    assert l1 == pytest.approx(l0, rel=l_tol)
    assert k0 * k_min <= k1 <= k0
    sim.destroy()


COARSE_OBSTACLE = [  # a/h = 10; the block on cell faces of h = 14.6 mm: 2 x 3 cells
    "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.5",
    "obstacles[0].x=[0.2774, 0.3066]", "obstacles[0].y=[0.0, 0.0438]",
    "output.timeseries_interval=0.01",
]


def test_dam_break_over_an_obstacle(comm: MPI.Comm) -> None:
    """No particle's domain enters the block, mass is kept, and the water passes over the
    block to the far side (measured at a/h = 10: 38% of the particles beyond it at 0.5 s;
    at a/h = 40: 42%, docs/validation.md)."""
    sim, rows = run_case(comm, "cases/dam_break_obstacle.toml", COARSE_OBSTACLE)
    ob = sim.case.obstacles[0]
    p, half = sim.parts, 0.5 * sim.case.particles.spacing
    inside = (p.x > ob.x0 - half + 1e-12) & (p.x < ob.x1 + half - 1e-12) & \
        (p.y < ob.y1 + half - 1e-12)
    assert comm.allreduce(int(inside.sum())) == 0
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"], rel=1e-12)
    beyond = comm.allreduce(int(np.sum(p.x > ob.x1))) / sim.case.n_particles
    assert beyond > 0.05
    assert max(r["ksp_its_max"] for r in rows) <= 100
    sim.destroy()
