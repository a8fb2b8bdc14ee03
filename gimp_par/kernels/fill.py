"""Numba kernels of the direct pressure solve (no MPI): the fill of a Cholesky factor.

The direct solve (`pressure.solver = "direct"`) factors the pressure block with the
fill-reducing ordering whose factor has the fewest nonzeros. These kernels count that
fill from the pattern alone, without a factorisation: the elimination tree by Liu's
algorithm with path compression, then each row of L as the row subtree of the tree
(T. A. Davis, Direct Methods for Sparse Linear Systems, SIAM 2006, sections 4.1-4.3).
The cost is of the order of the factor's nonzeros.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def cholesky_fill(indptr: np.ndarray, indices: np.ndarray, perm: np.ndarray) -> int:
    """Nonzeros of the Cholesky factor L (diagonal included) of the symmetric pattern
    `indptr, indices` (CSR, both triangles) eliminated in the order `perm`: `perm[k]` is
    the row eliminated k-th (a permutation of 0..n-1)."""
    n = indptr.size - 1
    pinv = np.empty(n, np.int64)
    for k in range(n):
        pinv[perm[k]] = k
    parent = np.full(n, -1, np.int64)
    ancestor = np.full(n, -1, np.int64)
    for k in range(n):  # the elimination tree of the permuted pattern
        row = perm[k]
        for p in range(indptr[row], indptr[row + 1]):
            i = pinv[indices[p]]
            while i != -1 and i < k:
                nxt = ancestor[i]
                ancestor[i] = k  # path compression
                if nxt == -1:
                    parent[i] = k
                i = nxt
    mark = np.full(n, -1, np.int64)
    total = 0
    for k in range(n):  # row k of L: the nodes on the tree paths from its entries to k
        mark[k] = k
        total += 1
        row = perm[k]
        for p in range(indptr[row], indptr[row + 1]):
            i = pinv[indices[p]]
            while i < k and mark[i] != k:
                mark[i] = k
                total += 1
                i = parent[i]
    return total
