"""The time scheme: the FLIP/PIC blend per unit time ("rate", the default) against the
paper's per step, the step's own stability limits, and the interior density.

Each test states what it guards and the measurement its bound comes from; each can fail
(the comments say how it was shown to).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import ROOT, Rows, run_case
from mpi4py import MPI

from gimp_par.config.case import load_case
from gimp_par.errors import SimulationError
from gimp_par.method.step import flip_fraction, wall_share
from gimp_par.run import simulation as simulation_module
from gimp_par.run.simulation import Simulation

COARSE_DAM = [
    "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.3",
    "output.timeseries_interval=0.0025", "output.interval=0",
]


def test_flip_fraction_is_a_rate_per_unit_time() -> None:
    """n steps of dt/n keep the FLIP share of one step of dt ("rate"), whereas "paper"
    applies alpha at every step; at CFL 1 the two agree."""
    tc = 2e-3
    one = flip_fraction("rate", 0.9, 1e-3, tc)
    assert flip_fraction("rate", 0.9, 1e-4, tc) ** 10 == pytest.approx(one, rel=1e-12)
    assert flip_fraction("rate", 0.9, tc, tc) == pytest.approx(0.9, rel=1e-15)
    assert flip_fraction("paper", 0.9, 1e-4, tc) == 0.9
    assert flip_fraction("rate", 0.9, 1e-3, math.inf) == 1.0  # nothing moves: no PIC
    assert flip_fraction("rate", 0.0, 1e-3, tc) == 0.0
    assert flip_fraction("rate", 1.0, 1e-3, tc) == 1.0


def test_wall_share_is_a_rate_per_unit_time() -> None:
    """A wall face removes the share min(1, dt / t_c) of the particles' wall-relative
    velocity per step under "rate" (n steps of dt/n remove about what one step of dt
    does, to first order), all of it at every step under "paper"."""
    tc = 2e-3
    assert wall_share("rate", 1e-4, tc) == pytest.approx(0.05, rel=1e-12)
    assert 1.0 - (1.0 - wall_share("rate", 1e-5, tc)) ** 10 == pytest.approx(
        wall_share("rate", 1e-4, tc), rel=0.03)
    assert wall_share("rate", 5e-3, tc) == 1.0
    assert wall_share("paper", 1e-5, tc) == 1.0
    assert wall_share("rate", 1e-3, math.inf) == 0.0  # nothing moves, no gravity


def _run(comm: MPI.Comm, base: list[str], overrides: list[str]) -> list[dict]:
    sim, rows = run_case(comm, "cases/dam_break_cfl.toml", [*base, *overrides])
    sim.destroy()
    return rows


def _sampled(rows: list[dict], key: str) -> np.ndarray:
    """Surge front or residual height (m) at t = 0.02, 0.04, ..., 0.28 s (before the
    front reaches the far wall)."""
    t = np.array([r["time"] for r in rows])
    return np.interp(np.arange(0.02, 0.281, 0.02), t, [r[key] for r in rows])


@pytest.mark.parametrize("scheme", ["rate", "paper"])
def test_smaller_step_does_not_change_the_front_or_height(comm: MPI.Comm, scheme: str
                                                          ) -> None:
    """a/h = 10 dam break to t = 0.3 s at CFL 1 and CFL 0.2: with the default scheme the
    fronts agree to 0.5% on average (measured 0.21%; 0.12% with the constant P2G) and the
    residual heights to 1% (measured 0.43%; 0.71% with the constant P2G; 2.29% while the
    wall faces removed the particles' wall-relative velocity in full at every step and
    beta ramped to 1 near them, docs/method.md sections 2 and 6); with the paper's
    per-step blend the smaller step damps more and the fronts part by more than 1%
    (measured 2.0%), so the bound on "rate" fails for "paper"."""
    runs = [_run(comm, COARSE_DAM, [f"time.cfl={c}", f"method.scheme={scheme}"])
            for c in (1, 0.2)]

    def diff(key: str) -> float:
        a, b = (_sampled(r, key) for r in runs)
        return float(np.mean(np.abs(a - b) / b))

    if scheme == "rate":
        assert diff("front") <= 0.005, diff("front")
        assert diff("height") <= 0.01, diff("height")
    else:
        assert diff("front") >= 0.01, diff("front")


DAM_20 = ["grid.cell_size=0.0073", "particles.spacing=0.0073", "time.end=0.37",
          "time.cfl=0.5", "output.timeseries_interval=0.005", "output.interval=0",
          "method.pressure_band=4", "pressure.solver=direct"]


@pytest.mark.parametrize("scheme", ["rate", "paper"])
def test_interior_density_stays_within_one_percent(comm: MPI.Comm, scheme: str) -> None:
    """The dam break at a/h = 20, CFL 0.5, to tau = 3 (0.37 s): the mean interior density
    (P2G mass over a full cell's) stays within 1% of the fluid's with the default scheme
    (measured: 0.9997-1.0045); the paper's move x += dt v compresses the particles by
    O(dt) per unit time (measured: up to 1.025), which the midpoint-corrected move of
    "rate" removes (docs/method.md section 6)."""
    rows = _run(comm, DAM_20, [f"method.scheme={scheme}"])
    dens = np.array([r["interior_density"] for r in rows])
    dens = dens[np.isfinite(dens)]
    assert dens.size > 0.5 * len(rows)
    worst = float(np.max(np.abs(dens - 1.0)))
    if scheme == "rate":
        assert worst <= 0.01, (dens.min(), dens.max())
    else:
        assert worst > 0.01, (dens.min(), dens.max())


# the affine P2G's long-run instability (docs/convergence.md, "Not done yet"): strict, so
# that a fix shows as a failure to update this mark
AFFINE_LONG_RUN = pytest.mark.xfail(strict=True, reason="with the affine P2G a sloshing "
                                    "tank compresses and gains kinetic energy after ~3 s")


@pytest.mark.parametrize("affine", [pytest.param(True, marks=AFFINE_LONG_RUN), False])
def test_standing_wave_keeps_its_volume_over_eleven_periods(comm: MPI.Comm, affine: bool
                                                            ) -> None:
    """cases/standing_wave.toml at 20 cells of depth for 6 s (11 periods): the interior
    density stays within 1% of the fluid's and the kinetic energy below the largest of
    its first period. With the affine P2G (the default) the particles compress (1.019 at
    4-5 s, 1.055 at 10 s) and the kinetic energy grows (0.064 J at 4-5 s against 0.014 J
    in the first period); with the constant P2G the wave decays (0.0045 J at 8-9 s) and
    the density stays at 1.001-1.002."""
    sim, rows = run_case(comm, "cases/standing_wave.toml",
                         ["grid.cell_size=0.005", "time.end=6.0", "output.interval=0",
                          "output.timeseries_interval=0.02",
                          f"method.affine_p2g={str(affine).lower()}"])
    sim.destroy()
    t = np.array([r["time"] for r in rows])
    ke = np.array([r["kinetic_energy"] for r in rows])
    dens = np.array([r["interior_density"] for r in rows])
    period = 0.5288  # linear theory (docs/validation.md)
    assert np.nanmax(np.abs(dens - 1.0)) <= 0.01, np.nanmax(dens)
    assert ke[t > period].max() <= ke[t <= period].max(), (ke[t <= period].max(), ke.max())


def test_fast_dam_break_needs_no_hand_set_step_cap(comm: MPI.Comm) -> None:
    """cases/dam_break_fast.toml (4 x 4 particles per cell) runs with no time.dt_max: the
    SPH and particle CFL limits bind, and the run is stable (energy never grows). With the
    SPH limit relaxed 4-fold the same run fails: the limit is what keeps it stable."""
    sim, rows = run_case(comm, "cases/dam_break_fast.toml",
                         ["time.end=0.4", "output.interval=0"])
    assert not math.isfinite(sim.case.time.dt_max)
    bound = set(sim.dt_limit_steps)
    sim.destroy()
    assert bound & {"sph", "cfl_particles"}, bound
    e = np.array([r["kinetic_energy"] + r["potential_energy"] for r in rows])
    assert np.all(e <= e[0] + 1e-9 * abs(e[0]))


def _steps_to_end(sim: Simulation, t0: float) -> list[float]:
    """The steps choose_dt takes from t0 (s) to time.end, the state held fixed."""
    sim.loop.t = t0
    steps = []
    while sim.loop.t < sim.case.time.end:
        steps.append(sim.choose_dt())
        sim.loop.t += steps[-1]
    return steps


def test_the_last_steps_share_the_time_left_evenly(comm: MPI.Comm) -> None:
    """Under a CFL step the run ends on time.end without a sliver step: within END_STEPS
    (10) steps of the end the steps divide what is left evenly, so none is more than 10%
    below the limit. (Before, 12.05 limits before the end gave 12 full steps and one of
    0.05: the projection's pressure then jumps with the step's ratio to the one before.)
    A fixed time.dt keeps its steps."""
    case = load_case(ROOT / "cases/hydrostatic.toml", ["time.end=1.0"])
    sim = Simulation(case, comm)
    limit = sim.choose_dt()  # the state does not change here: neither does the limit
    steps = _steps_to_end(sim, case.time.end - 12.05 * limit)
    sim.destroy()
    assert sim.loop.t == pytest.approx(case.time.end, abs=1e-15)
    assert len(steps) == 13, steps
    assert min(steps) >= 0.9 * limit and max(steps) <= limit, (steps, limit)
    assert max(steps[3:]) - min(steps[3:]) < 1e-12 * limit, steps
    fixed = Simulation(load_case(ROOT / "cases/hydrostatic.toml",
                                 ["time.end=1.0", "time.dt=0.01"]), comm)
    steps = _steps_to_end(fixed, 1.0 - 0.0305)
    fixed.destroy()
    assert steps[:3] == [0.01] * 3 and steps[3] == pytest.approx(5e-4), steps


def test_relaxed_sph_limit_blows_up(comm: MPI.Comm, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same run with SPH_SAFETY x 4 and the particle CFL out of the way (time.cfl = 4):
    the explicit SPH term is then unstable and the run stops."""
    monkeypatch.setattr(simulation_module, "SPH_SAFETY", 4 * simulation_module.SPH_SAFETY)
    case = load_case(ROOT / "cases/dam_break_fast.toml",
                     ["time.end=0.4", "output.interval=0", "time.cfl=4"])
    sim = Simulation(case, comm, Rows())
    with pytest.raises(SimulationError):
        sim.run(progress=False)
    sim.destroy()


STILL_TANK = ["grid.cell_size=0.01", "time.end=1.0", "output.timeseries_interval=0.02",
              "probes.bottom_centre=[0.1, 0.005]"]


# 3 x 3 and 4 x 4 run on one rank only: they test the kernels at those densities; the
# decomposition of still water is tested across 1-8 ranks in test_ranks.py
@pytest.mark.parametrize("per_cell", [1, 2, pytest.param(3, marks=pytest.mark.serial_only),
                                      pytest.param(4, marks=pytest.mark.serial_only)])
def test_still_water_at_any_particles_per_cell(comm: MPI.Comm, per_cell: int) -> None:
    """The hydrostatic tank (h = 1 cm: 20 x 30 cells, 0.2 m deep) with 1 x 1 to 4 x 4
    particles per cell, 1 s, the default pressure fit radius (2 cells): the bottom pressure
    within 1% of hydrostatics and the largest speed below STILL_BOUND after the start-up."""
    sim, rows = run_case(comm, "cases/hydrostatic.toml",
                         [*STILL_TANK, f"particles.spacing={0.01 / per_cell!r}"])
    sim.destroy()
    rho, g, H = 1000.0, 9.8, 0.2
    expected = rho * g * (H - 0.005) + 1e-3 * rho * g * (0.3 - H)
    for r in rows[1:]:
        assert abs(r["p_bottom_centre"] - expected) <= 0.01 * expected
    late = max(r["max_speed"] for r in rows if r["time"] >= 0.3)
    assert late <= STILL_BOUND, late


@pytest.mark.serial_only  # as the 4 x 4 case above
def test_still_water_needs_the_fit_radius_in_cells(comm: MPI.Comm) -> None:
    """The same tank at 4 x 4 per cell with a fit radius of 1 cell leaves the lattice
    (measured: 2.4e-2 to 3.1e-2 m/s over 0.3-0.4 s, 0.35 m/s by 0.9 s; the paper's
    reading, 0.675 cells, stops with energy growth at 0.18 s): the 2-cell default is what
    keeps it still. 0.4 s is enough to show it (CI time)."""
    sim, rows = run_case(comm, "cases/hydrostatic.toml",
                         [*STILL_TANK, "particles.spacing=0.0025",
                          "method.pressure_fit_radius=1", "time.end=0.4"])
    sim.destroy()
    assert max(r["max_speed"] for r in rows if r["time"] >= 0.3) > STILL_BOUND


# m/s: 0.07% of sqrt(g H) = 1.4 m/s; measured after 0.3 s: 9.9e-5 (1 x 1), 1.7e-4 (2 x 2),
# 3.4e-4 (3 x 3), 3.9e-4 m/s (4 x 4). With the wall faces' prescribed velocity as the SPH
# velocity's base (not their own v^n + dt g, docs/method.md section 6) the bottom row at
# 2 x 2 and 4 x 4 bounced: 1.2e-3 and 1.5e-3 m/s
STILL_BOUND = 1e-3
