"""Benchmark of whole time steps under MPI: cost per phase, KSP iterations, memory.

    mpiexec -n N python -m gimp_par.bench CASE_OR_NAME [--steps N] [--warmup W]
        [--per-cell K] [--json FILE] [--set section.key=value ...] [PETSc options]

CASE_OR_NAME is a case file, or one of the named dam breaks `dam_break_a40`, `_a80`,
`_a160`, `_a320`: cases/dam_break_cfl.toml with a/h = 40 ... 320 (cell size =
particle spacing = 0.146 m / (a/h), the 0.584 m tank unchanged; 2 (a/h)^2 particles).
`--per-cell K` puts K x K particles in a cell (spacing = cell size / K).

The run builds the simulation (no output directory), takes W warm-up steps (numba JIT
loading, first GAMG set-up), resets the phase timers and PETSc event counters, then
times N steps: the loop of Simulation.run without its handlers. A few warm-up steps
leave the particles near their initial lattice, where the kernels' memory accesses and
remaining branches are most regular: a developed flow costs more (the million-particle
case 1.17x on 2 ranks after 200 warm-up steps; docs/performance.md), so give `--warmup` a
few hundred steps to measure one. Rank 0 prints a table;
`--json FILE` writes everything. Times are the maximum over ranks; per particle-step
costs divide by the global particle count. Memory is the peak resident set
(getrusage ru_maxrss) per rank, which includes the Python/numba/PETSc baseline
(measured after the imports, before the case is built).
Exit codes as for `python -m gimp_par`: 0 done, 2 bad input, 3 the simulation failed.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
from pathlib import Path
from typing import Any

from gimp_par.config.pressure_solvers import DEFAULT, DIRECT, GAMG, solver_kind
from gimp_par.errors import RaisingArgumentParser, add_override_option
from gimp_par.run.health import (
    ENERGY_GROWTH_LIMIT,
    energy_growth,
    energy_growth_exceeds,
    energy_scale,
)

ROOT = Path(__file__).resolve().parents[2]  # the repository
DAM_BREAK_CASE = ROOT / "cases" / "dam_break_cfl.toml"
COLUMN_WIDTH = 0.146  # m, the dam-break column width a
NAMED = {f"dam_break_a{n}": n for n in (40, 80, 160, 320)}  # name -> a/h
PHASES = (
    "p2g", "assembly", "solve", "projection", "g2p", "sph", "ghosts", "update", "migration"
)
BENCH_END_TIME = 1.0e3  # s, time.end of the named cases: the step count ends the run


CALIBRATION_ITERATIONS = 2_000_000


def calibration_loop(n: int) -> float:
    """A fixed scalar loop (sqrt, max, products: the SPH kernels' arithmetic) whose time
    compares machines; returns its sum so that nothing is optimised away."""
    total = 0.0
    for k in range(n):
        q = math.sqrt((k % 1000) * 9.0e-6)
        t3 = max(3.0 - q, 0.0)
        t2 = max(2.0 - q, 0.0)
        total += t3 * t3 * t3 * t3 * t3 - 6.0 * t2 * t2 * t2 * t2 * t2
    return total


def machine_info(reps: int = 5) -> dict[str, Any]:
    """What this rank runs on: the CPU's model name (/proc/cpuinfo), the target numba
    compiles for, the logical CPUs, and the best of `reps` times (ms) of a fixed scalar
    numba loop of CALIBRATION_ITERATIONS iterations. Benchmark figures taken on different
    machines compare only after scaling by that time (docs/performance.md)."""
    import os
    import platform

    import llvmlite.binding as llvm
    import numba
    from numba.core import config

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    loop = numba.njit(cache=True)(calibration_loop)
    loop(10)
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        loop(CALIBRATION_ITERATIONS)
        best = min(best, time.perf_counter() - t0)
    return {
        "cpu": model,
        "numba_target": config.CPU_NAME or llvm.get_host_cpu_name(),
        "logical_cpus": os.cpu_count(),
        "calibration_ms": 1e3 * best,
        "calibration_note": f"best of {reps} runs of a fixed scalar numba loop of "
        f"{CALIBRATION_ITERATIONS} iterations (gimp_par.tools.bench.calibration_loop), one per "
        "rank at once, the maximum over ranks",
    }


def rss_peak_mib() -> float:
    """Peak resident set size of this process so far (MiB; Linux ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def named_overrides(name: str, per_cell: int = 1) -> list[str]:
    """`--set` overrides that turn cases/dam_break_cfl.toml into the named case."""
    ratio = NAMED[name]
    h = COLUMN_WIDTH / ratio  # m; tank 0.584 m = 4 a -> 4 a/h cells each way
    return [
        f"grid.cell_size={h!r}",
        f"particles.spacing={h / per_cell!r}",
        # the explicit SPH term limits the step by the particle spacing: 1e-3 s is stable
        # at the paper's one particle per cell; K x K per cell at 1e-3 s blew up within
        # 10 steps at a/h = 160 (K = 4) and is stable at 1e-3 / K (docs/performance.md)
        f"time.dt_max={1e-3 / per_cell!r}",
        "output.interval=0",
        f"time.end={BENCH_END_TIME!r}",
    ]


def build_case(case_or_name: str, per_cell: int | None = None, overrides: list[str] | None = None):
    """The Case for a case file or a named case; user overrides are applied last."""
    from gimp_par.config.case import load_case

    user = list(overrides or [])
    if case_or_name in NAMED:
        ov = named_overrides(case_or_name, per_cell or 1) + user
        return load_case(DAM_BREAK_CASE, ov)
    case = load_case(case_or_name, user)
    if per_cell is not None and per_cell != case.particles.per_cell:
        spacing = case.grid.cell_size / per_cell
        case = load_case(case_or_name, user + [f"particles.spacing={spacing!r}"])
    return case


class _EventClock:
    """PETSc log-event time (s) and count of PCSetUp and KSPSolve since `reset()`, this rank."""

    NAMES = ("PCSetUp", "KSPSetUp", "KSPSolve")

    def __init__(self) -> None:
        from petsc4py import PETSc

        PETSc.Log.begin()
        self._events = {n: PETSc.Log.Event(n) for n in self.NAMES}
        self._start: dict[str, dict[str, float]] = {}
        self.reset()

    def _now(self) -> dict[str, dict[str, float]]:
        return {n: dict(e.getPerfInfo()) for n, e in self._events.items()}

    def reset(self) -> None:
        self._start = self._now()

    def since_reset(self) -> dict[str, tuple[float, int]]:
        """name -> (time s, count) accumulated since reset()."""
        now = self._now()
        return {
            n: (
                float(now[n]["time"] - self._start[n]["time"]),
                int(now[n]["count"] - self._start[n]["count"]),
            )
            for n in self.NAMES
        }


def _energies(sim: Any) -> tuple[float, float]:
    """(KE + PE, KE) of the particles (J/m; collective)."""
    from gimp_par.run import diagnostics as diag

    p = sim.parts
    ke, pe, _ = diag.energies(sim.comm, p.mass, p.x, p.y, p.u, p.v, sim.case.physics.gravity)
    return float(ke + pe), float(ke)


def _advance(sim: Any, steps: int, its: list[int],
             solved: list[tuple[int, bool]] | None = None) -> int:
    """Simulation.run's per-step work without handlers; returns the steps taken. Collective.

    Appends each step's KSP iterations to `its` and, if given, (unknowns solved, whether
    the pressure band was rebuilt) to `solved`."""
    lp, end = sim.loop, sim.case.time.end
    taken = 0
    for _ in range(steps):
        if lp.t >= end * (1 - 1e-12):
            break
        res = sim.advance()
        if sim.timeseries.due(sim, lp.t):  # the row is not written, but its cost is paid
            sim.timeseries.advance_clock(sim)
        its.append(int(res.solve.iterations))
        if solved is not None:
            solved.append((int(res.solve.unknowns), bool(res.solve.rebuilt)))
        taken += 1
    return taken


def run_benchmark(
    case: Any,
    comm: Any,
    steps: int = 50,
    warmup: int = 5,
    baseline_mib: float | None = None,
) -> dict[str, Any]:
    """Build, warm up and time `steps` steps of `case` on `comm` (collective).

    Returns the same dict on every rank: times in s / ms / us, memory in MiB and bytes.
    `baseline_mib` is this rank's peak RSS before the case was built (default: now).
    """
    import numpy as np
    from mpi4py import MPI
    from petsc4py import PETSc

    from gimp_par.run.simulation import Simulation

    if baseline_mib is None:
        baseline_mib = rss_peak_mib()
    nranks = comm.Get_size()
    machine = machine_info()
    machine["calibration_ms"] = comm.allreduce(machine["calibration_ms"], op=MPI.MAX)
    clock = _EventClock()
    t_build = time.perf_counter()
    sim = Simulation(case, comm, output=None)
    build_s = time.perf_counter() - t_build
    try:
        energy0, _ = _energies(sim)
        warm_its: list[int] = []
        t0 = time.perf_counter()
        warm_done = _advance(sim, warmup, warm_its)
        warm_s = time.perf_counter() - t0
        warm_events = clock.since_reset()

        sim.stepper.timers.seconds.clear()
        n0 = comm.allreduce(sim.parts.n, op=MPI.SUM)
        clock.reset()
        its: list[int] = []
        solved: list[tuple[int, bool]] = []
        comm.Barrier()
        t0 = time.perf_counter()
        done = _advance(sim, steps, its, solved)
        wall_local = time.perf_counter() - t0
        events = clock.since_reset()
        n1 = comm.allreduce(sim.parts.n, op=MPI.SUM)
        energy1, ke1 = _energies(sim)
        scale = energy_scale(energy0, ke1)  # J/m
        local_phases = dict(sim.stepper.timers.seconds)
        extra = {k: local_phases.pop(k, 0.0) for k in ("health", "sort")}
        names = list(PHASES) + sorted(k for k in local_phases if k not in PHASES)
        names = comm.bcast(names, root=0)

        # per-rank vectors, reduced with MAX: phases, extras, wall, events, solve - setup
        pc_t, pc_n = events["PCSetUp"]
        solve_t = local_phases.get("solve", 0.0)
        vec = [local_phases.get(k, 0.0) for k in names]
        vec += [extra["health"], extra["sort"], wall_local, sum(local_phases.values())]
        vec += [pc_t, events["KSPSetUp"][0], events["KSPSolve"][0], max(solve_t - pc_t, 0.0)]
        vec += [warm_s, build_s, warm_events["PCSetUp"][0]]
        arr = np.asarray(vec, float)
        comm.Allreduce(MPI.IN_PLACE, arr, op=MPI.MAX)
        k = len(names)
        phase_max = dict(zip(names, arr[:k].tolist(), strict=True))
        health_s, sort_s, wall_s, total_s, pc_s, kspsetup_s, kspsolve_s, ksp_its_s = arr[
            k : k + 8
        ].tolist()
        warm_max, build_max, warm_pc = arr[k + 8 : k + 11].tolist()
        pc_count = comm.allreduce(pc_n, op=MPI.MAX)

        peak = comm.allgather(rss_peak_mib())
        base = comm.allgather(float(baseline_mib))
        mib = 1024.0 * 1024.0
        particles = n0

        def per(seconds: float) -> dict[str, float]:
            ms = 1e3 * seconds / max(done, 1)
            us = 1e6 * seconds / max(done, 1) / max(particles, 1)
            return {"s": seconds, "ms_per_step": ms, "us_per_particle_step": us}

        its_arr = np.asarray(its if its else [0])
        with sim.solver.options.pushed():  # the database as the solves read it
            options_in_effect = {k: str(v) for k, v in sorted(PETSc.Options().getAll().items())}
        result: dict[str, Any] = {
            "case_name": case.name,
            "machine": machine,
            "ranks": nranks,
            "steps_requested": steps,
            "steps": done,
            "warmup_requested": warmup,
            "warmup": warm_done,
            "particles": particles,
            "particles_end": n1,
            "particles_per_cell": case.particles.per_cell,
            "cells": case.nx_cells * case.ny_cells,
            "grid": [case.nx_cells, case.ny_cells],
            "cell_size_m": case.grid.cell_size,
            "pressure_solver": sim.case.pressure.solver,  # "auto" resolved
            "spacing_m": case.particles.spacing,
            "sim_time_end_s": sim.loop.t,
            "dt_last_s": sim.loop.last_dt if done or warm_done else 0.0,
            "phases": {name: per(phase_max[name]) for name in names},
            "phases_total": per(total_s),
            "other": {"health_allreduce": per(health_s), "sort": per(sort_s)},
            "wall": per(wall_s),
            "steps_per_second": done / wall_s if wall_s > 0 else 0.0,
            "solve_split": {
                "pc_setup": per(pc_s),
                "pc_setup_count": pc_count,
                "ksp_setup_event": per(kspsetup_s),
                "ksp_solve_event": per(kspsolve_s),
                "ksp_solve_minus_setup": per(ksp_its_s),
                "note": f"pc_setup = PETSc PCSetUp event ({GAMG.setup}, or the {DIRECT.setup} of"
                f" pressure.solver = {DIRECT.name}); ksp_solve_minus_setup"
                " = the 'solve' phase minus PCSetUp on each rank; events are max over ranks",
            },
            "ksp_iterations": {
                "mean": float(its_arr.mean()),
                "max": int(its_arr.max()),
                "min": int(its_arr.min()),
                "per_step": [int(i) for i in its],
            },
            "pressure_unknowns": {
                "band_cells": case.method.pressure_band,
                "mean": float(np.mean([u for u, _ in solved])) if solved else 0.0,
                "of_cells": case.nx_cells * case.ny_cells,
                "band_builds": sum(b for _, b in solved),
                "note": "rows the KSP solved per step (all cells without a pressure band); "
                "band_builds = steps that rebuilt the band, its block and a fresh "
                "preconditioner",
            },
            # pressure.solver = "direct": the ordering each factorisation pattern got
            "direct_orderings": dict(sim.solver.orderings),
            "energy": {
                "start_j_per_m": energy0,
                "end_j_per_m": energy1,
                "growth": energy_growth(energy0, energy1, scale),
                # an inflow brings energy in: growth says nothing about stability there;
                # the energies are finite here (the health check stops a non-finite state)
                "stable": None if sim.boundary.inflows else not energy_growth_exceeds(
                    energy0, energy1, scale),
                "note": "a run whose total energy KE + PE grows by more than "
                f"{ENERGY_GROWTH_LIMIT:.0%} of the energy scale is unstable: its times "
                "are not those of the physical flow (not judged with an inflow: null)",
            },
            "rebalances": sim.rebalances,
            "split": [list(sim.grid.ownership[0]), list(sim.grid.ownership[1])],
            "warmup_s": warm_max,
            "warmup_pc_setup_s": warm_pc,
            "build_s": build_max,
            "memory": {
                "peak_rss_mib_max": max(peak),
                "peak_rss_mib_per_rank": peak,
                "baseline_rss_mib_per_rank": base,
                "bytes_per_particle": sum(peak) * mib / max(particles, 1),
                "bytes_per_particle_above_baseline": (sum(peak) - sum(base))
                * mib
                / max(particles, 1),
                "note": "peak RSS (ru_maxrss) includes the Python/numba/PETSc baseline; "
                "baseline = peak RSS after the imports, before the case is built",
            },
            "petsc_options": options_in_effect,
        }
        return result
    finally:
        sim.destroy()


def format_table(r: dict[str, Any]) -> str:
    """A readable summary of a run_benchmark() result."""
    lines = [
        f"{r.get('case', r['case_name'])}: {r['particles']} particles "
        f"({r['particles_per_cell']}^2 per cell), {r['grid'][0]} x {r['grid'][1]} cells, "
        f"{r['ranks']} rank(s), {r['steps']} steps after {r['warmup']} warm-up",
        f"{'phase':<24}{'ms/step':>12}{'us/particle-step':>20}",
    ]

    def row(name: str, d: dict[str, float]) -> str:
        return f"{name:<24}{d['ms_per_step']:>12.3f}{d['us_per_particle_step']:>20.4f}"

    lines += [row(k, v) for k, v in r["phases"].items()]
    lines.append(row("total (phases)", r["phases_total"]))
    sp = r["solve_split"]
    setup = solver_kind(r.get("pressure_solver", DEFAULT)).setup
    lines.append(row(f"  solve: {setup}", sp["pc_setup"]))
    lines.append(row("  solve: KSP iterations", sp["ksp_solve_minus_setup"]))
    lines.append(row("health all-reduce", r["other"]["health_allreduce"]))
    lines.append(row("sort", r["other"]["sort"]))
    lines.append(row("wall (measured loop)", r["wall"]))
    k, m = r["ksp_iterations"], r["memory"]
    lines.append(
        f"KSP iterations mean {k['mean']:.1f} max {k['max']}; "
        f"PCSetUp calls {sp['pc_setup_count']}; {r['steps_per_second']:.2f} steps/s"
    )
    u = r.get("pressure_unknowns")
    if u is not None and u["band_cells"]:
        lines.append(f"pressure band {u['band_cells']} cells: {u['mean']:.0f} of "
                     f"{u['of_cells']} cells solved on average, {u['band_builds']} builds "
                     f"in {r['steps']} steps")
    if r.get("direct_orderings"):
        lines.append("direct solve: fill-reducing ordering per block pattern (since the last "
                     "re-split): " + ", ".join(f"{k} {v}" for k, v in
                                               sorted(r["direct_orderings"].items())))
    lines.append(
        f"peak RSS max {m['peak_rss_mib_max']:.1f} MiB/rank (per rank "
        + ", ".join(f"{x:.1f}" for x in m["peak_rss_mib_per_rank"])
        + f"), baseline {', '.join(f'{x:.1f}' for x in m['baseline_rss_mib_per_rank'])} MiB; "
        f"{m['bytes_per_particle']:.0f} B/particle incl. baseline, "
        f"{m['bytes_per_particle_above_baseline']:.0f} above"
    )
    e = r.get("energy")
    if e is not None:
        verdict = ("not judged (an inflow brings energy in)" if e["stable"] is None
                   else "stable" if e["stable"] else
                   "UNSTABLE, the times above are not those of the physical flow")
        lines.append(f"energy growth {e['growth']:+.2%} of the energy scale: {verdict}")
    if "split" in r:
        lines.append(f"cell split x {r['split'][0]} y {r['split'][1]}")
    mc = r.get("machine")
    if mc is not None:
        lines.append(f"machine: {mc['cpu']} (numba target {mc['numba_target']}), "
                     f"{mc['logical_cpus']} logical CPUs; calibration loop "
                     f"{mc['calibration_ms']:.2f} ms")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (unknown single-dash options are PETSc's)."""
    p = RaisingArgumentParser(
        prog="python -m gimp_par.bench",
        description="Time whole gimp_par steps per phase (run under mpiexec).",
        epilog=f"Named cases: {', '.join(NAMED)}. Other options go to PETSc.",
        allow_abbrev=False,
    )
    p.add_argument("case", help="case file (TOML) or a named case")
    p.add_argument("--steps", type=int, default=50, help="measured steps (default 50)")
    p.add_argument("--warmup", type=int, default=5, help="warm-up steps (default 5)")
    p.add_argument("--per-cell", type=int, default=None, help="K x K particles per cell")
    p.add_argument("--json", type=Path, default=None, help="write the results here (rank 0)")
    add_override_option(p)
    return p



def _init_petsc(petsc_args: list[str]) -> set[str]:
    """Initialise PETSc with the options; returns option names to delete afterwards.

    When PETSc is already initialised (in-process callers such as the tests), the options
    are inserted into the database and removed again when the benchmark ends.
    """
    import petsc4py

    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init([sys.argv[0] if sys.argv else "gimp_par.bench", *petsc_args])
        return set()
    from petsc4py import PETSc

    opts = PETSc.Options()
    before = set(opts.getAll())
    if petsc_args:
        opts.insertString(" ".join(petsc_args))
    return set(opts.getAll()) - before


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; `argv` excludes the program name. Returns the exit code (collective)."""
    from gimp_par.errors import (
        EXIT_BAD_INPUT,
        EXIT_RUNTIME_FAILURE,
        CaseError,
        SimulationError,
        parse_with_petsc_options,
        report_on_root,
    )

    argv = list(sys.argv[1:] if argv is None else argv)
    args, petsc_args, arg_error = parse_with_petsc_options(build_parser(), argv)
    if arg_error is None:
        if args.steps < 1:
            arg_error = f"--steps {args.steps}: must be >= 1"
        elif args.warmup < 0:
            arg_error = f"--warmup {args.warmup}: must be >= 0"
        elif args.per_cell is not None and not 1 <= args.per_cell <= 4:
            arg_error = f"--per-cell {args.per_cell}: must be 1 to 4"
        if arg_error is not None:
            petsc_args = []

    added = _init_petsc(petsc_args)
    from mpi4py import MPI

    import gimp_par.run.simulation  # noqa: F401  (imports counted in the baseline)

    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    baseline = rss_peak_mib()

    fail = report_on_root(rank, "gimp_par.bench")

    try:
        if arg_error is not None:
            return fail(f"command line: {arg_error}", EXIT_BAD_INPUT)
        try:
            case = build_case(args.case, args.per_cell, args.overrides)
        except CaseError as e:
            return fail(str(e), EXIT_BAD_INPUT)
        try:
            result = run_benchmark(case, comm, args.steps, args.warmup, baseline)
        except SimulationError as e:
            return fail(f"simulation failed: {e}", EXIT_RUNTIME_FAILURE)
        result = {"case": args.case, "argv": argv, **result}
        if rank == 0:
            print(format_table(result), flush=True)
            if args.json is not None:
                args.json.parent.mkdir(parents=True, exist_ok=True)
                tmp = args.json.with_name(args.json.name + ".tmp")
                tmp.write_text(json.dumps(result, indent=2, allow_nan=True) + "\n")
                tmp.replace(args.json)
        comm.Barrier()
        return 0
    finally:
        if added:
            from petsc4py import PETSc

            opts = PETSc.Options()
            for name in added:
                opts.delValue(name)


if __name__ == "__main__":
    from gimp_par.run.cli import install_abort_hook

    install_abort_hook()  # an exception on one rank aborts the whole job, nothing hangs
    sys.exit(main())
