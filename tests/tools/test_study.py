"""Tests of gimp_par.study: classification, study-file validation, planning, end to end.

The pure-function and validation tests run at any rank count (no collectives); the
end-to-end test launches its own MPI jobs and is serial-only.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gimp_par.config.case import load_case
from gimp_par.errors import CaseError, SimulationError
from gimp_par.tools.study import (
    OUTCOMES,
    SIM_FAILURES,
    Thresholds,
    canonical,
    cell_size_for,
    classify,
    load_study,
    observed_order,
    pareto_front,
    slug_for,
)

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only

ROOT = Path(__file__).resolve().parents[2]
BASE = ROOT / "cases" / "dam_break_cfl.toml"


def series(ke: list[float], pe: list[float], **extra: list[float]) -> dict[str, np.ndarray]:
    """A synthetic time series (t = 0, 0.1, ... s) with energies in J per unit depth."""
    n = len(ke)
    cols = {
        "time": np.arange(n) * 0.1,
        "kinetic_energy": np.array(ke, float),
        "potential_energy": np.array(pe, float),
        "mass": np.full(n, 42.0),
        "mass_spread": np.full(n, 0.05),
    }
    cols.update({k: np.array(v, float) for k, v in extra.items()})
    return cols


CONSERVATIVE = series([0.0, 2.0, 5.0, 4.0], [60.0, 57.5, 54.0, 55.0])
DONE = {"status": "completed", "message": "40 steps in 1.0 s", "exit_code": 0}


# -- classify ---------------------------------------------------------------------------


def test_stable() -> None:
    assert classify(DONE, CONSERVATIVE, Thresholds()) == ("stable", "")


def test_timeout() -> None:
    rj = {"status": "running", "message": "", "exit_code": None, "timed_out": True}
    assert classify(rj, CONSERVATIVE, Thresholds()) == ("timeout", "timeout")


@pytest.mark.parametrize("token", SIM_FAILURES)
def test_simulation_failures_give_their_reason(token: str) -> None:
    rj = {"status": "failed", "message": f"{token}: something at step 12", "exit_code": 3}
    assert classify(rj, CONSERVATIVE, Thresholds()) == ("failed", token)


def test_a_simulation_error_names_a_known_reason() -> None:
    """The study's reasons and the simulation's are one list (errors.SIMULATION_FAILURES):
    a run stopped for energy growth is classified as such, not as "error"."""
    assert "energy_growth" in SIM_FAILURES
    assert SimulationError("energy_growth", "x").reason == "energy_growth"
    with pytest.raises(ValueError, match="not one of"):
        SimulationError("bogus", "x")


def test_other_exits() -> None:
    assert classify({"exit_code": 2}, {}, Thresholds()) == ("failed", "bad_input")
    outcome, reason = classify({"status": "running", "exit_code": 134}, {}, Thresholds())
    assert (outcome, reason) == ("failed", "crash: exit 134")
    assert classify({"status": "running"}, {}, Thresholds()) == ("failed", "incomplete")
    rj = {"status": "failed", "message": "something else", "exit_code": 3}
    assert classify(rj, {}, Thresholds()) == ("failed", "error")


def test_energy_growth_fails_a_finished_run() -> None:
    # E0 = 60 J/m, KE grows to 5 J/m while PE stays: growth 5 > 0.05 * 60 = 3
    ts = series([0.0, 2.0, 5.0, 5.0], [60.0, 60.0, 60.0, 60.0])
    outcome, reason = classify(DONE, ts, Thresholds())
    assert outcome == "failed" and reason.startswith("energy_growth")
    # below the threshold (2 J/m < 3 J/m): stable
    ts = series([0.0, 1.0, 2.0, 2.0], [60.0, 60.0, 60.0, 60.0])
    assert classify(DONE, ts, Thresholds())[0] == "stable"
    # a tighter threshold catches it
    assert classify(DONE, ts, Thresholds(energy_growth=0.01))[0] == "failed"


def test_energy_growth_with_inflow_is_not_a_failure() -> None:
    ts = series([0.0, 2.0, 5.0, 5.0], [60.0, 60.0, 60.0, 60.0], mass=[42.0, 43.0, 44.0, 45.0])
    assert classify(DONE, ts, Thresholds())[0] == "stable"


def test_non_finite_energy_fails() -> None:
    ts = series([0.0, 2.0, math.nan, 1.0], [60.0, 58.0, 57.0, 57.0])
    assert classify(DONE, ts, Thresholds()) == ("failed", "non_finite")


def test_clustered() -> None:
    ts = dict(CONSERVATIVE)
    ts["mass_spread"] = np.array([0.9, 0.3, 0.25, 0.3])  # t = 0 does not count: mean 0.283
    outcome, reason = classify(DONE, ts, Thresholds())
    assert outcome == "stable_clustered" and reason.startswith("mass_spread")
    assert classify(DONE, ts, Thresholds(mass_spread=0.3))[0] == "stable"


def test_outcomes_are_the_documented_ones() -> None:
    assert set(OUTCOMES) == {"stable", "stable_clustered", "failed", "timeout"}


# -- helpers ----------------------------------------------------------------------------


def test_canonical_and_slug() -> None:
    assert canonical(1) == canonical(1.0) == "1"
    assert canonical(0.1) == "0.1" and canonical(True) == "true"
    assert slug_for({"resolution": "20", "time.cfl": "0.5"}) == "resolution=20__time.cfl=0.5"
    assert slug_for({"physics.gravity": "[0,-9.8]"}) == "physics.gravity=_0_-9.8_"
    assert slug_for({}) == "base"


def test_cell_size_for() -> None:
    assert cell_size_for("sweep.resolution", 10, 0.146, 0.584, 0.584) == 0.0146
    with pytest.raises(CaseError, match="sweep.resolution"):
        cell_size_for("sweep.resolution", 7.3, 0.146, 0.584, 0.584)
    with pytest.raises(CaseError, match="sweep.resolution"):
        cell_size_for("sweep.resolution", 0, 0.146, 0.584, 0.584)


def test_pareto_and_order() -> None:
    pts = [(1.0, 0.5), (2.0, 0.6), (3.0, 0.2), (3.0, 0.3), (10.0, 0.1)]
    assert pareto_front(pts) == [0, 2, 4]
    h = np.array([0.01, 0.005, 0.0025])
    assert observed_order(h, 3.0 * h**1.5) == pytest.approx(1.5)


# -- study files ------------------------------------------------------------------------


def write_study(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'base = "{BASE}"\n' + text)
    return path


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('bogus = 1\n[sweep]\n"method.beta" = [0.1]\n', "bogus"),
        ('[sweep]\n"method.beta" = []\n', "sweep.method.beta"),
        ('[sweep]\n"method.beta" = 0.1\n', "sweep.method.beta"),
        ("[sweep]\nresolution = [10, 7.3]\n", "sweep.resolution"),
        (
            '[[sweep]]\n"method.beta" = [0.1]\n[[sweep]]\nresolution = ["x"]\n',
            "sweep[1].resolution",
        ),
        ('[sweep]\n"method.bogus" = [1]\n', "method.bogus"),
        ('[sweep]\n"method.alpha" = [0.5, 1.5]\n', "method.alpha"),
        ('[fixed]\n"time.end" = -1\n[sweep]\n"method.beta" = [0.1]\n', "time.end"),
        ('[fixed]\n"grid.cell_size" = 0.0146\n[sweep]\nresolution = [10]\n', "grid.cell_size"),
        ('[fixed]\n"method.beta" = 0.5\n[sweep]\n"method.beta" = [0.1]\n', "sweep.method.beta"),
        ("[thresholds]\nclustering = 0.3\n", "thresholds.clustering"),
        ('[sweep]\n"method.beta" = [0.1, 0.1]\n', "sweep.method.beta"),
    ],
)
def test_bad_study_files_name_the_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(CaseError) as info:
        load_study(write_study(tmp_path, text))
    assert info.value.key == key, str(info.value)
    assert key in str(info.value)


def test_missing_base(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('base = "cases/nope.toml"\n[sweep]\n"method.beta" = [0.1]\n')
    with pytest.raises(CaseError, match="base"):
        load_study(path)


def test_base_relative_to_the_study_directory_parent(tmp_path: Path) -> None:
    (tmp_path / "cases").mkdir()
    (tmp_path / "cases" / "db.toml").write_text(BASE.read_text())
    (tmp_path / "studies").mkdir()
    path = tmp_path / "studies" / "s.toml"
    path.write_text('base = "cases/db.toml"\n[sweep]\n"method.beta" = [0.1]\n')
    assert load_study(path).base == (tmp_path / "cases" / "db.toml").resolve()


def test_plan_union_of_sweeps_runs_duplicates_once(tmp_path: Path) -> None:
    text = (
        '[fixed]\n"time.end" = 0.4\n'
        '[[sweep]]\nresolution = [10, 20]\n"time.cfl" = [0.5, 1]\n'
        '[[sweep]]\nresolution = [20]\n"time.cfl" = [0.5]\n"method.beta" = [0.1, 1]\n'
    )
    st = load_study(write_study(tmp_path, text))
    assert st.n_combinations == 6
    assert len(st.runs) == 5  # (20, 0.5, beta 0.1 = the base's) is in both
    assert st.keys == ("resolution", "time.cfl", "method.beta")
    assert st.runs[0].slug == "resolution=10__time.cfl=0.5__method.beta=0.1"
    assert st.runs[0].h == pytest.approx(0.0146)
    assert "grid.cell_size=0.0146" in st.runs[0].overrides
    assert st.runs[0].overrides[0] == "time.end=0.4"
    assert [r.slug for r in st.runs] == [r.slug for r in load_study(st.path).runs]


def test_the_shipped_study_files_are_valid() -> None:
    db = load_study(ROOT / "studies" / "dam_break.toml")
    assert len(db.runs) == 39 and db.dam_break
    smoke = load_study(ROOT / "studies" / "smoke.toml")
    assert len(smoke.runs) == 2
    band = load_study(ROOT / "studies" / "pressure_band.toml")
    assert len(band.runs) == 9 and band.dam_break
    assert sum("method.pressure_band=0" in r.overrides for r in band.runs) == 3
    solver = load_study(ROOT / "studies" / "pressure_solver.toml")
    assert len(solver.runs) == 6 and solver.dam_break
    assert sum('pressure.solver="direct"' in r.overrides for r in solver.runs) == 3
    for r in solver.runs:  # every run is a valid case
        load_case(ROOT / "cases" / "dam_break_cfl.toml", list(r.overrides))


@pytest.mark.parametrize("case, expected", [
    ("dam_break_cfl", True), ("dam_break", True), ("dam_break_obstacle", False),
    ("lobovsky_2014", False), ("porous_dam_break", False), ("hydrostatic", False)])
def test_martin_moyce_figures_only_for_their_scene(tmp_path: Path, case: str,
                                                   expected: bool) -> None:
    """The study reports errors against Martin & Moyce only for their collapsing column
    at n^2 = 2: not with a block in the way (it stops the front), nor for another
    column's aspect ratio (Lobovsky's n^2 = 0.5)."""
    path = tmp_path / "studies" / "s.toml"
    path.parent.mkdir()
    path.write_text(f'name = "s"\nbase = "{ROOT / "cases" / (case + ".toml")}"\n'
                    '[sweep]\n"time.cfl" = [0.5]\n')
    assert load_study(path).dam_break is expected


# -- end to end -------------------------------------------------------------------------


def study_cli(args: list[str], timeout: float = 400) -> subprocess.CompletedProcess:
    """`python -m gimp_par.study ARGS` in the project root."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "gimp_par.study", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


@pytest.mark.serial_only
def test_smoke_study_runs_tabulates_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "smoke"
    res = study_cli(["studies/smoke.toml", "--out", str(out)])
    assert res.returncode == 0, res.stdout + res.stderr
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2
    assert {r["method.beta"] for r in rows} == {"0.1", "1"}
    for r in rows:
        assert r["outcome"] in OUTCOMES and r["outcome"] != "failed", r
        assert int(r["steps"]) > 0 and float(r["wall_s"]) > 0
        for k in (
            "front_mm_raw",
            "front_mm_shifted",
            "height_mm_tau2",
            "mass_spread_mean",
            "ksp_its_mean",
            "mass_change",
        ):
            assert math.isfinite(float(r[k])), (k, r)
    table = (out / "results.md").read_text().splitlines()
    assert sum(line.startswith("| 10 |") for line in table) == 2  # a row per run, a/h 10
    assert (out / "plots" / "error_vs_wall.png").is_file()
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("*/run.json")}
    assert len(mtimes) == 2

    t0 = time.perf_counter()
    res = study_cli(["studies/smoke.toml", "--out", str(out), "--no-plots"])
    assert res.returncode == 0, res.stdout + res.stderr
    assert time.perf_counter() - t0 < 60
    assert res.stdout.count("skipped") == 2, res.stdout
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/run.json")} == mtimes
    with (out / "results.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 2


def test_a_study_sweeps_a_porous_zone(tmp_path: Path) -> None:
    """A porous zone's keys sweep like any other (`porous[0].permeability`): each run is
    a valid case with its value (end to end: python -m gimp_par.study on this file)."""
    path = tmp_path / "porous.toml"
    path.write_text('name = "porous_k"\nbase = "cases/porous_column.toml"\n'
                    '[[sweep]]\n"porous[0].permeability" = [5e-9, 1e-8]\n')
    st = load_study(path)
    ks = [load_case(ROOT / "cases" / "porous_column.toml", list(r.overrides)).porous[0]
          for r in st.runs]
    assert [round(1e-6 / z.linear, 20) for z in ks] == [5e-9, 1e-8]  # k = nu / a
