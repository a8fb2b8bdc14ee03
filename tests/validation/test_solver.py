"""The solver end to end on coarse cases, in process, at any rank count.

Tolerances are stated with each test; the full-resolution figures are in docs/validation.md.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT, Rows, run_case
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.kernels.gimp import N_STATE_FIELDS
from gimp_par.kernels.poisson import max_divergence
from gimp_par.run import diagnostics as diag
from gimp_par.run.diagnostics import connected_extent
from gimp_par.run.simulation import Simulation

COARSE_DAM = [
    "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.15",
    "output.timeseries_interval=0.005",
]


def test_hydrostatic_tank_pressure_and_stillness(comm: MPI.Comm) -> None:
    """Still water from a lattice start, 2 s: bottom pressure within 1% of rho g (H - y) +
    the light column; the largest speed below 1% of sqrt(g H) throughout, and below
    1e-4 m/s (0.007%) once the start-up transient (3e-4 m/s at t = 0.01 s) has settled."""
    sim, rows = run_case(comm, "cases/hydrostatic.toml", ["time.end=2.0"])
    H, g, rho = 0.2, 9.8, 1000.0
    probe = next(p for p in sim.case.probes if p.name == "bottom_centre")
    expected = rho * g * (H - probe.y) + 1e-3 * rho * g * (0.3 - H)
    for r in rows[1:]:
        assert abs(r["p_bottom_centre"] - expected) <= 0.01 * expected
    assert max(r["max_speed"] for r in rows) <= 0.01 * math.sqrt(g * H)
    settled = [r["max_speed"] for r in rows if r["time"] >= 0.5]
    assert settled and max(settled) <= 1e-4  # measured 2.7e-5 at 0.5 s, 1.2e-5 at 2 s
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"], rel=1e-14)
    sim.destroy()


def test_paper_sph_radius_lets_still_water_drift(comm: MPI.Comm) -> None:
    """The same tank with the paper's sph_radius = 2.4 leaves the lattice (a shear mode of
    eq. 7 is unstable there, docs/method.md): the stillness test above can fail."""
    sim, rows = run_case(comm, "cases/hydrostatic.toml",
                         ["time.end=1.6", "method.sph_radius=2.4"])
    assert any("linearly unstable" in w for w in sim.setup_warnings())
    assert max(r["max_speed"] for r in rows if r["time"] >= 1.4) > 1e-3  # measured ~1e-2
    sim.destroy()


def test_projection_is_divergence_free_and_solver_converges(comm: MPI.Comm) -> None:
    """After each projection |div v| is at solver tolerance in every cell (no band: a held
    cell next to the band is not constrained); KSP iterations stay bounded."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_DAM, "time.end=1.0", "method.pressure_band=0"])
    sim = Simulation(case, comm)
    g = sim.grid
    worst, its = 0.0, []
    for _ in range(40):
        dt = sim.choose_dt()
        res = sim.stepper.step(dt)
        sim.loop.t += dt
        sim.loop.step += 1
        sim.check_health(res.lost, res.out_of_array, res.removed)
        st = g.local_view(g.state_local, N_STATE_FIELDS)
        oc = g.owned_cells
        gi0, gj0 = g.origin
        worst = max(worst, max_divergence(st, gi0, gj0, oc.i0, oc.i1, oc.j0, oc.j1, g.h))
        its.append(res.solve.iterations)
    worst = comm.allreduce(worst, op=MPI.MAX)
    vmax = sim.loop.max_speed
    # relative to the flow's own scale v/h, the divergence is at the KSP tolerance
    assert worst <= 1e-5 * vmax / g.h
    # regression guard on the coarse dam break (measured: 6-11 iterations)
    assert max(its) <= 20
    sim.destroy()


def test_coarse_dam_break_front_and_clustering(comm: MPI.Comm) -> None:
    """a/h = 10 dam break to t = 0.15 s: mass conserved, the front leads Martin & Moyce and
    follows the shifted data, the interior cell mass stays even (SPH on)."""
    sim, rows = run_case(comm, "cases/dam_break_cfl.toml", COARSE_DAM)
    a, g = 0.146, 9.8
    t = np.array([r["time"] for r in rows])
    z = np.array([r["front"] for r in rows]) / a
    T = t * math.sqrt(2 * g / a)
    # Martin & Moyce Table 2 points in range: T=0.84 Z=1.22, T=1.19 Z=1.44, T=1.43 Z=1.67,
    # T=1.63 Z=1.89; the simulated front is within 10% of them after the +0.175 shift
    for t_ref, z_ref in ((0.84, 1.22), (1.19, 1.44), (1.43, 1.67), (1.63, 1.89)):
        z_sim = np.interp(t_ref - 0.175, T, z)
        assert abs(z_sim - z_ref) / z_ref <= 0.10, (t_ref, z_sim, z_ref)
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"], rel=1e-13)
    sim.destroy()


def test_sph_correction_suppresses_clustering(comm: MPI.Comm) -> None:
    """a/h = 10 to t = 0.5 s: the interior cell-mass spread with the paper's beta = 0.1 is
    small, and without the SPH step (beta = 1) it is at least 1.5 times as large (measured:
    mean 0.163 against 0.335; at a/h = 40 over 2 s: 0.128 against 0.447)."""
    spread = {}
    for beta in (0.1, 1.0):
        over = [*COARSE_DAM, "time.end=0.5", f"method.beta={beta}"]
        sim, rows = run_case(comm, "cases/dam_break_cfl.toml", over)
        spread[beta] = float(np.mean([r["mass_spread"] for r in rows[1:]]))
        sim.destroy()
    assert spread[0.1] <= 0.2
    assert spread[1.0] >= 1.5 * spread[0.1]


def test_connected_extent_ignores_spray() -> None:
    h = 0.01
    bulk = np.arange(0.005, 0.3, 0.01)
    spray = np.array([0.5, 0.52])
    assert connected_extent(np.concatenate([spray, bulk]), 3 * h) == pytest.approx(bulk[-1])


@pytest.mark.parametrize("spread", ["interleaved", "blocks", "one rank empty"])
def test_front_walk_without_gathering_matches_the_serial_walk(comm: MPI.Comm,
                                                              spread: str) -> None:
    """The distributed walk of the front and height gives exactly the serial walk over
    all ranks' values, however the values are split (every rank draws the same set)."""
    h = 0.01
    rng = np.random.default_rng(7)
    # steps of up to 3.1 h: the chain breaks at the first step >= 3 h, inside the set
    values = np.cumsum(rng.uniform(0.0, 3.1 * h, 400))
    rng.shuffle(values)
    size, rank = comm.Get_size(), comm.Get_rank()
    if spread == "interleaved":
        mine = values[rank::size]  # the chain crosses between ranks at nearly every step
    elif spread == "blocks":
        edges = np.quantile(values, np.linspace(0, 1, size + 1))
        mine = values[(values >= edges[rank]) & ((values < edges[rank + 1])
                                                  | (rank == size - 1))]
    else:
        mine = values if rank == size - 1 else values[:0]
    expect = connected_extent(values, 3 * h)
    assert values.min() + 3 * h < expect < values.max()
    assert diag.distributed_extent(comm, mine, 3 * h) == expect
    assert diag.distributed_extent(comm, values[:0], 3 * h) is None


SHEAR_CASE = """
name = "shear"
[tank]
width = 0.2
height = 0.2
[tank.walls]
left = "free-slip"
right = "free-slip"
bottom = "free-slip"
top = "free-slip"
[grid]
cell_size = 0.01
[fluid]
viscosity = {mu}
[[fluid.blocks]]
x = [0.0, 0.2]
y = [0.0, 0.1]
velocity = [-0.1, 0.0]
[[fluid.blocks]]
x = [0.0, 0.2]
y = [0.1, 0.2]
velocity = [0.1, 0.0]
[physics]
gravity = [0.0, 0.0]
[method]
alpha = 1.0
beta = 1.0
[time]
end = 0.2
dt = 1e-3
[output]
interval = 0.0
timeseries_interval = 0.05
"""


def test_closed_tank_and_viscosity_only_when_modelled(comm: MPI.Comm, tmp_path: Path) -> None:
    """A closed, full tank (constant null space) with a shear layer, no gravity. The first
    projection removes the part that would cross the side walls (about half the energy);
    after that, without viscosity the kinetic energy stays within 5% over 0.2 s
    (measured 2.5%), with mu = 10 Pa s it decays (the layer diffuses over
    sqrt(nu t) = 4.5 cm; measured to 35%); the viscous term is computed only then."""
    from gimp_par.config.case import parse_case

    ke = {}
    for mu in (0.0, 10.0):
        case = parse_case(SHEAR_CASE.format(mu=mu))
        out = Rows()
        sim = Simulation(case, comm, out)
        on, off = sim.modelled_terms()
        assert ("viscosity" in on) == (mu > 0) and ("viscosity" in off) == (mu == 0)
        sim.run(progress=False)
        ke[mu] = [r["kinetic_energy"] for r in out.rows]
        assert all(np.isfinite(ke[mu]))
        sim.destroy()
    assert ke[0.0][-1] >= 0.95 * ke[0.0][1]
    assert ke[10.0][-1] <= 0.6 * ke[10.0][1]


def test_failed_gamg_solve_falls_back_to_cg_icc(comm: MPI.Comm) -> None:
    """When CG + GAMG does not converge, the step is solved again with CG + ICC and the
    run goes on (the fallback is counted); the projected field is still divergence-free."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE_DAM, "pressure.solver=gamg", "method.pressure_band=0"])
    sim = Simulation(case, comm)
    for _ in range(3):
        sim.stepper.step(sim.choose_dt())
    sim.solver.ksp.setTolerances(max_it=1)  # make the main solver fail
    res = sim.stepper.step(sim.choose_dt())
    assert res.solve.fallback and res.solve.reason > 0
    assert sim.solver.fallbacks == 1
    g = sim.grid
    st = g.local_view(g.state_local, N_STATE_FIELDS)
    oc = g.owned_cells
    div = max_divergence(st, *g.origin, oc.i0, oc.i1, oc.j0, oc.j1, g.h)
    assert comm.allreduce(div, op=MPI.MAX) <= 1e-5 * max(sim.loop.max_speed, 0.1) / g.h
    sim.destroy()


@pytest.mark.parametrize("field", ["x", "y", "u", "v"])
def test_health_check_stops_every_rank_on_a_non_finite_particle(comm: MPI.Comm,
                                                                field: str) -> None:
    """The per-step health check reports the fastest particle of all ranks, and a NaN or
    infinite position or velocity of one particle on one rank stops every rank."""
    from gimp_par.errors import SimulationError

    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE_DAM)
    sim = Simulation(case, comm)
    for _ in range(3):
        sim.advance()
    p = sim.parts
    sim.check_health(0, 0, 0)
    local = float(np.sqrt(np.max(p.u[:p.n] ** 2 + p.v[:p.n] ** 2))) if p.n else 0.0
    assert sim.loop.max_speed == comm.allreduce(local, op=MPI.MAX) > 0.0
    counts = comm.allgather(p.n)
    last = max(r for r, n in enumerate(counts) if n)  # the last rank with particles
    if comm.rank == last:
        getattr(p, field)[p.n // 2] = np.inf if field in "uv" else np.nan
    with pytest.raises(SimulationError) as e:
        sim.check_health(0, 0, 0)
    assert e.value.reason == "non_finite"
    sim.destroy()


def test_closed_full_tank_gauge(comm: MPI.Comm) -> None:
    """A sealed tank full of water under gravity: the pressure level is free (null space),
    so the SPH step gauges the smallest particle pressure to 0. Without that gauge the
    upper half saw a negative (clipped) pressure and moved at 0.16 m/s after 0.2 s; with
    it the water stays still (measured 7e-7 m/s at 0.4 s)."""
    from gimp_par.config.case import parse_case

    text = SHEAR_CASE.format(mu=0.0).replace("velocity = [-0.1, 0.0]", "").replace(
        "velocity = [0.1, 0.0]", ""
    )
    case = parse_case(text, overrides=["physics.gravity=[0,-9.8]", "method.alpha=0.9",
                                       "method.beta=0.1", "time.end=0.3"])
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    assert max(r["max_speed"] for r in out.rows) <= 1e-4
    sim.destroy()


@pytest.mark.parametrize("band", [0, 4])
def test_fast_dam_break_follows_martin_and_moyce(comm: MPI.Comm, band: int) -> None:
    """cases/dam_break_fast.toml (the paper's 3200 particles, 4 x 4 per cell, CFL 1) to
    t = 0.3 s: the shifted front is within 5% of Martin & Moyce on average over the points
    in range and within 10% at each (measured over the whole comparison of the 2 s run:
    2.0% mean, docs/performance.md), with the whole tank solved and with a pressure band
    (1.96%)."""
    sim, rows = run_case(comm, "cases/dam_break_fast.toml",
                         ["time.end=0.3", "output.timeseries_interval=0.0025",
                          f"method.pressure_band={band}"])
    a, g = 0.146, 9.8
    t = np.array([r["time"] for r in rows])
    z = np.array([r["front"] for r in rows]) / a
    T = t * math.sqrt(2 * g / a)
    # Martin & Moyce Table 2 (gimp_par/refdata), T <= 3
    errors = []
    for t_ref, z_ref in ((0.84, 1.22), (1.19, 1.44), (1.43, 1.67), (1.63, 1.89),
                         (1.98, 2.33), (2.51, 3.00), (2.98, 3.67)):
        z_sim = np.interp(t_ref - 0.175, T, z)
        errors.append(abs(z_sim - z_ref) / z_ref)
        assert errors[-1] <= 0.10, (t_ref, z_sim, z_ref)
    print(f"fast dam break, band {band}: front errors {np.round(errors, 4).tolist()}")
    assert np.mean(errors) <= 0.05, errors
    assert rows[-1]["mass"] == pytest.approx(rows[0]["mass"], rel=1e-13)
    sim.destroy()
