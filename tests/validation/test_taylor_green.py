"""The Taylor-Green vortex (cases/taylor_green.toml) on a coarse copy: the seeded field and
the kinetic-energy decay rate against the exact solution's 4 nu (pi / L)^2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ROOT, run_case
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.errors import CaseError
from gimp_par.tools import checks

# 16 x 16 cells (a quarter of the case's resolution), the case's 0.5 s: 52 steps at the
# viscous limit h^2 / (4 nu), under 2 s wall
COARSE = ["grid.cell_size=0.0625"]
# A slow vortex, U = 1e-3 m/s (Re = 0.01): the particles barely move, so the decay is the
# viscous term's through the transfers alone, without the scheme's own loss (which the
# full-speed case adds: docs/validation.md). Measured at 16 x 16 cells, scheme "rate":
# 3.914 1/s against 3.948 (-0.9%); before the viscous term covered the face rows next to
# the bottom and left walls, -40%. 2% leaves room for the rank count and the solver.
SLOW = ["fluid.blocks[0].taylor_green_amplitude=0.001"]
SLOW_TOLERANCE = 0.02


def series(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def test_taylor_green_field_is_seeded(comm: MPI.Comm) -> None:
    """The particles start on u = U sin(pi x/L) cos(pi y/L), v = -U cos(pi x/L) sin(pi y/L);
    on a non-square block v's amplitude is U H / W (divergence-free), added to `velocity`."""
    from helpers import Rows

    from gimp_par.run.simulation import Simulation

    case = load_case(ROOT / "cases/taylor_green.toml", COARSE[:1])
    sim = Simulation(case, comm, Rows())
    p = sim.parts
    assert comm.allreduce(p.n) == 16 * 16
    a = math.pi * p.x, math.pi * p.y
    assert np.allclose(p.u, np.sin(a[0]) * np.cos(a[1]), rtol=0, atol=1e-15)
    assert np.allclose(p.v, -np.cos(a[0]) * np.sin(a[1]), rtol=0, atol=1e-15)
    sim.destroy()
    case = load_case(ROOT / "cases/taylor_green.toml", COARSE[:1] + [
        "fluid.blocks[0].x=[0.25, 0.75]", "fluid.blocks[0].y=[0.0, 1.0]",
        "fluid.blocks[0].velocity=[0.1, 0.0]", "fluid.blocks[0].taylor_green_amplitude=2.0"])
    sim = Simulation(case, comm, Rows())
    p = sim.parts
    X, Y = math.pi * (p.x - 0.25) / 0.5, math.pi * p.y
    assert np.allclose(p.u, 0.1 + 2.0 * np.sin(X) * np.cos(Y), rtol=0, atol=1e-15)
    assert np.allclose(p.v, -4.0 * np.cos(X) * np.sin(Y), rtol=0, atol=1e-15)
    sim.destroy()


def test_viscous_decay_of_a_slow_vortex(comm: MPI.Comm) -> None:
    """16 x 16 cells, 0.5 s, U = 1e-3 m/s: the least-squares decay rate of log KE within
    SLOW_TOLERANCE of 4 nu (pi / L)^2 (nu = 0.1 m^2/s: 3.948 1/s)."""
    sim, rows = run_case(comm, "cases/taylor_green.toml", [*COARSE, *SLOW])
    res = checks.taylor_green(sim.case, series(rows))
    assert res["decay_rate_theory_per_s"] == pytest.approx(4 * 0.1 * math.pi ** 2, rel=1e-12)
    err, _ = res["figures"]["decay_rate_error"]
    sim.destroy()
    assert err <= SLOW_TOLERANCE


# The full-speed vortex (Re = 10) at 32 x 32 cells, the case's 0.5 s: 205 steps at the
# viscous limit, about 1.5 s wall. Measured (1 rank): decay rate +5.2% from the exact 3.948
# 1/s with the affine P2G (the "rate" default), +11.9% with the paper's constant P2G
# (`method.affine_p2g=false`), which this bound refuses; +1.6% and +6.5% at 64 x 64 (the
# gate, docs/validation.md)
FULL_SPEED_32 = ["grid.cell_size=0.03125", "output.interval=0"]
FULL_SPEED_TOLERANCE = 0.07


def test_full_speed_decay_rate_with_the_affine_p2g(comm: MPI.Comm) -> None:
    """32 x 32 cells, U = 1 m/s: the decay rate within FULL_SPEED_TOLERANCE of the exact
    one. The scheme's own excess comes from the particles' disorder, which the constant P2G
    turns into grid-scale noise for the viscous term to damp."""
    sim, rows = run_case(comm, "cases/taylor_green.toml", FULL_SPEED_32)
    assert sim.case.method.affine_p2g
    res = checks.taylor_green(sim.case, series(rows))
    sim.destroy()
    assert abs(res["decay_rate_signed_error"]) <= FULL_SPEED_TOLERANCE, res


# The inviscid vortex at 32 x 32 cells to t = 0.1 s, the default blends, at two fixed
# steps 4 times apart (42 and 164 steps)
INVISCID_32 = ["grid.cell_size=0.03125", "fluid.viscosity=0", "time.end=0.1",
               "output.interval=0", "output.timeseries_interval=0.01"]


def test_scheme_loss_does_not_grow_as_the_step_shrinks(comm: MPI.Comm) -> None:
    """The energy the scheme itself loses does not depend on dt: at dt = 2.4e-3 and
    6.1e-4 s the inviscid vortex loses 2.76 and 2.64 J of 250 (measured, 1 rank; 3.22 and
    3.09 J with the constant P2G, `method.affine_p2g=false`). When
    the wall faces removed the particles' wall-relative velocity in full at every step
    (the paper's rule, before scheme "rate" made it a rate) it lost 4.90 and 6.39 J: 30%
    more at the smaller step, which this bound (10%) refuses (docs/convergence.md)."""
    lost = []
    for dt in (2.4e-3, 6.1e-4):
        sim, rows = run_case(comm, "cases/taylor_green.toml",
                             [*INVISCID_32, f"time.dt_max={dt}"])
        sim.destroy()
        ke = series(rows)["kinetic_energy"]
        assert ke[0] == pytest.approx(250.0, rel=1e-2)
        lost.append(float(ke[0] - ke[-1]))
    assert 0.0 < lost[1] <= 1.10 * lost[0], lost


def test_check_refuses_a_tank_that_is_not_filled() -> None:
    case = load_case(ROOT / "cases/taylor_green.toml", ["fluid.blocks[0].x=[0.0, 0.5]"])
    ts = {"time": np.linspace(0, 1, 6), "kinetic_energy": np.ones(6)}
    with pytest.raises(CaseError, match="fill the tank"):
        checks.taylor_green(case, ts)


def test_amplitude_out_of_range_names_the_key() -> None:
    with pytest.raises(CaseError) as e:
        load_case(ROOT / "cases/taylor_green.toml",
                  ["fluid.blocks[0].taylor_green_amplitude=2000"])
    assert e.value.key == "fluid.blocks[0].taylor_green_amplitude"
    assert "[-1000, 1000]" in str(e.value)
