"""The memory this machine gives each rank (bytes), so that a run too big for it is
refused before it allocates.

The node's available memory is the smallest of /proc/meminfo's MemAvailable, the cgroup
(v2) limit less its usage, and the address-space limit (`ulimit -v`); each rank gets an
equal share with the ranks on its node. `GIMP_PAR_RANK_MEMORY_MIB` overrides the measure
(to plan a run for another machine, or to test a refusal).
"""

from __future__ import annotations

import os
import resource
from pathlib import Path

from mpi4py import MPI

from gimp_par.errors import CaseError

MEMORY_ENV = "GIMP_PAR_RANK_MEMORY_MIB"
MIB = 1024 * 1024


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().split()[0]
    except (OSError, IndexError):
        return None
    return int(text) if text.isdigit() else None  # "max" = no limit


def node_available_bytes() -> int:
    """Bytes this process could still allocate on its node (see the module's docstring)."""
    limits = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                limits.append(int(line.split()[1]) * 1024)
    except OSError:
        pass
    cg = Path("/sys/fs/cgroup")
    cap, used = _read_int(cg / "memory.max"), _read_int(cg / "memory.current")
    if cap is not None:
        limits.append(max(cap - (used or 0), 0))
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft != resource.RLIM_INFINITY:
        limits.append(int(soft))
    return min(limits) if limits else 1 << 62


def rank_memory_bytes(comm: MPI.Comm) -> int:
    """The memory (bytes) each rank of `comm` may use: the node's available memory over the
    ranks sharing it, the smallest over all ranks (the same on every rank). Collective."""
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            mib = float(env)
        except ValueError:
            mib = -1.0
        if not mib > 0 or mib == float("inf"):
            raise CaseError(MEMORY_ENV, env, "must be a positive number of MiB")
        mine = int(mib * MIB)
    else:
        node = comm.Split_type(MPI.COMM_TYPE_SHARED)
        mine = node_available_bytes() // node.Get_size()
        node.Free()
    return int(comm.allreduce(mine, op=MPI.MIN))
