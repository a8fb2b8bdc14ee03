"""One time step of the uGIMP incompressible solver, in the order of METHOD.md.

1. P2G (S*): mass and momentum onto the staggered faces and cell centres (with
   `affine_p2g`, each particle's velocity extended by its gradient C_p to the grid
   point), reverse scatter-add of ghost contributions, ghost fill.
2. Face velocities v^n (the light phase keeps its velocity: air memory) and the
   intermediate velocity v* = v^n + dt g (+ dt nu lap v^n when viscosity is modelled).
3. The variational pressure solve and the projection v^{n+1} = v* - dt/rho G p.
4. G2P (bilinear uGIMP S, renormalised over faces with mass or a prescribed velocity):
   v_MPM = alpha v_FLIP + (1 - alpha) v_PIC; with `affine_p2g`, C_p = the weighted
   least-squares gradient of v^{n+1} over the points G2P reads.
5. SPH pressure gradient (when beta < 1): least-squares particle pressure, ghost
   particles, <grad p>_a = sum_b (p_a + p_b) grad W_ab V_b, v_SPH = v^n + dt (g - <grad p>/rho).
6. v = beta_a v_MPM + (1 - beta_a) v_SPH, with beta_a raised to 1 near walls.
7. x += dt v, kept inside the tank (walls) or removed (open sides); migration.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from gimp_par.domain.grid import Grid
from gimp_par.domain.particles import Exchanger, Particles
from gimp_par.domain.porous import PorousMedium
from gimp_par.kernels import gimp, poisson, sph
from gimp_par.kernels.boundary import OPEN
from gimp_par.kernels.gimp import N_P2G_FIELDS, N_STATE_FIELDS
from gimp_par.kernels.motion import advance_particles, blend_velocities, keep_out_of_obstacles
from gimp_par.method.pressure import PressureSolver, SolveStats


@dataclass(frozen=True)
class Physics:
    """What the step needs to know about the scene, in SI units."""

    rho0: float
    gravity: tuple[float, float]
    nu: float  # kinematic viscosity (m^2/s), 0 = not modelled
    spacing: float
    alpha: float
    beta: float
    sph_radius: float  # m
    fit_radius: float  # m: the least-squares particle pressure's radius
    air_density_ratio: float
    wall_beta_width: float  # m
    sph_velocity_base: str = "grid"  # "grid" or "particle" (docs/method.md section 6)
    # m: the largest SPH radius of a particle; above sph_radius only with porous zones,
    # where each particle's radius scales with its share of the space (Stepper.step)
    sph_reach: float = 0.0
    scheme: str = "rate"  # "rate" or "paper": how alpha acts in time (flip_fraction)
    # P2G of u_p + C_p (x_I - x_p), C_p the grid's velocity gradient at the particle
    # (kernels.gimp.p2g_affine; docs/method.md section 1)
    affine_p2g: bool = False

    @property
    def has_sph(self) -> bool:
        """The SPH pressure-gradient correction is computed only when beta < 1."""
        return self.beta < 1.0

    @property
    def has_viscosity(self) -> bool:
        return self.nu > 0.0


@dataclass
class Timers:
    """Accumulated wall time per phase (s)."""

    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def add(self, phase: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.seconds[phase] += t1 - t0
        return t1


@dataclass
class StepResult:
    """Per-rank facts about one step (reduced over ranks by the caller)."""

    solve: SolveStats
    min_distance: float
    out_of_array: int
    lost: int
    removed: int


class Stepper:
    """Advances the particles of one rank by one step (collective over the grid's ranks)."""

    def __init__(
        self,
        grid: Grid,
        parts: Particles,
        exchanger: Exchanger,
        solver: PressureSolver,
        physics: Physics,
    ) -> None:
        self.grid, self.parts, self.exchanger, self.solver = grid, parts, exchanger, solver
        self.phys = physics
        self.timers = Timers()
        self.half_width = 0.5 * physics.spacing
        # obstacle rectangles in m (x0, x1, y0, y1), once: the grid's are in cells
        self.obstacle_rects = grid.boundary.obstacles.astype(np.float64) * grid.h
        self._work: dict[str, np.ndarray] = {}
        g = grid
        # SPH cell list covering the ghosted region plus the radius, bins of side r (at
        # K x K particles per cell r < h: bins of h would scan 2-4x the candidates)
        r = max(physics.sph_radius, physics.sph_reach)
        self.bin = r  # the search covers the 3 x 3 bins around a particle: side >= r
        gx0, gx1 = g.ghost_nodes.i0 * g.h - r, g.ghost_nodes.i1 * g.h + r
        gy0, gy1 = g.ghost_nodes.j0 * g.h - r, g.ghost_nodes.j1 * g.h + r
        self.bin_origin = (gx0, gy0)
        self.nbins = (math.ceil((gx1 - gx0) / self.bin), math.ceil((gy1 - gy0) / self.bin))
        self.cell_start = np.zeros(self.nbins[0] * self.nbins[1] + 1, np.int64)
        self.air_mass = physics.air_density_ratio * physics.rho0 * g.h * g.h
        # on the reference lattice: a particle's radius is sph_radius of its own spacings
        self.grad_factor = sph.lattice_gradient_factor(physics.spacing, physics.sph_radius)
        self.clip_negative = True
        self.light_ref = light_phase_reference(g, physics.gravity)
        # the rigid porous medium (gimp_par/domain/porous.py), None without porous zones
        self.porous: PorousMedium | None = None
        # state of the previous step starts at rest
        g.local_view(g.state_local, N_STATE_FIELDS)[...] = 0.0

    def work(self, name: str, n: int, dtype: type = np.float64) -> np.ndarray:
        """A reusable per-particle scratch array of length n (grows, never shrinks)."""
        a = self._work.get(name)
        if a is None or a.size < n:
            a = np.zeros(max(n, 16) * 5 // 4, dtype)
            self._work[name] = a
        return a[:n]

    def transfer_to_grid(self) -> tuple[np.ndarray, int]:
        """P2G into the ghosted local array, reverse scatter-add, ghost fill."""
        g, p = self.grid, self.parts
        acc = g.local_view(g.p2g_local, N_P2G_FIELDS)
        acc[...] = 0.0
        gi0, gj0 = g.origin
        if self.phys.affine_p2g:
            bad = gimp.p2g_affine(
                p.x, p.y, p.u, p.v, p.mass, p.cux, p.cuy, p.cvx, p.cvy, p.n, g.h,
                self.half_width, gi0, gj0, g.nxc, g.nyc, acc)
        else:
            bad = gimp.p2g(
                p.x, p.y, p.u, p.v, p.mass, p.n, g.h, self.half_width, gi0, gj0, g.nxc,
                g.nyc, acc)
        g.reverse_scatter_add()
        if self.porous is not None:
            self.water_space()
        return g.local_view(g.p2g_local, N_P2G_FIELDS), int(bad)

    def water_space(self) -> None:
        """The space the water's particles fill on each face, as clear water's mass:
        `sum_p S*_fp m_p / n_p` (kg per unit depth, n_p the porosity of the particle's
        domain), into `porous.space` (fields F_MU, F_MV; reverse scatter-added like the
        P2G). The faces' pore density is that over h^2 (kernels/porous.porous_faces)."""
        assert self.porous is not None
        g, p = self.grid, self.parts
        space = self.porous.space
        space[...] = 0.0
        n = p.n
        mass = self.work("space_mass", n)
        np.divide(p.mass[:n], self.porous.particle_porosity(p.x[:n], p.y[:n],
                                                           self.half_width), out=mass)
        still = self.work("zeros", n)
        still[:] = 0.0
        gi0, gj0 = g.origin
        gimp.p2g(p.x, p.y, still, still, mass, n, g.h, self.half_width, gi0, gj0, g.nxc,
                 g.nyc, space)
        g.reverse_scatter_add(space)

    def free_velocities(self, kick: float) -> np.ndarray:
        """The faces' velocity before the pressure push (m/s; kick in s) into a reusable
        (gny, gnx, 2) array: v*, and v^n + kick g on the faces that prescribe theirs
        (kernels.poisson.free_face_velocities)."""
        g, faces = self.grid, self.solver.faces
        out = self._work.get("free_faces")
        if out is None or out.shape[:2] != faces.shape[:2]:
            out = np.zeros(faces.shape[:2] + (2,))
            self._work["free_faces"] = out
        gi0, gj0 = g.origin
        poisson.free_face_velocities(faces, gi0, gj0, g.nxc, g.nyc, kick,
                                     self.phys.gravity[0], self.phys.gravity[1],
                                     g.boundary, out)
        return out

    def grid_to_particles(
        self, fields: np.ndarray, alpha: float, out_u: np.ndarray, out_v: np.ndarray
    ) -> int:
        """G2P of a ghosted state-layout array onto this rank's particles (eq. 4)."""
        g, p = self.grid, self.parts
        gi0, gj0 = g.origin
        return gimp.g2p(
            p.x, p.y, p.u, p.v, p.n, g.h, self.half_width, gi0, gj0, g.nxc, g.nyc, fields,
            alpha, out_u, out_v,
        )

    def move_velocity(self, state: np.ndarray, dt: float, u0: np.ndarray, v0: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, int]:
        """The velocity (m/s) that moves the particles over dt (s): their own velocity
        plus the midpoint correction of the grid's, `v_g(x + dt/2 v_g(x)) - v_g(x)`
        (v_g: the PIC interpolation of the projected v^{n+1}; u0, v0: v_g(x), from the
        step's G2P pass). For a divergence-free v_g the move then keeps the particles'
        area to O(dt^4) per step, against O(dt^2) for x += dt v (docs/method.md section
        6). Also returns the count of reads beyond the ghosts (0 = fine)."""
        p, g = self.parts, self.grid
        n = p.n
        u1, v1 = self.work("pic_u1", n), self.work("pic_v1", n)
        xm, ym = self.work("mid_x", n), self.work("mid_y", n)
        gi0, gj0 = g.origin
        np.multiply(u0, 0.5 * dt, out=xm)
        xm += p.x[:n]
        np.multiply(v0, 0.5 * dt, out=ym)
        ym += p.y[:n]
        bad = gimp.g2p(xm, ym, u0, v0, n, g.h, self.half_width, gi0, gj0, g.nxc, g.nyc,
                       state, 0.0, u1, v1)
        mu, mv = self.work("move_u", n), self.work("move_v", n)
        np.subtract(u1, u0, out=mu)
        mu += p.u[:n]
        np.subtract(v1, v0, out=mv)
        mv += p.v[:n]
        return mu, mv, int(bad)

    def inverse_denominators(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`1 / D` of the implicit drag and added mass for this rank's particles, per
        velocity component: the PIC interpolation (G2P's weights and flags) of the faces'
        `1 / D_f` (kernels/porous.porous_faces; 1 in clear fluid). The SPH impulse of
        eq. 8 is scaled by it, so that it cancels the grid's `S(dt G p / (rho D))` in
        still water on either side of a zone edge (docs/method.md, "Porous media")."""
        assert self.porous is not None
        g, p = self.grid, self.parts
        n = p.n
        work = self._work.get("inv_d_state")
        if work is None or work.shape != state.shape:
            work = np.zeros_like(state)
            self._work["inv_d_state"] = work
        inv_d = self.porous.inv_d
        work[..., gimp.S_UNEW] = inv_d[..., 0]
        work[..., gimp.S_UOLD] = inv_d[..., 0]
        work[..., gimp.S_UW] = state[..., gimp.S_UW]
        work[..., gimp.S_VNEW] = inv_d[..., 1]
        work[..., gimp.S_VOLD] = inv_d[..., 1]
        work[..., gimp.S_VW] = state[..., gimp.S_VW]
        iu, iv = self.work("inv_d_u", n), self.work("inv_d_v", n)
        ones = self.work("ones", n)
        ones[:] = 1.0
        gi0, gj0 = g.origin
        gimp.g2p(p.x, p.y, ones, ones, n, g.h, self.half_width, gi0, gj0, g.nxc, g.nyc,
                 work, 0.0, iu, iv)
        return iu, iv

    def _gauge_closed(self, state: np.ndarray) -> None:
        """Pressure gauge of a closed tank (the solve fixes no level; docs/method.md):
        the light phase's hydrostatic pressure is set to 0 on average, as the open side
        does in an open tank; a tank without light phase gauges its smallest particle
        pressure to 0. Collective."""
        p, ph, comm = self.parts, self.phys, self.grid.comm
        eps_rho = ph.air_density_ratio * ph.rho0
        total, count = light_phase_level(state, self.grid, eps_rho, ph.gravity)
        glob = comm.allreduce(np.array([total, float(count)]))
        if glob[1] > 0:
            gx_, gy_ = ph.gravity
            p.p[:] -= glob[0] / glob[1] + eps_rho * (gx_ * p.x + gy_ * p.y)
        else:
            local_min = float(p.p.min()) if p.n else math.inf
            p.p[:] -= comm.allreduce(local_min, op=MPI.MIN)

    def step(self, dt: float, want_min_distance: bool = True,
             flip_fraction: float | None = None, kick: float | None = None,
             wall_share: float = 1.0) -> StepResult:
        """Move the particles by dt (s). Collective. The smallest particle distance (a
        diagnostic of the time series) costs a scalar pass over the neighbours: only if
        wanted. `flip_fraction`: the FLIP fraction of eq. 4 for this step
        (flip_fraction()); None = physics.alpha, the paper's per-step value. `kick` (s):
        the time over which the forces change the velocities (the grid step, eq. 8);
        None = dt. The leapfrog of scheme "rate" gives (dt_prev + dt) / 2, half a step
        at the start (docs/method.md section 7). `wall_share`: the share of the
        particles' wall-relative velocity this step's FLIP increment removes at a wall
        face (wall_share(); 1 = the paper's per-step rule)."""
        g, p, ph, T = self.grid, self.parts, self.phys, self.timers
        alpha = ph.alpha if flip_fraction is None else flip_fraction
        dt_move = dt
        dt = dt if kick is None else kick
        t0 = time.perf_counter()
        acc, bad = self.transfer_to_grid()
        t0 = T.add("p2g", t0)

        prev = g.local_view(g.state_local, N_STATE_FIELDS)
        self.solver.update_band(acc)
        self.solver.compute_faces(
            acc,
            prev,
            dt,
            ph.gravity,
            self.air_mass,
            ph.nu if ph.has_viscosity else 0.0,
            wall_share,
        )
        self.solver.assemble(dt)
        t0 = T.add("assembly", t0)
        stats = self.solver.solve()
        t0 = T.add("solve", t0)
        self.solver.project(acc, dt)
        g.fill_state_ghosts()
        state = g.local_view(g.state_local, N_STATE_FIELDS)
        t0 = T.add("projection", t0)

        n = p.n
        gi0, gj0 = g.origin
        u_mpm, v_mpm = self.work("u_mpm", n), self.work("v_mpm", n)
        grid_base = ph.has_sph and ph.sph_velocity_base == "grid"
        midpoint = ph.scheme != "paper"
        du, dv = self.work("du", n), self.work("dv", n)
        if grid_base or midpoint:
            # method.sph_velocity_base = "grid": v_SPH starts from the grid's velocity
            # before its pressure push, v_MPM + S(v* - v^{n+1}) (PIC weights; gravity is
            # in v*), interpolated in the same pass as v_MPM; so is v_PIC, where the
            # move's midpoint correction starts ("rate")
            pic_u, pic_v = self.work("pic_u0", n), self.work("pic_v0", n)
            fu, fv = ((poisson.FA_USTAR, poisson.FA_VSTAR) if grid_base else (-1, -1))
            before_push = self.solver.faces
            if grid_base and ph.scheme != "paper":
                # at a wall face the velocity before the push is its own v^n + dt g, not
                # the prescribed value: eq. 8 then blends the wall's push with the SPH
                # term's mirror force as it blends the pressure's (docs/method.md sec. 6)
                before_push = self.free_velocities(dt)
                fu, fv = 0, 1
            # with the affine P2G, the next P2G's C_p in the same pass: the gradient of the
            # projected field at the particle
            bad += gimp.g2p_with_pic(
                p.x, p.y, p.u, p.v, n, g.h, self.half_width, gi0, gj0, g.nxc, g.nyc, state,
                alpha, u_mpm, v_mpm, before_push, fu, fv, du, dv, pic_u, pic_v,
                p.cux, p.cuy, p.cvx, p.cvy, ph.affine_p2g)
        else:
            bad += self.grid_to_particles(state, alpha, u_mpm, v_mpm)
            if ph.affine_p2g:
                gimp.affine_gradients(p.x, p.y, n, g.h, self.half_width, gi0, gj0, g.nxc,
                                      g.nyc, state, p.cux, p.cuy, p.cvx, p.cvy)
        t0 = T.add("g2p", t0)

        min_dist = math.inf
        gxa, gya = self.work("gx", n), self.work("gy", n)
        if ph.has_sph:
            bad += sph.ls_pressure(
                p.x, p.y, n, g.h, ph.fit_radius, gi0, gj0, g.nxc, g.nyc, state, p.p
            )
            if self.light_ref is not None:
                # gauge: 0 at the free surface (docs/method.md section 6)
                eps_rho = ph.air_density_ratio * ph.rho0
                gx_, gy_ = ph.gravity
                p.p[:] -= eps_rho * (self.light_ref + gx_ * p.x + gy_ * p.y)
            else:
                self._gauge_closed(state)
            t0 = T.add("sph", t0)
            allp = self.exchanger.exchange_ghosts(p, self.bin)
            t0 = T.add("ghosts", t0)
            n_all = allp["x"].size
            if self.porous is not None:
                # eq. 7's V_b is the particle's share of the whole space, its fluid
                # volume over the porosity there (docs/method.md, "Porous media")
                allp["vol"] /= self.porous.particle_porosity(allp["x"], allp["y"],
                                                             self.half_width)
            if self.clip_negative:
                # eq. 7 repels only with positive pressure; negative pressure would attract
                # particles (tensile instability), so it enters the SPH term as 0
                np.maximum(allp["p"], 0.0, out=allp["p"])
            order = self.work("order", n_all, np.int64)
            sph.build_cell_list(
                allp["x"],
                allp["y"],
                n_all,
                self.bin,
                self.bin_origin[0],
                self.bin_origin[1],
                self.nbins[0],
                self.nbins[1],
                self.cell_start,
                order,
            )
            xs, ys = self.work("xs", n_all), self.work("ys", n_all)
            ps, vs = self.work("ps", n_all), self.work("vs", n_all)
            sph.gather_by_bin(order, n_all, allp["x"], allp["y"], allp["p"], allp["vol"],
                              xs, ys, ps, vs)
            rs = self.work("rs", 0)  # empty: one radius for every particle
            if self.porous is not None:
                # each radius spans as many of the particle's own spacings sqrt(V_b) as
                # in clear water (docs/method.md, "The SPH radius in a zone")
                rs = self.work("rs", n_all)
                np.sqrt(vs, out=rs)
                rs *= ph.sph_radius / ph.spacing
                np.minimum(rs, self.bin, out=rs)
            lx, ly = g.length
            min_dist = sph.sph_pressure_gradient(
                xs,
                ys,
                ps,
                vs,
                rs,
                order,
                n,
                n_all,
                self.bin,
                self.bin,
                self.bin_origin[0],
                self.bin_origin[1],
                self.nbins[0],
                self.nbins[1],
                self.cell_start,
                g.boundary,
                lx,
                ly,
                g.h,
                ph.rho0,
                ph.gravity[0],
                ph.gravity[1],
                want_min_distance,
                self.work("acc_x", n_all),
                self.work("acc_y", n_all),
                gxa,
                gya,
            )
            gxa *= self.grad_factor
            gya *= self.grad_factor
            if self.porous is not None:
                # the SPH impulse meets the drag and added mass as the grid's does:
                # divided by D (kernels/porous.py)
                iu, iv = self.inverse_denominators(state)
                gxa *= iu
                gya *= iv
            t0 = T.add("sph", t0)
        else:
            gxa[:] = 0.0
            gya[:] = 0.0

        lx, ly = g.length
        gx_eff, gy_eff = ph.gravity
        if grid_base:
            np.add(u_mpm, du, out=p.u)
            np.add(v_mpm, dv, out=p.v)
            gx_eff = gy_eff = 0.0
        blend_velocities(
            p.u,
            p.v,
            p.mass,
            p.vol,
            p.x,
            p.y,
            u_mpm,
            v_mpm,
            gxa,
            gya,
            n,
            dt,
            gx_eff,
            gy_eff,
            ph.beta if ph.has_sph else 1.0,
            self.half_width,
            ph.wall_beta_width,
            g.boundary,
            lx,
            ly,
            g.h,
        )
        keep = self.work("keep", n, np.bool_)
        mu, mv = p.u, p.v
        if midpoint:
            mu, mv, far = self.move_velocity(state, dt_move, pic_u, pic_v)
            bad += far
        removed = advance_particles(
            p.x, p.y, p.u, p.v, mu, mv, n, dt_move, self.half_width, g.boundary, lx, ly, g.h,
            keep
        )
        if g.boundary.obstacles.shape[0]:
            keep_out_of_obstacles(p.x, p.y, p.u, p.v, n, self.half_width, self.obstacle_rects)
        if removed:
            p.keep(keep.copy())
        t0 = T.add("update", t0)
        lost = self.exchanger.migrate(p)
        T.add("migration", t0)
        return StepResult(stats, min_dist, bad, lost, removed)


def flip_fraction(scheme: str, alpha: float, dt: float, crossing_time: float) -> float:
    """The FLIP fraction of eq. 4 for one step of dt (s) (docs/method.md section 5).

    "paper": alpha, once per step whatever dt. "rate": alpha^(dt / crossing_time), so
    the PIC share relaxes the particle velocity towards the grid's at the rate
    -ln(alpha) / crossing_time per second, whatever the number of steps;
    `crossing_time` (s) is the step at CFL 1, h / (U + sqrt(|g| h)); inf (nothing moves,
    no gravity) gives pure FLIP for that step.
    """
    if scheme == "paper" or alpha >= 1.0:
        return alpha
    if alpha <= 0.0:
        return 0.0
    if not math.isfinite(crossing_time):
        return 1.0
    return alpha ** (dt / crossing_time)


def wall_share(scheme: str, dt: float, crossing_time: float) -> float:
    """The share of the particles' wall-relative velocity that one step of dt (s) removes
    at a wall face (docs/method.md section 2). "paper": 1, all of it at every step, so
    more steps remove more. "rate": min(1, dt / crossing_time), the same removal per
    second at any dt (`crossing_time` (s): the step at CFL 1, as in flip_fraction).
    """
    if scheme == "paper":
        return 1.0
    if not math.isfinite(crossing_time):
        return 0.0  # nothing moves and no gravity: as flip_fraction's pure FLIP
    return min(1.0, dt / crossing_time) if crossing_time > 0.0 else 1.0


def sph_stiffness(radius: float, spacing: float, rho0: float, beta: float) -> float:
    """omega^2 / P (1/(s^2 Pa)) of the fastest lattice mode of the SPH term.

    Under a locally uniform pressure P, eq. 7 (with its lattice factor kappa, weighted by
    1 - beta in eq. 8) moves a displaced particle lattice as
    u'' = -(1 - beta) kappa (2 P V / rho0) D(k) u (docs/method.md section 6), so its fastest
    mode has omega^2 = 2 (1 - beta) kappa P lambda_max / (rho0 s^2), lambda_max the largest
    eigenvalue of D over the Brillouin zone (unit spacing). `radius` in spacings,
    `spacing` s in m, rho0 in kg/m^3.
    """
    ks = np.linspace(0.0, math.pi, 17)
    lam = max(float(np.linalg.eigvalsh(sph.lattice_dynamical_matrix(kx, ky, radius))[1])
              for kx in ks for ky in ks)
    kappa = sph.lattice_gradient_factor(1.0, radius)
    return 2.0 * (1.0 - beta) * kappa * lam / (rho0 * spacing * spacing)


def light_phase_level(state: np.ndarray, grid: Grid, eps_rho: float,
                      gravity: tuple[float, float]) -> tuple[float, int]:
    """Sum over this rank's owned cells without particle mass (the light phase) of
    `p_c - eps_rho g.x_c` (Pa), and their count: the light phase's hydrostatic level."""
    oc, (gi0, gj0), h = grid.owned_cells, grid.origin, grid.h
    jl = slice(oc.j0 - gj0, oc.j1 - gj0)
    il = slice(oc.i0 - gi0, oc.i1 - gi0)
    empty = ~(state[jl, il, gimp.S_MC] > 0.0)
    if not empty.any():
        return 0.0, 0
    xc = (np.arange(oc.i0, oc.i1) + 0.5) * h
    yc = (np.arange(oc.j0, oc.j1) + 0.5) * h
    pot = gravity[0] * xc[None, :] + gravity[1] * yc[:, None]
    level = state[jl, il, gimp.S_P] - eps_rho * pot
    return float(level[empty].sum()), int(empty.sum())


def light_phase_reference(grid: Grid, gravity: tuple[float, float]) -> float | None:
    """Potential -g.x (m^2/s^2) of the highest point of the open boundary faces (open
    sides and outflow segments); None if the tank is closed.

    The light phase's hydrostatic pressure at x is eps rho0 (ref + g.x), zero there.
    """
    lx, ly = grid.length
    h = grid.h
    pot = []
    for side in range(4):
        n = grid.nyc if side < 2 else grid.nxc
        for k in np.flatnonzero(grid.boundary.kind[side, :n] == OPEN):
            for e in (k * h, (k + 1) * h):
                cx, cy = {0: (0.0, e), 1: (lx, e), 2: (e, 0.0), 3: (e, ly)}[side]
                pot.append(-(gravity[0] * cx + gravity[1] * cy))
    return max(pot) if pot else None
