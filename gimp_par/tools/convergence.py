"""Self-convergence of dam-break runs in dt and in h: how far apart their curves are.

    python -m gimp_par.convergence RUN_DIR [RUN_DIR ...] [--reference RUN_DIR] [--plot PNG]

Each run is a finished dam-break run (gimp_par.tools.validate's geometry: the first fluid block
against the left wall). Its surge front and residual height are sampled at the compared
points of docs/validation.md: the times of Martin & Moyce's Table 2 before the front
reaches the far wall (`T <= 3.2`, unshifted) and of Table 6 for `tau <= 3`, each curve
interpolated linearly in time. The difference of two runs is the mean relative difference
over those points, `mean |x_run - x_ref| / x_ref`. The reference is `--reference`, else
the last run given (list them coarse to fine, or large dt to small).

With the cell size varying between the runs, the observed order of the differences is
printed too: `p = log(d_k / d_{k+1}) / log(h_k / h_{k+1})` of successive differences
`d_k = |run_k - run_{k+1}|` (no reference needed; Richardson), and the least-squares slope
of log(difference to the reference) against log(h).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gimp_par.config.case import parse_case
from gimp_par.run import rundir
from gimp_par.tools.validate import (
    MM_FRONT,
    MM_HEIGHT,
    geometry_from_case,
    load_reference,
)

FRONT_T_MAX = 3.2  # T = t sqrt(n^2 g / a): the front reaches the far wall (Z = 4)
HEIGHT_TAU_MAX = 3.0  # tau = t sqrt(g / a): the end of the height comparison


@dataclass(frozen=True)
class RunCurves:
    """One run's front and height at the compared points (m), its h (m) and label."""

    name: str
    h: float
    dt_label: str
    front: np.ndarray
    height: np.ndarray


def compared_times(a: float, n2: float, g: float) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) of the front points (Table 2, T <= 3.2) and height points (Table 6,
    tau <= 3) of Martin & Moyce for a column of width a (m), n^2 = n2."""
    front_t = load_reference(MM_FRONT)[:, 0] / math.sqrt(n2 * g / a)
    height_t = load_reference(MM_HEIGHT)[:, 0] / math.sqrt(g / a)
    front_t = front_t[(front_t > 0) & (front_t * math.sqrt(n2 * g / a) <= FRONT_T_MAX)]
    height_t = height_t[(height_t > 0) & (height_t * math.sqrt(g / a) <= HEIGHT_TAU_MAX)]
    return front_t, height_t


def load_run(run_dir: Path) -> tuple[RunCurves, tuple[np.ndarray, np.ndarray]]:
    """The run's curves at its own compared points, and those times (s)."""
    run_dir = Path(run_dir)
    rundir.require_finished(run_dir)
    overrides = rundir.run_overrides(run_dir)
    text = rundir.read_case_text(run_dir)
    geo = geometry_from_case(text, overrides)
    ts = rundir.read_timeseries(run_dir)
    ft, ht = compared_times(geo.a, geo.n2, geo.g)
    if ts["time"][-1] < max(ft[-1], ht[-1]) * (1 - 1e-9):
        raise ValueError(f"{run_dir}: ends at t = {ts['time'][-1]:g} s, before the last "
                         f"compared point ({max(ft[-1], ht[-1]):.4g} s)")
    case = parse_case(text, overrides=overrides)  # presets resolved
    h = case.grid.cell_size
    label = f"dt {case.time.dt:g}" if case.time.fixed_dt else f"CFL {case.time.cfl:g}"
    curves = RunCurves(run_dir.name, h, label, np.interp(ft, ts["time"], ts["front"]),
                       np.interp(ht, ts["time"], ts["height"]))
    return curves, (ft, ht)


def difference(run: RunCurves, ref: RunCurves) -> tuple[float, float]:
    """Mean relative difference of the front and of the height of `run` from `ref`."""
    return (float(np.mean(np.abs(run.front - ref.front) / ref.front)),
            float(np.mean(np.abs(run.height - ref.height) / ref.height)))


def observed_orders(runs: list[RunCurves]) -> list[tuple[float, float]]:
    """Orders (front, height) of the successive differences of runs ordered coarse to
    fine: from the pairs (k, k+1) and (k+1, k+2), log(d_k / d_{k+1}) / log(h ratio)."""
    out = []
    for k in range(len(runs) - 2):
        a, b, c = runs[k], runs[k + 1], runs[k + 2]
        d1, d2 = difference(a, b), difference(b, c)
        r = math.log(a.h / b.h) if a.h != b.h else float("nan")
        out.append(tuple(math.log(x / y) / r if x > 0 and y > 0 else float("nan")
                         for x, y in zip(d1, d2, strict=True)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gimp_par.convergence", description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--reference", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None, help="write the curves as a PNG")
    args = ap.parse_args(argv)
    try:
        runs = [load_run(r)[0] for r in args.runs]
        ref = load_run(args.reference)[0] if args.reference else runs[-1]
    except (OSError, ValueError, KeyError) as e:
        print(f"gimp_par.convergence: error: {e}", file=sys.stderr)
        return 2
    print(f"reference: {ref.name} (h = {ref.h:g} m, {ref.dt_label})")
    print("| run | h (m) | step | front vs reference | height vs reference |")
    print("|---|---|---|---|---|")
    for r in runs:
        if r is ref or r.name == ref.name:
            continue
        df, dh = difference(r, ref)
        print(f"| {r.name} | {r.h:g} | {r.dt_label} | {100 * df:.2f}% | {100 * dh:.2f}% |")
    if len({r.h for r in runs}) == len(runs) and len(runs) >= 3:
        for k, (pf, ph) in enumerate(observed_orders(runs)):
            print(f"observed order from h = {runs[k].h:g}, {runs[k + 1].h:g}, "
                  f"{runs[k + 2].h:g}: front {pf:.2f}, height {ph:.2f}")
        others = [r for r in runs if r.name != ref.name]
        if len(others) >= 2:
            hs = np.log([r.h for r in others])
            for i, what in enumerate(("front", "height")):
                d = np.array([difference(r, ref)[i] for r in others])
                if np.all(d > 0):
                    slope = np.polyfit(hs, np.log(d), 1)[0]
                    print(f"least-squares order against the reference, {what}: {slope:.2f}")
    if args.plot:
        _plot(args.runs, args.plot)
    return 0


def _plot(run_dirs: list[Path], png: Path) -> None:
    """Front and height against time of each run (Agg)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for d in run_dirs:
        ts = rundir.read_timeseries(Path(d))
        m = ts["time"] <= 0.4
        axes[0].plot(ts["time"][m], ts["front"][m], lw=1, label=Path(d).name)
        axes[1].plot(ts["time"][m], ts["height"][m], lw=1, label=Path(d).name)
    axes[0].set(xlabel="t (s)", ylabel="surge front (m)")
    axes[1].set(xlabel="t (s)", ylabel="residual height (m)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
