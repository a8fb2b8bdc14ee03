"""gimp_par: MPI-parallel incompressible free-surface flow with uniform GIMP (uGIMP)."""

import os

# One BLAS thread per MPI rank: OpenBLAS threads oversubscribe the cores under mpiexec and
# slow PETSc's GAMG set-up several times (measured: 4.6 s vs 9-27 s for the same 300 steps).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
