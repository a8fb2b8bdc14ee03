"""Run directory, HDF5 + XDMF snapshots, time-series CSV and provenance.

Layout of a run directory (made by `prepare_run_dir`, filled by `RunOutput`)::

    <out>/case.toml            the exact case text the run was started with
    <out>/run.json             provenance, start time, end status, wall time
    <out>/timeseries.csv       one row per diagnostics call, flushed line by line
    <out>/gimp_par.xdmf        XDMF 3 temporal collection over all snapshots (open in ParaView)
    <out>/snapshots/snap_NNNNNN.h5

How parallel writing works
--------------------------
There is one HDF5 file per snapshot, opened by every rank with h5py's ``mpio`` driver.
Each rank passes only what it owns: its local particle arrays and its owned block of
every grid field. The ranks first exchange a few bytes of metadata (``allgather``:
local particle count, field names, dtypes, global shapes), which lets every rank check
that the call is consistent and raise the *same* error everywhere if it is not, and
gives each rank its particle offset, the exclusive prefix sum of the local counts (what
``comm.exscan`` returns), so the global particle order is the rank order. All file
metadata (groups, datasets, attributes) is then created collectively with identical
arguments, and every rank writes its own hyperslab with a collective ``H5Dwrite``. A
rank with no particles (or an empty block) still takes part: it issues the write with
an empty selection, because h5py's high-level slicing would skip a zero-size write and
hang the collective call.

The file is written as ``snap_NNNNNN.h5.tmp``; after the collective close, rank 0
renames it to its final name and rewrites the XDMF index, so a crash never leaves a
half-written file under a final name. Rank 0 alone writes the text files; the outcome
of every rank-0-only step inside a collective call is broadcast, so a failure raises on
every rank instead of leaving the others waiting.
"""

from __future__ import annotations

import csv
import json
import numbers
import os
import re
import time as _time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import h5py
import numpy as np

from gimp_par.errors import CaseError

SNAPSHOT_DIR = "snapshots"
CASE_FILE = "case.toml"
RUN_FILE = "run.json"
TIMESERIES_FILE = "timeseries.csv"
TIMING_FILE = "timing.json"  # written by __main__ at the end of a run
XDMF_FILE = "gimp_par.xdmf"

_T = TypeVar("_T")

# numpy dtype (kind, itemsize) -> XDMF (NumberType, Precision)
_XDMF_TYPES = {
    ("f", 4): ("Float", 4),
    ("f", 8): ("Float", 8),
    ("i", 1): ("Char", 1),
    ("i", 2): ("Short", 2),
    ("i", 4): ("Int", 4),
    ("i", 8): ("Int", 8),
    ("u", 1): ("UChar", 1),
    ("u", 2): ("UShort", 2),
    ("u", 4): ("UInt", 4),
    ("u", 8): ("UInt", 8),
}


def snapshot_name(index: int) -> str:
    """File name of snapshot `index` inside `snapshots/`."""
    return f"snap_{index:06d}.h5"


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def on_root(comm: Any, fn: Callable[[], _T]) -> _T:
    """Run `fn` on rank 0 inside a collective call; broadcast its result or failure.

    Rank 0 re-raises the original exception; the other ranks raise a RuntimeError that
    names it, so no rank is left waiting in the next collective call.
    """
    result = None
    failure = None
    if comm.rank == 0:
        try:
            result = fn()
        except Exception as exc:
            failure = exc
    info = None if failure is None else f"{type(failure).__name__}: {failure}"
    info, result = comm.bcast((info, result), root=0)
    if failure is not None:
        raise failure
    if info is not None:
        raise RuntimeError(f"output failed on rank 0: {info}")
    return result


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def _is_own_output(run_dir: Path, p: Path) -> bool:
    if p.parent == run_dir:
        return p.name in (
            CASE_FILE,
            RUN_FILE,
            TIMESERIES_FILE,
            XDMF_FILE,
            TIMING_FILE,
        ) or p.name in (
            RUN_FILE + ".tmp",
            XDMF_FILE + ".tmp",
        )
    return (
        p.parent == run_dir / SNAPSHOT_DIR
        and p.name.startswith("snap_")
        and (p.name.endswith(".h5") or p.name.endswith(".h5.tmp"))
    )


def _prepare_on_root(path: Path, overwrite: bool) -> tuple[str | None, str]:
    """Check and create the run directory; return (problem or None, absolute path)."""
    try:
        if path.exists() and not path.is_dir():
            return "cannot create/write: exists and is not a directory", str(path)
        if path.is_dir() and any(path.iterdir()) and not overwrite:
            return "exists and is not empty; pass --overwrite or choose another directory", str(
                path
            )
        path.mkdir(parents=True, exist_ok=True)
        snap_dir = path / SNAPSHOT_DIR
        if overwrite:
            # Remove only what a previous run of ours wrote, so stale snapshots of a longer
            # run cannot be mistaken for this run's; anything else in the directory stays.
            candidates = list(path.iterdir())
            if snap_dir.is_dir():
                candidates += list(snap_dir.iterdir())
            for p in candidates:
                if p.is_file() and _is_own_output(path, p):
                    p.unlink()
        snap_dir.mkdir(exist_ok=True)
        probe = path / f".gimp_par_write_test_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"cannot create/write: {exc.strerror or exc}", str(path)
    return None, str(path.absolute())


def prepare_run_dir(comm: Any, path: Path, overwrite: bool) -> Path:
    """Collective: check and create the run directory `path` and `path/snapshots/`.

    Rank 0 does the file-system work; its verdict is broadcast, so a refused directory
    raises the same `CaseError` (key ``--out``) on every rank. With `overwrite`, files a
    previous gimp_par run wrote there (case.toml, run.json, timeseries.csv, the XDMF
    index, snapshots/snap_*.h5) are removed; other files are left alone.
    """
    path = Path(path)
    verdict = _prepare_on_root(path, overwrite) if comm.rank == 0 else None
    problem, resolved = comm.bcast(verdict, root=0)
    if problem is not None:
        raise CaseError("--out", str(path), problem)
    return Path(resolved)


def open_h5_for_writing(path: Path, comm: Any) -> h5py.File:
    """`path` created (truncated) for writing by every rank of `comm` with the mpio driver
    (collective); an h5py without MPI serves a single rank only."""
    if h5py.get_config().mpi:
        return h5py.File(path, "w", driver="mpio", comm=comm)
    if comm.size > 1:
        raise RuntimeError(
            "h5py was built without MPI; parallel output needs h5py with the mpio driver "
            "(scripts/bootstrap.sh builds it against MPICH)"
        )
    return h5py.File(path, "w")


def write_slab(
    dset: h5py.Dataset, start: tuple[int, ...], block: np.ndarray | None, dxpl: Any
) -> None:
    """Write `block` at `start` into `dset`; `block=None` takes part with an empty selection."""
    fspace = dset.id.get_space()
    if block is None or block.size == 0:
        fspace.select_none()
        mspace = h5py.h5s.create_simple((1,))
        mspace.select_none()
        buf = np.zeros(1, dtype=dset.dtype)
    else:
        buf = np.ascontiguousarray(block, dtype=dset.dtype)
        fspace.select_hyperslab(tuple(int(s) for s in start), buf.shape)
        mspace = h5py.h5s.create_simple(buf.shape)
    dset.id.write(mspace, fspace, buf, dxpl=dxpl)


def _storage_dtype(a: np.ndarray) -> np.dtype:
    return np.dtype(np.uint8) if a.dtype.kind == "b" else a.dtype.newbyteorder("=")


def _check_name(name: object) -> str | None:
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        return f"field name {name!r} must be a non-empty string without '/'"
    return None


def _local_meta(
    index: int, time: float, step: int, particles: dict, grid: dict, default_shape: tuple[int, int]
) -> tuple[dict, dict, dict]:
    """Validate this rank's arguments; return (metadata to share, particle arrays, blocks)."""
    parr: dict[str, np.ndarray] = {}
    blocks: dict[str, tuple[np.ndarray, tuple[int, int]]] = {}
    meta: dict[str, Any] = {
        "error": None,
        "index": index,
        "time": time,
        "step": step,
        "n": 0,
        "pkeys": [],
        "gkeys": [],
    }

    def fail(msg: str) -> tuple[dict, dict, dict]:
        meta["error"] = msg
        return meta, parr, blocks

    n = None
    for key, value in particles.items():
        if (msg := _check_name(key)) is not None:
            return fail(msg)
        a = np.asarray(value)
        if a.ndim != 1:
            return fail(f"particle field {key!r} must be 1D, has shape {a.shape}")
        if a.dtype.kind not in "biuf" or (
            a.dtype.kind != "b" and (a.dtype.kind, a.dtype.itemsize) not in _XDMF_TYPES
        ):
            return fail(f"particle field {key!r} has unsupported dtype {a.dtype}")
        if n is not None and a.shape[0] != n:
            return fail(f"particle field {key!r} has {a.shape[0]} entries, others have {n}")
        n = a.shape[0]
        parr[key] = a
        meta["pkeys"].append((key, _storage_dtype(a).str, a.shape[0] > 0))
    meta["n"] = n or 0

    for name, value in grid.items():
        if (msg := _check_name(name)) is not None:
            return fail(msg)
        if not isinstance(value, tuple) or len(value) not in (2, 3):
            return fail(f"grid field {name!r} must be (block, (i0, j0)[, (ny, nx)])")
        a = np.asarray(value[0])
        i0, j0 = (int(v) for v in value[1])
        gshape = tuple(int(v) for v in value[2]) if len(value) == 3 else default_shape
        if a.ndim != 2 or len(gshape) != 2:
            return fail(f"grid field {name!r}: block and global shape must be 2D [j, i]")
        if a.dtype.kind not in "biuf" or (
            a.dtype.kind != "b" and (a.dtype.kind, a.dtype.itemsize) not in _XDMF_TYPES
        ):
            return fail(f"grid field {name!r} has unsupported dtype {a.dtype}")
        if a.size and not (
            0 <= j0 and j0 + a.shape[0] <= gshape[0] and 0 <= i0 and i0 + a.shape[1] <= gshape[1]
        ):
            return fail(
                f"grid field {name!r}: block {a.shape} at (i0, j0) = ({i0}, {j0}) "
                f"does not fit the global shape {gshape}"
            )
        blocks[name] = (a, (j0, i0))
        meta["gkeys"].append((name, gshape, _storage_dtype(a).str, a.size > 0))
    return meta, parr, blocks


_ParticleFields = list[tuple[str, np.dtype]]
_GridFields = list[tuple[str, tuple[int, int], np.dtype]]


def _agree(metas: list[dict]) -> tuple[_ParticleFields, _GridFields]:
    """Check all ranks' metadata agree; return the particle and grid dataset lists.

    Raises the same ValueError on every rank (every rank sees the same `metas`).
    """
    for r, m in enumerate(metas):
        if m["error"] is not None:
            raise ValueError(f"write_snapshot: rank {r}: {m['error']}")
    m0 = metas[0]
    for r, m in enumerate(metas):
        for what in ("index", "time", "step"):
            if m[what] != m0[what]:
                raise ValueError(
                    f"write_snapshot: {what} differs between rank 0 "
                    f"({m0[what]!r}) and rank {r} ({m[what]!r})"
                )
        if [k[0] for k in m["pkeys"]] != [k[0] for k in m0["pkeys"]]:
            raise ValueError(
                f"write_snapshot: particle keys differ between rank 0 "
                f"{[k[0] for k in m0['pkeys']]} and rank {r} "
                f"{[k[0] for k in m['pkeys']]}"
            )
        if [k[:2] for k in m["gkeys"]] != [k[:2] for k in m0["gkeys"]]:
            raise ValueError(
                f"write_snapshot: grid fields or global shapes differ between "
                f"rank 0 {[k[:2] for k in m0['gkeys']]} and rank {r} "
                f"{[k[:2] for k in m['gkeys']]}"
            )

    def pick(entries: list[tuple[str, str, bool]], what: str, name: str) -> np.dtype:
        # the dtype of the ranks that hold data; an empty local array may have any dtype
        with_data = {d for d, has in entries if has}
        if len(with_data) > 1:
            raise ValueError(
                f"write_snapshot: {what} {name!r} has dtypes {sorted(with_data)} on different ranks"
            )
        return np.dtype(with_data.pop() if with_data else entries[0][0])

    pfields = [
        (key, pick([(m["pkeys"][k][1], m["pkeys"][k][2]) for m in metas], "particle field", key))
        for k, (key, _, _) in enumerate(m0["pkeys"])
    ]
    gfields = [
        (
            name,
            gshape,
            pick([(m["gkeys"][k][2], m["gkeys"][k][3]) for m in metas], "grid field", name),
        )
        for k, (name, gshape, _, _) in enumerate(m0["gkeys"])
    ]
    return pfields, gfields


class RunOutput:
    """Everything a run writes to its directory. The constructor is collective.

    `provenance` (software versions, rank count, command line, PETSc options, git
    revision, ...) goes to run.json under ``"provenance"`` and, as a JSON string, into
    every snapshot.
    """

    def __init__(
        self,
        comm: Any,
        run_dir: Path,
        case_text: str,
        provenance: dict[str, str | int | float],
        nx_cells: int,
        ny_cells: int,
        cell_size: float,
        resume: dict[str, Any] | None = None,
    ) -> None:
        """`resume` (a restart into the existing run directory): `timeseries_rows` and
        `snapshot_index` where the checkpoint stood, and `restart` (what to record in
        run.json). Later rows and snapshots (written after the checkpoint, before the
        run was stopped) are dropped; earlier ones are kept and indexed again."""
        if int(nx_cells) < 1 or int(ny_cells) < 1 or not float(cell_size) > 0.0:
            raise ValueError(
                f"RunOutput: need nx_cells, ny_cells >= 1 and cell_size > 0, got "
                f"{nx_cells}, {ny_cells}, {cell_size}"
            )
        self.comm = comm
        self.nx_cells = int(nx_cells)
        self.ny_cells = int(ny_cells)
        self.cell_size = float(cell_size)
        self._t0 = _time.monotonic()
        self._snapshots: dict[int, dict[str, Any]] = {}  # rank 0 only: index -> XDMF record
        self._ts_keys: list[str] | None = None
        self._ts_file = None
        self._run_info: dict[str, Any] = {}
        self.timeseries_rows = 0  # rank 0: rows written to timeseries.csv

        def start() -> tuple[str, str, str]:
            d = Path(run_dir).absolute()
            prov_json = json.dumps(provenance)
            if resume is not None:
                return self._resume(d, case_text, provenance, resume)
            self._run_info = {
                "status": "running",
                "message": "",
                "start_time": _now_utc(),
                "end_time": None,
                "wall_time_s": None,
                "n_ranks": comm.size,
                "grid": {
                    "nx_cells": self.nx_cells,
                    "ny_cells": self.ny_cells,
                    "cell_size": self.cell_size,
                },
                "n_snapshots": 0,
                "provenance": json.loads(prov_json),
            }
            (d / SNAPSHOT_DIR).mkdir(parents=True, exist_ok=True)
            with open(d / CASE_FILE, "w", encoding="utf-8", newline="") as f:
                f.write(case_text)
            self._write_run_json(d)
            return str(d), case_text, prov_json

        d, self.case_text, self.provenance_json = on_root(comm, start)
        self.run_dir = Path(d)

    def _resume(self, d: Path, case_text: str, provenance: dict[str, Any],
                resume: dict[str, Any]) -> tuple[str, str, str]:
        """Rank 0: reopen run directory `d` where a checkpoint stood (see __init__)."""
        prov_json = json.dumps(provenance)
        try:
            info = json.loads((d / RUN_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            info = {}
        restarts = list(info.get("restarts", []))
        restarts.append(dict(resume.get("restart", {}), time_utc=_now_utc()))
        self._run_info = {
            "status": "running",
            "message": "",
            "start_time": info.get("start_time", _now_utc()),
            "end_time": None,
            "wall_time_s": None,
            "n_ranks": self.comm.size,
            "grid": {"nx_cells": self.nx_cells, "ny_cells": self.ny_cells,
                     "cell_size": self.cell_size},
            "n_snapshots": 0,
            "provenance": json.loads(prov_json),
            "restarts": restarts,
        }
        # time series: the header and the rows the checkpoint had seen
        rows = int(resume["timeseries_rows"])
        ts = d / TIMESERIES_FILE
        if rows > 0 and ts.is_file():
            with open(ts, encoding="utf-8", newline="") as f:
                kept = [line for _, line in zip(range(rows + 1), f, strict=False)]
            _atomic_write_text(ts, "".join(kept))
            self._ts_keys = next(csv.reader(kept[:1]))
            self._ts_file = open(ts, "a", encoding="utf-8", newline="")
        self.timeseries_rows = rows
        # snapshots: keep those before the checkpoint's next index, drop the rest
        (d / SNAPSHOT_DIR).mkdir(parents=True, exist_ok=True)
        next_index = int(resume["snapshot_index"])
        for p in sorted((d / SNAPSHOT_DIR).glob("snap_*.h5*")):
            m = re.fullmatch(r"snap_(\d+)\.h5", p.name)
            if m is None or int(m.group(1)) >= next_index:
                p.unlink()
                continue
            self._snapshots[int(m.group(1))] = _snapshot_record(p, self.ny_cells, self.nx_cells)
        self._run_info["n_snapshots"] = len(self._snapshots)
        _atomic_write_text(d / XDMF_FILE, self.xdmf_text())
        self._write_run_json(d)
        return str(d), case_text, prov_json

    # -- paths ---------------------------------------------------------------------------
    @property
    def snapshot_dir(self) -> Path:
        return self.run_dir / SNAPSHOT_DIR

    def snapshot_path(self, index: int) -> Path:
        return self.snapshot_dir / snapshot_name(index)

    @property
    def xdmf_path(self) -> Path:
        return self.run_dir / XDMF_FILE

    # -- snapshots -----------------------------------------------------------------------
    def write_snapshot(
        self,
        index: int,
        time: float,
        step: int,
        particles: dict[str, np.ndarray],
        grid: dict[
            str,
            tuple[np.ndarray, tuple[int, int]]
            | tuple[np.ndarray, tuple[int, int], tuple[int, int]],
        ],
    ) -> Path:
        """Collective: write snapshots/snap_{index:06d}.h5 and refresh the XDMF index.

        `particles`: local 1D arrays, all of one length on a rank (0 allowed).
        `grid[name] = (block[j, i], (i0, j0))` for a cell field of global shape
        (ny, nx), or `(block, (i0, j0), (global_ny, global_nx))` for e.g. face fields.
        Returns the final snapshot path.
        """
        comm = self.comm
        meta, parr, blocks = _local_meta(
            int(index), float(time), int(step), particles, grid, (self.ny_cells, self.nx_cells)
        )
        metas = comm.allgather(meta)
        pfields, gfields = _agree(metas)
        counts = [m["n"] for m in metas]
        offset = sum(counts[: comm.rank])  # = comm.exscan(n), rank order
        total = sum(counts)
        final = self.snapshot_path(int(index))
        tmp = final.with_name(final.name + ".tmp")

        mpi = h5py.get_config().mpi
        dxpl = h5py.h5p.create(h5py.h5p.DATASET_XFER)
        if mpi:
            dxpl.set_dxpl_mpio(h5py.h5fd.MPIO_COLLECTIVE)
        with open_h5_for_writing(tmp, comm) as f:
            f.attrs["time"] = np.float64(meta["time"])
            f.attrs["step"] = np.int64(meta["step"])
            f.attrs["index"] = np.int64(index)
            f.attrs["n_particles"] = np.int64(total)
            f.attrs["n_ranks"] = np.int64(comm.size)
            f.attrs["nx_cells"] = np.int64(self.nx_cells)
            f.attrs["ny_cells"] = np.int64(self.ny_cells)
            f.attrs["cell_size"] = np.float64(self.cell_size)
            f.attrs["provenance"] = self.provenance_json
            f.attrs["case_toml"] = self.case_text
            pg = f.create_group("particles")
            for key, dtype in pfields:
                dset = pg.create_dataset(key, shape=(total,), dtype=dtype)
                if total > 0:
                    write_slab(dset, (offset,), parr[key], dxpl)
            gg = f.create_group("grid")
            for name, gshape, dtype in gfields:
                dset = gg.create_dataset(name, shape=gshape, dtype=dtype)
                block, start = blocks[name]
                write_slab(dset, start, block, dxpl)

        record = {
            "index": int(index),
            "time": meta["time"],
            "step": meta["step"],
            "file": f"{SNAPSHOT_DIR}/{final.name}",
            "n": total,
            "particles": [(k, dt.str) for k, dt in pfields],
            "cells": [
                (name, dt.str)
                for name, gshape, dt in gfields
                if gshape == (self.ny_cells, self.nx_cells)
            ],
        }

        def publish() -> None:
            os.replace(tmp, final)
            self._snapshots[int(index)] = record
            self._run_info["n_snapshots"] = len(self._snapshots)
            _atomic_write_text(self.xdmf_path, self.xdmf_text())

        on_root(comm, publish)
        return final

    def xdmf_text(self) -> str:
        """The XDMF 3 index over the snapshots written so far (rank 0's records)."""
        h = repr(self.cell_size)
        root = ET.Element("Xdmf", Version="3.0")
        domain = ET.SubElement(root, "Domain")
        series = ET.SubElement(
            domain, "Grid", Name="gimp_par", GridType="Collection", CollectionType="Temporal"
        )
        for index in sorted(self._snapshots):
            rec = self._snapshots[index]
            tval = repr(float(rec["time"]))
            snap = ET.SubElement(
                series,
                "Grid",
                Name=f"snap_{index:06d}",
                GridType="Collection",
                CollectionType="Spatial",
            )
            ET.SubElement(snap, "Time", Value=tval)
            n = rec["n"]
            pkeys = dict(rec["particles"])
            if n > 0 and "x" in pkeys and "y" in pkeys:
                pgrid = ET.SubElement(snap, "Grid", Name="particles", GridType="Uniform")
                ET.SubElement(pgrid, "Time", Value=tval)
                ET.SubElement(
                    pgrid,
                    "Topology",
                    TopologyType="Polyvertex",
                    NumberOfElements=str(n),
                    NodesPerElement="1",
                )
                geom = ET.SubElement(pgrid, "Geometry", GeometryType="X_Y")
                for c in ("x", "y"):
                    _data_item(geom, rec["file"], f"/particles/{c}", (n,), pkeys[c])
                for key, dt in rec["particles"]:
                    att = ET.SubElement(
                        pgrid, "Attribute", Name=key, AttributeType="Scalar", Center="Node"
                    )
                    _data_item(att, rec["file"], f"/particles/{key}", (n,), dt)
            cgrid = ET.SubElement(snap, "Grid", Name="cells", GridType="Uniform")
            ET.SubElement(cgrid, "Time", Value=tval)
            ET.SubElement(
                cgrid,
                "Topology",
                TopologyType="2DCoRectMesh",
                Dimensions=f"{self.ny_cells + 1} {self.nx_cells + 1}",
            )
            geom = ET.SubElement(cgrid, "Geometry", GeometryType="ORIGIN_DXDY")
            for label, text in (("Origin", "0.0 0.0"), ("Spacing", f"{h} {h}")):
                item = ET.SubElement(
                    geom,
                    "DataItem",
                    Name=label,
                    Dimensions="2",
                    NumberType="Float",
                    Precision="8",
                    Format="XML",
                )
                item.text = text
            for name, dt in rec["cells"]:
                att = ET.SubElement(
                    cgrid, "Attribute", Name=name, AttributeType="Scalar", Center="Cell"
                )
                _data_item(att, rec["file"], f"/grid/{name}", (self.ny_cells, self.nx_cells), dt)
        ET.indent(root)
        return (
            '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n'
            + ET.tostring(root, encoding="unicode")
            + "\n"
        )

    # -- time series ---------------------------------------------------------------------
    def append_timeseries(self, row: dict[str, float | int]) -> None:
        """Rank 0 appends `row` to timeseries.csv and flushes; other ranks do nothing.

        The first row fixes the header; later rows must have the same keys (any order).
        """
        if self.comm.rank != 0:
            return
        keys = list(row)
        if self._ts_keys is None:
            if not keys:
                raise ValueError("append_timeseries: empty row")
            self._ts_keys = keys
            self._ts_file = open(self.run_dir / TIMESERIES_FILE, "w", encoding="utf-8", newline="")
            csv.writer(self._ts_file).writerow(keys)
        elif set(keys) != set(self._ts_keys) or len(keys) != len(self._ts_keys):
            raise ValueError(
                f"append_timeseries: row keys {keys} differ from the header {self._ts_keys}"
            )
        csv.writer(self._ts_file).writerow([_csv_value(row[k]) for k in self._ts_keys])
        self._ts_file.flush()
        self.timeseries_rows += 1

    # -- end -----------------------------------------------------------------------------
    def finish(self, status: str, message: str = "") -> None:
        """Record the end status and wall time in run.json (rank 0 only; no collectives).

        Safe to call from an error handler on any subset of ranks, and more than once.
        """
        if self.comm.rank != 0:
            return
        if self._ts_file is not None:
            self._ts_file.close()
            self._ts_file = None
            self._ts_keys = None
        self._run_info.update(
            status=str(status),
            message=str(message),
            end_time=_now_utc(),
            wall_time_s=round(_time.monotonic() - self._t0, 3),
        )
        self._write_run_json(self.run_dir)

    def _write_run_json(self, run_dir: Path) -> None:
        _atomic_write_text(run_dir / RUN_FILE, json.dumps(self._run_info, indent=2) + "\n")


def _snapshot_record(path: Path, ny: int, nx: int) -> dict[str, Any]:
    """The XDMF index record of an existing snapshot file (as write_snapshot makes it)."""
    with h5py.File(path, "r") as f:
        return {
            "index": int(f.attrs["index"]),
            "time": float(f.attrs["time"]),
            "step": int(f.attrs["step"]),
            "file": f"{SNAPSHOT_DIR}/{path.name}",
            "n": int(f.attrs["n_particles"]),
            "particles": [(k, d.dtype.str) for k, d in f["particles"].items()],
            "cells": [(k, d.dtype.str) for k, d in f["grid"].items() if d.shape == (ny, nx)],
        }


def _csv_value(v: object) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        return repr(float(v))
    return str(v)


def _data_item(
    parent: ET.Element, h5file: str, dataset: str, shape: tuple[int, ...], dtype_str: str
) -> None:
    dt = np.dtype(dtype_str)
    number_type, precision = _XDMF_TYPES[(dt.kind, dt.itemsize)]
    item = ET.SubElement(
        parent,
        "DataItem",
        Dimensions=" ".join(str(s) for s in shape),
        NumberType=number_type,
        Precision=str(precision),
        Format="HDF",
    )
    item.text = f"{h5file}:{dataset}"


def _attr_str(v: object) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def read_snapshot(path: Path | str, grid: bool = True) -> dict[str, Any]:
    """Read one snapshot file serially (tests, post-processing, the validation report).

    Returns {'time', 'step', 'index', 'particles': {name: array}, 'grid': {name: array},
    'provenance': dict, 'case_text': str}; particle arrays are in global (rank) order.
    grid=False leaves the grid fields out ('grid' is {}): the plots read only particles.
    """
    with h5py.File(path, "r") as f:
        return {
            "time": float(f.attrs["time"]),
            "step": int(f.attrs["step"]),
            "index": int(f.attrs["index"]),
            "particles": {k: d[()] for k, d in f["particles"].items()},
            "grid": {k: d[()] for k, d in f["grid"].items()} if grid else {},
            "provenance": json.loads(_attr_str(f.attrs["provenance"])),
            "case_text": _attr_str(f.attrs["case_toml"]),
        }


def read_snapshot_time(path: Path | str) -> float:
    """The simulated time (s) of one snapshot, without reading its arrays."""
    with h5py.File(path, "r") as f:
        return float(f.attrs["time"])
