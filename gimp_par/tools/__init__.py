"""Tools that drive runs or read finished ones: the step and kernel benchmarks, parameter
studies, the dam-break validation, the scene checks, convergence and scaling reports, and
plots. Each is a command (`python -m gimp_par.NAME`, a thin module at the package's top).

Imports anything below it; nothing imports tools.
"""
