"""Turn a finished dam-break run into a validation report.

    python -m gimp_par.validate RUN_DIR [--report DIR] [--check]

Reads `RUN_DIR/timeseries.csv`, `RUN_DIR/case.toml` and the snapshots, compares the
surge front and the residual height with the reference data in `gimp_par/refdata/`
(Martin & Moyce 1952 Tables 2 and 6; Koshizuka & Oka 1996), prints the error figures,
and writes `report.md`, `errors.json` and PNG plots into the report directory
(default `RUN_DIR/report`). With `--check` it exits 1 when a figure misses its stated
tolerance (the acceptance gates of docs/validation.md).

Definitions (Martin & Moyce): column width `a`, height `n^2 a`; front `Z = x / a` against
`T = t sqrt(n^2 g / a)`; residual height `H = eta / (n^2 a)` against `tau = t sqrt(g / a)`.
The front is compared only at reference points before it reaches the far wall. The
experiments lag because the gate takes time to lift: besides the raw error, the error
with the declared shift `T_shift = +0.175` compares the simulated front at `T - 0.175`
with the experiment at `T` (the simulation is delayed by the gate lag). Errors are mean
relative errors `mean |Z_sim - Z_ref| / Z_ref` over the compared points.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gimp_par.run import rundir

REFDATA = Path(__file__).resolve().parents[1] / "refdata"  # gimp_par/refdata
GATE_SHIFT_T = 0.175
FRONT_TOLERANCE = 0.05  # shifted front vs Martin & Moyce Table 2
HEIGHT_TOLERANCE = 0.05  # residual height vs Table 6 for tau <= 2


def load_reference(name: str) -> np.ndarray:
    """A reference CSV of gimp_par/refdata as an (n, k) array (comments skipped)."""
    path = REFDATA / name
    rows = [
        line for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")
    ]
    return np.array([[float(v) for v in r.split(",")] for r in rows[1:]])


MM_FRONT = "MM1952_n2eq2_a2.25in_front_Table2_ocellaris.csv"
MM_HEIGHT = "MM1952_n2eq2_a2.25in_height_Table6_ocellaris.csv"
KO_FRONT = "KO1996_experiment_front_pysph.csv"


@dataclass(frozen=True)
class Geometry:
    """Column width a (m), n^2, tank width (m), gravity |g| (m/s^2)."""

    a: float
    n2: float
    tank_width: float
    g: float


def geometry_from_case(case_text: str, overrides: list[str] | None = None) -> Geometry:
    """The dam-break geometry of a run: its first fluid block against the left wall.

    `overrides` are the run's `--set` values (run.json), applied to the case text.
    """
    from gimp_par.config.case import apply_overrides

    data = apply_overrides(tomllib.loads(case_text), overrides or [])
    block = data["fluid"]["blocks"][0]
    a = float(block["x"][1] - block["x"][0])
    hgt = float(block["y"][1] - block["y"][0])
    grav = data.get("physics", {}).get("gravity", [0.0, -9.8])
    return Geometry(a, hgt / a, float(data["tank"]["width"]), math.hypot(*grav))


def front_errors(
    t: np.ndarray, front: np.ndarray, geo: Geometry, ref: np.ndarray, shift: float
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Mean relative error of Z over reference points before the far-wall impact.

    ref: (T, Z) columns. Returns (error, T_ref used, Z_ref used, Z_sim at those points).
    """
    T = t * math.sqrt(geo.n2 * geo.g / geo.a)
    Z = front / geo.a
    z_wall = geo.tank_width / geo.a
    hit = np.flatnonzero(Z >= z_wall * 0.995)
    T_impact = T[hit[0]] if hit.size else T[-1]
    Tr, Zr = ref[:, 0], ref[:, 1]
    Ts = Tr - shift
    use = (Zr < z_wall) & (Ts <= T_impact) & (Ts >= T[0]) & (Ts <= T[-1]) & (Tr > 0)
    Zs = np.interp(Ts[use], T, Z)
    err = float(np.mean(np.abs(Zs - Zr[use]) / Zr[use])) if use.any() else float("nan")
    return err, Tr[use], Zr[use], Zs


def height_errors(
    t: np.ndarray, height: np.ndarray, geo: Geometry, ref: np.ndarray, tau_max: float
) -> tuple[float, int]:
    """Mean relative error of H = eta/(n^2 a) against Table 6 for tau <= tau_max."""
    tau = t * math.sqrt(geo.g / geo.a)
    H = height / (geo.n2 * geo.a)
    use = (ref[:, 0] <= tau_max) & (ref[:, 0] <= tau[-1])
    Hs = np.interp(ref[use, 0], tau, H)
    err = float(np.mean(np.abs(Hs - ref[use, 1]) / ref[use, 1])) if use.any() else float("nan")
    return err, int(use.sum())


def run_geometry(run_dir: Path) -> Geometry:
    """The geometry of a finished run, with the overrides it was run with."""
    return geometry_from_case(rundir.read_case_text(run_dir),
                              rundir.run_overrides(run_dir, missing_ok=True))


def evaluate(run_dir: Path) -> dict[str, float]:
    """All error figures of a run (fractions, not percent), up to where its series ends
    (the study also reads runs that failed; the command refuses them first)."""
    ts = rundir.read_timeseries(run_dir)
    geo = run_geometry(run_dir)
    t, front, height = ts["time"], ts["front"], ts["height"]
    mm_f, mm_h, ko = load_reference(MM_FRONT), load_reference(MM_HEIGHT), load_reference(KO_FRONT)
    out: dict[str, float] = {}
    out["front_mm_raw"], tr, _, _ = front_errors(t, front, geo, mm_f, 0.0)
    out["front_mm_shifted"], trs, _, _ = front_errors(t, front, geo, mm_f, GATE_SHIFT_T)
    out["front_ko_raw"], _, _, _ = front_errors(t, front, geo, ko[:, :2], 0.0)
    out["front_ko_shifted"], _, _, _ = front_errors(t, front, geo, ko[:, :2], GATE_SHIFT_T)
    out["front_points_raw"] = float(tr.size)
    out["front_points_shifted"] = float(trs.size)
    out["height_mm_tau2"], n2 = height_errors(t, height, geo, mm_h, 2.0)
    out["height_mm_tau3"], n3 = height_errors(t, height, geo, mm_h, 3.0)
    out["height_points_tau2"], out["height_points_tau3"] = float(n2), float(n3)
    if "mass_spread" in ts:
        sp = ts["mass_spread"]
        ok = np.isfinite(sp) & (t > 0)
        out["mass_spread_mean"] = float(np.mean(sp[ok])) if ok.any() else float("nan")
        out["mass_spread_max"] = float(np.max(sp[ok])) if ok.any() else float("nan")
    if "ksp_its" in ts:
        its = ts["ksp_its"][t > 0]
        out["ksp_its_mean"] = float(np.mean(its)) if its.size else float("nan")
        out["ksp_its_max"] = float(np.max(ts["ksp_its_max"][t > 0])) if its.size else float("nan")
    if "mass" in ts:
        out["mass_change"] = float(ts["mass"][-1] / ts["mass"][0] - 1.0)
    return out


def is_collapsing_column(case: Any) -> bool:
    """The scene of Martin & Moyce's dam breaks, at any n^2: one fluid block at rest
    standing on the bottom against the left wall, free floor to its right, gravity
    straight down, no inflow, outflow, obstacle or porous zone."""
    if len(case.fluid.blocks) != 1 or case.ports or case.obstacles or case.porous:
        return False
    b = case.fluid.blocks[0]
    at_rest = (b.u, b.v, b.omega, b.amplitude, b.taylor_green, *b.gradient) == (0.0,) * 9
    gx, gy = case.physics.gravity
    return (at_rest and b.x0 == 0.0 and b.y0 == 0.0 and b.x1 < case.tank.width
            and gx == 0.0 and gy < 0.0)


def dam_break_geometry(run_dir: Path) -> Geometry | None:
    """The geometry of a run that is a Martin & Moyce dam break, the flow the reference
    data describe: a collapsing column (is_collapsing_column) with n^2 = 2. None for any
    other run (run_geometry would read the first block of any case)."""
    if not is_collapsing_column(rundir.read_case(run_dir)):
        return None
    geo = run_geometry(run_dir)
    return geo if abs(geo.n2 - 2.0) <= 1e-6 else None


def plots(run_dir: Path, report: Path, geo: Geometry, partial: bool = False,
          fields: bool = True) -> list[str]:
    """Front, height, clustering and (`fields`) pressure-field PNGs into `report`; returns
    the file names. partial: the series of a run that may have stopped or failed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = rundir.read_timeseries(run_dir, partial=partial)
    if not ts:
        return []
    t = ts["time"]
    T = t * math.sqrt(geo.n2 * geo.g / geo.a)
    tau = t * math.sqrt(geo.g / geo.a)
    mm_f, mm_h, ko = load_reference(MM_FRONT), load_reference(MM_HEIGHT), load_reference(KO_FRONT)
    names = []
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.plot(T, ts["front"] / geo.a, "k-", label="gimp_par")
    ax.plot(T + GATE_SHIFT_T, ts["front"] / geo.a, "k--", lw=0.8, label="gimp_par, T + 0.175")
    ax.plot(mm_f[:, 0], mm_f[:, 1], "o", mfc="none", label="Martin & Moyce (1952) Table 2")
    ax.plot(ko[:, 0], ko[:, 1], "s", mfc="none", label="Koshizuka & Oka (1996)")
    ax.set(xlabel="T = t sqrt(n² g / a)", ylabel="Z = x_front / a", xlim=(0, 3.6), ylim=(1, 4.2))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(report / "front.png", dpi=120)
    plt.close(fig)
    names.append("front.png")
    fig, ax = plt.subplots(figsize=(6, 4.2))
    ax.plot(tau, ts["height"] / (geo.n2 * geo.a), "k-", label="gimp_par")
    ax.plot(mm_h[:, 0], mm_h[:, 1], "o", mfc="none", label="Martin & Moyce (1952) Table 6")
    ax.set(xlabel="tau = t sqrt(g / a)", ylabel="H = eta / (n² a)", xlim=(0, 4), ylim=(0, 1.05))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(report / "height.png", dpi=120)
    plt.close(fig)
    names.append("height.png")
    if "mass_spread" in ts:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.plot(t, ts["mass_spread"], "k-")
        ax.set(xlabel="t (s)", ylabel="std/mean of interior cell mass")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(report / "clustering.png", dpi=120)
        plt.close(fig)
        names.append("clustering.png")
    snaps = rundir.snapshot_paths(run_dir) if fields else []
    if snaps:
        from gimp_par.run.output import read_snapshot, read_snapshot_time

        wanted = [0.1, 0.2, 0.3, 0.6]
        times = [read_snapshot_time(s) for s in snaps]
        chosen = list(dict.fromkeys(
            min(range(len(snaps)), key=lambda i, w=w: abs(times[i] - w)) for w in wanted))
        picks = [read_snapshot(snaps[i], grid=False) for i in chosen]
        fig, axes = plt.subplots(len(picks), 1, figsize=(6, 2.0 * len(picks) + 0.5))
        axes = np.atleast_1d(axes)
        for ax, d in zip(axes, picks, strict=True):
            p = d["particles"]
            sc = ax.scatter(
                p["x"],
                p["y"],
                c=p["p"],
                s=2,
                cmap="viridis",
                vmin=0,
                vmax=geo.n2 * geo.a * 1000 * geo.g,
            )
            ax.set_aspect("equal")
            ax.set(xlim=(0, geo.tank_width), ylim=(0, geo.n2 * geo.a * 1.2))
            ax.set_title(f"t = {d['time']:.3f} s: particle pressure (Pa)", fontsize=9)
            fig.colorbar(sc, ax=ax, fraction=0.025)
        fig.tight_layout()
        fig.savefig(report / "pressure.png", dpi=120)
        plt.close(fig)
        names.append("pressure.png")
    return names


def main(argv: list[str] | None = None) -> int:
    """Command line: evaluate a run, write the report, optionally check the gates."""
    ap = argparse.ArgumentParser(
        prog="python -m gimp_par.validate", description=__doc__.split("\n")[0]
    )
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--report", type=Path, default=None)
    ap.add_argument("--check", action="store_true", help="exit 1 if a tolerance is missed")
    ap.add_argument("--no-plots", action="store_true")
    args = ap.parse_args(argv)
    run_dir = args.run_dir
    try:
        rundir.require_finished(run_dir)
        errs = evaluate(run_dir)
    except rundir.RunDirError as e:
        print(f"gimp_par.validate: error: {e}", file=sys.stderr)
        return 2
    report = args.report or run_dir / "report"
    report.mkdir(parents=True, exist_ok=True)
    geo = run_geometry(run_dir)
    pngs = [] if args.no_plots else plots(run_dir, report, geo)
    gates = {
        "front_mm_shifted": (errs["front_mm_shifted"], FRONT_TOLERANCE),
        "height_mm_tau2": (errs["height_mm_tau2"], HEIGHT_TOLERANCE),
    }
    lines = [
        f"# Validation report: {run_dir}",
        "",
        f"Geometry: a = {geo.a} m, n^2 = {geo.n2:g}, tank {geo.tank_width} m, g = {geo.g} m/s^2.",
        "",
        "| figure | value | tolerance |",
        "|---|---|---|",
    ]
    for k, v in errs.items():
        tol = f"<= {gates[k][1]:.0%}" if k in gates else ""
        val = f"{v:.2%}" if "points" not in k and "its" not in k else f"{v:g}"
        lines.append(f"| {k} | {val} | {tol} |")
    lines += ["", *[f"![{p}]({p})" for p in pngs], ""]
    (report / "report.md").write_text("\n".join(lines))
    (report / "errors.json").write_text(json.dumps(errs, indent=2) + "\n")
    for line in lines[4:]:
        if line.startswith("|"):
            print(line)
    for name in ("report.md", *pngs):
        print(f"wrote {report / name}")
    failed = [k for k, (v, tol) in gates.items() if not (v <= tol)]
    if failed:
        print(f"outside tolerance: {', '.join(failed)}")
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    sys.exit(main())
