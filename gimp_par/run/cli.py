"""Command line: `python -m gimp_par CASE.toml [--out DIR] [--set key=value ...] [PETSc options]`.

Options this parser does not know go to PETSc, so `-pressure_ksp_monitor` or
`-pressure_ksp_rtol 1e-10` work. Exit codes: 0 done, 2 bad input (case file, command
line, output directory; printed as one line, the same on every rank), 3 the simulation
failed (non-finite values, escaped particles, KSP divergence), 4 stopped on SIGTERM or
SIGINT after writing a checkpoint (`--restart latest` continues). An unexpected
exception on any rank records it in run.json and aborts the whole MPI job with the rank
and the traceback: nothing hangs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path

from gimp_par.errors import (
    EXIT_BAD_INPUT,
    EXIT_RUNTIME_FAILURE,
    EXIT_STOPPED,
    CaseError,
    RaisingArgumentParser,
    RunStopped,
    SimulationError,
    add_override_option,
    parse_with_petsc_options,
    report_on_root,
)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (unknown options are PETSc's)."""
    p = RaisingArgumentParser(
        prog="python -m gimp_par",
        description="Run a gimp_par case (uGIMP incompressible free-surface flow).",
        epilog="Any other option goes to PETSc, e.g. -pressure_ksp_monitor.",
        allow_abbrev=False,
    )
    p.add_argument("case", nargs="?", default=None,
                   help="case file (TOML), see docs/case_schema.md; optional with --restart")
    p.add_argument("--restart", default=None, metavar="CHECKPOINT",
                   help='continue from a checkpoint: its file, its run directory, or "latest" '
                        "(the newest in --out or the case's run directory)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/<name>)")
    add_override_option(p)
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty run directory")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p



_RUN_DIR: list[Path] = []  # the run directory, once known (for the abort hook)


def _record_abort(rank: int, exc: BaseException) -> None:
    """Best effort: mark run.json "aborted" with the failing rank and its error."""
    if not _RUN_DIR:
        return
    path = _RUN_DIR[0] / "run.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
        info.update(status="aborted", message=f"rank {rank}: {type(exc).__name__}: {exc}",
                    end_time=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        tmp = path.with_name(f"run.json.abort{rank}")
        tmp.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)
    except (OSError, ValueError):
        pass


def install_abort_hook() -> None:
    """An uncaught exception on any rank prints it with the rank, records it in run.json
    (once main knows the run directory) and aborts every rank. Also gimp_par.tools.bench's."""

    def hook(exc_type, exc, tb) -> None:  # type: ignore[no-untyped-def]
        from mpi4py import MPI

        rank = MPI.COMM_WORLD.Get_rank()
        text = "".join(traceback.format_exception(exc_type, exc, tb))
        sys.stderr.write(f"gimp_par: rank {rank} failed, aborting the job:\n{text}")
        sys.stderr.flush()
        _record_abort(rank, exc)
        time.sleep(0.5)  # let mpiexec forward this rank's message before the abort
        MPI.COMM_WORLD.Abort(EXIT_RUNTIME_FAILURE)

    sys.excepthook = hook


def _git_revision() -> str:
    root = Path(__file__).resolve().parents[2]  # the repository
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


def _connect_checkpoints(sim: object, out: object, run_dir: Path) -> None:
    """Give the run its output and checkpoint writer; signals stop the run at the next
    step with a checkpoint; the case's intervals write more; GIMP_PAR_INJECT_FAULT=
    RANK:STEP makes that rank fail (for the tests)."""
    from gimp_par.run.checkpoint import write_checkpoint

    keep = sim.case.output.checkpoints_kept

    def writer(s: object) -> str:
        state = {"timeseries_rows": out.timeseries_rows, "snapshot_index": s.loop.snapshot_index}
        return str(write_checkpoint(s, run_dir, state, out.provenance_json, keep))

    def on_signal(signum: int, _frame: object) -> None:
        sim.checkpoints.request_stop(signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    fault = None
    text = os.environ.get("GIMP_PAR_INJECT_FAULT", "")
    if text:
        rank_s, _, step_s = text.partition(":")
        fault = (int(rank_s), int(step_s))
    sim.connect(out, writer, fault)


def _remove_if_empty(run_dir: Path) -> None:
    """Remove a run directory this run created and left empty (its snapshots/ too)."""
    for d in (run_dir / "snapshots", run_dir):
        try:
            d.rmdir()
        except OSError:
            return


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (collective)."""
    argv = list(sys.argv if argv is None else argv)
    args, petsc_args, arg_error = parse_with_petsc_options(build_parser(), argv[1:])

    import petsc4py

    petsc4py.init([argv[0], *petsc_args])
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    install_abort_hook()
    fail = report_on_root(rank, "gimp_par")

    if arg_error is not None:
        return fail(f"command line: {arg_error}", EXIT_BAD_INPUT)

    from gimp_par.config.case import load_case, parse_case

    restart_meta = None
    try:
        if args.max_steps is not None and args.max_steps < 0:
            raise CaseError("--max-steps", args.max_steps, "must be >= 0")
        if args.restart is None:
            if args.case is None:
                raise CaseError("case", None, "a case file is required (or --restart)")
            case = load_case(args.case, args.overrides)
        else:
            from gimp_par.run.checkpoint import read_checkpoint_meta, resolve_restart

            hint = args.out
            if hint is None and args.case is not None:
                from gimp_par.run.simulation import run_dir_default

                hint = run_dir_default(load_case(args.case, args.overrides))
            ckpt = resolve_restart(args.restart, hint)
            restart_meta = read_checkpoint_meta(comm, ckpt)
            if args.case is not None:
                text = Path(args.case).read_text(encoding="utf-8")
                if text != restart_meta["case_toml"]:
                    raise CaseError("case", args.case, f"differs from the case {ckpt} was "
                                    "written with (give no case file to use that one)")
            saved = json.loads(restart_meta["overrides"])
            case = parse_case(restart_meta["case_toml"], restart_meta["case_source"],
                              [*saved, *args.overrides])
            run_dir_of_ckpt = ckpt.resolve().parent.parent
            if args.out is not None and Path(args.out).resolve() != run_dir_of_ckpt:
                raise CaseError("--out", str(args.out), f"a restart continues in the "
                                f"checkpoint's run directory {run_dir_of_ckpt}")
    except CaseError as e:
        return fail(str(e), EXIT_BAD_INPUT)

    from gimp_par.config.footprint import footprint, too_big
    from gimp_par.config.pressure_solvers import AUTO, GAMG, solver_kind
    from gimp_par.memory import rank_memory_bytes
    from gimp_par.method.pressure import direct_solve_too_big
    from gimp_par.run.handlers import log
    from gimp_par.run.output import TIMING_FILE, RunOutput, prepare_run_dir
    from gimp_par.run.simulation import Simulation, run_dir_default

    # what the run needs, refused before anything is allocated: the whole tank in one
    # replicated direct block, then the whole run's estimate (config/footprint.py)
    try:
        rank_bytes = rank_memory_bytes(comm)
        if (case.pressure.solver != AUTO and solver_kind(case.pressure.solver).replicated
                and case.method.pressure_band == 0):
            why = direct_solve_too_big(case.nx_cells * case.ny_cells, rank_bytes,
                                       advice=f'use "{GAMG.name}", or a pressure band')
            if why is not None:
                raise CaseError("pressure.solver", case.pressure.solver, why)
        why = too_big(footprint(case, comm.Get_size()), rank_bytes)
        if why is not None:
            raise CaseError("grid.cell_size", case.grid.cell_size,
                            f"{case.nx_cells} x {case.ny_cells} cells and "
                            f"{case.n_particles} particles {why}")
    except CaseError as e:
        return fail(str(e), EXIT_BAD_INPUT)
    if restart_meta is None:
        out_dir = args.out if args.out is not None else run_dir_default(case)
        try:
            run_dir = prepare_run_dir(comm, out_dir, args.overwrite)
        except CaseError as e:
            return fail(str(e), EXIT_BAD_INPUT)
    else:
        run_dir = run_dir_of_ckpt
    _RUN_DIR.append(run_dir)

    nranks = comm.Get_size()
    prov = provenance(argv, nranks, list(case.overrides))
    t0 = time.perf_counter()
    try:
        sim = Simulation(case, comm)
    except CaseError as e:  # a split the case cannot use (the same on every rank)
        if restart_meta is None and comm.rank == 0:
            _remove_if_empty(run_dir)
        return fail(str(e), EXIT_BAD_INPUT)
    resume = None
    if restart_meta is not None:
        from gimp_par.run.checkpoint import restore_checkpoint

        try:
            resume = restore_checkpoint(sim, ckpt, restart_meta)
        except CaseError as e:
            sim.destroy()
            return fail(str(e), EXIT_BAD_INPUT)
        resume["restart"] = {"checkpoint": str(ckpt), "time": sim.loop.t,
                             "step": sim.loop.step, "ranks": nranks,
                             "checkpoint_ranks": int(restart_meta["n_ranks"])}
    out = RunOutput(
        comm, run_dir, case.source_text, prov, case.nx_cells, case.ny_cells,
        case.grid.cell_size, resume=resume,
    )
    _connect_checkpoints(sim, out, run_dir)
    on, off = sim.modelled_terms()
    n_total = comm.allreduce(sim.parts.n)
    log(
        comm,
        f"gimp_par {prov['gimp_par']}: case '{case.name}' on {nranks} rank(s), "
        f"{case.nx_cells} x {case.ny_cells} cells, {n_total} particles -> {run_dir}",
    )
    if restart_meta is not None:
        log(comm, f"  restart from {ckpt} (t = {sim.loop.t:.6g} s, step {sim.loop.step}, "
                  f"written on {restart_meta['n_ranks']} rank(s))")
    log(comm, f"  models: {', '.join(on)}")
    if sim.solver_choice:
        log(comm, f"  {sim.solver_choice}")
    log(comm, f"  leaves out: {', '.join(off) if off else 'nothing'}")
    if case.preset:
        chosen = ", ".join(f"{k} = {v:g}" for k, v in case.preset_values) or "nothing"
        log(comm, f"  preset {case.preset}: sets {chosen} (the case's own keys win)")
    for warning in sim.setup_warnings():
        log(comm, f"  warning: {warning}")
    step0, t_start = sim.loop.step, sim.loop.t  # a restart's checkpoint, else 0
    try:
        lp = sim.run(max_steps=args.max_steps, progress=not args.quiet,
                     restarted=restart_meta is not None)
    except SimulationError as e:
        out.finish("failed", str(e))
        sim.destroy()
        return fail(
            f"simulation failed at t = {sim.loop.t:.6g} s, step {sim.loop.step}: {e}",
            EXIT_RUNTIME_FAILURE,
        )
    except RunStopped as e:
        msg = (f"stopped by signal {e.signum} at t = {sim.loop.t:.6g} s, step "
               f"{sim.loop.step}; checkpoint {e.checkpoint}")
        out.finish("stopped", msg)
        sim.destroy()
        log(comm, f"gimp_par: {msg}; continue with --restart latest")
        return EXIT_STOPPED
    wall = time.perf_counter() - t0
    phases = sim.phase_times()
    out.finish("completed", f"{lp.step} steps in {wall:.2f} s")
    if rank == 0:
        # steps: since t = 0; the wall time, phases and limits: this run's steps only
        summary = {"steps": lp.step, "steps_this_run": lp.step - step0, "time": lp.t,
                   "wall_s": wall, "phases_s": phases,
                   "step_limits": sim.dt_limit_steps}
        (run_dir / TIMING_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    if restart_meta is None:
        log(comm, f"done: t = {lp.t:.6g} s in {lp.step} steps, {wall:.2f} s wall")
    else:  # the wall time and the step limits below count this run's steps only
        log(comm, f"done: t = {lp.t:.6g} s at step {lp.step}: {lp.step - step0} steps "
                  f"since the restart at t = {t_start:.6g} s, {wall:.2f} s wall")
    log(comm, "  steps by what bound them: " + ", ".join(
        f"{k} {n}" for k, n in sorted(sim.dt_limit_steps.items(), key=lambda kv: -kv[1])))
    log(
        comm,
        "  phase times (s, max over ranks): "
        + ", ".join(f"{k} {v:.3f}" for k, v in phases.items()),
    )
    sim.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
