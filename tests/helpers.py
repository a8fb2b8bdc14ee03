"""Helpers shared by the in-process solver tests."""

from __future__ import annotations

from pathlib import Path

from mpi4py import MPI

from gimp_par.case import load_case
from gimp_par.simulation import Simulation

ROOT = Path(__file__).resolve().parent.parent


class Rows:
    """A stand-in for RunOutput that keeps the time-series rows in memory."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def append_timeseries(self, row: dict) -> None:
        self.rows.append(dict(row))

    def write_snapshot(self, *args: object) -> None:
        pass


def run_case(comm: MPI.Comm, path: str, overrides: list[str]) -> tuple[Simulation, list[dict]]:
    """Run a case file of the repository (relative path) to its end; returns the rows."""
    case = load_case(ROOT / path, overrides)
    out = Rows()
    sim = Simulation(case, comm, out)
    sim.run(progress=False)
    return sim, out.rows
