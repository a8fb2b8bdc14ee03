"""The time loop's handlers, each with its own schedule: time-series rows and snapshots on
simulated time, checkpoints on simulated and wall-clock time (and on a signal), progress
lines on wall-clock time.

`Simulation.run` calls them after every step in this order: time series, snapshots,
checkpoints, progress. The schedules' clocks that a restart must continue (the next row,
snapshot and checkpoint times, the snapshot index) live in the loop state
(`simulation.LoopState`), which the checkpoint saves; a handler keeps only what a run
starts afresh (wall clocks, the signal seen). Every call is collective: a handler decides
only from all-reduced or identical values.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from mpi4py import MPI

from gimp_par.errors import RunStopped, SimulationError
from gimp_par.kernels.gimp import (
    F_MC,
    F_MU,
    F_MV,
    N_P2G_FIELDS,
    N_STATE_FIELDS,
    S_MC,
    S_P,
    S_UNEW,
    S_VNEW,
)
from gimp_par.kernels.poisson import max_divergence
from gimp_par.kernels.porous import P_NC, max_flux_divergence
from gimp_par.run import diagnostics as diag
from gimp_par.run.health import (
    ENERGY_GROWTH_LIMIT,
    energy_growth,
    energy_growth_exceeds,
    energy_scale,
)

if TYPE_CHECKING:
    from gimp_par.method.step import StepResult
    from gimp_par.run.simulation import Simulation

def log(comm: MPI.Comm, msg: str) -> None:
    """A progress/info line on rank 0 only (stderr, flushed)."""
    if comm.Get_rank() == 0:
        print(msg, file=sys.stderr, flush=True)


def time_eps(end: float) -> float:
    """The tolerance (s) of the schedules' comparisons for a run to `end` (s)."""
    return 1e-9 * max(end, 1.0)


def at_end(t: float, end: float) -> bool:
    """Whether simulated time t (s) has reached the run's end (s)."""
    return t >= end * (1 - 1e-12)


def guarded(comm: MPI.Comm, what: str, write: Callable[[], object]) -> None:
    """Run an output `write` (collective); a failed write on any rank (disk full, the
    directory gone) stops every rank with SimulationError("output_failed")."""
    err = ""
    try:
        write()
    except (OSError, RuntimeError) as e:
        err = f"{type(e).__name__}: {e}"
    errors = comm.allgather(err)
    failed = [f"rank {r}: {m}" for r, m in enumerate(errors) if m]
    if failed:
        raise SimulationError(
            "output_failed",
            f"writing the {what} failed ({failed[0]}); the files written before stay "
            "complete (snapshots and checkpoints are renamed only when whole)",
        )


# -- time series ----------------------------------------------------------------------
def timeseries_row(sim: Simulation, wall_elapsed: float) -> dict[str, float | int]:
    """One time-series row of the run's present state (collective)."""
    c, g, p, lp = sim.case, sim.grid, sim.parts, sim.loop
    comm = sim.comm
    front, height = diag.front_and_height(comm, p.x, p.y, g.h, 0.5 * c.particles.spacing)
    ke, pe, mass = diag.energies(comm, p.mass, p.x, p.y, p.u, p.v, c.physics.gravity)
    state = g.local_view(g.state_local, N_STATE_FIELDS)
    if sim.porous is not None:
        # a porous cell's full mass is that of its pore water, n rho h^2
        state = state.copy()
        state[..., S_MC] /= sim.porous.nodes[..., P_NC]
    oc = g.owned_cells
    owned = (oc.i0, oc.i1, oc.j0, oc.j1)
    spread, n_int, density = diag.mass_spread(
        comm, state, g.origin, owned, g.nxc, g.nyc, c.fluid.density * g.h**2, g.boundary.sides
    )
    md = comm.allreduce(lp.min_distance, op=MPI.MIN)
    mdiv = comm.allreduce(lp.max_div, op=MPI.MAX)
    n_tot = comm.allreduce(p.n, op=MPI.SUM)
    # particles leave only through open faces (a lost one stops the run), so the
    # count removed needs no per-rank counter, which a checkpoint could not restore
    removed = c.n_particles + lp.injected - n_tot
    its = lp.ksp_its_since_row or [0]
    row: dict[str, float | int] = {
        "time": lp.t,
        "dt": lp.last_dt,
        "step": lp.step,
        "front": front,
        "height": height,
        "kinetic_energy": ke,
        "potential_energy": pe,
        "mass": mass,
        "particles": n_tot,
        "removed": removed,
        "injected": lp.injected,
        "ksp_its": lp.last_stats.iterations if lp.last_stats else 0,
        "ksp_its_max": max(its),
        "ksp_its_mean": float(np.mean(its)),
        "ksp_residual": lp.last_stats.residual if lp.last_stats else 0.0,
        "ksp_fallbacks": sim.solver.fallbacks,
        "div_max": mdiv,
        "mass_spread": spread,
        "interior_cells": n_int,
        "interior_density": density,
        "min_distance": md if math.isfinite(md) else float("nan"),
        "max_speed": lp.max_speed,
        "wall_time": wall_elapsed,
    }
    if c.probes:
        probes = [(pr.name, pr.x, pr.y) for pr in c.probes]
        vals = diag.probe_pressures(
            comm, probes, state, g.origin, owned, g.h, g.nxc, g.nyc, bkind=g.boundary.kind,
            gravity=c.physics.gravity,
            rho_floor=c.method.air_density_ratio * c.fluid.density,
            light=sim.solver.light[:2])  # (eps_rho, ref): the open faces' p_b
        row.update({f"p_{k}": v for k, v in vals.items()})
    lp.ksp_its_since_row = []
    return row


class TimeSeries:
    """A time-series row every `interval` (s) of simulated time and at the end; each row
    also checks the energy (a run without a source stops with energy_growth when its
    total energy rises by more than health.ENERGY_GROWTH_LIMIT of its scale)."""

    def __init__(self, interval: float, end: float) -> None:
        self.interval, self.end = interval, end
        self.last_row: dict[str, float | int] = {}

    def due(self, sim: Simulation, t: float) -> bool:
        """Whether a row is due at simulated time t (s)."""
        return t >= sim.loop.next_timeseries - time_eps(self.end) or at_end(t, self.end)

    def advance_clock(self, sim: Simulation) -> None:
        """The next row's time: past the present time (after a row)."""
        lp, eps = sim.loop, time_eps(self.end)
        while lp.next_timeseries <= lp.t + eps:
            lp.next_timeseries += self.interval

    def __call__(self, sim: Simulation, wall_elapsed: float) -> None:
        lp = sim.loop
        if not self.due(sim, lp.t):
            return
        t0 = time.perf_counter()
        g = sim.grid
        state = g.local_view(g.state_local, N_STATE_FIELDS)
        oc = g.owned_cells
        gi0, gj0 = g.origin
        if not lp.step:
            lp.max_div = 0.0
        elif sim.porous is not None:  # the projection makes div(n v) zero
            lp.max_div = max_flux_divergence(state, sim.porous.nodes, gi0, gj0, oc.i0, oc.i1,
                                             oc.j0, oc.j1, g.h)
        else:
            lp.max_div = max_divergence(state, gi0, gj0, oc.i0, oc.i1, oc.j0, oc.j1, g.h)
        row = timeseries_row(sim, wall_elapsed)
        self.last_row = row
        self.check_energy(sim, row)
        out = sim.output
        if out is not None:
            guarded(sim.comm, "time series", lambda: out.append_timeseries(row))
        self.advance_clock(sim)
        sim.stepper.timers.add("diagnostics", t0)

    @staticmethod
    def check_energy(sim: Simulation, row: dict[str, float | int]) -> None:
        """Stop with energy_growth if KE + PE rose without a source (same on every rank);
        a case with inflows has one, and is not checked."""
        e = float(row["kinetic_energy"]) + float(row["potential_energy"])
        lp = sim.loop
        if lp.energy0 is None:
            lp.energy0 = e
        lp.ke_max = max(lp.ke_max, float(row["kinetic_energy"]))
        scale = energy_scale(lp.energy0, lp.ke_max)
        if sim.boundary.inflows:
            return  # an inflow is an energy source (kinetic, potential and pressure work)
        if energy_growth_exceeds(lp.energy0, e, scale):
            raise SimulationError(
                "energy_growth",
                f"total energy {e:.6g} J/m rose above its initial {lp.energy0:.6g} J/m by "
                f"{energy_growth(lp.energy0, e, scale):.1%} of the energy scale (limit "
                f"{ENERGY_GROWTH_LIMIT:.0%}) at t = {lp.t:.6g} s: a numerical instability; "
                "reduce time.cfl or time.dt",
            )


# -- snapshots ------------------------------------------------------------------------
def snapshot_fields(sim: Simulation) -> tuple[dict[str, np.ndarray], dict[str, tuple]]:
    """Local particle arrays and owned grid blocks for a snapshot."""
    p, g = sim.parts, sim.grid
    parts = {
        "gid": p.gid.copy(),
        "x": p.x.copy(),
        "y": p.y.copy(),
        "u": p.u.copy(),
        "v": p.v.copy(),
        "p": p.p.copy(),
        "rank": np.full(p.n, sim.comm.Get_rank(), np.int32),
    }
    state = g.local_view(g.state_local, N_STATE_FIELDS)
    acc = g.local_view(g.p2g_local, N_P2G_FIELDS)
    oc = g.owned_cells
    gi0, gj0 = g.origin
    cs = (slice(oc.j0 - gj0, oc.j1 - gj0), slice(oc.i0 - gi0, oc.i1 - gi0))
    csp = (slice(oc.j0 - gj0, oc.j1 - gj0), slice(oc.i0 + 1 - gi0, oc.i1 + 1 - gi0))
    csn = (slice(oc.j0 + 1 - gj0, oc.j1 + 1 - gj0), slice(oc.i0 - gi0, oc.i1 - gi0))
    u_c = 0.5 * (state[cs + (S_UNEW,)] + state[csp + (S_UNEW,)])
    v_c = 0.5 * (state[cs + (S_VNEW,)] + state[csn + (S_VNEW,)])
    origin = (oc.i0, oc.j0)
    grid = {
        "mass": (np.ascontiguousarray(acc[cs + (F_MC,)]), origin),
        "pressure": (np.ascontiguousarray(state[cs + (S_P,)]), origin),
        "u": (np.ascontiguousarray(u_c), origin),
        "v": (np.ascontiguousarray(v_c), origin),
    }
    if sim.porous is not None:  # the cells' porosity (1 outside the zones)
        grid["porosity"] = (np.ascontiguousarray(sim.porous.nodes[cs + (P_NC,)]), origin)
    on = g.owned_nodes
    nyf = slice(on.j0 - gj0, min(on.j1, g.nyc) - gj0)
    nxf = slice(on.i0 - gi0, on.i1 - gi0)
    grid["u_face"] = (
        np.ascontiguousarray(state[nyf, nxf, S_UNEW]),
        (on.i0, on.j0),
        (g.nyc, g.nxc + 1),
    )
    grid["mass_u_face"] = (
        np.ascontiguousarray(acc[nyf, nxf, F_MU]),
        (on.i0, on.j0),
        (g.nyc, g.nxc + 1),
    )
    nxv = slice(on.i0 - gi0, min(on.i1, g.nxc) - gi0)
    nyv = slice(on.j0 - gj0, on.j1 - gj0)
    grid["v_face"] = (
        np.ascontiguousarray(state[nyv, nxv, S_VNEW]),
        (on.i0, on.j0),
        (g.nyc + 1, g.nxc),
    )
    grid["mass_v_face"] = (
        np.ascontiguousarray(acc[nyv, nxv, F_MV]),
        (on.i0, on.j0),
        (g.nyc + 1, g.nxc),
    )
    return parts, grid


class Snapshots:
    """An HDF5 snapshot every `interval` (s) of simulated time and at the end (none when
    the interval is 0 or the run has no output); `particles` / `grid` choose the groups."""

    def __init__(self, interval: float, end: float, particles: bool, grid: bool) -> None:
        self.interval, self.end = interval, end
        self.particles, self.grid = particles, grid

    def __call__(self, sim: Simulation, wall_elapsed: float) -> None:
        lp, out = sim.loop, sim.output
        if out is None or self.interval <= 0:
            return
        eps = time_eps(self.end)
        if not (lp.t >= lp.next_snapshot - eps or at_end(lp.t, self.end)):
            return
        t0 = time.perf_counter()
        parts, grid = snapshot_fields(sim)
        if not self.particles:
            parts = {}
        if not self.grid:
            grid = {}
        guarded(sim.comm, f"snapshot {lp.snapshot_index}", lambda: out.write_snapshot(
            lp.snapshot_index, lp.t, lp.step, parts, grid))
        sim.stepper.timers.add("output", t0)
        lp.snapshot_index += 1
        while lp.next_snapshot <= lp.t + eps:
            lp.next_snapshot += self.interval


# -- checkpoints ----------------------------------------------------------------------
class Checkpoints:
    """A checkpoint every `interval` (s) of simulated time, every `wall_interval` (s) of
    wall-clock time (rank 0's clock decides), and when a signal asks the run to stop;
    written at the next aligned step. After the checkpoint of a
    signal the run stops with RunStopped. `align_steps`: checkpoints are written only at
    multiples of it (simulation.ALIGN_STEPS), where a restart can begin exactly.

    `writer` (set by the command line; collective, returns the path written) writes one;
    without it no checkpoint is written and a signal stops the run at once. `signal_seen`
    is the signal number a handler recorded on this rank; the step's health all-reduce
    spreads it (`note_health`)."""

    def __init__(self, interval: float, wall_interval: float, end: float,
                 align_steps: int) -> None:
        self.interval, self.wall_interval, self.end = interval, wall_interval, end
        self.align_steps = align_steps
        self.writer: Callable[[Simulation], str] | None = None
        self.signal_seen = 0
        self.stop_requested = False
        self.wall_due = False
        self.next_wall = math.inf

    def start(self, sim: Simulation, wall_now: float, restarted: bool) -> None:
        """The schedules at the loop's start: the wall clock from now; on a fresh run the
        first simulated-time checkpoint."""
        if self.wall_interval > 0:
            self.next_wall = wall_now + self.wall_interval
        if not restarted:
            sim.loop.next_checkpoint = self.interval if self.interval > 0 else math.inf

    def request_stop(self, signum: int) -> None:
        """A signal arrived on this rank (a signal handler's call): every rank stops after
        the next aligned step's checkpoint (the health all-reduce spreads it)."""
        self.signal_seen = signum

    def wall_clock_due(self) -> bool:
        """Whether this rank's wall clock has passed the next wall-clock checkpoint."""
        return time.perf_counter() >= self.next_wall

    def note_health(self, stop_signal: int, wall_due: bool) -> None:
        """The all-reduced signal number and wall-clock flag of this step."""
        self.stop_requested = stop_signal > 0
        self.signal_seen = stop_signal
        self.wall_due = wall_due

    def __call__(self, sim: Simulation, wall_elapsed: float) -> None:
        lp = sim.loop
        eps = time_eps(self.end)
        due = (lp.t >= lp.next_checkpoint - eps and not at_end(lp.t, self.end)) or self.wall_due
        if not (due or self.stop_requested) or lp.step % self.align_steps != 0:
            return
        if self.writer is None:
            if self.stop_requested:
                raise RunStopped(self.signal_seen, "none (no output directory)")
            return
        while lp.next_checkpoint <= lp.t + eps:
            lp.next_checkpoint += self.interval if self.interval > 0 else math.inf
        t0 = time.perf_counter()
        written: list[str] = []
        writer = self.writer
        guarded(sim.comm, "checkpoint", lambda: written.append(writer(sim)))
        path = written[0]
        sim.stepper.timers.add("checkpoint", t0)
        if self.wall_interval > 0:
            self.next_wall = time.perf_counter() + self.wall_interval
        self.wall_due = False
        if self.stop_requested:
            raise RunStopped(self.signal_seen, path)


# -- progress -------------------------------------------------------------------------
def format_seconds(s: float) -> str:
    """A duration (s) as 1h02m, 3m05s or 42s ("?" if not finite)."""
    if not math.isfinite(s):
        return "?"
    s = int(s)
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class Progress:
    """A progress line on rank 0 every `interval` (s) of wall-clock time: the time, the
    step and what bound it, the rate and an estimate of the time left."""

    def __init__(self, interval: float, end: float) -> None:
        self.interval, self.end = interval, end
        self.next_wall = math.inf
        self.last_step, self.last_wall = 0, 0.0

    def start(self, sim: Simulation, wall_now: float, enabled: bool) -> None:
        self.next_wall = wall_now + self.interval if enabled else math.inf
        self.last_step, self.last_wall = sim.loop.step, wall_now

    def __call__(self, sim: Simulation, result: StepResult) -> None:
        now = time.perf_counter()
        if now < self.next_wall:
            return
        lp, dt = sim.loop, sim.loop.last_dt
        rate = (lp.step - self.last_step) / max(now - self.last_wall, 1e-9)
        left = (self.end - lp.t) / max(dt, 1e-300) / max(rate, 1e-9)
        log(
            sim.comm,
            f"t = {lp.t:.4f} / {self.end:g} s  dt = {dt:.3e} s ({sim.dt_limit})  "
            f"step {lp.step}  "
            f"{rate:.1f} steps/s  ~{format_seconds(left)} left  "
            f"(KSP {result.solve.iterations} its)",
        )
        self.next_wall = now + self.interval
        self.last_step, self.last_wall = lp.step, now
