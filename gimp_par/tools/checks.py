"""Checks of the scene library against analytic values (the dam break has gimp_par.tools.validate).

    python -m gimp_par.checks KIND RUN_DIR
    # KIND: standing_wave, free_fall, hydrostatic, filling_tank, ritter_outflow, taylor_green,
    #       lobovsky, porous_column, porous_falling_head, porous_dam_break, dupuit_dam

Each check reads a finished run (case.toml with the run's overrides from run.json, and
timeseries.csv), prints its figures with the tolerance, writes RUN_DIR/checks.json and
exits 0 when every figure is within its tolerance, 1 when one is not, 2 on bad input.

- standing_wave: the period of the surface elevation at the left wall (mean spacing of
  its zero crossings, x 2) against linear theory `omega^2 = g k tanh(k d)`, `k = 2 pi /
  wavelength` of the first block's wavy top, `d` its mean depth (y1). Tolerance 3%.
  Reported, not gated: the damping rate of the oscillation of the probe nearest the
  floor (oscillation_decay; the linear wave is inviscid, so it is the method's own).
- free_fall: the centre of mass `y_c = PE / (M g)` against `y_c(0) - g t^2 / 2` while
  the block's lowest particle is (analytically) more than one cell above the floor: the
  largest error over that window relative to the distance fallen at its end, at most 1%.
  Reported, not gated: how far the block departs from a rigid fall (the largest interior
  mass spread, and the smallest particle distance over the initial spacing): the light
  phase pushed around the block and the mixed water/air faces at its edges deform it
  (measured over the window: spread up to 0.17, distance down to 0.80; docs/validation.md).
- hydrostatic: the probe nearest the floor against `rho g (H - y) + eps rho g (H_tank - H)`
  (1%) and the largest speed after t = 0.5 s against `sqrt(g H)` (1%).
- filling_tank (one inflow, no outflow): the level H(t) = H0 + U L (clip(t) - start) / W
  of the first block's depth H0 and the inflowed volume. The fluid volume in the tank at
  the end against H W (within one particle layer of the inflow: s / (U (stop - start)));
  the probe nearest the floor against hydrostatics of H(t), `rho g (H - y) + eps rho g
  (H_tank - H)`: while filling (0.1 s after the start to the stop), the mean deviation
  relative to the whole rise `rho g (H_end - H0)`, at most 10% (sloshing and the inflow's
  momentum); once settled (0.2 s after the stop), the largest deviation relative to the
  pressure, at most 2%.
- ritter_outflow: the outflow rate, the least-squares slope of the fluid volume in the
  tank over 0.3 s to min(end, length / sqrt(g H0)), against Ritter's dam-break discharge
  `(8/27) sqrt(g) H0^(3/2)` (the depth H0 of the first block), at most 3%.
- taylor_green (one block with a Taylor-Green field filling a closed free-slip tank, no
  gravity): with viscosity, the kinetic-energy decay rate, minus the least-squares slope
  of log KE over the time series, against `2 nu pi^2 (1/W^2 + 1/H^2)` (`4 nu (pi/L)^2`
  in a square), at most 2% (the target at 64 x 64 cells). Reported, not gated, with or
  without viscosity: the fraction of the initial KE lost over one turnover time W / |U|
  (or up to the run's end if it is shorter), and with viscosity the part of it beyond
  the exact solution's loss; without viscosity that whole loss is the scheme's own
  (numerical) dissipation.
- lobovsky: the wall pressure of Lobovsky et al. (2014), `lobovsky()` below.
- porous_column, porous_falling_head, porous_dam_break, dupuit_dam: the porous media of
  issue 22 (docs/validation.md, "Porous media"): the falling column's Darcy spin-up and
  Forchheimer speed (1%), the falling head's rate (3%), Lin (1998)'s measured surface
  (0.015 m RMS per time), the Dupuit dam's discharge (3%); their functions below.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.config.model import Case
from gimp_par.errors import CaseError
from gimp_par.run import rundir

STANDING_WAVE_TOLERANCE = 0.03  # at 40 cells of depth (measured 3.1% at 20, 2.1% at 40)
FREE_FALL_TOLERANCE = 0.01
HYDROSTATIC_TOLERANCE = 0.01
FILLING_RISE_TOLERANCE = 0.10  # measured 4.7% at 2 x 2 per cell, h = 5 mm
FILLING_SETTLED_TOLERANCE = 0.02  # measured 1.1%
RITTER_TOLERANCE = 0.03  # measured +1.6% at 10 cells of depth, +1.1% at 20
TAYLOR_GREEN_TOLERANCE = 0.02  # the target at 64 x 64 cells (docs/validation.md)


def load_run(run_dir: Path) -> tuple[Case, dict[str, np.ndarray]]:
    """The case of a finished run (with its overrides) and its time series by column."""
    run_dir = Path(run_dir)
    try:
        rundir.require_finished(run_dir)
        case = rundir.read_case(run_dir)
        cols = rundir.read_timeseries(run_dir)
    except rundir.RunDirError as e:
        raise CaseError("RUN_DIR", str(run_dir), e.why) from None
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
    rate, extrema = math.nan, 0
    if case.probes:
        probe = min(case.probes, key=lambda q: q.y)
        rate, extrema = oscillation_decay(ts["time"], ts[f"p_{probe.name}"])
    return {"period_s": period, "period_theory_s": period_theory, "crossings": int(crossings.size),
            "amplitude_m": b.amplitude, "kd": k * d, "damping_rate_per_s": rate,
            "amplitude_ratio_per_period": math.exp(-rate * period_theory),
            "damping_extrema": extrema,
            "figures": {"period_error": (err, STANDING_WAVE_TOLERANCE)}}


def oscillation_decay(t: np.ndarray, signal: np.ndarray, t_start: float = 0.05
                      ) -> tuple[float, int]:
    """The decay rate gamma (1/s) of an oscillating signal after t_start (s): minus the
    least-squares slope of log(amplitude) against time, each amplitude half the
    difference of two successive extrema (so a slowly drifting mean drops out), the
    extrema being the signal's largest deviation from its linear trend between successive
    zero crossings of that deviation. Also returns how many amplitudes it used (nan if
    fewer than 3). For the standing wave the signal is the pressure of the probe nearest
    the floor, an integral of the whole column above it: the wall elevation, read from the
    particles of one cell column, scatters by a particle spacing."""
    m = t > t_start
    tm, sm = t[m], signal[m]
    if tm.size < 4:
        return math.nan, 0
    dev = sm - np.polyval(np.polyfit(tm, sm, 1), tm)
    crossings = zero_crossings(tm, dev)
    times, values = [], []
    for a, b in zip(crossings[:-1], crossings[1:], strict=True):
        w = (tm > a) & (tm < b)
        if w.any():
            k = int(np.argmax(np.abs(dev[w])))
            times.append(tm[w][k])
            values.append(sm[w][k])
    tk, vk = np.array(times), np.array(values)
    amp = 0.5 * np.abs(np.diff(vk))
    if amp.size < 3 or amp.min() <= 0.0:
        return math.nan, int(amp.size)
    slope = np.polyfit(0.5 * (tk[1:] + tk[:-1]), np.log(amp), 1)[0]
    return -float(slope), int(amp.size)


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


def _inflow_level(case: Case, t: np.ndarray
                  ) -> tuple[np.ndarray, float, float, float, float]:
    """Level H(t) (m) of a tank filled by its one inflow, the start and stop times (s),
    the inflowed volume (m^2 per unit depth) and the inflow's length (m)."""
    inflows = [p for p in case.ports if p.kind == "inflow"]
    if len(inflows) != 1 or any(p.kind == "outflow" for p in case.ports):
        raise CaseError("inflows", len(inflows), "a filling-tank check needs one inflow and "
                        "no outflow")
    f = inflows[0]
    stop = min(f.stop, case.time.end)
    if not stop > f.start + 0.1:
        raise CaseError("inflows[0].stop", f.stop, "the inflow must last more than 0.1 s")
    added = f.speed * (f.hi - f.lo) * (stop - f.start)
    h0 = case.fluid.blocks[0].y1
    level = h0 + f.speed * (f.hi - f.lo) * (np.clip(t, f.start, stop) - f.start) / case.tank.width
    return level, f.start, stop, added, f.hi - f.lo


def filling_tank(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    g = math.hypot(*case.physics.gravity)
    rho, eps = case.fluid.density, case.method.air_density_ratio
    t = ts["time"]
    level, start, stop, added, length = _inflow_level(case, t)
    if not case.probes:
        raise CaseError("probes", "none", "a filling-tank check needs a probe near the floor")
    probe = min(case.probes, key=lambda p: p.y)
    if t[-1] < stop + 0.3:
        raise CaseError("time.end", case.time.end, f"must reach 0.3 s past the inflow's stop "
                        f"({stop!r} s) to settle")
    volume0 = sum(b.n_particles(case.particles.spacing) for b in case.fluid.blocks) \
        * case.particles.spacing ** 2
    volume_end = float(ts["mass"][-1]) / rho
    s = case.particles.spacing
    volume_err = abs(volume_end - volume0 - added) / added
    hydro = rho * g * (level - probe.y) + eps * rho * g * (case.tank.height - level)
    p = ts[f"p_{probe.name}"]
    rise = rho * g * (level[-1] - level[0])
    filling = (t >= start + 0.1) & (t <= stop)
    settled = t >= stop + 0.2
    rise_err = abs(float(np.mean(p[filling] - hydro[filling]))) / rise
    settled_err = float(np.max(np.abs(p[settled] - hydro[settled]) / hydro[settled]))
    return {"probe": probe.name, "inflow_volume_m2": added, "final_level_m": float(level[-1]),
            "volume_end_m2": volume_end,
            "figures": {"volume_error": (volume_err, s * length / added),
                        "filling_pressure_error": (rise_err, FILLING_RISE_TOLERANCE),
                        "settled_pressure_error": (settled_err, FILLING_SETTLED_TOLERANCE)}}


def ritter_outflow(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    if not any(p.kind == "outflow" for p in case.ports):
        raise CaseError("outflows", "none", "a Ritter outflow check needs an outflow segment")
    g = math.hypot(*case.physics.gravity)
    h0 = case.fluid.blocks[0].y1 - case.fluid.blocks[0].y0
    length = case.fluid.blocks[0].x1 - case.fluid.blocks[0].x0
    t_end = min(float(ts["time"][-1]), length / math.sqrt(g * h0))
    t = ts["time"]
    window = (t >= 0.3) & (t <= t_end)
    if window.sum() < 5:
        raise CaseError("time.end", case.time.end, "too short: fewer than 5 rows in the "
                        "window from 0.3 s to length / sqrt(g H0)")
    volume = ts["mass"] / case.fluid.density
    rate = -float(np.polyfit(t[window], volume[window], 1)[0])
    q = 8.0 / 27.0 * math.sqrt(g) * h0 ** 1.5
    return {"depth_m": h0, "window_s": [0.3, t_end], "rate_m2_per_s": rate,
            "ritter_m2_per_s": q,
            "figures": {"outflow_rate_error": (abs(rate - q) / q, RITTER_TOLERANCE)}}


def taylor_green(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    blocks = case.fluid.blocks
    walls = case.tank.walls
    sides = (walls.left, walls.right, walls.bottom, walls.top)
    if len(blocks) != 1 or not blocks[0].taylor_green != 0.0:
        raise CaseError("fluid.blocks", len(blocks), "a Taylor-Green check needs one block "
                        "with taylor_green_amplitude != 0")
    b = blocks[0]
    width, height = b.x1 - b.x0, b.y1 - b.y0
    tol = 1e-9 * max(case.tank.width, case.tank.height)
    if (abs(b.x0) > tol or abs(b.y0) > tol or abs(width - case.tank.width) > tol
            or abs(height - case.tank.height) > tol or b.amplitude > 0.0):
        raise CaseError("fluid.blocks[0]", {"x": [b.x0, b.x1], "y": [b.y0, b.y1]},
                        "must fill the tank (a flat block from (0, 0) to (tank.width, "
                        "tank.height)) for the exact solution")
    if any(w != "free-slip" for w in sides):
        raise CaseError("tank.walls", list(sides), "a Taylor-Green check needs four "
                        "free-slip walls (the exact solution's boundary)")
    if case.ports:
        raise CaseError(f"{case.ports[0].kind}s", len(case.ports), "a Taylor-Green check "
                        "needs a closed tank: no inflow or outflow segments")
    if case.obstacles:
        raise CaseError("obstacles", len(case.obstacles), "a Taylor-Green check needs a "
                        "tank without obstacles")
    if any(g != 0.0 for g in case.physics.gravity):
        raise CaseError("physics.gravity", list(case.physics.gravity),
                        "a Taylor-Green check needs no gravity ([0, 0])")
    t, ke = ts["time"], ts["kinetic_energy"]
    if t.size < 5 or not np.all(ke > 0.0):
        raise CaseError("output.timeseries_interval", case.output.timeseries_interval,
                        "too coarse or the run too short: fewer than 5 rows with kinetic "
                        "energy > 0")
    nu = case.fluid.viscosity / case.fluid.density
    rate_theory = 2.0 * nu * math.pi ** 2 * (1.0 / width ** 2 + 1.0 / height ** 2)
    turnover = width / abs(b.taylor_green)
    t_loss = min(turnover, float(t[-1]))
    lost = 1.0 - float(np.interp(t_loss, t, ke)) / float(ke[0])
    result: dict[str, Any] = {
        "nu_m2_per_s": nu, "turnover_s": turnover, "rows": int(t.size),
        "energy_lost_over_s": t_loss, "energy_lost": lost,
    }
    rate = -float(np.polyfit(t, np.log(ke), 1)[0])
    result["decay_rate_per_s"] = rate
    if nu == 0.0:
        result["figures"] = {}
        return result
    lost_theory = 1.0 - math.exp(-rate_theory * t_loss)
    result.update({"decay_rate_theory_per_s": rate_theory,
                   "decay_rate_signed_error": (rate - rate_theory) / rate_theory,
                   "energy_lost_theory": lost_theory,
                   "energy_lost_beyond_theory": lost - lost_theory})
    result["figures"] = {"decay_rate_error": (abs(rate - rate_theory) / rate_theory,
                                              TAYLOR_GREEN_TOLERANCE)}
    return result


# -- Lobovsky et al. (2014): wall pressure of a dam break ------------------------------
LOBOVSKY_SENSORS = (  # (name, height on the downstream wall (m), reference file)
    ("sensor1", 0.003, "Lobovsky2014_H300_sensor1_z3mm_pysph.csv"),
    ("sensor3", 0.030, "Lobovsky2014_H300_sensor3_z30mm_pysph.csv"),
    ("sensor4", 0.080, "Lobovsky2014_H300_sensor4_z80mm_pysph.csv"),
)
LOBOVSKY_GEOMETRY = (0.3, 0.6, 1.61)  # column height H, column length, tank length (m)
LOBOVSKY_ARRIVAL_THRESHOLD = 0.1  # p/(rho g H): above every pre-impact reading of the data
#   (at most 0.023, the sensors' offset), below every sensor's plateau (about 0.5)
LOBOVSKY_PLATEAU = (3.5, 5.5)  # tstar window, from the data only: every sensor's impact peak
#   has decayed by tstar 3.4, the second impact (the run-up falling back) starts at 5.7-5.8
LOBOVSKY_ARRIVAL_TOLERANCE = 0.05
LOBOVSKY_PLATEAU_TOLERANCE = 0.15


def first_crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """The first time (same unit as t) y exceeds level, linear between samples; nan if never."""
    above = np.flatnonzero(y > level)
    if above.size == 0:
        return float("nan")
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) * (t[k] - t[k - 1]) / (y[k] - y[k - 1]))


def window_mean(t: np.ndarray, y: np.ndarray, t0: float, t1: float) -> float:
    """Time average of the piecewise-linear curve (t, y) over [t0, t1] (t increasing; rows
    that share a t are a vertical step); nan unless the curve covers the window."""
    if t.size < 2 or t[0] > t0 or t[-1] < t1:
        return float("nan")
    grid = np.union1d(np.clip(t, t0, t1), [t0, t1])
    # the curve's value on each sub-interval's midpoint (np.interp keeps the last of equal t)
    mid = 0.5 * (grid[1:] + grid[:-1])
    return float(np.sum(np.interp(mid, t, y) * np.diff(grid)) / (t1 - t0))


def lobovsky_figures(tstar_sim: np.ndarray, p_sim: np.ndarray, tstar_ref: np.ndarray,
                     p_ref: np.ndarray) -> dict[str, float]:
    """Arrival (tstar) and plateau mean (p/(rho g H)) of one sensor in the run and the data,
    and their relative errors; every input is dimensionless."""
    a_sim = first_crossing(tstar_sim, p_sim, LOBOVSKY_ARRIVAL_THRESHOLD)
    a_ref = first_crossing(tstar_ref, p_ref, LOBOVSKY_ARRIVAL_THRESHOLD)
    m_sim = window_mean(tstar_sim, p_sim, *LOBOVSKY_PLATEAU)
    m_ref = window_mean(tstar_ref, p_ref, *LOBOVSKY_PLATEAU)
    return {"arrival_sim": a_sim, "arrival_ref": a_ref,
            "arrival_error": abs(a_sim - a_ref) / a_ref if math.isfinite(a_sim) else math.inf,
            "plateau_sim": m_sim, "plateau_ref": m_ref,
            "plateau_error": abs(m_sim - m_ref) / m_ref if math.isfinite(m_sim) else math.inf,
            "peak_sim": float(np.max(p_sim)), "peak_ref": float(np.max(p_ref))}


def lobovsky_series(case: Case, ts: dict[str, np.ndarray]
                    ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per sensor, the run's tstar = t sqrt(g/H) and gauge wall pressure p/(rho g H): the
    probe's pressure minus the light phase's column above it, eps rho g (H_tank - z), so
    that still air reads 0 as the sensor does."""
    col = case.fluid.blocks[0] if case.fluid.blocks else None
    want = LOBOVSKY_GEOMETRY
    got = (col.y1 - col.y0, col.x1 - col.x0, case.tank.width) if col else (0.0, 0.0, 0.0)
    if col is None or col.x0 != 0.0 or col.y0 != 0.0 or not np.allclose(got, want, rtol=1e-9):
        raise CaseError("fluid.blocks[0]", list(got), f"a Lobovsky check needs the column "
                        f"H = {want[0]} m, {want[1]} m long at the left wall of a {want[2]} m "
                        "tank (cases/lobovsky_2014.toml)")
    g = math.hypot(*case.physics.gravity)
    rho, eps, height = case.fluid.density, case.method.air_density_ratio, want[0]
    found = {}
    for name, z, _ in LOBOVSKY_SENSORS:
        probe = next((p for p in case.probes if abs(p.x - case.tank.width) < 1e-9
                      and abs(p.y - z) < 1e-9), None)
        if probe is None:
            raise CaseError("probes", [p.name for p in case.probes], f"a Lobovsky check needs a "
                            f"probe on the downstream wall at [{case.tank.width!r}, {z!r}] "
                            f"({name})")
        found[name] = (probe.name, z)
    out = {}
    for name, (probe_name, z) in found.items():
        p = ts[f"p_{probe_name}"] - eps * rho * g * (case.tank.height - z)
        out[name] = (ts["time"] * math.sqrt(g / height), p / (rho * g * height))
    return out


def lobovsky(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """Lobovsky et al. (2014), H = 300 mm: per wall sensor, the arrival of the impact (the
    first tstar with p/(rho g H) > 0.1, in the run and in the data) within 5%, and the mean
    p/(rho g H) over tstar 3.5-5.5 (the plateau after the impact) within 15%. The impact
    peak is printed, not compared (it scatters from run to run in the experiment)."""
    from gimp_par.tools.validate import load_reference  # refdata reader, gimp_par/refdata only

    series = lobovsky_series(case, ts)
    tstar_end = float(series["sensor1"][0][-1])
    if tstar_end < LOBOVSKY_PLATEAU[1]:
        raise CaseError("time.end", case.time.end, f"too short: reaches tstar {tstar_end:.3f}, "
                        f"the plateau window ends at tstar {LOBOVSKY_PLATEAU[1]}")
    result: dict[str, Any] = {"reading": "wall probes (docs/method.md section 8)",
                              "arrival_threshold_p_over_rho_g_H": LOBOVSKY_ARRIVAL_THRESHOLD,
                              "plateau_window_tstar": list(LOBOVSKY_PLATEAU),
                              "removed_particles": int(ts["removed"][-1]) if "removed" in ts
                              else 0}
    figures = {}
    for name, _, fname in LOBOVSKY_SENSORS:
        ref = load_reference(fname)
        f = lobovsky_figures(*series[name], ref[:, 0], ref[:, 1])
        result.update({f"{name}_{k}": v for k, v in f.items() if not k.endswith("error")})
        figures[f"{name}_arrival_error"] = (f["arrival_error"], LOBOVSKY_ARRIVAL_TOLERANCE)
        figures[f"{name}_plateau_error"] = (f["plateau_error"], LOBOVSKY_PLATEAU_TOLERANCE)
    result["figures"] = figures
    return result


POROUS_COLUMN_TOLERANCE = 0.01  # issue 22: the spin-up and the steady speed within 1%


def porous_column(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """Water falling from rest through the porous column of cases/porous_column.toml:
    pressure 0 at both ends, so `(1 + C) du/dt = g - A u - B u^2` for the pore speed u
    (A = n a, B = n^2 b of the zone; docs/method.md, "Porous media"). The measured u is
    the mean speed from the kinetic energy, `sqrt(2 KE / M)`; its steady value against
    the root of `A u + B u^2 = g`, and with B = 0 the whole curve against
    `u_inf (1 - exp(-t / t_d))`, `t_d = (1 + C) / A`."""
    if len(case.porous) != 1:
        raise CaseError("porous", len(case.porous), "a porous column check needs exactly "
                        "one porous zone")
    z = case.porous[0]
    g = math.hypot(*case.physics.gravity)
    a, b = z.porosity * z.linear, z.porosity ** 2 * z.quadratic
    if a <= 0.0:
        raise CaseError("porous[0].closure", z.closure, "a porous column check needs a "
                        "linear (Darcy) resistance")
    u_inf = g / a if b == 0.0 else (-a + math.sqrt(a * a + 4.0 * b * g)) / (2.0 * b)
    t_d = (1.0 + z.added_mass) / a
    t = ts["time"][1:]
    u = np.sqrt(2.0 * ts["kinetic_energy"][1:] / ts["mass"][1:])
    figures = {"steady_speed_error": (abs(float(u[-1]) - u_inf) / u_inf,
                                      POROUS_COLUMN_TOLERANCE)}
    result: dict[str, Any] = {"u_inf_m_s": u_inf, "t_d_s": t_d, "u_end_m_s": float(u[-1]),
                              "end_over_t_d": float(t[-1]) / t_d}
    if b == 0.0:
        exact = u_inf * (1.0 - np.exp(-t / t_d))
        figures["spin_up_error"] = (float(np.max(np.abs(u - exact))) / u_inf,
                                    POROUS_COLUMN_TOLERANCE)
    result["figures"] = figures
    return result


FALLING_HEAD_TOLERANCE = 0.03  # issue 22: the falling head's rate within 3%


def porous_falling_head(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """The falling-head permeameter of cases/porous_falling_head.toml: one porous zone
    across the column's width from the floor (an outflow) to y = L, clear water above
    it. The head above the outlet `H = h_w + L`, h_w the water above the sample from
    the water volume (`M / (rho W) - n L`), falls as `H0 exp(-K t / L)`, K = g / a the
    hydraulic conductivity (a = the zone's linear resistance): the rate of ln H by least
    squares over the rows after 10 t_d (the spin-up, t_d = (1 + C) / (n a)) while
    h_w > 2 cells, against K / L."""
    if len(case.porous) != 1:
        raise CaseError("porous", len(case.porous), "a falling-head check needs exactly "
                        "one porous zone")
    z = case.porous[0]
    if z.polygon:
        raise CaseError("porous[0].polygon", [list(p) for p in z.polygon], "a falling-head "
                        "check needs a rectangular zone (x, y): the column")
    if z.linear <= 0.0 or z.quadratic != 0.0:
        raise CaseError("porous[0].closure", z.closure, "a falling-head check needs a "
                        "Darcy-only zone (linear > 0, quadratic = 0)")
    g = math.hypot(*case.physics.gravity)
    width, length, n = case.tank.width, z.y1 - z.y0, z.porosity
    k_over_l = g / z.linear / length
    t_d = (1.0 + z.added_mass) / (n * z.linear)
    t, mass = ts["time"], ts["mass"]
    above = mass / (case.fluid.density * width) - n * length
    head = above + length
    m = (t > 10.0 * t_d) & (above > 2.0 * case.grid.cell_size)
    if m.sum() < 3:
        raise CaseError("time.end", case.time.end, "too short: fewer than 3 rows with water "
                        "above the sample after the spin-up")
    rate = -float(np.polyfit(t[m], np.log(head[m]), 1)[0])
    return {"K_over_L_per_s": k_over_l, "rate_per_s": rate, "rows": int(m.sum()),
            "head_start_m": float(head[m][0]), "head_end_m": float(head[m][-1]),
            "figures": {"rate_error": (abs(rate - k_over_l) / k_over_l,
                                       FALLING_HEAD_TOLERANCE)}}


def porous_dam_break(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """Lin (1998)'s crushed-rock porous dam break (cases/porous_dam_break.toml): per
    measured time (0.35-1.95 s), the RMS error (m) of the free surface of the nearest
    snapshot (within 5 ms) at the measured points, against the goal 0.015 m, and the
    plot RUN/porous_dam_break.png; gimp_par.tools.porous_dam_break. The run directory is
    the one the case was read from (load_run reads RUN/case.toml)."""
    from gimp_par.tools import porous_dam_break as pdb  # reads snapshots, plots

    return pdb.check(case, ts, Path(case.source).parent)


def dupuit_dam(case: Case, ts: dict[str, np.ndarray]) -> dict[str, Any]:
    """Steady seepage through the rectangular porous dam of cases/dupuit_dam.toml
    (gimp_par/tools/seepage.py reads the snapshots of the second half of the run): the
    discharge q, the water of the particles crossing two sections of the dam (x0 + L/4,
    x0 + 3L/4), against Charnyi's exact `q_D = K (h1^2 - h2^2) / (2 L)` with the
    reservoir levels h1, h2 measured from the particles, within 3%; reported, not
    gated: q per section and per half of the window, the weir outflow, the grid's mass
    and volume fluxes, the pore water's density, the levels from the floor probes
    (p / (rho g) less the light phase's column), and the free surface's RMS from
    Dupuit's parabola. Writes RUN_DIR/dupuit_dam.png."""
    from gimp_par.tools import seepage

    run_dir = Path(case.source).parent
    f = seepage.dupuit_figures(seepage.read_seepage(case, run_dir))
    seepage.plot_seepage(case, f, run_dir / "dupuit_dam.png")
    g, rho, eps = math.hypot(*case.physics.gravity), case.fluid.density, \
        case.method.air_density_ratio
    window = ts["time"] > f["window_s"][0]
    for name in ("upstream_floor", "downstream_floor"):
        probe = next((p for p in case.probes if p.name == name), None)
        if probe is not None and f"p_{name}" in ts:
            p = float(np.mean(ts[f"p_{name}"][window]))
            f[f"{name}_head_m"] = (p - eps * rho * g * (case.tank.height - probe.y)) \
                / (rho * g) + probe.y
    f["plot"] = str(run_dir / "dupuit_dam.png")
    f["figures"] = {"q_error": (f["q_error"], seepage.DUPUIT_TOLERANCE)}
    return {k: v for k, v in f.items() if not k.endswith("lines_m2_s")
            and k not in ("x_m", "top_m", "parabola_m")}


CHECKS = {"standing_wave": standing_wave, "free_fall": free_fall, "hydrostatic": hydrostatic,
          "filling_tank": filling_tank, "ritter_outflow": ritter_outflow,
          "taylor_green": taylor_green, "lobovsky": lobovsky, "porous_column": porous_column,
          "porous_falling_head": porous_falling_head, "porous_dam_break": porous_dam_break,
          "dupuit_dam": dupuit_dam}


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
