"""Load balancing: a particle-weighted split of the cell grid, and moving data to it.

The DMDA splits a tank into a `px x py` tensor product of column and row ranges. By
default PETSc makes the ranges equal, which leaves the ranks without water idle in the
particle phases (the dam break's water starts in a quarter of the tank). Here each
cell costs `1 + particle_cost * (particles in it)` (in units of one cell's share of a
step: the pressure solve, assembly and projection), the columns and rows are weighted
by the sum over the cells they hold, and the ranges are cut where the cumulative weight
crosses equal shares. The phases of a step are bulk-synchronous (the solve waits for
the rank with most cells, SPH for the one with most particles), so one split cannot
balance both when the water fills part of the tank: `choose_ownership` tries a range
of particle weights and keeps the split of least predicted `max(cells) + particle_cost
* max(particles)`. The choice depends only on the particle positions and the present
split, so a run (and its restart) is deterministic.

This module owns the communication of re-partitioning (rare: at start and every
ALIGN_STEPS steps when the split changes): all-reduces of the column/row weights and
all-to-all moves of the box-shaped grid arrays and of the particles. The cutting itself
(`balanced_ranges`) is a plain function on arrays.
"""

from __future__ import annotations

import numpy as np
from mpi4py import MPI

from gimp_par.grid import Box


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


def choose_ownership(
    comm: MPI.Comm,
    x: np.ndarray,
    y: np.ndarray,
    h: float,
    nxc: int,
    nyc: int,
    proc_sizes: tuple[int, int],
    min_width: int,
    particle_cost: float,
    current: tuple[list[int], list[int]],
) -> tuple[tuple[list[int], list[int]], float, float]:
    """The split of the least predicted cost (`split_cost`) among cuts of the column
    and row weights `1 + lam * particles` for the blends LAMBDAS, and the present split.
    Returns (split, its cost, the present split's cost); the present split is kept
    unless another is HYSTERESIS cheaper. Collective (two small all-reduces);
    deterministic given the particle positions and the present split."""
    px, py = proc_sizes
    size = px * py
    ci = np.clip(np.floor(x / h).astype(np.int64), 0, nxc - 1)
    cj = np.clip(np.floor(y / h).astype(np.int64), 0, nyc - 1)
    hist = np.concatenate([np.bincount(ci, minlength=nxc), np.bincount(cj, minlength=nyc)])
    hist = hist.astype(np.float64)
    comm.Allreduce(MPI.IN_PLACE, hist, op=MPI.SUM)
    col_p, row_p = hist[:nxc], hist[nxc:]
    splits = [(list(current[0]), list(current[1]))]
    for lam in LAMBDAS:
        cand = (balanced_ranges(nyc + lam * col_p, px, min_width),
                balanced_ranges(nxc + lam * row_p, py, min_width))
        if cand not in splits:
            splits.append(cand)
    # particles per rank box of every candidate split
    counts = np.zeros((len(splits), size))
    for k, (lx, ly) in enumerate(splits):
        ri = np.searchsorted(np.cumsum(lx), ci, side="right")
        rj = np.searchsorted(np.cumsum(ly), cj, side="right")
        counts[k] = np.bincount(ri + px * rj, minlength=size)
    comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.SUM)
    costs = []
    for k, (lx, ly) in enumerate(splits):
        cells = np.outer(np.asarray(ly), np.asarray(lx)).ravel()  # rank = ri + px rj
        costs.append(split_cost(cells, counts[k], particle_cost))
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


def move_boxes(
    comm: MPI.Comm, old_boxes: list[Box], new_boxes: list[Box], data: np.ndarray
) -> np.ndarray:
    """Re-distribute a global array split into boxes: this rank holds `data` (shape
    `(rows, cols, ...)`) on `old_boxes[rank]` and gets back its part on `new_boxes[rank]`.

    The boxes of either list must tile the same global index range. Collective
    (one Alltoallv of the array's bytes).
    """
    me = comm.Get_rank()
    size = comm.Get_size()
    mine_old, mine_new = old_boxes[me], new_boxes[me]
    tail = data.shape[2:]
    per = int(np.prod(tail)) if tail else 1
    send_parts, send_counts = [], np.zeros(size, np.int64)
    for r in range(size):
        ov = _intersect(mine_old, new_boxes[r])
        if ov is None:
            continue
        blk = data[ov.j0 - mine_old.j0 : ov.j1 - mine_old.j0,
                   ov.i0 - mine_old.i0 : ov.i1 - mine_old.i0]
        send_parts.append(np.ascontiguousarray(blk, dtype=np.float64).ravel())
        send_counts[r] = blk.size
    recv_counts = np.zeros(size, np.int64)
    recv_boxes: list[Box | None] = []
    for r in range(size):
        ov = _intersect(old_boxes[r], mine_new)
        recv_boxes.append(ov)
        if ov is not None:
            recv_counts[r] = (ov.j1 - ov.j0) * (ov.i1 - ov.i0) * per
    send = np.concatenate(send_parts) if send_parts else np.zeros(0)
    recv = np.empty(int(recv_counts.sum()))
    sdispl = np.concatenate([[0], np.cumsum(send_counts)[:-1]])
    rdispl = np.concatenate([[0], np.cumsum(recv_counts)[:-1]])
    comm.Alltoallv([send, send_counts, sdispl, MPI.DOUBLE],
                   [recv, recv_counts, rdispl, MPI.DOUBLE])
    out = np.empty((*mine_new.shape, *tail))
    for r, ov in enumerate(recv_boxes):
        if ov is None:
            continue
        blk = recv[rdispl[r] : rdispl[r] + recv_counts[r]].reshape(
            ov.j1 - ov.j0, ov.i1 - ov.i0, *tail)
        out[ov.j0 - mine_new.j0 : ov.j1 - mine_new.j0,
            ov.i0 - mine_new.i0 : ov.i1 - mine_new.i0] = blk
    return out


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
