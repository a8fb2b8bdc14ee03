"""The crushed-rock porous dam break of Lin (1998) / Liu et al. (1999): the simulated free
surface against the measured one (cases/porous_dam_break.toml).

    python -m gimp_par.checks porous_dam_break RUN   # the check (gimp_par.tools.checks)
    python -m gimp_par.tools.porous_dam_break OUT.png RUN [RUN ...]   # several runs, one plot

Reference: gimp_par/refdata/lin1998_crushed_rock_h035_olaflow_CR35.csv, measured surface
points (x, eta) at t = 0.35, 0.75, 1.15, 1.55, 1.95 s (its t = 0 rows are the initial
condition's polyline, not measurements, and are left out). For each measured time the
snapshot nearest in time is taken; it must lie within SNAPSHOT_TIME_TOLERANCE (5 ms) of
the measured time, else the check refuses the run (the case writes a snapshot every
0.05 s, at the first step at or after its time, with steps of at most 2.5 ms). The
surface of its particles per cell column (gimp_par/tools/free_surface.py: the top of the
water connected to the floor, spray not counted) is interpolated linearly at the
measured x; the figure per time is the RMS of (simulated - measured) eta over the
measured points, in m. The goal RMS_GOAL = 0.015 m is the one the validation set itself
before any run; it is applied at the finest resolution only (docs/validation.md), the
check prints it against every run.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.config.model import Case
from gimp_par.errors import CaseError
from gimp_par.run import rundir
from gimp_par.run.output import read_snapshot, read_snapshot_time
from gimp_par.tools import free_surface

REFDATA = Path(__file__).resolve().parents[1] / "refdata"  # gimp_par/refdata
REFERENCE = "lin1998_crushed_rock_h035_olaflow_CR35.csv"
RMS_GOAL = 0.015  # m: the goal of the validation, fixed before any run
SNAPSHOT_TIME_TOLERANCE = 0.005  # s: between the measured times the data's surface moves at
#   most 0.16 m/s (0.35-0.75 s, at x = 0.52 m), so 5 ms is < 1 mm, a twentieth of the goal
TANK_WIDTH = 0.89  # m, the experiment's tank (the reference's x runs from its left wall)
PLOT_FILE = "porous_dam_break.png"


def load_profiles(path: Path | None = None) -> dict[float, tuple[np.ndarray, np.ndarray]]:
    """The measured profiles: {t (s): (x (m), eta (m))}, t > 0 only (the t = 0 rows are
    the initial condition's polyline), in the file's order."""
    path = REFDATA / REFERENCE if path is None else Path(path)
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()
             if ln.strip() and not ln.startswith("#")]
    header = lines[0].split(",")
    it, ix, ie = header.index("t_s"), header.index("x_m"), header.index("eta_m")
    rows: dict[float, list[tuple[float, float]]] = {}
    for ln in lines[1:]:
        v = ln.split(",")
        t = float(v[it])
        if t > 0.0:
            rows.setdefault(t, []).append((float(v[ix]), float(v[ie])))
    return {t: (np.array([r[0] for r in pts]), np.array([r[1] for r in pts]))
            for t, pts in rows.items()}


def nearest_snapshots(run_dir: Path, times: list[float]) -> dict[float, tuple[Path, float]]:
    """{measured t: (snapshot path, snapshot t)} of a run's snapshot nearest each time
    (s); CaseError if one is farther than SNAPSHOT_TIME_TOLERANCE."""
    paths = rundir.snapshot_paths(run_dir)
    if not paths:
        raise CaseError("output.interval", "no snapshots", "a porous dam break check reads "
                        "the particles of snapshots at the measured times")
    t_snap = np.array([read_snapshot_time(p) for p in paths])
    out = {}
    for t in times:
        k = int(np.argmin(np.abs(t_snap - t)))
        if abs(t_snap[k] - t) > SNAPSHOT_TIME_TOLERANCE:
            raise CaseError("output.interval", f"nearest snapshot to t = {t:g} s at "
                            f"{t_snap[k]:.6g} s", f"needs a snapshot within "
                            f"{SNAPSHOT_TIME_TOLERANCE:g} s of each measured time (0.35, "
                            "0.75, 1.15, 1.55, 1.95 s: an interval dividing 0.05 s)")
        out[t] = (paths[k], float(t_snap[k]))
    return out


def simulated_profile(case: Case, snapshot: Path) -> tuple[np.ndarray, np.ndarray]:
    """The column centres (m) and surface eta (m) of one snapshot's particles."""
    p = read_snapshot(snapshot, grid=False)["particles"]
    return free_surface.surface_profile(p["x"], p["y"], case.grid.cell_size, case.tank.width,
                                        0.5 * case.particles.spacing)


def require_geometry(case: Case) -> None:
    """CaseError unless the run is the porous dam break's tank with one porous zone."""
    if abs(case.tank.width - TANK_WIDTH) > 1e-9 or len(case.porous) != 1:
        raise CaseError("tank.width", case.tank.width, f"a porous dam break check needs the "
                        f"experiment's {TANK_WIDTH} m tank with one porous zone "
                        "(cases/porous_dam_break.toml)")


def compare(case: Case, run_dir: Path) -> list[dict[str, Any]]:
    """Per measured time: the snapshot's time (s), the RMS, mean (simulated - measured)
    and largest |difference| of eta (m) over the measured points, and the profiles."""
    require_geometry(case)
    ref = load_profiles()
    snaps = nearest_snapshots(run_dir, sorted(ref))
    out = []
    for t in sorted(ref):
        x_ref, eta_ref = ref[t]
        path, t_snap = snaps[t]
        centres, eta = simulated_profile(case, path)
        at = free_surface.profile_at(centres, eta, x_ref)
        d = at - eta_ref
        out.append({"t": t, "t_snapshot": t_snap, "points": int(x_ref.size),
                    "rms_m": free_surface.rms(at, eta_ref), "mean_m": float(np.mean(d)),
                    "max_abs_m": float(np.max(np.abs(d))), "x_ref": x_ref, "eta_ref": eta_ref,
                    "centres": centres, "eta": eta, "snapshot": path})
    return out


def check(case: Case, ts: dict[str, np.ndarray], run_dir: Path) -> dict[str, Any]:
    """The figures of gimp_par.checks porous_dam_break, and the plot RUN/PLOT_FILE."""
    rows = compare(case, run_dir)
    mass = ts["mass"]
    result: dict[str, Any] = {
        "cell_size_m": case.grid.cell_size, "spacing_m": case.particles.spacing,
        "reference": REFERENCE, "snapshot_time_tolerance_s": SNAPSHOT_TIME_TOLERANCE,
        "mass_change": float(mass[-1] / mass[0] - 1.0),
        "removed_particles": int(ts["removed"][-1]) if "removed" in ts else 0,
    }
    figures = {}
    for r in rows:
        tag = f"t{r['t']:.2f}"
        result[f"{tag}_snapshot_s"] = r["t_snapshot"]
        result[f"{tag}_mean_error_m"] = r["mean_m"]
        result[f"{tag}_max_abs_error_m"] = r["max_abs_m"]
        figures[f"{tag}_rms_m"] = (r["rms_m"], RMS_GOAL)
    result["rms_all_times_m"] = math.sqrt(float(np.mean([r["rms_m"] ** 2 for r in rows])))
    plot(run_dir / PLOT_FILE, [(label(case), rows)])
    result["plot"] = str(run_dir / PLOT_FILE)
    result["figures"] = figures
    return result


def label(case: Case) -> str:
    """A run's legend: its cell size and particles per cell."""
    per = round(case.grid.cell_size / case.particles.spacing)
    return f"h = {case.grid.cell_size * 1e3:.3g} mm, {per} x {per} per cell"


def plot(out: Path, runs: list[tuple[str, list[dict[str, Any]]]]) -> None:
    """One panel per measured time: the measured points and each run's surface profile
    (with its RMS), the porous zone shaded. Writes the PNG `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = [r["t"] for r in runs[0][1]]
    fig, axes = plt.subplots(len(times), 1, figsize=(6.4, 1.55 * len(times) + 0.6),
                             sharex=True)
    for ax, k in zip(np.atleast_1d(axes), range(len(times)), strict=True):
        ax.axvspan(0.30, 0.59, color="tan", alpha=0.25, lw=0)
        ref = runs[0][1][k]
        ax.plot(ref["x_ref"], ref["eta_ref"], "ko", ms=3, label="Lin (1998)")
        for name, rows in runs:
            r = rows[k]
            ax.plot(r["centres"], r["eta"], lw=1.0,
                    label=f"{name}: RMS {r['rms_m'] * 1e3:.1f} mm")
        ax.set_ylim(0.0, 0.37)
        ax.set_xlim(0.0, TANK_WIDTH)
        ax.set_ylabel("eta (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        when = f" (snapshot {ref['t_snapshot']:.4f} s)" if len(runs) == 1 else ""
        ax.text(0.99, 0.93, f"t = {times[k]:.2f} s{when}",
                transform=ax.transAxes, ha="right", va="top", fontsize=7)
        ax.legend(fontsize=6, loc="lower left", frameon=False)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("x (m)   (shaded: the porous dam)", fontsize=8)
    fig.tight_layout(h_pad=0.3)
    fig.savefig(out, dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print("usage: python -m gimp_par.tools.porous_dam_break OUT.png RUN_DIR [RUN_DIR ...]",
              file=sys.stderr)
        return 2
    runs = []
    try:
        for a in args[1:]:
            run_dir = Path(a)
            rundir.require_finished(run_dir)
            case = rundir.read_case(run_dir)
            runs.append((label(case), compare(case, run_dir)))
    except (rundir.RunDirError, CaseError) as e:
        print(f"gimp_par.tools.porous_dam_break: error: {e}", file=sys.stderr)
        return 2
    plot(Path(args[0]), runs)
    print(args[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
