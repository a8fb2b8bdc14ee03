"""Plot the wall pressure of Lobovsky-case runs against the measured curves.

    python -m gimp_par.plot_lobovsky OUT.png RUN_DIR [RUN_DIR ...]

One panel per sensor (z = 3, 30, 80 mm on the downstream wall): p/(rho g H) against
tstar = t sqrt(g/H) for each run (labelled by its cell size) and the data of
gimp_par/refdata/, with the arrival threshold and the plateau window of
`python -m gimp_par.checks lobovsky` marked.
"""

from __future__ import annotations

import sys
from pathlib import Path

from gimp_par.errors import CaseError
from gimp_par.tools import checks
from gimp_par.tools.validate import load_reference


def plot(out: Path, runs: list[Path]) -> None:
    """Write the figure (PNG) for the given finished runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = []
    for run in runs:
        case, ts = checks.load_run(run)
        series.append((f"h = {case.grid.cell_size * 1e3:g} mm (H/h = "
                       f"{checks.LOBOVSKY_GEOMETRY[0] / case.grid.cell_size:.0f})",
                       checks.lobovsky_series(case, ts)))
    fig, axes = plt.subplots(len(checks.LOBOVSKY_SENSORS), 1, figsize=(8, 9), sharex=True)
    for ax, (name, z, fname) in zip(axes, checks.LOBOVSKY_SENSORS, strict=True):
        ref = load_reference(fname)
        ax.plot(ref[:, 0], ref[:, 1], "k.-", lw=1.2, ms=3, label="Lobovsky et al. (2014)")
        for label, s in series:
            ax.plot(*s[name], lw=0.9, label=label)
        ax.axhline(checks.LOBOVSKY_ARRIVAL_THRESHOLD, color="grey", lw=0.6, ls=":")
        ax.axvspan(*checks.LOBOVSKY_PLATEAU, color="grey", alpha=0.12, lw=0)
        ax.set_ylim(-0.1, 3.0)
        ax.set_xlim(1.5, 7.0)
        ax.set_ylabel("p / (rho g H)")
        ax.set_title(f"{name}: z = {z * 1e3:g} mm on the downstream wall", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("tstar = t sqrt(g / H)   (shaded: plateau window; "
                        "dotted: arrival threshold)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2:
        print("usage: python -m gimp_par.plot_lobovsky OUT.png RUN_DIR [RUN_DIR ...]",
              file=sys.stderr)
        return 2
    try:
        plot(Path(args[0]), [Path(a) for a in args[1:]])
    except CaseError as e:
        print(f"gimp_par.plot_lobovsky: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
