"""gimp_par: MPI-parallel incompressible free-surface flow with uniform GIMP (uGIMP)."""

__version__ = "0.1.0"
