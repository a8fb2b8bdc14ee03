"""The scene library: each case against its analytic value, on coarse copies.

cases/standing_wave.toml (period vs linear theory), cases/free_fall.toml (centre of
mass vs free fall), the wavy-top block that the standing wave starts from.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT, THROUGH, Rows, run_case
from mpi4py import MPI

from gimp_par.config.case import load_case, parse_case
from gimp_par.run.simulation import Simulation
from gimp_par.tools import checks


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


# one rank only (CI time): a check of the scheme against theory; the decomposition of
# such flows is tested across 1-8 ranks in test_ranks.py
@pytest.mark.serial_only
def test_standing_wave_period_against_linear_theory(comm: MPI.Comm) -> None:
    """20 and 40 cells of depth: within 5% and 3% of T = 2 pi / sqrt(g k tanh(k d)), and
    the error falls with h (measured: 1.89%, 1.79%; 0.60% at 80 cells, docs/validation.md;
    3.1% and 2.1% with the paper's beta ramp at the side walls)."""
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


def test_oscillation_decay_recovers_a_known_rate() -> None:
    """The standing wave's damping figure (checks.oscillation_decay) on a synthetic
    signal: a decaying cosine on a drifting mean, sampled as the time series is
    (every 5 ms), gives its rate to 2%; an undamped one gives about 0."""
    t = np.arange(0.0, 3.2, 0.005)
    for gamma, bound in ((0.5, 0.01), (0.0, 0.005)):
        p = 970.0 + 0.3 * t + 19.5 * np.exp(-gamma * t) * np.cos(2 * np.pi * t / 0.5288)
        rate, extrema = checks.oscillation_decay(t, p)
        assert extrema >= 10
        assert abs(rate - gamma) <= bound, rate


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

    from gimp_par.config.case import parse_case
    from gimp_par.run.simulation import Simulation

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
    """No particle's domain enters the block, no mass is lost but through the open top, and
    the water passes over the block to the far side (measured at a/h = 10: 38% of the
    particles beyond it at 0.5 s; at a/h = 40: 42%, docs/validation.md)."""
    sim, rows = run_case(comm, "cases/dam_break_obstacle.toml", COARSE_OBSTACLE)
    ob = sim.case.obstacles[0]
    p, half = sim.parts, 0.5 * sim.case.particles.spacing
    inside = (p.x > ob.x0 - half + 1e-12) & (p.x < ob.x1 + half - 1e-12) & \
        (p.y < ob.y1 + half - 1e-12)
    assert comm.allreduce(int(inside.sum())) == 0
    # mass is kept but for spray of the run-up on the far wall that leaves through the
    # open top (1 of the 200 particles at 0.39 s, measured with the affine P2G; none with
    # the constant one)
    removed = int(rows[-1]["removed"])  # cumulative
    m_p = sim.case.fluid.density * sim.case.particles.spacing ** 2
    assert removed <= 0.01 * sim.case.n_particles
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"] - removed * m_p, rel=1e-12)
    beyond = comm.allreduce(int(np.sum(p.x > ob.x1))) / sim.case.n_particles
    assert beyond > 0.05
    assert max(r["ksp_its_max"] for r in rows) <= 100
    # until it reaches the block the surge front is the plain dam break's: against Martin
    # & Moyce (shifted by the usual onset, T 0.175) at the points with Z below the block's
    # upstream side (measured: mean 3.1% here, 5.5% at a/h = 40, where the case without
    # the block has 6.0% over the same points)
    from gimp_par.tools import validate

    a = 0.146
    t = np.array([r["time"] for r in rows])
    z = np.array([r["front"] for r in rows]) / a
    T = t * np.sqrt(2 * 9.8 / a)
    ref = validate.load_reference(validate.MM_FRONT)
    before = ref[(ref[:, 1] < ob.x0 / a) & (ref[:, 0] > 0)]
    errors = np.abs(np.interp(before[:, 0] - validate.GATE_SHIFT_T, T, z) - before[:, 1]) \
        / before[:, 1]
    assert before.shape[0] >= 4 and np.mean(errors) <= 0.08, errors
    sim.destroy()


@pytest.mark.serial_only  # as the standing wave; inflow across ranks: test_ranks.py's channel
def test_filling_tank_against_hydrostatics(comm: MPI.Comm) -> None:
    """cases/filling_tank.toml as it is (40 x 40 cells, 2 x 2 per cell): every inflowed
    particle arrives and none is lost, the bottom pressure follows the rising level
    (measured: mean deviation 4.7% of the rise, 1.1% once settled), and the run lists the
    inflow among what it models."""
    case = load_case(ROOT / "cases/filling_tank.toml", [])
    from helpers import Rows

    from gimp_par.run.simulation import Simulation

    out = Rows()
    sim = Simulation(case, comm, out)
    on, off = sim.modelled_terms()
    assert "inflow (1 segment)" in on and "outflow" in off
    sim.run(progress=False)
    res = checks.filling_tank(sim.case, series(out.rows))
    for name, (value, tol) in res["figures"].items():
        assert value <= tol, (name, value, tol)
    n_in = sim.loop.injected
    assert n_in == round(0.25 * 0.02 * 0.8 / 0.0025**2)  # 320 layers' worth of particles
    gids = np.concatenate(comm.allgather(sim.parts.gid))
    assert np.unique(gids).size == gids.size == case.n_particles + n_in
    sim.destroy()


def test_ritter_outflow_rate(comm: MPI.Comm) -> None:
    """cases/ritter_outflow.toml at 10 cells of depth, to 1.0 s: the outflow rate within
    3% of Ritter's (8/27) sqrt(g) H0^1.5 (measured +1.6%; +1.1% at 20 cells)."""
    sim, rows = run_case(comm, "cases/ritter_outflow.toml",
                         ["grid.cell_size=0.005", "particles.spacing=0.005", "time.end=1.0"])
    res = checks.ritter_outflow(sim.case, series(rows))
    err, tol = res["figures"]["outflow_rate_error"]
    assert err <= tol
    assert rows[-1]["removed"] > 0 and rows[-1]["mass"] < rows[0]["mass"]
    sim.destroy()


TALL = """
name = "tall"
[tank]
width = 0.15
height = 0.3
[tank.walls]
top = "open"
[grid]
cell_size = 0.01
[particles]
spacing = 0.005
[[fluid.blocks]]
x = [0.0, 0.15]
y = [0.0, 0.05]
[[inflows]]
side = "left"
range = [0.0, 0.2]
speed = 0.3
[[outflows]]
side = "right"
range = [0.0, 0.03]
[parallel]
load_balance = "cells"
[time]
end = 0.2
cfl = 0.5
"""


@pytest.mark.parametrize("text", [THROUGH, TALL], ids=["channel", "inflow_across_ranks"])
def test_inflow_and_outflow_on_one_and_two_ranks(comm: MPI.Comm, text: str) -> None:
    """A channel with an inflow and an outflow, and a tall tank whose inflow spans the
    rows of both ranks (even split by rows), on the ranks of the run and on each rank
    alone (COMM_SELF): the same particles (by id) at the same places within solver
    tolerance, and the same numbers in and out. On 1 rank both are serial runs."""
    from helpers import Rows

    from gimp_par.config.case import parse_case
    from gimp_par.run.simulation import Simulation

    results = []
    for c in (comm, MPI.COMM_SELF):
        rows = Rows()
        sim = Simulation(parse_case(text, "ports.toml"), c, rows)
        sim.run(progress=False)
        p = sim.parts
        gid = np.concatenate(c.allgather(p.gid.copy()))
        order = np.argsort(gid)
        xy = np.stack([np.concatenate(c.allgather(a.copy())) for a in (p.x, p.y)], 1)
        results.append((gid[order], xy[order], sim.loop.injected, rows.rows[-1]["removed"]))
        sim.destroy()
    (g1, xy1, in1, out1), (g2, xy2, in2, out2) = results
    assert in1 == in2 > 0 and out1 == out2 > 0
    assert np.array_equal(g1, g2)
    assert np.max(np.abs(xy1 - xy2)) <= 1e-7


# still water under an outflow segment just above it and below the open top
AIR_OUTFLOW = """
name = "air_outflow"
[tank]
width = 0.2
height = 0.3
[tank.walls]
top = "open"
[grid]
cell_size = 0.01
[[fluid.blocks]]
x = [0.0, 0.2]
y = [0.0, 0.1]
[[outflows]]
side = "right"
range = [0.12, 0.25]
[time]
end = 1.0
cfl = 0.5
[output]
timeseries_interval = 0.1
"""


@pytest.mark.parametrize("band", [4, 0])
def test_light_phase_at_rest_at_an_outflow_below_the_open_top(comm: MPI.Comm,
                                                             band: int) -> None:
    """An open boundary face holds the light phase's hydrostatic pressure (0 only at the
    open boundary's highest point, kernels/poisson.py). With p = 0 on every open face the
    light phase fell out through the segment, 1 Pa short of its column's weight: with the
    band its flow into the held cells grew the divergence to 1e4 1/s in 1 s; without, a
    current through the tank stirred the water to 1.2-1.4e-3 m/s (now 3e-4)."""
    case = parse_case(AIR_OUTFLOW, "<air>", [f"method.pressure_band={band}"])
    out = Rows()
    Simulation(case, comm, out).run(progress=False)
    assert max(r["div_max"] for r in out.rows) < 1e-3
    assert max(r["max_speed"] for r in out.rows) < 1e-3
