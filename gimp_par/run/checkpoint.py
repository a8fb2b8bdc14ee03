"""Checkpoints: the complete state of a run in one HDF5 file, and restarting from it.

A checkpoint holds everything the next step depends on: every particle field in each
rank's own order, the pressure solution (the next solve's initial guess), the loop state
(time, step, the next handler times, the energy reference, the fastest particle), and
where the output stood (time-series rows written, next snapshot index). Restarting on
the same rank count therefore continues bit for bit; on another rank count the
particles are redistributed by position, keeping their stored order, and the run agrees
within the solver tolerance.

Files: `RUN_DIR/checkpoints/ckpt_<step>.h5`, written collectively to `*.h5.tmp` and
renamed only when complete, so a kill at any moment leaves the last good checkpoint
intact; the oldest are removed beyond `output.checkpoints_kept`. Every file carries the
case text, the overrides and the provenance (versions, git revision, PETSc options,
rank count). This module and `output.py` are the only ones that write files.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from gimp_par.domain import balance
from gimp_par.domain.particles import FLOAT_FIELDS, INT_FIELDS
from gimp_par.errors import CaseError
from gimp_par.kernels.gimp import N_STATE_FIELDS
from gimp_par.method.pressure import SolveStats
from gimp_par.run.output import on_root, open_h5_for_writing, write_slab

if TYPE_CHECKING:
    from mpi4py import MPI

    from gimp_par.run.simulation import Simulation

CHECKPOINT_DIR = "checkpoints"
FORMAT = "gimp_par-checkpoint/2"  # 2: the particles carry their velocity gradient (cux ... cvy)
_NAME = re.compile(r"ckpt_(\d{9})\.h5")


def checkpoint_name(step: int) -> str:
    """File name of the checkpoint after `step` steps."""
    return f"ckpt_{int(step):09d}.h5"


def list_checkpoints(run_dir: Path) -> list[Path]:
    """The complete checkpoints of a run directory, oldest first (by step)."""
    d = Path(run_dir) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.fullmatch(p.name))]
    return [p for _, p in sorted(found)]


def resolve_restart(target: str, run_dir: Path | None) -> Path:
    """The checkpoint file meant by `--restart TARGET`: a checkpoint file, a run directory
    (its newest checkpoint) or "latest" (the newest in `run_dir`). Raises CaseError."""
    if target == "latest":
        if run_dir is None:
            raise CaseError("--restart", target, "needs a run directory: give --out or a case")
        base = Path(run_dir)
    else:
        base = Path(target)
        if base.is_file():
            return base
    if not base.is_dir():
        raise CaseError("--restart", target, f"no such checkpoint file or run directory ({base})")
    found = list_checkpoints(base)
    if not found:
        raise CaseError("--restart", target, f"no complete checkpoint in {base / CHECKPOINT_DIR}")
    return found[-1]


# --------------------------------------------------------------------------- loop state
def _loop_to_json(loop: Any) -> str:
    d = dataclasses.asdict(loop)
    # repr floats round-trip exactly; inf -> Infinity; numpy scalars -> Python numbers
    return json.dumps(d, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))


def _loop_from_json(text: str, loop_cls: type) -> Any:
    d = json.loads(text)
    if d.get("last_stats") is not None:
        d["last_stats"] = SolveStats(**d["last_stats"])
    names = {f.name for f in dataclasses.fields(loop_cls)}
    return loop_cls(**{k: v for k, v in d.items() if k in names})


# -------------------------------------------------------------------------------- write
def write_checkpoint(sim: Simulation, run_dir: Path, output_state: dict[str, int],
                     provenance_json: str, keep: int) -> Path:
    """Collective: write the state of `sim` to run_dir/checkpoints/ckpt_<step>.h5.

    `output_state` (identical on every rank): `timeseries_rows` written so far and
    `snapshot_index`, the index of the next snapshot. Keeps the newest `keep` files.
    """
    comm: MPI.Comm = sim.comm
    p, g, lp = sim.parts, sim.grid, sim.loop
    d = Path(run_dir) / CHECKPOINT_DIR
    on_root(comm, lambda: d.mkdir(parents=True, exist_ok=True))
    final = d / checkpoint_name(lp.step)
    tmp = final.with_name(final.name + ".tmp")
    counts = comm.allgather(int(p.n))
    offset, total = sum(counts[: comm.rank]), sum(counts)
    ny, nx = g.nyc, g.nxc
    pres = sim.solver.x.getArray(readonly=True)
    (i0, i1), (j0, j1) = sim.solver.cda.getRanges()
    block = pres.reshape(j1 - j0, i1 - i0)
    attrs = comm.bcast(
        {
            "format": FORMAT,
            "time": float(lp.t),
            "step": int(lp.step),
            "n_ranks": int(comm.size),
            "n_particles": int(total),
            "nx_cells": int(nx),
            "ny_cells": int(ny),
            "cell_size": float(g.h),
            "case_toml": sim.case.source_text,
            "case_source": sim.case.source,
            "overrides": json.dumps(list(sim.case.overrides)),
            "provenance": provenance_json,
            "loop": _loop_to_json(lp),
            "output": json.dumps(output_state),
            "ownership": json.dumps(g.ownership),
        }
        if comm.rank == 0
        else None,
        root=0,
    )
    mpi = h5py.get_config().mpi
    dxpl = h5py.h5p.create(h5py.h5p.DATASET_XFER)
    if mpi:
        dxpl.set_dxpl_mpio(h5py.h5fd.MPIO_COLLECTIVE)
    with open_h5_for_writing(tmp, comm) as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        f.create_dataset("rank_counts", data=np.asarray(counts, np.int64))
        pg = f.create_group("particles")
        for name in FLOAT_FIELDS + INT_FIELDS:
            a = getattr(p, name)
            dset = pg.create_dataset(name, shape=(total,), dtype=a.dtype)
            if total > 0:
                write_slab(dset, (offset,), a, dxpl)
        dset = f.create_dataset("pressure", shape=(ny, nx), dtype=np.float64)
        write_slab(dset, (j0, i0), block, dxpl)
        # the last step's projected grid state: the light phase keeps its velocity
        on = g.owned_nodes
        dset = f.create_dataset("grid_state", shape=(ny + 1, nx + 1, N_STATE_FIELDS),
                                dtype=np.float64)
        write_slab(dset, (on.j0, on.i0, 0), g.state_owned(),
                    dxpl)
        band = sim.solver.band_state()
        if band is not None:  # the mass flags of the pressure band's last build
            oc = g.owned_cells
            dset = f.create_dataset("band_mass", shape=(ny, nx), dtype=np.uint8)
            write_slab(dset, (oc.j0, oc.i0), band, dxpl)

    def publish() -> None:
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        for old in list_checkpoints(Path(run_dir))[: -max(1, keep)]:
            old.unlink()

    on_root(comm, publish)
    return final


# --------------------------------------------------------------------------------- read
def read_checkpoint_meta(comm: MPI.Comm, path: Path) -> dict[str, Any]:
    """Collective: the checkpoint's attributes (rank 0 reads, all get them). CaseError if
    the file is not a readable gimp_par checkpoint."""

    def read() -> dict[str, Any] | str:
        try:
            with h5py.File(path, "r") as f:
                meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        except OSError as e:
            return f"cannot be read as HDF5 ({e})"
        if meta.get("format") != FORMAT:
            return f"is not a {FORMAT} file (format {meta.get('format')!r})"
        out: dict[str, Any] = {}
        for k, v in meta.items():
            out[k] = v.item() if isinstance(v, np.generic) else v
        return out

    res = comm.bcast(read() if comm.rank == 0 else None, root=0)
    if isinstance(res, str):
        raise CaseError("--restart", str(path), res)
    return res


def restore_checkpoint(sim: Simulation, path: Path, meta: dict[str, Any]) -> dict[str, int]:
    """Collective: put the checkpoint's state into a freshly built `sim` (same case).

    Same rank count: each rank reads its own particles in their stored order. Another
    rank count: each rank reads an equal share of the stored particles and sends each to
    the owner of its cell; every rank then holds its particles in stored order.
    Returns the output state (time-series rows, next snapshot index).
    """
    comm = sim.comm
    g, p = sim.grid, sim.parts
    if (int(meta["nx_cells"]), int(meta["ny_cells"])) != (g.nxc, g.nyc):
        raise CaseError("--restart", str(path), f"grid {meta['nx_cells']} x {meta['ny_cells']} "
                        f"differs from the case's {g.nxc} x {g.nyc}")
    same_ranks = int(meta["n_ranks"]) == comm.size
    if same_ranks and "ownership" in meta:
        # the split the run had when it wrote the checkpoint: each rank's particles,
        # pressure and grid state are then exactly its stored ones
        sim.relayout(tuple(json.loads(meta["ownership"])))
        g, p = sim.grid, sim.parts
    with h5py.File(path, "r", driver="mpio", comm=comm) if h5py.get_config().mpi \
            else h5py.File(path, "r") as f:
        counts = f["rank_counts"][()]
        pg = f["particles"]
        if same_ranks:
            lo = int(counts[: comm.rank].sum())
            sel = slice(lo, lo + int(counts[comm.rank]))
        else:
            # an equal share of the stored particles per rank (memory and reads bounded by
            # N / ranks, not N), sent to their owners below
            total = int(counts.sum())
            sel = slice(total * comm.rank // comm.size, total * (comm.rank + 1) // comm.size)
        fields = {k: pg[k][sel] for k in FLOAT_FIELDS + INT_FIELDS}
        (i0, i1), (j0, j1) = sim.solver.cda.getRanges()
        block = f["pressure"][j0:j1, i0:i1]
        on = g.owned_nodes
        state = f["grid_state"][on.j0:on.j1, on.i0:on.i1, :]
        oc = g.owned_cells
        band = f["band_mass"][oc.j0:oc.j1, oc.i0:oc.i1] if "band_mass" in f else None
    n = fields["x"].size
    floats = np.empty((n, len(FLOAT_FIELDS)))
    ints = np.empty((n, len(INT_FIELDS)), np.int64)
    for c, k in enumerate(FLOAT_FIELDS):
        floats[:, c] = fields[k]
    for c, k in enumerate(INT_FIELDS):
        ints[:, c] = fields[k]
    if not same_ranks:
        # to the owner of each particle's cell; the received rows keep the stored order
        # (by source rank, then row: balance.move_rows)
        owners = g.owner_of_cells(*g.cells_of(floats[:, 0], floats[:, 1]))
        floats, ints = balance.move_rows(comm, owners, floats, ints)
    p.n = 0
    p.append(floats, ints)
    sim.solver.x.setArray(np.ascontiguousarray(block, dtype=np.float64).ravel())
    g.set_state_owned(state)
    if band is not None:
        sim.solver.restore_band(band)
    sim.loop = _loop_from_json(meta["loop"], type(sim.loop))
    if not math.isfinite(sim.loop.t):
        raise CaseError("--restart", str(path), "holds a non-finite time")
    return {k: int(v) for k, v in json.loads(meta["output"]).items()}
