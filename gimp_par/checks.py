"""Checks of the scene library against analytic values (the dam break has gimp_par.validate).

    python -m gimp_par.checks KIND RUN_DIR      # KIND: standing_wave, free_fall, hydrostatic

Each check reads a finished run (case.toml with the run's overrides from run.json, and
timeseries.csv), prints its figures with the tolerance, writes RUN_DIR/checks.json and
exits 0 when every figure is within its tolerance, 1 when one is not, 2 on bad input.

- standing_wave: the period of the surface elevation at the left wall (mean spacing of
  its zero crossings, x 2) against linear theory `omega^2 = g k tanh(k d)`, `k = 2 pi /
  wavelength` of the first block's wavy top, `d` its mean depth (y1). Tolerance 3%.
- free_fall: the centre of mass `y_c = PE / (M g)` against `y_c(0) - g t^2 / 2` while
  the block's lowest particle is (analytically) more than one cell above the floor: the
  largest error over that window relative to the distance fallen at its end, at most 1%.
  Reported, not gated: how far the block departs from a rigid fall (the largest interior
  mass spread, and the smallest particle distance over the initial spacing): the light
  phase pushed around the block and the mixed water/air faces at its edges deform it
  (measured over the window: spread up to 0.17, distance down to 0.80; docs/validation.md).
- hydrostatic: the probe nearest the floor against `rho g (H - y) + eps rho g (H_tank - H)`
  (1%) and the largest speed after t = 0.5 s against `sqrt(g H)` (1%).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.case import Case, CaseError, parse_case

STANDING_WAVE_TOLERANCE = 0.03  # at 40 cells of depth (first order in h: 3.5% at 20, 2.0% at 40)
FREE_FALL_TOLERANCE = 0.01
HYDROSTATIC_TOLERANCE = 0.01


def load_run(run_dir: Path) -> tuple[Case, dict[str, np.ndarray]]:
    """The case of a finished run (with its overrides) and its time series by column."""
    run_dir = Path(run_dir)
    try:
        text = (run_dir / "case.toml").read_text(encoding="utf-8")
        info = json.loads((run_dir / "run.json").read_text(encoding="utf-8"))
        with (run_dir / "timeseries.csv").open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError) as e:
        raise CaseError("RUN_DIR", str(run_dir), f"is not a finished gimp_par run ({e})") from None
    overrides = json.loads(info.get("provenance", {}).get("overrides", "[]"))
    case = parse_case(text, str(run_dir / "case.toml"), overrides)
    if not rows:
        raise CaseError("RUN_DIR", str(run_dir), "has an empty time series")
    cols = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    return case, cols


def zero_crossings(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Times (s) where y changes sign, by linear interpolation."""
    s = np.sign(y)
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    return t[idx] - y[idx] * (t[idx + 1] - t[idx]) / (y[idx + 1] - y[idx])


def standing_wave(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    b = case.fluid.blocks[0]
    if not b.amplitude > 0.0:
        raise CaseError("fluid.blocks[0].surface_amplitude", b.amplitude,
                        "a standing-wave check needs a wavy top (> 0)")
    g = math.hypot(*case.physics.gravity)
    k = 2.0 * math.pi / b.wavelength
    d = b.y1 - b.y0
    period_theory = 2.0 * math.pi / math.sqrt(g * k * math.tanh(k * d))
    crossings = zero_crossings(ts["time"], ts["height"] - b.y1)
    if crossings.size < 3:
        raise CaseError("time.end", case.time.end, "too short: fewer than 3 zero crossings "
                        "of the surface elevation")
    period = 2.0 * float(np.mean(np.diff(crossings)))
    err = abs(period - period_theory) / period_theory
    return {"period_s": period, "period_theory_s": period_theory, "crossings": int(crossings.size),
            "amplitude_m": b.amplitude, "kd": k * d,
            "figures": {"period_error": (err, STANDING_WAVE_TOLERANCE)}}


def free_fall(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    g = math.hypot(*case.physics.gravity)
    t, pe, mass = ts["time"], ts["potential_energy"], ts["mass"]
    yc = pe / (mass * g)
    lowest = min(b.y0 for b in case.fluid.blocks) + 0.5 * case.particles.spacing
    t_window = math.sqrt(2.0 * max(lowest - case.grid.cell_size, 0.0) / g)
    m = (t > 0) & (t <= t_window)
    if m.sum() < 3:
        raise CaseError("output.timeseries_interval", case.output.timeseries_interval,
                        "too coarse: fewer than 3 rows before the block nears the floor")
    analytic = yc[0] - 0.5 * g * t[m] ** 2
    fallen = 0.5 * g * t[m][-1] ** 2
    err = float(np.max(np.abs(yc[m] - analytic))) / fallen
    spread = ts["mass_spread"][m]
    spread_max = float(np.nanmax(spread)) if np.any(np.isfinite(spread)) else 0.0
    dmin = float(np.nanmin(ts["min_distance"][m])) / case.particles.spacing
    return {"window_s": t_window, "rows": int(m.sum()), "fallen_m": fallen,
            "mass_spread_max": spread_max, "min_distance_over_spacing": dmin,
            "figures": {"centre_of_mass_error": (err, FREE_FALL_TOLERANCE)}}


def hydrostatic(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    g = math.hypot(*case.physics.gravity)
    rho, eps = case.fluid.density, case.method.air_density_ratio
    depth = max(b.y1 for b in case.fluid.blocks)
    if not case.probes:
        raise CaseError("probes", "none", "a hydrostatic check needs a probe near the floor")
    probe = min(case.probes, key=lambda p: p.y)
    expected = rho * g * (depth - probe.y) + eps * rho * g * (case.tank.height - depth)
    p = ts[f"p_{probe.name}"][1:]
    p_err = float(np.max(np.abs(p - expected))) / expected
    late = ts["time"] >= min(0.5, 0.5 * case.time.end)
    vmax = float(np.max(ts["max_speed"][late]))
    return {"probe": probe.name, "expected_pa": expected,
            "figures": {"bottom_pressure_error": (p_err, HYDROSTATIC_TOLERANCE),
                        "max_speed_over_sqrt_gH": (vmax / math.sqrt(g * depth),
                                                   HYDROSTATIC_TOLERANCE)}}


CHECKS = {"standing_wave": standing_wave, "free_fall": free_fall, "hydrostatic": hydrostatic}


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or args[0] not in CHECKS:
        print(f"usage: python -m gimp_par.checks {{{','.join(CHECKS)}}} RUN_DIR", file=sys.stderr)
        return 2
    kind, run_dir = args[0], Path(args[1])
    try:
        case, ts = load_run(run_dir)
        result = CHECKS[kind](case, ts)
    except CaseError as e:
        print(f"gimp_par.checks: error: {e}", file=sys.stderr)
        return 2
    ok = True
    print(f"{kind} check of {run_dir}:")
    for k, v in result.items():
        if k != "figures":
            print(f"  {k} = {v:.6g}" if isinstance(v, float) else f"  {k} = {v}")
    for name, (value, tol) in result["figures"].items():
        passed = value <= tol
        ok &= passed
        print(f"  {name} = {value:.4g} (tolerance {tol:g}): {'ok' if passed else 'NOT MET'}")
    result["figures"] = {k: {"value": v, "tolerance": t, "met": bool(v <= t)}
                         for k, (v, t) in result["figures"].items()}
    (run_dir / "checks.json").write_text(json.dumps({"kind": kind, **result}, indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
