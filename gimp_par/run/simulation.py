"""Build a run from a validated case and drive the time loop with scheduled handlers.

The loop is `while t < end: dt = choose_dt(); step(dt); handlers`. The handlers
(gimp_par/run/handlers.py) each keep their own schedule: simulated time (time series,
snapshots), simulated and wall-clock time (checkpoints), wall-clock time (progress). Every
step ends with one small all-reduce (fastest particle, health counters), so a failure
detected on any rank stops every rank at the same step with the same message.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mpi4py import MPI

from gimp_par.config.model import Case
from gimp_par.config.pressure_solvers import AUTO, solver_kind
from gimp_par.domain import balance
from gimp_par.domain.boundary import Boundary
from gimp_par.domain.grid import Grid
from gimp_par.domain.particles import (
    FLOAT_FIELDS,
    INT_FIELDS,
    Exchanger,
    Particles,
    seed_blocks,
    seeded_id_count,
)
from gimp_par.domain.porous import PorousMedium, zone_array
from gimp_par.errors import SimulationError
from gimp_par.kernels.gimp import sort_key
from gimp_par.kernels.motion import fastest_speed
from gimp_par.kernels.sph import lattice_stability
from gimp_par.method.pressure import (
    PressureOptions,
    SolveStats,
    choose_solver,
    make_pressure_solver,
)
from gimp_par.method.step import (
    Physics,
    Stepper,
    StepResult,
    flip_fraction,
    light_phase_reference,
    sph_stiffness,
    wall_share,
)
from gimp_par.run.handlers import Checkpoints, Progress, Snapshots, TimeSeries, log
from gimp_par.run.health import HEALTH_SLOTS, HealthSlot

# Every ALIGN_STEPS steps the particles are sorted by cell and the pressure solver builds
# its preconditioner from scratch; checkpoints are written only at these steps, so that a
# restart begins exactly where the continuous run stands (no history elsewhere).
ALIGN_STEPS = 50
# Under a CFL step the last END_STEPS steps divide the time left evenly (choose_dt).
END_STEPS = 10
# lattice_stability below this (relative eigenvalue; 0 is neutral) counts as unstable
LATTICE_UNSTABLE = -1e-9
# The SPH term's step limit is SPH_SAFETY x 2 / omega (2 / omega: the explicit update's
# linear stability limit on the stiffest lattice mode; docs/method.md section 7)
SPH_SAFETY = 0.5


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
        sph_radius = case.method.sph_radius * s
        fit_radius = case.method.pressure_fit_radius * h
        blocks = case.fluid.blocks
        # inflow ids continue after every id the seeding reserves (wavy blocks skip some)
        self.boundary = Boundary.from_case(case, seeded_id_count(blocks, s))
        self.grid = self._make_grid(None)
        self._petsc_procs = self.grid.proc_sizes  # PETSc's process grid for this tank
        # the porous zones' rows (kernels/porous.py), None without any
        self.porous_zones = zone_array(case.porous) if case.porous else None
        self.parts: Particles = seed_blocks(self.grid, blocks, s, case.fluid.density,
                                            zones=self.porous_zones)
        # pressure.solver = "auto": the run's case names the solver it picked (the same on
        # every rank, and again on a restart: it sees the seeded particles)
        self.solver_choice = ""
        if case.pressure.solver == AUTO:
            name, why = choose_solver(case, self.grid, self.parts.x, self.parts.y)
            case = dataclasses.replace(
                case, pressure=dataclasses.replace(case.pressure, solver=name))
            self.case = case
            self.solver_choice = f'pressure.solver = "{AUTO}" picked "{name}": {why}'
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
            sph_velocity_base=case.method.sph_velocity_base,
            sph_reach=case.sph_reach,
            scheme=case.method.scheme,
            affine_p2g=case.method.affine_p2g,
        )
        # omega^2 = sph_stiffness * P of the SPH term's fastest lattice mode (1/s^2 per
        # Pa): the explicit stability limit of the step (docs/method.md section 7)
        self._sph_stiffness = (
            sph_stiffness(case.method.sph_radius, s, rho0, case.method.beta)
            if self.physics.has_sph else 0.0)
        self._make_solvers()
        self.loop = LoopState()
        # the handlers, each on its own schedule (gimp_par/run/handlers.py); the command
        # line gives the checkpoints their writer and the signal it saw
        out = case.output
        self.timeseries = TimeSeries(out.timeseries_interval, case.time.end)
        self.snapshots = Snapshots(out.interval, case.time.end, out.particles, out.grid)
        self.checkpoints = Checkpoints(out.checkpoint_interval, out.checkpoint_wall_interval,
                                       case.time.end, ALIGN_STEPS)
        self.progress = Progress(out.progress_interval, case.time.end)
        # a fault to inject for the tests ((rank, step): raise on that rank before that step)
        self.inject_fault: tuple[int, int] | None = None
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

    def connect(self, output: object | None,
                checkpoint_writer: Callable[[Simulation], str] | None = None,
                fault: tuple[int, int] | None = None) -> None:
        """Attach the run's output (run/output.RunOutput: time series, snapshots), the
        function that writes a checkpoint (collective, returns its path) and, for the
        tests, a fault to inject ((rank, step): raise on that rank before that step)."""
        self.output = output
        self.checkpoints.writer = checkpoint_writer
        self.inject_fault = fault

    # -- the rank layout (gimp_par/domain/balance.py) ------------------------------------------
    def _make_grid(self, ownership: tuple[list[int], list[int]] | None) -> Grid:
        case = self.case
        return Grid(self.comm, case.nx_cells, case.ny_cells, case.grid.cell_size,
                    self.boundary.arrays, case.ghost_width, ownership)

    def _make_solvers(self) -> None:
        """The exchanger, pressure solver and stepper of `self.grid` (collective)."""
        self.exchanger = Exchanger(self.grid)
        band = self.case.method.pressure_band
        # the light phase's hydrostatic pressure (an open tank): the value of the open
        # boundary faces and of the band's held cells (kernels/poisson.py)
        light = None
        ref = light_phase_reference(self.grid, self.physics.gravity)
        if ref is not None:
            eps_rho = self.physics.air_density_ratio * self.physics.rho0
            light = (eps_rho, ref, *self.physics.gravity)
        case = self.case
        self.solver = make_pressure_solver(
            self.grid, case.fluid.density,
            even_split=case.parallel.load_balance == "particles", band=band, light=light,
            solver=case.pressure.solver,
            options=PressureOptions(case.pressure.petsc_options, case.pressure.solver))
        self.stepper = Stepper(self.grid, self.parts, self.exchanger, self.solver, self.physics)
        self.porous = (PorousMedium(self.grid, case.porous, case.particles.spacing)
                       if case.porous else None)
        self.solver.porous = self.stepper.porous = self.porous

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
        zones = c.porous
        closures = ", ".join(sorted({z.closure for z in zones}))
        (on if zones else off).append(
            f"porous media ({len(zones)} zone{'s' * (len(zones) != 1)}: {closures})"
            if zones else "porous media")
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
        if tc.dt is None and math.isfinite(dt) and remaining < END_STEPS * dt:
            # the last steps share what is left evenly, so that the step shrinks by at
            # most 1 / END_STEPS towards the end instead of ending on a sliver: the
            # projection's pressure carries a part set by the step's ratio to the
            # previous one (a sliver step read 2.5 times the wall pressure of the step
            # before it in the Lobovsky case; docs/validation.md)
            dt = remaining / math.ceil(remaining / dt * (1 - 1e-9))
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
            if self.physics.has_sph and self.porous is not None:
                # omega^2 scales as P / s_a^2, s_a^2 = V_a / n_a the particle's share of
                # the space (docs/method.md, "Porous media"): the pressure seen at the
                # reference spacing s
                share = p.vol[:p.n] / self.porous.particle_porosity(
                    p.x[:p.n], p.y[:p.n], self.stepper.half_width)
                s = self.physics.spacing
                pmax = float(np.max(p.p[:p.n] * (s * s / share)))
            local[slot.MAX_PRESSURE] = pmax if math.isfinite(pmax) and pmax > 0.0 else 0.0
        local[slot.ESCAPED] = lost
        local[slot.GHOST_WIDTH] = bad
        ck = self.checkpoints
        local[slot.STOP_SIGNAL] = ck.signal_seen  # a signal seen on any rank stops every rank
        if self.comm.rank == 0:  # rank 0's clock decides a wall-clock checkpoint
            local[slot.WALL_CHECKPOINT] = 1.0 if ck.wall_clock_due() else 0.0
        glob = np.empty(HEALTH_SLOTS)
        self.comm.Allreduce(local, glob, op=MPI.MAX)
        self.loop.max_speed = glob[slot.MAX_SPEED]
        self.loop.max_pressure = glob[slot.MAX_PRESSURE]
        ck.note_health(int(glob[slot.STOP_SIGNAL]), bool(glob[slot.WALL_CHECKPOINT] > 0))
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

    # -- the loop ---------------------------------------------------------------------
    def run(self, max_steps: int | None = None, progress: bool = True,
            restarted: bool = False) -> LoopState:
        """Advance to time.end (or max_steps); returns the final loop state. Collective.

        After each step the handlers run in this order: time series, snapshots,
        checkpoints, progress. `restarted`: the loop state came from a checkpoint, so the
        t = 0 record is not repeated. Raises RunStopped after writing a checkpoint when a
        signal arrived.
        """
        lp, end = self.loop, self.case.time.end
        t_start = time.perf_counter()
        self.progress.start(self, t_start, progress)
        self.checkpoints.start(self, t_start, restarted)
        if not restarted:
            # t = 0: the initial state (P2G only, no pressure yet)
            self.stepper.transfer_to_grid()
            self.record(time.perf_counter() - t_start)
        while lp.t < end * (1 - 1e-12):
            if max_steps is not None and lp.step >= max_steps:
                break
            res = self.advance()
            wall = time.perf_counter() - t_start
            self.record(wall)
            self.checkpoints(self, wall)
            self.progress(self, res)
        return lp

    def record(self, wall_elapsed: float) -> None:
        """The simulated-time handlers that are due: a time-series row, then a snapshot
        (collective)."""
        self.timeseries(self, wall_elapsed)
        self.snapshots(self, wall_elapsed)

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
        res = self.take_step(dt, want_min_distance=self.timeseries.due(self, lp.t + dt))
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
        t_c = self.crossing_time()
        res = self.stepper.step(dt, want_min_distance=want_min_distance,
                                flip_fraction=flip_fraction(ph.scheme, ph.alpha, kick, t_c),
                                kick=kick, wall_share=wall_share(ph.scheme, kick, t_c))
        lp.last_dt = dt
        return res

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


def run_dir_default(case: Case) -> Path:
    """Default output directory: runs/<case name>."""
    return Path("runs") / case.name
