"""Shared fixtures: the suite runs serially and under `mpiexec -n 2` (scripts/test.sh)."""

from __future__ import annotations

import gc
from pathlib import Path

import pytest
from mpi4py import MPI

import gimp_par  # noqa: F401  (first: sets one BLAS thread per rank before numpy loads)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked serial_only (pyproject.toml) are skipped on >1 rank."""
    if MPI.COMM_WORLD.Get_size() > 1:
        skip = pytest.mark.skip(reason="serial only")
        for item in items:
            if "serial_only" in item.keywords:
                item.add_marker(skip)


@pytest.fixture
def comm() -> MPI.Comm:
    """The communicator of the test run (COMM_WORLD)."""
    return MPI.COMM_WORLD


@pytest.fixture
def shared_tmp(tmp_path: Path, comm: MPI.Comm) -> Path:
    """A temporary directory that is the same on every rank (rank 0's tmp_path)."""
    return Path(comm.bcast(str(tmp_path), root=0))


@pytest.fixture(autouse=True)
def _collective_teardown():
    """PETSc destructors are collective: collect garbage and meet after every test."""
    yield
    gc.collect()
    MPI.COMM_WORLD.Barrier()
