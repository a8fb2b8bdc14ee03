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
