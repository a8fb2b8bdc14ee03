"""A run: the time loop and dt control (`simulation`), the run directory and HDF5/XDMF
output (`output`), checkpoints and restarts (`checkpoint`), run health (`health`),
diagnostics (`diagnostics`), the reader of a finished run directory (`rundir`) and the
command line of `python -m gimp_par` (`cli`).

Imports method, domain, config, kernels, errors, memory.
"""
