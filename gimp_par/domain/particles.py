"""Particles: a struct-of-arrays store, seeding, migration and ghost particles.

Each particle belongs to the rank owning its cell. After every move, particles that
left the rank's cells go to the neighbour that owns them (point-to-point with the
DMDA neighbours only), keeping their global ids. For the SPH step, copies of the
particles within the SPH radius of a neighbour's cells are sent to it as ghosts.
This module and `grid.py` are the only ones that move particle data between ranks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from mpi4py import MPI

from gimp_par.config.model import Block
from gimp_par.domain.grid import Grid
from gimp_par.kernels.motion import compact, pack_near_box, particle_owners
from gimp_par.kernels.porous import particle_porosity

# cux, cuy, cvx, cvy: the velocity gradient (du/dx, du/dy, dv/dx, dv/dy; 1/s) that the
# affine P2G extends each particle's velocity by (method.affine_p2g; 0 when it is off)
FLOAT_FIELDS = ("x", "y", "u", "v", "p", "mass", "vol", "cux", "cuy", "cvx", "cvy")
INT_FIELDS = ("gid", "mat")
GHOST_FIELDS = ("x", "y", "p", "vol")
_TAG_COUNT, _TAG_FLOAT, _TAG_INT = 11, 12, 13
MAT_FLUID = 0  # the material id of fluid particles (`mat`)


def taylor_green_velocity(b: Block, x: np.ndarray, y: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The block's Taylor-Green field (m/s) at positions (m): zero normal velocity on the
    rectangle's sides, divergence-free."""
    w, hgt = b.x1 - b.x0, b.y1 - b.y0
    ax, ay = math.pi * (x - b.x0) / w, math.pi * (y - b.y0) / hgt
    amp = b.taylor_green
    return amp * np.sin(ax) * np.cos(ay), -amp * (hgt / w) * np.cos(ax) * np.sin(ay)


class Particles:
    """The particles owned by one rank: arrays of capacity >= n, valid in `[:n]`."""

    def __init__(self, capacity: int = 1024) -> None:
        self.n = 0
        self._cap = max(16, capacity)
        self._f = {k: np.zeros(self._cap) for k in FLOAT_FIELDS}
        self._i = {"gid": np.zeros(self._cap, np.int64), "mat": np.zeros(self._cap, np.int8)}

    # field access: views of the valid part
    def __getattr__(self, name: str) -> np.ndarray:
        if name in FLOAT_FIELDS:
            return self.__dict__["_f"][name][: self.__dict__["n"]]
        if name in INT_FIELDS:
            return self.__dict__["_i"][name][: self.__dict__["n"]]
        raise AttributeError(name)

    def reserve(self, capacity: int) -> None:
        """Grow the arrays to hold at least `capacity` particles (amortised doubling)."""
        if capacity <= self._cap:
            return
        new_cap = max(capacity, int(self._cap * 1.5) + 16)
        for store in (self._f, self._i):
            for k, a in store.items():
                b = np.zeros(new_cap, a.dtype)
                b[: self.n] = a[: self.n]
                store[k] = b
        self._cap = new_cap

    def append(self, floats: np.ndarray, ints: np.ndarray) -> None:
        """Append packed particles: floats (k, len(FLOAT_FIELDS)), ints (k, 2)."""
        k = floats.shape[0]
        if k == 0:
            return
        self.reserve(self.n + k)
        for c, name in enumerate(FLOAT_FIELDS):
            self._f[name][self.n : self.n + k] = floats[:, c]
        for c, name in enumerate(INT_FIELDS):
            self._i[name][self.n : self.n + k] = ints[:, c]
        self.n += k

    def pack(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The particles `idx` as contiguous float and int blocks (for messages)."""
        floats = np.empty((idx.size, len(FLOAT_FIELDS)))
        ints = np.empty((idx.size, len(INT_FIELDS)), np.int64)
        for c, name in enumerate(FLOAT_FIELDS):
            floats[:, c] = self._f[name][idx]
        for c, name in enumerate(INT_FIELDS):
            ints[:, c] = self._i[name][idx]
        return floats, ints

    def keep(self, mask: np.ndarray) -> None:
        """Keep only the particles where `mask` is true, in their present order (in
        place, no temporaries)."""
        m = self.n
        for store in (self._f, self._i):
            for a in store.values():
                m = compact(a, mask, self.n)
        self.n = m

    def permute(self, order: np.ndarray) -> None:
        """Reorder the particles (e.g. sorted by cell for memory locality)."""
        for store in (self._f, self._i):
            for a in store.values():
                a[: self.n] = a[: self.n][order]

    def as_dict(self) -> dict[str, np.ndarray]:
        """Copies of every field (for output and tests)."""
        out = {k: getattr(self, k).copy() for k in FLOAT_FIELDS}
        out.update({k: getattr(self, k).copy() for k in INT_FIELDS})
        return out


def seeded_id_count(blocks: Sequence[Block], spacing: float) -> int:
    """The number of global ids seed_blocks reserves: every lattice point of each block's
    box (a wavy block's ids skip the points above its surface), so later ids (inflows)
    start here."""
    total = 0
    for b in blocks:
        k0, k1, m0, m1 = b.lattice_range(spacing)
        total += max(0, k1 - k0) * max(0, m1 - m0)
    return total


def seed_blocks(grid: Grid, blocks: Sequence[Block], spacing: float, density: float,
                material: int = MAT_FLUID, zones: np.ndarray | None = None) -> Particles:
    """Particles on the lattice `((k + 1/2) s, (m + 1/2) s)` inside each block (the case's
    blocks: their lattice range and wavy top, config/model.py), this rank's cells, with
    material id `material`.

    Global ids follow the block order, then rows, then columns, so they do not depend on
    the rank count. Mass = density * n * s^2 and (fluid) volume = n * s^2 per unit
    depth, n the porosity of the particle's lattice square: 1 outside the porous
    `zones` (rows of kernels/porous.py; None = none), so a porous cell receives the
    mass of its pore water, n rho h^2 (docs/method.md, "Porous media").
    """
    s, h = spacing, grid.h
    box = grid.owned_cells
    parts = Particles()
    offset = 0
    for b in blocks:
        k0, k1, m0, m1 = b.lattice_range(s)
        nk, nm = max(0, k1 - k0), max(0, m1 - m0)
        # lattice columns/rows whose centres lie in this rank's cells
        kk = np.arange(k0, k1)
        mm = np.arange(m0, m1)
        xs = (kk + 0.5) * s
        ys = (mm + 0.5) * s
        kin = kk[(np.floor(xs / h) >= box.i0) & (np.floor(xs / h) < box.i1)]
        min_ = mm[(np.floor(ys / h) >= box.j0) & (np.floor(ys / h) < box.j1)]
        if kin.size and min_.size:
            K, M = np.meshgrid(kin, min_)
            K, M = K.ravel(), M.ravel()
            if b.amplitude > 0.0:  # below the wavy top only (ids stay those of the box)
                below = b.inside((K + 0.5) * s, (M + 0.5) * s, s)
                K, M = K[below], M[below]
        if kin.size and min_.size and K.size:
            cnt = K.size
            floats = np.zeros((cnt, len(FLOAT_FIELDS)))
            floats[:, 0] = (K + 0.5) * s
            floats[:, 1] = (M + 0.5) * s
            dx = floats[:, 0] - 0.5 * (b.x0 + b.x1)
            dy = floats[:, 1] - 0.5 * (b.y0 + b.y1)
            a, c, d, e = b.gradient
            floats[:, 2] = b.u - b.omega * dy + a * dx + c * dy
            floats[:, 3] = b.v + b.omega * dx + d * dx + e * dy
            if b.taylor_green != 0.0:
                tu, tv = taylor_green_velocity(b, floats[:, 0], floats[:, 1])
                floats[:, 2] += tu
                floats[:, 3] += tv
            share = np.ones(cnt)
            if zones is not None and zones.shape[0]:
                particle_porosity(floats[:, 0], floats[:, 1], cnt, 0.5 * s, zones, share)
            floats[:, 5] = density * s * s * share
            floats[:, 6] = s * s * share
            ints = np.zeros((cnt, 2), np.int64)
            ints[:, 0] = offset + (M - m0) * nk + (K - k0)
            ints[:, 1] = material
            parts.append(floats, ints)
        offset += nk * nm
    return parts


class Exchanger:
    """Migration and ghost exchange with the DMDA neighbours of one rank."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self.comm: MPI.Comm = grid.comm
        self.rank = self.comm.Get_rank()
        self.neighbours = grid.neighbour_ranks
        self.neighbour_boxes = [grid.rank_cell_box(r) for r in self.neighbours]
        self._nb_index = np.full(self.comm.Get_size(), -1, np.int64)
        for k, r in enumerate(self.neighbours):
            self._nb_index[r] = k
        # the cell ranges of the ranks, and a per-particle owner array reused every step
        self._edges_x = np.asarray(grid.cell_ranges_x, np.int64)
        self._edges_y = np.asarray(grid.cell_ranges_y, np.int64)
        self._owner = np.zeros(0, np.int64)
        # ghost copies: owned first, then ghosts, for the SPH kernel
        self.n_ghost = 0
        # reused buffers: the rows packed for each neighbour, and owned + ghost copies
        self._pack: list[np.ndarray] = []
        self._all = {k: np.zeros(0) for k in GHOST_FIELDS}

    def _exchange(
        self, out_f: list[np.ndarray], out_i: list[np.ndarray] | None
    ) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
        """Send block k of out_f (and out_i) to neighbour k; return what each neighbour sent."""
        comm, nbs = self.comm, self.neighbours
        send_counts = [np.array([a.shape[0]], np.int64) for a in out_f]
        recv_counts = [np.zeros(1, np.int64) for _ in nbs]
        reqs = []
        for k, r in enumerate(nbs):
            reqs.append(comm.Irecv(recv_counts[k], source=r, tag=_TAG_COUNT))
        for k, r in enumerate(nbs):
            reqs.append(comm.Isend(send_counts[k], dest=r, tag=_TAG_COUNT))
        MPI.Request.Waitall(reqs)
        nf = out_f[0].shape[1] if out_f else 0
        in_f = [np.empty((int(c[0]), nf)) for c in recv_counts]
        in_i = None
        reqs = []
        for k, r in enumerate(nbs):
            reqs.append(comm.Irecv(in_f[k], source=r, tag=_TAG_FLOAT))
        if out_i is not None:
            ni = out_i[0].shape[1] if out_i else 0
            in_i = [np.empty((int(c[0]), ni), np.int64) for c in recv_counts]
            for k, r in enumerate(nbs):
                reqs.append(comm.Irecv(in_i[k], source=r, tag=_TAG_INT))
        for k, r in enumerate(nbs):
            reqs.append(comm.Isend(np.ascontiguousarray(out_f[k]), dest=r, tag=_TAG_FLOAT))
            if out_i is not None:
                reqs.append(comm.Isend(np.ascontiguousarray(out_i[k]), dest=r, tag=_TAG_INT))
        MPI.Request.Waitall(reqs)
        return in_f, in_i

    def migrate(self, parts: Particles) -> int:
        """Send particles that left this rank's cells to their new owners.

        Returns the number of particles whose new owner is not a neighbour (they moved
        more than a subdomain in one step); those are dropped here and the caller must
        treat a non-zero global count as a failure.
        """
        g = self.grid
        if self._owner.size < parts.n:
            self._owner = np.zeros(parts.n * 5 // 4 + 16, np.int64)
        owner = self._owner[: parts.n]
        n_leaving = particle_owners(parts.x, parts.y, parts.n, g.h, g.nxc, g.nyc,
                                    self._edges_x, self._edges_y, self.rank, owner)
        if not self.neighbours:
            if n_leaving:
                parts.keep(owner == self.rank)
            return n_leaving
        # the neighbours exchange counts even when nothing leaves (each waits for them)
        lost = 0
        if n_leaving:
            leaving = owner != self.rank
            nb = self._nb_index[owner[leaving]]
            lost = int((nb < 0).sum())
            idx_leaving = np.flatnonzero(leaving)
            out_f, out_i = [], []
            for k in range(len(self.neighbours)):
                f, i = parts.pack(idx_leaving[nb == k])
                out_f.append(f)
                out_i.append(i)
            parts.keep(~leaving)
        else:  # most steps: empty blocks of the right widths
            f, i = parts.pack(np.zeros(0, np.int64))
            out_f, out_i = [f] * len(self.neighbours), [i] * len(self.neighbours)
        in_f, in_i = self._exchange(out_f, out_i)
        assert in_i is not None
        for f, i in zip(in_f, in_i, strict=True):
            parts.append(f, i)
        return lost

    def exchange_ghosts(self, parts: Particles, radius: float) -> dict[str, np.ndarray]:
        """Owned particles followed by the neighbours' particles within `radius` of our cells.

        Returns arrays x, y, p, vol of length n_owned + n_ghost (views of buffers this
        exchanger reuses: valid until its next call); sets `self.n_ghost`.
        """
        h, n = self.grid.h, parts.n
        out_f = []
        if len(self._pack) != len(self.neighbour_boxes) or any(b.shape[0] < n for b in self._pack):
            self._pack = [np.zeros((n * 5 // 4 + 16, len(GHOST_FIELDS)))
                          for _ in self.neighbour_boxes]
        for box, buf in zip(self.neighbour_boxes, self._pack, strict=True):
            k = pack_near_box(parts.x, parts.y, parts.p, parts.vol, n, box.i0 * h,
                              box.i1 * h, box.j0 * h, box.j1 * h, radius, buf)
            out_f.append(buf[:k])
        in_f = self._exchange(out_f, None)[0] if self.neighbours else []
        self.n_ghost = sum(a.shape[0] for a in in_f)
        n_all = n + self.n_ghost
        if self._all["x"].size < n_all:
            self._all = {k: np.zeros(n_all * 5 // 4 + 16) for k in GHOST_FIELDS}
        out = {k: a[:n_all] for k, a in self._all.items()}
        for c, k in enumerate(GHOST_FIELDS):
            out[k][:n] = getattr(parts, k)
            start = n
            for a in in_f:
                out[k][start:start + a.shape[0]] = a[:, c]
                start += a.shape[0]
        return out
