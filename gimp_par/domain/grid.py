"""The domain-decomposed staggered (MAC) grid on two PETSc DMDAs.

`cda` holds one unknown per cell (the pressure); `nda` holds the staggered node fields
of design.md (u face, v face and cell centre under one index) with ghosts wide enough
for the GIMP supports and the SPH pressure fit. Both DMDAs share the process grid, so a
rank owns cell `(i, j)` exactly when it owns node `(i, j)`. This module owns the grid's
communication: the reverse scatter-add after P2G and the ghost fills.

The node fields live only in the ghosted local arrays (`p2g_local`, `state_local`): the
reverse scatter-add and the ghost fill exchange the strips each rank shares with its
(at most 8) neighbours, planned once from the DMDA's boxes, and never pass over the
owned part. Through PETSc's global vectors (DMLocalToGlobal, DMGlobalToLocal) they cost
three passes over the whole local array each: 0.6-0.7 ms of a 5 ms step of the paper's
dam break on 2 ranks (docs/performance.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from gimp_par.kernels.boundary import BoundaryArrays
from gimp_par.kernels.gimp import N_P2G_FIELDS, N_STATE_FIELDS

WALL_SIDES = ("left", "right", "bottom", "top")


@dataclass(frozen=True)
class Box:
    """A half-open index box `[i0, i1) x [j0, j1)` in global node/cell indices."""

    i0: int
    i1: int
    j0: int
    j1: int

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) = (j extent, i extent), the numpy shape of the box."""
        return (self.j1 - self.j0, self.i1 - self.i0)


class Grid:
    """The MAC grid of a tank `[0, nxc h] x [0, nyc h]`, split over the ranks of `comm`.

    Parameters: `nxc, nyc` cells, cell size `h` (m), `boundary` the tank's boundary as
    the kernels see it (gimp_par/domain/boundary.py; shared, not copied: inflow faces
    change in place); `ghost_width` in cells (>= 2 for G2P). `ownership`: the cells per
    rank along x and along y (a `len(x) x len(y)` process grid); default PETSc's even
    split.
    """

    def __init__(
        self,
        comm: MPI.Comm,
        nxc: int,
        nyc: int,
        h: float,
        boundary: BoundaryArrays,
        ghost_width: int,
        ownership: tuple[list[int], list[int]] | None = None,
    ) -> None:
        if ghost_width < 2:
            raise ValueError("ghost_width must be >= 2 for the uGIMP supports")
        self.comm = comm
        self.nxc, self.nyc, self.h = nxc, nyc, h
        self.boundary = boundary
        self.ghost_width = ghost_width
        pcomm = PETSc.Comm(comm)
        layout: dict = {}
        if ownership is not None:
            ox, oy = ([int(n) for n in r] for r in ownership)
            if len(ox) * len(oy) != comm.Get_size() or sum(ox) != nxc or sum(oy) != nyc:
                raise ValueError(f"ownership {ox} x {oy} does not split {nxc} x {nyc} cells "
                                 f"over {comm.Get_size()} ranks")
            layout = {"proc_sizes": (len(ox), len(oy)), "ownership_ranges": (ox, oy)}
        self.cda = PETSc.DMDA().create(
            dim=2,
            dof=1,
            sizes=(nxc, nyc),
            stencil_type=PETSc.DMDA.StencilType.STAR,
            stencil_width=1,
            comm=pcomm,
            **layout,
        )
        px, py = self.cda.getProcSizes()
        lx, ly = (np.asarray(r, dtype=np.int64) for r in self.cda.getOwnershipRanges())
        if lx.min() < ghost_width or ly.min() < ghost_width:
            raise ValueError(
                f"each rank needs at least {ghost_width} cells per direction; "
                f"got ownership ranges x={lx.tolist()} y={ly.tolist()}: use fewer ranks"
            )
        lxn, lyn = lx.copy(), ly.copy()
        lxn[-1] += 1
        lyn[-1] += 1
        self.proc_sizes = (px, py)
        self.cell_ranges_x = np.concatenate([[0], np.cumsum(lx)])
        self.cell_ranges_y = np.concatenate([[0], np.cumsum(ly)])

        def node_da(dof: int) -> PETSc.DMDA:
            return PETSc.DMDA().create(
                dim=2,
                dof=dof,
                sizes=(nxc + 1, nyc + 1),
                proc_sizes=(px, py),
                ownership_ranges=(lxn.tolist(), lyn.tolist()),
                stencil_type=PETSc.DMDA.StencilType.BOX,
                stencil_width=ghost_width,
                comm=pcomm,
            )

        self.p2g_da = node_da(N_P2G_FIELDS)
        self.state_da = node_da(N_STATE_FIELDS)
        (cx0, cx1), (cy0, cy1) = self.cda.getRanges()
        self.owned_cells = Box(cx0, cx1, cy0, cy1)
        (nx0, nx1), (ny0, ny1) = self.p2g_da.getRanges()
        self.owned_nodes = Box(nx0, nx1, ny0, ny1)
        (gx0, gx1), (gy0, gy1) = self.p2g_da.getGhostRanges()
        self.ghost_nodes = Box(gx0, gx1, gy0, gy1)
        # owned nodes inside the local ghosted array
        self.own_slice = (
            slice(ny0 - gy0, ny1 - gy0),
            slice(nx0 - gx0, nx1 - gx0),
        )
        (pgx0, pgx1), (pgy0, pgy1) = self.cda.getGhostRanges()
        self.cell_ghost = Box(pgx0, pgx1, pgy0, pgy1)
        self.p2g_local = self.p2g_da.createLocalVec()
        self.state_local = self.state_da.createLocalVec()
        me = comm.Get_rank()
        ri, rj = me % px, me // px
        self.neighbour_ranks = sorted(
            (ri + di) + px * (rj + dj)
            for dj in (-1, 0, 1)
            for di in (-1, 0, 1)
            if (di or dj) and 0 <= ri + di < px and 0 <= rj + dj < py
        )
        self._halo = self._plan_halo()
        self._halo_buffers: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray,
                                                 np.ndarray]]] = {}

    # -- geometry --------------------------------------------------------------------
    @property
    def origin(self) -> tuple[int, int]:
        """Global (i, j) of element [0, 0] of every local ghosted node array."""
        return (self.ghost_nodes.i0, self.ghost_nodes.j0)

    @property
    def length(self) -> tuple[float, float]:
        """Tank width and height (m)."""
        return (self.nxc * self.h, self.nyc * self.h)

    def cells_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (column, row) of the cell holding each point (x, y) (m), clipped into the
        tank (int64)."""
        ci = np.clip(np.floor(x / self.h).astype(np.int64), 0, self.nxc - 1)
        cj = np.clip(np.floor(y / self.h).astype(np.int64), 0, self.nyc - 1)
        return ci, cj

    def owner_of_cells(self, ci: np.ndarray, cj: np.ndarray) -> np.ndarray:
        """The rank owning each cell `(ci, cj)` (PETSc rank order: i fastest)."""
        px, _ = self.proc_sizes
        ri = np.searchsorted(self.cell_ranges_x, ci, side="right") - 1
        rj = np.searchsorted(self.cell_ranges_y, cj, side="right") - 1
        return (ri + px * rj).astype(np.int32)

    @property
    def ownership(self) -> tuple[list[int], list[int]]:
        """Cells per rank along x and along y (the DMDA ownership ranges)."""
        return (np.diff(self.cell_ranges_x).tolist(), np.diff(self.cell_ranges_y).tolist())

    def rank_node_box(self, rank: int) -> Box:
        """The nodes owned by `rank`: its cells, plus the last node row/column at the
        tank's right and top."""
        b = self.rank_cell_box(rank)
        return Box(b.i0, b.i1 + (b.i1 == self.nxc), b.j0, b.j1 + (b.j1 == self.nyc))

    def rank_cell_box(self, rank: int) -> Box:
        """The cells owned by `rank`."""
        px, _ = self.proc_sizes
        ri, rj = rank % px, rank // px
        return Box(
            int(self.cell_ranges_x[ri]),
            int(self.cell_ranges_x[ri + 1]),
            int(self.cell_ranges_y[rj]),
            int(self.cell_ranges_y[rj + 1]),
        )

    # -- local arrays ---------------------------------------------------------------
    def local_view(self, vec: PETSc.Vec, dof: int) -> np.ndarray:
        """A writable (gny, gnx, dof) view of a local ghosted vector.

        Take a fresh view each step before writing: getArray marks the vector changed
        at the time of the call, which keeps PETSc's cached norms honest.
        """
        gny, gnx = self.ghost_nodes.shape
        return vec.getArray().reshape(gny, gnx, dof)

    def state_owned(self) -> np.ndarray:
        """A copy of the owned nodes' state, (ny, nx, N_STATE_FIELDS)."""
        return self.local_view(self.state_local, N_STATE_FIELDS)[self.own_slice].copy()

    def set_state_owned(self, state: np.ndarray) -> None:
        """Set the owned nodes' state ((ny, nx, N_STATE_FIELDS)) and fill the ghosts
        (collective)."""
        own = self.local_view(self.state_local, N_STATE_FIELDS)[self.own_slice]
        own[...] = np.asarray(state, dtype=np.float64).reshape(own.shape)
        self.fill_state_ghosts()

    # -- communication --------------------------------------------------------------
    def _plan_halo(self) -> list[tuple[int, tuple[slice, slice], tuple[slice, slice]]]:
        """Per neighbour rank r (ascending): the local slices of my ghost nodes that r
        owns, and of my owned nodes that are r's ghosts (collective)."""
        boxes = self.comm.allgather((self.owned_nodes, self.ghost_nodes))
        g = self.ghost_nodes

        def local(a: Box, b: Box) -> tuple[slice, slice] | None:
            i0, i1 = max(a.i0, b.i0), min(a.i1, b.i1)
            j0, j1 = max(a.j0, b.j0), min(a.j1, b.j1)
            if i0 >= i1 or j0 >= j1:
                return None
            return (slice(j0 - g.j0, j1 - g.j0), slice(i0 - g.i0, i1 - g.i0))

        plan = []
        for r in self.neighbour_ranks:
            own_r, ghost_r = boxes[r]
            theirs = local(self.ghost_nodes, own_r)
            mine = local(ghost_r, self.owned_nodes)
            if theirs is None and mine is None:
                continue
            if theirs is None or mine is None:
                raise AssertionError(f"ghost overlap with rank {r} is one-sided")
            plan.append((r, theirs, mine))
        return plan

    def _buffers(self, dof: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray,
                                               np.ndarray]]:
        """Per neighbour of the plan: send and receive buffers for the strip of my ghosts
        it owns and for the strip of mine it sees (made once per field count)."""
        bufs = self._halo_buffers.get(dof)
        if bufs is None:
            bufs = []
            for _, theirs, mine in self._halo:
                a = (theirs[0].stop - theirs[0].start, theirs[1].stop - theirs[1].start, dof)
                b = (mine[0].stop - mine[0].start, mine[1].stop - mine[1].start, dof)
                bufs.append((np.empty(a), np.empty(b), np.empty(b), np.empty(a)))
            self._halo_buffers[dof] = bufs
        return bufs

    def _exchange(self, arr: np.ndarray, reverse: bool) -> None:
        """reverse: send my ghost strips to their owners, who add them to their nodes (in
        ascending rank order: deterministic); else send my owned strips to the ranks that
        see them as ghosts, which overwrite theirs. Collective over the neighbours."""
        if not self._halo:  # one rank
            return
        bufs = self._buffers(arr.shape[2])
        tag = 7301 if reverse else 7302
        reqs = []
        for (r, _, _), (_, r_b, _, r_a) in zip(self._halo, bufs, strict=True):
            reqs.append(self.comm.Irecv([r_b if reverse else r_a, MPI.DOUBLE], source=r,
                                        tag=tag))
        for (r, theirs, mine), (s_a, _, s_b, _) in zip(self._halo, bufs, strict=True):
            send = s_a if reverse else s_b
            np.copyto(send, arr[theirs if reverse else mine])
            reqs.append(self.comm.Isend([send, MPI.DOUBLE], dest=r, tag=tag))
        MPI.Request.Waitall(reqs)
        for (_, theirs, mine), (_, r_b, _, r_a) in zip(self._halo, bufs, strict=True):
            if reverse:
                arr[mine] += r_b
            else:
                arr[theirs] = r_a

    def reverse_scatter_add(self, acc: np.ndarray | None = None) -> None:
        """Add ghost contributions of `p2g_local` (or of `acc`, any local ghosted node
        array (gny, gnx, dof)) to their owners, then refill the ghosts.

        After this, the array holds on every owned and ghost node the complete sum over
        all ranks' particles (the values are identical on every rank that sees the node).
        """
        if acc is None:
            acc = self.local_view(self.p2g_local, N_P2G_FIELDS)
        self._exchange(acc, reverse=True)
        self._exchange(acc, reverse=False)

    def fill_state_ghosts(self) -> None:
        """Copy the owned nodes of every rank's `state_local` into the ranks that see them
        as ghosts (collective)."""
        self._exchange(self.local_view(self.state_local, N_STATE_FIELDS), reverse=False)

    def destroy(self) -> None:
        """Free the PETSc objects (collective)."""
        for obj in (
            self.p2g_local,
            self.state_local,
            self.p2g_da,
            self.state_da,
            self.cda,
        ):
            obj.destroy()

