"""The Taylor-Green vortex (cases/taylor_green.toml) on a coarse copy: the seeded field and
the kinetic-energy decay rate against the exact solution's 4 nu (pi / L)^2."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ROOT, run_case
from mpi4py import MPI

from gimp_par import checks
from gimp_par.case import CaseError, load_case

# 16 x 16 cells (a quarter of the case's resolution), the case's 0.5 s: 52 steps at the
# viscous limit h^2 / (4 nu), under 2 s wall
COARSE = ["grid.cell_size=0.0625"]
# Measured at 16 x 16 cells with method.scheme = "paper": the decay rate 1.4% below
# 4 nu (pi/L)^2 (3.893 against 3.948 1/s; +1.1% at 32, +7.5% at 64: docs/validation.md).
# 3% leaves room for the solver tolerance and the rank count; with the viscous term off
# the decay is the scheme's own, 58% below theory (measured with the stepper's viscosity
# zeroed), so the test can fail. The default scheme "rate" is 9.9% below theory here
# (-11.7% at 32, -18.6% at 64): its PIC damping no longer hides a viscous deficit of
# the transfers, which is open (docs/convergence.md); that case is an expected failure.
COARSE_TOLERANCE = 0.03


def series(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def test_taylor_green_field_is_seeded(comm: MPI.Comm) -> None:
    """The particles start on u = U sin(pi x/L) cos(pi y/L), v = -U cos(pi x/L) sin(pi y/L);
    on a non-square block v's amplitude is U H / W (divergence-free), added to `velocity`."""
    from helpers import Rows

    from gimp_par.simulation import Simulation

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


@pytest.mark.parametrize("scheme", [
    "paper",
    pytest.param("rate", marks=pytest.mark.xfail(
        strict=True, raises=AssertionError,
        reason="viscous decay 9.9% short at 16 x 16 (docs/convergence.md)")),
])
def test_decay_rate_against_theory(comm: MPI.Comm, scheme: str) -> None:
    """16 x 16 cells, 0.5 s: the least-squares decay rate of log KE within COARSE_TOLERANCE
    of 4 nu (pi / L)^2 (nu = 0.1 m^2/s: 3.948 1/s)."""
    sim, rows = run_case(comm, "cases/taylor_green.toml", [*COARSE, f"method.scheme={scheme}"])
    res = checks.taylor_green(sim.case, series(rows))
    assert res["decay_rate_theory_per_s"] == pytest.approx(4 * 0.1 * math.pi ** 2, rel=1e-12)
    err, _ = res["figures"]["decay_rate_error"]
    sim.destroy()
    assert err <= COARSE_TOLERANCE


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
