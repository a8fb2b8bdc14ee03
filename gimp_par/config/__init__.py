"""The case: the TOML schema and its checks, the frozen model (`Case`), presets,
`--set` overrides, the pressure solvers' facts, and the generated schema reference.

Pure Python, no MPI. Imports only gimp_par.errors.
"""
