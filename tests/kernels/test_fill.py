"""The Cholesky fill count of the direct solve's ordering choice (kernels/fill.py)
against the factor PETSc computes, on 2D grid patterns with holes."""

import numpy as np
import pytest
from helpers import factor_nonzeros
from petsc4py import PETSc

from gimp_par.kernels.fill import cholesky_fill


def grid_laplacian(nx: int, ny: int, keep: np.ndarray) -> PETSc.Mat:
    """The 5-point pattern of the cells of an nx x ny grid where `keep` (row-major) is
    True, numbered in row-major order; SPD values (diagonal 4 + 1e-3, off-diagonal -1)."""
    number = np.full(nx * ny, -1)
    number[keep] = np.arange(int(keep.sum()))
    rows, cols, vals = [], [], []
    for c in np.flatnonzero(keep):
        j, i = divmod(int(c), nx)
        rows.append(number[c]), cols.append(number[c]), vals.append(4.001)
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            if 0 <= i + di < nx and 0 <= j + dj < ny and keep[(j + dj) * nx + i + di]:
                rows.append(number[c]), cols.append(number[(j + dj) * nx + i + di])
                vals.append(-1.0)
    n = int(keep.sum())
    A = PETSc.Mat().createAIJ(size=(n, n), comm=PETSc.COMM_SELF)
    A.setPreallocationCOO(np.array(rows, PETSc.IntType), np.array(cols, PETSc.IntType))
    A.setValuesCOO(np.array(vals))
    return A


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("ordering", ["natural", "nd", "qmd", "rcm"])
def test_fill_count_is_the_factor_petsc_computes(seed: int, ordering: str) -> None:
    rng = np.random.default_rng(seed)
    nx, ny = 23, 17
    keep = rng.random(nx * ny) > 0.15  # holes make the pattern irregular
    A = grid_laplacian(nx, ny, keep)
    indptr, indices, _ = A.getValuesCSR()
    rperm, cperm = A.getOrdering(ordering)
    counted = cholesky_fill(np.asarray(indptr, np.int64), np.asarray(indices, np.int64),
                            rperm.getIndices().astype(np.int64))
    factored = factor_nonzeros(A, ordering)
    print(f"{ordering}: counted {counted}, PETSc's factor {factored} nonzeros")
    assert counted == factored
    # more than the lower triangle of A whenever the elimination fills in
    assert counted >= (indices.size + A.getSize()[0]) // 2
    for obj in (rperm, cperm, A):
        obj.destroy()
