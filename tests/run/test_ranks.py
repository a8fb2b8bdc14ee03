"""Same case, any rank count: two runs on one rank count are the same (bit for bit where
the solver is, tests/helpers.py), and a run on all ranks agrees with the same case run on
rank 0 alone (MPI.COMM_SELF), particle by particle (matched by id) and in its time series
(front, height, energies, probe pressures after every step). CI runs this file on 1, 2,
3 and 4 ranks (3 x 1 and 2 x 2 process grids); docs/performance.md gives the figures on 8."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    POROUS_DAM,
    POROUS_POLYGON,
    ROOT,
    THROUGH,
    advance,
    assert_same_particles,
    bit_reproducible,
)
from mpi4py import MPI

from gimp_par.config.case import load_case, parse_case
from gimp_par.run.handlers import timeseries_row
from gimp_par.run.simulation import Simulation

# the coarse dam break with a band (tests/method/test_band.py's), the hydrostatic tank wider
# than tall (every rank cut crosses still water), the inflow/outflow channel
CASES = {
    "dam_break": (ROOT / "cases/dam_break_cfl.toml",
                  ["grid.cell_size=0.0146", "particles.spacing=0.0146",
                   "method.pressure_band=3"]),
    "still_water": (ROOT / "cases/hydrostatic.toml",
                    ["tank.width=0.4", "tank.height=0.2", "fluid.blocks[0].x=[0.0, 0.4]",
                     "fluid.blocks[0].y=[0.0, 0.12]", "grid.cell_size=0.01"]),
    "channel": (THROUGH, []),
    "obstacle_corner": ("""
name = "obstacle_corner"
[tank]
width = 0.4
height = 0.4
[tank.walls]
top = "open"
[grid]
cell_size = 0.01
[[fluid.blocks]]
x = [0.05, 0.35]
y = [0.26, 0.36]
[[obstacles]]
x = [0.15, 0.25]   # around (0.2, 0.2): the corner of the 2 x 2 and 4 x 2 even splits
y = [0.15, 0.25]
[parallel]
load_balance = "cells"
[time]
end = 1.0
cfl = 0.5
[probes]
on_obstacle = [0.2, 0.25]    # its top face, at the corner
beside = [0.1, 0.2]
""", []),
    # a dam break into a porous zone (Jensen et al.'s crushed rock) that every even split
    # cuts: at x = 0.2 (2 x 1, 2 x 2), x = 0.13 and 0.27 (3 x 1), y = 0.1 (2 x 2)
    "porous_dam": (POROUS_DAM, []),
    # the same with a trapezoidal zone (a rubble mound) whose sloped sides the splits cut
    "porous_polygon": (POROUS_POLYGON, []),
}
# the time series compared across rank counts: the dam break's with probes in the water
# and on the left wall, the still tank's on the bottom at a rank border
PROBES = {
    "dam_break": ["probes.in_column=[0.05, 0.02]", "probes.left_wall=[0.0, 0.1]"],
    "still_water": ["probes.bottom_mid=[0.2, 0.005]"],
}
STEPS = 30
# Agreement across rank counts: the KSP's reductions sum in another order, so the
# pressure differs at its tolerance (rtol 1e-8 of the right-hand side) and the particles
# by what that moves them. Measured on 2, 3, 4 and 8 ranks (docs/performance.md).
ACROSS = {"x": 1e-7, "y": 1e-7, "u": 1e-5, "v": 1e-5}  # m, m/s


def _load(name: str, solver: str):
    src, overrides = CASES[name]
    overrides = [*overrides, *PROBES.get(name, []), f"pressure.solver={solver}"]
    if isinstance(src, str):
        return parse_case(src, f"<{name}>", overrides)
    return load_case(src, overrides)


# time-series columns compared across rank counts, with their bounds: positions as the
# particles' (ACROSS), energies and probe pressures relative to their scale
SERIES = ("front", "height", "kinetic_energy", "potential_energy")


def _run(case, comm: MPI.Comm, steps: int) -> tuple[Simulation, list[dict]]:
    """The case on `comm` for `steps` steps, and its time-series row after each."""
    sim = Simulation(case, comm)
    rows = []
    for _ in range(steps):
        advance(sim, 1)
        rows.append(timeseries_row(sim, 0.0))
    return sim, rows


def _particle_mismatch(one: dict, every: dict) -> str:
    """The first particle field that differs beyond ACROSS ("" if none), ids first."""
    if not np.array_equal(one["gid"], every["gid"]):
        return f"particle ids differ ({one['gid'].size} against {every['gid'].size})"
    for key, bound in ACROSS.items():
        d = float(np.max(np.abs(one[key] - every[key])))
        if not d <= bound:
            return f"{key}: {d:.3e} > {bound:.0e}"
    return ""


def _series_mismatch(one: list[dict], every: list[dict]) -> str:
    """The first time-series value that differs beyond its bound ("" if none)."""
    keys = [k for k in one[0] if k.startswith("p_")] + list(SERIES)
    for key in keys:
        a = np.array([r[key] for r in one], float)
        b = np.array([r[key] for r in every], float)
        if key in ("front", "height"):
            bound = ACROSS["x"]
        else:  # J/m or Pa: the solver tolerance relative to the largest value
            bound = 1e-6 * max(float(np.abs(a).max()), 1.0)
        d = float(np.max(np.abs(a - b)))
        if not d <= bound:
            return f"time series {key}: {d:.3e} > {bound:.1e}"
    return ""


def _gathered(sim: Simulation, comm: MPI.Comm) -> dict[str, np.ndarray] | None:
    """The particles of all ranks on rank 0, sorted by id (None elsewhere)."""
    mine = sim.parts.as_dict()
    parts = comm.gather({k: mine[k] for k in ("gid", "x", "y", "u", "v", "p")}, root=0)
    if comm.rank != 0:
        return None
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.argsort(out["gid"], kind="stable")
    return {k: v[order] for k, v in out.items()}


@pytest.mark.parametrize("solver", ["gamg", "direct"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_two_runs_are_the_same(comm: MPI.Comm, name: str, solver: str) -> None:
    """Determinism: the same case twice on this rank count, STEPS steps."""
    case = _load(name, solver)
    (a, rows_a), (b, rows_b) = _run(case, comm, STEPS), _run(case, comm, STEPS)
    exact = bit_reproducible(solver, a.grid.proc_sizes)
    assert_same_particles(a.parts.as_dict(), b.parts.as_dict(), exact, comm)
    if exact:  # every column of every row (NaN where a row has no value)
        for key in rows_a[0]:
            assert np.array_equal([r[key] for r in rows_a], [r[key] for r in rows_b],
                                  equal_nan=True), key
    a.destroy()
    b.destroy()


@pytest.mark.parametrize("solver", ["gamg", "direct"])
@pytest.mark.parametrize("name", sorted(CASES))
def test_all_ranks_agree_with_one(comm: MPI.Comm, name: str, solver: str) -> None:
    """The case on every rank against the case on rank 0 alone: the same particles (ids)
    within ACROSS after STEPS steps."""
    if comm.size == 1:
        pytest.skip("needs more than one rank")
    case = _load(name, solver)
    sim, rows = _run(case, comm, STEPS)
    everyone = _gathered(sim, comm)
    sim.destroy()
    bad = ""
    if comm.rank == 0:
        alone, rows_alone = _run(case, MPI.COMM_SELF, STEPS)
        one = _gathered(alone, MPI.COMM_SELF)
        alone.destroy()
        bad = _series_mismatch(rows_alone, rows) or _particle_mismatch(one, everyone)
        if not bad:
            probes = [k for k in rows[0] if k.startswith("p_")]
            dp = max([abs(a[k] - b[k]) for a, b in zip(rows_alone, rows, strict=True)
                      for k in probes], default=0.0)
            dfront = max(abs(a["front"] - b["front"]) for a, b in zip(rows_alone, rows,
                                                                      strict=True))
            print(f"{name} {solver} on {comm.size} ranks: max |dx| "
                  f"{float(np.max(np.abs(one['x'] - everyone['x']))):.2e} m, front "
                  f"{dfront:.2e} m, probes {dp:.2e} Pa")
    bad = comm.bcast(bad, root=0)
    assert not bad, bad
