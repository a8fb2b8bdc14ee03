"""Load balancing: a particle-weighted split of the cell grid, and moving data to it.

The DMDA splits a tank into a `px x py` tensor product of column and row ranges. By
default PETSc makes the ranges equal, which leaves the ranks without water idle in the
particle phases (the dam break's water starts in a quarter of the tank). The phases of a step
are bulk-synchronous (the node-field phases wait for the rank with most cells, SPH for
the one with most particles), so `choose_ownership` cuts the column and row ranges at
equal shares of the weights `1 + lam * particles` for a range of `lam` and keeps the
split of least predicted `max(cells) + particle_cost * max(particles)` (with a pressure
band, only the cells within the band's width of a particle count as cells), on PETSc's process
grid or on another of no longer cuts (`process_grids`: on 2 ranks of a square tank both
1 x 2 and 2 x 1, so water spread along the floor is split by columns). The pressure
solve keeps the even split of its own DMDA (pressure.py). The choice depends only on
the particle positions and the present split, so a run (and its restart) is
deterministic.

This module owns the communication of re-partitioning (at start and every ALIGN_STEPS
steps: two all-reduces, of nx + ny and of (candidate splits x ranks) numbers; all-to-all
moves of the grid arrays and the particles when the split changes) and the per-step
moves between the grid's and the solve's splits (`BoxMove`). The cutting itself
(`balanced_ranges`) is a plain function on arrays.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from gimp_par.domain.grid import Box
from gimp_par.kernels.band import dilate


def balanced_ranges(weights: np.ndarray, parts: int, min_width: int) -> list[int]:
    """Cut `len(weights)` columns into `parts` contiguous ranges of near-equal weight.

    Returns the range widths (sum = len(weights)), each at least `min_width`. The cut
    after range k is the first column where the cumulative weight reaches (k + 1) / parts
    of the total, clamped so that every range keeps `min_width` columns.
    """
    n = int(weights.size)
    if parts < 1 or parts * min_width > n:
        raise ValueError(f"cannot cut {n} columns into {parts} ranges of >= {min_width}")
    w = np.asarray(weights, dtype=np.float64)
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and non-negative")
    cum = np.cumsum(w)
    total = float(cum[-1])
    cuts = [0]
    for k in range(1, parts):
        if total > 0:
            # first column index c (cut after it) with cum[c - 1] >= share
            c = int(np.searchsorted(cum, k * total / parts, side="left")) + 1
        else:
            c = round(k * n / parts)
        lo = cuts[-1] + min_width
        hi = n - (parts - k) * min_width
        cuts.append(min(max(c, lo), hi))
    cuts.append(n)
    return [cuts[k + 1] - cuts[k] for k in range(parts)]


# blends tried for the cut weights `1 + lam * particles` of a cell (0 = cells only)
LAMBDAS = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 64.0, 1e6)
# a new split must predict at least this much less cost than the present one
HYSTERESIS = 0.03


def split_cost(cells: np.ndarray, particles: np.ndarray, particle_cost: float) -> float:
    """Predicted cost of a step under a split (arbitrary units of one cell's share):
    the phases are bulk-synchronous, so the cell phases (pressure solve) wait for the
    rank with the most cells and the particle phases for the rank with the most
    particles: `max(cells) + particle_cost * max(particles)`."""
    return float(cells.max()) + particle_cost * float(particles.max())


def active_cells(occupied: np.ndarray, band: int) -> np.ndarray:
    """The cells (bool, (ny, nx)) within `band` cells (Chebyshev) of an `occupied` one:
    the pressure band's cells, those the cell phases work on (on one array: the run
    counts them distributed, PressureBand.active_cells_near)."""
    mask = np.ascontiguousarray(occupied, dtype=np.uint8)
    out = np.empty_like(mask)
    dilate(mask, band, np.empty_like(mask), out)
    return out.astype(bool)


def process_grids(size: int, nxc: int, nyc: int, reference: tuple[int, int],
                  min_width: int) -> list[tuple[int, int]]:
    """The process grids `px x py = size` a split may use: `reference` (PETSc's choice)
    and every other whose ranges can be `min_width` cells wide and whose cuts are no
    longer in total than the reference's, `(px - 1) nyc + (py - 1) nxc` cells, so the
    halo traffic does not grow. On 2 ranks of a square tank: 1 x 2 and 2 x 1 (a dam
    break's water spreads along the floor: columns balance it, rows cannot)."""
    def cut(px: int, py: int) -> int:
        return (px - 1) * nyc + (py - 1) * nxc

    grids = [tuple(reference)]
    for px in range(1, size + 1):
        py = size // px
        if (px * py == size and (px, py) != tuple(reference) and nxc >= px * min_width
                and nyc >= py * min_width and cut(px, py) <= cut(*reference)):
            grids.append((px, py))
    return grids


def choose_ownership(
    comm: MPI.Comm,
    x: np.ndarray,
    y: np.ndarray,
    h: float,
    nxc: int,
    nyc: int,
    proc_sizes: tuple[int, int] | list[tuple[int, int]],
    min_width: int,
    particle_cost: float,
    current: tuple[list[int], list[int]],
    active: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[tuple[list[int], list[int]], float, float]:
    """The split of the least predicted cost (`split_cost`) among cuts of the column
    and row weights `1 + lam * particles` for the blends LAMBDAS, on each process grid
    of `proc_sizes` (one `(px, py)` or a list, e.g. from `process_grids`), and the
    present split. Returns (split, its cost, the present split's cost); the present
    split is kept unless another is HYSTERESIS cheaper. Collective (two all-reduces, of
    2 (nx + ny) and of 2 x candidate splits x ranks numbers: nothing of the grid's area);
    deterministic given the particle positions and the present split.

    active: with a pressure band, the (column, row) indices of the cells this rank counts
    as cells (each cell of the tank counted by one rank; PressureBand.active_cells_near):
    the others are held and their faces skipped, so they cost the cell phases nothing.
    None: every cell counts."""
    grids = [proc_sizes] if isinstance(proc_sizes, tuple) else list(proc_sizes)
    size = grids[0][0] * grids[0][1]
    ci = np.clip(np.floor(x / h).astype(np.int64), 0, nxc - 1)
    cj = np.clip(np.floor(y / h).astype(np.int64), 0, nyc - 1)
    hist = [np.bincount(ci, minlength=nxc), np.bincount(cj, minlength=nyc)]
    if active is not None:
        ai, aj = (np.asarray(a, np.int64) for a in active)
        hist += [np.bincount(ai, minlength=nxc), np.bincount(aj, minlength=nyc)]
    hist = np.concatenate(hist).astype(np.float64)
    comm.Allreduce(MPI.IN_PLACE, hist, op=MPI.SUM)
    col_p, row_p = hist[:nxc], hist[nxc:nxc + nyc]
    if active is not None:
        col_c, row_c = hist[nxc + nyc:2 * nxc + nyc], hist[2 * nxc + nyc:]
    else:
        col_c, row_c = np.full(nxc, float(nyc)), np.full(nyc, float(nxc))
    splits = [(list(current[0]), list(current[1]))]
    for px, py in grids:
        for lam in LAMBDAS:
            cand = (balanced_ranges(col_c + lam * col_p, px, min_width),
                    balanced_ranges(row_c + lam * row_p, py, min_width))
            if cand not in splits:
                splits.append(cand)

    def per_rank(split: tuple[list[int], list[int]], i: np.ndarray, j: np.ndarray
                 ) -> np.ndarray:
        lx, ly = split
        ri = np.searchsorted(np.cumsum(lx), i, side="right")
        rj = np.searchsorted(np.cumsum(ly), j, side="right")
        return np.bincount(ri + len(lx) * rj, minlength=size)  # rank = ri + px rj

    # particles (and, with a band, active cells) per rank box of every candidate split
    counts = np.zeros((2 if active is not None else 1, len(splits), size))
    for k, split in enumerate(splits):
        counts[0, k] = per_rank(split, ci, cj)
        if active is not None:
            counts[1, k] = per_rank(split, ai, aj)
    comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.SUM)
    costs = []
    for k, (lx, ly) in enumerate(splits):
        cells = (counts[1, k] if active is not None
                 else np.outer(np.asarray(ly, float), np.asarray(lx, float)).ravel())
        costs.append(split_cost(cells, counts[0, k], particle_cost))
    best = int(np.argmin(costs))
    if costs[best] > (1.0 - HYSTERESIS) * costs[0]:
        best = 0
    return splits[best], costs[best], costs[0]


def _intersect(a: Box, b: Box) -> Box | None:
    i0, i1 = max(a.i0, b.i0), min(a.i1, b.i1)
    j0, j1 = max(a.j0, b.j0), min(a.j1, b.j1)
    if i0 >= i1 or j0 >= j1:
        return None
    return Box(i0, i1, j0, j1)


class BoxMove:
    """A planned re-distribution of a global array split into boxes: each rank holds its
    part on `old_boxes[rank]` and receives its part on `new_boxes[rank]` (the old boxes
    tile the global index range; the new ones may overlap, e.g. owned cells plus a ring).
    Arrays have the shape `(rows, cols, *tail)` of their box.

    The intersections, counts and message buffers are computed once; `run` only copies
    and communicates (one Alltoallv), so a move repeated every step allocates nothing.
    """

    def __init__(self, comm: MPI.Comm, old_boxes: list[Box], new_boxes: list[Box],
                 tail: tuple[int, ...] = ()) -> None:
        self.comm = comm
        me = comm.Get_rank()
        self.shape = (*new_boxes[me].shape, *tail)
        self._tail = tail
        # (offset into the buffer, slices into the local array, block shape) per peer
        self._send, self._scount, self._sdispl = self._plan(old_boxes[me], new_boxes, True)
        self._recv, self._rcount, self._rdispl = self._plan(new_boxes[me], old_boxes, False)
        self._sbuf = np.empty(int(self._scount.sum()))
        self._rbuf = np.empty(int(self._rcount.sum()))

    def _plan(self, mine: Box, peers: list[Box], sending: bool):
        per = int(np.prod(self._tail)) if self._tail else 1
        counts = np.zeros(len(peers), np.int64)
        overlaps: list[tuple[int, Box]] = []
        for r, peer in enumerate(peers):
            ov = _intersect(mine, peer) if sending else _intersect(peer, mine)
            if ov is not None:
                overlaps.append((r, ov))
                counts[r] = ov.shape[0] * ov.shape[1] * per
        displ = np.concatenate([[0], np.cumsum(counts)[:-1]])
        blocks = [(int(displ[r]), (slice(ov.j0 - mine.j0, ov.j1 - mine.j0),
                                   slice(ov.i0 - mine.i0, ov.i1 - mine.i0)),
                   (*ov.shape, *self._tail))
                  for r, ov in overlaps]
        return blocks, counts, displ

    def run(self, data: np.ndarray, out: np.ndarray | None = None,
            fields: tuple[int, ...] | None = None) -> np.ndarray:
        """Move `data` (this rank's old box) into `out` (its new box; allocated if None).
        With `fields`, the arrays have more fields than `tail` and only these are read
        from `data` and written to `out` (tail = (len(fields),)). Collective."""
        if out is None:
            out = np.empty(self.shape)
        for off, (js, is_), shp in self._send:
            view = self._sbuf[off : off + int(np.prod(shp))].reshape(shp)
            if fields is None:
                view[...] = data[js, is_]
            else:
                for c, f in enumerate(fields):
                    view[..., c] = data[js, is_, f]
        self.comm.Alltoallv([self._sbuf, self._scount, self._sdispl, MPI.DOUBLE],
                            [self._rbuf, self._rcount, self._rdispl, MPI.DOUBLE])
        for off, (js, is_), shp in self._recv:
            view = self._rbuf[off : off + int(np.prod(shp))].reshape(shp)
            if fields is None:
                out[js, is_] = view
            else:
                for c, f in enumerate(fields):
                    out[js, is_, f] = view[..., c]
        return out


def move_boxes(
    comm: MPI.Comm, old_boxes: list[Box], new_boxes: list[Box], data: np.ndarray
) -> np.ndarray:
    """A one-off BoxMove of `data` (shape `(rows, cols, ...)` of this rank's old box);
    returns this rank's new box. Collective."""
    return BoxMove(comm, old_boxes, new_boxes, data.shape[2:]).run(data)


def move_rows(
    comm: MPI.Comm, dest: np.ndarray, floats: np.ndarray, ints: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Send row k of `floats` (n, nf) and `ints` (n, ni) to rank `dest[k]`; return the
    rows this rank receives, ordered by source rank and, within a source, by its row
    order (deterministic). Collective (two Alltoallv)."""
    size = comm.Get_size()
    order = np.argsort(dest, kind="stable")
    counts = np.bincount(dest, minlength=size).astype(np.int64)
    recv_counts = np.empty(size, np.int64)
    comm.Alltoall(counts, recv_counts)
    out = []
    for arr, mpitype in ((floats, MPI.DOUBLE), (ints, MPI.INT64_T)):
        width = arr.shape[1]
        send = np.ascontiguousarray(arr[order])
        recv = np.empty((int(recv_counts.sum()), width), arr.dtype)
        sc, rc = counts * width, recv_counts * width
        sd = np.concatenate([[0], np.cumsum(sc)[:-1]])
        rd = np.concatenate([[0], np.cumsum(rc)[:-1]])
        comm.Alltoallv([send, sc, sd, mpitype], [recv, rc, rd, mpitype])
        out.append(recv)
    return out[0], out[1]
