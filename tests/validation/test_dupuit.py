"""Steady seepage through a rectangular porous dam (issue 22, validation 3;
cases/dupuit_dam.toml, `python -m gimp_par.checks dupuit_dam`, docs/validation.md).

The case at h = 1 cm (2 x 2 particles per cell) for 14 s, the check's window its second
half. The discharge is within the check's 3% of Charnyi's `K (h1^2 - h2^2) / (2 L)` (with
the measured levels), and the pore water in the dam within 5% of rho: QERR_HERE and
DENSITY_HERE below. With the SPH radius fixed in clear-water spacings (before each
particle took its own, docs/method.md "The SPH radius in a zone") both failed: q -6.2%,
pore water 1.14 rho. Also: the levels held at the crests, and the discharge the same
through both sections, in both halves of the window and over the weir (mass balance).
One rank: a subprocess run of about 25 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import ROOT

from gimp_par.tools import checks, seepage

pytestmark = pytest.mark.serial_only

COARSE = ["--set", "grid.cell_size=0.01", "--set", "particles.spacing=0.005",
          "--set", "time.end=14", "--set", "output.interval=0.2"]
CRESTS = (0.10, 0.05)  # m: the left outflow's and the right outflow's lower ends
DENSITY_BOUND = 0.05  # the pore water's density in the dam, relative to rho


def _checked_run(out: Path, case_file: str) -> dict:
    """Run `case_file` at the coarse resolution into `out` (a subprocess) and return its
    check (checks.json) with the check's exit code and the run directory."""
    cmd = [sys.executable, "-m", "gimp_par", case_file, "--out", str(out), "--quiet",
           *COARSE]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    code = checks.main(["dupuit_dam", str(out)])
    r = json.loads((out / "checks.json").read_text())
    r["exit_code"] = code
    r["run_dir"] = str(out)
    return r


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The coarse run's check (checks.json)."""
    return _checked_run(tmp_path_factory.mktemp("dupuit") / "run", "cases/dupuit_dam.toml")


def test_discharge_within_three_percent(result: dict) -> None:
    q, q_d = result["q_m2_s"], result["q_dupuit_m2_s"]
    assert result["figures"]["q_error"]["tolerance"] == seepage.DUPUIT_TOLERANCE == 0.03
    assert abs(q - q_d) / q_d < 0.03, (q, q_d)
    assert result["exit_code"] == 0
    assert Path(result["plot"]).is_file()


def test_pore_water_spreads_to_the_porosity(result: dict) -> None:
    """The particles that entered the dam stand for n times the clear water's number
    density: the pore water's density stays near rho."""
    assert abs(result["pore_density"] - 1.0) < DENSITY_BOUND, result["pore_density"]


def test_levels_held_at_the_crests(result: dict) -> None:
    """Each level sits above its crest by the spilling head (less than a cell) and
    moves by less than a millimetre between the two windows."""
    for level, windows, crest in ((result["h1_m"], result["h1_windows_m"], CRESTS[0]),
                                  (result["h2_m"], result["h2_windows_m"], CRESTS[1])):
        assert crest < level < crest + 0.01, (level, crest)
        assert abs(windows[1] - windows[0]) < 1e-3, windows


def test_mass_balance(result: dict) -> None:
    """The same discharge through both sections of the dam and in both windows (3%),
    and over the downstream weir (5%: the weir counts whole particles)."""
    assert result["section_difference"] < 0.03, result["q_sections_m2_s"]
    assert result["window_difference"] < 0.03, result["q_windows_m2_s"]
    assert abs(result["q_weir_m2_s"] / result["q_m2_s"] - 1.0) < 0.05, result["q_weir_m2_s"]


def test_particle_volumes_from_ids() -> None:
    """A seeded particle carries the water of its lattice square (n s^2 in the dam, s^2
    in a reservoir), an inflow's particle s^2."""
    from gimp_par.config.case import load_case
    from gimp_par.domain.particles import seeded_id_count

    case = load_case(ROOT / "cases/dupuit_dam.toml", COARSE[1::2])
    s, n = case.particles.spacing, case.porous[0].porosity
    first = [0]
    for b in case.fluid.blocks[:-1]:
        k0, k1, m0, m1 = b.lattice_range(s)
        first.append(first[-1] + (k1 - k0) * (m1 - m0))
    ids = [first[0], first[1], first[-1], seeded_id_count(case.fluid.blocks, s)]
    # blocks 0 and 5 are the reservoirs, 1 the dam's first
    assert seepage.particle_volumes(case, ids) == pytest.approx([s * s, n * s * s, s * s,
                                                                 s * s])


def test_water_top_walks_up_from_the_floor() -> None:
    """water_top: the top of the particles connected to the floor per column, plus half
    a spacing; a drop above a gap does not count, an empty or floating column is nan."""
    import numpy as np

    s, h = 0.005, 0.01
    x = np.array([0.0025, 0.0025, 0.0075, 0.0025, 0.015, 0.025])
    y = np.array([0.0025, 0.0075, 0.0125, 0.06, 0.0025, 0.05])
    top = seepage.water_top(x, y, h, 4, s, 2 * h)
    assert top[0] == pytest.approx(0.0125 + 0.5 * s)  # 0.06 is spray, above a gap
    assert top[1] == pytest.approx(0.0025 + 0.5 * s)
    assert np.isnan(top[2]) and np.isnan(top[3])  # floating drop; empty column


def test_the_check_needs_one_darcy_zone_on_the_floor() -> None:
    from gimp_par.config.case import load_case
    from gimp_par.errors import CaseError

    with pytest.raises(CaseError, match="exactly one porous zone"):
        seepage.dam_zone(load_case(ROOT / "cases/hydrostatic.toml"))
    with pytest.raises(CaseError, match="Darcy-only"):
        seepage.dam_zone(load_case(ROOT / "cases/dupuit_dam.toml",
                                   ["porous[0].forchheimer=100"]))


@pytest.fixture(scope="module")
def dry_result(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The check of cases/dupuit_dam_dry.toml (no downstream reservoir: h2 -> a film on
    the floor) at the same coarse resolution."""
    return _checked_run(tmp_path_factory.mktemp("dupuit_dry") / "run",
                        "cases/dupuit_dam_dry.toml")


def test_dry_floor_discharge_within_three_percent(dry_result: dict) -> None:
    """Charnyi's q = K (h1^2 - h2^2) / (2 L) holds down to h2 = 0: with the water running
    off the floor downstream (measured at h = 1 cm to 14 s: h2 = 5 mm, q -2.1% of
    Charnyi's) the check passes, the level downstream is a film below a cell and the
    upstream one sits at its crest. (The outflow's count lags the dam's q by 14% in this
    window, by 0.4% over 8-16 s of the case's 16 s: the film takes that long to settle,
    so it is reported, not gated here.)"""
    assert dry_result["exit_code"] == 0, "the check failed"
    q, q_d = dry_result["q_m2_s"], dry_result["q_dupuit_m2_s"]
    assert abs(q - q_d) / q_d < 0.03, (q, q_d)
    assert 0.0 < dry_result["h2_m"] < 0.01, dry_result["h2_m"]
    assert CRESTS[0] < dry_result["h1_m"] < CRESTS[0] + 0.01, dry_result["h1_m"]
