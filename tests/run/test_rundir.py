"""gimp_par.run.rundir: the tools' one reader of a finished run directory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import ROOT

from gimp_par.run import rundir

# no MPI here: nothing depends on the rank count, so one rank runs it
pytestmark = pytest.mark.serial_only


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


@pytest.mark.parametrize(("status", "rows", "why"), [
    ("failed", "time,front\n0,0.1\n", "the run failed (energy_growth: rose)"),
    ("stopped", "time,front\n0,0.1\n", "was stopped before its end"),
    ("running", "time,front\n0,0.1\n", "did not finish (run.json says running"),
    ("completed", "time,front\n0,0.1\n0.2,0.1\n", "stopped early: its last time-series row is "
     "at t = 0.2 s, before its time.end = 0.5 s"),
    ("completed", "time,front\n", "stopped early: its last time-series row is at t = 0 s"),
])
def test_tools_refuse_a_run_that_did_not_reach_its_end_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture, status: str, rows: str, why: str) -> None:
    """A failed, stopped, unfinished or cut-short run: require_finished says why, and the
    checks, the validation and the convergence comparison exit 2 with that one line (the
    checks on a cut-short run died with a numpy traceback)."""
    from gimp_par.tools import checks, convergence, validate

    run = _fake_run(tmp_path / "run", rows=rows)
    info = json.loads((run / "run.json").read_text())
    info.update(status=status, message="energy_growth: rose")
    (run / "run.json").write_text(json.dumps(info))
    with pytest.raises(rundir.RunDirError, match=why.replace("(", r"\(").replace(")", r"\)")):
        rundir.require_finished(run)
    for tool, argv in ((checks, ["hydrostatic", str(run)]), (validate, [str(run)]),
                       (convergence, [str(run)])):
        assert tool.main(argv) == 2, tool.__name__
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and why in err, (tool.__name__, err)


def test_a_directory_without_a_run_is_named_so(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(rundir.RunDirError, match="not a gimp_par run directory"):
        rundir.require_finished(tmp_path / "empty")
    run = _fake_run(tmp_path / "run")
    (run / "run.json").unlink()
    with pytest.raises(rundir.RunDirError, match="never started writing"):
        rundir.require_finished(run)
    assert rundir.require_finished(_fake_run(tmp_path / "done"))["status"] == "completed"
