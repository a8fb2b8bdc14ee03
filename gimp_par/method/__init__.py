"""The method of one time step: the step in METHOD.md's order (`step`), the
variational pressure solve on its DMDA (`pressure`) and the pressure band (`band`).

Imports domain, config, kernels, errors, memory.
"""
