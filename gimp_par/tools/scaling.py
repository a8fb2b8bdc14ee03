"""Scaling report: benchmark JSON files (`python -m gimp_par.bench --json`) of one series
of runs on 1..N ranks -> an efficiency table (Markdown, CSV) and a PNG plot.

    python -m gimp_par.scaling --strong DIR_S --weak DIR_W --out runs/scaling

Strong scaling (the same case on every rank count): speed-up `S(N) = T(N0) / T(N)` and
efficiency `E(N) = S(N) N0 / N`, with T the wall time per step of the measured loop and
N0 the smallest rank count of the series. Weak scaling (the case grows with N): the work
per step is taken as proportional to the cell count (the pressure solve dominates), so
`E(N) = [T(N0) / (cells(N0) / N0)] / [T(N) / (cells(N) / N)]`: the time per cell owned
by a rank, relative to N0's. The tables also give the solve's share and the
"ghosts + migration" time (communication and waiting for the slowest rank) and the KSP
iterations, the two reasons a cluster run deviates from ideal (docs/performance.md).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from gimp_par.errors import ArgError, RaisingArgumentParser


def load_series(directory: Path) -> list[dict[str, Any]]:
    """The bench results in `directory` (*.json), sorted by rank count. ArgError if none."""
    runs = []
    for path in sorted(Path(directory).glob("*.json")):
        try:
            r = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ArgError(f"{path}: not a readable bench JSON file ({e})") from None
        if not isinstance(r, dict) or "ranks" not in r or "wall" not in r:
            raise ArgError(f"{path}: not a gimp_par.bench JSON file (no 'ranks'/'wall')")
        r["_file"] = path.name
        runs.append(r)
    if not runs:
        raise ArgError(f"{directory}: no *.json bench results")
    return sorted(runs, key=lambda r: (int(r["ranks"]), r["_file"]))


def efficiency_rows(runs: list[dict[str, Any]], weak: bool) -> list[dict[str, Any]]:
    """One row per run: ranks, size, ms/step, speed-up (strong) and efficiency."""
    base = runs[0]
    n0, t0, c0 = int(base["ranks"]), float(base["wall"]["ms_per_step"]), int(base["cells"])
    rows = []
    for r in runs:
        n, t, cells = int(r["ranks"]), float(r["wall"]["ms_per_step"]), int(r["cells"])
        if weak:
            eff = (t0 / c0) / (t / cells) * n0 / n
            speedup = float("nan")
        else:
            if cells != c0 or int(r["particles"]) != int(base["particles"]):
                raise ArgError(f"{r['_file']}: a strong-scaling series needs one case "
                               f"({cells} cells vs {c0})")
            speedup = t0 / t
            eff = speedup * n0 / n
        ph = r["phases"]
        comm_ms = float(ph["ghosts"]["ms_per_step"]) + float(ph["migration"]["ms_per_step"])
        rows.append({
            "ranks": n, "case": r["case"], "particles": int(r["particles"]), "cells": cells,
            "ms_per_step": t, "us_per_particle_step": float(r["wall"]["us_per_particle_step"]),
            "speedup": speedup, "efficiency": eff,
            "solve_share": float(ph["solve"]["ms_per_step"]) / t,
            "ghosts_migration_ms": comm_ms,
            "ksp_its_mean": float(r["ksp_iterations"]["mean"]),
            "peak_rss_mib_max": float(r["memory"]["peak_rss_mib_max"]),
        })
    return rows


def markdown(title: str, rows: list[dict[str, Any]], weak: bool) -> str:
    head = ["ranks", "case", "particles", "cells", "ms/step", "us/particle-step",
            *([] if weak else ["speed-up"]), "efficiency", "solve share",
            "ghosts + migration ms", "KSP its", "peak RSS MiB"]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r["ranks"]), r["case"], f"{r['particles']:,}", f"{r['cells']:,}",
                 f"{r['ms_per_step']:.1f}", f"{r['us_per_particle_step']:.2f}",
                 *([] if weak else [f"{r['speedup']:.2f}"]), f"{r['efficiency']:.2f}",
                 f"{r['solve_share']:.0%}", f"{r['ghosts_migration_ms']:.1f}",
                 f"{r['ksp_its_mean']:.1f}", f"{r['peak_rss_mib_max']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(series: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_e, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    for name, rows in series.items():
        n = [r["ranks"] for r in rows]
        ax_e.plot(n, [r["efficiency"] for r in rows], "o-", label=name)
        ax_t.plot(n, [r["ms_per_step"] for r in rows], "o-", label=f"{name}: total")
        ax_t.plot(n, [r["ms_per_step"] * r["solve_share"] for r in rows], "s--",
                  label=f"{name}: pressure solve")
    ax_e.axhline(1.0, color="grey", lw=0.8)
    ax_e.set(xlabel="MPI ranks", ylabel="parallel efficiency", ylim=(0, 1.15), xscale="log",
             title="efficiency")
    ax_t.set(xlabel="MPI ranks", ylabel="wall ms per step", xscale="log", yscale="log",
             title="time per step")
    ranks = sorted({r["ranks"] for rows in series.values() for r in rows})
    for ax in (ax_e, ax_t):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_xticks(ranks, [str(n) for n in ranks])  # plain rank counts on the log axis
        ax.minorticks_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = RaisingArgumentParser(prog="python -m gimp_par.scaling", description=__doc__.split(
        "\n")[0], allow_abbrev=False)
    p.add_argument("--strong", type=Path, action="append", default=[],
                   help="directory of one strong-scaling series (repeatable)")
    p.add_argument("--weak", type=Path, action="append", default=[],
                   help="directory of one weak-scaling series (repeatable)")
    p.add_argument("--out", type=Path, required=True,
                   help="where scaling.md, scaling.csv, scaling.png go")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if not args.strong and not args.weak:
            raise ArgError("give at least one --strong or --weak directory")
        series: dict[str, list[dict[str, Any]]] = {}
        md = ["# Scaling report", ""]
        for kind, dirs in (("strong", args.strong), ("weak", args.weak)):
            for d in dirs:
                rows = efficiency_rows(load_series(d), weak=kind == "weak")
                # the directory's name unless it only repeats the kind (strong/, weak/)
                name = kind if d.name == kind else f"{kind}: {d.name}"
                series[name] = rows
                md.append(markdown(f"{kind.capitalize()} scaling ({d})", rows, kind == "weak"))
    except ArgError as e:
        print(f"gimp_par.scaling: error: {e}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    md.append("![scaling](scaling.png)\n")
    (args.out / "scaling.md").write_text("\n".join(md))
    with (args.out / "scaling.csv").open("w", newline="") as f:
        keys = ["series", *next(iter(series.values()))[0]]
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for name, rows in series.items():
            for r in rows:
                w.writerow({"series": name, **r})
    plot(series, args.out / "scaling.png")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
