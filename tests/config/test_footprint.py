"""The memory estimate of a case (config/footprint.py), before anything is allocated."""

from __future__ import annotations

import pytest
from helpers import ROOT

from gimp_par.config import case as case_module
from gimp_par.config.case import load_case
from gimp_par.config.footprint import (
    BYTES_PER_CELL,
    BYTES_PER_PARTICLE,
    BYTES_PER_POROUS_CELL,
    MIB,
    direct_solve_bytes,
    footprint,
    process_grid,
    too_big,
)

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

CASE = ROOT / "cases/dam_break_cfl.toml"


def test_the_estimate_counts_the_rank_share_of_cells_and_particles() -> None:
    """Halving the cell size (same particles per cell) gives about 4x the cells and the
    particles; 4 ranks hold about a quarter each; the direct solve on the whole tank adds
    its replicated factor on every rank."""
    coarse = load_case(CASE, ["grid.cell_size=0.0073", "particles.spacing=0.00365"])
    fine = load_case(CASE, ["grid.cell_size=0.00365", "particles.spacing=0.001825"])
    a, b = footprint(coarse, 1), footprint(fine, 1)
    assert a.particle_bytes == BYTES_PER_PARTICLE * coarse.n_particles
    assert b.particles_per_rank == fine.n_particles == pytest.approx(4 * coarse.n_particles,
                                                                      rel=0.05)
    assert 3.5 < b.grid_bytes / a.grid_bytes < 4.0  # the ghost layers are a fixed width
    q = footprint(fine, 4)
    assert process_grid(4, fine.nx_cells, fine.ny_cells) == (2, 2)
    assert q.cells_per_rank * BYTES_PER_CELL == q.grid_bytes
    assert 0.25 < q.grid_bytes / b.grid_bytes < 0.3 and q.solver_bytes == 0
    direct = load_case(CASE, ["grid.cell_size=0.0073", "particles.spacing=0.00365",
                              "pressure.solver=direct", "method.pressure_band=0"])
    d = footprint(direct, 2)
    assert d.solver_bytes == direct_solve_bytes(direct.nx_cells * direct.ny_cells) > 0
    assert d.total_bytes == d.grid_bytes + d.particle_bytes + d.solver_bytes


def test_too_big_names_the_estimate_and_the_machine() -> None:
    fp = footprint(load_case(CASE), 2)
    assert too_big(fp, fp.total_bytes) is None
    why = too_big(fp, fp.total_bytes - 1)
    assert why is not None and f"{fp.total_bytes / MIB:.4g} MiB per rank on 2 rank(s)" in why


def test_the_case_command_prints_the_estimate(capsys: pytest.CaptureFixture) -> None:
    assert case_module.main([str(CASE), "--ranks", "2"]) == 0
    out = capsys.readouterr().out
    assert "memory about" in out and "per rank on 2 rank(s)" in out


def test_porous_zones_add_nine_float64_grid_fields_per_cell() -> None:
    """A case with porous zones holds 72 bytes more per cell of the same box (the porous
    grid fields), on any number of ranks; without zones, nothing more."""
    plain = load_case(CASE, ["grid.cell_size=0.0073", "particles.spacing=0.00365"])
    zoned = load_case(CASE, ["grid.cell_size=0.0073", "particles.spacing=0.00365",
                             "fluid.viscosity=1e-3",
                             'porous=[{x = [0.3, 0.584], y = [0, 0.1], porosity = 0.49, '
                             'closure = "ergun", d50 = 0.0159}]'])
    assert BYTES_PER_POROUS_CELL == 9 * 8 and plain.porous == () and len(zoned.porous) == 1
    for ranks in (1, 2, 4):
        a, b = footprint(plain, ranks), footprint(zoned, ranks)
        assert a.cells_per_rank == b.cells_per_rank
        assert a.grid_bytes == BYTES_PER_CELL * a.cells_per_rank
        assert b.grid_bytes == (BYTES_PER_CELL + 72) * b.cells_per_rank
        assert b.total_bytes - a.total_bytes == 72 * a.cells_per_rank
