"""The tank's boundary: walls, open sides, inflow and outflow segments, solid obstacles.

This module is the one owner of the boundary's encoding. Each side of the tank is a row
of faces, one per cell along it. A face either prescribes the normal velocity (a wall: 0;
an inflow segment: the inflow speed) or is open (pressure 0 on the boundary; particles
whose centre crosses it leave the run). A no-slip side's walls also hold the tangential
velocity at 0. Obstacles are rectangles of solid cells whose faces are walls (free-slip).
The kernels see all of it as one `BoundaryArrays` (gimp_par/kernels/boundary.py: a
named tuple numba takes as one argument, with the face kinds OPEN and PRESCRIBED).

A new wall type is a row of WALL_ENCODING here, a name in WALL_TYPES (config/model.py),
and the kernels that act on what it prescribes.

An inflow of speed U through a segment of length L brings in, between `start` and `stop`,
the depth `D(t) = U (clip(t, start, stop) - start)` of fluid. Its particles enter in
layers one spacing `s` apart: layer k (k = 0, 1, ...) is added once `D >= (k + 1) s`, at
the depth `D - (k + 1/2) s` from the side, with the inflow velocity, mass `rho s^2`. So
the volume added is `s L floor(D / s)`, within one layer of `D L`. Layers depend only on
the simulated time, so runs are deterministic and restarts need no extra state. Global
ids continue after the initial particles: layer by layer, segment by segment.

Plain functions on arrays, no MPI: each rank keeps the new particles in its own cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gimp_par.config.model import SIDES, Case, Obstacle, Port
from gimp_par.kernels.boundary import OPEN, PRESCRIBED, BoundaryArrays

# the one encoding of the case's wall types: (kind of the side's faces, no-slip)
WALL_ENCODING = {"free-slip": (PRESCRIBED, 0), "no-slip": (PRESCRIBED, 1), "open": (OPEN, 0)}


def boundary_arrays(nxc: int, nyc: int, walls: tuple[str, str, str, str],
                    obstacles: tuple[Obstacle, ...] = ()) -> BoundaryArrays:
    """The arrays of a tank of nxc x nyc cells whose sides have the wall types `walls`
    (left, right, bottom, top; keys of WALL_ENCODING), with solid `obstacles` and no
    segments."""
    for w in walls:
        if w not in WALL_ENCODING:
            raise ValueError(f"wall type {w!r}: expected one of {sorted(WALL_ENCODING)}")
    sides = np.array([WALL_ENCODING[w][0] for w in walls], np.int64)
    n = max(nxc, nyc)
    return BoundaryArrays(
        kind=np.repeat(sides[:, None], n, axis=1),
        velocity=np.zeros((4, n)),
        noslip=np.array([WALL_ENCODING[w][1] for w in walls], np.int64),
        obstacles=np.array([[o.i0, o.i1, o.j0, o.j1] for o in obstacles],
                           np.int64).reshape(-1, 4),
        sides=sides,
    )

# inward normal of each side, as a sign along its axis (x for left/right, y for bottom/top)
INWARD = (1.0, -1.0, 1.0, -1.0)


def is_closed(bnd: BoundaryArrays, nxc: int, nyc: int) -> bool:
    """No boundary face is open: the pressure is then fixed only up to a constant."""
    kind = bnd.kind
    return bool(np.all(kind[:2, :nyc] == PRESCRIBED) and np.all(kind[2:, :nxc] == PRESCRIBED))


def moving_faces(bnd: BoundaryArrays, nxc: int, nyc: int) -> tuple[np.ndarray, np.ndarray]:
    """(side, k) of the boundary faces that prescribe a nonzero velocity (inflows now)."""
    n = max(nxc, nyc)
    return np.nonzero((bnd.kind[:, :n] == PRESCRIBED) & (bnd.velocity[:, :n] != 0.0))


@dataclass(frozen=True)
class Inflow:
    """One inflow segment, in the units of the run (m, s, m/s)."""

    side: int
    k0: int
    k1: int
    speed: float
    start: float
    stop: float
    n_per_layer: int  # particles per layer: segment length / spacing
    id_offset: int  # ids of this segment within a layer: id_offset .. + n_per_layer

    def depth(self, t: float) -> float:
        """Depth of fluid (m) that has entered by time t."""
        return self.speed * (min(max(t, self.start), self.stop) - self.start)


class Boundary:
    """The tank's boundary (`arrays`, for the kernels) and the inflow layers.

    `walls`: the wall types of the left, right, bottom and top sides (WALL_ENCODING);
    `ports`: the inflow and outflow segments; `obstacles`: the solid rectangles.
    """

    def __init__(self, nxc: int, nyc: int, h: float, walls: tuple[str, str, str, str],
                 ports: tuple[Port, ...], obstacles: tuple[Obstacle, ...], spacing: float,
                 first_inflow_id: int) -> None:
        self.nxc, self.nyc, self.h, self.spacing = nxc, nyc, h, spacing
        # the kernels' view; set_step updates the inflow faces' velocity in it, in place
        self.arrays = boundary_arrays(nxc, nyc, walls, obstacles)
        self.first_inflow_id = first_inflow_id
        per_cell = round(h / spacing)
        inflows = []
        offset = 0
        for port in ports:
            side = SIDES.index(port.side)
            if port.kind == "outflow":
                self.kind[side, port.k0:port.k1] = OPEN
                continue
            self.kind[side, port.k0:port.k1] = PRESCRIBED
            n_layer = (port.k1 - port.k0) * per_cell
            inflows.append(Inflow(side, port.k0, port.k1, port.speed, port.start, port.stop,
                                  n_layer, offset))
            offset += n_layer
        self.inflows = tuple(inflows)
        self.ids_per_layer = offset
        self.n_outflows = sum(p.kind == "outflow" for p in ports)

    @classmethod
    def from_case(cls, case: Case, first_inflow_id: int) -> Boundary:
        """The boundary of a case; inflow ids start at `first_inflow_id`."""
        w = case.tank.walls
        return cls(case.nx_cells, case.ny_cells, case.grid.cell_size,
                   (w.left, w.right, w.bottom, w.top), case.ports, case.obstacles,
                   case.particles.spacing, first_inflow_id)

    @property
    def kind(self) -> np.ndarray:
        """The face kinds [side, k] (OPEN or PRESCRIBED)."""
        return self.arrays.kind

    @property
    def velocity(self) -> np.ndarray:
        """The prescribed face velocities [side, k] (m/s)."""
        return self.arrays.velocity

    @property
    def closed(self) -> bool:
        """No face is open: the pressure is fixed only up to a constant."""
        return is_closed(self.arrays, self.nxc, self.nyc)

    @property
    def max_inflow_speed(self) -> float:
        """The fastest inflow (m/s), 0 without inflows (for the CFL step)."""
        return max((f.speed for f in self.inflows), default=0.0)

    def set_step(self, t: float, dt: float) -> None:
        """Prescribe the inflow faces' velocity for the step [t, t + dt): the mean
        speed over the step, so the volume through the faces is that of the layers."""
        for f in self.inflows:
            mean = (f.depth(t + dt) - f.depth(t)) / dt if dt > 0 else 0.0
            self.velocity[f.side, f.k0:f.k1] = INWARD[f.side] * mean

    def new_layers(self, t0: float, t1: float) -> list[tuple[Inflow, int]]:
        """(segment, layer index) of every layer due in (t0, t1]."""
        s = self.spacing
        due = []
        for f in self.inflows:
            k_from = math.floor(f.depth(t0) / s + 1e-9)
            k_to = math.floor(f.depth(t1) / s + 1e-9)
            due.extend((f, k) for k in range(k_from, k_to))
        return due

    def layer_particles(self, t1: float, layers: list[tuple[Inflow, int]]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Positions x, y (m), velocities u, v (m/s) and global ids of the layers' particles
        at time t1."""
        s, lx, ly = self.spacing, self.nxc * self.h, self.nyc * self.h
        xs, ys, us, vs, ids = [], [], [], [], []
        for f, k in layers:
            depth = f.depth(t1) - (k + 0.5) * s
            along = f.k0 * self.h + (np.arange(f.n_per_layer) + 0.5) * s
            normal = {0: depth, 1: lx - depth, 2: depth, 3: ly - depth}[f.side]
            speed = INWARD[f.side] * f.speed
            if f.side < 2:
                xs.append(np.full(f.n_per_layer, normal))
                ys.append(along)
                us.append(np.full(f.n_per_layer, speed))
                vs.append(np.zeros(f.n_per_layer))
            else:
                xs.append(along)
                ys.append(np.full(f.n_per_layer, normal))
                us.append(np.zeros(f.n_per_layer))
                vs.append(np.full(f.n_per_layer, speed))
            ids.append(self.first_inflow_id + k * self.ids_per_layer + f.id_offset
                       + np.arange(f.n_per_layer))
        if not xs:
            e = np.zeros(0)
            return e, e, e, e, np.zeros(0, np.int64)
        return (np.concatenate(xs), np.concatenate(ys), np.concatenate(us),
                np.concatenate(vs), np.concatenate(ids).astype(np.int64))
