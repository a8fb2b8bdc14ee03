"""gimp_par.scaling: efficiency tables from bench JSON files (no MPI)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gimp_par.errors import ArgError
from gimp_par.tools import scaling

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only


def bench_json(d: Path, ranks: int, ms: float, cells: int, particles: int) -> None:
    phase = {k: {"ms_per_step": 0.0} for k in
             ("p2g", "assembly", "solve", "projection", "g2p", "sph", "ghosts", "update",
              "migration")}
    phase["solve"]["ms_per_step"] = 0.8 * ms
    phase["ghosts"]["ms_per_step"] = 0.05 * ms
    d.mkdir(parents=True, exist_ok=True)
    (d / f"n{ranks}.json").write_text(json.dumps({
        "ranks": ranks, "case": "c", "cells": cells, "particles": particles,
        "wall": {"ms_per_step": ms, "us_per_particle_step": 1e3 * ms / particles},
        "phases": phase, "ksp_iterations": {"mean": 10.0},
        "memory": {"peak_rss_mib_max": 100.0},
    }))


def test_strong_and_weak_efficiency(tmp_path: Path) -> None:
    for n, ms in ((1, 100.0), (2, 62.5), (4, 40.0)):
        bench_json(tmp_path / "strong", n, ms, 1000, 100)
    rows = scaling.efficiency_rows(scaling.load_series(tmp_path / "strong"), weak=False)
    assert [r["speedup"] for r in rows] == pytest.approx([1.0, 1.6, 2.5])
    assert [r["efficiency"] for r in rows] == pytest.approx([1.0, 0.8, 0.625])
    assert rows[1]["solve_share"] == pytest.approx(0.8)
    # weak: twice the cells on twice the ranks in 25% more time -> 0.8
    bench_json(tmp_path / "weak", 1, 100.0, 1000, 100)
    bench_json(tmp_path / "weak", 2, 125.0, 2000, 200)
    rows = scaling.efficiency_rows(scaling.load_series(tmp_path / "weak"), weak=True)
    assert [r["efficiency"] for r in rows] == pytest.approx([1.0, 0.8])
    # the report files
    out = tmp_path / "report"
    code = scaling.main(["--strong", str(tmp_path / "strong"), "--weak", str(tmp_path / "weak"),
                         "--out", str(out)])
    assert code == 0
    assert (out / "scaling.png").stat().st_size > 0
    assert "| 2 | c | 100 | 1,000 | 62.5 |" in (out / "scaling.md").read_text()


def test_bad_series_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ArgError, match="no \\*.json"):
        scaling.load_series(tmp_path)
    bench_json(tmp_path / "s", 1, 100.0, 1000, 100)
    bench_json(tmp_path / "s", 2, 60.0, 2000, 100)
    with pytest.raises(ArgError, match="strong-scaling series needs one case"):
        scaling.efficiency_rows(scaling.load_series(tmp_path / "s"), weak=False)
    assert scaling.main(["--out", str(tmp_path / "r")]) == 2
    assert "give at least one" in capsys.readouterr().err


def test_job_scripts_are_valid_bash() -> None:
    import subprocess

    jobs = sorted((Path(__file__).resolve().parents[2] / "jobs").glob("*.sh"))
    assert len(jobs) >= 5
    for job in jobs:
        res = subprocess.run(["bash", "-n", str(job)], capture_output=True, text=True)
        assert res.returncode == 0, (job, res.stderr)
