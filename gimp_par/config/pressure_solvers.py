"""The pressure solvers `pressure.solver` may name: one registry, the one owner of their facts.

Each entry says what the rest of the code needs to know about a solver: its PETSc
default options (under the `pressure_` prefix; method/pressure.PressureOptions), the
label of the run's printout, what its preconditioner set-up is called in the benchmark's
report, whether its block is replicated on every rank (a direct factorisation, with its
memory check), and whether it refuses a closed tank. config/schema.py and config/case.py
validate against it; method/pressure.py, run/simulation.py, run/cli.py and tools/bench.py
read from it; `"auto"` (AUTO) is not a solver but the run's choice of one
(pressure.choose_solver).

Pure Python, no MPI or PETSc: the config layer (MPI-free) imports it.
"""

from __future__ import annotations

from dataclasses import dataclass

Options = tuple[tuple[str, str], ...]


@dataclass(frozen=True, slots=True)
class SolverKind:
    """One pressure solver: its name in a case file and the facts the code reads of it.

    options: the PETSc option set `(name, value)` without dash and prefix (the case's
    `pressure.petsc_options` go on top); label: the solve in the run's "models:" line;
    setup: its PCSetUp in the benchmark's report; replicated: every rank gathers and
    factors the whole block itself (memory-checked, pressure.direct_solve_too_big);
    closed_tank: why a closed tank (no open side, no outflow) is refused, or "" if it is
    not.
    """

    name: str
    options: Options
    label: str
    setup: str
    replicated: bool = False
    closed_tank: str = ""


# GAMG's levels smoothed by one local symmetric SOR sweep (Richardson), not by PETSc's
# default Chebyshev/Jacobi: no eigenvalue estimate per set-up, which halves the set-up;
# measured solve per step -29% (a/h 80, 4 x 4 per cell), -20% (a/h 160), -18% (the
# paper's case on 2 ranks) at the same tolerance (docs/performance.md)
GAMG = SolverKind(
    name="gamg",
    options=(("ksp_type", "cg"), ("pc_type", "gamg"), ("ksp_rtol", "1e-8"),
             ("mg_levels_ksp_type", "richardson"), ("mg_levels_pc_type", "sor"),
             ("mg_levels_ksp_max_it", "1")),
    label="CG+GAMG",
    setup="GAMG set-up",
)
# A sparse Cholesky factorisation of the whole system, gathered on every rank
# (pressure.py: two all-gathers per step) with its rows in the order of nested dissection
# or quotient minimum degree, whichever fills the factor less (counted from the pattern
# at each build), applied once by Richardson; the true residual is still checked against
# ksp_rtol (a second application if needed, else the fallback). From a zero initial
# guess: the last step's pressure buys nothing here, and at a density contrast of 1e8 its
# residual can exceed the divergence tolerance (1e5 |b|) on a third of the steps
# (tests/method/test_extremes.py). Its set-up grows like n^1.5, so it pays only below about 10^4
# unknowns (the band of the paper's case: 1.7 against 2.7 ms per step on 2 ranks; the
# whole 160 x 160 tank: 16.8 against 10.5 ms; docs/performance.md)
DIRECT = SolverKind(
    name="direct",
    options=(("ksp_type", "richardson"), ("ksp_max_it", "2"),
             ("ksp_norm_type", "unpreconditioned"), ("ksp_rtol", "1e-8"),
             ("ksp_initial_guess_nonzero", "false"),
             ("pc_type", "cholesky")),
    label="sparse Cholesky",
    setup="factorisation",
    replicated=True,
    closed_tank="needs an open side or an outflow (a closed tank's pressure matrix is "
                "singular, constant pressures being its null space, and has no Cholesky "
                f'factor); use "{GAMG.name}"',
)

# every solver by name, in the order the schema lists them
SOLVERS: dict[str, SolverKind] = {k.name: k for k in (GAMG, DIRECT)}
# `pressure.solver = "auto"`: the run picks a solver (pressure.choose_solver)
AUTO = "auto"
# what `pressure.solver` may say
CHOICES = (AUTO, *SOLVERS)
# the solver make_pressure_solver or PressureOptions gets when none is named
DEFAULT = GAMG.name


def solver_kind(name: str) -> SolverKind:
    """The registry's entry for `name` (a key of SOLVERS, "auto" already resolved)."""
    try:
        return SOLVERS[name]
    except KeyError:
        raise ValueError(f"unknown pressure solver {name!r}: one of {', '.join(SOLVERS)}"
                         f" (\"{AUTO}\" is resolved by pressure.choose_solver)") from None
