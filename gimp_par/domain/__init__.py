"""The discretised domain: the two DMDAs of the staggered grid (`grid`), the particle
store with its migration and ghosts (`particles`), the boundary faces of the four sides
(`boundary`) and the particle-weighted split of the cells (`balance`).

Imports config, kernels, errors.
"""
