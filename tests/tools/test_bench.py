"""The step benchmark (gimp_par.tools.bench) in process, at any rank count; no timing thresholds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mpi4py import MPI
from petsc4py import PETSc

from gimp_par.config.case import load_case
from gimp_par.tools import bench

ROOT = Path(__file__).resolve().parents[2]
COARSE = ["--set", "grid.cell_size=0.0146", "--set", "particles.spacing=0.0146"]  # a/h = 10


def _numbers(tree: object, path: str = "") -> list[tuple[str, float]]:
    """Every number in a JSON tree with its dotted path."""
    if isinstance(tree, dict):
        return [x for k, v in tree.items() for x in _numbers(v, f"{path}.{k}")]
    if isinstance(tree, list):
        return [x for i, v in enumerate(tree) for x in _numbers(v, f"{path}[{i}]")]
    if isinstance(tree, bool) or not isinstance(tree, int | float):
        return []
    return [(path, float(tree))]


@pytest.mark.parametrize(
    ("name", "per_cell", "particles", "cells_x"),
    [
        ("dam_break_a40", 1, 3200, 160),
        ("dam_break_a80", 1, 12800, 320),
        ("dam_break_a160", 2, 204800, 640),
        ("dam_break_a320", 2, 819200, 1280),
    ],
)
def test_named_cases(name: str, per_cell: int, particles: int, cells_x: int) -> None:
    case = bench.build_case(name, per_cell)
    assert case.n_particles == particles
    assert (case.nx_cells, case.ny_cells) == (cells_x, cells_x)
    assert case.tank.width == pytest.approx(0.584)
    assert case.particles.per_cell == per_cell
    assert case.output.interval == 0.0
    assert case.time.end >= 100.0


def test_user_overrides_win_over_named_ones() -> None:
    case = bench.build_case("dam_break_a40", None, ["time.end=5.0"])
    assert case.time.end == 5.0
    file_case = bench.build_case(str(ROOT / "cases/dam_break_cfl.toml"), 2, COARSE[1::2])
    assert file_case.particles.per_cell == 2
    assert file_case.n_particles == 800


def test_main_writes_complete_json(shared_tmp: Path, comm: MPI.Comm) -> None:
    out = shared_tmp / "bench.json"
    argv = [str(ROOT / "cases/dam_break_cfl.toml"), *COARSE, "--steps", "5", "--warmup", "2"]
    argv += ["--json", str(out), "-pressure_ksp_rtol", "1e-7"]
    assert bench.main(argv) == 0
    r = json.loads(out.read_text())
    assert r["ranks"] == comm.Get_size()
    assert r["steps"] == 5 and r["warmup"] == 2
    assert r["particles"] == 200
    assert r["cells"] == 40 * 40
    assert r["argv"] == argv
    assert r["case_name"] == "dam_break_cfl"
    for phase in bench.PHASES:
        assert set(r["phases"][phase]) == {"s", "ms_per_step", "us_per_particle_step"}
    for key in ("pc_setup", "ksp_solve_minus_setup"):
        assert r["solve_split"][key]["ms_per_step"] >= 0.0
    assert r["solve_split"]["pc_setup_count"] >= 1  # the matrix changes every step
    assert r["ksp_iterations"]["mean"] > 0 and r["ksp_iterations"]["max"] > 0
    assert len(r["ksp_iterations"]["per_step"]) == 5
    mem = r["memory"]
    assert len(mem["peak_rss_mib_per_rank"]) == comm.Get_size()
    assert mem["peak_rss_mib_max"] > 0 and mem["bytes_per_particle"] > 0
    for path, value in _numbers(r):
        assert math.isfinite(value), path
        if not path.startswith((".argv", ".energy")):  # energies and their change: signed
            assert value >= 0.0, path
    assert r["energy"]["stable"] and r["energy"]["growth"] <= 0.05
    # the machine it ran on, with the calibration that compares machines
    assert r["machine"]["cpu"] and r["machine"]["numba_target"]
    assert r["machine"]["calibration_ms"] > 0 and r["machine"]["logical_cpus"] >= 1
    # the command-line PETSc option was used, and removed again afterwards
    assert r["petsc_options"]["pressure_ksp_rtol"] == "1e-7"
    assert not PETSc.Options().hasName("pressure_ksp_rtol")


def test_run_benchmark_is_collective_and_consistent(comm: MPI.Comm) -> None:
    case = load_case(ROOT / "cases/dam_break_cfl.toml", COARSE[1::2])
    r = bench.run_benchmark(case, comm, steps=3, warmup=1)
    assert r["steps"] == 3 and r["particles"] == 200
    same = comm.allgather((r["particles"], r["ksp_iterations"]["per_step"], r["phases"]))
    assert all(s == same[0] for s in same)  # reduced values: identical on every rank
    assert set(bench.PHASES) <= set(r["phases"])


def test_band_counts_its_unknowns_and_builds(comm: MPI.Comm) -> None:
    """With a pressure band the benchmark reports the rows solved and the band's builds;
    without one every cell is solved."""
    plain = load_case(ROOT / "cases/dam_break_cfl.toml",
                      [*COARSE[1::2], "method.pressure_band=0"])
    r = bench.run_benchmark(plain, comm, steps=3, warmup=1)
    assert r["pressure_unknowns"]["mean"] == 40 * 40 and r["pressure_unknowns"]["band_cells"] == 0
    banded = load_case(ROOT / "cases/dam_break_cfl.toml",
                       [*COARSE[1::2], "method.pressure_band=3"])
    r = bench.run_benchmark(banded, comm, steps=60, warmup=1)
    u = r["pressure_unknowns"]
    print(f"band 3: {u['mean']:.0f} of {u['of_cells']} cells, {u['band_builds']} builds")
    assert 200 < u["mean"] < 0.5 * 40 * 40  # the water's 200 cells and a ring around them
    assert 1 <= u["band_builds"] < 30  # one forced at step 50, others as the water moves
    assert "pressure band 3 cells" in bench.format_table(r)


def test_direct_solver_is_reported(comm: MPI.Comm) -> None:
    """With pressure.solver = "direct" the benchmark names it, labels the set-up as the
    factorisation, and every solve takes one iteration."""
    case = load_case(ROOT / "cases/dam_break_cfl.toml",
                     [*COARSE[1::2], "pressure.solver=direct"])
    r = bench.run_benchmark(case, comm, steps=3, warmup=1)
    assert r["pressure_solver"] == "direct"
    assert r["ksp_iterations"]["max"] == 1 and r["ksp_iterations"]["min"] == 1
    assert r["petsc_options"]["pressure_pc_type"] == "cholesky"
    assert sum(r["direct_orderings"].values()) >= 1
    assert set(r["direct_orderings"]) <= {"nd", "qmd"}
    table = bench.format_table(r)
    assert "solve: factorisation" in table and "GAMG set-up" not in table
    assert "fill-reducing ordering" in table


@pytest.mark.parametrize(
    "argv",
    [
        ["no_such_case.toml"],
        ["dam_break_a40", "--steps", "0"],
        ["dam_break_a40", "--per-cell", "5"],
        ["dam_break_a40", "--bogus"],
        ["dam_break_a40", "--set", "method.alpha=1.5"],
    ],
)
def test_bad_input_exits_2(argv: list[str]) -> None:
    assert bench.main(argv) == 2
