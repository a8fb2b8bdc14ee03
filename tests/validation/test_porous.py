"""The rigid porous medium (issue 22; docs/method.md, "Porous media").

- Drag spin-up: water falling from rest through a porous column (cases/porous_column.toml)
  follows u(t) = u_inf (1 - exp(-t / t_d)) within 1% at dt = t_d / 50, with an error of
  first order in dt; with the Forchheimer term it reaches the root of A u + B u^2 = g.
- Still water with porous zones whose edges cut the particle lattice and the free
  surface stays at rest: the SPH impulse's drag factor and the lattice-resolved face
  porosity are what keep it there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import POROUS_STILL, ROOT, Rows
from mpi4py import MPI

from gimp_par.config.case import load_case, parse_case
from gimp_par.run.simulation import Simulation
from gimp_par.tools import checks

G = 9.8
COLUMN = "cases/porous_column.toml"
N, K, NU = 0.4, 5.0e-9, 1.0e-6  # the column's porosity, permeability (m^2), nu (m^2/s)
A = N * NU / K  # 1/s: the pore velocity's linear resistance
T_D = 1.0 / A   # s (no added mass)


def _column(comm: MPI.Comm, overrides: list[str]) -> dict:
    """The column's check (gimp_par.checks porous_column) on an in-memory run."""
    case = load_case(ROOT / COLUMN, overrides)
    out = Rows()
    Simulation(case, comm, out).run(progress=False)
    ts = {k: np.array([r[k] for r in out.rows], float) for k in out.rows[0]}
    return checks.porous_column(case, ts)


def test_darcy_spin_up_within_one_percent_first_order_in_dt(comm: MPI.Comm) -> None:
    fine, coarse = (_column(comm, [f"time.dt={dt}", "time.end=0.05"])
                    for dt in (2.5e-4, 5e-4))
    # the check's own exact curve, written out here once: u_inf = g / A, t_d = 1 / A
    assert fine["u_inf_m_s"] == pytest.approx(G / A) and fine["t_d_s"] == pytest.approx(T_D)
    errors = [r["figures"]["spin_up_error"][0] for r in (fine, coarse)]
    assert errors[0] < 0.01, errors
    assert 1.6 < errors[1] / errors[0] < 2.4, errors  # first order in dt


def test_forchheimer_steady_speed(comm: MPI.Comm) -> None:
    b = 2000.0  # 1/m
    bq = N * N * b
    u_inf = (-A + math.sqrt(A * A + 4.0 * bq * G)) / (2.0 * bq)
    r = _column(comm, [f"porous[0].forchheimer={b}", "time.dt=5e-4"])
    assert r["u_inf_m_s"] == pytest.approx(u_inf)
    assert r["figures"]["steady_speed_error"][0] < 0.01, r




# the zone: rectangles through the surface and submerged, and polygons whose sloped
# sides cut the cells and the particle lattice anywhere (a triangle through the surface,
# a submerged trapezoid, a dam's cross-section, a zone widening upwards through the
# surface). Where a sloped side crosses the surface the faces' pore density must be the
# wet part's (kernels/porous.porous_faces): with the whole square's porosity the top row
# beside the triangle drifted at 1.16e-3 m/s, beside the widening zone 5.4e-3 m/s.
SHAPES = {
    "through_surface": "x = [0.063, 0.137]\ny = [0.0, 0.3]",
    "submerged": "x = [0.063, 0.137]\ny = [0.0, 0.123]",
    "triangle_through_surface": "polygon = [[0.02, 0.0], [0.18, 0.0], [0.1, 0.3]]",
    "trapezoid_submerged": "polygon = [[0.03, 0.0], [0.17, 0.0], [0.12, 0.123], [0.08, 0.123]]",
    "widening_through_surface": "polygon = [[0.07, 0.0], [0.13, 0.0], [0.17, 0.3], [0.03, 0.3]]",
}


@pytest.mark.parametrize("shape", SHAPES)
def test_still_water_across_zone_edges(comm: MPI.Comm, shape: str) -> None:
    case = parse_case(POROUS_STILL.format(shape=SHAPES[shape]))
    out = Rows()
    sim = Simulation(case, comm, out)
    assert "porous media (1 zone: darcy-forchheimer)" in sim.modelled_terms()[0]
    sim.run(progress=False)
    late = [r["max_speed"] for r in out.rows if r["time"] > 0.2]
    # 1e-3 m/s: 0.07% of sqrt(g H), the bound of the clear tank's stillness tests
    assert max(late) < 1e-3, max(late)
    assert abs(out.rows[-1]["interior_density"] - 1.0) < 0.01


def test_nothing_porous_without_zones(comm: MPI.Comm) -> None:
    sim = Simulation(load_case(ROOT / "cases/hydrostatic.toml"), comm)
    assert sim.porous is None and sim.solver.porous is None and sim.stepper.porous is None
    assert "porous media" in sim.modelled_terms()[1]
    sim.destroy()


def test_falling_head_drains_at_darcys_rate(comm: MPI.Comm) -> None:
    """cases/porous_falling_head.toml at h = 1 cm: the head falls as exp(-K t / L)
    within 1.5%, half the issue's 3% (0.75% here; 2.5% with the SPH radius fixed in
    clear-water spacings instead of each particle's own, docs/method.md "The SPH radius
    in a zone"; 5.5% when a face across the sample's top edge averaged the resistance by
    fluid mass instead of in series: kernels/porous.face_resistance)."""
    case = load_case(ROOT / "cases/porous_falling_head.toml",
                     ["grid.cell_size=0.01", "particles.spacing=0.005"])
    out = Rows()
    Simulation(case, comm, out).run(progress=False)
    ts = {k: np.array([r[k] for r in out.rows], float) for k in out.rows[0]}
    r = checks.porous_falling_head(case, ts)
    assert r["K_over_L_per_s"] == pytest.approx(G * K / NU / 0.1)
    assert r["figures"]["rate_error"][0] < 0.015, r


def test_the_rectangle_checks_refuse_a_polygonal_zone() -> None:
    """The falling head's column and Dupuit's dam are rectangles: a polygonal zone gets
    one line naming porous[0].polygon, before anything is read."""
    from gimp_par.errors import CaseError
    from gimp_par.tools import seepage

    text = POROUS_STILL.format(shape="polygon = [[0.02, 0.0], [0.18, 0.0], [0.1, 0.3]]").replace(
        "forchheimer = 1000.0\n", "")
    case = parse_case(text)
    for check in (lambda: checks.porous_falling_head(case, {}),
                  lambda: seepage.dam_zone(case)):
        with pytest.raises(CaseError) as info:
            check()
        assert info.value.key == "porous[0].polygon"
        assert "needs a rectangular zone" in str(info.value) and "\n" not in str(info.value)
