"""Discretisation error of each dam-break study run: its front and residual height
against the finest run of the study, not against the experiment.

    python studies/compare_to_finest.py runs/dam_break [REFERENCE_RUN_NAME]

Errors against Martin & Moyce stop falling with resolution (the experiment has its own
gate lag and scatter; a converged solver leads it), so the study's presets are chosen
with this self-convergence measure too: the mean relative difference of x_front(t)
while the reference front is short of the far wall (t <= 0.27 s), and of the residual
height h(t) over t <= 0.37 s (tau <= 3), both sampled on the reference's time-series
times and interpolated linearly in each run. Prints a Markdown table (and writes
DIR/self_convergence.csv). The default reference is the a/h = 80, CFL 0.1 run.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

REFERENCE = "resolution=80__time.cfl=0.1__method.alpha=0.9__method.beta=0.1"
FRONT_T_MAX = 0.27  # s: the reference front reaches 0.584 - 0.02 m at about 0.28 s
HEIGHT_T_MAX = 0.37  # s: tau = 3 (Martin & Moyce Table 6 range)


def series(run: Path) -> dict[str, np.ndarray]:
    with (run / "timeseries.csv").open() as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("time", "front", "height")}


def rel_diff(t_ref, y_ref, t, y, t_max) -> float:
    m = (t_ref > 0) & (t_ref <= t_max) & (t_ref <= t[-1])
    yi = np.interp(t_ref[m], t, y)
    return float(np.mean(np.abs(yi - y_ref[m]) / np.abs(y_ref[m])))


def main(argv: list[str]) -> int:
    study = Path(argv[1])
    ref_name = argv[2] if len(argv) > 2 else REFERENCE
    ref = series(study / ref_name)
    with (study / "results.csv").open() as f:
        results = list(csv.DictReader(f))
    keys = [k for k in ("resolution", "time.cfl", "method.alpha", "method.beta") if k in results[0]]
    out = []
    for r in results:
        run = study / r["run"]
        if r["outcome"] not in ("stable", "stable_clustered") or r["run"] == ref_name:
            continue
        s = series(run)
        out.append({**{k: r[k] for k in keys}, "wall_s": r["wall_s"],
                    "front_vs_finest": rel_diff(ref["time"], ref["front"], s["time"], s["front"],
                                                FRONT_T_MAX),
                    "height_vs_finest": rel_diff(ref["time"], ref["height"], s["time"],
                                                 s["height"], HEIGHT_T_MAX)})
    with (study / "self_convergence.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(out[0]))
        w.writeheader()
        w.writerows(out)
    print(f"reference: {ref_name}")
    print("| " + " | ".join([*keys, "wall_s", "front vs finest", "height vs finest"]) + " |")
    print("|" + "---|" * (len(keys) + 3))
    for o in out:
        print("| " + " | ".join([*(o[k] for k in keys), f"{float(o['wall_s']):.1f}",
                                 f"{100 * o['front_vs_finest']:.2f}%",
                                 f"{100 * o['height_vs_finest']:.2f}%"]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
