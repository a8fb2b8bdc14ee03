"""The pressure-solver registry (gimp_par/config/pressure_solvers.py) is the one owner of the
solvers' facts: case validation accepts every entry and nothing else, PressureOptions pushes
its option set, and the run's printout, the benchmark's table and the solver's replicated
block read its label, set-up name and flag from it (patched entries show through).

In process, at any rank count.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
from helpers import ROOT, advance
from mpi4py import MPI
from petsc4py import PETSc

from gimp_par.config import pressure_solvers
from gimp_par.config.case import load_case
from gimp_par.config.model import PETSC_PREFIX
from gimp_par.config.pressure_solvers import AUTO, CHOICES, DEFAULT, SOLVERS, solver_kind
from gimp_par.errors import CaseError
from gimp_par.method.pressure import PressureOptions
from gimp_par.run.simulation import Simulation
from gimp_par.tools import bench

OPEN = ROOT / "cases/dam_break_cfl.toml"  # an open top
CLOSED = ROOT / "cases/free_fall.toml"
COARSE = ["grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.3"]


def test_registry_names_the_choices() -> None:
    """The entries are keyed by their names; "auto" is a choice but no solver, and the
    default is an entry."""
    assert all(name == kind.name for name, kind in SOLVERS.items())
    assert CHOICES == (AUTO, *SOLVERS) and AUTO not in SOLVERS
    assert solver_kind(DEFAULT) is SOLVERS[DEFAULT]
    assert all(kind.options and kind.label and kind.setup for kind in SOLVERS.values())
    with pytest.raises(ValueError, match="unknown pressure solver 'lu'"):
        solver_kind("lu")


@pytest.mark.parametrize("name", list(SOLVERS))
def test_every_solver_is_accepted_and_its_constraints_apply(name: str) -> None:
    """Case validation accepts every entry in an open tank; in a closed tank an entry is
    refused exactly when it has a closed-tank constraint, with that text."""
    kind = SOLVERS[name]
    assert load_case(OPEN, [f"pressure.solver={name}"]).pressure.solver == name
    if kind.closed_tank:
        with pytest.raises(CaseError) as e:
            load_case(CLOSED, [f"pressure.solver={name}"])
        assert (e.value.key, e.value.value, e.value.allowed) == (
            "pressure.solver", name, kind.closed_tank)
    else:
        assert load_case(CLOSED, [f"pressure.solver={name}"]).pressure.solver == name


def test_unknown_solver_is_refused_in_one_line() -> None:
    """A name outside the registry is a one-line CaseError naming the key, the value and
    every choice, from the registry."""
    with pytest.raises(CaseError) as e:
        load_case(OPEN, ["pressure.solver=lu"])
    allowed = "must be one of " + ", ".join(f'"{c}"' for c in CHOICES)
    assert str(e.value) == f"pressure.solver = 'lu': {allowed}"
    assert "\n" not in str(e.value)


def pressure_options_in_petsc() -> dict[str, str]:
    """The `pressure_` options in PETSc's database (names without the prefix)."""
    return {k[len(PETSC_PREFIX):]: str(v) for k, v in PETSc.Options().getAll().items()
            if k.startswith(PETSC_PREFIX)}


@pytest.mark.parametrize("name", list(SOLVERS))
def test_options_are_the_registry_set_while_pushed_and_gone_after(name: str) -> None:
    """PressureOptions puts exactly the entry's option set under the prefix, the case's
    options on top, only inside `pushed()`; the database is as before after it."""
    before = pressure_options_in_petsc()
    options = PressureOptions((("ksp_rtol", "1e-10"),), name)
    with options.pushed():
        pushed = pressure_options_in_petsc()
    want = {**dict(SOLVERS[name].options), "ksp_rtol": "1e-10"}
    assert {k: pushed[k] for k in want} == want and set(pushed) == set(want) | set(before)
    assert options.user() == {"ksp_rtol"} | set(before)
    assert pressure_options_in_petsc() == before


def test_a_run_leaves_no_options_behind_and_the_next_gets_its_own(comm: MPI.Comm) -> None:
    """A direct-solver run and then a GAMG run in one process: nothing of the first stays
    in PETSc's database (not even without destroy), and the second's KSP is GAMG's."""
    before = pressure_options_in_petsc()
    first = Simulation(load_case(OPEN, [*COARSE, "pressure.solver=direct"]), comm)
    advance(first, 2)
    assert pressure_options_in_petsc() == before
    second = Simulation(load_case(OPEN, [*COARSE, "pressure.solver=gamg",
                                         "method.pressure_band=0"]), comm)
    try:
        advance(second, 2)
        assert second.solver.ksp.getPC().getType() == "gamg"
        assert pressure_options_in_petsc() == before
    finally:
        first.destroy()
        second.destroy()


@pytest.mark.parametrize("name", list(SOLVERS))
def test_printout_and_replication_come_from_the_registry(
        comm: MPI.Comm, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """The run's "models:" line carries the entry's label and the solver's block is
    replicated as the entry says: a patched entry shows through."""
    kind = SOLVERS[name]
    monkeypatch.setitem(SOLVERS, name, dataclasses.replace(kind, label=f"label of {name}"))
    case = load_case(OPEN, [*COARSE, f"pressure.solver={name}"])
    sim = Simulation(case, comm)
    try:
        on, _ = sim.modelled_terms()
        assert any(f"(label of {name}, band of" in term for term in on)
        assert sim.solver.replicated is kind.replicated
    finally:
        sim.destroy()


def test_bench_table_names_the_registry_setup(
        comm: MPI.Comm, monkeypatch: pytest.MonkeyPatch) -> None:
    """The benchmark's table names each entry's set-up as the registry says (a record
    without a solver is the default's)."""
    r = bench.run_benchmark(load_case(OPEN, COARSE[:2]), comm, steps=1, warmup=1)
    for name, kind in list(SOLVERS.items()):
        monkeypatch.setitem(SOLVERS, name, dataclasses.replace(kind, setup=f"setup of {name}"))
        r["pressure_solver"] = name
        assert f"  solve: setup of {name}" in bench.format_table(r)
    del r["pressure_solver"]
    assert f"  solve: setup of {DEFAULT}" in bench.format_table(r)


@pytest.mark.serial_only
def test_registry_and_case_import_no_mpi() -> None:
    """case.py stays MPI-free with the registry it reads."""
    code = ("import sys, gimp_par.config.case, gimp_par.config.pressure_solvers; "
            "assert not {'mpi4py', 'petsc4py'} & set(sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
    assert pressure_solvers.__file__.startswith(str(ROOT))
