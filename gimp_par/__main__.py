"""Command line: `python -m gimp_par CASE.toml [--out DIR] [--set key=value ...] [PETSc options]`.

Options this parser does not know go to PETSc, so `-pressure_ksp_monitor` or
`-pressure_ksp_rtol 1e-10` work. Exit codes: 0 done, 2 bad input (case file, command
line, output directory; printed as one line, the same on every rank), 3 the simulation
failed (non-finite values, escaped particles, KSP divergence). An unexpected exception
on any rank aborts the whole MPI job with the rank and the traceback: nothing hangs.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

from gimp_par.errors import (
    EXIT_BAD_INPUT,
    EXIT_RUNTIME_FAILURE,
    ArgError,
    CaseError,
    RaisingArgumentParser,
    SimulationError,
    add_override_option,
)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (unknown options are PETSc's)."""
    p = RaisingArgumentParser(
        prog="python -m gimp_par",
        description="Run a gimp_par case (uGIMP incompressible free-surface flow).",
        epilog="Any other option goes to PETSc, e.g. -pressure_ksp_monitor.",
        allow_abbrev=False,
    )
    p.add_argument("case", help="case file (TOML), see docs/case_schema.md")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/<name>)")
    add_override_option(p)
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty run directory")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p



def _install_abort_hook() -> None:
    """An uncaught exception on any rank prints it with the rank and aborts every rank."""

    def hook(exc_type, exc, tb) -> None:  # type: ignore[no-untyped-def]
        from mpi4py import MPI

        rank = MPI.COMM_WORLD.Get_rank()
        text = "".join(traceback.format_exception(exc_type, exc, tb))
        sys.stderr.write(f"gimp_par: rank {rank} failed, aborting the job:\n{text}")
        sys.stderr.flush()
        MPI.COMM_WORLD.Abort(EXIT_RUNTIME_FAILURE)

    sys.excepthook = hook


def _git_revision() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(argv: list[str], nranks: int, overrides: list[str]) -> dict[str, str | int]:
    """Software versions, git revision, rank count, command line, PETSc options."""
    import h5py
    import mpi4py
    import numba
    import numpy
    import petsc4py
    from petsc4py import PETSc

    import gimp_par

    opts = PETSc.Options().getAll()
    return {
        "gimp_par": gimp_par.__version__,
        "git_revision": _git_revision(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "numba": numba.__version__,
        "petsc4py": petsc4py.__version__,
        "petsc": ".".join(str(v) for v in PETSc.Sys.getVersion()),
        "mpi4py": mpi4py.__version__,
        "h5py": h5py.__version__,
        "ranks": nranks,
        "command": " ".join(argv),
        "overrides": json.dumps(list(overrides)),
        "petsc_options": json.dumps({k: str(v) for k, v in sorted(opts.items())}),
        "host": platform.node(),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (collective)."""
    argv = list(sys.argv if argv is None else argv)
    parser = build_parser()
    try:
        args, petsc_args = parser.parse_known_args(argv[1:])
        bad = [a for a in petsc_args if a.startswith("--")]
        if bad:
            raise ArgError(f"unrecognized arguments: {' '.join(bad)}")
        arg_error = None
    except ArgError as e:
        arg_error = str(e)
        petsc_args = []

    import petsc4py

    petsc4py.init([argv[0], *petsc_args])
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    _install_abort_hook()

    def fail(msg: str, code: int) -> int:
        if rank == 0:
            print(f"gimp_par: error: {msg}", file=sys.stderr, flush=True)
        return code

    if arg_error is not None:
        return fail(f"command line: {arg_error}", EXIT_BAD_INPUT)

    from gimp_par.case import load_case

    try:
        case = load_case(args.case, args.overrides)
        if args.max_steps is not None and args.max_steps < 0:
            raise CaseError("--max-steps", args.max_steps, "must be >= 0")
    except CaseError as e:
        return fail(str(e), EXIT_BAD_INPUT)

    from gimp_par.output import TIMING_FILE, RunOutput, prepare_run_dir
    from gimp_par.simulation import Simulation, log, run_dir_default

    out_dir = args.out if args.out is not None else run_dir_default(case)
    try:
        run_dir = prepare_run_dir(comm, out_dir, args.overwrite)
    except CaseError as e:
        return fail(str(e), EXIT_BAD_INPUT)

    nranks = comm.Get_size()
    prov = provenance(argv, nranks, args.overrides)
    t0 = time.perf_counter()
    sim = Simulation(case, comm)
    out = RunOutput(
        comm, run_dir, case.source_text, prov, case.nx_cells, case.ny_cells, case.grid.cell_size
    )
    sim.output = out
    on, off = sim.modelled_terms()
    n_total = comm.allreduce(sim.parts.n)
    log(
        comm,
        f"gimp_par {prov['gimp_par']}: case '{case.name}' on {nranks} rank(s), "
        f"{case.nx_cells} x {case.ny_cells} cells, {n_total} particles -> {run_dir}",
    )
    log(comm, f"  models: {', '.join(on)}")
    log(comm, f"  leaves out: {', '.join(off) if off else 'nothing'}")
    for warning in sim.setup_warnings():
        log(comm, f"  warning: {warning}")
    try:
        lp = sim.run(max_steps=args.max_steps, progress=not args.quiet)
    except SimulationError as e:
        out.finish("failed", str(e))
        sim.destroy()
        return fail(
            f"simulation failed at t = {sim.loop.t:.6g} s, step {sim.loop.step}: {e}",
            EXIT_RUNTIME_FAILURE,
        )
    wall = time.perf_counter() - t0
    phases = sim.phase_times()
    out.finish("completed", f"{lp.step} steps in {wall:.2f} s")
    if rank == 0:
        summary = {"steps": lp.step, "time": lp.t, "wall_s": wall, "phases_s": phases}
        (run_dir / TIMING_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    log(comm, f"done: t = {lp.t:.6g} s in {lp.step} steps, {wall:.2f} s wall")
    log(
        comm,
        "  phase times (s, max over ranks): "
        + ", ".join(f"{k} {v:.3f}" for k, v in phases.items()),
    )
    sim.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
