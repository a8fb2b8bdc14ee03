"""Tests of gimp_par.run.output: run directory, parallel HDF5 snapshots, XDMF, time series.

Collective-safe at any rank count (serial, or under ``mpiexec -n 2 python -m pytest``):
every rank makes the same collective calls in the same order, the directory comes from
rank 0 (broadcast), and checks that only rank 0 can do (reading files back) are
broadcast, so a failure fails the test on every rank instead of hanging the others.
"""

from __future__ import annotations

import csv
import json
import traceback
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from gimp_par.errors import CaseError
from gimp_par.run.output import (
    CASE_FILE,
    RUN_FILE,
    SNAPSHOT_DIR,
    TIMESERIES_FILE,
    XDMF_FILE,
    RunOutput,
    prepare_run_dir,
    read_snapshot,
)

NX, NY, H = 7, 4, 0.25
CASE_TEXT = '# case\n[tank]\nlength = 1.75  # m\nname = "dam break, ü"\n\n'
PROVENANCE = {
    "gimp_par": "0.1.0",
    "n_ranks": 1,
    "command": "python -m gimp_par case.toml",
    "cfl": 0.25,
}


@pytest.fixture
def comm():
    c = MPI.COMM_WORLD
    yield c
    c.barrier()


@pytest.fixture
def shared_dir(comm, tmp_path_factory) -> Path:
    """A fresh directory agreed by all ranks (rank 0's, broadcast)."""
    d = str(tmp_path_factory.mktemp("out")) if comm.rank == 0 else None
    return Path(comm.bcast(d, root=0))


def on_root(comm, check) -> None:
    """Run `check()` on rank 0 only; any failure there fails the test on every rank."""
    err = None
    if comm.rank == 0:
        try:
            check()
        except Exception:
            err = traceback.format_exc()
    err = comm.bcast(err, root=0)
    if err is not None:
        pytest.fail(f"check on rank 0 failed:\n{err}", pytrace=False)


# -- synthetic data ------------------------------------------------------------------------
def particle_counts(size: int, snap: int) -> list[int]:
    counts = [3 + 2 * r + snap for r in range(size)]
    if size > 1:
        counts[snap % size] = 0  # one rank without particles
    return counts


def global_particles(size: int, snap: int) -> dict[str, np.ndarray]:
    counts = particle_counts(size, snap)
    n = sum(counts)
    gid = np.arange(n, dtype=np.int64) * 3 + 1000 * snap
    return {
        "gid": gid,
        "x": 0.01 + (gid % 97) * 0.017,
        "y": 0.02 + (gid % 31) * 0.029,
        "u": np.sin(gid.astype(np.float64)),
        "v": np.cos(gid.astype(np.float64)) + snap,
        "p": gid * 9.81,
        "rank": np.repeat(np.arange(size, dtype=np.int32), counts),
    }


def local_particles(rank: int, size: int, snap: int) -> dict[str, np.ndarray]:
    counts = particle_counts(size, snap)
    lo = sum(counts[:rank])
    return {k: a[lo : lo + counts[rank]].copy() for k, a in global_particles(size, snap).items()}


def global_grid(snap: int) -> dict[str, np.ndarray]:
    j, i = np.mgrid[0:NY, 0:NX]
    ju, iu = np.mgrid[0:NY, 0 : NX + 1]
    jv, iv = np.mgrid[0 : NY + 1, 0:NX]
    return {
        "p": 100.0 * j + i + 0.5 * snap,  # cell (ny, nx)
        "mass": (j * NX + i).astype(np.float64) ** 2,  # cell (ny, nx)
        "flag": ((i + j + snap) % 3).astype(np.int8),  # cell, integer
        "u": 10.0 * ju + iu - snap,  # u faces (ny, nx+1)
        "v": -(10.0 * jv + iv),  # v faces (ny+1, nx)
    }


def split(n_cells: int, size: int, rank: int) -> tuple[int, int]:
    """Owned cell range of `rank`; like a DMDA: balanced, in rank order."""
    edges = np.linspace(0, n_cells, size + 1).round().astype(int)
    return int(edges[rank]), int(edges[rank + 1])


def local_grid(rank: int, size: int, snap: int, along: str) -> dict:
    """Owned blocks split along x (columns) or y (rows); the last rank owns the extra
    face column/row, as in the design's nda ownership."""
    out = {}
    for name, a in global_grid(snap).items():
        gny, gnx = a.shape
        if along == "x":
            i0, i1 = split(NX, size, rank)
            i1 = gnx if rank == size - 1 else i1
            block, off = a[:, i0:i1], (i0, 0)
        else:
            j0, j1 = split(NY, size, rank)
            j1 = gny if rank == size - 1 else j1
            block, off = a[j0:j1, :], (0, j0)
        out[name] = (
            (np.ascontiguousarray(block), off)
            if a.shape == (NY, NX)
            else (np.ascontiguousarray(block), off, (gny, gnx))
        )
    return out


def make_output(comm, d: Path) -> RunOutput:
    run_dir = prepare_run_dir(comm, d / "run", overwrite=False)
    return RunOutput(comm, run_dir, CASE_TEXT, PROVENANCE, NX, NY, H)


# -- tests -------------------------------------------------------------------------------
@pytest.mark.parametrize("along", ["x", "y"])
def test_snapshots_roundtrip_and_xdmf(comm, shared_dir, along):
    out = make_output(comm, shared_dir)
    times = [0.0, 0.125]
    for snap, t in enumerate(times):
        path = out.write_snapshot(
            snap,
            t,
            10 * snap,
            local_particles(comm.rank, comm.size, snap),
            local_grid(comm.rank, comm.size, snap, along),
        )
        assert path == out.run_dir / SNAPSHOT_DIR / f"snap_{snap:06d}.h5"
    out.finish("completed", "end time reached")

    def check():
        snap_dir = out.run_dir / SNAPSHOT_DIR
        assert sorted(p.name for p in snap_dir.iterdir()) == ["snap_000000.h5", "snap_000001.h5"]
        assert not list(out.run_dir.rglob("*.tmp"))
        for snap, t in enumerate(times):
            s = read_snapshot(snap_dir / f"snap_{snap:06d}.h5")
            assert s["time"] == t and s["step"] == 10 * snap and s["index"] == snap
            assert s["case_text"] == CASE_TEXT
            assert s["provenance"] == PROVENANCE
            expect = global_particles(comm.size, snap)
            assert set(s["particles"]) == set(expect)
            for k, a in expect.items():
                assert s["particles"][k].dtype == a.dtype, k
                np.testing.assert_array_equal(s["particles"][k], a, err_msg=k)
            for k, a in global_grid(snap).items():
                assert s["grid"][k].dtype == a.dtype, k
                np.testing.assert_array_equal(s["grid"][k], a, err_msg=k)
        check_xdmf(out.run_dir, times, [sum(particle_counts(comm.size, s)) for s in (0, 1)])
        info = json.loads((out.run_dir / RUN_FILE).read_text())
        assert info["status"] == "completed" and info["message"] == "end time reached"
        assert info["provenance"] == PROVENANCE and info["n_snapshots"] == 2
        assert info["n_ranks"] == comm.size and info["wall_time_s"] >= 0.0
        assert info["start_time"] and info["end_time"]
        assert (out.run_dir / CASE_FILE).read_bytes() == CASE_TEXT.encode()

    on_root(comm, check)


def check_xdmf(run_dir: Path, times: list[float], totals: list[int]) -> None:
    root = ET.parse(run_dir / XDMF_FILE).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == "3.0"
    series = root.find("Domain/Grid")
    assert series.get("GridType") == "Collection" and series.get("CollectionType") == "Temporal"
    steps = series.findall("Grid")
    assert [float(g.find("Time").get("Value")) for g in steps] == times
    for g, n in zip(steps, totals, strict=True):
        grids = {c.get("Name"): c for c in g.findall("Grid")}
        assert set(grids) == {"particles", "cells"}
        part = grids["particles"]
        topo = part.find("Topology")
        assert topo.get("TopologyType") == "Polyvertex" and int(topo.get("NumberOfElements")) == n
        assert part.find("Geometry").get("GeometryType") == "X_Y"
        names = {a.get("Name") for a in part.findall("Attribute")}
        assert names == {"gid", "x", "y", "u", "v", "p", "rank"}
        cells = grids["cells"]
        topo = cells.find("Topology")
        assert topo.get("TopologyType") == "2DCoRectMesh"
        assert topo.get("Dimensions") == f"{NY + 1} {NX + 1}"
        spacing = [float(v) for v in cells.find("Geometry/DataItem[@Name='Spacing']").text.split()]
        assert spacing == [H, H]
        cell_atts = cells.findall("Attribute")
        assert {a.get("Name") for a in cell_atts} == {"p", "mass", "flag"}  # no face fields
        assert all(a.get("Center") == "Cell" for a in cell_atts)
        # every HDF reference points to an existing dataset of the stated shape and type
        items = [it for it in g.iter("DataItem") if it.get("Format") == "HDF"]
        assert len(items) == 2 + 7 + 3
        for it in items:
            fname, dname = it.text.strip().split(":")
            assert not Path(fname).is_absolute()
            with h5py.File(run_dir / fname, "r") as f:
                d = f[dname]
                assert d.shape == tuple(int(s) for s in it.get("Dimensions").split()), dname
                assert int(it.get("Precision")) == d.dtype.itemsize, dname
                kind = {"Float": "f", "Int": "i", "Char": "i", "UInt": "u", "UChar": "u"}
                assert kind[it.get("NumberType")] == d.dtype.kind, dname


def test_all_ranks_empty_and_rewrite(comm, shared_dir):
    """Zero particles everywhere, then a rewrite of the same index; no particle grid."""
    out = make_output(comm, shared_dir)
    empty = {"gid": np.empty(0, np.int64), "x": np.empty(0), "y": np.empty(0)}
    grid = local_grid(comm.rank, comm.size, 0, "x")
    out.write_snapshot(3, 1.0, 5, empty, grid)
    out.write_snapshot(3, 1.5, 6, empty, grid)

    def check():
        s = read_snapshot(out.run_dir / SNAPSHOT_DIR / "snap_000003.h5")
        assert s["time"] == 1.5 and s["step"] == 6
        assert {k: a.shape for k, a in s["particles"].items()} == {k: (0,) for k in empty}
        assert s["particles"]["gid"].dtype == np.int64
        steps = ET.parse(out.run_dir / XDMF_FILE).getroot().findall("Domain/Grid/Grid")
        assert len(steps) == 1 and [g.get("Name") for g in steps[0].findall("Grid")] == ["cells"]
        assert not list(out.run_dir.rglob("*.tmp"))

    on_root(comm, check)


def test_empty_rank_dtype_is_taken_from_ranks_with_data(comm, shared_dir):
    out = make_output(comm, shared_dir)
    n = 4 if comm.rank == comm.size - 1 else 0
    gid = np.arange(n, dtype=np.int64) if n else np.empty(0)  # empty: float64 by default
    out.write_snapshot(0, 0.0, 0, {"gid": gid, "x": np.zeros(n), "y": np.ones(n)}, {})

    def check():
        s = read_snapshot(out.run_dir / SNAPSHOT_DIR / "snap_000000.h5")
        assert s["particles"]["gid"].dtype == np.int64
        np.testing.assert_array_equal(s["particles"]["gid"], np.arange(4))

    on_root(comm, check)


def test_inconsistent_snapshot_raises_on_every_rank(comm, shared_dir):
    out = make_output(comm, shared_dir)
    bad_len = {"x": np.zeros(3), "y": np.zeros(2 if comm.rank == comm.size - 1 else 3)}
    with pytest.raises(ValueError, match="entries"):
        out.write_snapshot(0, 0.0, 0, bad_len, {})
    keys = {"x": np.zeros(2), "y": np.zeros(2)}
    if comm.rank == comm.size - 1:
        keys["u"] = np.zeros(2)
    if comm.size > 1:
        with pytest.raises(ValueError, match="particle keys differ"):
            out.write_snapshot(0, 0.0, 0, keys, {})
    too_big = {"p": (np.zeros((NY, NX + 1)), (0, 0))}
    with pytest.raises(ValueError, match="does not fit"):
        out.write_snapshot(0, 0.0, 0, {}, too_big)
    # after the refused calls the output still works
    out.write_snapshot(0, 0.0, 0, {"x": np.zeros(1), "y": np.zeros(1)}, {})

    def check():
        assert [p.name for p in (out.run_dir / SNAPSHOT_DIR).iterdir()] == ["snap_000000.h5"]

    on_root(comm, check)


def test_long_case_text_fits_in_the_snapshot(comm, shared_dir):
    run_dir = prepare_run_dir(comm, shared_dir / "run", overwrite=False)
    text = "# long\n" + "x = 1.0\n" * 20000  # 160 kB, beyond the 64 kB compact-attribute limit
    out = RunOutput(comm, run_dir, text, PROVENANCE, NX, NY, H)
    out.write_snapshot(0, 0.0, 0, {}, {})
    on_root(
        comm,
        lambda: _assert_equal(
            read_snapshot(run_dir / SNAPSHOT_DIR / "snap_000000.h5")["case_text"], text
        ),
    )


def _assert_equal(a, b):
    assert a == b


def test_timeseries(comm, shared_dir):
    out = make_output(comm, shared_dir)
    rows = [
        {"time": 0.1 * k, "step": k, "front": 0.5 + 1e-17 * k, "ke": np.float64(k) / 3}
        for k in range(3)
    ]
    for row in rows:
        out.append_timeseries(row)
    if comm.rank == 0:
        # written and flushed while the run goes on (file not closed yet)
        lines = (out.run_dir / TIMESERIES_FILE).read_text().splitlines()
        assert len(lines) == 4 and lines[0] == "time,step,front,ke"
        with pytest.raises(ValueError, match="differ"):
            out.append_timeseries({"time": 1.0, "step": 3})
    else:
        out.append_timeseries({"anything": 1})  # non-root ranks do nothing
    out.append_timeseries({"ke": 2.0, "front": 0.25, "step": 4, "time": 0.4})  # any key order
    out.finish("failed", "diverged")

    def check():
        with open(out.run_dir / TIMESERIES_FILE, newline="") as f:
            got = list(csv.DictReader(f))
        assert len(got) == 4
        for row, g in zip(
            rows + [{"time": 0.4, "step": 4, "front": 0.25, "ke": 2.0}], got, strict=True
        ):
            assert int(g["step"]) == row["step"]
            for k in ("time", "front", "ke"):
                assert float(g[k]) == float(row[k])  # exact round trip
        info = json.loads((out.run_dir / RUN_FILE).read_text())
        assert info["status"] == "failed" and info["message"] == "diverged"

    on_root(comm, check)


def test_prepare_run_dir(comm, shared_dir):
    target = shared_dir / "case_out"
    made = prepare_run_dir(comm, target, overwrite=False)  # new directory
    assert made == target.absolute() and (target / SNAPSHOT_DIR).is_dir()
    if comm.rank == 0:
        (target / "notes.txt").write_text("keep me")
        (target / RUN_FILE).write_text("{}")
        (target / SNAPSHOT_DIR / "snap_000042.h5").write_text("stale")
    comm.barrier()
    with pytest.raises(CaseError) as err:
        prepare_run_dir(comm, target, overwrite=False)
    assert err.value.key == "--out" and err.value.value == str(target)
    assert "exists and is not empty" in str(err.value) and "--overwrite" in str(err.value)
    assert prepare_run_dir(comm, target, overwrite=True) == made

    def check():
        assert (target / "notes.txt").read_text() == "keep me"
        assert not (target / RUN_FILE).exists()
        assert list((target / SNAPSHOT_DIR).iterdir()) == []

    on_root(comm, check)
    if comm.rank == 0:
        (shared_dir / "a_file").write_text("")
    comm.barrier()
    for bad in (shared_dir / "a_file", shared_dir / "a_file" / "sub"):
        with pytest.raises(CaseError, match="cannot create/write"):
            prepare_run_dir(comm, bad, overwrite=True)


def test_a_failed_write_stops_every_rank_and_keeps_earlier_snapshots(comm, shared_dir):
    """The snapshot directory disappears mid-run (as on a full or lost file system): the
    run stops on every rank with output_failed; the snapshots written before stay whole."""
    import shutil

    from gimp_par.config.case import load_case
    from gimp_par.errors import SimulationError
    from gimp_par.run.output import RunOutput
    from gimp_par.run.simulation import Simulation

    root = Path(__file__).resolve().parents[2]
    case = load_case(root / "cases/dam_break_cfl.toml", [
        "grid.cell_size=0.0146", "particles.spacing=0.0146", "time.end=0.2",
        "output.interval=0.05", "output.timeseries_interval=0.01"])

    class Sabotaged(RunOutput):
        def write_snapshot(self, index, *args, **kw):  # type: ignore[no-untyped-def]
            if index == 2 and self.comm.rank == 0:
                snaps = self.run_dir / "snapshots"
                shutil.move(snaps, self.run_dir / "snapshots_moved")
                snaps.write_text("not a directory")
            self.comm.barrier()
            return super().write_snapshot(index, *args, **kw)

    run_dir = shared_dir / "run"
    sim = Simulation(case, comm)
    sim.connect(Sabotaged(comm, run_dir, case.source_text, {"ranks": comm.size},
                          case.nx_cells, case.ny_cells, case.grid.cell_size))
    with pytest.raises(SimulationError, match="output_failed: writing the snapshot 2"):
        sim.run(progress=False)
    sim.destroy()

    def check() -> None:
        kept = sorted((run_dir / "snapshots_moved").glob("snap_*.h5"))
        assert [p.name for p in kept] == ["snap_000000.h5", "snap_000001.h5"]
        for p in kept:
            assert read_snapshot(p)["particles"]["x"].size == case.n_particles

    on_root(comm, check)
