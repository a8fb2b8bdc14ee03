"""Reading a finished run directory: the one place that knows how the tools find a run's
case, provenance, time series and snapshots (the names are output.py's, which writes them).

    require_finished(run_dir)          # a run that reached its end, else one line why not
    case = read_case(run_dir)          # case.toml with the run's --set overrides
    ts = read_timeseries(run_dir)      # timeseries.csv, one float array per column
    snaps = snapshot_paths(run_dir)    # snapshots/snap_NNNNNN.h5, in index order

Used by the checks, the dam-break validation, the convergence comparison, the
Lobovsky plot and the pictures. No MPI: these run after the job, on one process.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.config.case import parse_case
from gimp_par.config.model import Case
from gimp_par.run.output import CASE_FILE, RUN_FILE, SNAPSHOT_DIR, TIMESERIES_FILE


class RunDirError(ValueError):
    """A directory that is not a readable gimp_par run, or a run that did not reach its
    end: the message names the path, then why (`why`)."""

    def __init__(self, message: str, why: str = "") -> None:
        super().__init__(message)
        self.why = why or message


def case_path(run_dir: Path) -> Path:
    """The run's case file: the exact case text the run was started with."""
    return Path(run_dir) / CASE_FILE


def read_run_json(run_dir: Path, missing_ok: bool = False) -> dict[str, Any]:
    """run.json (provenance, status, wall time); {} if it is missing and missing_ok."""
    path = Path(run_dir) / RUN_FILE
    if missing_ok and not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise RunDirError(f"{path}: {e}") from None


def run_overrides(run_dir: Path, missing_ok: bool = False) -> list[str]:
    """The `--set KEY=VALUE` overrides the run was started with (from run.json)."""
    prov = read_run_json(run_dir, missing_ok).get("provenance", {})
    return list(json.loads(prov.get("overrides", "[]")))


def read_case_text(run_dir: Path) -> str:
    """The case file's text, before the overrides."""
    path = case_path(run_dir)
    try:
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise RunDirError(f"{path}: {e}") from None


def read_case(run_dir: Path) -> Case:
    """The run's case: its case file with its overrides applied (presets resolved)."""
    return parse_case(read_case_text(run_dir), str(case_path(run_dir)), run_overrides(run_dir))


def read_timeseries(run_dir: Path, allow_empty: bool = False,
                    partial: bool = False) -> dict[str, np.ndarray]:
    """timeseries.csv, one float array per column (SI units, as written); with
    allow_empty an empty dict for a series without rows, else RunDirError. partial: the
    series of a run that may have crashed while writing it (the study's view): a missing
    file or no rows give an empty dict, a missing or unparsable value nan."""
    path = Path(run_dir) / TIMESERIES_FILE
    try:
        with path.open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        if partial:
            return {}
        raise RunDirError(f"{path}: {e}") from None
    if not rows:
        if allow_empty or partial:
            return {}
        raise RunDirError(f"{path} has no rows")
    number = _number_or_nan if partial else float
    return {k: np.array([number(r.get(k)) for r in rows]) for k in rows[0]}


def snapshot_paths(run_dir: Path) -> list[Path]:
    """The run's complete snapshot files, in index order (a `*.h5.tmp` still being
    written is not one); [] if there are none."""
    return sorted((Path(run_dir) / SNAPSHOT_DIR).glob("snap_*.h5"))


def _number_or_nan(text: str | None) -> float:
    """float(text), nan for a missing or unparsable value (a truncated last row)."""
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def require_finished(run_dir: Path) -> dict[str, Any]:
    """run.json of a run that ran to its end. Otherwise RunDirError, in one line: the
    directory holds no run, the run failed (with its reason), was stopped by a signal,
    never finished (still running, or killed), or ended before its time.end
    (`--max-steps`), so the tools say so instead of analysing a partial series."""
    run_dir = Path(run_dir)

    def refuse(why: str) -> RunDirError:
        return RunDirError(f"{run_dir}: {why}", why)

    if not case_path(run_dir).is_file():
        raise refuse(f"not a gimp_par run directory (no {CASE_FILE})")
    if not (run_dir / RUN_FILE).is_file():
        raise refuse(f"the run never started writing (no {RUN_FILE})")
    info = read_run_json(run_dir)
    status, message = info.get("status"), info.get("message", "")
    if status == "failed":
        raise refuse(f"the run failed ({message}): there is nothing to check")
    if status == "stopped":
        raise refuse(f"the run was stopped before its end ({message}); continue it with "
                     "--restart latest")
    if status == "running":
        raise refuse(f"the run did not finish ({RUN_FILE} says running: it is still running "
                     "or was killed); continue it with --restart latest")
    if status != "completed":
        raise refuse(f"{RUN_FILE} has no end status")
    ts = read_timeseries(run_dir, allow_empty=True)
    end = read_case(run_dir).time.end
    t_last = float(ts["time"][-1]) if ts else 0.0
    if t_last < end * (1 - 1e-9):
        raise refuse(f"the run stopped early: its last time-series row is at t = "
                     f"{t_last:.6g} s, before its time.end = {end:.6g} s (--max-steps?)")
    return info
