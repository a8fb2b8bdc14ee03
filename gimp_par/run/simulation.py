"""Build a run from a validated case and drive the time loop with scheduled handlers.

The loop is `while t < end: dt = choose_dt(); step(dt); handlers`. Handlers run on a
simulated-time schedule (time series, snapshots) or a wall-clock one (progress). Every
step ends with one small all-reduce (fastest particle, health counters), so a failure
detected on any rank stops every rank at the same step with the same message.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mpi4py import MPI

from gimp_par.config.case import Case
from gimp_par.config.pressure_solvers import AUTO, solver_kind
from gimp_par.domain import balance
from gimp_par.domain.boundary import Boundary
from gimp_par.domain.grid import N_STATE_FIELDS, Grid, ghost_width_for
from gimp_par.domain.particles import (
    FLOAT_FIELDS,
    INT_FIELDS,
    BlockSeed,
    Exchanger,
    Particles,
    seed_blocks,
    seeded_id_count,
)
from gimp_par.errors import RunStopped, SimulationError
from gimp_par.kernels.gimp import F_MC, F_MU, F_MV, S_P, S_UNEW, S_VNEW, sort_key
from gimp_par.kernels.motion import fastest_speed
from gimp_par.kernels.poisson import max_divergence
from gimp_par.kernels.sph import lattice_stability
from gimp_par.method.pressure import PressureSolver, SolveStats, choose_solver, push_options
from gimp_par.method.step import (
    Physics,
    Stepper,
    StepResult,
    flip_fraction,
    light_phase_reference,
    sph_stiffness,
)
from gimp_par.run import diagnostics as diag
from gimp_par.run.health import (
    ENERGY_GROWTH_LIMIT,
    HEALTH_SLOTS,
    HealthSlot,
    energy_growth,
    energy_growth_exceeds,
    energy_scale,
)

WALL_CODES = {"free-slip": 1, "no-slip": 1, "open": 0}
# Every ALIGN_STEPS steps the particles are sorted by cell and the pressure solver builds
# its preconditioner from scratch; checkpoints are written only at these steps, so that a
# restart begins exactly where the continuous run stands (no history elsewhere).
ALIGN_STEPS = 50
# lattice_stability below this (relative eigenvalue; 0 is neutral) counts as unstable
LATTICE_UNSTABLE = -1e-9
# The SPH term's step limit is SPH_SAFETY x 2 / omega (2 / omega: the explicit update's
# linear stability limit on the stiffest lattice mode; docs/method.md section 7)
SPH_SAFETY = 0.5


def log(comm: MPI.Comm, msg: str) -> None:
    """A progress/info line on rank 0 only (stderr, flushed)."""
    if comm.Get_rank() == 0:
        print(msg, file=sys.stderr, flush=True)


@dataclass
class LoopState:
    """Where the run is: time (s), step count, next handler times."""

    t: float = 0.0
    step: int = 0
    next_timeseries: float = 0.0
    next_snapshot: float = 0.0
    snapshot_index: int = 0
    last_stats: SolveStats | None = None
    ksp_its_since_row: list[int] = field(default_factory=list)
    min_distance: float = math.inf
    injected: int = 0  # particles added through inflows, on all ranks (the same count)
    max_speed: float = 0.0
    max_pressure: float = 0.0  # largest particle pressure of the last step (Pa), >= 0
    last_dt: float = 0.0  # the last step (s): the leapfrog's kick is (last_dt + dt) / 2
    max_div: float = 0.0
    energy0: float | None = None
    ke_max: float = 0.0
    next_checkpoint: float = math.inf


class Simulation:
    """One run of a case on the ranks of `comm` (collective construction)."""

    def __init__(self, case: Case, comm: MPI.Comm, output: object | None = None) -> None:
        self.case, self.comm, self.output = case, comm, output
        h = case.grid.cell_size
        s = case.particles.spacing
        walls = case.tank.walls
        sides = (walls.left, walls.right, walls.bottom, walls.top)
        sph_radius = case.method.sph_radius * s
        fit_radius = case.method.pressure_fit_radius * h
        self._wall_flags = tuple(WALL_CODES[w] for w in sides)
        self._ghost_width = ghost_width_for(h, max(sph_radius, fit_radius))
        blocks = [
            BlockSeed(b.x0, b.x1, b.y0, b.y1, b.u, b.v, 0, b.amplitude, b.wavelength, b.phase,
                      b.omega, b.gradient, b.taylor_green)
            for b in case.fluid.blocks
        ]
        # inflow ids continue after every id the seeding reserves (wavy blocks skip some)
        self.boundary = Boundary(case.nx_cells, case.ny_cells, h, self._wall_flags,
                                 case.ports, s, seeded_id_count(blocks, s))
        self.grid = self._make_grid(None)
        self._petsc_procs = self.grid.proc_sizes  # PETSc's process grid for this tank
        self.parts: Particles = seed_blocks(self.grid, blocks, s, case.fluid.density)
        # pressure.solver = "auto": the run's case names the solver it picked (the same on
        # every rank, and again on a restart: it sees the seeded particles)
        self.solver_choice = ""
        if case.pressure.solver == AUTO:
            name, why = choose_solver(case, self.grid, self.parts.x, self.parts.y)
            case = dataclasses.replace(
                case, pressure=dataclasses.replace(case.pressure, solver=name))
            self.case = case
            self.solver_choice = f'pressure.solver = "{AUTO}" picked "{name}": {why}'
        push_options(case.pressure.petsc_options, case.pressure.solver)
        rho0 = case.fluid.density
        self.physics = Physics(
            rho0=rho0,
            gravity=tuple(case.physics.gravity),
            nu=case.fluid.viscosity / rho0,
            spacing=s,
            alpha=case.method.alpha,
            beta=case.method.beta,
            sph_radius=sph_radius,
            fit_radius=fit_radius,
            air_density_ratio=case.method.air_density_ratio,
            wall_beta_width=case.method.wall_beta_width * h,
            noslip=tuple(1 if w == "no-slip" else 0 for w in sides),
            sph_velocity_base=case.method.sph_velocity_base,
            scheme=case.method.scheme,
        )
        # omega^2 = sph_stiffness * P of the SPH term's fastest lattice mode (1/s^2 per
        # Pa): the explicit stability limit of the step (docs/method.md section 7)
        self._sph_stiffness = (
            sph_stiffness(case.method.sph_radius, s, rho0, case.method.beta)
            if self.physics.has_sph else 0.0)
        self._make_solvers()
        self.loop = LoopState()
        # set by the command line: a signal number to stop at (any rank), a function that
        # writes a checkpoint (collective, returns its path), and a fault to inject for
        # the tests ((rank, step): raise on that rank before that step)
        self.stop_signal = 0
        self.checkpoint_writer: Callable[[Simulation], str] | None = None
        self.inject_fault: tuple[int, int] | None = None
        self.stop_requested = False
        self.wall_checkpoint_due = False
        self._next_wall_checkpoint = math.inf
        self.dt_limit = ""  # what bound the last step (choose_dt)
        self.dt_limit_steps: dict[str, int] = {}  # steps bound by each limit, this run
        self.rebalances = 0
        self.sort_particles()
        self._g_abs = math.hypot(*case.physics.gravity)
        self.rebalance()
        # the first step's limits: the fastest initial particle and a bound on the pressure
        # before the first solve (a restart replaces both with the checkpoint's)
        self.check_health(0, 0, 0)
        self.loop.max_pressure = self.initial_pressure_bound()

    # -- the rank layout (gimp_par/domain/balance.py) ------------------------------------------
    def _make_grid(self, ownership: tuple[list[int], list[int]] | None) -> Grid:
        case = self.case
        grid = Grid(self.comm, case.nx_cells, case.ny_cells, case.grid.cell_size,
                    self._wall_flags, self._ghost_width, ownership)
        # the boundary's arrays, shared: set_step updates the inflow faces in place
        grid.bkind, grid.bvel = self.boundary.kind, self.boundary.velocity
        if case.obstacles:
            grid.obstacles = np.array(
                [[o.i0, o.i1, o.j0, o.j1] for o in case.obstacles], dtype=np.int64
            )
        return grid

    def _make_solvers(self) -> None:
        """The exchanger, pressure solver and stepper of `self.grid` (collective)."""
        self.exchanger = Exchanger(self.grid)
        band = self.case.method.pressure_band
        light = None
        if band:
            ref = light_phase_reference(self.grid, self.physics.gravity)
            eps_rho = self.physics.air_density_ratio * self.physics.rho0
            light = (eps_rho, ref, *self.physics.gravity)
        self.solver = PressureSolver(self.grid, self.case.fluid.density,
                                     even_split=self.case.parallel.load_balance == "particles",
                                     band=band, light=light,
                                     solver=self.case.pressure.solver)
        self.stepper = Stepper(self.grid, self.parts, self.exchanger, self.solver, self.physics)

    def rebalance(self) -> bool:
        """Re-split the tank if `parallel.load_balance = "particles"` and a split of less
        predicted cost exists (gimp_par/domain/balance.py); True if it moved (collective)."""
        if self.comm.Get_size() == 1 or self.case.parallel.load_balance != "particles":
            return False
        g, p = self.grid, self.parts
        min_width = max(g.ghost_width, self.case.method.pressure_band + 1)
        # the present process grid first, then the others of no longer cuts than PETSc's
        grids = [g.proc_sizes] + [pq for pq in balance.process_grids(
            self.comm.Get_size(), g.nxc, g.nyc, self._petsc_procs, min_width)
            if pq != g.proc_sizes]
        band = self.solver.band
        split, _, _ = balance.choose_ownership(
            self.comm, p.x, p.y, g.h, g.nxc, g.nyc, grids, min_width,
            self.case.parallel.particle_cost, g.ownership,
            band.active_cells_near(p.x, p.y) if band is not None else None)
        return self.relayout(split)

    def relayout(self, ownership: tuple[list[int], list[int]]) -> bool:
        """Move the run onto a grid with the given ownership ranges: the particles, the
        projected grid state and the pressure (the next solve's initial guess) go to
        their new owners; the pressure solver and its preconditioner are rebuilt.
        Returns False (and does nothing) if the split is the present one. Collective."""
        old = self.grid
        ownership = ([int(n) for n in ownership[0]], [int(n) for n in ownership[1]])
        if ownership == old.ownership:
            return False
        comm, size = self.comm, self.comm.Get_size()
        old_cells = list(self.solver.rank_cells)  # the solve's own split
        old_nodes = [old.rank_node_box(r) for r in range(size)]
        pres = self.solver.x.getArray(readonly=True).reshape(self.solver.owned_cells.shape)
        pres = pres.copy()
        state = old.state_owned()
        band = self.solver.band_state()  # the band's last build, on the old grid's cells
        band = None if band is None else band.copy()
        old_cell_boxes = [old.rank_cell_box(r) for r in range(size)]
        floats, ints = self.parts.pack(np.arange(self.parts.n))
        timers, fallbacks = self.stepper.timers, self.solver.fallbacks
        self.solver.destroy()
        old.destroy()
        self.grid = g = self._make_grid(ownership)
        new_nodes = [g.rank_node_box(r) for r in range(size)]
        state = balance.move_boxes(comm, old_nodes, new_nodes, state)
        owners = g.owner_of_cells(*g.cells_of(floats[:, 0], floats[:, 1]))
        floats, ints = balance.move_rows(comm, owners, floats, ints)
        self.parts.n = 0
        self.parts.append(floats, ints)
        self._make_solvers()
        if band is not None:
            # the new solver solves on the band the old one had, so a re-split (which a
            # different rank count does at other steps, or not at all) never rebuilds it
            new_cell_boxes = [g.rank_cell_box(r) for r in range(size)]
            moved = balance.move_boxes(comm, old_cell_boxes, new_cell_boxes,
                                       band.astype(np.float64)[..., None])
            self.solver.restore_band(moved[..., 0] > 0.5)
        pres = balance.move_boxes(comm, old_cells, self.solver.rank_cells, pres)
        self.stepper.timers = timers
        self.solver.fallbacks = fallbacks
        self.solver.x.setArray(pres.ravel())
        g.set_state_owned(state)
        self.sort_particles()
        return True

    # -- set-up facts -----------------------------------------------------------------
    def modelled_terms(self) -> tuple[list[str], list[str]]:
        """What this run computes and what it leaves out (printed at start)."""
        c, ph = self.case, self.physics
        solve = solver_kind(c.pressure.solver).label
        if c.method.pressure_band:
            solve += f", band of {c.method.pressure_band} cells"
        blend = {"rate": "per unit time", "paper": "per step"}[c.method.scheme]
        on = ["uGIMP P2G/G2P", f"FLIP/PIC blend {blend} (method.scheme = {c.method.scheme})",
              f"variational pressure projection ({solve})"]
        off: list[str] = []
        (on if c.has_gravity else off).append("gravity")
        (on if ph.has_viscosity else off).append("viscosity")
        (on if ph.has_sph else off).append("SPH pressure-gradient correction")
        (on if c.obstacles else off).append("obstacles")
        b = self.boundary
        (on if b.inflows else off).append(
            f"inflow ({len(b.inflows)} segment{'s' * (len(b.inflows) != 1)})"
            if b.inflows else "inflow")
        (on if b.n_outflows else off).append(
            f"outflow ({b.n_outflows} segment{'s' * (b.n_outflows != 1)})"
            if b.n_outflows else "outflow")
        return on, off

    def setup_warnings(self) -> list[str]:
        """Warnings about the case's choices, printed at start (measured, not guessed)."""
        warnings = []
        fit = self.case.method.pressure_fit_radius
        if self.physics.has_sph and fit < 1.5:
            warnings.append(
                f"method.pressure_fit_radius = {fit:g} cells: below 1.5 cells some particles "
                "see too few cell centres for a linear pressure fit (they get a weighted "
                "mean, or 0 with no cell); 2 is the default (docs/method.md section 6)")
        if self.physics.has_sph:
            r = self.case.method.sph_radius
            stability = lattice_stability(r)
            if stability < LATTICE_UNSTABLE:
                warnings.append(
                    f"method.sph_radius = {r:g}: the square particle lattice is linearly "
                    f"unstable under the SPH gradient (relative eigenvalue {stability:.2e}); "
                    "still water will drift from it; 2.55-2.8 is stable (docs/method.md)"
                )
        return warnings

    def inject(self, t0: float, t1: float) -> int:
        """Add the inflow layers due in (t0, t1] that fall in this rank's cells; returns
        how many this rank added (not collective: every rank computes the same layers,
        and `loop.injected` counts all of them, the same on every rank)."""
        b, g, p = self.boundary, self.grid, self.parts
        layers = b.new_layers(t0, t1)
        if not layers:
            return 0
        x, y, u, v, gid = b.layer_particles(t1, layers)
        c = g.owned_cells
        ci = np.floor(x / g.h).astype(np.int64)
        cj = np.floor(y / g.h).astype(np.int64)
        mine = (ci >= c.i0) & (ci < c.i1) & (cj >= c.j0) & (cj < c.j1)
        k = int(mine.sum())
        if k:
            s = self.case.particles.spacing
            floats = np.zeros((k, len(FLOAT_FIELDS)))
            cols = {name: i for i, name in enumerate(FLOAT_FIELDS)}
            floats[:, cols["x"]] = x[mine]
            floats[:, cols["y"]] = y[mine]
            floats[:, cols["u"]] = u[mine]
            floats[:, cols["v"]] = v[mine]
            floats[:, cols["mass"]] = self.case.fluid.density * s * s
            floats[:, cols["vol"]] = s * s
            ints = np.zeros((k, len(INT_FIELDS)), np.int64)
            ints[:, INT_FIELDS.index("gid")] = gid[mine]
            p.append(floats, ints)
        self.loop.injected += int(gid.size)
        return k

    def sort_particles(self) -> None:
        """Order the particles by cell (stable): memory locality for the transfers."""
        p, g = self.parts, self.grid
        key = np.empty(p.n, np.int64)
        sort_key(p.x, p.y, p.n, g.h, g.nxc, key)
        p.permute(np.argsort(key, kind="stable"))

    # -- time step control -------------------------------------------------------------
    def flow_speed(self) -> float:
        """U (m/s): the fastest particle of the last step or the fastest inflow."""
        return max(self.loop.max_speed, self.boundary.max_inflow_speed)

    def crossing_time(self) -> float:
        """The step at CFL 1 of the grid, h / (U + sqrt(|g| h)) (s; inf if nothing moves
        and there is no gravity): the time scale of the FLIP/PIC rate
        (step.flip_fraction)."""
        h = self.grid.h
        den = self.flow_speed() + math.sqrt(self._g_abs * h)
        return h / den if den > 0.0 else math.inf

    def initial_pressure_bound(self) -> float:
        """A bound (Pa) on the pressure before the first solve, for the first step's SPH
        limit: the hydrostatic pressure of the fluid's whole height along g,
        rho0 |g| (max - min of -g.x/|g| over the particles), plus rho0 U^2. Collective."""
        p, gx, gy = self.parts, *self.physics.gravity
        if p.n:
            pot = -(gx * p.x[:p.n] + gy * p.y[:p.n])
            local = np.array([pot.max(), -pot.min()])
        else:
            local = np.array([-math.inf, -math.inf])
        self.comm.Allreduce(MPI.IN_PLACE, local, op=MPI.MAX)
        span = local[0] + local[1] if np.all(np.isfinite(local)) else 0.0
        return self.physics.rho0 * (span + self.loop.max_speed ** 2)

    def step_limits(self) -> dict[str, float]:
        """Each limit on the next step (s), docs/method.md section 7: the CFL limits of the
        grid, `cfl h / (U + sqrt(|g| h))`, and of the particle spacing, `cfl s / U` (with
        fewer than one particle per cell: a particle moves at most cfl spacings); the
        explicit SPH term, `SPH_SAFETY 2 / omega`, omega^2 = stiffness x the largest particle
        pressure; the explicit viscosity `h^2 / (4 nu)`; time.dt_max. CFL mode only."""
        tc, h = self.case.time, self.grid.h
        s = self.case.particles.spacing
        speed = self.flow_speed()
        limits = {"cfl_grid": tc.cfl * self.crossing_time()}
        if s < h * (1 - 1e-9) and speed > 0.0:
            limits["cfl_particles"] = tc.cfl * s / speed
        omega2 = self._sph_stiffness * self.loop.max_pressure
        if omega2 > 0.0:
            limits["sph"] = SPH_SAFETY * 2.0 / math.sqrt(omega2)
        if math.isfinite(self.case.viscous_dt_limit):
            limits["viscous"] = self.case.viscous_dt_limit
        if math.isfinite(tc.dt_max):
            limits["dt_max"] = tc.dt_max
        return limits

    def choose_dt(self) -> float:
        """Fixed dt, or CFL: the smallest of step_limits(); its name is `dt_limit`."""
        tc = self.case.time
        remaining = tc.end - self.loop.t
        if remaining <= 0.0:
            raise RuntimeError(f"no step left: t = {self.loop.t!r} s is time.end = {tc.end!r} s")
        if tc.dt is not None:
            dt = tc.dt
            self.dt_limit = "fixed"
        else:
            limits = self.step_limits()
            self.dt_limit = min(limits, key=limits.__getitem__)
            dt = limits[self.dt_limit]
            if dt < tc.dt_min:
                raise SimulationError(
                    "dt_too_small",
                    f"the step {dt:.3e} s ({self.dt_limit} limit) fell below time.dt_min = "
                    f"{tc.dt_min:.3e} s (fastest particle {self.loop.max_speed:.3e} m/s, "
                    f"largest particle pressure {self.loop.max_pressure:.3e} Pa)",
                )
        # land exactly on the end time without a sliver step
        if dt >= remaining * (1 - 1e-12) or remaining - dt < 1e-6 * dt:
            dt = remaining
        return dt

    def check_health(self, lost: int, bad: int, removed: int) -> None:
        """One all-reduce per step: fastest particle and failure counters, in the slots of
        health.HealthSlot (collective)."""
        p, slot = self.parts, HealthSlot
        local = np.zeros(HEALTH_SLOTS)
        if p.n:
            vmax = fastest_speed(p.x, p.y, p.u, p.v, p.n)
            finite = math.isfinite(vmax)
            local[slot.MAX_SPEED] = vmax if finite else 0.0
            local[slot.NON_FINITE] = 0.0 if finite else 1.0
            pmax = float(p.p.max()) if self.physics.has_sph else 0.0
            local[slot.MAX_PRESSURE] = pmax if math.isfinite(pmax) and pmax > 0.0 else 0.0
        local[slot.ESCAPED] = lost
        local[slot.GHOST_WIDTH] = bad
        local[slot.STOP_SIGNAL] = self.stop_signal  # a signal seen on any rank stops every rank
        if self.comm.rank == 0:  # rank 0's clock decides a wall-clock checkpoint
            due = time.perf_counter() >= self._next_wall_checkpoint
            local[slot.WALL_CHECKPOINT] = 1.0 if due else 0.0
        glob = np.empty(HEALTH_SLOTS)
        self.comm.Allreduce(local, glob, op=MPI.MAX)
        self.loop.max_speed = glob[slot.MAX_SPEED]
        self.loop.max_pressure = glob[slot.MAX_PRESSURE]
        self.stop_requested = glob[slot.STOP_SIGNAL] > 0
        self.stop_signal = int(glob[slot.STOP_SIGNAL])
        self.wall_checkpoint_due = glob[slot.WALL_CHECKPOINT] > 0
        if glob[slot.NON_FINITE] > 0:
            raise SimulationError(
                "non_finite", f"non-finite particle state at step {self.loop.step}"
            )
        if glob[slot.ESCAPED] > 0:
            raise SimulationError(
                "particles_escaped",
                f"particles moved beyond the neighbouring subdomain in one step at step "
                f"{self.loop.step}: reduce the time step or use fewer ranks",
            )
        if glob[slot.GHOST_WIDTH] > 0:
            raise SimulationError(
                "ghost_width", f"a transfer reached beyond the ghost layer at step {self.loop.step}"
            )

    # -- diagnostics ------------------------------------------------------------------
    def diagnostics_row(self, wall_elapsed: float) -> dict[str, float | int]:
        """One time-series row (collective)."""
        c, g, p, lp = self.case, self.grid, self.parts, self.loop
        comm = self.comm
        front, height = diag.front_and_height(comm, p.x, p.y, g.h, 0.5 * c.particles.spacing)
        ke, pe, mass = diag.energies(comm, p.mass, p.x, p.y, p.u, p.v, c.physics.gravity)
        state = g.local_view(g.state_local, N_STATE_FIELDS)
        oc = g.owned_cells
        owned = (oc.i0, oc.i1, oc.j0, oc.j1)
        spread, n_int, density = diag.mass_spread(
            comm, state, g.origin, owned, g.nxc, g.nyc, c.fluid.density * g.h**2, g.wall_flags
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
            "ksp_fallbacks": self.solver.fallbacks,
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
                comm, probes, state, g.origin, owned, g.h, g.nxc, g.nyc, bkind=g.bkind,
                gravity=c.physics.gravity,
                rho_floor=c.method.air_density_ratio * c.fluid.density)
            row.update({f"p_{k}": v for k, v in vals.items()})
        lp.ksp_its_since_row = []
        return row

    def snapshot_data(self) -> tuple[dict[str, np.ndarray], dict[str, tuple]]:
        """Local particle arrays and owned grid blocks for a snapshot."""
        p, g = self.parts, self.grid
        parts = {
            "gid": p.gid.copy(),
            "x": p.x.copy(),
            "y": p.y.copy(),
            "u": p.u.copy(),
            "v": p.v.copy(),
            "p": p.p.copy(),
            "rank": np.full(p.n, self.comm.Get_rank(), np.int32),
        }
        state = g.local_view(g.state_local, N_STATE_FIELDS)
        acc = g.local_view(g.p2g_local, 5)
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

    # -- the loop ---------------------------------------------------------------------
    def run(self, max_steps: int | None = None, progress: bool = True,
            restarted: bool = False) -> LoopState:
        """Advance to time.end (or max_steps); returns the final loop state. Collective.

        `restarted`: the loop state came from a checkpoint, so the t = 0 record is not
        repeated. Raises RunStopped after writing a checkpoint when a signal arrived.
        """
        c, lp = self.case, self.loop
        comm = self.comm
        out = self.output
        t_start = time.perf_counter()
        next_progress = t_start + c.output.progress_interval if progress else math.inf
        snap_dt = c.output.interval
        ck_dt, ck_wall = c.output.checkpoint_interval, c.output.checkpoint_wall_interval
        if ck_wall > 0:
            self._next_wall_checkpoint = t_start + ck_wall
        if not restarted:
            # t = 0: the initial state (P2G only, no pressure yet)
            lp.next_checkpoint = ck_dt if ck_dt > 0 else math.inf
            self.stepper.transfer_to_grid()
            self._record(out, time.perf_counter() - t_start, snap_dt)
        last_progress_step, last_progress_wall = lp.step, t_start
        while lp.t < c.time.end * (1 - 1e-12):
            if max_steps is not None and lp.step >= max_steps:
                break
            res = self.advance()
            dt = lp.last_dt
            self._record(out, time.perf_counter() - t_start, snap_dt)
            self._maybe_checkpoint(ck_dt, ck_wall)
            now = time.perf_counter()
            if now >= next_progress:
                rate = (lp.step - last_progress_step) / max(now - last_progress_wall, 1e-9)
                left = (c.time.end - lp.t) / max(dt, 1e-300) / max(rate, 1e-9)
                log(
                    comm,
                    f"t = {lp.t:.4f} / {c.time.end:g} s  dt = {dt:.3e} s ({self.dt_limit})  "
                    f"step {lp.step}  "
                    f"{rate:.1f} steps/s  ~{_fmt_seconds(left)} left  "
                    f"(KSP {res.solve.iterations} its)",
                )
                next_progress = now + c.output.progress_interval
                last_progress_step, last_progress_wall = lp.step, now
        return lp

    def _maybe_checkpoint(self, ck_dt: float, ck_wall: float) -> None:
        """Write a checkpoint when one is due or a signal asked to stop, at the next step
        that is a multiple of ALIGN_STEPS (collective: the decision uses only all-reduced
        or identical values); then stop if asked."""
        lp = self.loop
        eps = 1e-9 * max(self.case.time.end, 1.0)
        at_end = lp.t >= self.case.time.end * (1 - 1e-12)
        due = (lp.t >= lp.next_checkpoint - eps and not at_end) or self.wall_checkpoint_due
        if not (due or self.stop_requested) or lp.step % ALIGN_STEPS != 0:
            return
        if self.checkpoint_writer is None:
            if self.stop_requested:
                raise RunStopped(self.stop_signal, "none (no output directory)")
            return
        while lp.next_checkpoint <= lp.t + eps:
            lp.next_checkpoint += ck_dt if ck_dt > 0 else math.inf
        t0 = time.perf_counter()
        written: list[str] = []
        self._guarded("checkpoint", lambda: written.append(self.checkpoint_writer(self)))
        path = written[0]
        self.stepper.timers.add("checkpoint", t0)
        if ck_wall > 0:
            self._next_wall_checkpoint = time.perf_counter() + ck_wall
        self.wall_checkpoint_due = False
        if self.stop_requested:
            raise RunStopped(self.stop_signal, path)

    def _check_energy(self, row: dict[str, float | int]) -> None:
        """Stop with energy_growth if KE + PE rose without a source (same on every rank);
        a case with inflows has one, and is not checked."""
        e = float(row["kinetic_energy"]) + float(row["potential_energy"])
        lp = self.loop
        if lp.energy0 is None:
            lp.energy0 = e
        lp.ke_max = max(lp.ke_max, float(row["kinetic_energy"]))
        scale = energy_scale(lp.energy0, lp.ke_max)
        if self.boundary.inflows:
            return  # an inflow is an energy source (kinetic, potential and pressure work)
        if energy_growth_exceeds(lp.energy0, e, scale):
            raise SimulationError(
                "energy_growth",
                f"total energy {e:.6g} J/m rose above its initial {lp.energy0:.6g} J/m by "
                f"{energy_growth(lp.energy0, e, scale):.1%} of the energy scale (limit "
                f"{ENERGY_GROWTH_LIMIT:.0%}) at t = {lp.t:.6g} s: a numerical instability; "
                "reduce time.cfl or time.dt",
            )

    def advance(self) -> StepResult:
        """One step with the chosen dt, the loop bookkeeping, the health all-reduce and the
        periodic sort by cell (collective); no handlers."""
        lp = self.loop
        if self.inject_fault is not None and self.inject_fault == (self.comm.rank, lp.step):
            raise RuntimeError(f"injected fault (GIMP_PAR_INJECT_FAULT) on rank "
                               f"{self.comm.rank} before step {lp.step + 1}")
        if lp.step % ALIGN_STEPS == 0:
            t0 = time.perf_counter()
            if self.rebalance():
                self.rebalances += 1
            self.stepper.timers.add("balance", t0)
        dt = self.choose_dt()
        self.dt_limit_steps[self.dt_limit] = self.dt_limit_steps.get(self.dt_limit, 0) + 1
        if lp.step % ALIGN_STEPS == 0:
            self.solver.fresh_setup_next = True
        self.boundary.set_step(lp.t, dt)
        # the smallest particle distance is computed only for a time-series row
        res = self.take_step(dt, want_min_distance=self.timeseries_due(lp.t + dt))
        if self.boundary.inflows:
            t0 = time.perf_counter()
            self.inject(lp.t, lp.t + dt)
            self.stepper.timers.add("inflow", t0)
        lp.t += dt
        lp.step += 1
        lp.last_stats = res.solve
        lp.ksp_its_since_row.append(res.solve.iterations)
        lp.min_distance = res.min_distance
        if res.solve.fallback:
            log(self.comm, f"warning: step {lp.step}: the pressure KSP "
                           f"({self.case.pressure.solver}) failed; solved with the CG+ICC "
                           f"fallback ({res.solve.iterations} iterations)")
        t0 = time.perf_counter()
        self.check_health(res.lost, res.out_of_array, res.removed)
        t0 = self.stepper.timers.add("health", t0)
        if lp.step % ALIGN_STEPS == 0:
            self.sort_particles()
            self.stepper.timers.add("sort", t0)
        return res

    def take_step(self, dt: float, want_min_distance: bool = True) -> StepResult:
        """The stepper's step of dt (s) with this scheme's FLIP fraction and kick; records
        dt as `loop.last_dt`. Collective. Leapfrog (scheme "rate"): the velocities live at
        half steps, so the forces act over (dt_prev + dt) / 2, over dt / 2 at the start
        (docs/method.md section 7)."""
        lp, ph = self.loop, self.physics
        kick = dt if ph.scheme == "paper" else 0.5 * (lp.last_dt + dt)
        alpha = flip_fraction(ph.scheme, ph.alpha, kick, self.crossing_time())
        res = self.stepper.step(dt, want_min_distance=want_min_distance,
                                flip_fraction=alpha, kick=kick)
        lp.last_dt = dt
        return res

    def timeseries_due(self, t: float) -> bool:
        """Whether a time-series row is due at simulated time t (s)."""
        eps = 1e-9 * max(self.case.time.end, 1.0)
        return t >= self.loop.next_timeseries - eps or t >= self.case.time.end * (1 - 1e-12)

    def advance_timeseries_clock(self) -> None:
        """The next time-series row's time: past the present time (after a row)."""
        lp, eps = self.loop, 1e-9 * max(self.case.time.end, 1.0)
        while lp.next_timeseries <= lp.t + eps:
            lp.next_timeseries += self.case.output.timeseries_interval

    def _record(self, out: object | None, wall: float, snap_dt: float) -> None:
        """Run the simulated-time handlers that are due (collective)."""
        lp = self.loop
        eps = 1e-9 * max(self.case.time.end, 1.0)
        at_end = lp.t >= self.case.time.end * (1 - 1e-12)
        timers = self.stepper.timers
        t0 = time.perf_counter()
        if self.timeseries_due(lp.t):
            g = self.grid
            state = g.local_view(g.state_local, N_STATE_FIELDS)
            oc = g.owned_cells
            gi0, gj0 = g.origin
            lp.max_div = (
                max_divergence(state, gi0, gj0, oc.i0, oc.i1, oc.j0, oc.j1, g.h) if lp.step else 0.0
            )
            row = self.diagnostics_row(wall)
            self.last_row = row
            self._check_energy(row)
            if out is not None:
                self._guarded("time series", lambda: out.append_timeseries(row))
            self.advance_timeseries_clock()
            t0 = timers.add("diagnostics", t0)
        if out is not None and snap_dt > 0 and (lp.t >= lp.next_snapshot - eps or at_end):
            parts, grid = self.snapshot_data()
            if not self.case.output.particles:
                parts = {}
            if not self.case.output.grid:
                grid = {}
            self._guarded(f"snapshot {lp.snapshot_index}", lambda: out.write_snapshot(
                lp.snapshot_index, lp.t, lp.step, parts, grid))
            timers.add("output", t0)
            lp.snapshot_index += 1
            while lp.next_snapshot <= lp.t + eps:
                lp.next_snapshot += snap_dt

    def _guarded(self, what: str, write: Callable[[], object]) -> None:
        """Run an output `write` (collective); a failed write on any rank (disk full, the
        directory gone) stops every rank with SimulationError("output_failed")."""
        err = ""
        try:
            write()
        except (OSError, RuntimeError) as e:
            err = f"{type(e).__name__}: {e}"
        errors = self.comm.allgather(err)
        failed = [f"rank {r}: {m}" for r, m in enumerate(errors) if m]
        if failed:
            raise SimulationError(
                "output_failed",
                f"writing the {what} failed ({failed[0]}); the files written before stay "
                "complete (snapshots and checkpoints are renamed only when whole)",
            )

    def phase_times(self) -> dict[str, float]:
        """Wall time per phase (s), the maximum over ranks."""
        # the union over ranks, so that a phase one rank never timed cannot misalign the
        # reduction (a mismatch would hang or corrupt it)
        names = sorted(set().union(*self.comm.allgather(list(self.stepper.timers.seconds))))
        vals = np.array([self.stepper.timers.seconds.get(k, 0.0) for k in names])
        self.comm.Allreduce(MPI.IN_PLACE, vals, op=MPI.MAX)
        return dict(zip(names, vals.tolist(), strict=True))

    def destroy(self) -> None:
        """Free PETSc objects (collective)."""
        self.solver.destroy()
        self.grid.destroy()


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(s)
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def run_dir_default(case: Case) -> Path:
    """Default output directory: runs/<case name>."""
    return Path("runs") / case.name
