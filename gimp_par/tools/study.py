"""Parameter studies: run a case over a grid of parameter values and tabulate the outcomes.

    python -m gimp_par.study STUDY.toml [--out DIR] [--ranks N] [--resume | --no-resume]
                                        [--dry-run] [--plots-only] [--no-plots]

A study file (docs/study.md) names a base case, overrides applied to every run
(`[fixed]`) and one or more sweep tables (`[sweep]` or `[[sweep]]`), each a cartesian
product of dotted case keys over lists of values; the special key `resolution` (a/h)
sets `grid.cell_size = particles.spacing = a / (a/h)`. The union of the products is run
once each, in a deterministic order, every run a subprocess
`mpiexec -n N python -m gimp_par BASE --out DIR/<run> --quiet --overwrite --set k=v ...`.

After every run `DIR/results.csv` and `DIR/results.md` are rewritten (one row per
finished run: parameters, outcome, reason, wall time, steps, accuracy figures), so an
interrupted study leaves a valid table; at the end (or with `--plots-only`) PNG plots go
to `DIR/plots/`. Finished runs are not run again (`--no-resume` reruns everything).

This module does not import MPI: it only launches MPI jobs.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.errors import EXIT_BAD_INPUT, SIMULATION_FAILURES, CaseError
from gimp_par.run import rundir
from gimp_par.run.health import ENERGY_GROWTH_LIMIT, energy_growth_exceeds, energy_scale
from gimp_par.run.output import RUN_FILE, TIMING_FILE
from gimp_par.tools.validate import is_collapsing_column

RESOLUTION = "resolution"
"""Sweep key for a/h: grid.cell_size = particles.spacing = a / value."""

STUDY_KEYS = ("name", "description", "base", "ranks", "timeout_s", "fixed", "sweep", "thresholds")
RESOLUTION_CONFLICTS = ("grid.cell_size", "particles.spacing")
SIM_FAILURES = SIMULATION_FAILURES  # the reasons a failed run.json's message starts with
OUTCOMES = ("stable", "stable_clustered", "failed", "timeout")
OUTCOME_COLOURS = {
    "stable": "#2ca02c",
    "stable_clustered": "#ff7f0e",
    "failed": "#d62728",
    "timeout": "#7f7f7f",
}
FIGURES = (
    "front_mm_raw",
    "front_mm_shifted",
    "height_mm_tau2",
    "height_mm_tau3",
    "mass_spread_mean",
    "mass_spread_max",
    "ksp_its_mean",
    "ksp_its_max",
    "mass_change",
)
PERCENT_FIGURES = (
    "front_mm_raw",
    "front_mm_shifted",
    "height_mm_tau2",
    "height_mm_tau3",
    "mass_change",
)
MARKER_FILE = "study.json"  # the study's own record of a launch, inside the run directory
LOG_FILE = "study.log"  # stdout + stderr of the launch
STABILITY_PAIRS = (("method.alpha", "method.beta"), ("time.cfl", RESOLUTION))
_NAME = re.compile(r"[A-Za-z0-9_.-]+")
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]")


# --------------------------------------------------------------------------------------
# The study file
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Thresholds:
    """Classification thresholds (dimensionless).

    mass_spread: a finished run whose mean interior cell-mass spread (std/mean) exceeds
    this is "stable_clustered". energy_growth: a run fails with "energy_growth" when
    E(t) - E(0) > energy_growth * max(|E(0)|, max_t KE) for E = KE + PE (J per unit depth);
    its default is the simulation's own limit, health.ENERGY_GROWTH_LIMIT.
    """

    mass_spread: float = 0.2
    energy_growth: float = ENERGY_GROWTH_LIMIT


@dataclass(frozen=True)
class PlannedRun:
    """One run of the study.

    slug: the run directory name; params: canonical text of every swept key (in the
    study's key order, values of keys this run's sweep table does not set come from
    the base case); overrides: the `--set KEY=VALUE` strings ([fixed] first); h: cell
    size (m).
    """

    slug: str
    params: dict[str, str]
    overrides: tuple[str, ...]
    h: float


@dataclass(frozen=True)
class Study:
    """A validated study file with its run plan (deterministic order, duplicates removed)."""

    name: str
    description: str
    path: Path
    base: Path
    ranks: int
    timeout_s: float
    thresholds: Thresholds
    fixed: dict[str, Any]
    sweeps: tuple[dict[str, list[Any]], ...]
    keys: tuple[str, ...]
    runs: tuple[PlannedRun, ...]
    a: float
    dam_break: bool
    n_combinations: int


def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested TOML tables to dotted keys: {"time": {"end": 1}} -> {"time.end": 1}."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def toml_value(v: object) -> str:
    """A value as TOML text for `--set KEY=VALUE` (floats round-trip exactly)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as a TOML value")


def canonical(v: object) -> str:
    """A parameter value as short canonical text: 1 and 1.0 -> "1", 0.1 -> "0.1"."""
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return f"{float(v):.12g}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(canonical(x) for x in v) + "]"
    return str(v)


def slug_for(params: Mapping[str, str]) -> str:
    """Run directory name `k1=v1__k2=v2` (characters outside [A-Za-z0-9._+-] become _)."""
    if not params:
        return "base"
    return "__".join(f"{_UNSAFE.sub('_', k)}={_UNSAFE.sub('_', v)}" for k, v in params.items())


def resolve_base(base: str, study_path: Path) -> Path:
    """The base case file: absolute as given; else relative to the study file's own
    directory, then to that directory's parent (the project root for studies/*.toml),
    then to the cwd."""
    p = Path(base)
    if p.is_absolute():
        if p.is_file():
            return p
        raise CaseError("base", base, "file not found")
    here = study_path.resolve().parent
    root = here.parent
    for cand in (here / p, root / p, Path.cwd() / p):
        if cand.is_file():
            return cand.resolve()
    raise CaseError(
        "base", base, f"not found relative to {here} (the study's directory), {root} or "
        "the cwd")


def _number(key: str, v: object, what: str, lo_open: float | None = 0.0) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CaseError(key, v, f"must be a finite number ({what})")
    if lo_open is not None and not v > lo_open:
        raise CaseError(key, v, f"must be > {lo_open:g} ({what})")
    return float(v)


def cell_size_for(key: str, value: object, a: float, width: float, height: float) -> float:
    """h = a / value (m) for a resolution a/h = value; tank width and height must be
    whole multiples of h (to 1e-9 relative), else CaseError naming `key`."""
    r = _number(key, value, "a/h, cells per column width a")
    h = float(f"{a / r:.12g}")  # 0.146 / 10 -> 0.0146, not 0.014599999999999998
    for side, length in (("tank.width", width), ("tank.height", height)):
        n = length / h
        if abs(n - round(n)) > 1e-9 * max(n, 1.0) or round(n) < 1:
            raise CaseError(
                key,
                value,
                f"{side} / h = {length:g} / ({a:g} / {r:g}) = {n:.6g} must be an integer "
                f"(h = a / (a/h) with a = {a:g} m, the first fluid block's width)",
            )
    return h


def column_width(case: Any) -> float:
    """a (m): the width of the case's first fluid block (the dam-break column)."""
    b = case.fluid.blocks[0]
    return float(b.x1 - b.x0)


def _base_value(case: Any, key: str) -> object:
    """The base case's value of a dotted key (after [fixed]); None if it has none."""
    if key == RESOLUTION:
        return column_width(case) / case.grid.cell_size
    node = case
    for part in key.split("."):
        if not hasattr(node, part):
            return None
        node = getattr(node, part)
    return node


def _is_dam_break(case: Any) -> bool:
    """Auto rule for the Martin & Moyce figures: the collapsing column of
    cases/dam_break*.toml (validate.is_collapsing_column: no obstacle, port or porous
    zone in the way) with the data's n^2 = 2."""
    if not is_collapsing_column(case):
        return False
    b = case.fluid.blocks[0]
    return abs((b.y1 - b.y0) / (b.x1 - b.x0) - 2.0) <= 1e-6


def _expand(
    key: str, value: object, where: str, a: float, width: float, height: float
) -> list[str]:
    """`--set` strings for one (key, value); resolution becomes cell_size and spacing."""
    if key == RESOLUTION:
        h = cell_size_for(f"{where}.{RESOLUTION}", value, a, width, height)
        return [f"grid.cell_size={h!r}", f"particles.spacing={h!r}"]
    return [f"{key}={toml_value(value)}"]


def load_study(path: str | Path) -> Study:
    """Read and validate a study file and plan its runs (CaseError names the key).

    Every planned run's case (base + [fixed] + its sweep values) is validated with
    gimp_par.config.case, so a bad key or value fails here, before anything runs.
    """
    from gimp_par.config.case import load_case

    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except OSError as e:
        raise CaseError("study file", str(path), f"cannot be read ({e.strerror})") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CaseError("study file", str(path), f"is not valid TOML ({e})") from None
    for k in data:
        if k not in STUDY_KEYS:
            raise CaseError(k, data[k], f"unknown study key; allowed: {', '.join(STUDY_KEYS)}")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise CaseError("name", name, "must be a string matching [A-Za-z0-9_.-]+")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise CaseError("description", description, "must be a string")
    if "base" not in data or not isinstance(data["base"], str):
        raise CaseError("base", data.get("base", "<missing>"), "required: the base case file")
    base = resolve_base(data["base"], path)
    ranks = data.get("ranks", 1)
    if isinstance(ranks, bool) or not isinstance(ranks, int) or ranks < 1:
        raise CaseError("ranks", ranks, "must be an integer >= 1")
    timeout_s = _number("timeout_s", data.get("timeout_s", 3600.0), "seconds per run")

    th_raw = data.get("thresholds", {})
    if not isinstance(th_raw, dict):
        raise CaseError("thresholds", th_raw, "must be a table")
    for k, v in th_raw.items():
        if k not in ("mass_spread", "energy_growth"):
            raise CaseError(f"thresholds.{k}", v, "unknown; allowed: mass_spread, energy_growth")
        _number(f"thresholds.{k}", v, "dimensionless threshold")
    thresholds = Thresholds(**{k: float(v) for k, v in th_raw.items()})

    fixed_raw = data.get("fixed", {})
    if not isinstance(fixed_raw, dict):
        raise CaseError("fixed", fixed_raw, "must be a table of dotted case keys -> values")
    fixed = _flatten(fixed_raw)
    sw_raw = data.get("sweep", [])
    if isinstance(sw_raw, dict):
        sw_raw = [sw_raw]
    if not isinstance(sw_raw, list) or not all(isinstance(t, dict) for t in sw_raw):
        raise CaseError("sweep", sw_raw, "must be a table [sweep] or tables [[sweep]]")
    sweeps: list[dict[str, list[Any]]] = []
    for n, table in enumerate(sw_raw):
        where = "sweep" if len(sw_raw) == 1 else f"sweep[{n}]"
        flat = _flatten(table)
        if not flat:
            raise CaseError(where, table, "an empty sweep table; give KEY = [values]")
        for k, vals in flat.items():
            if not isinstance(vals, list) or not vals:
                raise CaseError(f"{where}.{k}", vals, "must be a non-empty list of values")
            texts = [canonical(v) for v in vals]
            if len(set(texts)) != len(texts):
                raise CaseError(f"{where}.{k}", vals, "values must be distinct")
            if k in fixed:
                raise CaseError(f"{where}.{k}", vals, "is also set in [fixed]")
        sweeps.append(flat)

    all_keys = set(fixed).union(*sweeps) if sweeps else set(fixed)
    if RESOLUTION in all_keys:
        for k in RESOLUTION_CONFLICTS:
            if k in all_keys:
                raise CaseError(k, "set", f"cannot be combined with '{RESOLUTION}' (which sets it)")

    # the base case with [fixed] applied: a, tank size, values of unswept keys
    raw_base = load_case(base)
    a = column_width(raw_base)
    width, height = raw_base.tank.width, raw_base.tank.height
    fixed_sets: list[str] = []
    for k, v in fixed.items():
        fixed_sets += _expand(k, v, "fixed", a, width, height)
    try:
        base_case = load_case(base, fixed_sets)
    except CaseError as e:
        raise CaseError(e.key, e.value, f"{e.allowed} (in [fixed])") from None
    if column_width(base_case) != a:
        raise CaseError("fixed", "fluid.blocks", "the study cannot change the column width a")

    keys: list[str] = []
    for table in sweeps:
        keys += [k for k in table if k not in keys]
    base_params = {k: canonical(_base_value(base_case, k)) for k in keys}

    runs: list[PlannedRun] = []
    seen: set[tuple[str, ...]] = set()
    n_comb = 0
    for n, table in enumerate(sweeps):
        where = "sweep" if len(sweeps) == 1 else f"sweep[{n}]"
        tkeys = list(table)
        for combo in itertools.product(*(table[k] for k in tkeys)):
            n_comb += 1
            params = dict(base_params)
            sets = list(fixed_sets)
            for k, v in zip(tkeys, combo, strict=True):
                params[k] = canonical(v)
                sets += _expand(k, v, where, a, width, height)
            ident = tuple(params[k] for k in keys)
            if ident in seen:
                continue
            seen.add(ident)
            try:
                case = load_case(base, sets)
            except CaseError as e:
                raise CaseError(e.key, e.value, f"{e.allowed} (run {slug_for(params)})") from None
            runs.append(PlannedRun(slug_for(params), params, tuple(sets), case.grid.cell_size))
    if not sweeps:
        n_comb = 1
        runs.append(PlannedRun("base", {}, tuple(fixed_sets), base_case.grid.cell_size))
    return Study(
        name=name,
        description=description,
        path=path.resolve(),
        base=base,
        ranks=ranks,
        timeout_s=timeout_s,
        thresholds=thresholds,
        fixed=fixed,
        sweeps=tuple(sweeps),
        keys=tuple(keys),
        runs=tuple(runs),
        a=a,
        dam_break=_is_dam_break(base_case),
        n_combinations=n_comb,
    )


# --------------------------------------------------------------------------------------
# Classification
# --------------------------------------------------------------------------------------


def _failure_token(message: str) -> str:
    token = message.split(":", 1)[0].strip()
    return token if token in SIM_FAILURES else "error"


def classify(
    run_json: Mapping[str, Any],
    timeseries: Mapping[str, np.ndarray],
    thresholds: Thresholds = Thresholds(),  # noqa: B008 - frozen dataclass
) -> tuple[str, str]:
    """The outcome of one run: (outcome, reason), outcome one of OUTCOMES.

    run_json: the run's run.json (keys status, message), plus the study's launch record
    keys `exit_code` (int or None if unknown) and `timed_out` (bool) when known.
    timeseries: timeseries.csv columns (time s, kinetic_energy and potential_energy
    J per unit depth, mass kg per unit depth, mass_spread dimensionless). Rules, first
    match wins:

    1. run.json status "failed" -> ("failed", token) with the SimulationError reason
       token the message starts with (non_finite, particles_escaped, ksp_diverged,
       dt_too_small, ghost_width; "error" for anything else).
    2. timed out before run.json said "completed" -> ("timeout", "timeout").
    3. non-zero exit without a failed run.json -> ("failed", "bad_input") for exit 2,
       else ("failed", "crash: exit N"); status not "completed" -> ("failed", "incomplete").
    4. energy growth without a source: with E = KE + PE, if max_t E(t) - E(0) >
       energy_growth * max(|E(0)|, max_t KE), the mass never rises above its
       initial value and no particle was injected (column `injected`: no inflow) ->
       ("failed", "energy_growth: ...").
    5. mean over t > 0 of the finite mass_spread > mass_spread -> ("stable_clustered", ...).
    6. else ("stable", "").
    """
    status = str(run_json.get("status", ""))
    message = str(run_json.get("message", ""))
    exit_code = run_json.get("exit_code")
    if status == "failed":
        return "failed", _failure_token(message)
    if run_json.get("timed_out") and status != "completed":
        return "timeout", "timeout"
    if exit_code not in (None, 0):
        return "failed", "bad_input" if exit_code == EXIT_BAD_INPUT else f"crash: exit {exit_code}"
    if status != "completed":
        return "failed", "incomplete"
    t = np.asarray(timeseries.get("time", np.zeros(0)), float)
    if "kinetic_energy" in timeseries and "potential_energy" in timeseries and t.size:
        ke = np.asarray(timeseries["kinetic_energy"], float)
        e = ke + np.asarray(timeseries["potential_energy"], float)
        mass = np.asarray(timeseries.get("mass", np.full(t.size, np.nan)), float)
        fin = mass[np.isfinite(mass)]
        injected = np.asarray(timeseries.get("injected", np.zeros(1)), float)
        inflow = bool(fin.size and fin.max() > fin[0] * (1.0 + 1e-9)) or bool(
            np.nanmax(injected, initial=0.0) > 0)
        ok = np.isfinite(e)
        if not ok.all():
            return "failed", "non_finite"
        e0, e_max = float(e[0]), float(np.max(e))
        # no floor: a run without any energy fails on any growth
        scale = energy_scale(e0, float(np.max(ke)), floor=0.0)
        growth = e_max - e0
        if not inflow and energy_growth_exceeds(e0, e_max, scale, thresholds.energy_growth):
            return "failed", (
                f"energy_growth: E - E0 = {growth:.3g} J/m > {thresholds.energy_growth:g} x "
                f"{scale:.3g} J/m"
            )
    if "mass_spread" in timeseries and t.size:
        sp = np.asarray(timeseries["mass_spread"], float)
        use = np.isfinite(sp) & (t > 0)
        if use.any():
            mean = float(np.mean(sp[use]))
            if mean > thresholds.mass_spread:
                return "stable_clustered", (
                    f"mass_spread: mean {mean:.3g} > {thresholds.mass_spread:g}"
                )
    return "stable", ""


# --------------------------------------------------------------------------------------
# Running and collecting
# --------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def is_done(run_dir: Path, run: PlannedRun, timeout_s: float) -> bool:
    """True if `run_dir` holds a finished launch of `run` (resume skips it).

    Finished: run.json status "completed" or "failed"; or the study's record shows a
    timeout at a timeout >= `timeout_s` (s) or a crash (exit without a finished
    run.json). A record with other overrides than `run` (the study file changed) is
    not finished; neither is a launch that was interrupted.
    """
    marker = _read_json(run_dir / MARKER_FILE)
    if marker is not None and list(marker.get("overrides", [])) != list(run.overrides):
        return False
    rj = _read_json(run_dir / RUN_FILE) or {}
    if rj.get("status") in ("completed", "failed"):
        return True
    if marker is None or (marker.get("exit_code") is None and not marker.get("timed_out")):
        return False
    if marker.get("timed_out"):
        return float(marker.get("timeout_s", 0.0)) >= timeout_s
    return True


def _generic_figures(ts: Mapping[str, np.ndarray]) -> dict[str, float]:
    """The figures that need no reference data (as gimp_par.tools.validate.evaluate)."""
    out: dict[str, float] = {}
    if "time" not in ts:
        return out
    t = ts["time"]
    if "mass_spread" in ts:
        sp = ts["mass_spread"]
        ok = np.isfinite(sp) & (t > 0)
        out["mass_spread_mean"] = float(np.mean(sp[ok])) if ok.any() else math.nan
        out["mass_spread_max"] = float(np.max(sp[ok])) if ok.any() else math.nan
    if "ksp_its" in ts and "ksp_its_max" in ts:
        its = ts["ksp_its"][t > 0]
        out["ksp_its_mean"] = float(np.mean(its)) if its.size else math.nan
        out["ksp_its_max"] = float(np.max(ts["ksp_its_max"][t > 0])) if its.size else math.nan
    if "mass" in ts and ts["mass"].size:
        out["mass_change"] = float(ts["mass"][-1] / ts["mass"][0] - 1.0)
    return out


def collect(run_dir: Path, run: PlannedRun, study: Study) -> dict[str, Any]:
    """The results row of a finished run: parameters, outcome, reason, wall_s (s),
    steps, simulated end time t_s (s), ranks, the figures (fractions), message."""
    rj = _read_json(run_dir / RUN_FILE) or {}
    marker = _read_json(run_dir / MARKER_FILE) or {}
    timing = _read_json(run_dir / TIMING_FILE) or {}
    ts = rundir.read_timeseries(run_dir, partial=True)
    info = dict(rj)
    info["exit_code"] = marker.get("exit_code")
    info["timed_out"] = bool(marker.get("timed_out", False))
    outcome, reason = classify(info, ts, study.thresholds)
    figs: dict[str, float] = {k: math.nan for k in FIGURES}
    figs.update(_generic_figures(ts))
    if study.dam_break and ts.get("time", np.zeros(0)).size >= 2:
        from gimp_par.tools.validate import evaluate

        try:
            ev = evaluate(run_dir)
            figs.update({k: float(ev[k]) for k in FIGURES if k in ev})
        except (OSError, ValueError, KeyError, IndexError):
            pass
    wall = timing.get("wall_s", marker.get("wall_measured_s", rj.get("wall_time_s")))
    steps = timing.get("steps")
    if steps is None and "step" in ts and ts["step"].size:
        steps = int(ts["step"][-1])
    t_end = timing.get("time")
    if t_end is None and "time" in ts and ts["time"].size:
        t_end = float(ts["time"][-1])
    row: dict[str, Any] = {"run": run.slug, **run.params}
    row.update(
        outcome=outcome,
        reason=reason,
        wall_s=float(wall) if wall is not None else math.nan,
        steps=int(steps) if steps is not None else None,
        t_s=float(t_end) if t_end is not None else math.nan,
        h_m=run.h,
        ranks=int(rj.get("n_ranks", marker.get("ranks", 0)) or 0),
        **figs,
        message=str(rj.get("message", "")) or str(marker.get("error", "")),
    )
    return row


def mpiexec() -> str:
    """The MPI launcher: mpiexec.mpich, else mpiexec (CaseError if neither is on PATH)."""
    exe = shutil.which("mpiexec.mpich") or shutil.which("mpiexec")
    if exe is None:
        raise CaseError("mpiexec", "mpiexec.mpich", "not found on PATH")
    return exe


def command(study: Study, run: PlannedRun, run_dir: Path, ranks: int) -> list[str]:
    """The launch command of one run."""
    cmd = [mpiexec(), "-n", str(ranks), sys.executable, "-m", "gimp_par", str(study.base)]
    cmd += ["--out", str(run_dir), "--quiet", "--overwrite"]
    for s in run.overrides:
        cmd += ["--set", s]
    return cmd


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """End the launched job: SIGTERM to its process group, SIGKILL after 10 s."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 10.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def launch(study: Study, run: PlannedRun, run_dir: Path, ranks: int) -> dict[str, Any]:
    """Run one case as an MPI job (own process group, timeout study.timeout_s s) and
    write the launch record study.json into the run directory; returns the record.

    Stale timing.json / study.json of an earlier launch are removed first (gimp_par's
    --overwrite removes only its own files). KeyboardInterrupt ends the job and
    propagates without a record, so the run counts as interrupted.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in (TIMING_FILE, MARKER_FILE):
        (run_dir / name).unlink(missing_ok=True)
    cmd = command(study, run, run_dir, ranks)
    pkg_root = str(Path(__file__).resolve().parents[2])  # the directory holding gimp_par
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH")) if p)
    t0 = time.perf_counter()
    timed_out = False
    with open(run_dir / LOG_FILE, "wb") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
        try:
            rc: int | None = proc.wait(timeout=study.timeout_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            timed_out, rc = True, None
        except BaseException:
            _kill_group(proc)
            raise
    wall = time.perf_counter() - t0
    errors = [
        ln
        for ln in (run_dir / LOG_FILE).read_text(errors="replace").splitlines()
        if ln.startswith("gimp_par: ")
    ]
    record = {
        "params": run.params,
        "overrides": list(run.overrides),
        "command": cmd,
        "ranks": ranks,
        "exit_code": rc,
        "timed_out": timed_out,
        "timeout_s": study.timeout_s,
        "wall_measured_s": round(wall, 3),
        "error": errors[-1] if errors else "",
    }
    tmp = run_dir / (MARKER_FILE + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, run_dir / MARKER_FILE)
    return record


# --------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------


def _columns(study: Study) -> list[str]:
    return [
        "run",
        *study.keys,
        "outcome",
        "reason",
        "wall_s",
        "steps",
        "t_s",
        "h_m",
        "ranks",
        *FIGURES,
        "message",
    ]


def _fmt_csv(v: object) -> str:
    if v is None:
        return ""
    return repr(v) if isinstance(v, float) else str(v)


def _fmt_md(key: str, v: object) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        if key in PERCENT_FIGURES:
            return f"{v:.2%}"
        if key == "h_m":
            return f"{v:.4g}"
        return f"{v:.3g}" if key != "wall_s" else f"{v:.1f}"
    return str(v).replace("|", "/")


def write_tables(
    out: Path, study: Study, rows: list[dict[str, Any]], extra: Sequence[str] = ()
) -> None:
    """Write out/results.csv and out/results.md atomically (one row per finished run)."""
    out.mkdir(parents=True, exist_ok=True)
    cols = _columns(study)
    tmp = out / "results.csv.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_fmt_csv(r[c]) for c in cols])
    os.replace(tmp, out / "results.csv")
    md_cols = [c for c in cols if c not in ("run", "message", "h_m", "t_s")]
    counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
    lines = [
        f"# Study {study.name}: {len(rows)} of {len(study.runs)} runs finished",
        "",
        study.description,
        "",
        f"Base case `{study.base}`; fixed: "
        + (", ".join(f"`{k} = {toml_value(v)}`" for k, v in study.fixed.items()) or "nothing")
        + ". Outcomes: "
        + ", ".join(f"{o} {n}" for o, n in counts.items())
        + ". Errors are mean relative errors (docs/study.md, gimp_par/tools/validate.py).",
        "",
        "| " + " | ".join(md_cols) + " |",
        "|" + "---|" * len(md_cols),
    ]
    for r in rows:
        lines.append("| " + " | ".join(_fmt_md(c, r[c]) for c in md_cols) + " |")
    lines += ["", *extra, ""]
    tmp = out / "results.md.tmp"
    tmp.write_text("\n".join(lines))
    os.replace(tmp, out / "results.md")


def read_rows(out: Path, study: Study) -> list[dict[str, Any]]:
    """Rows of every finished planned run under `out`, in plan order."""
    return [
        collect(out / r.slug, r, study)
        for r in study.runs
        if is_done(out / r.slug, r, study.timeout_s)
    ]


# --------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------


def _swept(study: Study, key: str) -> bool:
    return key in study.keys and len({r.params[key] for r in study.runs}) > 1


def _short(params: Mapping[str, str], keys: Sequence[str]) -> str:
    """Compact label: `a/h=20 cfl=0.5 alpha=0.9` (last segment of each dotted key)."""
    return " ".join(
        f"{'a/h' if k == RESOLUTION else k.rsplit('.', 1)[-1]}={params[k]}" for k in keys
    )


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the non-dominated (cost, error) points, by increasing cost."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def observed_order(h: Sequence[float], err: Sequence[float]) -> float:
    """Least-squares slope of log(err) against log(h): the observed order of convergence."""
    return float(np.polyfit(np.log(np.asarray(h)), np.log(np.asarray(err)), 1)[0])


def make_plots(out: Path, study: Study, rows: list[dict[str, Any]]) -> list[str]:
    """Write the PNGs into out/plots/; returns markdown lines (images, observed orders)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    pdir = out / "plots"
    pdir.mkdir(parents=True, exist_ok=True)
    md: list[str] = ["## Plots", ""]
    err_key = "front_mm_shifted"
    varying = [k for k in study.keys if _swept(study, k)]
    good = [
        r
        for r in rows
        if r["outcome"] in ("stable", "stable_clustered")
        and math.isfinite(r[err_key])
        and r[err_key] > 0
        and math.isfinite(r["wall_s"])
    ]

    # 1. error vs wall time with the Pareto front
    if good:
        fig, ax = plt.subplots(figsize=(7, 4.8))
        pts = [(r["wall_s"], r[err_key]) for r in good]
        for o in ("stable", "stable_clustered"):
            sel = [p for p, r in zip(pts, good, strict=True) if r["outcome"] == o]
            if sel:
                ax.plot(*zip(*sel, strict=True), "o", color=OUTCOME_COLOURS[o], label=o, ms=5)
        front = pareto_front(pts)
        fx, fy = [pts[i][0] for i in front], [pts[i][1] for i in front]
        ax.step(fx, fy, where="post", color="k", lw=1, label="Pareto front")
        ax.plot(fx, fy, "o", mfc="none", mec="k", ms=10)
        for i in front:
            ax.annotate(
                _short(good[i], varying),
                pts[i],
                fontsize=6,
                xytext=(4, 4),
                textcoords="offset points",
            )
        ax.set(
            xscale="log",
            yscale="log",
            xlabel="wall time (s)",
            ylabel="front error vs Martin & Moyce, shifted (fraction)",
            title=f"{study.name}: accuracy vs cost",
        )
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(pdir / "error_vs_wall.png", dpi=120)
        plt.close(fig)
        md.append("![error vs wall time](plots/error_vs_wall.png)")
        md.append("")
        md.append(
            "Pareto front (wall s, front error): "
            + "; ".join(
                f"{_short(good[i], varying)} ({pts[i][0]:.1f} s, {pts[i][1]:.2%})" for i in front
            )
        )
        md.append("")
        print("Pareto front:", "; ".join(good[i]["run"] for i in front))

    # 2. error vs resolution with the observed order
    if _swept(study, RESOLUTION) and good:
        others = [k for k in study.keys if k != RESOLUTION]
        series: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        for r in good:
            series.setdefault(tuple(r[k] for k in others), []).append(r)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
        drawn = False
        for key, ax in zip((err_key, "height_mm_tau2"), axes, strict=True):
            for ident, rs in series.items():
                rs = sorted(
                    (r for r in rs if math.isfinite(r[key]) and r[key] > 0), key=lambda r: r["h_m"]
                )
                if len({r["h_m"] for r in rs}) < 2:
                    continue
                h = [r["h_m"] for r in rs]
                e = [r[key] for r in rs]
                p = observed_order(h, e)
                label = _short(
                    dict(zip(others, ident, strict=True)), [k for k in others if _swept(study, k)]
                )
                ax.plot(h, e, "o-", label=f"{label}: p = {p:.2f}")
                print(f"observed order ({key} vs h) {label or 'all'}: p = {p:.3f}")
                md.append(f"- observed order of {key} vs h, {label or 'all'}: p = {p:.2f}")
                drawn = True
            ax.set(
                xscale="log", yscale="log", xlabel="h = a / (a/h) (m)", ylabel=f"{key} (fraction)"
            )
            ax.grid(alpha=0.3, which="both")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        fig.suptitle(f"{study.name}: error vs resolution (p: least-squares slope in log-log)")
        fig.tight_layout()
        if drawn:
            fig.savefig(pdir / "error_vs_resolution.png", dpi=120)
            md += ["", "![error vs resolution](plots/error_vs_resolution.png)", ""]
        plt.close(fig)

    # 3. stability maps
    for kx, ky in STABILITY_PAIRS:
        if not (_swept(study, kx) and _swept(study, ky)):
            continue
        others = [k for k in study.keys if k not in (kx, ky)]
        groups: dict[tuple[str, ...], list[dict[str, Any]]] = {}
        for r in rows:
            groups.setdefault(tuple(r[k] for k in others), []).append(r)
        groups = {
            g: rs
            for g, rs in groups.items()
            if len({r[kx] for r in rs}) > 1 and len({r[ky] for r in rs}) > 1
        }
        if not groups:
            continue
        fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 4.8), squeeze=False)
        for ax, (g, rs) in zip(axes[0], sorted(groups.items()), strict=True):
            xs = sorted({r[kx] for r in rs}, key=float)
            ys = sorted({r[ky] for r in rs}, key=float)
            for r in rs:
                i, j = xs.index(r[kx]), ys.index(r[ky])
                ax.add_patch(
                    plt.Rectangle((i - 0.5, j - 0.5), 1, 1, color=OUTCOME_COLOURS[r["outcome"]])
                )
                ax.text(
                    i,
                    j,
                    r["reason"].split(":")[0] if r["outcome"] == "failed" else "",
                    ha="center",
                    va="center",
                    fontsize=6,
                )
            ax.set(
                xlim=(-0.5, len(xs) - 0.5),
                ylim=(-0.5, len(ys) - 0.5),
                xlabel=kx,
                ylabel=ky if ky != RESOLUTION else "resolution a/h",
                title=_short(dict(zip(others, g, strict=True)), others),
                xticks=range(len(xs)),
                yticks=range(len(ys)),
                xticklabels=xs,
                yticklabels=ys,
            )
        handles = [Patch(color=c, label=o) for o, c in OUTCOME_COLOURS.items()]
        fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
        fig.tight_layout(rect=(0, 0.07, 1, 1))
        name = f"stability_{kx.rsplit('.', 1)[-1]}_{ky.rsplit('.', 1)[-1]}.png"
        fig.savefig(pdir / name, dpi=120)
        plt.close(fig)
        md += [f"![stability map {kx} x {ky}](plots/{name})", ""]
    return md if len(md) > 2 else []


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser."""
    p = argparse.ArgumentParser(
        prog="python -m gimp_par.study",
        description="Run a gimp_par parameter study (docs/study.md).",
    )
    p.add_argument("study", type=Path, help="study file (TOML)")
    p.add_argument("--out", type=Path, default=None, help="study directory (default runs/<name>)")
    p.add_argument("--ranks", type=int, default=None, help="MPI ranks per run (default: study's)")
    p.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="skip finished runs (default); --no-resume reruns every run",
    )
    p.add_argument("--dry-run", action="store_true", help="validate and print the plan only")
    p.add_argument(
        "--plots-only",
        action="store_true",
        help="no runs: rebuild the tables and plots from the run directories",
    )
    p.add_argument("--no-plots", action="store_true", help="no plots after the runs")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 whatever the runs' outcomes,
    2 for a bad study file or option, 130 when interrupted)."""
    args = build_parser().parse_args(argv)
    try:
        study = load_study(args.study)
        ranks = study.ranks if args.ranks is None else args.ranks
        if ranks < 1:
            raise CaseError("--ranks", ranks, "must be >= 1")
        if not (args.dry_run or args.plots_only):
            mpiexec()
    except CaseError as e:
        print(f"gimp_par.study: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out if args.out is not None else Path("runs") / study.name
    n = len(study.runs)
    print(
        f"study '{study.name}': {n} runs ({study.n_combinations - n} duplicates removed), "
        f"base {study.base}, {ranks} rank(s) per run -> {out}"
    )
    if args.dry_run:
        for i, r in enumerate(study.runs, 1):
            done = args.resume and is_done(out / r.slug, r, study.timeout_s)
            print(
                f"[{i}/{n}] {'skip' if done else 'run '} {r.slug}: --set "
                + " --set ".join(r.overrides)
            )
        return 0
    if not args.plots_only:
        fresh: set[str] = set()

        def rows_now() -> list[dict[str, Any]]:
            return [
                collect(out / r.slug, r, study)
                for r in study.runs
                if (args.resume or r.slug in fresh) and is_done(out / r.slug, r, study.timeout_s)
            ]

        write_tables(out, study, rows_now())
        try:
            for i, r in enumerate(study.runs, 1):
                rd = out / r.slug
                if args.resume and is_done(rd, r, study.timeout_s):
                    print(f"[{i}/{n}] {r.slug}: finished earlier, skipped", flush=True)
                    continue
                print(f"[{i}/{n}] {r.slug}: running ...", flush=True)
                launch(study, r, rd, ranks)
                fresh.add(r.slug)
                row = collect(rd, r, study)
                print(
                    f"[{i}/{n}] {r.slug}: {row['outcome']} {row['reason']} "
                    f"({row['wall_s']:.1f} s, {_fmt_csv(row['steps']) or '?'} steps, front "
                    f"{row['front_mm_shifted']:.2%})",
                    flush=True,
                )
                write_tables(out, study, rows_now())
        except KeyboardInterrupt:
            write_tables(out, study, rows_now())
            print("gimp_par.study: interrupted; the tables hold the finished runs", file=sys.stderr)
            return 130
        rows = rows_now()
    else:
        rows = read_rows(out, study)
    extra = [] if args.no_plots else make_plots(out, study, rows)
    write_tables(out, study, rows, extra)
    print(f"{len(rows)} rows -> {out / 'results.csv'}, {out / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
