"""Same case, any rank count: two runs on one rank count are the same (bit for bit where
the solver is, tests/helpers.py), and a run on all ranks agrees with the same case run on
rank 0 alone (MPI.COMM_SELF), particle by particle (matched by id). CI runs this file on
1, 2 and 4 ranks (a 2 x 2 process grid); docs/performance.md gives the figures on 3 and 8."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import ROOT, THROUGH, advance, assert_same_particles, bit_reproducible
from mpi4py import MPI

from gimp_par.case import load_case, parse_case
from gimp_par.simulation import Simulation

# the coarse dam break with a band (tests/test_band.py's), the hydrostatic tank wider
# than tall (every rank cut crosses still water), the inflow/outflow channel
CASES = {
    "dam_break": (ROOT / "cases/dam_break_cfl.toml",
                  ["grid.cell_size=0.0146", "particles.spacing=0.0146",
                   "method.pressure_band=3"]),
    "still_water": (ROOT / "cases/hydrostatic.toml",
                    ["tank.width=0.4", "tank.height=0.2", "fluid.blocks[0].x=[0.0, 0.4]",
                     "fluid.blocks[0].y=[0.0, 0.12]", "grid.cell_size=0.01"]),
    "channel": (THROUGH, []),
}
STEPS = 30
# Agreement across rank counts: the KSP's reductions sum in another order, so the
# pressure differs at its tolerance (rtol 1e-8 of the right-hand side) and the particles
# by what that moves them. Measured on 2, 3, 4 and 8 ranks (docs/performance.md).
ACROSS = {"x": 1e-7, "y": 1e-7, "u": 1e-5, "v": 1e-5}  # m, m/s


def _load(name: str, solver: str):
    src, overrides = CASES[name]
    overrides = [*overrides, f"pressure.solver={solver}"]
    if isinstance(src, str):
        return parse_case(src, "<through>", overrides)
    return load_case(src, overrides)


def _run(case, comm: MPI.Comm, steps: int) -> Simulation:
    sim = Simulation(case, comm)
    advance(sim, steps)
    return sim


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
    a, b = _run(case, comm, STEPS), _run(case, comm, STEPS)
    exact = bit_reproducible(solver, a.grid.proc_sizes)
    assert_same_particles(a.parts.as_dict(), b.parts.as_dict(), exact, comm)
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
    sim = _run(case, comm, STEPS)
    everyone = _gathered(sim, comm)
    sim.destroy()
    bad = ""
    if comm.rank == 0:
        alone = _run(case, MPI.COMM_SELF, STEPS)
        one = _gathered(alone, MPI.COMM_SELF)
        alone.destroy()
        if not np.array_equal(one["gid"], everyone["gid"]):
            bad = f"particle ids differ ({one['gid'].size} against {everyone['gid'].size})"
        else:
            for key, bound in ACROSS.items():
                d = float(np.max(np.abs(one[key] - everyone[key])))
                if not d <= bound:
                    bad = f"{key}: {d:.3e} > {bound:.0e}"
                    break
            print(f"{name} {solver} on {comm.size} ranks: max |dx| "
                  f"{float(np.max(np.abs(one['x'] - everyone['x']))):.2e} m")
    bad = comm.bcast(bad, root=0)
    assert not bad, bad
