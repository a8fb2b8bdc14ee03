"""gimp_par.run.rundir: the tools' one reader of a finished run directory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT

from gimp_par.run import rundir


def _fake_run(path: Path, rows: str = "time,front\n0,0.1\n0.5,0.2\n") -> Path:
    path.mkdir()
    (path / "case.toml").write_text((ROOT / "cases/hydrostatic.toml").read_text())
    prov = {"overrides": json.dumps(["time.end=0.5", "grid.cell_size=0.01"])}
    (path / "run.json").write_text(json.dumps({"status": "completed", "provenance": prov}))
    (path / "timeseries.csv").write_text(rows)
    return path


def test_reads_the_case_with_its_overrides_and_the_series(tmp_path: Path) -> None:
    run = _fake_run(tmp_path / "run")
    case = rundir.read_case(run)
    assert case.time.end == 0.5 and case.grid.cell_size == 0.01
    assert rundir.run_overrides(run) == ["time.end=0.5", "grid.cell_size=0.01"]
    ts = rundir.read_timeseries(run)
    assert list(ts) == ["time", "front"] and ts["front"].tolist() == [0.1, 0.2]


def test_missing_and_empty_files_name_the_path(tmp_path: Path) -> None:
    run = _fake_run(tmp_path / "run", rows="time,front\n")
    with pytest.raises(rundir.RunDirError, match="timeseries.csv has no rows"):
        rundir.read_timeseries(run)
    assert rundir.read_timeseries(run, allow_empty=True) == {}
    (run / "run.json").unlink()
    with pytest.raises(rundir.RunDirError, match="run.json"):
        rundir.run_overrides(run)
    assert rundir.run_overrides(run, missing_ok=True) == []
    with pytest.raises(rundir.RunDirError, match="case.toml"):
        rundir.read_case_text(tmp_path / "nothing")


def test_partial_reads_a_crashed_runs_series(tmp_path: Path) -> None:
    """The study's view of a run that may have crashed: a truncated last row reads as
    nan, a missing series as empty; the strict reader refuses both."""
    run = _fake_run(tmp_path / "run", rows="time,front\n0,0.1\n0.5,\n")
    ts = rundir.read_timeseries(run, partial=True)
    assert ts["time"].tolist() == [0.0, 0.5] and ts["front"][0] == 0.1
    assert np.isnan(ts["front"][1])
    with pytest.raises(ValueError):
        rundir.read_timeseries(run)
    (run / "timeseries.csv").unlink()
    assert rundir.read_timeseries(run, partial=True) == {}
    with pytest.raises(rundir.RunDirError):
        rundir.read_timeseries(run)
